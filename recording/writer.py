"""The MCAP recorder: rotation, bounded loss on a crash, and disk errors that never block.

Layout of every file (one writer for the format, this module):

- one schema and one channel per topic (from `wire.codec.schema_for`), message
  encoding `wire.codec.ENCODING`; the payload is the exact bytes seen on ZeroMQ;
- message `log_time` = host receive time (ns), `publish_time` = the message header's
  `utc_ns`, `sequence` = the header's `seq` (mod 2**32);
- the configuration and calibration in force as two attachments (`config.toml`,
  `calibration.toml`, media type `application/toml`) and a metadata record
  `sixaxis.recording` (see `RECORDING_METADATA`) with the recorder's facts and the
  SHA-256 of both texts; every rotated file repeats them;
- chunks compressed with zstd (level `zstd_level`, default 3), lz4 or not at all
  (`compression`), closed at `chunk_size` bytes or at least every `flush_seconds`
  (default 1 s) with
  `mcap.writer.Writer.flush()`, which finalises the open chunk and writes it out:
  a `kill -9` loses at most the messages of the last second, and everything before
  the last flush is salvaged by `recording.recover`.
"""

from __future__ import annotations

import contextlib
import errno
import hashlib
import logging
import os
import socket
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Protocol

from mcap.writer import CompressionType, Writer

from recording import chunks, heap
from wire import codec

log = logging.getLogger(__name__)

RECORDING_METADATA = "sixaxis.recording"
CONFIG_ATTACHMENT = "config.toml"
CALIBRATION_ATTACHMENT = "calibration.toml"
PROFILE = "sixaxis"
FILE_PREFIX = "sixaxis-"

Opener = Callable[[Path], IO[bytes]]
StatusCallback = Callable[[str, str, dict[str, int]], None]  # (level, text, counters)


class _Clock(Protocol):
    def __call__(self) -> int: ...


def _open_exclusive(path: Path) -> IO[bytes]:
    # "x": never overwrite an existing recording, even if two recorders share a folder.
    return open(path, "xb")


def recording_name(start_utc_ns: int, index: int = 0) -> str:
    """`sixaxis-20261213T081500Z.mcap`; `...Z_001.mcap`, ... for more files in that second.

    The suffix keeps name order = time order ("_" sorts after ".", zero-padded).
    """
    stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime(start_utc_ns // 1_000_000_000))
    suffix = f"_{index:03d}" if index else ""
    return f"{FILE_PREFIX}{stamp}{suffix}.mcap"


def _base_name(path: Path) -> str:
    """The name `path` would have with index 0."""
    stem = path.stem
    if len(stem) > 4 and stem[-4] == "_" and stem[-3:].isdigit():
        stem = stem[:-4]
    return f"{stem}.mcap"


def _name_index(path: Path) -> int:
    """The index suffix of a recording name (0 when it has none)."""
    stem = path.stem
    return int(stem[-3:]) if len(stem) > 4 and stem[-4] == "_" and stem[-3:].isdigit() else 0


COMPRESSIONS: dict[str, CompressionType] = {
    "zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE,
}
DEFAULT_ZSTD_LEVEL = chunks.DEFAULT_ZSTD_LEVEL  # zstandard's own default, what mcap used
ZSTD_LEVELS = range(-7, 23)  # zstd's fast (negative) levels through its maximum

# mcap.writer compresses through recording.chunks' stand-ins for zstandard and lz4: the
# level of the Recorder calling into its Writer, into that Recorder's reused buffer.
zstd_level_applies = chunks.zstd_level_applies


def flush_chunk(writer: Writer) -> None:
    """Close the open chunk and write it out (mcap >= 1.2 has `Writer.flush`)."""
    flush = getattr(writer, "flush", None)
    if flush is not None:
        flush()
    else:  # older mcap: the private finaliser, then the stream's own flush
        getattr(writer, "_Writer__finalize_chunk")()  # noqa: B009 (name-mangled private)


@dataclass
class RecorderCounters:
    """Monotonic counters, also published on the status topic."""

    received: int = 0
    written: int = 0  # messages on disk in a flushed chunk (survive a kill -9)
    dropped: int = 0  # received but not recorded (disk unavailable, lost with a failed chunk)
    files: int = 0
    errors: int = 0
    bytes: int = 0  # bytes of finished and open files, as of their last flush
    deleted: int = 0  # old recordings deleted to stay under keep_bytes

    def as_dict(self) -> dict[str, int]:
        return {
            "received": self.received,
            "written": self.written,
            "dropped": self.dropped,
            "files": self.files,
            "errors": self.errors,
            "bytes": self.bytes,
            "deleted": self.deleted,
        }


@dataclass
class _OpenFile:
    path: Path
    stream: IO[bytes]
    writer: Writer
    start_mono_ns: int
    channels: dict[str, int] = field(default_factory=dict)
    pending: int = 0  # messages in the chunk not yet flushed
    good_bytes: int = 0  # file size after the last successful flush
    flushed: int = 0  # messages in this file's complete chunks


class Recorder:
    """Writes (topic, payload) pairs to rotating MCAP files in `directory`.

    `write` never raises for disk problems and never blocks on them: while the folder
    is unusable, messages are counted as dropped and the recorder retries with
    exponential backoff (`retry_min_s` .. `retry_max_s`); `on_status` is called with
    ("error" | "info", text, counters) when recording stops and resumes.
    """

    def __init__(
        self,
        directory: str | os.PathLike[str],
        *,
        rotate_bytes: int = 512 * 1024 * 1024,
        rotate_seconds: float = 3600.0,
        keep_bytes: int = 0,
        flush_seconds: float = 1.0,
        chunk_size: int = 8 * 1024 * 1024,
        compression: str = "zstd",
        zstd_level: int = DEFAULT_ZSTD_LEVEL,
        config_text: str = "",
        calibration_text: str = "",
        extra_metadata: dict[str, str] | None = None,
        fsync: bool = False,
        retry_min_s: float = 0.5,
        retry_max_s: float = 30.0,
        on_status: StatusCallback | None = None,
        trim_heap: bool = True,
        trim_seconds: float = 10.0,
        reuse_buffers: bool = True,
        opener: Opener = _open_exclusive,
        utc_clock: _Clock = time.time_ns,
        mono_clock: _Clock = time.monotonic_ns,
    ) -> None:
        self.directory = Path(directory)
        self.rotate_bytes = int(rotate_bytes)
        self.rotate_ns = int(rotate_seconds * 1e9)
        self.keep_bytes = int(keep_bytes)  # 0: keep every recording
        self.flush_ns = int(flush_seconds * 1e9)
        self.chunk_size = int(chunk_size)
        if compression not in COMPRESSIONS:
            raise ValueError(f"compression {compression!r}: expected one of "
                             f"{', '.join(COMPRESSIONS)}")
        if int(zstd_level) not in ZSTD_LEVELS:
            raise ValueError(f"zstd_level {zstd_level!r}: expected an integer in "
                             f"[{ZSTD_LEVELS[0]}, {ZSTD_LEVELS[-1]}]")
        self.compression = compression
        self.zstd_level = int(zstd_level)
        self.config_text = config_text
        self.calibration_text = calibration_text
        self.extra_metadata = dict(extra_metadata or {})
        self.fsync = fsync
        self.retry_min_ns = int(retry_min_s * 1e9)
        self.retry_max_ns = int(retry_max_s * 1e9)
        self.on_status = on_status
        # Now and then (after a chunk, at most every trim_seconds) and after each file,
        # the heap's free pages go back to the OS (recording.heap): not after every chunk,
        # as the freed message buffers would then be faulted in afresh.
        self.trim_heap = trim_heap
        self.trim_ns = int(trim_seconds * 1e9)
        self.trims = 0  # malloc_trim calls made (0 where the C library has none)
        self._last_trim_ns: int | None = None  # never yet
        # Chunks are built, compressed and framed in buffers kept for the recorder's life
        # (recording.chunks): no chunk-sized allocation per chunk, across files too.
        self.buffers = chunks.ChunkBuffers() if reuse_buffers else None
        # Set by the recorder process (RecorderService.run) when the buffers fit this mcap:
        # then the first message above heap.MMAP_THRESHOLD (the 200 kHz class of rates:
        # 1-2 MB blocks) moves large blocks into the heap (heap.pin_thresholds), where their
        # pages are reused, instead of a fresh mapping per message. Below it (1 kHz: 10 KB
        # messages) the process keeps the 256 KB threshold the 24 h soak was measured with.
        self.adaptive_heap = False
        self.large_in_heap = False
        self.reusing = False  # whether the open file's writer uses them (mcap permitting)
        self._opener = opener
        self._utc = utc_clock
        self._mono = mono_clock
        self.counters = RecorderCounters()
        self.files: list[Path] = []  # every file opened, in order
        self.damaged: list[Path] = []  # files left without a summary by a disk error
        self._file: _OpenFile | None = None
        self._last_flush_ns = self._mono()
        self._failed = False
        self.last_error = ""  # why recording stopped, while it is stopped
        self._retry_at_ns = 0
        self._backoff_ns = self.retry_min_ns
        self._closed_bytes = 0

    # -- public API -----------------------------------------------------------------

    @property
    def current_path(self) -> Path | None:
        return self._file.path if self._file else None

    @property
    def healthy(self) -> bool:
        return not self._failed

    def write(
        self,
        topic: str,
        payload: bytes,
        log_time_ns: int | None = None,
        publish_time_ns: int | None = None,
        sequence: int = 0,
    ) -> bool:
        """Record one message; False when it was dropped (disk unavailable)."""
        self.counters.received += 1
        if self.adaptive_heap and not self.large_in_heap and len(payload) > heap.MMAP_THRESHOLD:
            self._keep_large_in_heap(topic, len(payload))
        now = self._mono()
        if self._failed and not self._try_resume(now):
            self.counters.dropped += 1
            return False
        log_time = self._utc() if log_time_ns is None else int(log_time_ns)
        f = self._file
        try:
            if f is None:
                f = self._open(now)
            channel_id = f.channels.get(topic)
            if channel_id is None:
                channel_id = self._register(f.writer, topic)
                f.channels[topic] = channel_id
            # Counted before add_message: if it raises, the message is lost with the chunk.
            f.pending += 1
            with self._selected():  # add_message may close a full chunk
                f.writer.add_message(
                    channel_id=channel_id,
                    log_time=log_time,
                    data=payload,
                    publish_time=log_time if publish_time_ns is None else int(publish_time_ns),
                    sequence=int(sequence) & 0xFFFFFFFF,
                )
            if f.stream.tell() != f.good_bytes:  # the writer closed a full chunk by itself
                self._mark_written(f)
            self._maybe_flush_or_rotate(now)
        except OSError as exc:
            if f is None:  # failed to open: this message was never pending
                self.counters.dropped += 1
            self._fail(exc, now)
            return False
        return True

    def tick(self) -> None:
        """Periodic work when idle: timed flush, timed rotation, retry after a disk error."""
        now = self._mono()
        if self._failed:
            self._try_resume(now)
            return
        try:
            self._maybe_flush_or_rotate(now)
        except OSError as exc:
            self._fail(exc, now)

    def flush(self) -> None:
        """Write the open chunk now (also done every `flush_seconds`)."""
        if self._file is None or self._failed:
            return
        try:
            self._flush(self._file, self._mono())
        except OSError as exc:
            self._fail(exc, self._mono())

    def close(self) -> None:
        """Finish the current file (chunk, summary, footer); idempotent."""
        f, self._file = self._file, None
        if f is None:
            return
        try:
            with self._selected():
                f.writer.finish()
            f.stream.flush()
            if self.fsync:
                os.fsync(f.stream.fileno())
            self.counters.written += f.pending
            f.pending = 0
            self._closed_bytes += f.stream.tell()
            self.counters.bytes = self._closed_bytes
            f.stream.close()
            log.info("closed %s", f.path)
        except OSError as exc:
            self._file = f
            self._fail(exc, self._mono())
            return
        del f  # the writer's summary (an index entry per chunk) is freed here ...
        self._trim(force=True)  # ... and its pages returned

    def __enter__(self) -> Recorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- internals ----------------------------------------------------------------------

    def _prune(self) -> None:
        """Delete the oldest recordings of this folder until it, plus one more file, fits
        in keep_bytes. Only files named like ours are touched; names sort by start time."""
        if self.keep_bytes <= 0:
            return
        old = sorted(self.directory.glob("sixaxis-*.mcap"))
        sizes = {p: p.stat().st_size for p in old}
        budget = max(self.keep_bytes - self.rotate_bytes, 0)
        total = sum(sizes.values())
        for path in old:
            if total <= budget:
                break
            path.unlink()
            total -= sizes[path]
            self.counters.deleted += 1
            log.info("deleted the oldest recording %s (%.1f MB) to stay under %.1f MB",
                     path, sizes[path] / 1e6, self.keep_bytes / 1e6)

    def _open(self, now: int) -> _OpenFile:
        self.directory.mkdir(parents=True, exist_ok=True)
        self._prune()
        start_utc = self._utc()
        # Never reuse an index of this second that we used before (its file may have been
        # pruned since): a reused name would sort the newest file first.
        first = 0
        if self.files and recording_name(start_utc) == _base_name(self.files[-1]):
            first = _name_index(self.files[-1]) + 1
        for index in range(first, 1000):
            path = self.directory / recording_name(start_utc, index)
            try:
                stream = self._opener(path)
                break
            except FileExistsError:
                continue
        else:
            raise OSError(errno.EEXIST, "no free recording name", str(self.directory))
        writer = Writer(stream, chunk_size=self.chunk_size,
                        compression=COMPRESSIONS[self.compression])
        self.reusing = self.buffers is not None and chunks.install(writer, self.buffers)
        f = _OpenFile(path=path, stream=stream, writer=writer, start_mono_ns=now)
        # The file exists from here on: a failure below leaves it to be salvaged.
        self._file = f
        self.files.append(path)
        self.counters.files += 1
        writer.start(profile=PROFILE, library="sixaxis-recorder")
        self._store_config(writer, start_utc, len(self.files) - 1)
        for topic in codec.TOPICS:
            f.channels[topic] = self._register(writer, topic)
        stream.flush()
        f.good_bytes = stream.tell()
        log.info("recording to %s", path)
        return f

    def _store_config(self, writer: Writer, start_utc: int, index: int) -> None:
        writer.add_attachment(
            create_time=start_utc, log_time=start_utc, name=CONFIG_ATTACHMENT,
            media_type="application/toml", data=self.config_text.encode(),
        )
        writer.add_attachment(
            create_time=start_utc, log_time=start_utc, name=CALIBRATION_ATTACHMENT,
            media_type="application/toml", data=self.calibration_text.encode(),
        )
        meta = {
            "start_utc_ns": str(start_utc),
            "file_index": str(index),
            "hostname": socket.gethostname(),
            "pid": str(os.getpid()),
            "message_encoding": codec.ENCODING,
            "config_sha256": hashlib.sha256(self.config_text.encode()).hexdigest(),
            "calibration_sha256": hashlib.sha256(self.calibration_text.encode()).hexdigest(),
        }
        meta.update(self.extra_metadata)
        writer.add_metadata(RECORDING_METADATA, meta)

    @staticmethod
    def _register(writer: Writer, topic: str) -> int:
        try:
            name, encoding, data = codec.schema_for(topic)
            schema_id = writer.register_schema(name=name, encoding=encoding, data=data)
            encoding = codec.encoding_for(topic)
        except (KeyError, ValueError):  # a topic the codec does not know: no schema
            schema_id, encoding = 0, codec.ENCODING
        return int(writer.register_channel(topic, encoding, schema_id))

    def _maybe_flush_or_rotate(self, now: int) -> None:
        f = self._file
        if f is None:
            return
        if f.pending and now - self._last_flush_ns >= self.flush_ns:
            self._flush(f, now)
        if f.good_bytes >= self.rotate_bytes or now - f.start_mono_ns >= self.rotate_ns:
            self.close()

    def _flush(self, f: _OpenFile, now: int) -> None:
        with self._selected():
            flush_chunk(f.writer)
        f.stream.flush()
        if self.fsync:
            os.fsync(f.stream.fileno())
        self._mark_written(f)
        self._last_flush_ns = now

    def _mark_written(self, f: _OpenFile) -> None:
        self.counters.written += f.pending
        f.flushed += f.pending
        f.pending = 0
        wrote = f.stream.tell() != f.good_bytes
        f.good_bytes = f.stream.tell()
        self.counters.bytes = self._closed_bytes + f.good_bytes
        if wrote:
            self._trim()  # a chunk was written: a good moment

    def _selected(self) -> contextlib.AbstractContextManager[None]:
        return chunks.selected(self.zstd_level, self.buffers if self.reusing else None)

    def _keep_large_in_heap(self, topic: str, nbytes: int) -> None:
        self.large_in_heap = True  # once: the thresholds are the process's
        if heap.pin_thresholds():
            log.info("recorder: %s messages of %d bytes: blocks up to %d MB now come from "
                     "the heap (recording.heap)", topic, nbytes,
                     heap.HEAP_MMAP_THRESHOLD >> 20)

    def _trim(self, force: bool = False) -> None:
        if not self.trim_heap:
            return
        now = self._mono()
        last = self._last_trim_ns
        if not force and last is not None and now - last < self.trim_ns:
            return
        self._last_trim_ns = now
        if heap.trim():
            self.trims += 1

    def _fail(self, exc: OSError, now: int) -> None:
        f, self._file = self._file, None
        lost = f.pending if f else 0
        self.counters.dropped += lost
        self.counters.errors += 1
        if f is not None:
            try:
                f.stream.close()
            except OSError:
                pass  # the buffered tail cannot be written either; it is counted as dropped
            if f.flushed:
                self.damaged.append(f.path)
                self._closed_bytes += f.good_bytes
            else:  # no message in it (e.g. a failed retry): do not leave litter behind
                self.files.remove(f.path)
                self.counters.files -= 1
                try:
                    f.path.unlink()
                except OSError:
                    log.warning("could not remove the empty recording %s", f.path)
        first = not self._failed
        self._failed = True
        self._retry_at_ns = now + self._backoff_ns
        self._backoff_ns = min(self._backoff_ns * 2, self.retry_max_ns)
        where = f.path if f else self.directory
        reason = errno.errorcode.get(exc.errno or 0, "error")
        text = (
            f"recording stopped: cannot write {where}: {exc.strerror or exc} ({reason}); "
            f"messages are dropped and counted until it can write again"
        )
        self.last_error = text
        if first:
            log.error("%s", text)
            self._status("error", text)
        else:
            log.warning("recording retry failed: %s", exc)

    def _try_resume(self, now: int) -> bool:
        if now < self._retry_at_ns:
            return False
        try:
            self._open(now)
        except OSError as exc:
            self._fail(exc, now)  # still failed: a warning, not a second status event
            return False
        self._failed = False
        self._backoff_ns = self.retry_min_ns
        text = (
            f"recording resumed in {self.current_path}; "
            f"{self.counters.dropped} messages dropped so far"
        )
        if self.damaged:
            text += "; without summary (run `sixaxis recover`): " + ", ".join(
                str(p) for p in self.damaged
            )
        log.warning("%s", text)
        self._status("info", text)
        return True

    def _status(self, level: str, text: str) -> None:
        if self.on_status is None:
            return
        try:
            self.on_status(level, text, self.counters.as_dict())
        except Exception:  # a status failure must never stop the recording
            log.exception("status callback failed")
