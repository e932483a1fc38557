"""The engine's native CPU path (_index.cpp): the index work and the convolutions.

On a few CPU cores the index work of a pass (unique voxels, kernel maps, scatter orders) is a
long chain of small torch ops, dominated by sorts and dispatch, and a gather-GEMM-scatter conv
moves every pair's row through memory twice. _index.cpp does each index step in linear loops and
radix sorts, and the convolutions (forward, input and weight gradients) row by row from CSR row
lists, each output's sum in registers (fixed order: the same bits at any thread count). It is
plain C++ without torch headers, compiled with the system compiler (``$CXX``, else ``c++``) on
first use into a cache (``$LIDARNAV_CACHE_DIR``, else ``~/.cache/lidarnav``) keyed by its source,
flags and CPU, and called through ctypes on the tensors' memory.

This module is the bindings alone: each function runs natively, on CPU tensors of the types it
names. Which path runs is backend.py's choice: backend.Native calls these, backend.TorchOps does
the same steps in torch ops. The library is off when ``LIDARNAV_NATIVE=0``, inside
``torch_ops_only()``, and when no compiler is found (with one warning).
"""

from __future__ import annotations

import ctypes
import functools
import hashlib
import os
import platform
import shutil
import subprocess
import tempfile
import warnings
from contextlib import contextmanager
from pathlib import Path

import torch

_SOURCE = Path(__file__).with_name("_index.cpp")
# -fopenmp: the library needs libgomp.so.1, which the torch process has already loaded (torch
# runs on OpenMP), so both share one thread pool
_FLAGS = ["-O3", "-march=native", "-ffp-contract=fast", "-std=c++17", "-shared", "-fPIC", "-fopenmp"]
_forced_off = 0


def _cache_dir() -> Path:
    base = os.environ.get("LIDARNAV_CACHE_DIR") or os.path.join(
        os.environ.get("XDG_CACHE_HOME") or os.path.expanduser("~/.cache"), "lidarnav")
    return Path(base) / "native"


def _cpu() -> str:
    """What -march=native compiles for: the CPU's feature flags where Linux lists them."""
    try:
        with open("/proc/cpuinfo") as info:
            return next((line for line in info if line.startswith(("flags", "Features"))), platform.processor())
    except OSError:
        return platform.processor()


def _build(compiler: str) -> Path:
    """The shared library of _index.cpp, compiled once per source, compiler, flags and CPU. Written
    to a temporary name and renamed, so concurrent first uses (DataLoader workers, DDP ranks)
    never load a half-written file."""
    source = _SOURCE.read_bytes()
    tag = hashlib.sha256(source + " ".join([compiler, *_FLAGS, platform.machine(), _cpu()]).encode()).hexdigest()[:16]
    target = _cache_dir() / f"index-{tag}.so"
    if target.exists():
        return target
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(suffix=".so", dir=target.parent)
    os.close(fd)
    try:
        subprocess.run([compiler, *_FLAGS, str(_SOURCE), "-o", tmp], check=True, capture_output=True, text=True)
        os.replace(tmp, target)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)
    return target


@functools.lru_cache(maxsize=None)
def _library() -> ctypes.CDLL | None:
    if os.environ.get("LIDARNAV_NATIVE", "1") == "0":
        return None
    compiler = os.environ.get("CXX") or shutil.which("c++") or shutil.which("g++") or shutil.which("clang++")
    try:
        if compiler is None:
            raise OSError("no C++ compiler found (set CXX)")
        lib = ctypes.CDLL(str(_build(compiler)))
    except (OSError, subprocess.CalledProcessError) as err:
        lines = err.stderr.splitlines() if isinstance(err, subprocess.CalledProcessError) and err.stderr else []
        detail = next((line for line in lines if "error" in line), lines[-1] if lines else err)
        warnings.warn(f"lidarnav.sparse: native index primitives unavailable ({detail}); "
                      "using torch ops, which are slower on CPU", RuntimeWarning, stacklevel=3)
        return None
    i64, ptr = ctypes.c_int64, ctypes.c_void_p
    for name, args, res in [
        ("ln_voxelize", [ptr, i64, i64, ctypes.c_float, ptr, ptr, ptr, i64], i64),
        ("ln_filter_points", [ptr, i64, i64, ctypes.c_float, ptr], i64),
        ("ln_coarsen", [ptr, i64], None),
        ("ln_unique_inverse_i32", [ptr, i64, ptr, ptr, i64], i64),
        ("ln_unique_inverse_i64", [ptr, i64, ptr, ptr, i64], i64),
        ("ln_bounds", [ptr, i64, ptr, ptr], None),
        ("ln_pack_keys_i32", [ptr, i64, ptr, ptr, ptr], i64),
        ("ln_pack_keys_i64", [ptr, i64, ptr, ptr, ptr], i64),
        ("ln_neighbour_rows_i32", [ptr, i64, ptr, i64, ptr, ptr, i64, ptr], i64),
        ("ln_neighbour_rows_i64", [ptr, i64, ptr, i64, ptr, ptr, i64, ptr], i64),
        ("ln_rows_table", [ptr, ptr, i64, i64, i64, ptr], None),
        ("ln_count_half", [ptr, i64, i64, ptr], None),
        ("ln_compact_half", [ptr, i64, i64, ptr, ptr], None),
        ("ln_row_ptr", [ptr, i64, i64, i64, i64, i64, ptr, i64], None),
        ("ln_row_pairs", [ptr, i64, i64, i64, i64, i64, ptr, ptr, i64], None),
        ("ln_list_conv", [ptr, i64, ptr, ptr, i64, i64, ptr, i64, ptr, ptr, ptr, ptr, i64, i64], None),
        ("ln_transpose_table", [ptr, i64, i64, i64, i64, i64, ptr], None),
        ("ln_offset_pairs", [ptr, ptr, i64, i64, ptr, ptr], None),
        ("ln_mirror_rows", [ptr, ptr, i64, i64, ptr], None),
        ("ln_weight_grad", [ptr, i64, ptr, i64, ptr, ptr, i64, ptr, i64], None),
        ("ln_bin_order_i32", [ptr, i64, i64, ptr, ptr], i64),
        ("ln_bin_order_i64", [ptr, i64, i64, ptr, ptr], i64),
    ]:
        fn = getattr(lib, name)
        fn.argtypes, fn.restype = args, res
    return lib


def library_path() -> Path | None:
    """The compiled library in use, or None when the torch ops run instead."""
    lib = _library()
    return Path(lib._name) if lib is not None else None


def enabled() -> bool:
    """Whether the library is loaded and not switched off (torch_ops_only)."""
    return not _forced_off and _library() is not None


@contextmanager
def torch_ops_only():
    """Run the engine on torch ops alone inside the block, as on CUDA (backend.backend_for picks
    TorchOps): for tests and comparisons."""
    global _forced_off
    _forced_off += 1
    try:
        yield
    finally:
        _forced_off -= 1


_SUFFIX = {torch.int32: "i32", torch.int64: "i64"}


def _p(t: torch.Tensor) -> int:
    return t.data_ptr()


def _int64(values: list[int]) -> ctypes.Array:
    """Python ints as the int64 array an entry point reads (bounds, place values, key shifts): a
    ctypes array, which costs a fraction of a tensor's making."""
    return (ctypes.c_int64 * len(values))(*values)


def _contiguous(t: torch.Tensor, dtype: torch.dtype | None = None) -> torch.Tensor:
    if dtype is not None and t.dtype != dtype:
        t = t.to(dtype)
    return t.contiguous()


def unique_inverse(keys: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """torch.unique(keys, sorted=True, return_inverse=True) of int32 or int64 keys [n]."""
    keys = _contiguous(keys)
    n = keys.numel()
    uniq = torch.empty_like(keys)
    inverse = torch.empty(n, dtype=torch.int64)
    m = getattr(_library(), f"ln_unique_inverse_{_SUFFIX[keys.dtype]}")(_p(keys), n, _p(uniq), _p(inverse),
                                                                         torch.get_num_threads())
    return uniq[:m].clone(), inverse


def filter_points(points: torch.Tensor, min_range: float) -> torch.Tensor:
    """The finite rows of float32 points [N, C] at least min_range from the origin, in order
    (data.points.filter_points has the torch path and gives the same rows)."""
    points = _contiguous(points)
    n, c = points.shape
    out = torch.empty(n, c, dtype=torch.float32)
    m = _library().ln_filter_points(_p(points), n, c, min_range * min_range, _p(out))
    return out[:m].clone()


def voxelize(points: torch.Tensor, voxel_size: float) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None:
    """Float32 points [N, C] -> (coords int32 [M, 3], mean feats [M, C], inverse int64 [N]), the
    same as the torch path (coords.quantize), bit for bit; None when a value is not finite or a
    voxel lies too far out for int32 coords (the torch path says which)."""
    points = _contiguous(points)
    n, c = points.shape
    coords = torch.empty(n, 3, dtype=torch.int32)
    feats = torch.empty(n, c, dtype=torch.float32)
    inverse = torch.empty(n, dtype=torch.int64)
    m = _library().ln_voxelize(_p(points), n, c, voxel_size, _p(coords), _p(feats), _p(inverse),
                               torch.get_num_threads())
    if m < 0:
        return None
    return coords[:m].clone(), feats[:m].clone(), inverse


class Coarsening:
    """The stride-`factor` grid over sites [N, 4] int32 (coords.coarse_keys is the torch path)
    whose coarse packer has bounds `lo` and place values `place`, run alone (run) or
    beside a neighbour search (neighbour_rows). result(): coarse coords [M, 4] int32 in key order,
    their int64 keys sum((coord - lo) * place), the coarse row of every site, its block code, and
    the row lists (row_lists) of the strided conv with kernel = stride, whose gather table is
    kmap.child_table: coarse row u's pairs (block code, fine row), in code order."""

    class _Job(ctypes.Structure):  # struct Coarsening in _index.cpp, field for field
        _fields_ = [("coords", ctypes.c_void_p), ("n", ctypes.c_int64), ("factor", ctypes.c_int64),
                    ("lo", ctypes.c_int64 * 4), ("place", ctypes.c_int64 * 4), ("coarse", ctypes.c_void_p),
                    ("keys", ctypes.c_void_p), ("inverse", ctypes.c_void_p), ("codes", ctypes.c_void_p),
                    ("child_ptr", ctypes.c_void_p), ("child_pairs", ctypes.c_void_p), ("m", ctypes.c_int64)]

    def __init__(self, coords: torch.Tensor, factor: int, lo: list[int], place: list[int]):
        n = coords.shape[0]
        self._tensors = {  # the job's memory: these hold it while the library writes
            "coords": _contiguous(coords, torch.int32),
            "coarse": torch.empty(n, 4, dtype=torch.int32), "keys": torch.empty(n, dtype=torch.int64),
            "inverse": torch.empty(n, dtype=torch.int64), "codes": torch.empty(n, dtype=torch.int32),
            "child_ptr": torch.empty(n + 1, dtype=torch.int64), "child_pairs": torch.empty(n, 2, dtype=torch.int32),
        }
        self.job = self._Job(n=n, factor=factor, lo=_int64(lo), place=_int64(place), m=-1,
                             **{name: _p(t) for name, t in self._tensors.items()})

    def run(self) -> "Coarsening":
        """Runs the job alone, on torch.get_num_threads() threads."""
        _library().ln_coarsen(ctypes.byref(self.job), torch.get_num_threads())
        return self

    def result(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor,
                              tuple[torch.Tensor, torch.Tensor]]:
        m, t = self.job.m, self._tensors
        # views, not copies: the room past m is a few hundred KB, where a copy is a parallel region
        return t["coarse"][:m], t["keys"][:m], t["inverse"], t["codes"], (t["child_ptr"][:m + 1], t["child_pairs"])


def bounds(coords: torch.Tensor) -> tuple[list[int], list[int]]:
    """The smallest and largest coordinate per column of sites [N > 0, 4] int32."""
    lo, hi = _int64([0] * 4), _int64([0] * 4)
    _library().ln_bounds(_p(_contiguous(coords)), coords.shape[0], lo, hi)
    return list(lo), list(hi)


def pack_keys(coords: torch.Tensor, lo: list[int], place: list[int], dtype: torch.dtype
              ) -> tuple[torch.Tensor, bool]:
    """The keys of sites [N, 4], sum((coords - lo) * place) as `dtype` (int32 or int64), and
    whether they strictly ascend."""
    coords = _contiguous(coords, torch.int32)
    keys = torch.empty(coords.shape[0], dtype=dtype)
    ascending = getattr(_library(), f"ln_pack_keys_{_SUFFIX[dtype]}")(_p(coords), coords.shape[0], _int64(lo),
                                                                      _int64(place), _p(keys))
    return keys, bool(ascending)


def neighbour_rows(keys: torch.Tensor, deltas: list[int], beside: Coarsening | None = None
                   ) -> tuple[torch.Tensor, torch.Tensor]:
    """The row lists (see row_lists) of a submanifold conv over sorted unique int32 or int64
    `keys`: site i reads row r at offset j when keys[r] = keys[i] + deltas[j], deltas
    ascending (a kernel's offsets in order). Runs on torch.get_num_threads() threads (the same
    result at any count), one of which first runs the coarsening `beside` if given."""
    keys = _contiguous(keys)
    n, kv = keys.numel(), len(deltas)
    ptr = torch.empty(n + 1, dtype=torch.int64)
    pairs = torch.empty(n * kv, 2, dtype=torch.int32)  # room for every offset; only what is found is touched
    total = getattr(_library(), f"ln_neighbour_rows_{_SUFFIX[keys.dtype]}")(
        _p(keys), n, _int64(deltas), kv, _p(ptr), _p(pairs), torch.get_num_threads(),
        None if beside is None else ctypes.byref(beside.job))
    return ptr, pairs[:total]


def rows_table(lists: tuple[torch.Tensor, torch.Tensor], kernel_volume: int, n_in: int) -> torch.Tensor:
    """The gather table [n_out, kv] int32 of row lists, n_in where none."""
    ptr, pairs = lists
    table = torch.empty(ptr.numel() - 1, kernel_volume, dtype=torch.int32)
    _library().ln_rows_table(_p(ptr), _p(pairs), ptr.numel() - 1, kernel_volume, n_in, _p(table))
    return table


def compact_half(half: torch.Tensor) -> tuple[list[int], torch.Tensor, torch.Tensor]:
    """The entries below n per row of a half table [h, n], and its (site, neighbour) pairs,
    offset-major, int64 each."""
    half = _contiguous(half, torch.int32)
    h, n = half.shape
    counts = torch.empty(h, dtype=torch.int64)
    _library().ln_count_half(_p(half), h, n, _p(counts))
    total = int(counts.sum())
    sites = torch.empty(total + 1, dtype=torch.int64)  # a spare slot (see _index.cpp)
    nbrs = torch.empty(total + 1, dtype=torch.int64)
    _library().ln_compact_half(_p(half), h, n, _p(sites), _p(nbrs))
    return counts.tolist(), sites[:total], nbrs[:total]


def bin_order(keys: torch.Tensor, bins: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The stable order of int32 or int64 keys in [0, bins) and their counts:
    (torch.sort(keys, stable=True).indices, torch.bincount(keys, minlength=bins))."""
    keys = _contiguous(keys)
    order = torch.empty(keys.numel(), dtype=torch.int64)
    counts = torch.empty(bins, dtype=torch.int64)
    if getattr(_library(), f"ln_bin_order_{_SUFFIX[keys.dtype]}")(_p(keys), keys.numel(), bins, _p(order), _p(counts)):
        raise ValueError(f"bin_order: a key lies outside [0, {bins})")
    return order, counts


def row_lists(table: torch.Tensor, n_in: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The pairs of every output row of a gather table [n_out, kv] int32 (any strides; entries
    >= n_in are none) in CSR form: row pointers int64 [n_out + 1] and the (offset, input row)
    pairs int32 [pairs, 2], each row's in offset order."""
    n_out, kv = table.shape
    lib, threads = _library(), torch.get_num_threads()
    ptr = torch.empty(n_out + 1, dtype=torch.int64)
    lib.ln_row_ptr(_p(table), table.stride(0), table.stride(1), n_out, kv, n_in, _p(ptr), threads)
    total = int(ptr[-1])
    pairs = torch.empty(total, 2, dtype=torch.int32)
    lib.ln_row_pairs(_p(table), table.stride(0), table.stride(1), n_out, kv, n_in, _p(ptr), _p(pairs), threads)
    return ptr, pairs


def list_conv(x: torch.Tensor, lists: tuple[torch.Tensor, torch.Tensor], weight: torch.Tensor,
              scale: torch.Tensor | None = None, shift: torch.Tensor | None = None,
              residual: torch.Tensor | None = None, relu: bool = False) -> torch.Tensor:
    """out[s] = sum over the pairs (k, r) of row s (row_lists) of x[r] @ weight[k],
    float32; then, fused, out * scale + shift per channel, + residual, and ReLU, each if given."""
    x, weight = x.contiguous(), weight.contiguous()
    ptr, pairs = lists
    n_out, cout = ptr.numel() - 1, weight.shape[2]
    out = torch.empty(n_out, cout, dtype=torch.float32)
    extras = [None if t is None else t.detach().to(torch.float32).contiguous() for t in (scale, shift, residual)]
    _library().ln_list_conv(_p(x), x.shape[1], _p(ptr), _p(pairs), n_out, weight.shape[0], _p(weight), cout, _p(out),
                            *[None if t is None else _p(t) for t in extras], int(relu), torch.get_num_threads())
    return out


def transpose_table(table: torch.Tensor, n_in: int) -> torch.Tensor:
    """The gather table [n_in, kv] of the transposed conv of `table` [n_out, kv]
    (entries >= n_in none): entry (i, k) the output that input i feeds at offset k, n_out where none."""
    n_out, kv = table.shape
    out = torch.empty(n_in + 1, kv, dtype=torch.int32)
    _library().ln_transpose_table(_p(table), table.stride(0), table.stride(1), n_out, kv, n_in, _p(out))
    return out[:n_in]


def mirrored_lists(lists: tuple[torch.Tensor, torch.Tensor], kernel_volume: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The row lists of a mirrored map's transpose (input i feeds output o at offset k
    exactly when o reads i at k^3 - 1 - k): the same rows, each pair's offset k read as
    k^3 - 1 - k, each row's pairs reversed so that their offsets ascend (the conv relies on it)."""
    ptr, pairs = lists
    out = torch.empty_like(pairs)
    _library().ln_mirror_rows(_p(ptr), _p(pairs), ptr.numel() - 1, kernel_volume, _p(out))
    return ptr, out


def offset_lists(lists: tuple[torch.Tensor, torch.Tensor], kernel_volume: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The pairs of row_lists regrouped offset by offset: pointers int64 [kv + 1] and
    the (output row, input row) pairs int32 [pairs, 2], each offset's in output order."""
    row_ptr, pairs = lists
    ptr = torch.empty(kernel_volume + 1, dtype=torch.int64)
    cols = torch.empty(pairs.shape[0], 2, dtype=torch.int32)
    _library().ln_offset_pairs(_p(row_ptr), _p(pairs), row_ptr.numel() - 1, kernel_volume, _p(ptr), _p(cols))
    return ptr, cols


def weight_grad(x: torch.Tensor, grad: torch.Tensor, lists: tuple[torch.Tensor, torch.Tensor]) -> torch.Tensor:
    """[kv, Cin, Cout], offset k's sum over its pairs (s, r) (offset_lists) of
    x[r]^T grad[s], float32; one thread per (offset, channel tile), pairs in a fixed order (the
    same bits at any thread count)."""
    x, grad = x.contiguous(), grad.contiguous()
    ptr, cols = lists
    dw = torch.empty(ptr.numel() - 1, x.shape[1], grad.shape[1], dtype=torch.float32)
    _library().ln_weight_grad(_p(x), x.shape[1], _p(grad), grad.shape[1], _p(ptr), _p(cols), ptr.numel() - 1,
                              _p(dw), torch.get_num_threads())
    return dw
