"""MAC counts (lidarnav.eval.macs): sparse convs against the naive engine's pairs, dense layers by hand."""

from pathlib import Path

import pytest
import torch

from lidarnav import sparse
from lidarnav.data.drive import read_scan
from lidarnav.eval.bench import to_input
from lidarnav.eval.macs import count_macs
from lidarnav.models import FastLiDARNet, MapEncoder, PointNet
from lidarnav.sparse.reference import naive_strided_pairs, naive_submanifold_pairs

DATA = Path(__file__).resolve().parents[1] / ".." / "shared" / "data"
DENSE_SCAN = DATA / "kitti_dense_scan" / "000000.bin"


def _batch(seed: int = 0) -> sparse.SparseTensor:
    g = torch.Generator().manual_seed(seed)
    coords = [torch.randint(-7, 7, (n, 3), generator=g).unique(dim=0).to(torch.int32) for n in (400, 150)]
    feats = [torch.randn(len(c), 4, generator=g) for c in coords]
    return sparse.sparse_collate(coords, feats)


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
