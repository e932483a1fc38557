"""Training: sample caches in, a validated policy checkpoint out (`lidarnav train`).

    lidarnav train --config cpu --data TRAIN_CACHE... --val VAL_CACHE... --out RUN [--set lr=1e-3 ...]

Each epoch draws its frames and their order (sampling.FrameSampler, seeded by (seed, epoch)) and new
augmentations (SampleCache seeded by (seed, epoch, index)); afterwards the policy is validated on held-out
drives: MAE per lookahead, loss, NIG NLL, and how well the variance flags corrupted scans (AUROC
of the mean epistemic variance on a corrupted copy of every validation frame against the clean
frames, per failure kind and over all: `train.validation`). RUN holds:

    last.pt        the whole state (weights, optimizer, epoch, history), rewritten each epoch;
                   a rerun with the same --out resumes from it and ends with the same weights
                   as a run never stopped
    best.pt        the policy of the epoch with the lowest validation MAE (what deployment loads)
    swa.pt         with swa_epochs: the mean of the weights after each of the last swa_epochs
                   epochs, batch-norm statistics recomputed on training frames, validated
    history.json   the validation figures of every epoch;  config.json  the run's settings
    tb/            TensorBoard logs (train loss, lr, scans/s; validation figures)

All files are written atomically. Both checkpoints read back with `lidarnav.models.checkpoint`.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import time
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset, Subset
from tqdm import tqdm

from lidarnav.data.augment import AugmentConfig
from lidarnav.data.cache import collate
from lidarnav.data.prepare import PrepareConfig
from lidarnav.files import write_json
from lidarnav.models.checkpoint import code_version, policy_record, read_checkpoint, save_checkpoint
from lidarnav.models.evidential import NIG, epistemic_var, hybrid_loss, nig_nll
from lidarnav.models.heads import PolicyOutput
from lidarnav.models.policy import Policy, PolicyConfig
from lidarnav.train import distributed
from lidarnav.train.config import PRESETS, TrainConfig, load_config, preset_notes
from lidarnav.train.memory import TRIM_EVERY, release_freed_memory
from lidarnav.train.sampling import open_samples
from lidarnav.train.validation import CorruptedScans, auroc

RESUME_FILE = "last.pt"
BEST_FILE = "best.pt"
SWA_FILE = "swa.pt"
HISTORY_FILE = "history.json"
CONFIG_FILE = "config.json"
# settings that do not change what is computed: a resumed run may change them
_MACHINERY = {"workers", "threads", "log_every"}


def _run_settings(config: TrainConfig) -> dict:
    """The settings a resumed run must share with the run it continues."""
    return {k: v for k, v in config.to_dict().items() if k not in _MACHINERY}


# ---------------------------------------------------------------------------- pieces


def policy_loss(out: PolicyOutput, y: torch.Tensor, config: TrainConfig) -> torch.Tensor:
    """The paper's hybrid loss, or for a deterministic head its L1 term alone (same per-frame weight)."""
    if out.nig is not None:
        return hybrid_loss(out.x, out.nig, y, l1_weight=config.l1_weight, nll_weight=config.nll_weight,
                           reg_weight=config.reg_weight, sigma=config.sigma)
    if out.x.shape != y.shape:
        raise ValueError(f"predictions {tuple(out.x.shape)} and labels {tuple(y.shape)} differ in shape")
    weight = 1.0 + torch.exp(-y ** 2 / (2.0 * config.sigma ** 2))
    return (config.l1_weight * (out.x - y).abs() * weight).sum(1).mean()


def run_policy(model: torch.nn.Module, batch: dict, uses_map: bool, device: torch.device) -> PolicyOutput:
    """The model's output on a collated batch (the route map, and the route points where the
    samples have them, passed only to map policies)."""
    lidar = batch["lidar"].to(device)
    if not uses_map:
        return model(lidar, None)
    if "map" not in batch:
        raise ValueError("the policy takes route maps but the samples have none (drives without map.osm/route.json)")
    if "route" not in batch:
        return model(lidar, batch["map"].to(device))
    return model(lidar, batch["map"].to(device), batch["route"].to(device))


@torch.no_grad()
def predict(policy: torch.nn.Module, dataset: Dataset, uses_map: bool, batch_size: int, workers: int = 0,
            device: torch.device = torch.device("cpu")) -> tuple[PolicyOutput, torch.Tensor]:
    """The policy's output on every sample of `dataset`, in order (on the CPU), and the labels y [N, K]."""
    loader = DataLoader(dataset, batch_size=batch_size, shuffle=False, collate_fn=collate, num_workers=workers)
    xs, nigs, ys = [], [], []
    for batch in loader:
        out = run_policy(policy, batch, uses_map, device)
        xs.append(out.x.cpu())
        ys.append(batch["y"])
        if out.nig is not None:
            nigs.append([part.cpu() for part in out.nig])
    nig = NIG(*(torch.cat(part) for part in zip(*nigs))) if nigs else None
    return PolicyOutput(torch.cat(xs), nig), torch.cat(ys)


def policy_config(config: TrainConfig, prepare: PrepareConfig) -> PolicyConfig:
    """The policy a run trains: the config's kind, K and spacing of the cache's labels, and the
    route points of its maps (a map policy reads them where the cache has them)."""
    return PolicyConfig(backbone=config.backbone, map=config.map, head=config.head, k=prepare.labels.k,
                        spacing=prepare.labels.spacing, hidden=config.hidden,
                        max_points=config.max_points, map_coords=config.map_coords, map_grid=config.map_grid,
                        route_points=prepare.map.route_points if config.map else 0)


# ---------------------------------------------------------------------------- the trainer


def _shown(metrics: dict) -> dict:
    """The scalar figures of an epoch's metrics, rounded for the log line."""
    return {k: round(v, 6) for k, v in metrics.items() if isinstance(v, float)}


class Trainer:
    """One training run into folder `out` (see the module docstring); resumes from out/last.pt."""

    def __init__(self, config: TrainConfig, data: Sequence[str | os.PathLike], val: Sequence[str | os.PathLike],
                 out: str | os.PathLike, ctx: distributed.DistContext = distributed.DistContext(),
                 progress: bool = True) -> None:
        if config.batch_size % ctx.world_size:
            raise ValueError(f"batch_size {config.batch_size} must divide among {ctx.world_size} processes")
        if config.threads:
            torch.set_num_threads(config.threads)
        self.config, self.out, self.ctx, self.progress = config, Path(out), ctx, progress
        code_version()  # read now: checkpoints name the code this process started with, wherever HEAD moves
        augment = None
        if config.augment:
            augment = AugmentConfig(max_yaw=math.radians(config.max_yaw_deg) if config.rotation_aug else 0.0,
                                    max_shift=config.max_shift_m, return_distance=config.return_m,
                                    map_shift_std=config.map_shift_m, map_rotation_std=math.radians(config.map_yaw_deg),
                                    route_stroke_drop_p=config.route_stroke_drop)
        self.train_set, self.train_caches, self.prepare, self.sampler = open_samples(
            data, config, augment, config.max_samples, config.turn_share, ctx.rank, ctx.world_size)
        val_set, self.val_caches, val_prepare, val_frames = open_samples(val, config, None, config.val_max_samples)
        self.val_set = Subset(val_set, val_frames.frames(0).tolist())
        if val_prepare != self.prepare:
            raise ValueError("the validation caches were prepared with other settings than the training caches")
        torch.manual_seed(config.seed)
        self.policy = Policy(policy_config(config, self.prepare))
        if config.init:
            self._start_from(config.init)
        if config.init_encoder:
            self._start_encoder_from(config.init_encoder)
        self.model = distributed.wrap(self.policy, ctx)
        self.optimizer = torch.optim.Adam(self.model.parameters(), lr=config.lr, betas=config.betas,
                                          weight_decay=config.weight_decay)
        self.loader = DataLoader(self.train_set, batch_size=config.batch_size // ctx.world_size, sampler=self.sampler,
                                 collate_fn=collate, num_workers=config.workers)
        self.total_steps = config.epochs * len(self.loader)
        self.epoch = self.step = 0
        self.history: list[dict] = []
        self.best_mae = math.inf
        self.swa = torch.optim.swa_utils.AveragedModel(self.policy) if config.swa_epochs else None
        self._resume()

    # -- state

    def _record(self, **extra) -> dict:
        return policy_record(self.policy, self.prepare.to_json(), self.config.to_dict(), **extra)

    def save(self) -> None:
        """Write the resume file (rank 0)."""
        swa = {} if self.swa is None else {"swa": self.swa.state_dict()}
        save_checkpoint(self._record(epoch=self.epoch, step=self.step, optimizer=self.optimizer.state_dict(),
                                     history=self.history, best_mae=self.best_mae, rng=torch.get_rng_state(), **swa),
                        self.out / RESUME_FILE)

    def _start_from(self, path: str) -> None:
        """Load a trained policy's weights (config.init); its policy must be this run's, or the same
        without the map encoder's coordinate channels or the route points, whose inputs then start
        with zero weights (the run starts from the init's function)."""
        record = read_checkpoint(path)
        init, state = PolicyConfig.from_dict(record["policy_config"]), record["state_dict"]
        mine = self.policy.config
        widened = replace(init, map_coords=init.map_coords or mine.map_coords, route_points=init.route_points or mine.route_points)
        if widened == mine and init != mine:
            if mine.map_coords and not init.map_coords:
                state = self.policy.map_encoder.widen_for_coords(state, "map_encoder.")
            if mine.route_points and not init.route_points:
                state = self.policy.widen_for_route(state)
        elif init != mine:
            theirs, ours = init.to_dict(), mine.to_dict()
            differ = ", ".join(f"{k}: {theirs[k]} there, {ours[k]} here" for k in ours if theirs[k] != ours[k])
            raise ValueError(f"init checkpoint {path} holds another policy than this run trains ({differ}); "
                             "set the run's fields to the checkpoint's")
        self.policy.load_state_dict(state)

    def _start_encoder_from(self, path: str) -> None:
        """Load a trained policy's LiDAR encoder (config.init_encoder); the rest stays as built."""
        record = read_checkpoint(path)
        init, mine = PolicyConfig.from_dict(record["policy_config"]), self.policy.config
        if (init.backbone, init.in_channels, init.max_points) != (mine.backbone, mine.in_channels, mine.max_points):
            raise ValueError(f"init_encoder checkpoint {path} holds another encoder ({init.backbone}, "
                             f"{init.in_channels} channels) than this run trains ({mine.backbone}, {mine.in_channels})")
        prefix = "encoder."
        self.policy.encoder.load_state_dict({k[len(prefix):]: v for k, v in record["state_dict"].items() if k.startswith(prefix)})

    def _resume(self) -> None:
        path = self.out / RESUME_FILE
        if not path.exists():
            return
        record = read_checkpoint(path)
        # a field added since the run started reads as its default, the behaviour from before it
        stored = record.get("train_config")
        if not stored or _run_settings(TrainConfig.from_dict(stored)) != _run_settings(self.config) or \
                record.get("prepare_config") != self.prepare.to_json():
            raise ValueError(f"{self.out} holds a run with other settings or data; use a new --out to start afresh")
        self.policy.load_state_dict(record["state_dict"])
        self.optimizer.load_state_dict(record["optimizer"])
        self.epoch, self.step = int(record["epoch"]), int(record["step"])
        self.history, self.best_mae = list(record["history"]), float(record["best_mae"])
        if self.swa is not None:
            self.swa.load_state_dict(record["swa"])
        torch.set_rng_state(record["rng"])

    def _draw_frames(self) -> None:
        """The loader's frames, order and augmentations for the current epoch."""
        self.sampler.set_epoch(self.epoch)
        for cache in self.train_caches:
            cache.set_epoch(self.epoch)

    def lr_at(self, step: int) -> float:
        """Cosine decay from config.lr at step 0 to 0 after the last step; with swa_epochs, to
        swa_lr at the first averaged epoch's start, and swa_lr from there on."""
        cfg = self.config
        decay_steps = (cfg.epochs - cfg.swa_epochs) * len(self.loader)
        if step >= decay_steps:
            return cfg.swa_lr
        return cfg.swa_lr + (cfg.lr - cfg.swa_lr) * 0.5 * (1.0 + math.cos(math.pi * step / decay_steps))

    # -- loops

    def train_epoch(self, writer=None) -> float:
        """One pass over the training samples; the mean training loss of this process."""
        cfg, ctx = self.config, self.ctx
        self.model.train()
        self._draw_frames()
        bar = tqdm(self.loader, desc=f"epoch {self.epoch + 1}/{cfg.epochs}", unit="batch",
                   disable=not (self.progress and ctx.is_main), dynamic_ncols=True)
        total, count, tick = 0.0, 0, time.perf_counter()
        for batch in bar:
            lr = self.lr_at(self.step)
            for group in self.optimizer.param_groups:
                group["lr"] = lr
            loss = policy_loss(run_policy(self.model, batch, cfg.map, ctx.device), batch["y"].to(ctx.device), cfg)
            if not torch.isfinite(loss):
                raise FloatingPointError(f"training loss is {loss.item()} at step {self.step}")
            self.optimizer.zero_grad(set_to_none=True)
            loss.backward()
            if cfg.grad_clip:
                torch.nn.utils.clip_grad_norm_(self.model.parameters(), cfg.grad_clip)
            self.optimizer.step()
            self.step += 1
            if self.step % TRIM_EVERY == 0:
                release_freed_memory()
            now = time.perf_counter()
            rate = len(batch["y"]) * ctx.world_size / max(now - tick, 1e-9)  # scans/s, loading included
            tick = now
            total, count = total + loss.item(), count + 1
            bar.set_postfix(loss=f"{loss.item():.4g}", scans_s=f"{rate:.1f}", lr=f"{lr:.2g}")
            if writer is not None and self.step % cfg.log_every == 0:
                writer.add_scalar("train/loss", loss.item(), self.step)
                writer.add_scalar("train/lr", lr, self.step)
                writer.add_scalar("train/scans_per_s", rate, self.step)
        return total / max(count, 1)

    def _predict(self, policy: Policy, dataset: Dataset) -> dict[str, np.ndarray]:
        out, y = predict(policy, dataset, self.config.map, self.config.val_batch_size, self.config.workers, self.ctx.device)
        parts = {"x": out.x.numpy(), "y": y.numpy(), "loss": np.array([float(policy_loss(out, y, self.config)) * len(y)])}
        if out.nig is not None:
            parts["var"] = epistemic_var(*out.nig[1:]).numpy()
            parts["nll"] = nig_nll(y, *out.nig).numpy()
        return parts

    def validate(self, policy: Policy | None = None) -> dict:
        """Validation figures of `policy` (default the one training) on the held-out drives (see
        the module docstring)."""
        policy = self.policy if policy is None else policy
        policy.eval()
        try:
            clean = self._predict(policy, self.val_set)
            abs_err = np.abs(clean["x"] - clean["y"])
            result = {"val_mae": abs_err.mean(0).tolist(), "val_mae_mean": float(abs_err.mean()),
                      "val_loss": float(clean["loss"].sum() / len(clean["y"])), "val_frames": len(clean["y"])}
            if "var" in clean:
                result["val_nll"] = float(clean["nll"].mean())
                corrupted_set = CorruptedScans(self.val_set, self.config.val_faults, self.prepare, self.config.seed)
                corrupted = self._predict(policy, corrupted_set)
                score_clean, score_bad = clean["var"].mean(1), corrupted["var"].mean(1)
                result["val_var_clean_median"] = float(np.median(score_clean))
                result["val_var_corrupted_median"] = float(np.median(score_bad))
                result["val_auroc"] = auroc(score_bad, score_clean)
                kinds = np.array([corrupted_set.kind(i) for i in range(len(corrupted_set))])
                for kind in self.config.val_faults:
                    if (kinds == kind).any():
                        result[f"val_auroc_{kind}"] = auroc(score_bad[kinds == kind], score_clean)
                result["val_mae_corrupted"] = float(np.abs(corrupted["x"] - corrupted["y"]).mean())
            return result
        finally:
            policy.train()

    @torch.no_grad()
    def recompute_batchnorm(self, policy: Policy) -> None:
        """Batch-norm running statistics of `policy` anew: the plain mean over one pass of this
        process's next epoch of training frames (augmented as in training), as averaged weights
        need (the mean of the members' statistics is not the statistics of the mean weights)."""
        norms = [m for m in policy.modules() if isinstance(m, torch.nn.modules.batchnorm._BatchNorm)]
        momenta = [m.momentum for m in norms]
        for m in norms:
            m.reset_running_stats()
            m.momentum = None  # cumulative mean over the pass
        self._draw_frames()
        policy.train()
        for batch in tqdm(self.loader, desc="batch-norm statistics", unit="batch",
                          disable=not (self.progress and self.ctx.is_main), dynamic_ncols=True):
            run_policy(policy, batch, self.config.map, self.ctx.device)
        for m, momentum in zip(norms, momenta):
            m.momentum = momentum

    def write_swa(self) -> dict:
        """The averaged policy (swa_epochs) with recomputed batch-norm statistics, validated, to
        swa.pt; its validation figures."""
        policy = self.swa.module
        self.recompute_batchnorm(policy)
        metrics = {"epoch": self.epoch, "averaged_epochs": int(self.swa.n_averaged), **self.validate(policy)}
        save_checkpoint(policy_record(policy, self.prepare.to_json(), self.config.to_dict(), epoch=self.epoch,
                                      metrics=metrics), self.out / SWA_FILE)
        return metrics

    def fit(self, max_epochs: int | None = None) -> list[dict]:
        """Train until config.epochs, validating and checkpointing after every epoch; the history.

        `max_epochs` stops this call after that many epochs (a job in time slices); the next
        Trainer on the same folder carries on.
        """
        cfg, ctx = self.config, self.ctx
        stop = cfg.epochs if max_epochs is None else min(cfg.epochs, self.epoch + max_epochs)
        writer = None
        if ctx.is_main:
            from torch.utils.tensorboard import SummaryWriter

            self.out.mkdir(parents=True, exist_ok=True)
            writer = SummaryWriter(str(self.out / "tb"), purge_step=self.step or None)
        try:
            while self.epoch < stop:
                start = time.perf_counter()
                train_loss = self.train_epoch(writer)
                train_s = time.perf_counter() - start
                self.epoch += 1
                if self.swa is not None and self.epoch > cfg.epochs - cfg.swa_epochs:
                    self.swa.update_parameters(self.policy)
                if ctx.is_main:
                    metrics = {"epoch": self.epoch, "step": self.step, "train_loss": train_loss,
                               "train_scans_per_s": len(self.sampler) * ctx.world_size / train_s, **self.validate()}
                    self.history.append(metrics)
                    for key, value in metrics.items():
                        if isinstance(value, float) and key.startswith("val_"):
                            writer.add_scalar(key.replace("val_", "val/", 1), value, self.step)
                    tqdm.write(f"epoch {self.epoch}: {_shown(metrics)}")
                    if metrics["val_mae_mean"] < self.best_mae:
                        before = "" if math.isinf(self.best_mae) else f" < {self.best_mae:.6f} before"
                        tqdm.write(f"epoch {self.epoch} kept as {BEST_FILE}: the lowest validation MAE so far "
                                   f"({metrics['val_mae_mean']:.6f}{before})")
                        self.best_mae = metrics["val_mae_mean"]
                        save_checkpoint(self._record(epoch=self.epoch, metrics=metrics), self.out / BEST_FILE)
                    self.save()
                    write_json(self.out / HISTORY_FILE, self.history)
                if ctx.world_size > 1:
                    torch.distributed.barrier()
            if self.swa is not None and self.epoch == cfg.epochs and ctx.is_main and not (self.out / SWA_FILE).exists():
                metrics = self.write_swa()
                tqdm.write(f"swa of epochs {cfg.epochs - cfg.swa_epochs + 1}-{cfg.epochs}: {_shown(metrics)}")
        finally:
            if writer is not None:
                writer.close()
        return self.history


# ---------------------------------------------------------------------------- command line


def _train_command(args: argparse.Namespace) -> int:
    config = load_config(args.config).with_overrides(args.overrides)
    if args.print_config:
        print(json.dumps(config.to_dict(), indent=1))
        return 0
    if not (args.data and args.val and args.out):
        raise SystemExit("lidarnav train: --data, --val and --out are required")
    ctx = distributed.init_from_env(args.device)
    try:
        _train(config, args, ctx)
    finally:
        distributed.shutdown()  # after the trainer (and its DDP model) is gone, as shutdown needs
    return 0


def _train(config: TrainConfig, args: argparse.Namespace, ctx: distributed.DistContext) -> None:
    out = Path(args.out)
    if ctx.is_main:
        out.mkdir(parents=True, exist_ok=True)
        notes = preset_notes(args.config) if args.config in PRESETS else {}
        write_json(out / CONFIG_FILE, {"config": config.to_dict(), "base": str(args.config),
                                        "overrides": list(args.overrides), "differs_from_paper": notes,
                                        "data": [str(p) for p in args.data], "val": [str(p) for p in args.val]})
    trainer = Trainer(config, args.data, args.val, out, ctx)
    if ctx.is_main:
        start = f"resuming after epoch {trainer.epoch}" if trainer.epoch else "starting"
        print(f"{len(trainer.sampler) * trainer.ctx.world_size} training frames an epoch (of {len(trainer.train_set)}) and {len(trainer.val_set)} validation frames, "
              f"{sum(p.numel() for p in trainer.policy.parameters())} parameters; {start}")
    history = trainer.fit()
    if ctx.is_main and history:
        print(f"best validation MAE {trainer.best_mae:.6f} 1/m; policy in {out / BEST_FILE}")


def add_train(sub: argparse._SubParsersAction) -> None:
    """The `lidarnav train` sub-command."""
    cpu = "\n".join(f"  {k}={getattr(PRESETS['cpu'][0], k)}: {why}" for k, why in preset_notes("cpu").items())
    p = sub.add_parser("train", help="train a policy on sample caches",
                       formatter_class=argparse.RawDescriptionHelpFormatter,
                       epilog=f"The cpu preset differs from the paper's recipe in:\n{cpu}\n"
                              "Variants: --set head=deterministic, map=false (LiDAR-only, lane-stable frames), "
                              "rotation_aug=false, backbone=pointnet. Multi-GPU: torchrun --nproc-per-node N "
                              "-m lidarnav.cli train ...")
    p.add_argument("--config", default="cpu", help="preset (paper, cpu) or a JSON file of settings (default %(default)s)")
    p.add_argument("--data", nargs="+", metavar="CACHE", help="training sample caches (lidarnav prepare)")
    p.add_argument("--val", nargs="+", metavar="CACHE", help="validation caches, from held-out drives")
    p.add_argument("--out", metavar="RUN", help="run folder (resumed if it holds a run)")
    p.add_argument("--set", nargs="*", default=[], dest="overrides", metavar="KEY=VALUE",
                   help="override settings, e.g. --set lr=1e-3 epochs=5")
    p.add_argument("--device", choices=("cpu", "cuda"), default=None, help="default: cuda when available")
    p.add_argument("--print-config", action="store_true", help="print the settings as JSON and exit")
    p.set_defaults(func=_train_command)
