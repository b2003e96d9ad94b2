"""Give freed memory back to the system between the loop's stages.

glibc keeps freed heap pages resident (the arenas of the matching threads, the many medium-sized
arrays of a stage), so a process's resident memory after a large stage stays at that stage's peak
and the next stage's arrays come on top. :func:`release` returns them (``malloc_trim``, as Dask's
workers do); elsewhere than glibc it is a garbage collection only.
"""
from __future__ import annotations

import ctypes
import ctypes.util
import gc
import sys
from functools import lru_cache


@lru_cache(maxsize=1)
def _malloc_trim():
    if not sys.platform.startswith("linux"):
        return None
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        trim = libc.malloc_trim
    except (OSError, AttributeError):       # musl and others have no malloc_trim
        return None
    trim.argtypes, trim.restype = [ctypes.c_size_t], ctypes.c_int
    return trim


def release() -> None:
    """Collect garbage and return the heap's free pages to the system (where the C library can)."""
    gc.collect()
    trim = _malloc_trim()
    if trim is not None:
        trim(0)
