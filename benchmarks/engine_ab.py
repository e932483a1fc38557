"""The sparse engine against its own version at another commit, side by side in one process.

On a shared machine the same pass can take 1.5x longer from one minute to the next, so two
versions timed in separate runs cannot be compared. This loads `lidarnav.sparse` as it was at
--ref (from git) as a second package, builds the same Fast-LiDARNet-shaped stack (stem, four
blocks of two SubMConv3d, a stride-2 conv after each; BatchNorm and ReLU; same weights) on each
engine, checks that both give the same output, and times them in alternating passes on the real
KITTI scan (voxelization and kernel maps included). The headline figure is the median over the
pairs of consecutive passes of their time ratio, which a load change disturbs least.
`--ref torch-ops` compares the current engine with itself run on torch ops alone (the CUDA path,
without the native CPU code); `--maps` times the index work alone (voxels and every level's
kernel maps, compared by their row lists). `--steps` times each step of the backend interface
(sparse.backend: voxelize, keys, coarsening, submanifold map, transposed table, conv forward and
backward) on the native backend against the torch-op one, on the same inputs from the scan.

    python benchmarks/engine_ab.py --ref HEAD~3 --threads 1 --voxel-size 0.4 --json bench-results/engine_ab.json
    python benchmarks/engine_ab.py --ref torch-ops
    python benchmarks/engine_ab.py --steps --json bench-results/engine_steps.json
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from lidarnav import sparse
from lidarnav.data.drive import read_scan
from lidarnav.data.points import MIN_RANGE, VOXEL_SIZE, filter_points
from lidarnav.eval.bench import HEADLINE_SCAN
from lidarnav.files import write_json

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = "src/lidarnav/sparse"


def engine_at(rev: str, folder: Path):
    """lidarnav.sparse as it was at git revision `rev`, imported as a package of its own."""
    git = ["git", "-C", str(ROOT)]
    files = subprocess.run(git + ["ls-tree", "--name-only", f"{rev}:{PACKAGE}"], check=True,
                           capture_output=True, text=True).stdout.split()
    if "__init__.py" not in files:
        raise SystemExit(f"{rev} has no {PACKAGE} package")
    package = folder / "ref_sparse"
    package.mkdir()
    for name in files:
        if name.endswith((".py", ".cpp")):
            text = subprocess.run(git + ["show", f"{rev}:{PACKAGE}/{name}"], check=True,
                                  capture_output=True, text=True).stdout
            (package / name).write_text(text)
    sys.path.insert(0, str(folder))
    return importlib.import_module("ref_sparse")


def stack(sp, train: bool) -> torch.nn.Sequential:
    """The Fast-LiDARNet-shaped stack on engine `sp`, weights from seed 0."""
    torch.manual_seed(0)
    layers = [sp.SubMConv3d(4, 16), sp.BatchNorm(16), sp.ReLU()]
    widths = (16, 16, 32, 64)
    for i, c in enumerate(widths):
        out = widths[min(i + 1, 3)]
        layers += [sp.SubMConv3d(c, c), sp.BatchNorm(c), sp.ReLU(), sp.SubMConv3d(c, c), sp.BatchNorm(c), sp.ReLU(),
                   sp.SparseConv3d(c, out, 2, 2), sp.BatchNorm(out), sp.ReLU()]
    return torch.nn.Sequential(*layers).train(train)


def one_pass(sp, net, points: torch.Tensor, voxel_size: float, train: bool) -> torch.Tensor:
    coords, feats, _ = sp.voxelize(points, voxel_size)
    x = sp.sparse_collate([coords], [feats])
    if train:
        y = net(x)
        y.feats.sum().backward()
        return y.feats.detach()
    with torch.no_grad():
        return net(x).feats


def index_pass(sp, points: torch.Tensor, voxel_size: float, levels: int = 4) -> list[torch.Tensor]:
    """A forward's index work alone: voxels, and the row lists of every level's submanifold and
    stride-2 maps (all of them, to compare the engines by: see flat)."""
    coords, feats, _ = sp.voxelize(points, voxel_size)
    x = sp.sparse_collate([coords], [feats])
    lists, stride = [coords], 1
    for _ in range(levels):
        for kmap in (x.maps.submanifold(stride, 3, 1), x.maps.downsample(stride, 2, 2)[1]):
            lists += kmap.row_lists()
        stride *= 2
    return lists


def flat(out: torch.Tensor | list[torch.Tensor]) -> torch.Tensor:
    """A pass's output as one tensor: index_pass's, all of it in one int64 row (outside the timed
    pass, as it costs more than the index work)."""
    return torch.cat([t.reshape(-1).long() for t in out]) if isinstance(out, list) else out


def backend_steps(points: torch.Tensor, voxel_size: float) -> dict[str, Callable]:
    """Each step of the backend interface on inputs from one scan, as a function of the backend:
    level 0's sites, its packer and keys, its 3x3x3 map (built afresh each time, with what its
    conv needs: the native row lists, the torch-op plan and scatter) and that map's gather table,
    and a 16-channel conv over it. Returns what to compare the backends by (see same)."""
    coords, feats, _ = sparse.voxelize(points, voxel_size)
    x = sparse.sparse_collate([coords], [feats])
    grid = x.coords
    packer = sparse.TORCH_OPS.packer(grid)
    kmap = x.maps.submanifold(1, 3, 1)
    table = kmap.table()
    g = torch.Generator().manual_seed(0)
    f, w, grad = (torch.randn(len(x), 16, generator=g), torch.randn(27, 16, 16, generator=g),
                  torch.randn(len(x), 16, generator=g))

    def submanifold(b):
        maps = sparse.MapCache()
        maps.set_coords(1, grid)
        m = b.submanifold(maps, 1, 3, 1)
        if b is sparse.NATIVE:
            m.row_lists()
        else:
            m.plan().scatter(False, torch.float32)
        return m.table()

    return {
        "voxelize": lambda b: b.voxelize(points, voxel_size),
        "packer_and_keys": lambda b: b.pack_keys(grid, b.packer(grid))[0],
        "coarsen": lambda b: b.coarsen(grid, packer, 2)[1:5],
        "submanifold_map": submanifold,
        "transpose_table": lambda b: b.transpose_table(table, kmap.n_in),
        "conv_forward": lambda b: b.conv_forward(f, w, kmap),
        "conv_backward": lambda b: b.conv_backward(f, w, kmap, grad, True, True),
    }


def same(a, b) -> tuple[bool, float]:
    """Whether two step outputs (tensors, or tuples of them) are equal, and their largest difference."""
    a, b = (a,) if isinstance(a, torch.Tensor) else a, (b,) if isinstance(b, torch.Tensor) else b
    equal = all(torch.equal(u, v) for u, v in zip(a, b))
    diff = max(float((u.double() - v.double()).abs().max()) if u.numel() else 0.0 for u, v in zip(a, b))
    return equal, diff


def time_steps(points: torch.Tensor, voxel_size: float, passes: int) -> dict:
    """backend_steps on the native and the torch-op backend, in alternating order (neither always
    goes first): medians, and the median of the paired ratios native / torch ops."""
    report = {}
    backends = {"native": sparse.NATIVE, "torch_ops": sparse.TORCH_OPS}
    for name, step in backend_steps(points, voxel_size).items():
        equal, diff = same(*(step(b) for b in backends.values()))
        times: dict[str, list[float]] = {"native": [], "torch_ops": []}
        for i in range(passes):
            for which in ("native", "torch_ops") if i % 2 else ("torch_ops", "native"):
                start = time.perf_counter()
                step(backends[which])
                times[which].append((time.perf_counter() - start) * 1e3)
        ratios = np.array(times["native"]) / np.array(times["torch_ops"])
        report[name] = {**{k: {"median_ms": statistics.median(t), "min_ms": min(t)} for k, t in times.items()},
                        "paired_ratio_median": float(np.median(ratios)), "same_output": equal, "max_abs_diff": diff}
    return report


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--ref", help="git revision of the engine to compare with, or torch-ops (this engine on torch "
                                      "ops alone); not with --steps")
    parser.add_argument("--threads", type=int, default=torch.get_num_threads())
    parser.add_argument("--voxel-size", type=float, default=VOXEL_SIZE)
    parser.add_argument("--train", action="store_true", help="time forward + backward instead of the forward")
    parser.add_argument("--maps", action="store_true",
                        help="time the forward's index work alone (voxels and kernel maps, no convolutions)")
    parser.add_argument("--steps", action="store_true",
                        help="time each backend step, native against torch ops, instead of whole passes")
    parser.add_argument("--passes", type=int, default=40, help="passes of each engine (default %(default)s)")
    parser.add_argument("--json", type=Path)
    args = parser.parse_args(argv)
    if args.train and args.maps:
        parser.error("--maps times the index work of a forward; it has no backward")
    if args.steps == (args.ref is not None):
        parser.error("give either --ref REV (whole passes) or --steps (the backend's steps)")
    if not HEADLINE_SCAN.exists():
        print(f"skipped: the KITTI scan is not at {HEADLINE_SCAN.relative_to(HEADLINE_SCAN.parents[3])}")
        return 0
    torch.set_num_threads(args.threads)
    points = filter_points(read_scan(HEADLINE_SCAN), MIN_RANGE)
    if args.steps:
        report = {"benchmark": "engine_steps", "threads": args.threads, "voxel_size_m": args.voxel_size,
                  "passes": args.passes, "steps": time_steps(points, args.voxel_size, args.passes)}
        for name, r in report["steps"].items():
            print(f"{name:<16} native {r['native']['median_ms']:8.2f} ms   torch ops {r['torch_ops']['median_ms']:8.2f} ms"
                  f"   native / torch ops {r['paired_ratio_median']:.3f}   same: {r['same_output']}"
                  f" (largest difference {r['max_abs_diff']:.2e})")
        if args.json:
            write_json(args.json, report)
        return 0
    with tempfile.TemporaryDirectory() as tmp:
        engines = {"ref": sparse if args.ref == "torch-ops" else engine_at(args.ref, Path(tmp)), "current": sparse}
        modes = {"ref": sparse.native.torch_ops_only if args.ref == "torch-ops" else contextlib.nullcontext,
                 "current": contextlib.nullcontext}
        nets = {name: stack(sp, args.train) for name, sp in engines.items()}

        def run(name):
            with modes[name]():
                if args.maps:
                    return index_pass(engines[name], points, args.voxel_size)
                return one_pass(engines[name], nets[name], points, args.voxel_size, args.train)

        outs = {name: flat(run(name)) for name in engines}
        same = bool(torch.equal(outs["ref"], outs["current"]))
        diff = float((outs["ref"] - outs["current"]).abs().max()) if outs["ref"].numel() else 0.0
        scale = float(outs["ref"].abs().max()) if outs["ref"].numel() else 0.0
        times: dict[str, list[float]] = {"ref": [], "current": []}
        for i in range(args.passes):
            for name in ("ref", "current") if i % 2 else ("current", "ref"):  # neither always goes first
                start = time.perf_counter()
                run(name)
                times[name].append((time.perf_counter() - start) * 1e3)
    ratios = np.array(times["current"]) / np.array(times["ref"])
    report = {
        "benchmark": "engine_ab", "ref_revision": args.ref, "threads": args.threads, "voxel_size_m": args.voxel_size,
        "pass": "index" if args.maps else "forward+backward" if args.train else "forward", "passes": args.passes, "same_output": same,
        "max_abs_diff": diff, "output_max_abs": scale,
        **{name: {"median_ms": statistics.median(t), "p10_ms": float(np.percentile(t, 10)), "min_ms": min(t)}
           for name, t in times.items()},
        "paired_ratio_median": float(np.median(ratios)),
    }
    print(f"{report['pass']}, {args.threads} thread(s), {args.voxel_size} m voxels, {args.passes} passes each: "
          f"{args.ref} {report['ref']['median_ms']:.1f} ms, current {report['current']['median_ms']:.1f} ms "
          f"(medians); current / {args.ref} = {report['paired_ratio_median']:.3f} (median of paired ratios); "
          f"same output: {same} (largest difference {diff:.2e} on outputs up to {scale:.3g})")
    if args.json:
        write_json(args.json, report)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
