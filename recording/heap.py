"""Give the C heap's free pages back to the OS (glibc), so the recorder's memory stays flat.

Every chunk the recorder writes goes through buffers of up to `recorder.chunk_mb` (the
chunk being built, its compressed copy, the record around it): megabytes allocated and
freed every second. glibc serves them from its heaps once its dynamic mmap threshold has
risen to their size (it does, after the first such buffer is freed), and freed heap
memory stays resident until the top of the heap is free: the process's RSS then wanders
by a few chunk sizes with what happens to sit above them (BENCHMARKS.md, "Soak").

`trim()` (glibc's `malloc_trim(0)`: every arena, free pages inside the heaps included)
returns those pages; the recorder calls it after each chunk it writes, when the chunk's
buffers are free. Elsewhere (musl, macOS, Windows) there is no such call: `trim()` is
then a no-op that says so by returning False, and nothing else changes.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import logging
from collections.abc import Callable

log = logging.getLogger(__name__)

_Trim = Callable[[int], int]


def _find_malloc_trim() -> _Trim | None:
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or None)
        fn = libc.malloc_trim  # AttributeError where the C library has none
    except (OSError, AttributeError):
        return None
    fn.argtypes = [ctypes.c_size_t]
    fn.restype = ctypes.c_int
    return fn


_malloc_trim: _Trim | None = _find_malloc_trim()


def available() -> bool:
    """Whether this C library can give freed heap memory back (glibc)."""
    return _malloc_trim is not None


def trim() -> bool:
    """Return the free pages of every malloc arena to the OS: True when that was done
    (whether or not there was anything to return), False where the C library cannot.

    Never raises: memory housekeeping must not stop a recording."""
    fn = _malloc_trim
    if fn is None:
        return False
    try:
        fn(0)  # 1 if memory was released, 0 if there was none to release
    except Exception:  # e.g. a broken binding; the recording goes on
        log.debug("malloc_trim failed", exc_info=True)
        return False
    return True
