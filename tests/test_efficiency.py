import json
from pathlib import Path

import numpy as np
import pytest
import torch

from lidarnav import sparse
from lidarnav.cli import main
from lidarnav.data.drive import read_scan
from lidarnav.eval.efficiency import (
    ModelSpec, NaiveConv, count_macs, count_parameters, naive_engine, naive_strided_pairs, naive_submanifold_pairs, to_input,
)
from lidarnav.models import FastLiDARNet, MapEncoder, PointNet, Policy, PolicyConfig

DATA = Path(__file__).resolve().parents[1] / ".." / "shared" / "data"
DENSE_SCAN = DATA / "kitti_dense_scan" / "000000.bin"


def _batch(seed: int = 0) -> sparse.SparseTensor:
    g = torch.Generator().manual_seed(seed)
    coords = [torch.randint(-7, 7, (n, 3), generator=g).unique(dim=0).to(torch.int32) for n in (400, 150)]
    feats = [torch.randn(len(c), 4, generator=g) for c in coords]
    return sparse.sparse_collate(coords, feats)


def _write_scan(path: Path, seed: int, n: int = 1000) -> None:
    """A synthetic KITTI .bin: points in a shell 3-20 m around the sensor."""
    rng = np.random.default_rng(seed)
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    pts = np.concatenate([d * rng.uniform(3.5, 20.0, (n, 1)), rng.uniform(0, 1, (n, 1))], 1)
    pts.astype(np.float32).tofile(path)


@pytest.mark.parametrize("backbone, maps", [("fastlidarnet", 4 + 4), ("minknet", 5 + 4)])
def test_naive_engine_computes_what_our_engine_computes(backbone, maps):
    torch.manual_seed(0)
    ours = Policy(PolicyConfig(backbone=backbone, map=False, k=3)).train()
    naive = naive_engine(ours)
    x = _batch()
    a, b = ours(x), naive(x)
    torch.testing.assert_close(a.x, b.x, rtol=1e-4, atol=1e-5)
    # one map per level and kind, shared by the convs of the pass: submanifold levels + downsamplings
    store = next(m for m in naive.modules() if isinstance(m, NaiveConv))._maps
    assert [len(v) for v in store.values()] == [maps]
    (a.x.sum() + a.nig.gamma.sum()).backward()
    (b.x.sum() + b.nig.gamma.sum()).backward()
    for (name, p), q in zip(ours.named_parameters(), naive.parameters()):
        torch.testing.assert_close(p.grad, q.grad, rtol=1e-3, atol=1e-5, msg=name)


def test_naive_pairs_by_hand():
    # sites (0,0,0), (0,0,1), (0,2,0) of item 0 and (0,0,0) of item 1: only the first two touch
    coords = torch.tensor([[0, 0, 0, 0], [0, 0, 0, 1], [0, 0, 2, 0], [1, 0, 0, 0]], dtype=torch.int32)
    pairs = naive_submanifold_pairs(coords, 3)
    offsets = sparse.kernel_offsets(3)
    found = {offsets[i]: list(zip(ins.tolist(), outs.tolist())) for i, (ins, outs) in enumerate(pairs) if ins.numel()}
    assert found == {(0, 0, 0): [(0, 0), (1, 1), (2, 2), (3, 3)], (0, 0, 1): [(1, 0)], (0, 0, -1): [(0, 1)]}
    coarse, pairs = naive_strided_pairs(coords, 2, 2)
    assert coarse.tolist() == [[0, 0, 0, 0], [0, 0, 1, 0], [1, 0, 0, 0]]
    found = {sparse.kernel_offsets(2)[i]: list(zip(ins.tolist(), outs.tolist()))
             for i, (ins, outs) in enumerate(pairs) if ins.numel()}
    assert found == {(0, 0, 0): [(0, 0), (2, 1), (3, 2)], (0, 0, 1): [(1, 0)]}


def test_sparse_macs_are_the_pairs_times_the_channels():
    net = FastLiDARNet(k=3).eval()
    x = _batch(1)
    # the naive engine's pairs, level by level, times each conv's channels: at each level the
    # block's two submanifold convs (after the stem's at level 0), then the stride-2 conv
    pairs = lambda p: sum(len(ins) for ins, _ in p)  # noqa: E731
    coords = x.coords
    expected = pairs(naive_submanifold_pairs(coords, 3)) * 4 * 16
    for w, o in zip((16, 16, 32, 64), (16, 32, 64, 64)):
        expected += 2 * pairs(naive_submanifold_pairs(coords, 3)) * w * w
        coords, down = naive_strided_pairs(coords, 2, 2)
        expected += pairs(down) * w * o
    assert count_macs(net, x)["sparse"] == expected


def test_dense_macs_by_hand():
    enc = MapEncoder()
    convs = 32 * 32 * 16 * 2 * 9 + 16 * 16 * 32 * 16 * 9 + 8 * 8 * 32 * 32 * 9 + 4 * 4 * 32 * 32 * 9
    assert count_macs(enc, torch.zeros(3, 2, 64, 64))["dense"] == 3 * (convs + 512 * 64)
    x = _batch(2)
    n, b = len(x), x.batch_size
    tnet = lambda cin, k: n * (cin * 64 + 64 * 128 + 128 * 128) + b * (128 * 64 + 64 * k * k)  # noqa: E731
    per_point = 4 * 64 + 64 * 64 + 64 * 64 + 64 * 128 + 128 * 1024 + 3 * 3 + 64 * 64
    head = 1024 * 256 + 256 * 256 + 256 * 10 * 5
    macs = count_macs(PointNet(), x)
    assert macs["sparse"] == 0
    assert macs["dense"] == tnet(4, 3) + tnet(64, 64) + n * per_point + b * head


def test_full_size_macs_on_the_kitti_scan():
    if not DENSE_SCAN.exists():
        pytest.skip("../shared/data/kitti_dense_scan/000000.bin is not present")
    x = to_input(torch.from_numpy(read_scan(DENSE_SCAN)))
    assert len(x) == 42011  # the data README's count at 0.2 m after the 3 m filter
    fast = count_macs(FastLiDARNet().eval(), x)["total"]
    point = count_macs(PointNet().eval(), x)["total"]
    assert abs(fast - 0.64e9) <= 0.25 * 0.64e9
    assert abs(point - 7.88e9) <= 0.25 * 7.88e9


def test_bench_command_writes_its_report(tmp_path):
    _write_scan(tmp_path / "headline.bin", 0)
    (tmp_path / "set").mkdir()
    for i in range(2):
        _write_scan(tmp_path / "set" / f"{i:06d}.bin", i + 1, 500)
    out = tmp_path / "bench.json"
    assert main(["bench", "--models", "fastlidarnet,pointnet+map", "--scan", str(tmp_path / "headline.bin"),
                 "--scans", str(tmp_path / "set"), "--repeats", "1", "--json", str(out)]) == 0
    report = json.loads(out.read_text())
    assert set(report["models"]) == {"fastlidarnet", "pointnet+map", "minknet"}
    for name, row in report["models"].items():
        assert row["median_ms"] >= row["min_ms"] > 0 and row["second_set"]["scans"] == 2
    pointnet = report["models"]["pointnet+map"]
    assert pointnet["params"] == count_parameters(ModelSpec.parse("pointnet+map").build(torch.device("cpu")))
    assert pointnet["sparse_macs"] == 0 and pointnet["dense_macs"] > 0
    assert report["kernel_ablation"]["naive"]["forward_ms"] > 0
    assert report["design_ablation"]["params_ratio"] > 1
    assert not list(tmp_path.glob("*.tmp"))


def test_model_spec_rejects_unknown_suffix():
    with pytest.raises(ValueError, match=r"\+map"):
        ModelSpec.parse("fastlidarnet+lidar")
