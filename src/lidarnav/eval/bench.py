"""Efficiency of the networks: parameters, MACs, latency on real scans, and the paper's two ablations.

`lidarnav bench` measures, per model, batch 1, voxelization included (3 m filter and 0.2 m voxels
with `data.points.prepare_points`, as the deployment runtime does): parameters, MACs, median and
minimum latency and FPS on the headline scan (KITTI odometry 000000, ~42k voxels, the paper's
operating point) and the median over a second set of scans. Then the paper's efficiency figure:
  kernel ablation   the Fast-LiDARNet on our engine against a naive engine (below);
  design ablation   the MinkowskiNet-style network against the Fast-LiDARNet, same engine.

MACs: the sparse convs' are read off their kernel maps (pairs x Cin x Cout); the dense layers'
(Linear, Conv2d, PointNet's per-point transforms) are counted from the shapes they run on
(eval.macs).

The naive engine (sparse.reference): kernel maps from a Python dict over site tuples, queried
offset by offset for every site (the CPU hash map of MinkowskiEngine 0.4), and convs as one
gather, matmul and index_add per offset. A test checks that it computes what our engine computes.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Sequence

import torch
from torch import nn
from tqdm import tqdm

from lidarnav import sparse
from lidarnav.data.drive import read_scan
from lidarnav.data.points import MIN_RANGE, VOXEL_SIZE, prepare_points
from lidarnav.eval.macs import count_macs, count_parameters
from lidarnav.files import write_json
from lidarnav.models import Policy, PolicyConfig
from lidarnav.sparse.reference import naive_engine

DATA = Path(__file__).resolve().parents[3] / ".." / "shared" / "data"
HEADLINE_SCAN = DATA / "kitti_dense_scan" / "000000.bin"
SECOND_SCANS = DATA / "kitti_raw_scans" / "velodyne_points" / "data"
TARGET_FPS = 25.0  # Fast-LiDARNet on 2 CPU cores
MAP_SIZE = 64  # px of the route image fed to "+map" models (the cache's default)


# ---- timing --------------------------------------------------------------------------------------


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def timed(fn: Callable[[], object], repeats: int, device: torch.device, warmup: int = 1) -> dict:
    """Median and min wall time (ms) of fn over `repeats` runs after `warmup` runs."""
    for _ in range(warmup):
        fn()
    _sync(device)
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        _sync(device)
        times.append((time.perf_counter() - start) * 1e3)
    return {"median_ms": statistics.median(times), "min_ms": min(times), "runs": repeats}


def to_input(points: torch.Tensor) -> sparse.SparseTensor:
    """One scan [N, 4] -> a batch of one: 3 m filter, 0.2 m voxels, collated (what deployment runs)."""
    coords, feats = prepare_points(points, VOXEL_SIZE, MIN_RANGE)
    return sparse.sparse_collate([coords], [feats])


@dataclass(frozen=True)
class ModelSpec:
    """A model of the bench: backbone kind, with the map encoder or not ("fastlidarnet+map")."""

    backbone: str
    map: bool = False

    @classmethod
    def parse(cls, text: str) -> "ModelSpec":
        name, plus, extra = text.partition("+")
        if plus and extra != "map":
            raise ValueError(f"model spec {text!r}: only '+map' may follow the backbone")
        return cls(name, bool(plus))

    @property
    def name(self) -> str:
        return self.backbone + ("+map" if self.map else "")

    def build(self, device: torch.device) -> Policy:
        torch.manual_seed(0)
        return Policy(PolicyConfig(backbone=self.backbone, map=self.map, head="hybrid")).eval().to(device)


def _runner(model: nn.Module, points: torch.Tensor, route_map: torch.Tensor | None) -> Callable[[], object]:
    def run():
        with torch.no_grad():
            return model(to_input(points), route_map) if route_map is not None else model(to_input(points))
    return run


def measure_model(spec: ModelSpec, headline: torch.Tensor, second: Sequence[tuple[str, torch.Tensor]],
                  repeats: int, device: torch.device) -> dict:
    """Params, MACs and latency of one model on the headline scan and the second set."""
    model = spec.build(device)
    route_map = torch.zeros(1, 2, MAP_SIZE, MAP_SIZE, device=device) if spec.map else None
    extra = (route_map,) if spec.map else ()
    macs = count_macs(model, to_input(headline), *extra)
    t = timed(_runner(model, headline, route_map), repeats, device)
    row = {
        "model": spec.name, "params": count_parameters(model), "encoder_params": count_parameters(model.encoder),
        "macs": macs["total"], "sparse_macs": macs["sparse"], "dense_macs": macs["dense"],
        "median_ms": t["median_ms"], "min_ms": t["min_ms"], "runs": t["runs"],
        "fps": 1e3 / t["median_ms"], "fps_best": 1e3 / t["min_ms"],
    }
    if second:
        per_scan = [timed(_runner(model, pts, route_map), max(2, repeats // 5), device)["median_ms"] for _, pts in second]
        row["second_set"] = {"scans": len(second), "median_ms": statistics.median(per_scan),
                             "min_ms": min(per_scan), "max_ms": max(per_scan)}
    return row


def kernel_ablation(headline: torch.Tensor, repeats: int, device: torch.device) -> dict:
    """Fast-LiDARNet on our engine against the naive engine: whole forward, kernel maps, convs."""
    model = ModelSpec("fastlidarnet").build(device)
    result = {}
    for name, net, runs in (("ours", model, repeats), ("naive", naive_engine(model), max(2, repeats // 5))):
        fresh = timed(_runner(net, headline, None), runs, device)
        warm_input = to_input(headline)
        with torch.no_grad():
            net(warm_input)  # builds and caches the maps of this input
            warm = timed(lambda: net(warm_input), runs, device)
        result[name] = {"forward_ms": fresh["median_ms"], "forward_min_ms": fresh["min_ms"],
                        "convs_ms": warm["median_ms"], "maps_and_voxelize_ms": fresh["median_ms"] - warm["median_ms"],
                        "runs": runs}
    result["speedup"] = result["naive"]["forward_ms"] / result["ours"]["forward_ms"]
    result["note"] = ("naive: Python-dict kernel maps queried per offset and site, one gather/matmul/index_add "
                      "per offset; a Python baseline, so its map cost is above a C++ hash map's")
    return result


def design_ablation(rows: dict[str, dict]) -> dict:
    """MinkowskiNet-style against Fast-LiDARNet from their rows: ratios of latency, MACs, params."""
    a, b = rows["minknet"], rows["fastlidarnet"]
    return {"latency_ratio": a["median_ms"] / b["median_ms"], "macs_ratio": a["macs"] / b["macs"],
            "params_ratio": a["params"] / b["params"]}


def _load(path: Path, device: torch.device) -> torch.Tensor:
    return torch.from_numpy(read_scan(path)).to(device)


def run_bench(models: Sequence[ModelSpec], headline_path: Path, second_dir: Path | None, repeats: int,
              device: torch.device, ablations: bool = True) -> dict:
    """All figures of `lidarnav bench` as one JSON-ready dict."""
    headline = _load(headline_path, device)
    second = [(p.name, _load(p, device)) for p in sorted(second_dir.glob("*.bin"))] if second_dir else []
    specs = list(models)
    if ablations:
        specs += [s for s in (ModelSpec("fastlidarnet"), ModelSpec("minknet")) if s not in specs]
    report = {
        "benchmark": "efficiency",
        "machine": {"device": str(device), "cpu_threads": torch.get_num_threads(), "cores": os.cpu_count(),
                    "torch": torch.__version__, "python": platform.python_version(),
                    "gpu": torch.cuda.get_device_name(device) if device.type == "cuda" else None},
        "headline_scan": {"file": headline_path.name, "points": len(headline), "voxels": len(to_input(headline))},
        "second_set": {"dir": second_dir.name if second_dir else None, "scans": len(second),
                       "voxels": [len(to_input(p)) for _, p in second]},
        "voxel_size_m": VOXEL_SIZE, "min_range_m": MIN_RANGE, "batch": 1,
        "note": "latency includes the range filter, voxelization and kernel maps; medians and minimums "
                "of repeated runs (shared machines are noisy)",
        "models": {},
    }
    for spec in tqdm(specs, desc="models", unit="model"):
        report["models"][spec.name] = measure_model(spec, headline, second, repeats, device)
    if ablations:
        report["kernel_ablation"] = kernel_ablation(headline, repeats, device)
        report["design_ablation"] = design_ablation(report["models"])
    fln = report["models"].get("fastlidarnet")
    if fln:
        report["target"] = {"fps": TARGET_FPS, "median_fps": fln["fps"], "met": fln["fps"] >= TARGET_FPS}
    return report


def format_report(report: dict) -> str:
    """The human-readable table of a bench report."""
    m = report["machine"]
    h = report["headline_scan"]
    lines = [f"device {m['device']}{' (' + m['gpu'] + ')' if m['gpu'] else ''}, {m['cpu_threads']} CPU threads, "
             f"batch 1, voxelization included",
             f"headline {h['file']}: {h['points']} points -> {h['voxels']} voxels",
             f"{'model':<18}{'params':>10}{'GMACs':>8}{'median ms':>11}{'min ms':>9}{'FPS':>7}{'2nd set ms':>12}"]
    for name, r in report["models"].items():
        second = f"{r['second_set']['median_ms']:.1f}" if "second_set" in r else "-"
        lines.append(f"{name:<18}{r['params'] / 1e6:>9.3f}M{r['macs'] / 1e9:>8.3f}{r['median_ms']:>11.1f}"
                     f"{r['min_ms']:>9.1f}{r['fps']:>7.1f}{second:>12}")
    k = report.get("kernel_ablation")
    if k:
        lines.append("kernel ablation (fastlidarnet): "
                     f"naive {k['naive']['forward_ms']:.0f} ms (convs {k['naive']['convs_ms']:.0f}) vs ours "
                     f"{k['ours']['forward_ms']:.1f} ms (convs {k['ours']['convs_ms']:.1f}): {k['speedup']:.1f}x")
    d = report.get("design_ablation")
    if d:
        lines.append(f"design ablation: minknet / fastlidarnet latency {d['latency_ratio']:.1f}x, "
                     f"MACs {d['macs_ratio']:.1f}x, params {d['params_ratio']:.1f}x")
    t = report.get("target")
    if t:
        lines.append(f"target fastlidarnet >= {t['fps']:.0f} FPS: {'met' if t['met'] else 'not met'} "
                     f"({t['median_fps']:.1f} FPS median)")
    return "\n".join(lines)


def _bench_command(args: argparse.Namespace) -> int:
    device = torch.device(args.device)
    if device.type == "cuda" and not torch.cuda.is_available():
        raise SystemExit("--device cuda: no CUDA device is available")
    if args.threads:
        torch.set_num_threads(args.threads)
    if not args.scan.exists():
        raise SystemExit(f"headline scan {args.scan} not found; pass --scan FILE (a KITTI .bin)")
    second = args.scans if args.scans and args.scans.is_dir() else None
    if args.scans and second is None:
        raise SystemExit(f"--scans {args.scans} is not a folder of .bin scans")
    specs = [ModelSpec.parse(s) for s in args.models.split(",") if s]
    report = run_bench(specs, args.scan, second, args.repeats, device, ablations=not args.no_ablations)
    print(format_report(report))
    if args.json:
        write_json(args.json, report, indent=2)
        print(f"wrote {args.json}")
    return 0


def add_bench(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("bench", help="params, MACs, latency and FPS of the networks on real scans; kernel and design ablations",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--models", default="fastlidarnet,pointnet,minknet,fastlidarnet+map",
                   help="comma-separated backbones (fastlidarnet, pointnet, minknet), each optionally '+map' (default %(default)s)")
    p.add_argument("--scan", type=Path, default=HEADLINE_SCAN, help="headline KITTI .bin scan (default: the repository's kitti_dense_scan/000000.bin)")
    p.add_argument("--scans", type=Path, default=SECOND_SCANS if SECOND_SCANS.is_dir() else None,
                   help="folder of .bin scans for the second set (default: kitti_raw_scans when present)")
    p.add_argument("--json", type=Path, help="write the report here (atomically)")
    p.add_argument("--device", default="cpu", help="cpu or cuda[:i] (default %(default)s)")
    p.add_argument("--threads", type=int, default=0, help="CPU threads (default: torch's)")
    p.add_argument("--repeats", type=int, default=10, help="timed runs per model on the headline scan (default %(default)s)")
    p.add_argument("--no-ablations", action="store_true", help="skip the kernel and design ablations")
    p.set_defaults(func=_bench_command)
