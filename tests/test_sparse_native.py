"""The native backend of the engine (lidarnav.sparse.native, backend.Native) against its torch-op
twins (backend.TorchOps) and torch.

Each primitive is checked on inputs large enough that its OpenMP loops split the work between
threads (results must not depend on the split), and at the edges (no sites, one site)."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest
import torch

from lidarnav.sparse import NATIVE, TORCH_OPS, SparseTensor, backend_for, kernel_offsets, native, voxelize
from lidarnav.sparse.coords import CoordPacker
from lidarnav.sparse.kmap import child_table, neighbour_table, search_half, search_rows

pytestmark = pytest.mark.skipif(backend_for(torch.zeros(0)) is not NATIVE,
                                reason="native path unavailable (LIDARNAV_NATIVE=0, or no C++ compiler)")


def sites(n: int, seed: int, extent: int = 60) -> torch.Tensor:
    """Unique random sites [M <= n, 4] over two batch items, with negative coordinates."""
    g = torch.Generator().manual_seed(seed)
    c = torch.randint(-extent, extent, (n, 4), generator=g, dtype=torch.int32)
    c[:, 0] = c[:, 0].remainder(2)
    return torch.unique(c, dim=0)


def at_threads(threads: int, fn):
    before = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        return fn()
    finally:
        torch.set_num_threads(before)


@pytest.mark.parametrize("dtype", [torch.int32, torch.int64])
@pytest.mark.parametrize("n", [0, 1, 5000, 40000])
def test_unique_inverse_equals_torch_unique(dtype, n):
    g = torch.Generator().manual_seed(n)
    keys = torch.randint(-3000, 3000, (n,), generator=g).to(dtype)
    if dtype == torch.int64:
        keys = keys * 2**33  # keys beyond 32 bits take the 64-bit radix passes
    want = torch.unique(keys, sorted=True, return_inverse=True)
    for threads in (1, 2):
        got = at_threads(threads, lambda: native.unique_inverse(keys))
        assert all(torch.equal(a, b) for a, b in zip(got, want))


def test_bin_order_is_a_stable_sort():
    keys = torch.randint(0, 300, (20000,), generator=torch.Generator().manual_seed(1))
    order, counts = native.bin_order(keys, 300)
    assert torch.equal(order, torch.sort(keys, stable=True).indices)
    assert torch.equal(counts, torch.bincount(keys, minlength=300))
    with pytest.raises(ValueError, match="outside"):
        native.bin_order(torch.tensor([0, 3]), 3)


def test_the_backend_is_picked_from_the_tensor_and_the_switch():
    assert backend_for(torch.zeros(0)) is NATIVE
    assert backend_for(torch.zeros(0, device="meta")) is TORCH_OPS  # a device other than the CPU, as CUDA
    with native.torch_ops_only():
        assert backend_for(torch.zeros(0)) is TORCH_OPS
    assert backend_for(torch.zeros(0)) is NATIVE


def test_the_native_backend_hands_other_dtypes_to_the_torch_ops():
    keys = torch.randint(0, 200, (5000,), generator=torch.Generator().manual_seed(2), dtype=torch.int16)
    assert all(torch.equal(a, b) for a, b in zip(NATIVE.unique_inverse(keys), torch.unique(keys, sorted=True,
                                                                                          return_inverse=True)))
    assert all(torch.equal(a, b) for a, b in zip(NATIVE.bin_order(keys, 200), TORCH_OPS.bin_order(keys, 200)))
    c = sites(3000, 3)
    assert NATIVE.packer(c.long()).bounds == NATIVE.packer(c).bounds == TORCH_OPS.packer(c).bounds
    points = torch.randn(4000, 4, generator=torch.Generator().manual_seed(3), dtype=torch.float64) * 10
    assert all(torch.equal(a, b) for a, b in zip(NATIVE.voxelize(points, 0.5), TORCH_OPS.voxelize(points, 0.5)))


@pytest.mark.parametrize("kernel,dilation", [(3, 1), (3, 2), (5, 1)])
def test_neighbour_rows_are_the_searched_table(kernel, dilation):
    c = sites(30000, kernel + dilation)
    packer = CoordPacker.of(c)
    keys = packer.pack(c)
    keys, order = torch.sort(keys)
    with native.torch_ops_only():
        table = neighbour_table(search_half(keys, packer, kernel, dilation)).t()
    n = keys.numel()
    for threads in (1, 2):
        ptr, pairs = at_threads(threads, lambda: search_rows(keys, packer, kernel, dilation))
        assert torch.equal(native.rows_table((ptr, pairs), kernel**3, n), table)
        # rows in order, each row's offsets ascending
        assert torch.equal(ptr.diff(), (table < n).sum(1))
        rows = torch.arange(n).repeat_interleave(ptr.diff())
        assert torch.equal(pairs[:, 1].long(), table[rows, pairs[:, 0].long()].long())
        assert bool((pairs[1:, 0] > pairs[:-1, 0])[rows[1:] == rows[:-1]].all())


def test_row_lists_and_transposes_of_a_strided_map():
    c = sites(20000, 7)
    maps = SparseTensor(torch.zeros(len(c), 1), c).maps
    for kernel in (2, 3):
        _, kmap = maps.downsample(1, kernel, 2)
        table = kmap.table()
        ptr, pairs = kmap.row_lists()
        assert torch.equal(native.rows_table((ptr, pairs), kernel**3, kmap.n_in), table)
        # the transposed table by native and by torch ops
        assert torch.equal(NATIVE.transpose_table(table, kmap.n_in), TORCH_OPS.transpose_table(table, kmap.n_in))
        # offset lists: the pairs of in_idx / out_idx, offset by offset, in output order
        optr, cols = kmap.offset_lists()
        for i in range(kernel**3):
            out_rows, in_rows = cols[optr[i]:optr[i + 1]].long().unbind(1)
            order = torch.argsort(kmap.out_idx[i])
            assert torch.equal(out_rows, kmap.out_idx[i][order]) and torch.equal(in_rows, kmap.in_idx[i][order])


def test_coarse_grid_beside_the_search_is_the_one_built_alone():
    """A 3x3x3 map's search also coarsens its grid (MapCache.submanifold): the stride-2 grid and
    the kernel-2 map's row lists are those built on their own, at any thread count."""
    c = sites(20000, 8)
    alone = SparseTensor(torch.zeros(len(c), 1), c).maps
    coords, kmap = alone.downsample(1, 2, 2)
    for threads in (1, 2):
        beside = SparseTensor(torch.zeros(len(c), 1), c).maps
        at_threads(threads, lambda: beside.submanifold(1, 3, 1))
        assert ("parent", 1, 2) in beside._store
        got_coords, got = beside.downsample(1, 2, 2)
        assert torch.equal(got_coords, coords)
        assert all(torch.equal(a, b) for a, b in zip(got.row_lists(), kmap.row_lists()))
        assert torch.equal(beside.keys(2)[1], alone.keys(2)[1])


def test_mirrored_lists_are_the_transpose():
    c = sites(20000, 9)
    kmap = SparseTensor(torch.zeros(len(c), 1), c).maps.submanifold(1, 3, 1)
    table = kmap.table()
    ptr, pairs = kmap.transposed().row_lists()
    assert torch.equal(native.rows_table((ptr, pairs), 27, kmap.n_in), TORCH_OPS.transpose_table(table, kmap.n_in))


def test_packed_keys_equal_the_torch_path_and_say_whether_they_ascend():
    c = sites(30000, 6)  # sorted and unique
    for grid, ascending in ((c, True), (c.flip(0), False), (torch.cat([c, c[-1:]]), False), (c[:1], True)):
        packer = NATIVE.packer(grid)
        assert TORCH_OPS.packer(grid).bounds == packer.bounds
        for dtype in (torch.int32, torch.int64):
            keys, up = native.pack_keys(grid, packer.lo, packer.place, dtype)
            assert up == ascending and torch.equal(keys, packer.pack(grid).to(dtype))
        assert TORCH_OPS.pack_keys(grid, packer)[1] == ascending


def test_a_kernels_deltas_are_its_offsets_deltas():
    packer = CoordPacker.of(sites(1000, 2))
    offsets = kernel_offsets(5, 2)
    # a shift by o moves a key by its delta
    c = torch.tensor([[0, 3, -2, 5]], dtype=torch.int32)
    moved = torch.cat([c[:, :1].expand(len(offsets), 1), c[:, 1:] + torch.tensor(offsets, dtype=torch.int32)], 1)
    assert (packer.pack(moved) - packer.pack(c)).tolist() == packer.deltas(offsets)
    with pytest.raises(ValueError, match=r"offset \(0, -9, 1\) exceeds"):
        packer.deltas([(0, 0, 0), (0, -9, 1)])


def test_voxelize_and_coarse_grids_equal_the_torch_path_bit_for_bit():
    g = torch.Generator().manual_seed(3)
    points = torch.cat([torch.randn(60000, 3, generator=g) * 20, torch.rand(60000, 1, generator=g)], 1)
    got = at_threads(2, lambda: voxelize(points, 0.2))
    with native.torch_ops_only():
        want = voxelize(points, 0.2)
    assert all(torch.equal(a, b) for a, b in zip(got, want))
    with pytest.raises(ValueError, match="too far"):
        voxelize(torch.tensor([[3e8, 0.0, 0.0]]), 0.2)
    for bad in (points[:, :4].clone(), torch.cat([points, points[:, :1]], 1)):  # 4 and 5 columns
        bad[1000, -1] = float("inf")  # a feature, not a coordinate
        with pytest.raises(ValueError, match="NaN or inf"):
            voxelize(bad, 0.2)
    # sorted and shuffled sites, factors with and without a shift; dense sites fill whole blocks
    c = sites(30000, 4)
    for grid in (c, c[torch.randperm(len(c), generator=g)], sites(30000, 5, extent=8)):
        packer = CoordPacker.of(grid)
        for factor in (2, 3, 4):
            got = NATIVE.coarsen(grid, packer, factor)
            want = TORCH_OPS.coarsen(grid, packer, factor)
            assert all(torch.equal(a, b) for a, b in zip(got[1:5], want[1:5]))
            # the kernel = stride conv's row lists: those of its gather table (kmap.child_table)
            _, keys, _, inverse, codes, lists = got
            table = child_table(codes, inverse, len(keys), factor**3)[:len(keys)]
            assert all(torch.equal(a, b) for a, b in zip(lists, native.row_lists(table, len(grid))))
            assert want[5] is None


def test_convs_and_gradients_equal_the_torch_path():
    """Forward, input and weight gradients of the native path against the gather-GEMM-scatter
    path, at 16 and 72 output channels (row and blocked kernels, a remainder of 8)."""
    c = sites(20000, 5)
    for cin, cout in ((16, 16), (40, 72), (3, 5)):
        kmap = SparseTensor(torch.zeros(len(c), 1), c).maps.submanifold(1, 3, 1)
        g = torch.Generator().manual_seed(cout)
        x = torch.randn(kmap.n_in, cin, generator=g)
        w = torch.randn(27, cin, cout, generator=g)
        grad = torch.randn(kmap.n_out, cout, generator=g)
        got = [NATIVE.conv_forward(x, w, kmap), *NATIVE.conv_backward(x, w, kmap, grad, True, True)]
        want = [TORCH_OPS.conv_forward(x, w, kmap), *TORCH_OPS.conv_backward(x, w, kmap, grad, True, True)]
        for a, b in zip(got, want):
            torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-3)


def _python(code: str, **env) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                          env={**os.environ, **env})


def test_falls_back_to_torch_ops_without_a_compiler(tmp_path):
    code = ("import torch, warnings; from lidarnav import sparse\n"
            "with warnings.catch_warnings(record=True) as w:\n"
            "    warnings.simplefilter('always')\n"
            "    ok = sparse.backend_for(torch.zeros(0)) is sparse.NATIVE\n"
            "x = sparse.SparseTensor(torch.ones(3, 2), torch.tensor([[0, 0, 0, 0], [0, 0, 0, 1], [0, 1, 0, 0]]))\n"
            "y = sparse.SubMConv3d(2, 4)(x)\n"
            "print(ok, len(y), [str(m.message) for m in w])")
    out = _python(code, CXX=str(tmp_path / "no-such-compiler"), LIDARNAV_CACHE_DIR=str(tmp_path))
    assert out.returncode == 0, out.stderr
    assert out.stdout.startswith("False 3") and "using torch ops" in out.stdout
    out = _python(code, LIDARNAV_NATIVE="0")
    assert out.stdout.startswith("False 3") and "using torch ops" not in out.stdout


def test_library_path_is_the_loaded_library():
    path = native.library_path()
    assert path is not None and path.exists() and path.suffix == ".so"
