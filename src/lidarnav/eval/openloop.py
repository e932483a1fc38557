"""`lidarnav evaluate`: a policy's predictions against the logged labels of drives or caches.

Open loop, frame by frame, on real and simulated logs alike: the policy reads each frame's scan
(and route map) as it was logged, and its predictions are compared with the frame's lookahead
labels (the curvature the car then drove, from its OXTS). A drive folder is prepared first with
the checkpoint's own cache settings (into a temporary cache); a cache is read as it is. Per source
and over all, on lane-stable and turn frames apart (junk frames are left out):

    MAE          of x_0 and of each lookahead x_k against the labels (1/m), and relative to the
                 labels' spread (MAE / standard deviation of the labels)
    reliability  the NIG's predictive (Student-t) variance against the squared error of its mean,
                 in bins of predicted variance (equal counts): calibrated where they agree
    coverage     the share of labels inside the Student-t's central p-intervals for p = 0.1..0.9,
                 and the expected calibration error ECE = mean |coverage - p|
    AUROC        of the mean epistemic variance (the fusion's weight) at telling a corrupted
                 copy of each frame from the clean frames, per corruption kind (blackout, noise,
                 sector: those a single scan can be given; a frozen scan needs the one before)

A deterministic head has no variance: its rows carry the MAE alone.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import ConcatDataset, Dataset, Subset

from lidarnav.data.cache import SampleCache
from lidarnav.data.drive import MANEUVERS
from lidarnav.data.faults import SCAN_FAULT_KINDS
from lidarnav.data.prepare import CONFIG_FILE, PrepareConfig, prepare
from lidarnav.deploy.runtime import stored_prepare
from lidarnav.eval.figures import calibration
from lidarnav.files import json_safe, write_json
from lidarnav.models.checkpoint import load_policy, resolve_checkpoint
from lidarnav.models.evidential import epistemic_var, predictive_var
from lidarnav.train.trainer import predict
from lidarnav.train.validation import CorruptedScans, auroc

GROUPS = ("lane_stable", "turn")
LEVELS = tuple(np.round(np.arange(0.1, 1.0, 0.1), 1))
VARIANCE_BINS = 5


def reliability(variance: np.ndarray, squared_error: np.ndarray, bins: int = VARIANCE_BINS) -> list[dict]:
    """Bins of equal counts by predicted variance (over every element: frames x lookaheads): each its
    count, mean predicted variance and mean squared error."""
    variance, squared_error = np.ravel(variance), np.ravel(squared_error)
    order = np.argsort(variance, kind="stable")
    return [{"n": int(len(part)), "predicted_var": float(variance[part].mean()), "squared_error": float(squared_error[part].mean())}
            for part in np.array_split(order, min(bins, len(order))) if len(part)]


def coverage(y: np.ndarray, gamma: np.ndarray, nu: np.ndarray, alpha: np.ndarray, beta: np.ndarray,
             levels=LEVELS) -> tuple[dict[float, float], float]:
    """The share of labels inside the NIG's Student-t central intervals for each level p, and the
    expected calibration error (the mean of |share - p|). The marginal of y is a Student-t with
    2 alpha degrees of freedom, location gamma and scale^2 beta (1 + nu) / (nu alpha)."""
    from scipy import stats

    scale = np.sqrt(beta * (1.0 + nu) / (nu * alpha))
    z = np.abs(y - gamma) / scale
    shares = {float(p): float((z <= stats.t.ppf(0.5 + p / 2.0, 2.0 * alpha)).mean()) for p in levels}
    return shares, float(np.mean([abs(share - p) for p, share in shares.items()]))


def frame_figures(y: np.ndarray, x: np.ndarray, nig: tuple[np.ndarray, ...] | None) -> dict:
    """MAE (per lookahead, of x_0, relative to the labels' spread) and, with the NIG, reliability and
    coverage, of frames with labels y [N, K] and predictions x [N, K]."""
    err = np.abs(x - y)
    spread = y.std(axis=0)
    out = {"frames": int(len(y)), "mae": err.mean(0).tolist(), "mae_x0": float(err[:, 0].mean()),
           "mae_mean": float(err.mean()), "label_std": spread.tolist(),
           "relative_mae": (err.mean(0) / np.where(spread > 0, spread, np.nan)).tolist()}
    if nig is not None:
        gamma, nu, alpha, beta = nig
        out["reliability"] = reliability(predictive_var(nu, alpha, beta), (gamma - y) ** 2)
        out["coverage"], out["ece"] = coverage(y, gamma, nu, alpha, beta)
    return out


def _sources(paths: list[str], prepare_config: PrepareConfig | None, tmp: Path) -> dict[str, SampleCache]:
    """name -> the samples of each source: a cache as it is, a drive prepared into `tmp`."""
    out = {}
    for path in map(Path, paths):
        if (path / CONFIG_FILE).exists():
            out[path.name] = SampleCache(path)
        elif path.is_dir():
            cache = tmp / path.name
            summary = prepare([path], cache, prepare_config or PrepareConfig())
            if summary["skipped_drives"]:
                raise ValueError(f"{path}: {summary['skipped_drives'][path.name]}")
            out[path.name] = SampleCache(cache)
        else:
            raise ValueError(f"{path} is neither a sample cache nor a drive folder")
        if len(out[path.name]) == 0:
            raise ValueError(f"{path} gives no samples (no frame with a full lookahead at speed)")
    return out


def evaluate_open_loop(checkpoint: str, paths: list[str], max_frames: int = 0, batch_size: int = 16,
                       seed: int = 0) -> dict:
    """The module docstring's figures of `checkpoint` on the drives or caches `paths`: per source
    and "all", per frame group; and the corruption AUROCs over all frames."""
    ckpt = resolve_checkpoint(checkpoint)
    policy, record = load_policy(ckpt)
    trained = stored_prepare(record)
    with tempfile.TemporaryDirectory() as tmp:
        sources = _sources(paths, trained, Path(tmp))
        for name, cache in sources.items():
            if trained is not None and cache.config.voxel_size != trained.voxel_size:
                raise ValueError(f"{name} holds {cache.config.voxel_size} m voxels; {ckpt.name} was trained on "
                                 f"{trained.voxel_size} m")
        result = {"checkpoint": ckpt.name, "sources": {}, "frames_per_source": max_frames}
        kept: list[Dataset] = []
        arrays = {"y": [], "x": [], "nig": [], "group": []}
        for name, cache in sources.items():
            rows = np.flatnonzero(np.isin(cache.maneuver_codes, [MANEUVERS.index(g) for g in GROUPS]))
            if max_frames and len(rows) > max_frames:
                rows = rows[np.linspace(0, len(rows) - 1, max_frames).round().astype(int)]
            data = Subset(cache, rows.tolist())
            out, y = predict(policy, data, policy.uses_map, batch_size)
            group = cache.maneuver_codes[rows]
            arrays["y"].append(y.numpy())
            arrays["x"].append(out.x.numpy())
            arrays["group"].append(group)
            if out.nig is not None:
                arrays["nig"].append(np.stack([part.numpy() for part in out.nig]))
            kept.append(data)
            result["sources"][name] = _by_group(arrays, -1)
        whole = {k: [np.concatenate(v, axis=1 if k == "nig" else 0)] for k, v in arrays.items() if v}
        result["all"] = _by_group(whole, 0)
        if arrays["nig"]:
            result["auroc"] = _corruption_auroc(policy, ConcatDataset(kept), whole["nig"][0], trained or PrepareConfig(),
                                                batch_size, seed)
    return result


def _by_group(arrays: dict, at: int) -> dict:
    y, x, group = arrays["y"][at], arrays["x"][at], arrays["group"][at]
    nig = arrays["nig"][at] if arrays.get("nig") else None
    out = {}
    for name in GROUPS:
        keep = group == MANEUVERS.index(name)
        if keep.any():
            out[name] = frame_figures(y[keep], x[keep], None if nig is None else tuple(nig[:, keep]))
    return out


def _corruption_auroc(policy, data: Dataset, nig: np.ndarray, config: PrepareConfig, batch_size: int, seed: int) -> dict:
    clean = epistemic_var(*nig[1:]).mean(axis=1)
    corrupted_set = CorruptedScans(data, SCAN_FAULT_KINDS, config, seed)
    out, _ = predict(policy, corrupted_set, policy.uses_map, batch_size)
    bad = epistemic_var(*out.nig[1:]).mean(1).numpy()
    kinds = np.array([corrupted_set.kind(i) for i in range(len(corrupted_set))])
    return {"all": auroc(bad, clean), **{kind: auroc(bad[kinds == kind], clean) for kind in SCAN_FAULT_KINDS
                                         if (kinds == kind).any()}}


def tables(result: dict) -> str:
    """The figures as markdown: MAE and calibration per source and frame group, then the AUROCs."""
    rows = []
    for source, groups in [*result["sources"].items(), ("all", result["all"])]:
        for group, f in groups.items():
            cov = f.get("coverage", {})
            rows.append(f"| {source} | {group} | {f['frames']} | {f['mae_x0']:.4f} | {f['mae_mean']:.4f} | "
                        f"{f['relative_mae'][0]:.2f} | " + (f"{cov[0.5]:.2f} | {cov[0.9]:.2f} | {f['ece']:.3f} |" if cov else "- | - | - |"))
    lines = [f"Open-loop figures of {result['checkpoint']} (MAE in 1/m; coverage: share of labels inside the "
             "predicted central interval; ECE over p = 0.1..0.9):", "",
             "| source | frames of | n | MAE x_0 | MAE all k | MAE x_0 / label std | coverage 50 % | coverage 90 % | ECE |",
             "|---|---|---|---|---|---|---|---|---|", *rows]
    if "auroc" in result:
        lines += ["", "Failure-frame AUROC of the mean epistemic variance (corrupted copy against clean frames): "
                  + ", ".join(f"{k} {v:.3f}" for k, v in result["auroc"].items())]
    rel = result["all"].get("lane_stable", {}).get("reliability")
    if rel:
        lines += ["", "Reliability, lane-stable frames, all sources (bins of predicted variance over every frame "
                  "and lookahead):", "", "| (frame, lookahead) pairs | predicted variance | squared error |", "|---|---|---|"]
        lines += [f"| {b['n']} | {b['predicted_var']:.3g} | {b['squared_error']:.3g} |" for b in rel]
    return "\n".join(lines)


def _command(args: argparse.Namespace) -> int:
    if args.threads:
        torch.set_num_threads(args.threads)
    try:
        result = evaluate_open_loop(args.checkpoint, args.sources, args.max_frames, args.batch_size)
    except (ValueError, FileNotFoundError) as e:
        raise SystemExit(f"lidarnav evaluate: error: {e}") from None
    print(tables(result))
    if args.json:
        write_json(Path(args.json), json_safe(result))
        print(f"figures: {args.json}")
    if args.plot:
        plot = calibration(result, Path(args.plot))
        print(f"reliability diagram: {plot}" if plot else "no reliability diagram: the head has no variance")
    return 0


def add_evaluate(sub: argparse._SubParsersAction) -> None:
    """The `lidarnav evaluate` sub-command."""
    p = sub.add_parser("evaluate", help="open-loop figures of a policy on drives or caches: MAE, calibration, failure AUROC")
    p.add_argument("sources", nargs="+", metavar="DRIVE|CACHE", help="drive folders (real or simulated) or sample caches")
    p.add_argument("--checkpoint", required=True, metavar="CKPT",
                   help="policy checkpoint: a file or a role of checkpoints/index.json (lidar, nav, ...)")
    p.add_argument("--max-frames", type=int, default=0, metavar="N",
                   help="at most N frames of each source, evenly spaced (default: all)")
    p.add_argument("--batch-size", type=int, default=16, help="frames per batch (default %(default)s)")
    p.add_argument("--threads", type=int, default=0, help="CPU threads (default: torch's)")
    p.add_argument("--json", metavar="PATH", help="also write the figures here")
    p.add_argument("--plot", metavar="FILE.png", help="also draw the reliability diagram and interval coverage here")
    p.set_defaults(func=_command)
