"""recording.heap: freed heap pages go back to the OS after each chunk; safe without glibc."""

from __future__ import annotations

import ctypes
import os
import platform
import subprocess
import sys
from pathlib import Path

import pytest

from recording import heap, reader, synth
from recording.writer import Recorder
from wire import codec
from wire.messages import TOPIC_FORCES

GLIBC = platform.system() == "Linux" and platform.libc_ver()[0] == "glibc"


def _rss() -> int:
    return int(Path("/proc/self/statm").read_text().split()[1]) * os.sysconf("SC_PAGE_SIZE")


@pytest.mark.skipif(not GLIBC, reason="malloc_trim is glibc's")
def test_trim_gives_freed_heap_pages_back() -> None:
    # 64 KB blocks come from the heap (below the 128 KB mmap threshold); every other one
    # is freed, and the ones kept between them pin the freed ones inside the heap, so
    # free() alone cannot give them back: the recorder's chunk buffers end up that way.
    libc = ctypes.CDLL(None)
    libc.malloc.restype = ctypes.c_void_p
    libc.malloc.argtypes = [ctypes.c_size_t]
    libc.free.argtypes = [ctypes.c_void_p]
    blocks = []
    for _ in range(600):
        p = libc.malloc(64 * 1024)
        ctypes.memset(p, 1, 64 * 1024)  # resident
        blocks.append(p)
    for p in blocks[::2]:
        libc.free(p)
    before = _rss()
    assert heap.available() and heap.trim()
    after = _rss()
    for p in blocks[1::2]:
        libc.free(p)
    assert before - after > 10e6, (before, after)  # 19.7 MB were freed


PINNED = """
import ctypes, sys
from pathlib import Path
from recording import heap
def rss():
    return int(Path("/proc/self/statm").read_text().split()[1]) * 4096
libc = ctypes.CDLL(None)
libc.malloc.restype = ctypes.c_void_p
libc.malloc.argtypes = [ctypes.c_size_t]
libc.free.argtypes = [ctypes.c_void_p]
assert heap.pin_mmap_threshold()
big = 8 << 20  # a chunk buffer freed: glibc would raise its threshold to 8 MB
p = libc.malloc(big); ctypes.memset(p, 1, big); libc.free(p)
before = rss()
p = libc.malloc(4 << 20); ctypes.memset(p, 1, 4 << 20)
kept = libc.malloc(100)  # allocated after it: the heap's top cannot shrink past it
libc.free(p)
print(rss() - before)
"""


@pytest.mark.skipif(not GLIBC, reason="mallopt's options are glibc's")
def test_pinned_threshold_returns_a_freed_chunk_buffer_at_once() -> None:
    # In a fresh interpreter: the setting is process-wide. Unpinned, glibc serves the
    # 4 MB block from the heap after the 8 MB one was freed, and it stays resident.
    out = subprocess.run([sys.executable, "-c", PINNED], capture_output=True, text=True,
                         cwd=Path(__file__).resolve().parents[1], timeout=60, check=True)
    assert int(out.stdout) < 1e6, out.stdout


def test_without_malloc_trim_it_is_a_no_op_and_recording_goes_on(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    class NoTrimLibc:  # a C library without malloc_trim (musl, macOS)
        def __init__(self, name: object) -> None:
            pass

    monkeypatch.setattr(ctypes, "CDLL", NoTrimLibc)
    assert heap._find_malloc_trim() is None

    def missing(name: object) -> None:
        raise OSError("no C library")

    monkeypatch.setattr(ctypes, "CDLL", missing)
    assert heap._find_malloc_trim() is None

    monkeypatch.setattr(heap, "_malloc_trim", None)
    monkeypatch.setattr(heap, "_mallopt", None)
    assert not heap.available()
    assert heap.trim() is False
    assert heap.pin_mmap_threshold() is False
    rec = Recorder(tmp_path, chunk_size=50_000)
    sent = [codec.encode(synth.force_block(i * 1000, 1000)) for i in range(5)]
    for i, p in enumerate(sent):
        rec.write(TOPIC_FORCES, p, 10**18 + i)
        rec.flush()
    rec.close()
    assert rec.trims == 0
    assert [m.payload for m in reader.iter_raw(rec.files[0])] == sent


def test_a_failing_malloc_trim_never_stops_the_recorder(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    def broken(pad: int) -> int:
        raise ctypes.ArgumentError("bad binding")

    monkeypatch.setattr(heap, "_malloc_trim", broken)
    assert heap.trim() is False
    rec = Recorder(tmp_path)
    rec.write(TOPIC_FORCES, codec.encode(synth.force_block(0, 100)), 10**18)
    rec.close()
    assert rec.counters.written == 1 and rec.counters.dropped == 0


@pytest.mark.skipif(not GLIBC, reason="malloc_trim is glibc's")
def test_the_recorder_trims_after_a_chunk_every_trim_seconds_and_at_close(
        tmp_path: Path) -> None:
    clock = [10**12]
    rec = Recorder(tmp_path, chunk_size=50_000, trim_seconds=10.0,
                   mono_clock=lambda: clock[0])
    for i in range(9):  # one chunk every 3 s (0 to 24 s): trims at 0, 12 and 24 s
        rec.write(TOPIC_FORCES, codec.encode(synth.force_block(i * 1000, 1000)), 10**18 + i)
        rec.flush()
        clock[0] += 3 * 10**9
    assert rec.trims == 3
    rec.close()
    assert rec.trims == 4  # a file closed: always
    off = Recorder(tmp_path / "off", trim_heap=False)
    off.write(TOPIC_FORCES, codec.encode(synth.force_block(0, 100)), 10**18)
    off.close()
    assert off.trims == 0
