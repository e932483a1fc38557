"""Keeping a long CPU run's heap flat: free what reference cycles hold and hand free blocks back.

Every batch's sparse tensors have other sizes, and glibc's malloc keeps the freed blocks of one
step in pieces the next cannot reuse: a CPU run's heap grew by about 30 MB a batch, to 8 GB.
And each backward pairs a kernel map with its transpose, which refer to each other (sparse.kmap:
each builds its views lazily from the other's), a cycle only Python's cyclic collector frees;
holding large tensors in few Python objects, such cycles seldom trigger it, and over an epoch
of the 40-drive caches the heap still grew to 8-10 GB. Collecting them and handing the free
blocks back every 10 steps holds it flat within the noise of the step time (every step: 30 %
slower; benchmarks/train.py --memory). The weights are the same to the bit.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import functools
import gc

# trainer steps between release_freed_memory calls
TRIM_EVERY = 10


@functools.cache
def _malloc_trim():
    """glibc's malloc_trim, or None where the C library has none (macOS, musl)."""
    try:
        return ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6").malloc_trim
    except (OSError, AttributeError):
        return None


def release_freed_memory() -> None:
    """Free what only reference cycles keep (gc.collect) and return the heap's free blocks to the
    system (glibc; elsewhere the collection only)."""
    gc.collect()
    trim = _malloc_trim()
    if trim is not None:
        trim(0)
