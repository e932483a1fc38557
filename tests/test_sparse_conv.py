"""The sparse engine against dense torch.nn.functional.conv3d / conv_transpose3d references.

Every test runs twice: on the native backend (the CPU library, lidarnav.sparse.native) and on
torch ops alone (native.torch_ops_only), the backend CUDA takes."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from lidarnav.sparse import (
    NATIVE, BatchNorm, SparseConv3d, SparseInverseConv3d, SparseTensor, SubMConv3d, backend_for, conv_bn, kernel_offsets,
    TORCH_OPS, native, record_convs, sparse_conv,
)


@pytest.fixture(autouse=True, params=["native", "torch-ops"])
def engine(request):
    if request.param == "torch-ops":
        with native.torch_ops_only():
            assert backend_for(torch.zeros(0)) is TORCH_OPS
            yield request.param
    else:
        if backend_for(torch.zeros(0)) is not NATIVE:
            pytest.skip("native path unavailable (LIDARNAV_NATIVE=0, or no C++ compiler)")
        yield request.param


def random_tensor(gen, batch=2, grid=8, density=0.2, channels=3, dtype=torch.float32):
    """Random unique sites in [0, grid)^3 per batch item, shuffled so rows are not sorted."""
    rows = []
    for b in range(batch):
        occupied = torch.rand(grid, grid, grid, generator=gen) < density
        xyz = occupied.nonzero().to(torch.int32)
        rows.append(torch.cat([torch.full((len(xyz), 1), b, dtype=torch.int32), xyz], 1))
    coords = torch.cat(rows)
    coords = coords[torch.randperm(len(coords), generator=gen)]
    feats = torch.randn(len(coords), channels, generator=gen, dtype=dtype)
    return SparseTensor(feats.requires_grad_(), coords, batch_size=batch)


def densify(feats, coords, batch, grid):
    dense = feats.new_zeros(batch, feats.shape[1], grid, grid, grid)
    b, x, y, z = coords.long().unbind(1)
    dense[b, :, x, y, z] = feats
    return dense


def read_sites(dense, coords):
    b, x, y, z = coords.long().unbind(1)
    return dense[b, :, x, y, z]


def dense_weight(weight, k):
    """[k^3, Cin, Cout] -> conv3d's [Cout, Cin, k, k, k]."""
    return weight.view(k, k, k, weight.shape[1], weight.shape[2]).permute(4, 3, 0, 1, 2)


def check_grads(out_sparse, out_ref, inputs_sparse, inputs_ref, gen, atol=1e-4):
    torch.testing.assert_close(out_sparse, out_ref, atol=atol, rtol=1e-4)
    proj = torch.randn(out_sparse.shape, generator=gen, dtype=out_sparse.dtype)
    gs = torch.autograd.grad((out_sparse * proj).sum(), inputs_sparse)
    gr = torch.autograd.grad((out_ref * proj).sum(), inputs_ref)
    for a, b in zip(gs, gr):
        torch.testing.assert_close(a, b, atol=atol, rtol=1e-4)


@pytest.mark.parametrize("cin,cout", [(1, 1), (3, 5), (16, 8), (40, 72)])
@pytest.mark.parametrize("density", [0.05, 0.3, 0.9])
def test_submanifold_matches_dense(cin, cout, density):
    gen = torch.Generator().manual_seed(cin * 100 + int(density * 10))
    grid, batch = 9, 2
    x = random_tensor(gen, batch, grid, density, cin)
    conv = SubMConv3d(cin, cout, 3)
    out = conv(x)
    assert torch.equal(out.coords, x.coords)
    dense = densify(x.feats, x.coords, batch, grid)
    ref = read_sites(F.conv3d(dense, dense_weight(conv.weight, 3), padding=1), x.coords)
    check_grads(out.feats, ref, (x.feats, conv.weight), (x.feats, conv.weight), gen)


@pytest.mark.parametrize("kernel", [1, 5])
def test_submanifold_other_kernels(kernel):
    gen = torch.Generator().manual_seed(kernel)
    x = random_tensor(gen, 2, 9, 0.3, 4)
    conv = SubMConv3d(4, 3, kernel)
    dense = densify(x.feats, x.coords, 2, 9)
    ref = read_sites(F.conv3d(dense, dense_weight(conv.weight, kernel), padding=kernel // 2), x.coords)
    check_grads(conv(x).feats, ref, (x.feats, conv.weight), (x.feats, conv.weight), gen)


def test_submanifold_dilation():
    gen = torch.Generator().manual_seed(7)
    x = random_tensor(gen, 1, 10, 0.3, 2)
    conv = SubMConv3d(2, 3, 3, dilation=2)
    dense = densify(x.feats, x.coords, 1, 10)
    ref = read_sites(F.conv3d(dense, dense_weight(conv.weight, 3), padding=2, dilation=2), x.coords)
    check_grads(conv(x).feats, ref, (x.feats, conv.weight), (x.feats, conv.weight), gen)


def expected_coarse(coords, factor):
    c = coords.numpy().copy()
    c[:, 1:] = np.floor_divide(c[:, 1:], factor)
    return np.unique(c, axis=0)


@pytest.mark.parametrize("kernel", [2, 3])
@pytest.mark.parametrize("cin,cout", [(1, 2), (8, 16)])
@pytest.mark.parametrize("density", [0.1, 0.6])
def test_strided_matches_dense(kernel, cin, cout, density):
    gen = torch.Generator().manual_seed(kernel * 10 + cin + int(density * 100))
    grid, batch = 10, 2
    x = random_tensor(gen, batch, grid, density, cin)
    conv = SparseConv3d(cin, cout, kernel, stride=2)
    out = conv(x)
    assert out.stride == 2
    np.testing.assert_array_equal(out.coords.numpy(), expected_coarse(x.coords, 2))
    dense = densify(x.feats, x.coords, batch, grid)
    ref = read_sites(F.conv3d(dense, dense_weight(conv.weight, kernel), stride=2, padding=(kernel - 1) // 2), out.coords)
    check_grads(out.feats, ref, (x.feats, conv.weight), (x.feats, conv.weight), gen)


@pytest.mark.parametrize("kernel", [2, 3])
def test_inverse_matches_conv_transpose(kernel):
    gen = torch.Generator().manual_seed(40 + kernel)
    grid, batch, cin, cout = 10, 2, 6, 4
    x = random_tensor(gen, batch, grid, 0.3, 5)
    coarse = SparseConv3d(5, cin, kernel)(x)
    coarse = coarse.replace(torch.randn(len(coarse), cin, generator=gen).requires_grad_())
    inv = SparseInverseConv3d(cin, cout, kernel)
    out = inv(coarse)
    assert torch.equal(out.coords, x.coords) and out.stride == 1
    wt = inv.weight.view(kernel, kernel, kernel, cin, cout).permute(3, 4, 0, 1, 2)
    dense = densify(coarse.feats, coarse.coords, batch, grid // 2)
    full = F.conv_transpose3d(dense, wt, stride=2, padding=(kernel - 1) // 2, output_padding=kernel % 2)
    ref = read_sites(full, x.coords)
    check_grads(out.feats, ref, (coarse.feats, inv.weight), (coarse.feats, inv.weight), gen)


def test_reuses_maps_within_a_pass():
    gen = torch.Generator().manual_seed(3)
    x = random_tensor(gen, 1, 8, 0.3, 2)
    a = SubMConv3d(2, 2)(x)
    b = SubMConv3d(2, 2)(a)
    assert x.maps.submanifold(1, 3, 1) is b.maps.submanifold(1, 3, 1)
    d = SparseConv3d(2, 2)(b)
    up = SparseInverseConv3d(2, 2)(d)
    assert up.maps.upsample(2, 2, 2)[1] is d.maps.downsample(1, 2, 2)[1].transposed()


def test_gradcheck_float64():
    gen = torch.Generator().manual_seed(11)
    for make in (lambda: SubMConv3d(2, 3), lambda: SparseConv3d(2, 3, 3), lambda: SparseConv3d(2, 3, 2)):
        x = random_tensor(gen, 2, 4, 0.4, 2, dtype=torch.float64)
        conv = make().double()
        kmap = (x.maps.submanifold(1, 3, 1) if isinstance(conv, SubMConv3d)
                else x.maps.downsample(1, conv.kernel_size, 2)[1])
        w = conv.weight.detach().clone().requires_grad_()
        assert torch.autograd.gradcheck(lambda f, w: sparse_conv(f, w, kmap), (x.feats, w))


def test_empty_tensor_passes_every_conv():
    x = SparseTensor(torch.zeros(0, 4, requires_grad=True), torch.zeros(0, 4, dtype=torch.int32))
    y = SubMConv3d(4, 8)(x)
    d = SparseConv3d(8, 16, 3)(y)
    u = SparseInverseConv3d(16, 8, 3)(d)
    assert y.feats.shape == (0, 8) and d.feats.shape == (0, 16) and u.feats.shape == (0, 8)
    u.feats.sum().backward()
    assert x.feats.grad.shape == (0, 4)


def test_mac_count_is_pairs_times_channels():
    gen = torch.Generator().manual_seed(5)
    x = random_tensor(gen, 1, 8, 0.3, 4)
    with record_convs() as layers:
        SubMConv3d(4, 6)(x)
    # independent pair count: for every site and offset, is the neighbour a site?
    sites = {tuple(c) for c in x.coords.tolist()}
    pairs = sum((b, px + o[0], py + o[1], pz + o[2]) in sites
                for (b, px, py, pz) in sites for o in kernel_offsets(3))
    assert layers[0]["pairs"] == pairs and layers[0]["macs"] == pairs * 4 * 6


def test_bit_identical_at_one_and_two_threads():
    """Large enough (22k sites) that every native loop splits its rows between the threads."""
    gen = torch.Generator().manual_seed(21)
    x = random_tensor(gen, 2, 42, 0.15, 16)
    convs = [SubMConv3d(16, 32), SparseConv3d(32, 32, 2), SparseConv3d(32, 16, 3), SubMConv3d(16, 16)]
    results = []
    before = torch.get_num_threads()
    try:
        for threads in (1, 2):
            torch.set_num_threads(threads)
            xt = SparseTensor(x.feats.detach().clone().requires_grad_(), x.coords)
            y = xt
            for c in convs:
                y = c(y)
            y.feats.square().sum().backward()
            results.append([y.feats.detach(), xt.feats.grad] + [c.weight.grad.clone() for c in convs])
            for c in convs:
                c.weight.grad = None
    finally:
        torch.set_num_threads(before)
    for a, b in zip(*results):
        assert torch.equal(a, b)


@pytest.mark.parametrize(
    "feats,coords,match",
    [
        (torch.zeros(3, 2), torch.zeros(3, 4), "integer"),
        (torch.zeros(3, 2), torch.zeros(3, 3, dtype=torch.int32), r"\[N, 4\]"),
        (torch.zeros(2, 2), torch.zeros(3, 4, dtype=torch.int32), "rows"),
        (torch.zeros(3), torch.zeros(3, 4, dtype=torch.int32), r"\[N, C\]"),
        (torch.zeros(1, 2), -torch.ones(1, 4, dtype=torch.int32), "batch"),
        (torch.zeros(1, 2, device="meta"), torch.zeros(1, 4, dtype=torch.int32), "meta"),
    ],
)
def test_bad_input_raises(feats, coords, match):
    with pytest.raises(ValueError, match=match):
        SparseTensor(feats, coords)


def test_duplicate_sites_and_wrong_channels_raise():
    coords = torch.tensor([[0, 1, 1, 1], [0, 0, 0, 0], [0, 1, 1, 1]], dtype=torch.int32)
    with pytest.raises(ValueError, match="duplicate"):
        SubMConv3d(2, 2)(SparseTensor(torch.zeros(3, 2), coords))
    with pytest.raises(ValueError, match="channels"):
        SubMConv3d(3, 2)(SparseTensor(torch.zeros(3, 2), coords))


def test_offsets_follow_itertools_order():
    assert kernel_offsets(3)[0] == (-1, -1, -1)
    assert kernel_offsets(3)[1] == (-1, -1, 0)
    assert kernel_offsets(3)[13] == (0, 0, 0)
    assert kernel_offsets(2) == [tuple(a) for a in itertools.product(range(2), repeat=3)]


@pytest.mark.parametrize("seed", range(4))
def test_coarse_grid_lookup_equals_search(seed, monkeypatch):
    """3x3x3 maps read off the coarser grids (down to one site, torch ops) equal maps found by
    search (native merge walks, or torch's sorted search), pair for pair and in the same order, on
    unsorted, batched sites with negative coordinates."""
    gen = torch.Generator().manual_seed(seed)
    x = random_tensor(gen, 3, 12, (0.03, 0.2, 0.5, 0.9)[seed], 1)
    coords = x.coords.clone()
    coords[:, 1:] -= 5
    searched = SparseTensor(x.feats, coords).maps.submanifold(1, 3, 1)
    monkeypatch.setattr("lidarnav.sparse.tensor.SEARCH_BELOW", 1)
    with native.torch_ops_only():
        maps = SparseTensor(x.feats, coords).maps
        looked_up = maps.submanifold(1, 3, 1)
        assert ("half", 2, 3, 1) in maps._store  # the coarser grid's table was used
        for a, b in zip(searched.in_idx + searched.out_idx, looked_up.in_idx + looked_up.out_idx):
            assert torch.equal(a, b)
        assert torch.equal(searched.table(), looked_up.table())


def test_offset_by_offset_scatter_equals_sparse_matmul(monkeypatch):
    """The deterministic CUDA scatter (set_deterministic), run here on CPU, adds the same sums."""
    gen = torch.Generator().manual_seed(8)
    x = random_tensor(gen, 2, 10, 0.3, 3)
    convs = [SubMConv3d(3, 4), SparseConv3d(4, 5, 3), SparseInverseConv3d(5, 2, 3)]

    def run():
        feats = x.feats.detach().clone().requires_grad_()
        y = SparseTensor(feats, x.coords)
        for c in convs:
            y = c(y)
        y.feats.square().sum().backward()
        grads = [c.weight.grad.clone() for c in convs]
        for c in convs:
            c.weight.grad = None
        return [y.feats.detach(), feats.grad] + grads

    reference = run()
    monkeypatch.setattr("lidarnav.sparse.gemm._per_offset", lambda device: True)
    for a, b in zip(run(), reference):
        torch.testing.assert_close(a, b, atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("make", [lambda: SubMConv3d(6, 8), lambda: SparseConv3d(6, 8, 2), lambda: SparseConv3d(6, 8, 3)])
def test_conv_bn_fused_equals_the_layers(make):
    """sparse.conv_bn in inference (one native pass on CPU: BatchNorm's eval affine, residual and
    ReLU applied as rows are stored) equals the layers applied one by one."""
    gen = torch.Generator().manual_seed(4)
    x = random_tensor(gen, 2, 10, 0.3, 6)
    conv, bn = make(), BatchNorm(8).eval()
    with torch.no_grad():
        bn.running_mean.uniform_(-1, 1)
        bn.running_var.uniform_(0.5, 2)
        bn.weight.uniform_(0.5, 2)
        bn.bias.uniform_(-1, 1)
        y = bn(conv(x))
        residual = torch.randn(y.feats.shape, generator=gen)
        fused = conv_bn(x, conv, bn, relu=True, residual=y.replace(residual))
        torch.testing.assert_close(fused.feats, torch.relu(y.feats + residual), atol=1e-5, rtol=1e-5)
        torch.testing.assert_close(conv_bn(x, conv, bn).feats, y.feats, atol=1e-5, rtol=1e-5)
        assert torch.equal(fused.coords, y.coords) and fused.stride == y.stride
    # with autograd on, the layers run one by one and the gradients flow
    out = conv_bn(x, conv, bn, relu=True)
    out.feats.sum().backward()
    assert conv.weight.grad is not None and x.feats.grad is not None
