"""Chunk buffers that live as long as the recorder: no megabyte allocations per chunk.

mcap 1.x's `Writer` builds each chunk in a fresh `BytesIO` (its `ChunkBuilder`), copies
it out, compresses it into a fresh `bytes`, then builds the chunk record in another
`BytesIO` and copies that out too: three or four buffers of up to `chunk_size`,
allocated and freed for every chunk (several a second at 200 kHz). Wherever glibc puts
them they cost: in the heap they fragment it (the recorder's memory crept up), each in
its own mapping they are fresh zeroed pages, page-faulted in and unmapped every chunk.

`ChunkBuffers` holds three `ReusedBuffer`s (mcap's `RecordBuilder` interface over one
`bytearray` that is rewritten, never freed): the chunk being built, the records written
to the file (the chunk record and its message indexes) and the compressed data.
`install(writer, buffers)` puts the first two into a `Writer`; the stand-ins for the
`zstandard` and `lz4` modules inside `mcap.writer` (`ZstdShim`, `Lz4Shim`) compress
into the third, at the level `select` set for this thread (mcap fixes zstd at 3). The
buffers grow to their high-water mark (about a chunk each) and stay there, across
chunks and files; mcap's own record code writes every byte, so files are unchanged.

If a future mcap changes what this relies on (the private attributes, or a write and
read back with these buffers that does not round-trip, checked once per process), the
writer keeps its own buffers, with one warning: it costs memory churn, never a recording.
"""

from __future__ import annotations

import contextlib
import io
import logging
import struct
import threading
from collections.abc import Iterator
from typing import Any

import lz4.frame  # type: ignore[import-untyped]
import mcap.writer as _mcap_writer
import zstandard
from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode

log = logging.getLogger(__name__)

DEFAULT_ZSTD_LEVEL = 3  # zstandard's own default, what mcap always used
LZ4_PIECE = 64 * 1024  # lz4 input per call: its output pieces stay small heap blocks

_RECORD_HEAD = struct.Struct("<BQ")
_LENGTH = struct.Struct("<Q")


class ReusedBuffer(RecordBuilder):
    """mcap's `RecordBuilder`, writing into one bytearray that is kept: `end()` returns a
    view of what was written and starts over at offset 0 without freeing anything."""

    def __init__(self, capacity: int = 0) -> None:
        self._buf = bytearray(capacity)
        self._view = memoryview(self._buf)  # writes go through it: no temporary copy
        self._pos = 0
        self._record_start_offset = 0
        self.grown = 0  # times the bytearray was replaced by a larger one
        self.replaced = 0  # times a view still alive forced a fresh bytearray

    @property
    def count(self) -> int:
        return self._pos

    @property
    def capacity(self) -> int:
        return len(self._buf)

    def start_record(self, opcode: Opcode) -> None:
        self._record_start_offset = self._pos
        self.write(_RECORD_HEAD.pack(opcode, 0))  # length patched by finish_record

    def finish_record(self) -> None:
        start = self._record_start_offset
        _LENGTH.pack_into(self._buf, start + 1, self._pos - start - 9)

    def end(self) -> memoryview:  # mcap's returns bytes; a view serves its callers
        """What was written (a view, valid until the next write), and start over."""
        view = self._view[: self._pos]
        self._pos = 0
        return view

    def write(self, data: bytes | bytearray | memoryview) -> int:
        if not isinstance(data, bytes | bytearray):  # any buffer, as bytes (len, format)
            data = memoryview(data).cast("B")
        pos = self._pos
        if pos == 0:
            self._check_released()
        end = pos + len(data)
        if end > len(self._buf):
            self._grow(end)
        self._view[pos:end] = data  # (a bytearray's own slice assignment copies it first)
        self._pos = end
        return end - pos  # what a file's write returns (zstandard's stream_writer checks)

    def reset(self) -> None:
        self._pos = 0

    def _grow(self, need: int) -> None:
        # A few times in a process's life, up to the largest chunk (plus a quarter)
        new = bytearray(max(need + need // 4, 64 * 1024))
        memoryview(new)[: self._pos] = self._view[: self._pos]
        self._view.release()
        self._buf, self._view = new, memoryview(new)
        self.grown += 1

    def _check_released(self) -> None:
        # Starting over while a view from end() is alive would change bytes under its
        # holder: a bytearray refuses to resize while exported, so this probe (an append
        # within its allocation, then a pop) tells, and such a holder keeps the old one.
        buf = self._buf
        self._view.release()  # its own view aside
        try:
            buf.append(0)
            buf.pop()
        except BufferError:
            buf = self._buf = bytearray(len(buf))
            self.replaced += 1
            if self.replaced == 1:
                log.warning("an mcap buffer was still in use when reused: a fresh one was "
                            "allocated (chunks stay correct, memory churns)")
        self._view = memoryview(buf)


class ChunkBuffers:
    """The three buffers of a recorder's chunks (see the module's docstring)."""

    def __init__(self) -> None:
        self.chunk = ReusedBuffer()  # messages of the chunk being built
        self.record = ReusedBuffer()  # records on their way to the file
        self.compressed = ReusedBuffer()  # the chunk's compressed data

    def all(self) -> tuple[ReusedBuffer, ReusedBuffer, ReusedBuffer]:
        return self.chunk, self.record, self.compressed


class _Context(threading.local):
    level: int = DEFAULT_ZSTD_LEVEL
    out: ReusedBuffer | None = None


_context = _Context()


def _select(level: int, buffers: ChunkBuffers | None) -> None:
    """The zstd level and the buffers of the Writer this thread is about to call (a chunk
    may close in any call that adds to it): compression goes into `buffers.compressed`,
    or into fresh bytes without buffers."""
    _context.level = int(level)
    _context.out = None if buffers is None else buffers.compressed


@contextlib.contextmanager
def selected(level: int, buffers: ChunkBuffers | None) -> Iterator[None]:
    """`_select` for the calls inside the block only, then back to what was selected
    before: any other mcap Writer of this thread (a lab tool writing its own file in
    the recorder's thread) compresses at mcap's own level into fresh bytes, never into
    a recorder's buffers."""
    saved = (_context.level, _context.out)
    _select(level, buffers)
    try:
        yield
    finally:
        _context.level, _context.out = saved


class ZstdShim:
    """Stands in for the `zstandard` module inside `mcap.writer`, which calls
    `zstandard.compress(data)` (level 3, a fresh context and output every chunk).

    One compressor per level and thread is kept; with a buffer selected, the frame
    (the same format, its size in the header) is streamed into it in pieces."""

    def __init__(self) -> None:
        self._local = threading.local()

    @property
    def level(self) -> int:
        return _context.level

    @level.setter
    def level(self, value: int) -> None:
        _context.level = int(value)

    def compressor(self, level: int) -> zstandard.ZstdCompressor:
        cache: dict[int, zstandard.ZstdCompressor] = self._local.__dict__.setdefault(
            "compressors", {})
        c = cache.get(level)
        if c is None:
            c = cache[level] = zstandard.ZstdCompressor(level=level)
        return c

    def compress(self, data: bytes | memoryview) -> bytes | memoryview:
        c = self.compressor(_context.level)
        out = _context.out
        if out is None:
            return bytes(c.compress(data))
        out.reset()
        with c.stream_writer(out, size=len(data), closefd=False) as w:
            w.write(data)
        return out.end()

    def __getattr__(self, name: str) -> object:  # anything else mcap may use
        return getattr(zstandard, name)


class _Lz4Frame:
    """`lz4.frame` as `mcap.writer` uses it: `compress(data)` (the same frame format,
    its content size stored), into the selected buffer when there is one."""

    def compress(self, data: bytes | memoryview) -> bytes | memoryview:
        out = _context.out
        if out is None:
            return bytes(lz4.frame.compress(data))
        out.reset()
        view = memoryview(data)
        c = lz4.frame.LZ4FrameCompressor()
        out.write(c.begin(len(view)))
        for i in range(0, len(view), LZ4_PIECE):
            out.write(c.compress(view[i:i + LZ4_PIECE]))
        out.write(c.flush())
        return out.end()

    def __getattr__(self, name: str) -> object:
        return getattr(lz4.frame, name)


class Lz4Shim:
    """Stands in for the `lz4` package inside `mcap.writer` (`lz4.frame.compress`)."""

    frame = _Lz4Frame()

    def __getattr__(self, name: str) -> object:
        return getattr(lz4, name)


ZSTD = ZstdShim()
LZ4 = Lz4Shim()


def _swap_compressors() -> tuple[bool, bool]:
    """Put the shims in mcap.writer where it uses the real modules; (zstd, lz4) swapped."""
    zstd_ok = getattr(_mcap_writer, "zstandard", None) in (zstandard, ZSTD)
    if zstd_ok:
        setattr(_mcap_writer, "zstandard", ZSTD)  # noqa: B010 (module attribute swap)
    else:  # a future mcap that no longer calls zstandard.compress: say so, do not break
        log.warning("mcap.writer does not use zstandard.compress: recorder.zstd_level is "
                    "ignored")
    lz4_ok = getattr(_mcap_writer, "lz4", None) in (lz4, LZ4)
    if lz4_ok:
        setattr(_mcap_writer, "lz4", LZ4)  # noqa: B010
    return zstd_ok, lz4_ok


_SWAPPED = _swap_compressors()


def zstd_level_applies() -> bool:
    """Whether the mcap writer compresses zstd through the shim (level, buffer)."""
    return getattr(_mcap_writer, "zstandard", None) is ZSTD


def _builders(writer: Any) -> tuple[Any, Any] | None:
    """mcap's Writer's record builder and chunk builder, if laid out as expected."""
    rb = getattr(writer, "_Writer__record_builder", None)
    cb = getattr(writer, "_Writer__chunk_builder", None)
    if type(rb) is not RecordBuilder or type(getattr(cb, "record_writer", None)) \
            is not RecordBuilder:
        return None
    return rb, cb


def _attach(writer: Any, buffers: ChunkBuffers) -> bool:
    found = _builders(writer)
    if found is None:
        return False
    rb, cb = found
    if rb.count or cb.count:  # something written and not yet flushed: keep it as is
        return False
    buffers.chunk.reset()
    buffers.record.reset()
    setattr(writer, "_Writer__record_builder", buffers.record)  # noqa: B010 (private)
    cb.record_writer = buffers.chunk
    return True


_checked: bool | None = None


def _self_test() -> bool:
    """A small file written with the buffers reads back identically, every compression
    (CRCs checked). Once per process; False (and a warning) if anything differs."""
    from mcap.reader import make_reader

    buffers = ChunkBuffers()
    saved = (_context.level, _context.out)
    try:
        for compression in (_mcap_writer.CompressionType.ZSTD,
                            _mcap_writer.CompressionType.LZ4,
                            _mcap_writer.CompressionType.NONE):
            sink = io.BytesIO()
            w = _mcap_writer.Writer(sink, chunk_size=4096, compression=compression)
            if not _attach(w, buffers):
                raise RuntimeError("the Writer's builders are not where expected")
            _select(DEFAULT_ZSTD_LEVEL, buffers)
            w.start(profile="", library="recording.chunks self-test")
            ch = w.register_channel("t", "", 0)
            sent = [(i, bytes([i % 251]) * (100 + 37 * i)) for i in range(60)]
            for i, payload in sent:
                w.add_message(channel_id=ch, log_time=i, data=payload, publish_time=i,
                              sequence=i)
            w.finish()
            sink.seek(0)
            got = [(m.sequence, bytes(m.data)) for _, _, m in
                   make_reader(sink, validate_crcs=True).iter_messages()]
            if got != sent:
                raise RuntimeError(f"{compression.name}: messages differ on reading back")
    except Exception as exc:
        log.warning("mcap %s: chunks are built in mcap's own buffers, not reused ones "
                    "(memory churns every chunk): %s", _mcap_writer.__version__, exc)
        return False
    finally:
        _context.level, _context.out = saved
    return True


def available() -> bool:
    """Whether this mcap's Writer can use reused buffers (checked once per process: a
    warning, and False, where it differs from what they rely on)."""
    global _checked
    if _checked is None:
        _checked = _self_test()
    return _checked


def install(writer: Any, buffers: ChunkBuffers) -> bool:
    """Make `writer` (a fresh mcap Writer) build its chunks and records in `buffers`.

    True when done; False where this mcap differs from what the buffers rely on (see
    `available`): the writer then works as it always did."""
    return available() and _attach(writer, buffers)
