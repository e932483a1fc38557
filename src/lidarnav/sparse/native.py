"""The engine's native CPU path (_index.cpp): index primitives and the forward convolution.

On a few CPU cores the index work of a pass (unique voxels, kernel maps, scatter orders) is a
long chain of small torch ops, dominated by sorts and dispatch, and a gather-GEMM-scatter conv
moves every pair's row through memory twice. _index.cpp does each index step in one linear loop
(one radix sort for unique keys), and the forward conv row by row from a gather table, each
output's sum in registers (fixed order: the same bits at any thread count). It is plain C++
without torch headers, compiled with the system compiler (``$CXX``, else ``c++``) on first use
into a cache (``$LIDARNAV_CACHE_DIR``, else ``~/.cache/lidarnav``) keyed by its source, flags and
CPU, and called through ctypes on the tensors' memory.

Every step has a torch-op twin: it runs on CUDA, for float64, on CPU when no compiler is found
(with one warning), and when ``LIDARNAV_NATIVE=0`` or inside ``torch_ops_only()``. Index results
are equal on both paths and conv results equal to rounding; the tests check both paths against
the dense references and each other. The backward always runs the torch ops.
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
        detail = err.stderr.strip().splitlines()[-1] if isinstance(err, subprocess.CalledProcessError) and err.stderr else err
        warnings.warn(f"lidarnav.sparse: native index primitives unavailable ({detail}); "
                      "using torch ops, which are slower on CPU", RuntimeWarning, stacklevel=3)
        return None
    i64, ptr = ctypes.c_int64, ctypes.c_void_p
    for name, args, res in [
        ("ln_unique_inverse_i32", [ptr, i64, ptr, ptr], i64),
        ("ln_unique_inverse_i64", [ptr, i64, ptr, ptr], i64),
        ("ln_neighbour_table_i32", [ptr, i64, ptr, i64, ptr, i64], None),
        ("ln_neighbour_table_i64", [ptr, i64, ptr, i64, ptr, i64], None),
        ("ln_count_half", [ptr, i64, i64, ptr], None),
        ("ln_compact_half", [ptr, i64, i64, ptr, ptr], None),
        ("ln_row_ptr", [ptr, i64, i64, i64, i64, i64, ptr, i64], None),
        ("ln_row_pairs", [ptr, i64, i64, i64, i64, i64, ptr, ptr, i64], None),
        ("ln_list_conv", [ptr, i64, ptr, ptr, i64, i64, ptr, i64, ptr, i64], None),
        ("ln_bin_order_i32", [ptr, i64, i64, ptr, ptr], i64),
        ("ln_bin_order_i64", [ptr, i64, i64, ptr, ptr], i64),
    ]:
        fn = getattr(lib, name)
        fn.argtypes, fn.restype = args, res
    return lib


def available(t: torch.Tensor) -> bool:
    """Whether the native primitives serve tensor `t` (a CPU tensor, library loaded, not disabled)."""
    return t.device.type == "cpu" and not _forced_off and _library() is not None


def convolves(x: torch.Tensor, weight: torch.Tensor) -> bool:
    """Whether a conv of these features and weights runs natively (float32 on CPU)."""
    return x.dtype == weight.dtype == torch.float32 and available(x)


@contextmanager
def torch_ops_only():
    """Run the engine's index work with torch ops alone, as on CUDA (for tests and comparisons)."""
    global _forced_off
    _forced_off += 1
    try:
        yield
    finally:
        _forced_off -= 1


_SUFFIX = {torch.int32: "i32", torch.int64: "i64"}


def _p(t: torch.Tensor) -> int:
    return t.data_ptr()


def _contiguous(t: torch.Tensor, dtype: torch.dtype | None = None) -> torch.Tensor:
    if dtype is not None and t.dtype != dtype:
        t = t.to(dtype)
    return t.contiguous()


def unique_inverse(keys: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """torch.unique(keys, sorted=True, return_inverse=True) of int32 or int64 keys [n]."""
    if not available(keys) or keys.dtype not in _SUFFIX:
        return torch.unique(keys, sorted=True, return_inverse=True)
    keys = _contiguous(keys)
    n = keys.numel()
    uniq = torch.empty_like(keys)
    inverse = torch.empty(n, dtype=torch.int64)
    m = getattr(_library(), f"ln_unique_inverse_{_SUFFIX[keys.dtype]}")(_p(keys), n, _p(uniq), _p(inverse))
    return uniq[:m].clone(), inverse


def neighbour_table(keys: torch.Tensor, deltas: list[int]) -> torch.Tensor:
    """Native only: [n, len(deltas)] int32, entry (i, j) the row of key keys[i] + deltas[j] in the
    sorted unique int32 or int64 `keys`, n where absent; deltas ascending (a kernel's offsets in
    order). Runs on torch.get_num_threads() threads (same result at any count)."""
    keys = _contiguous(keys)
    n, kv = keys.numel(), len(deltas)
    out = torch.empty(n, kv, dtype=torch.int32)
    shifts = torch.tensor(deltas, dtype=torch.int64)
    getattr(_library(), f"ln_neighbour_table_{_SUFFIX[keys.dtype]}")(
        _p(keys), n, _p(shifts), kv, _p(out), torch.get_num_threads())
    return out


def compact_half(half: torch.Tensor) -> tuple[list[int], torch.Tensor, torch.Tensor]:
    """Native only (kmap.map_from_half has the torch path): the entries below n per row of a half
    table [h, n], and its (site, neighbour) pairs, offset-major, int64 each."""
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
    """The stable order of integer keys in [0, bins) and their counts:
    (torch.sort(keys, stable=True).indices, torch.bincount(keys, minlength=bins)). The torch path
    sorts keys of the narrowest type, which torch's CPU sort runs 1.5-2x faster than int32."""
    if not available(keys) or keys.dtype not in _SUFFIX:
        small = torch.uint8 if bins <= 2**8 else torch.int16 if bins <= 2**15 else torch.int32
        return torch.sort(keys.to(small), stable=True).indices, torch.bincount(keys, minlength=bins)
    keys = _contiguous(keys)
    order = torch.empty(keys.numel(), dtype=torch.int64)
    counts = torch.empty(bins, dtype=torch.int64)
    if getattr(_library(), f"ln_bin_order_{_SUFFIX[keys.dtype]}")(_p(keys), keys.numel(), bins, _p(order), _p(counts)):
        raise ValueError(f"bin_order: a key lies outside [0, {bins})")
    return order, counts


def row_lists(table: torch.Tensor, n_in: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Native only: the pairs of every output row of a gather table [n_out, kv] int32 (any strides;
    entries >= n_in are none) in CSR form: row pointers int64 [n_out + 1] and the (offset, input
    row) pairs int32 [pairs, 2], each row's in offset order."""
    n_out, kv = table.shape
    lib, threads = _library(), torch.get_num_threads()
    ptr = torch.empty(n_out + 1, dtype=torch.int64)
    lib.ln_row_ptr(_p(table), table.stride(0), table.stride(1), n_out, kv, n_in, _p(ptr), threads)
    total = int(ptr[-1])
    pairs = torch.empty(total, 2, dtype=torch.int32)
    lib.ln_row_pairs(_p(table), table.stride(0), table.stride(1), n_out, kv, n_in, _p(ptr), _p(pairs), threads)
    return ptr, pairs


def list_conv(x: torch.Tensor, lists: tuple[torch.Tensor, torch.Tensor], weight: torch.Tensor) -> torch.Tensor:
    """Native only: out[s] = sum over the pairs (k, r) of row s (row_lists) of x[r] @ weight[k], float32."""
    x, weight = x.contiguous(), weight.contiguous()
    ptr, pairs = lists
    n_out, cout = ptr.numel() - 1, weight.shape[2]
    out = torch.empty(n_out, cout, dtype=torch.float32)
    _library().ln_list_conv(_p(x), x.shape[1], _p(ptr), _p(pairs), n_out, weight.shape[0], _p(weight), cout,
                            _p(out), torch.get_num_threads())
    return out
