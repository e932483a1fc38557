"""Training configuration: the paper's recipe (`paper`) and one that fits two CPU cores (`cpu`).

A `TrainConfig` is one flat, frozen dataclass; presets are the single source of truth and live
here. Every variant of the paper is a field:

    head=deterministic|hybrid      map=true (navigation, route map) | false (LiDAR-only)
    backbone=fastlidarnet|pointnet|minknet      rotation_aug=false (the no-rotation ablation)
    max_yaw_deg=30 (a wider rotation augmentation)    max_shift_m=1 (lateral shift augmentation)
    return_m=12 (labels of rotated/shifted samples return to the centre line within 12 m)
    map_shift_m=0 map_yaw_deg=0.5 (map noise on top of the drives' own GPS error)
    init=CKPT (start from a trained policy)
    init_encoder=CKPT (start the LiDAR encoder from a trained policy's, the rest fresh)
    max_points=2048 (PointNet reads at most that many points of a scan; 0: all)
    map_coords=true (the map encoder also reads its pixels' coordinates; not the paper's)
    map_grid=8 (the map encoder pools to 8 x 8 cells, its last conv unstrided; not the paper's)

`with_overrides(["lr=1e-3", "epochs=5"])` reads `key=value` pairs (values as JSON, else as
strings; tuples as JSON lists or comma lists). `lidarnav train --config cpu --print-config`
prints a preset as JSON, and `--config FILE.json` reads such a file back.
"""

from __future__ import annotations

import json
import os
import typing
from dataclasses import dataclass, fields, replace
from pathlib import Path

from lidarnav.data.drive import MANEUVERS
from lidarnav.data.faults import SCAN_FAULT_KINDS
from lidarnav.models.mapnet import GRID
from lidarnav.models.policy import BACKBONES
from lidarnav.models.heads import HEAD_KINDS
from lidarnav.plain import PlainConfig


@dataclass(frozen=True)
class TrainConfig(PlainConfig):
    """Everything a training run depends on (stored in its checkpoints).

    maneuvers: the training frames' labels; empty means the paper's rule (all frames with the
    route map, lane-stable frames only without it). voxel_size must match the cache's (it is
    set by `lidarnav prepare --voxel-size`); it is here so a preset cannot silently run on a
    cache of another resolution. max_samples / val_max_samples > 0 keep that many frames, evenly
    spaced over the caches (consecutive 10 Hz frames are nearly alike); with resample (training
    only) each epoch's spacing starts elsewhere, so that epochs read different frames and a long
    run all of them, while resample=false reads the same frames every epoch (the checkpoints
    shipped before this setting were trained so). The learning rate decays
    from lr to 0 along a cosine over all steps. threads 0 leaves torch's default.
    max_yaw_deg: the range of the rotation augmentation (the paper's +-10 deg), unless
    rotation_aug is off. max_shift_m > 0 adds a lateral shift augmentation (not the paper's;
    data/augment.py). return_m: the distance within which the corrected labels of a rotated
    or shifted sample bring the car back to the centre line (the paper's 20 m; a shorter one
    teaches stronger heading and centring gains). map_shift_m and map_yaw_deg: the standard
    deviations of the map's position (m per axis) and heading noise (the paper's N(0, 3 m) and
    pi/20); drives whose logged GPS already has a receiver's error need less than the paper's
    on top, and the INS heading is good to a fraction of a degree. route_stroke_drop: on samples
    with route points, the probability that the image's route channel is removed and the points
    kept (not the paper's; data/augment.py). init: a policy checkpoint whose weights start
    the run (fine-tuning; its policy must be the one the run trains). init_encoder: a policy
    checkpoint whose LiDAR encoder alone starts the run, the map and route encoders and the head
    starting fresh (a policy for new map inputs that keeps the trained LiDAR features; its
    encoder must be the run's). swa_epochs > 0 (stochastic weight averaging, Izmailov et al.
    2018; not the paper's): the last that many epochs run at the constant learning rate swa_lr
    (the cosine before them ends at swa_lr instead of 0) and the weights after each of them are
    averaged into swa.pt, its batch-norm statistics recomputed on the training frames. turn_share in (0, 1) makes
    that share of the max_samples frames turn frames (junctions, about a quarter of a drive's
    frames; not the paper's), each group evenly spaced; 0 keeps the drives' own mix.
    """

    # the policy
    backbone: str = "fastlidarnet"
    map: bool = True
    head: str = "hybrid"
    hidden: tuple[int, ...] = (256, 256)
    max_points: int = 0
    map_coords: bool = False
    map_grid: int = GRID
    # the samples
    voxel_size: float = 0.2
    maneuvers: tuple[str, ...] = ()
    augment: bool = True
    rotation_aug: bool = True
    max_yaw_deg: float = 10.0
    max_shift_m: float = 0.0
    return_m: float = 20.0
    map_shift_m: float = 3.0
    map_yaw_deg: float = 9.0
    route_stroke_drop: float = 0.0
    max_samples: int = 0
    turn_share: float = 0.0
    resample: bool = True
    # the optimisation
    init: str = ""
    init_encoder: str = ""
    epochs: int = 250
    batch_size: int = 64
    lr: float = 3e-3
    betas: tuple[float, float] = (0.9, 0.999)
    weight_decay: float = 1e-4
    grad_clip: float = 0.0
    l1_weight: float = 1000.0
    nll_weight: float = 1.0
    reg_weight: float = 1.0
    sigma: float = 1.0 / 15.0
    swa_epochs: int = 0
    swa_lr: float = 0.0
    seed: int = 0
    # validation on held-out drives
    val_max_samples: int = 0
    val_batch_size: int = 64
    val_faults: tuple[str, ...] = SCAN_FAULT_KINDS
    # machinery
    workers: int = 2
    threads: int = 0
    log_every: int = 10

    def __post_init__(self) -> None:
        for name in ("hidden", "maneuvers", "val_faults", "betas"):
            value = getattr(self, name)
            if isinstance(value, str):
                value = [v for v in value.split(",") if v]
            object.__setattr__(self, name, tuple(value))
        object.__setattr__(self, "hidden", tuple(int(h) for h in self.hidden))
        object.__setattr__(self, "betas", tuple(float(b) for b in self.betas))
        problems = []
        if self.backbone not in BACKBONES:
            problems.append(f"backbone must be one of {tuple(BACKBONES)}")
        if self.head not in HEAD_KINDS:
            problems.append(f"head must be one of {HEAD_KINDS}")
        if set(self.maneuvers) - set(MANEUVERS):
            problems.append(f"maneuvers must be among {MANEUVERS}")
        if set(self.val_faults) - set(SCAN_FAULT_KINDS):
            problems.append(f"val_faults must be among {SCAN_FAULT_KINDS}")
        if len(self.betas) != 2 or not all(0 <= b < 1 for b in self.betas):
            problems.append("betas must be two numbers in [0, 1)")
        if self.epochs < 1 or self.batch_size < 1 or self.val_batch_size < 1 or self.log_every < 1:
            problems.append("epochs, batch sizes and log_every must be >= 1")
        if not self.lr > 0 or self.weight_decay < 0 or self.grad_clip < 0 or not self.voxel_size > 0:
            problems.append("lr and voxel_size must be > 0; weight_decay and grad_clip >= 0")
        if not 0 <= self.max_yaw_deg <= 90 or not 0 <= self.max_shift_m <= 5 or not self.return_m > 0:
            problems.append("max_yaw_deg must be in [0, 90], max_shift_m in [0, 5] and return_m > 0")
        if self.map_shift_m < 0 or not 0 <= self.map_yaw_deg <= 90 or not 0 <= self.route_stroke_drop <= 1:
            problems.append("map_shift_m must be >= 0, map_yaw_deg in [0, 90] and route_stroke_drop in [0, 1]")
        if min(self.max_samples, self.val_max_samples, self.workers, self.threads) < 0:
            problems.append("sample limits, workers and threads must be >= 0")
        if not 0 <= self.turn_share < 1 or (self.turn_share and not self.max_samples):
            problems.append("turn_share must be in [0, 1) and needs max_samples > 0")
        if self.swa_epochs < 0 or self.swa_epochs and not (self.swa_epochs <= self.epochs and 0 < self.swa_lr <= self.lr):
            problems.append("swa_epochs must be in [0, epochs], with 0 < swa_lr <= lr when > 0")
        if self.init and self.init_encoder:
            problems.append("init and init_encoder exclude each other")
        if problems:
            raise ValueError("invalid TrainConfig: " + "; ".join(problems))

    @property
    def train_maneuvers(self) -> tuple[str, ...] | None:
        """The maneuver labels training keeps (None: all); see the class docstring."""
        if self.maneuvers:
            return self.maneuvers
        return None if self.map else ("lane_stable",)

    def with_overrides(self, pairs: typing.Iterable[str]) -> TrainConfig:
        """A copy with `key=value` overrides (see the module docstring)."""
        types = typing.get_type_hints(TrainConfig)
        changes = {}
        for pair in pairs:
            key, sep, text = pair.partition("=")
            key = key.strip()
            if not sep or key not in types:
                raise ValueError(f"override {pair!r} is not key=value with a TrainConfig key "
                                 f"({', '.join(f.name for f in fields(self))})")
            changes[key] = _parse_value(text.strip(), types[key], key)
        return replace(self, **changes)


def _parse_value(text: str, kind, key: str):
    try:
        value = json.loads(text)
    except json.JSONDecodeError:
        value = text
    origin = typing.get_origin(kind)
    if origin is tuple:
        return value if isinstance(value, (list, str)) else [value]
    if kind is bool and text.lower() in ("true", "false", "yes", "no", "on", "off", "1", "0"):
        return text.lower() in ("true", "yes", "on", "1")
    if kind is float and isinstance(value, (int, float)) and not isinstance(value, bool):
        return float(value)
    if not isinstance(value, kind) or (kind is int and isinstance(value, bool)):
        raise ValueError(f"override {key}={text!r}: expected {kind.__name__}")
    return value


PRESETS: dict[str, tuple[TrainConfig, dict[str, str]]] = {
    # The paper (Liu, Amini et al. 2021, Sec. V): Adam (0.9, 0.999), weight decay 1e-4,
    # lr 3e-3 with cosine decay, batch 64, 250 epochs, 0.2 m voxels.
    "paper": (TrainConfig(), {}),
}
_CPU_CHANGES = {
    "voxel_size": (0.4, "0.4 m voxels: a batch costs under half the time of 0.2 m on two cores, and "
                        "lane keeping accuracy stays close (docs/deviations.md); prepare the cache with --voxel-size 0.4"),
    "batch_size": (16, "a batch of 64 takes several seconds on two cores; 16 gives four times the steps"),
    "lr": (1e-3, "a smaller batch has noisier gradients: the peak lr is lowered with it"),
    "epochs": (12, "with max_samples about 29k scans: some 35 min at the 15 scans/s of one core, under 2 h when shared"),
    "max_samples": (2400, "every n-th frame of the drives: 10 Hz neighbours are nearly the same scan"),
    "val_max_samples": (240, "validation (clean plus one corrupted copy of each frame) under a minute"),
    "val_batch_size": (16, "memory and latency per validation step like training's"),
    "workers": (1, "one loader process augments the next batch on the second core"),
    "threads": (1, "one compute thread beside the loader: two threads train 1.6x faster on two idle cores, "
                   "but when the cores are shared OpenMP threads spin-wait and ran several times slower "
                   "than one; on a machine of your own use --set threads=2"),
}
PRESETS["cpu"] = (TrainConfig(**{k: v for k, (v, _) in _CPU_CHANGES.items()}),
                  {k: why for k, (_, why) in _CPU_CHANGES.items()})


def preset(name: str) -> TrainConfig:
    """The named preset (`paper`, `cpu`)."""
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}; presets: {', '.join(PRESETS)}")
    return PRESETS[name][0]


def preset_notes(name: str) -> dict[str, str]:
    """For each field a preset changes from the paper's recipe, why."""
    preset(name)
    return dict(PRESETS[name][1])


def load_config(spec: str | os.PathLike) -> TrainConfig:
    """A preset name, or a JSON file holding a TrainConfig's fields (all or some)."""
    if str(spec) in PRESETS:
        return preset(str(spec))
    path = Path(spec)
    if not path.is_file():
        raise ValueError(f"--config {spec!r} is neither a preset ({', '.join(PRESETS)}) nor a file")
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise ValueError(f"{path} is not valid JSON: {err}") from err
    if not isinstance(data, dict):
        raise ValueError(f"{path} must hold a JSON object of TrainConfig fields")
    return TrainConfig.from_dict(data)
