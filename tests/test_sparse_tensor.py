"""voxelize, sparse_collate, pooling and point-wise layers against numpy / hand computations."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from lidarnav.sparse import BatchNorm, ReLU, SparseTensor, global_avg_pool, global_max_pool, sparse_collate, voxelize


def test_voxelize_matches_numpy():
    rng = np.random.default_rng(0)
    pts = rng.uniform(-7.3, 5.1, size=(5000, 4)).astype(np.float32)
    coords, feats, inverse = voxelize(torch.from_numpy(pts), 0.5)
    grid = np.floor(pts[:, :3] / np.float32(0.5)).astype(np.int64)
    uniq, inv = np.unique(grid, axis=0, return_inverse=True)
    np.testing.assert_array_equal(coords.numpy(), uniq)
    np.testing.assert_array_equal(inverse.numpy(), inv.ravel())
    means = np.stack([pts[inv.ravel() == i].mean(0) for i in range(len(uniq))])
    np.testing.assert_allclose(feats.numpy(), means, rtol=1e-5, atol=1e-5)
    assert coords.dtype == torch.int32


def test_voxelize_empty_and_bad_input():
    coords, feats, inverse = voxelize(torch.zeros(0, 4), 0.2)
    assert coords.shape == (0, 3) and feats.shape == (0, 4) and inverse.shape == (0,)
    with pytest.raises(ValueError, match="NaN"):
        voxelize(torch.tensor([[0.0, float("nan"), 1.0, 0.0]]), 0.2)
    with pytest.raises(ValueError, match="N, C>=3"):
        voxelize(torch.zeros(5, 2), 0.2)
    with pytest.raises(ValueError, match="positive"):
        voxelize(torch.zeros(5, 3), 0.0)


def test_collate_and_pooling_with_an_empty_item():
    a = torch.tensor([[0, 0, 0], [1, 0, 0]], dtype=torch.int32)
    empty = torch.zeros(0, 3, dtype=torch.int32)
    fa = torch.tensor([[1.0, -2.0], [3.0, 4.0]])
    x = sparse_collate([a, empty, a], [fa, torch.zeros(0, 2), 2 * fa])
    assert x.batch_size == 3 and x.coords[:, 0].tolist() == [0, 0, 2, 2]
    torch.testing.assert_close(global_avg_pool(x), torch.tensor([[2.0, 1.0], [0.0, 0.0], [4.0, 2.0]]))
    torch.testing.assert_close(global_max_pool(x), torch.tensor([[3.0, 4.0], [0.0, 0.0], [6.0, 8.0]]))


def test_pooling_a_single_item_equals_pooling_it_in_a_batch():
    """Batch size 1 reduces directly; values and gradients are the batched scatter's, but for a
    max tied across all sites (a channel of ReLU zeros), whose gradient is split evenly (summing
    to 1; the scatter's sums to n / (n - 1))."""
    g = torch.Generator().manual_seed(0)
    c = torch.randint(0, 50, (300, 3), generator=g, dtype=torch.int32).unique(dim=0)
    f = torch.relu(torch.randn(len(c), 4, generator=g))
    f[:, 3] = 0.0  # a channel of ties
    for pool in (global_avg_pool, global_max_pool):
        one = f.clone().requires_grad_()
        both = f.clone().requires_grad_()
        out_one = pool(sparse_collate([c], [one]))
        out_both = pool(sparse_collate([c, c[:5]], [both, torch.ones(5, 4)]))
        torch.testing.assert_close(out_one, out_both[:1])
        out_one.sum().backward()
        out_both[0].sum().backward()
        torch.testing.assert_close(one.grad[:, :3], both.grad[:, :3])
        torch.testing.assert_close(one.grad[:, 3], torch.full((len(c),), 1.0 / len(c)))
    empty = sparse_collate([torch.zeros(0, 3, dtype=torch.int32)], [torch.zeros(0, 4)])
    assert global_avg_pool(empty).tolist() == global_max_pool(empty).tolist() == [[0.0] * 4]


def test_pointwise_layers_and_empty_tensor():
    coords = torch.zeros(6, 4, dtype=torch.int32)
    coords[:, 1] = torch.arange(6)
    x = SparseTensor(torch.randn(6, 3), coords)
    torch.testing.assert_close(ReLU()(x).feats, torch.relu(x.feats))
    bn = BatchNorm(3).eval()
    torch.testing.assert_close(bn(x).feats, torch.nn.functional.batch_norm(
        x.feats, bn.running_mean, bn.running_var, bn.weight, bn.bias, False, 0.0, bn.eps))
    empty = SparseTensor(torch.zeros(0, 3), torch.zeros(0, 4, dtype=torch.int32))
    assert BatchNorm(3).train()(empty).feats.shape == (0, 3)
    assert global_max_pool(empty).tolist() == [[0.0, 0.0, 0.0]]


def test_batchnorm_eval_matches_torch():
    bn = BatchNorm(5)
    bn.running_mean.uniform_(-1, 1)
    bn.running_var.uniform_(0.5, 2)
    bn.weight.data.uniform_(0.5, 1.5)
    bn.bias.data.uniform_(-1, 1)
    bn.eval()
    coords = torch.zeros(7, 4, dtype=torch.int32)
    coords[:, 1] = torch.arange(7)
    feats = torch.randn(7, 5)
    torch.testing.assert_close(bn(SparseTensor(feats, coords)).feats, torch.nn.BatchNorm1d.forward(bn, feats))


def test_batchnorm_eval_affine_follows_its_statistics():
    bn = BatchNorm(3).eval()
    x = SparseTensor(torch.randn(5, 3), torch.tensor([[0, i, 0, 0] for i in range(5)], dtype=torch.int32))
    with torch.no_grad():
        first = bn(x).feats.clone()
        bn.running_mean.add_(1.0)  # an in-place change must not reuse the cached affine map
        torch.testing.assert_close(bn(x).feats, first - 1.0 / (1.0 + bn.eps) ** 0.5)
    out = bn(x).feats  # with autograd on, the parameters get gradients
    out.sum().backward()
    assert bn.weight.grad is not None and bn.bias.grad is not None
