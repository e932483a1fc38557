"""Training: presets, overrides, the loss, AUROC, corrupted scans, checkpoints and exact resume.

The runs are tiny (a handful of real KITTI scans at coarse voxels) so the whole file stays fast.
"""

from __future__ import annotations

import copy
import json
import math
import shutil
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch
from scipy.stats import mannwhitneyu

from lidarnav.cli import main
from lidarnav.data.cache import SampleCache, collate
from lidarnav.data.drive import MANEUVERS
from lidarnav.data.faults import ScanFaultConfig, corrupt_scan
from lidarnav.data.labels import LabelConfig
from lidarnav.data.prepare import PrepareConfig, prepare
from lidarnav.data.routemap import MapConfig
from lidarnav.models.checkpoint import FORMAT_VERSION, load_policy, read_checkpoint, save_checkpoint
from lidarnav.models.evidential import NIG
from lidarnav.models.heads import PolicyOutput
from lidarnav.train.distributed import DistContext
from lidarnav.train.config import TrainConfig, load_config, preset, preset_notes
from lidarnav.train.sampling import FrameSampler, open_samples
from lidarnav.train.trainer import BEST_FILE, HISTORY_FILE, RESUME_FILE, SWA_FILE, Trainer, policy_loss, run_policy
from lidarnav.train.validation import auroc

from test_dataset import make_drive  # real KITTI scans with real OXTS as a drive

VOXEL = 2.0  # coarse, for speed: the runs test the machinery, not the driving
TINY = TrainConfig(voxel_size=VOXEL, epochs=2, batch_size=4, lr=1e-3, max_samples=8, val_max_samples=6,
                   val_batch_size=6, workers=0, hidden=(32,), seed=3)


@pytest.fixture(scope="module")
def caches(tmp_path_factory):
    root = tmp_path_factory.mktemp("train")
    config = PrepareConfig(voxel_size=VOXEL, shard_size=8, labels=LabelConfig(k=4), map=MapConfig(size=32, extent=80.0))
    train = prepare([make_drive(root / "drive_a", with_map=True, n=24)], root / "train", config)
    val = prepare([make_drive(root / "drive_b", with_map=True, n=16)], root / "val", config)
    assert train["samples"] > 8 and val["samples"] > 6
    return root / "train", root / "val"


# ---------------------------------------------------------------------------- configuration


def test_paper_preset_is_the_papers_recipe():
    c = preset("paper")
    assert (c.betas, c.weight_decay, c.lr, c.batch_size, c.epochs, c.voxel_size) == ((0.9, 0.999), 1e-4, 3e-3, 64, 250, 0.2)
    assert (c.l1_weight, c.sigma, c.head, c.backbone, c.rotation_aug) == (1000.0, 1 / 15, "hybrid", "fastlidarnet", True)
    cpu = preset("cpu")
    notes = preset_notes("cpu")
    changed = {k for k, v in cpu.to_dict().items() if v != c.to_dict()[k]}
    assert changed == set(notes) and cpu.voxel_size == 0.4  # every change from the paper says why


def test_overrides_parse_types_and_refuse_nonsense(tmp_path):
    c = preset("paper").with_overrides(["lr=1e-3", "epochs=5", "map=false", "head=deterministic",
                                        "hidden=64,32", "val_faults=[\"blackout\"]", "voxel_size=1"])
    assert (c.lr, c.epochs, c.map, c.head, c.hidden, c.val_faults, c.voxel_size) == \
        (1e-3, 5, False, "deterministic", (64, 32), ("blackout",), 1.0)
    assert c.train_maneuvers == ("lane_stable",)  # LiDAR-only trains on lane-stable frames
    assert preset("paper").train_maneuvers is None
    for bad in (["lr"], ["nope=1"], ["epochs=two"], ["head=big"], ["lr=-1"], ["val_faults=frozen"], ["map=maybe"]):
        with pytest.raises(ValueError):
            preset("paper").with_overrides(bad)
    path = tmp_path / "c.json"
    path.write_text(json.dumps(c.to_dict()))
    assert load_config(path) == c
    path.write_text('{"epochs": 3, "lr": 0.01}')
    assert load_config(path) == TrainConfig(epochs=3, lr=0.01)
    for text in ("[1, 2]", '{"learning_rate": 1}', "{not json"):
        path.write_text(text)
        with pytest.raises(ValueError):
            load_config(path)


# ---------------------------------------------------------------------------- pieces


def test_auroc_equals_mann_whitney_and_a_hand_count():
    # positives 3, 2, 2 against negatives 1, 2: pairs won 2 + 1 + 1, ties 0 + 1 + 1 -> (4 + 1) / 6
    assert auroc([3.0, 2.0, 2.0], [1.0, 2.0]) == pytest.approx(5 / 6)
    rng = np.random.default_rng(0)
    pos, neg = rng.normal(0.5, 1, 300).round(1), rng.normal(0, 1, 200).round(1)  # many ties
    u = mannwhitneyu(pos, neg, alternative="two-sided").statistic
    assert auroc(pos, neg) == pytest.approx(u / (300 * 200), abs=1e-12)
    assert auroc([5.0], [1.0, 2.0]) == 1.0 and auroc([0.0], [1.0]) == 0.0
    with pytest.raises(ValueError):
        auroc([], [1.0])
    with pytest.raises(ValueError):
        auroc([np.nan], [1.0])


def test_deterministic_loss_by_hand_and_hybrid_loss_used():
    cfg = TrainConfig()
    y = torch.tensor([[0.0, 1 / 15]])
    x = torch.tensor([[0.001, 1 / 15 + 0.002]])
    expected = 1000 * (0.001 * 2.0 + 0.002 * (1 + math.exp(-0.5)))
    assert policy_loss(PolicyOutput(x, None), y, cfg).item() == pytest.approx(expected, rel=1e-5)
    one = torch.ones_like(x)
    nig = NIG(x.clone(), one, 2 * one, one)
    hybrid = policy_loss(PolicyOutput(x, nig), y, cfg).item()
    nll_only = policy_loss(PolicyOutput(x, nig), y, TrainConfig(l1_weight=0.0, reg_weight=0.0)).item()
    assert hybrid > expected and nll_only != 0.0
    with pytest.raises(ValueError):
        policy_loss(PolicyOutput(x[:, :1], None), y, cfg)


def test_corrupted_scans():
    rng = np.random.default_rng(1)
    n = 4000
    r, az = rng.uniform(4, 40, n), rng.uniform(-math.pi, math.pi, n)
    scan = np.stack([r * np.cos(az), r * np.sin(az), rng.uniform(-1.5, 1, n), rng.uniform(0, 1, n)], 1).astype(np.float32)
    assert corrupt_scan(scan, "blackout", rng).shape == (0, 4)
    # sector: a 90 degree wedge is gone and nothing else; its centre is the first draw of the generator
    centre = np.random.default_rng(7).uniform(-math.pi, math.pi)
    kept = corrupt_scan(scan, "sector", np.random.default_rng(7))
    off = np.degrees(np.abs(np.angle(np.exp(1j * (az - centre)))))
    assert len(kept) == int((off > 45).sum()) and len(kept) < 0.8 * n
    np.testing.assert_array_equal(kept, scan[off > 45])
    # noise: ranges move by N(0, 0.5) along the ray, plus 20 % clutter within 30 m
    noisy = corrupt_scan(scan, "noise", rng, ScanFaultConfig(noise_std=0.5))
    assert len(noisy) == n + round(0.2 * n)
    dr = np.linalg.norm(noisy[:n, :3], axis=1) - np.linalg.norm(scan[:, :3], axis=1)
    assert abs(dr.std() - 0.5) < 0.03 and abs(dr.mean()) < 0.03
    assert np.linalg.norm(noisy[n:, :2], axis=1).max() <= 30.0
    with pytest.raises(ValueError):
        corrupt_scan(scan, "frozen", rng)
    with pytest.raises(ValueError):
        corrupt_scan(scan[:, :3], "noise", rng)


# ---------------------------------------------------------------------------- runs


def _weights(path: Path) -> dict:
    return read_checkpoint(path)["state_dict"]


def test_command_line_run_then_validation_figures_recomputed(caches, tmp_path):
    train, val = caches
    run = tmp_path / "run"
    overrides = [f"{k}={json.dumps(v)}" for k, v in TINY.to_dict().items()]
    assert main(["train", "--config", "paper", "--data", str(train), "--val", str(val), "--out", str(run),
                 "--set", *overrides]) == 0
    history = json.loads((run / HISTORY_FILE).read_text())
    assert [h["epoch"] for h in history] == [1, 2]
    last = history[-1]
    assert len(last["val_mae"]) == 4 and last["val_frames"] == 6 and math.isfinite(last["val_nll"])
    for key in ("val_auroc", "val_auroc_blackout", "val_auroc_noise", "val_auroc_sector"):
        assert 0.0 <= last[key] <= 1.0
    assert list((run / "tb").iterdir())  # TensorBoard event file
    saved = json.loads((run / "config.json").read_text())
    assert saved["config"] == TINY.to_dict() and saved["base"] == "paper"

    # the best checkpoint loads for deployment and reproduces its epoch's validation MAE
    policy, record = load_policy(run / BEST_FILE)
    assert record["format_version"] == FORMAT_VERSION and record["code_version"].startswith("0.")
    assert record["prepare_config"]["voxel_size"] == VOXEL and record["train_config"] == TINY.to_dict()
    best = min(history, key=lambda h: h["val_mae_mean"])
    assert record["metrics"]["epoch"] == best["epoch"]
    data = SampleCache(val)
    pick = np.unique(np.linspace(0, len(data) - 1, 6).round().astype(int))
    batch = collate([data[int(i)] for i in pick])
    with torch.no_grad():
        x = policy(batch["lidar"], batch["map"]).x
    assert (x - batch["y"]).abs().mean().item() == pytest.approx(best["val_mae_mean"], rel=1e-5)


def test_killed_and_resumed_run_ends_with_the_same_weights(caches, tmp_path):
    train, val = caches
    config = TINY.with_overrides(["epochs=2", "map=false", "head=deterministic", "max_samples=6"])
    Trainer(config, [train], [val], tmp_path / "a", progress=False).fit()
    first = Trainer(config, [train], [val], tmp_path / "b", progress=False)
    assert first.lr_at(0) == config.lr and first.lr_at(first.total_steps // 2) == pytest.approx(config.lr / 2)
    first.fit(max_epochs=1)
    del first  # "killed" after epoch 1; a half-written file is left over
    (tmp_path / "b" / f".{RESUME_FILE}.tmp").write_bytes(b"half a checkpo")
    record = read_checkpoint(tmp_path / "b" / RESUME_FILE)  # written before swa_epochs existed:
    del record["train_config"]["swa_epochs"], record["train_config"]["swa_lr"]
    save_checkpoint(record, tmp_path / "b" / RESUME_FILE)
    resumed = Trainer(config, [train], [val], tmp_path / "b", progress=False)
    assert resumed.epoch == 1
    resumed.fit()
    a, b = _weights(tmp_path / "a" / RESUME_FILE), _weights(tmp_path / "b" / RESUME_FILE)
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    # and the weights did change in training
    fresh = Trainer(config.with_overrides(["epochs=1"]), [train], [val], tmp_path / "c", progress=False)
    assert not all(torch.equal(v, a[k]) for k, v in fresh.policy.state_dict().items())
    with pytest.raises(ValueError, match="other settings"):
        Trainer(config.with_overrides(["lr=0.5"]), [train], [val], tmp_path / "b", progress=False)


def test_swa_averages_the_last_epochs_and_recomputes_batchnorm(caches, tmp_path):
    train, val = caches
    config = TINY.with_overrides(["epochs=3", "swa_epochs=2", "swa_lr=2e-4", "map=false"])
    trainer = Trainer(config, [train], [val], tmp_path / "run", progress=False)
    steps = len(trainer.loader)
    assert trainer.lr_at(0) == config.lr and trainer.lr_at(steps) == config.swa_lr == trainer.lr_at(3 * steps - 1)
    assert trainer.lr_at(steps // 2) > config.swa_lr
    ends = []
    for _ in range(3):  # epoch by epoch, resumed each time: the running mean survives a restart
        trainer = Trainer(config, [train], [val], tmp_path / "run", progress=False)
        trainer.fit(max_epochs=1)
        ends.append({k: v.clone() for k, v in trainer.policy.state_dict().items()})
    policy, record = load_policy(tmp_path / "run" / SWA_FILE)
    assert record["metrics"]["averaged_epochs"] == 2 and math.isfinite(record["metrics"]["val_mae_mean"])
    swa = policy.state_dict()
    params = dict(trainer.policy.named_parameters())
    assert all(torch.allclose(swa[k], (ends[1][k] + ends[2][k]) / 2, atol=1e-7) for k in params)
    assert not any(torch.equal(swa[k], ends[2][k]) for k in params if "weight" in k)

    # the running statistics are the plain mean over one pass of training frames with the mean
    # weights: each batch's feature mean at the first batch norm, taken by a hook
    probe = copy.deepcopy(policy).train()  # train mode, as eval mode folds the norm into its conv
    name, norm = next((n, m) for n, m in probe.named_modules() if isinstance(m, torch.nn.modules.batchnorm._BatchNorm))
    seen = []
    norm.register_forward_hook(lambda m, inputs, out: seen.append(inputs[0].feats.mean(0)))
    trainer.sampler.set_epoch(3)
    for cache in trainer.train_caches:
        cache.set_epoch(3)
    with torch.no_grad():
        for batch in trainer.loader:
            run_policy(probe, batch, config.map, torch.device("cpu"))
    assert len(seen) == steps
    assert torch.allclose(swa[f"{name}.running_mean"], torch.stack(seen).mean(0), atol=1e-5)
    assert not torch.allclose(swa[f"{name}.running_mean"], (ends[1][f"{name}.running_mean"] + ends[2][f"{name}.running_mean"]) / 2)
    with pytest.raises(ValueError, match="swa_epochs"):
        TINY.with_overrides(["swa_epochs=3"])  # more than epochs, and no swa_lr


def test_fine_tuning_starts_from_the_init_checkpoint(caches, tmp_path):
    train, val = caches
    config = TINY.with_overrides(["epochs=1", "map=false"])
    Trainer(config, [train], [val], tmp_path / "base", progress=False).fit()
    start = _weights(tmp_path / "base" / BEST_FILE)
    tuned = Trainer(config.with_overrides([f"init={tmp_path / 'base' / BEST_FILE}", "max_yaw_deg=30", "return_m=12", "seed=4",
                                                                       "map_shift_m=0.5", "map_yaw_deg=1"]),
                    [train], [val], tmp_path / "tuned", progress=False)
    assert all(torch.equal(v, start[k]) for k, v in tuned.policy.state_dict().items())
    assert all(c.augmenter.config.max_yaw == pytest.approx(math.radians(30)) for c in tuned.train_caches)
    assert all(c.augmenter.config.return_distance == 12.0 for c in tuned.train_caches)
    assert all(c.augmenter.config.map_shift_std == 0.5 for c in tuned.train_caches)
    assert all(c.augmenter.config.map_rotation_std == pytest.approx(math.radians(1)) for c in tuned.train_caches)
    with pytest.raises(ValueError, match="another policy .*head: hybrid there, deterministic here\\)"):
        Trainer(config.with_overrides([f"init={tmp_path / 'base' / BEST_FILE}", "head=deterministic"]),
                [train], [val], tmp_path / "other", progress=False)
    with pytest.raises(ValueError, match="max_yaw_deg"):
        config.with_overrides(["max_yaw_deg=-1"])
    with pytest.raises(ValueError, match="return_m"):
        config.with_overrides(["return_m=0"])
    with pytest.raises(ValueError, match="map_shift_m"):
        config.with_overrides(["map_shift_m=-1"])


def test_init_encoder_starts_the_lidar_encoder_alone_from_a_trained_policy(caches, tmp_path):
    train, val = caches
    config = TINY.with_overrides(["epochs=1"])
    Trainer(config, [train], [val], tmp_path / "base", progress=False).fit()
    base = _weights(tmp_path / "base" / BEST_FILE)
    untrained = Trainer(config, [train], [val], tmp_path / "fresh", progress=False).policy.state_dict()
    started = Trainer(config.with_overrides([f"init_encoder={tmp_path / 'base' / BEST_FILE}"]), [train], [val],
                      tmp_path / "started", progress=False).policy.state_dict()
    for key, value in started.items():  # the encoder is the trained one, the rest as a fresh run builds it
        assert torch.equal(value, base[key] if key.startswith("encoder.") else untrained[key]), key
    assert not all(torch.equal(base[k], untrained[k]) for k in base if k.startswith("encoder."))
    with pytest.raises(ValueError, match="another encoder"):
        Trainer(config.with_overrides([f"init_encoder={tmp_path / 'base' / BEST_FILE}", "backbone=pointnet"]),
                [train], [val], tmp_path / "other", progress=False)
    with pytest.raises(ValueError, match="exclude each other"):
        config.with_overrides([f"init={tmp_path / 'base' / BEST_FILE}", f"init_encoder={tmp_path / 'base' / BEST_FILE}"])


def test_map_coords_fine_tune_from_a_map_policy_without_them_starts_as_the_same_function(caches, tmp_path):
    train, val = caches
    config = TINY.with_overrides(["epochs=1"])
    Trainer(config, [train], [val], tmp_path / "base", progress=False).fit()
    base, _ = load_policy(tmp_path / "base" / BEST_FILE)
    widened = Trainer(config.with_overrides([f"init={tmp_path / 'base' / BEST_FILE}", "map_coords=true"]),
                      [train], [val], tmp_path / "coords", progress=False)
    policy = widened.policy.eval()
    assert policy.config.map_coords and policy.map_encoder.convs[0].in_channels == 4
    batch = collate([widened.val_set[i] for i in range(4)])
    lidar, image = batch["lidar"], batch["map"]
    with torch.no_grad():
        before, after = base(lidar, image), policy(lidar, image)
        assert torch.allclose(before.x, after.x, atol=1e-6) and torch.allclose(before.nig.nu, after.nig.nu, atol=1e-6)
        policy.map_encoder.convs[0].weight[:, 2:] += 0.5  # the coordinate channels do reach the output
        assert not torch.allclose(policy(lidar, image).x, before.x, atol=1e-6)
    with pytest.raises(ValueError, match="need a policy with a map"):
        Trainer(config.with_overrides(["map=false", "map_coords=true"]), [train], [val], tmp_path / "x", progress=False)


def test_route_points_fine_tune_from_a_map_policy_without_them_starts_as_the_same_function(caches, tmp_path):
    train, val = caches
    config = TINY.with_overrides(["epochs=1"])
    Trainer(config, [train], [val], tmp_path / "base", progress=False).fit()
    base, _ = load_policy(tmp_path / "base" / BEST_FILE)
    stored = PrepareConfig.from_json(json.loads((train / "cache.json").read_text()))
    with_points = replace(stored, map=replace(stored.map, route_points=5))
    routed = []
    for drive, cache in (("drive_a", train), ("drive_b", val)):  # the same samples with route points
        prepare([train.parent / drive], tmp_path / cache.name, with_points, maps_from=cache)
        routed.append(tmp_path / cache.name)
    widened = Trainer(config.with_overrides([f"init={tmp_path / 'base' / BEST_FILE}"]), routed[:1], routed[1:],
                      tmp_path / "route", progress=False)
    policy = widened.policy.eval()
    assert policy.config.route_points == 5 and policy.head.hidden[0].in_features == base.head.hidden[0].in_features + 64
    batch = collate([widened.val_set[i] for i in range(4)])
    lidar, image, route = batch["lidar"], batch["map"], batch["route"]
    assert route.shape == (4, 5, 2) and route.abs().max() > 1.0
    with torch.no_grad():
        before, after = base(lidar, image), policy(lidar, image, route)
        assert torch.allclose(before.x, after.x, atol=1e-6) and torch.allclose(before.nig.nu, after.nig.nu, atol=1e-6)
        policy.head.hidden[0].weight[:, -64:] += 0.5  # the route points do reach the output
        assert not torch.allclose(policy(lidar, image, route).x, before.x, atol=1e-6)
        with pytest.raises(ValueError, match="takes the route ahead"):
            policy(lidar, image)
        with pytest.raises(ValueError, match="takes no route points"):
            base(lidar, image, route)
    widened.fit()  # and it trains
    trained, record = load_policy(tmp_path / "route" / BEST_FILE)
    assert trained.config.route_points == 5 and record["prepare_config"]["map"]["route_points"] == 5


def test_turn_share_oversamples_turn_frames(caches, tmp_path):
    train, _ = caches
    turned = tmp_path / "turned"
    shutil.copytree(train, turned)
    for shard in sorted((turned / "shards").iterdir()):  # every fourth frame becomes a turn
        codes = np.load(shard / "maneuver.npy")
        codes[::4] = MANEUVERS.index("turn")
        np.save(shard / "maneuver.npy", codes)
    codes = SampleCache(turned).maneuver_codes
    turns = np.flatnonzero(codes == MANEUVERS.index("turn"))
    assert 0 < len(turns) < len(codes) / 2
    config = TINY.with_overrides(["turn_share=0.5", "max_samples=6"])
    _, _, _, sampler = open_samples([turned], config, None, config.max_samples, config.turn_share)
    picked = sampler.frames(0)
    assert len(picked) == 6 and np.array_equal(picked, np.unique(picked))
    others = np.setdiff1d(np.arange(len(codes)), turns)
    for group in (turns, others):  # 3 of each, the first, the last and the one half way
        assert np.array_equal(picked[np.isin(picked, group)], group[[0, round((len(group) - 1) / 2), -1]])
    seen = set()
    for epoch in range(1, 40):  # later epochs: 3 + 3 other frames of each group, until all were read
        frames = sampler.frames(epoch)
        assert len(frames) == 6 and np.isin(frames, turns).sum() == 3
        seen |= set(frames.tolist())
    assert not np.array_equal(sampler.frames(1), picked) and seen == set(range(len(codes)))
    fixed = open_samples([turned], config.with_overrides(["resample=false"]), None, 6, 0.5)[3]
    assert all(np.array_equal(fixed.frames(epoch), picked) for epoch in range(5))
    # two processes split an epoch's shuffled frames between them
    ranks = [FrameSampler(sampler.groups, sampler.counts, seed=3, rank=r, world_size=2) for r in (0, 1)]
    for r in ranks:
        r.set_epoch(2)
    shares = [list(r) for r in ranks]
    assert [len(x) for x in shares] == [3, 3] and sorted(shares[0] + shares[1]) == sampler.frames(2).tolist()
    with pytest.raises(ValueError, match="turn_share"):
        TINY.with_overrides(["turn_share=0.5", "max_samples=0"])


def test_bad_inputs(caches, tmp_path):
    train, val = caches
    with pytest.raises(ValueError, match="voxels"):
        Trainer(TINY.with_overrides(["voxel_size=0.2"]), [train], [val], tmp_path / "r", progress=False)
    with pytest.raises(ValueError, match="not a sample cache"):
        Trainer(TINY, [tmp_path], [val], tmp_path / "r", progress=False)
    with pytest.raises(ValueError, match="divide"):
        Trainer(TINY.with_overrides(["batch_size=3"]), [train], [val], tmp_path / "r", progress=False,
                ctx=DistContext(world_size=2))
    good = tmp_path / "ok.pt"
    save_checkpoint({"format": "lidarnav-policy", "format_version": FORMAT_VERSION + 1}, good)
    with pytest.raises(ValueError, match="format version"):
        read_checkpoint(good)
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"\x80\x02 truncated")
    with pytest.raises(ValueError, match="not a readable"):
        read_checkpoint(bad)
