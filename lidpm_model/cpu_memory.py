"""Freed CPU memory kept in the process, so large activations reuse it instead of faulting fresh pages.

glibc's ``malloc`` serves every block above 32 MB with its own ``mmap`` and unmaps it on ``free``. A forward
pass at the paper size allocates hundreds of such blocks (180K voxels x 96 channels of float32 is 69 MB), so
each new activation, gather or GEMM output is fresh memory the kernel must fault in and zero page by page: on
the 2-core VM of benchmarks/RESULTS.md an out-of-place op over such a tensor (``x - m``, ``relu(x)``) took 5-6x
the time of the same op writing into memory already touched. :func:`keep_freed_memory` makes ``malloc`` take
every block from its heap (``M_MMAP_MAX = 0``) and never hand freed heap memory back (``M_TRIM_THRESHOLD`` at
its maximum): after the first pass the process reuses its own pages. Results are bit-for-bit the same; the
cost is that the process keeps its peak memory until it exits. GPU memory is unaffected (CUDA has its own
caching allocator); on other C libraries nothing happens.
"""

from __future__ import annotations

import ctypes
import sys

M_TRIM_THRESHOLD = -1  # glibc malloc.h
M_MMAP_MAX = -4
_applied = False


def keep_freed_memory() -> bool:
    """Serve all allocations from the heap and keep freed memory (glibc only; once per process). Returns
    whether the settings are in effect."""
    global _applied
    if _applied:
        return True
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(None)
        mallopt = libc.mallopt
    except (OSError, AttributeError):  # not glibc (musl has no mallopt)
        return False
    mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
    mallopt.restype = ctypes.c_int
    _applied = bool(mallopt(M_MMAP_MAX, 0)) and bool(mallopt(M_TRIM_THRESHOLD, 2**31 - 1))
    return _applied
