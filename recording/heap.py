"""The recorder's C heap (glibc): large blocks kept out of harm's way, free pages given back.

The recorder's memory crept up (12 MB/h at 1 kHz; BENCHMARKS.md, "Soak") because mcap
built every chunk in fresh buffers of up to `recorder.chunk_mb`, megabytes allocated and
freed every second: glibc served them from its heaps once its dynamic mmap threshold had
risen to their size, and freed heap memory stays resident while anything allocated
later sits above it. Those buffers are now kept and reused (recording.chunks); what
still comes and goes is the messages (up to a few MB each at 200 kHz), which are best
served from the heap, where a freed message's pages serve the next one, rather than
each by a fresh mapping (zeroed pages faulted in, then unmapped: that cost 10-15 % of
a core at 200 kHz).

- `pin_thresholds()` (glibc's `mallopt`, once at the start of the recorder process, when
  its chunk buffers are reused): blocks up to 32 MB come from the heap, and free() gives
  the heap's top back only above 64 MB (both fixed: glibc's dynamic threshold stops);
- `pin_mmap_threshold()`: the other way round, for chunk buffers that are not reused
  (a future mcap they do not fit): every block above 256 KB is its own mapping,
  unmapped when freed, so such buffers never enter (and fragment) the heap;
- `trim()` (glibc's `malloc_trim(0)`: every arena, free pages inside the heaps included)
  returns the free pages the heaps hold; the recorder calls it after a chunk at most
  every `trim_seconds` (10 s) and after each file (about 0.02 ms a call).

Elsewhere (musl, macOS, Windows) there are no such calls: they are then no-ops that say
so by returning False, and nothing else changes.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import logging
from collections.abc import Callable
from typing import Any

log = logging.getLogger(__name__)

_Trim = Callable[[int], int]

M_TRIM_THRESHOLD = -1  # glibc's malloc.h
M_MMAP_THRESHOLD = -3
MMAP_THRESHOLD = 256 * 1024  # glibc's dynamic threshold starts at 128 KB and rises to 32 MB
# With the chunk buffers reused (recording.chunks), what is left to churn is the messages
# (up to a few MB each at 200 kHz): served from the heap, their pages are reused from one
# message to the next instead of faulted in fresh each time.
HEAP_MMAP_THRESHOLD = 32 * 1024 * 1024  # glibc's largest (HEAP_MAX_SIZE / 2, 64-bit)
HEAP_TRIM_THRESHOLD = 64 * 1024 * 1024  # free() leaves the heap's top; trim() returns it


def _libc_function(name: str) -> Any:
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or None)
        return getattr(libc, name)  # AttributeError where the C library has none
    except (OSError, AttributeError, TypeError):  # TypeError: CDLL(None) on Windows
        return None


def _find_malloc_trim() -> _Trim | None:
    fn = _libc_function("malloc_trim")
    if fn is None:
        return None
    fn.argtypes = [ctypes.c_size_t]
    fn.restype = ctypes.c_int
    return fn


def _find_mallopt() -> Callable[[int, int], int] | None:
    fn = _libc_function("mallopt")
    if fn is None or _malloc_trim is None:  # the option numbers are glibc's
        return None
    fn.argtypes = [ctypes.c_int, ctypes.c_int]
    fn.restype = ctypes.c_int
    return fn


_malloc_trim: _Trim | None = _find_malloc_trim()
_mallopt: Callable[[int, int], int] | None = _find_mallopt()


def available() -> bool:
    """Whether this C library can give freed heap memory back (glibc)."""
    return _malloc_trim is not None


def pin_mmap_threshold(nbytes: int = MMAP_THRESHOLD) -> bool:
    """Serve every allocation above `nbytes` by its own mapping, for the whole process:
    freed, it is unmapped at once. True when set (glibc), False where unsupported."""
    fn = _mallopt
    if fn is None:
        return False
    try:
        return bool(fn(M_MMAP_THRESHOLD, int(nbytes)))  # 1 on success
    except Exception:
        log.debug("mallopt failed", exc_info=True)
        return False


def pin_thresholds(mmap_bytes: int = HEAP_MMAP_THRESHOLD,
                   trim_bytes: int = HEAP_TRIM_THRESHOLD) -> bool:
    """Serve blocks up to `mmap_bytes` from the heap, and let free() give the heap's top
    back only above `trim_bytes` (both fixed: glibc's dynamic adjustment stops). Meant
    for a process whose large buffers are kept (recording.chunks), with `trim()` called
    now and then. True when both were set (glibc), False where unsupported."""
    fn = _mallopt
    if fn is None:
        return False
    try:
        return bool(fn(M_MMAP_THRESHOLD, int(mmap_bytes))) and \
            bool(fn(M_TRIM_THRESHOLD, int(trim_bytes)))
    except Exception:
        log.debug("mallopt failed", exc_info=True)
        return False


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
