"""Sparse-engine benchmark on real KITTI HDL-64E scans.

The Fast-LiDARNet-shaped stack (stem, four residual blocks 16-16-32-64 of two SubMConv3d, a
stride-2 conv after each) at 0.2 m voxels with points under 3 m dropped: voxel counts per level,
kernel-map and conv time per layer, the whole forward (voxelization and kernel maps included) and
forward + backward, and forward passes split into voxelization, kernel maps and convolutions (the
kernel maps' share is the median of the passes' own shares); the same stack in spconv side by side
when it is installed. Writes JSON.

    python benchmarks/sparse.py --json bench-results/sparse.json
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
import time
from pathlib import Path

import torch

from lidarnav import sparse
from lidarnav.data.drive import read_scan
from lidarnav.files import write_json
from lidarnav.data.points import MIN_RANGE, VOXEL_SIZE, filter_points
from lidarnav.models.fastlidarnet import FastLiDARNetBackbone

DATA = Path(__file__).resolve().parents[1] / ".." / "shared" / "data"
DENSE_SCAN = DATA / "kitti_dense_scan" / "000000.bin"
RAW_SCANS = DATA / "kitti_raw_scans" / "velodyne_points" / "data"


def load_scan(path: Path) -> torch.Tensor:
    """A KITTI scan as the pipeline prepares it: points within 3 m and non-finite ones dropped."""
    return filter_points(read_scan(path))


def timed(fn, repeats: int, setup=lambda: ()) -> dict:
    """Median and min wall time (ms) of fn(*setup()) over `repeats` runs after one warm-up; the
    setup is not timed."""
    fn(*setup())
    times = []
    for _ in range(repeats):
        args = setup()
        start = time.perf_counter()
        fn(*args)
        times.append((time.perf_counter() - start) * 1e3)
    return {"median_ms": statistics.median(times), "min_ms": min(times), "runs": repeats}


def to_input(points: torch.Tensor) -> sparse.SparseTensor:
    coords, feats, _ = sparse.voxelize(points, VOXEL_SIZE)
    return sparse.sparse_collate([coords], [feats])


def ready(kmap: sparse.KernelMap) -> sparse.KernelMap:
    """A kernel map with what a forward conv would otherwise build on first use: the native row
    lists of a map the native backend built, else the execution plan and forward scatter matrix."""
    if kmap.backend is sparse.NATIVE:
        kmap.row_lists()
        return kmap
    plan = kmap.plan()
    if plan is not None:
        plan.scatter(False, torch.float32)
    return kmap


def build_maps(x: sparse.SparseTensor, levels: int = 4) -> None:
    stride = 1
    for _ in range(levels):
        ready(x.maps.submanifold(stride, 3, 1))
        ready(x.maps.downsample(stride, 2, 2)[1])
        stride *= 2


def per_layer(net: FastLiDARNetBackbone, points: torch.Tensor, repeats: int) -> tuple[list[dict], list[dict]]:
    """Kernel-map time and voxels of every level, and the time of every layer with warm maps."""
    rows = []
    x = to_input(points)
    # each level's own index work. A 3x3x3 map is read off the next coarser grid's (MapCache), so
    # it is timed in a fresh pass with the grids down to that one and its map built; the strided
    # map from a fresh tensor of the level's sites (its coarse grid included)
    cache_src = to_input(points)
    build_maps(cache_src)
    stride = 1
    for level in range(4):
        coords = cache_src.maps.coords(stride)

        def coarser_built(stride=stride):
            x = to_input(points)
            s = 1
            while s <= stride:
                x.maps.downsample(s, 2, 2)
                s *= 2
            x.maps.submanifold(2 * stride, 3, 1)
            return (x.maps,)

        def fresh(stride=stride, coords=coords):
            return (sparse.SparseTensor(torch.zeros(len(coords), 1), coords, stride=stride).maps,)

        t_subm = timed(lambda maps: ready(maps.submanifold(stride, 3, 1)), repeats, coarser_built)
        t_down = timed(lambda maps: ready(maps.downsample(stride, 2, 2)[1]), repeats, fresh)
        kmap = cache_src.maps.submanifold(stride, 3, 1)
        rows.append({
            "level": level, "stride": stride, "voxels": len(coords),
            "pairs_per_voxel": kmap.num_pairs / max(len(coords), 1),
            "submanifold_map_ms": t_subm["median_ms"], "downsample_map_ms": t_down["median_ms"],
        })
        stride *= 2
    rows.append({"level": 4, "stride": stride, "voxels": len(cache_src.maps.coords(stride))})
    # conv time per layer with warm maps
    convs = []
    with torch.no_grad():
        y = x
        build_maps(x)
        modules = [("stem", net.stem)] + [
            (f"stage{i}.{part}", m) for i, stage in enumerate(net.stages) for part, m in (("block", stage[0]), ("down", stage[1]))
        ]
        for name, module in modules:
            inp = y
            t = timed(lambda: module(inp), repeats)
            with sparse.record_convs() as layers:
                y = module(inp)
            convs.append({"layer": name, "sites_in": len(inp), "sites_out": len(y),
                          "macs": sum(l["macs"] for l in layers), "ms": t["median_ms"]})
    return rows, convs


def split_forward(net: FastLiDARNetBackbone, points: torch.Tensor, repeats: int) -> dict:
    """Forward passes timed in three back-to-back parts: voxelize, build every kernel map (what
    the layers would otherwise build on first use), run the layers. The kernel-map share is the
    median over the passes of each pass's own share, which load changes between separately timed
    medians do not skew."""
    parts: dict[str, list[float]] = {"voxelize": [], "kernel_maps": [], "convs": [], "share": []}
    with torch.no_grad():
        for i in range(repeats + 1):
            t0 = time.perf_counter()
            x = to_input(points)
            t1 = time.perf_counter()
            build_maps(x)
            t2 = time.perf_counter()
            net(x)
            t3 = time.perf_counter()
            if i:  # the first pass warms up
                for key, a, b in (("voxelize", t0, t1), ("kernel_maps", t1, t2), ("convs", t2, t3)):
                    parts[key].append((b - a) * 1e3)
                parts["share"].append((t2 - t1) / (t3 - t0))
    out = {key: {"median_ms": statistics.median(v), "min_ms": min(v)} for key, v in parts.items() if key != "share"}
    out["kernel_map_share_median"] = statistics.median(parts["share"])
    out["runs"] = repeats
    return out


def engine_figures(points: torch.Tensor, repeats: int) -> dict:
    torch.manual_seed(0)
    net = FastLiDARNetBackbone(in_channels=4)
    net.eval()
    x = to_input(points)
    with torch.no_grad(), sparse.record_convs() as layers:
        net(x)
    figures = {
        "points": len(points),
        "voxels": len(x),
        "gmacs": sum(l["macs"] for l in layers) / 1e9,
        "voxelize": timed(lambda: to_input(points), repeats),
    }
    maps = timed(lambda: build_maps(to_input(points)), repeats)
    figures["kernel_maps"] = {k: v - figures["voxelize"][k] if k != "runs" else v for k, v in maps.items()}
    warm = to_input(points)
    build_maps(warm)
    with torch.no_grad():
        figures["convs_warm_maps"] = timed(lambda: net(warm), repeats)
        figures["forward"] = timed(lambda: net(to_input(points)), repeats)
    net.train()
    figures["forward_backward"] = timed(lambda: net(to_input(points)).sum().backward(), repeats)
    net.eval()
    figures["forward_split"] = split_forward(net, points, repeats)
    figures["kernel_map_share_of_forward"] = figures["forward_split"]["kernel_map_share_median"]
    return figures


# ---- spconv, side by side ------------------------------------------------------------------------


def spconv_figures(points: torch.Tensor, repeats: int) -> dict | None:
    try:
        import spconv.pytorch as spc
        import spconv.pytorch.ops as spc_ops
    except ImportError:
        return None
    spc_ops.get_current_stream = lambda: 0  # its backward asks for a CUDA stream, absent on CPU torch
    widths = (16, 16, 32, 64)

    def block(c):
        return spc.SparseSequential(
            spc.SubMConv3d(c, c, 3, bias=False, indice_key=None), torch.nn.BatchNorm1d(c), torch.nn.ReLU(),
            spc.SubMConv3d(c, c, 3, bias=False), torch.nn.BatchNorm1d(c), torch.nn.ReLU(),
        )

    layers = [spc.SubMConv3d(4, 16, 3, bias=False), torch.nn.BatchNorm1d(16), torch.nn.ReLU()]
    for i, w in enumerate(widths):
        out = widths[min(i + 1, 3)]
        layers += [block(w), spc.SparseConv3d(w, out, 2, 2, bias=False), torch.nn.BatchNorm1d(out), torch.nn.ReLU()]
    net = spc.SparseSequential(*layers).eval()

    def run():
        coords, feats, _ = sparse.voxelize(points, VOXEL_SIZE)
        coords = coords - coords.min(0).values
        shape = (coords.max(0).values + 1).tolist()
        idx = torch.cat([torch.zeros(len(coords), 1, dtype=torch.int32), coords], 1)
        return net(spc.SparseConvTensor(feats, idx, shape, 1))

    result = {"version": getattr(__import__("spconv"), "__version__", "?")}
    before = torch.get_num_threads()
    for threads in (1, 2):
        torch.set_num_threads(threads)
        with torch.no_grad():
            result[f"forward_{threads}_threads"] = timed(run, repeats)
    torch.set_num_threads(before)
    result["note"] = "spconv's CPU scatter-add races with more than one thread: the 2-thread result is wrong"
    return result


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--json", type=Path, help="write the figures here")
    parser.add_argument("--repeats", type=int, default=15)
    parser.add_argument("--threads", type=int, default=torch.get_num_threads())
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    if not DENSE_SCAN.exists():
        print(f"skipped: the KITTI scans are not at {DENSE_SCAN.relative_to(DENSE_SCAN.parents[3])}; "
              "see the README for the data folder")
        return 0
    dense = load_scan(DENSE_SCAN)
    report = {
        "benchmark": "sparse",
        "machine": {"cpu_threads": torch.get_num_threads(), "cores": os.cpu_count(),
                    "torch": torch.__version__, "python": platform.python_version()},
        "voxel_size_m": VOXEL_SIZE, "min_range_m": MIN_RANGE,
        "native": sparse.backend_for(torch.zeros(0)) is sparse.NATIVE,
        "dense_scan": engine_figures(dense, args.repeats),
    }
    if report["native"]:  # the torch-op path (CUDA's, and the CPU fallback) as a peer in the same run
        with sparse.native.torch_ops_only():
            report["dense_scan_torch_ops"] = engine_figures(dense, args.repeats)
    levels, convs = per_layer(FastLiDARNetBackbone(in_channels=4).eval(), dense, args.repeats)
    report["dense_scan"]["levels"] = levels
    report["dense_scan"]["layers"] = convs
    spconv = spconv_figures(dense, args.repeats)
    report["spconv"] = spconv if spconv else "not installed (pip install -e '.[bench]')"
    if RAW_SCANS.exists():
        fwd = []
        net = FastLiDARNetBackbone(in_channels=4).eval()
        for path in sorted(RAW_SCANS.glob("*.bin")):
            pts = load_scan(path)
            with torch.no_grad():
                t = timed(lambda: net(to_input(pts)), max(3, args.repeats // 5))
            fwd.append({"scan": path.name, "voxels": len(to_input(pts)), "forward_ms": t["median_ms"]})
        report["raw_scans"] = {"scans": fwd, "median_forward_ms": statistics.median(r["forward_ms"] for r in fwd)}
    d = report["dense_scan"]
    print(f"kitti_dense_scan/000000.bin: {d['points']} points -> {d['voxels']} voxels, {d['gmacs']:.3f} GMAC")
    print("  levels (voxels): " + ", ".join(str(l["voxels"]) for l in levels))
    peer = report.get("dense_scan_torch_ops")
    print("  " + ("native CPU path" if report["native"] else "torch ops") + (" | torch ops alone" if peer else ""))
    for key in ("voxelize", "kernel_maps", "convs_warm_maps", "forward", "forward_backward"):
        print(f"  {key:<18} median {d[key]['median_ms']:7.1f} ms   min {d[key]['min_ms']:7.1f} ms"
              + (f"   | median {peer[key]['median_ms']:7.1f} ms" if peer else ""))
    split = d["forward_split"]
    print("  forward in parts: " + ", ".join(f"{k} {split[k]['median_ms']:.1f} ms" for k in ("voxelize", "kernel_maps", "convs")))
    print(f"  kernel maps are {100 * d['kernel_map_share_of_forward']:.0f}% of the forward (median over passes)"
          + (f" | {100 * peer['kernel_map_share_of_forward']:.0f}%" if peer else ""))
    for c in convs:
        print(f"    {c['layer']:<14} {c['sites_in']:>6} -> {c['sites_out']:>6} sites  {c['macs'] / 1e6:7.1f} MMAC  {c['ms']:6.2f} ms")
    if spconv:
        for t in (1, 2):
            print(f"  spconv {spconv['version']} forward, {t} thread(s): median {spconv[f'forward_{t}_threads']['median_ms']:.1f} ms"
                  + (" (racy, wrong)" if t == 2 else ""))
    if "raw_scans" in report:
        print(f"  kitti_raw_scans: median forward {report['raw_scans']['median_forward_ms']:.1f} ms over {len(report['raw_scans']['scans'])} scans")
    if args.json:
        write_json(args.json, report, indent=2)
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
