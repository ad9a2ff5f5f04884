"""recording.chunks: chunks built in buffers reused across chunks and files.

The files must be what mcap's own buffers write (read back by the real mcap reader with
CRCs checked, through rotation and every compression), the buffers must really be
reused (no fresh pages per chunk), and a future mcap they do not fit must only cost the
reuse, never a recording.
"""

from __future__ import annotations

import io
import logging
import platform
import subprocess
import sys
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any

import mcap.writer as mcap_writer
import numpy as np
import pytest
from mcap.data_stream import RecordBuilder
from mcap.reader import make_reader
from ports import free_port

from recording import chunks, heap, synth
from recording import writer as rec_writer
from recording.service import RecorderService
from recording.writer import Recorder
from wire import bus, codec

GLIBC = platform.system() == "Linux" and platform.libc_ver()[0] == "glibc"


def _messages(n: int) -> list[tuple[str, bytes]]:
    """The daemon's own messages, several topics and sizes (compressible, not trivial)."""
    rng = np.random.default_rng(3)
    out: list[tuple[str, bytes]] = []
    for i in range(n):
        f = synth.force_block(i * 300, 100 + 97 * (i % 7))
        f.volts = np.round(rng.normal(size=f.volts.shape) * 0.01, 4)
        out.append((f.TOPIC, codec.encode(f)))
        if i % 3 == 0:
            d = synth.decoded_block(i * 300, 300)
            out.append((d.TOPIC, codec.encode(d)))
        if i % 10 == 0:
            s = synth.status(f"status {i}")
            out.append((s.TOPIC, codec.encode(s)))
    return out


def _record(directory: Path, sent: list[tuple[str, bytes]], **kw: Any) -> Recorder:
    utc = iter(range(1_800_000_000 * 10**9, 1_900_000_000 * 10**9, 10**6))
    rec = Recorder(directory, chunk_size=24_000, rotate_bytes=300_000,
                   utc_clock=lambda: next(utc), mono_clock=lambda: 0, **kw)
    for i, (topic, payload) in enumerate(sent):
        rec.write(topic, payload, 10**18 + i * 1000, 10**18 + i * 1000 - 7, i)
        if i % 25 == 24:
            rec.flush()  # the timed flush, as in the service
    rec.close()
    return rec


def _read(files: list[Path]) -> tuple[list[tuple[str, int, int, int, bytes]], int, set[str]]:
    got: list[tuple[str, int, int, int, bytes]] = []
    n_chunks = 0
    kinds: set[str] = set()
    for path in files:
        with path.open("rb") as f:
            reader = make_reader(f, validate_crcs=True)
            summary = reader.get_summary()
            assert summary is not None
            n_chunks += len(summary.chunk_indexes)
            kinds |= {c.compression for c in summary.chunk_indexes}
            assert {c.topic for c in summary.channels.values()} >= set(codec.TOPICS)
            got += [(c.topic, m.log_time, m.publish_time, m.sequence, bytes(m.data))
                    for _, c, m in reader.iter_messages()]
    return got, n_chunks, kinds


@pytest.mark.parametrize(("compression", "kind"), [("zstd", "zstd"), ("lz4", "lz4"),
                                                    ("none", "")])
def test_reused_buffers_write_what_mcaps_own_buffers_write(
        tmp_path: Path, compression: str, kind: str) -> None:
    sent = _messages(300)
    new = _record(tmp_path / "reused", sent, compression=compression)
    old = _record(tmp_path / "mcap", sent, compression=compression, reuse_buffers=False)
    assert new.reusing and not old.reusing
    got, n_chunks, kinds = _read(new.files)
    assert len(new.files) >= 4 and n_chunks >= 40 and kinds == {kind}  # rotation, chunks
    expected = [(t, 10**18 + i * 1000, 10**18 + i * 1000 - 7, i, p)
                for i, (t, p) in enumerate(sent)]
    assert got == expected
    assert _read(old.files)[0] == expected
    assert new.counters.written == len(sent) and new.counters.dropped == 0
    if compression == "none":  # nothing left to differ: the same files, byte for byte
        assert [p.read_bytes() for p in new.files] == [p.read_bytes() for p in old.files]


def test_the_buffers_are_the_same_objects_across_chunks_and_files(tmp_path: Path) -> None:
    rec = Recorder(tmp_path, chunk_size=24_000, rotate_bytes=150_000)
    assert rec.buffers is not None
    sent = _messages(400)
    for i, (topic, payload) in enumerate(sent[:100]):  # warm-up: the buffers grow
        rec.write(topic, payload, 10**18 + i)
    before = [(id(b._buf), b.capacity, b.grown) for b in rec.buffers.all()]
    files = len(rec.files)
    for i, (topic, payload) in enumerate(sent[100:]):
        rec.write(topic, payload, 10**18 + 100 + i)
    rec.close()
    assert len(rec.files) > files + 2  # rotated meanwhile
    assert [(id(b._buf), b.capacity, b.grown) for b in rec.buffers.all()] == before
    assert all(b.replaced == 0 for b in rec.buffers.all())


PAGE_FAULTS = """
import resource, sys
from recording import heap, synth
from recording.writer import Recorder
from wire import bus, codec
assert heap.pin_mmap_threshold()  # every block above 256 KB: fresh pages when allocated
reuse = sys.argv[1] == "reuse"
rec = Recorder(sys.argv[2], chunk_size=1 << 20, rotate_bytes=1 << 30,
               reuse_buffers=reuse, trim_heap=False)
payloads = [codec.encode(synth.force_block(i * 2000, 2000)) for i in range(4)]  # ~200 KB
def run(n):
    for i in range(n):
        rec.write("raw/forces", payloads[i % 4], 10**18 + i)
run(40)
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
run(200)  # ~40 chunks
faults = resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before
rec.close()
from mcap.reader import make_reader
with open(rec.files[0], "rb") as f:
    chunks = len(make_reader(f).get_summary().chunk_indexes)
print(faults, chunks)
"""


@pytest.mark.skipif(not GLIBC, reason="the threshold is glibc's")
def test_chunks_cost_no_fresh_pages_once_the_buffers_have_grown(tmp_path: Path) -> None:
    faults = {}
    for mode in ("reuse", "mcap"):
        out = subprocess.run([sys.executable, "-c", PAGE_FAULTS, mode, str(tmp_path / mode)],
                             capture_output=True, text=True, timeout=120, check=True,
                             cwd=Path(__file__).resolve().parents[1])
        n, n_chunks = map(int, out.stdout.split())
        assert n_chunks > 30
        faults[mode] = n / n_chunks  # per chunk written
    # mcap's own buffers: fresh pages for about a chunk (1 MB: 256 pages) every chunk
    assert faults["mcap"] > 128, faults
    assert faults["reuse"] < 10, faults


def test_a_view_still_held_gets_its_bytes_kept() -> None:
    buf = chunks.ReusedBuffer()
    buf.write(b"first record")
    held = buf.end()
    buf.write(b"second")  # `held` is alive: a fresh bytearray, the old bytes untouched
    assert bytes(held) == b"first record" and buf.replaced == 1
    del held
    assert bytes(buf.end()) == b"second"
    kept = buf._buf
    buf.write(b"third")
    assert buf._buf is kept and buf.replaced == 1  # released: reused again
    assert bytes(buf.end()) == b"third"
    words = np.arange(3, dtype="<u4")  # any buffer is written as its bytes
    buf.write(memoryview(words))
    assert bytes(buf.end()) == words.tobytes()


class _FutureBuilder(RecordBuilder):
    """What a future mcap might keep there: works, but is not the class relied upon."""


class _FutureWriter(mcap_writer.Writer):
    def __init__(self, *args: object, **kwargs: object) -> None:
        super().__init__(*args, **kwargs)  # type: ignore[arg-type]
        self._Writer__record_builder = _FutureBuilder()


def test_an_mcap_that_differs_costs_the_reuse_not_the_recording(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture) -> None:
    monkeypatch.setattr(chunks, "_checked", None)  # checked again, against the "future" one
    monkeypatch.setattr(mcap_writer, "Writer", _FutureWriter)
    monkeypatch.setattr(rec_writer, "Writer", _FutureWriter)
    with caplog.at_level(logging.WARNING, logger="recording.chunks"):
        assert not chunks.available()
    assert "not reused" in caplog.text and "builders are not where expected" in caplog.text
    sent = _messages(120)
    rec = _record(tmp_path, sent)
    assert rec.buffers is not None and not rec.reusing
    got, n_chunks, _ = _read(rec.files)
    assert n_chunks > 10
    assert [(t, s, p) for t, _, _, s, p in got] == [(t, i, p) for i, (t, p) in enumerate(sent)]
    assert rec.buffers.chunk.capacity == 0  # never used


@pytest.mark.parametrize("reused", [True, False])
def test_the_recorder_process_keeps_large_messages_in_the_heap_only_with_reused_buffers(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch, reused: bool) -> None:
    calls: list[str] = []
    def pinned(kind: str) -> Callable[[], bool]:
        def pin() -> bool:
            calls.append(kind)
            return True
        return pin

    monkeypatch.setattr(heap, "pin_thresholds", pinned("heap"))
    monkeypatch.setattr(heap, "pin_mmap_threshold", pinned("mmap"))
    if not reused:
        monkeypatch.setattr(chunks, "_checked", False)  # an mcap the buffers do not fit
    stop = threading.Event()
    stop.set()
    sub = bus.Subscriber(f"tcp://127.0.0.1:{free_port()}")
    rec = Recorder(tmp_path)
    try:
        RecorderService(rec, sub).run(stop)
    finally:
        sub.close()
    assert calls == ["mmap"]  # the start: 1 kHz messages never leave this setting
    assert rec.adaptive_heap is reused
    for _ in range(3):  # 1 kHz blocks: the start's setting stays
        rec.write("raw/forces", b"x" * 10_000)
    assert calls == ["mmap"]
    for _ in range(3):  # 200 kHz blocks, above the 256 KB threshold
        rec.write("raw/forces", b"y" * (heap.MMAP_THRESHOLD + 1))
    rec.close()
    assert calls == (["mmap", "heap"] if reused else ["mmap"])  # once, only when reused
    assert rec.counters.written == 6


PAGES_REUSED = """
import ctypes, resource, sys
from recording import heap
libc = ctypes.CDLL(None)
libc.malloc.restype = ctypes.c_void_p
libc.malloc.argtypes = [ctypes.c_size_t]
libc.free.argtypes = [ctypes.c_void_p]
assert (heap.pin_thresholds() if sys.argv[1] == "heap" else heap.pin_mmap_threshold())
size = 2 << 20  # a decoded block at 200 kHz
keep = libc.malloc(100)
p = libc.malloc(size); ctypes.memset(p, 1, size); libc.free(p)
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for _ in range(20):  # the next messages, one after the other
    p = libc.malloc(size); ctypes.memset(p, 1, size); libc.free(p)
print(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
"""


@pytest.mark.skipif(not GLIBC, reason="mallopt's options are glibc's")
def test_pinned_heap_thresholds_reuse_a_message_buffers_pages() -> None:
    faults = {}
    for mode in ("heap", "mmap"):
        out = subprocess.run([sys.executable, "-c", PAGES_REUSED, mode], capture_output=True,
                             text=True, timeout=60, check=True,
                             cwd=Path(__file__).resolve().parents[1])
        faults[mode] = int(out.stdout)
    assert faults["mmap"] > 20 * 400, faults  # 512 pages, freshly mapped, each time
    assert faults["heap"] < 100, faults


def _plain_mcap(level_hint: str) -> bytes:
    """A file written by a plain mcap Writer (as the lab tools write theirs)."""
    sink = io.BytesIO()
    w = mcap_writer.Writer(sink, chunk_size=4096, compression=mcap_writer.CompressionType.ZSTD)
    w.start(profile="", library=level_hint)
    ch = w.register_channel("t", "", 0)
    for i in range(50):
        w.add_message(channel_id=ch, log_time=i, data=bytes([i]) * 300, publish_time=i,
                      sequence=i)
    w.finish()
    return sink.getvalue()


def test_a_plain_writer_after_a_recorder_in_the_same_thread_is_untouched(
        tmp_path: Path) -> None:
    """The Recorder's level and buffers hold only inside its own calls: a lab tool's Writer
    later in the same thread (redecode in its local run) writes what it writes anywhere."""
    alone = _plain_mcap("x")
    rec = Recorder(tmp_path, chunk_size=2000, zstd_level=19)
    for i in range(30):
        rec.write("raw/forces", bytes([i]) * 500)
    rec.close()
    assert rec.reusing and rec.buffers is not None
    after = _plain_mcap("x")
    assert after == alone  # not level 19, not streamed into the recorder's buffer
    got = [bytes(m.data) for _, _, m in make_reader(io.BytesIO(after),
                                                     validate_crcs=True).iter_messages()]
    assert got == [bytes([i]) * 300 for i in range(50)]
