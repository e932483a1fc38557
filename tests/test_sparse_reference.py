"""The naive reference engine (lidarnav.sparse.reference) against ours, and its pairs by hand."""

import pytest
import torch

from lidarnav import sparse
from lidarnav.models import Policy, PolicyConfig
from lidarnav.sparse.reference import NaiveConv, naive_engine, naive_strided_pairs, naive_submanifold_pairs


def _batch(seed: int = 0) -> sparse.SparseTensor:
    g = torch.Generator().manual_seed(seed)
    coords = [torch.randint(-7, 7, (n, 3), generator=g).unique(dim=0).to(torch.int32) for n in (400, 150)]
    feats = [torch.randn(len(c), 4, generator=g) for c in coords]
    return sparse.sparse_collate(coords, feats)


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
