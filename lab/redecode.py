"""Re-decode recordings offline: another method, attitude mode, calibration or sensor model.

Each input recording gives one output of the same name in the output folder:

- every message that is not the decoder's is copied byte for byte (payload, log and
  publish time, sequence), on channels with the input's topics, schemas and channel
  metadata; attachments and metadata records are copied too;
- the decoder's topics (`decoded`, `view`, and the `status` messages of component
  "decoder") are replaced by what the decoder service (`sixaxis.decode.DecodeService`,
  the same object `sixaxis decode` runs) makes of the recorded `raw/forces`, `raw/imu`
  and `gap` messages, fed in log-time order: the IMU is put on the force clock exactly as
  live. Offline the IMU wait never expires (every block gets the IMU samples of its time
  span), and the status period (channel health, auto-mask) runs on data time;
- a metadata record `sixaxis.redecode` says what was used (see `REDECODE_METADATA`).

Safe to interrupt: an output is written as `NAME.mcap.partial` (locked while written)
and renamed to `NAME.mcap` only once finished and synced, so a file under the final
name is always complete. A rerun skips the outputs that are complete and were made from
the same source with the same options and sixaxis version (the record's `task`), and
redoes the others.

`redecode_file` is the per-file task: it takes paths and plain options (strings) and
returns a small dict (`Result.as_dict`), so it runs the same in this process, in a
process pool (`run_local`) or on a dask.distributed cluster (`run_dask`).
"""

from __future__ import annotations

import concurrent.futures as cf
import copy
import fcntl
import hashlib
import json
import logging
import multiprocessing
import os
import signal
import threading
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import IO, Any

from mcap.reader import make_reader
from mcap.writer import Writer

import decoder
from config.calibration import Calibration, CalibrationError, load_calibration
from config.daemon import DaemonConfig
from lab.inputs import LabInputError, open_facts
from lab.progress import Progress
from recording import reader
from recording.writer import COMPRESSIONS
from wire import codec
from wire.messages import (
    TOPIC_DECODED,
    TOPIC_FORCES,
    TOPIC_GAP,
    TOPIC_IMU,
    TOPIC_STATUS,
    TOPIC_VIEW,
    ForceBlock,
    Message,
    Status,
)

REDECODE_METADATA = "sixaxis.redecode"
CALIBRATION_ATTACHMENT = "redecode-calibration.toml"  # the calibration file used, if any
PARTIAL_SUFFIX = ".partial"
LIBRARY = "sixaxis-redecode"
DECODER_COMPONENT = "decoder"  # Status.component of the decoder service's own status
INPUT_TOPICS = (TOPIC_FORCES, TOPIC_IMU, TOPIC_GAP)  # what the decoder service subscribes to
REPLACED_TOPICS = (TOPIC_DECODED, TOPIC_VIEW)  # plus the decoder's status messages
METHOD_ALIASES = {"default": decoder.DEFAULT_METHOD}  # the configuration's name for it
POLL_S = 0.5  # how often a parallel run looks at the partial files (progress in bytes)

log = logging.getLogger(__name__)


class RedecodeError(ValueError):
    """A problem with the options or the inputs as a whole; str() is one line."""


@dataclass(frozen=True)
class Options:
    """What to decode differently; "" keeps what the recording's configuration says."""

    method: str = ""  # decoder.METHODS (or "default")
    attitude: str = ""  # decoder.ATTITUDES
    calibration: str = ""  # calibration TOML applied to the recorded volts; "" = as recorded
    preset: str = ""  # sensor model preset (config/presets)

    def plain(self) -> dict[str, str]:
        return asdict(self)


def check_options(opts: Options) -> Options:
    """The options, validated (one-line RedecodeError) and normalised: the method by its
    decoder name, the calibration by its absolute path."""
    method = METHOD_ALIASES.get(opts.method, opts.method)
    if method and method not in decoder.METHODS:
        raise RedecodeError(f"--method {opts.method!r}: unknown decoding method (known: "
                            f"{', '.join([*decoder.METHODS, *METHOD_ALIASES])})")
    if opts.attitude and opts.attitude not in decoder.ATTITUDES:
        raise RedecodeError(f"--attitude {opts.attitude!r}: unknown attitude mode (known: "
                            f"{', '.join(decoder.ATTITUDES)})")
    if method == "paper" and opts.attitude == "fused":
        raise RedecodeError("--attitude fused needs --method magnus4: the paper's method "
                            "integrates the forces alone")
    if opts.preset:
        from config.presets import names

        if opts.preset not in names():
            raise RedecodeError(f"--preset {opts.preset!r}: unknown sensor preset (known: "
                                f"{', '.join(names())})")
    calibration = ""
    if opts.calibration:
        _read_calibration(opts.calibration)
        calibration = str(Path(opts.calibration).resolve())
    return Options(method=method, attitude=opts.attitude, calibration=calibration,
                   preset=opts.preset)


def _read_calibration(path: str) -> Calibration:
    try:
        return load_calibration(path)
    except CalibrationError as exc:
        more = f" (and {len(exc.errors) - 1} more)" if len(exc.errors) > 1 else ""
        raise RedecodeError(f"--calibration {exc.source}: {exc.errors[0]}{more}") from None


# -- what to do ------------------------------------------------------------------------


def plan(inputs: Iterable[str | os.PathLike[str]], out_dir: str | os.PathLike[str]) -> list[Path]:
    """The recordings to re-decode: files as given, folders' `*.mcap` files (sorted).
    Two inputs of one name, or an output that would be its own input, are errors."""
    out = Path(out_dir)
    sources: list[Path] = []
    for item in inputs:
        p = Path(item)
        if p.is_dir():
            found = sorted(q for q in p.glob("*.mcap") if q.is_file())
            if not found:
                raise RedecodeError(f"{p}: no .mcap recordings in this folder")
            sources += found
        elif p.exists():
            sources.append(p)
        else:
            raise RedecodeError(f"{p}: no such file or folder")
    if not sources:
        raise RedecodeError("no input recordings given")
    seen: dict[str, Path] = {}
    for p in sources:
        if p.name in seen:
            raise RedecodeError(f"{seen[p.name]} and {p}: two inputs named {p.name} would "
                                f"write the same output {out / p.name}")
        seen[p.name] = p
        if (out / p.name).resolve() == p.resolve():
            raise RedecodeError(f"{p}: the output {out / p.name} would replace its input: "
                                "choose another output folder (-o)")
    return sources


def output_path(source: str | os.PathLike[str], out_dir: str | os.PathLike[str]) -> Path:
    return Path(out_dir) / Path(source).name


def partial_path(output: Path) -> Path:
    return output.with_name(output.name + PARTIAL_SUFFIX)


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("sixaxis")
    except PackageNotFoundError:  # run from a source tree that is not installed
        return "unknown"


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def task_key(source: Path, opts: Options) -> str:
    """What makes an output up to date: the source file (path, size, mtime), the options
    as asked (the calibration by content), the sixaxis version. Canonical JSON."""
    st = source.stat()
    key = {"source": str(source.resolve()), "size": st.st_size, "mtime_ns": st.st_mtime_ns,
           "method": opts.method, "attitude": opts.attitude, "preset": opts.preset,
           "calibration_sha256": _sha256(Path(opts.calibration)) if opts.calibration else "",
           "sixaxis": _version()}
    return json.dumps(key, sort_keys=True, separators=(",", ":"))


def up_to_date(output: Path, key: str) -> bool:
    """True when `output` is a complete redecode output of this task. An existing file
    that is not a redecode output is an error: it is never overwritten."""
    if not output.exists():
        return False
    try:
        meta = reader.info(output, allow_truncated=True).metadata
    except (reader.RecordingError, OSError):
        meta = {}
    if REDECODE_METADATA not in meta:
        raise LabInputError(f"{output}: exists and is not an output of sixaxis redecode: "
                            "not overwritten (move it, or choose another output folder)")
    return reader.is_complete(output) and meta[REDECODE_METADATA].get("task") == key


# -- one file --------------------------------------------------------------------------


@dataclass
class Result:
    """What one task did (small, plain: it travels back from a worker)."""

    source: str
    output: str
    status: str = "done"  # "done", "skipped" (up to date) or "error"
    error: str = ""  # one line, when status is "error"
    bytes: int = 0  # size of the source
    seconds: float = 0.0  # seconds of force data decoded
    elapsed_s: float = 0.0
    decoded_samples: int = 0
    replaced: int = 0  # decoder messages of the source left out
    written: int = 0  # decoder messages written
    method: str = ""
    attitude: str = ""
    warnings: int = 0  # the decoder service's warnings (gaps, IMU mode changes, ...)
    first_warning: str = ""

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


def redecode_file(source: str, out_dir: str, method: str = "", attitude: str = "",
                  calibration: str = "", preset: str = "", force: bool = False) -> dict[str, Any]:
    """The per-file task: re-decode `source` into `out_dir`/<its name>. Never raises for a
    problem with the file: the result says `status` "error" with a one-line `error`."""
    return _task(Path(source), Path(out_dir), Options(method, attitude, calibration, preset),
                 force)


def _task(src: Path, out_dir: Path, opts: Options, force: bool,
          progress: Callable[[int], None] | None = None) -> dict[str, Any]:
    t0 = time.monotonic()
    out = output_path(src, out_dir)
    res = Result(source=str(src), output=str(out))
    try:
        opts = check_options(opts)
        if not src.is_file():
            raise LabInputError(f"{src}: no such file")
        res.bytes = src.stat().st_size
        key = task_key(src, opts)
        if not force and up_to_date(out, key):
            res.status = "skipped"
        else:
            redecode(src, out, opts, key=key, result=res, progress=progress)
    except (LabInputError, RedecodeError, reader.RecordingError) as exc:
        res.status, res.error = "error", str(exc).splitlines()[0]
    except OSError as exc:
        res.status = "error"
        res.error = f"{exc.filename or src}: {exc.strerror or exc}"
    except Exception as exc:  # a bug must not take the other files down; one line still
        log.exception("redecode of %s failed", src)
        res.status, res.error = "error", f"{src}: internal error: {type(exc).__name__}: {exc}"
    res.elapsed_s = time.monotonic() - t0
    return res.as_dict()


def _lock_partial(path: Path) -> IO[bytes]:
    """Open the partial file for writing, locked: a second redecode writing the same
    output is refused; a stale partial of a killed run (lock gone) is overwritten."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        os.close(fd)
        raise RedecodeError(f"{path}: another sixaxis redecode is writing this output") from None
    os.ftruncate(fd, 0)
    return os.fdopen(fd, "wb")


def redecode(src: Path, out: Path, opts: Options, *, key: str = "",
             result: Result | None = None,
             progress: Callable[[int], None] | None = None) -> Result:
    """Re-decode `src` into `out` (via its partial file, see the module docstring).
    `progress(bytes)` gets an estimate of the source bytes done. Raises LabInputError,
    RedecodeError, RecordingError or OSError."""
    res = result or Result(source=str(src), output=str(out))
    facts, cfg, model = open_facts(src, need=[TOPIC_FORCES], preset=opts.preset or None)
    calib = _read_calibration(opts.calibration) if opts.calibration else None
    cfg = _configured(cfg, opts)
    service = _offline_service(cfg, model)
    res.method, res.attitude = service.method, service.attitude
    meta = {
        "method": service.method, "attitude": service.attitude, "preset": cfg.sensor.preset,
        "calibration_path": opts.calibration,
        "calibration_sha256": _sha256(Path(opts.calibration)) if opts.calibration else "",
        "source_file": str(src.resolve()), "source_size": str(src.stat().st_size),
        "sixaxis_version": _version(), "task": key or task_key(src, opts),
    }
    partial = partial_path(out)
    stream = _lock_partial(partial)
    try:
        with stream, open(src, "rb") as f:
            _rewrite(f, stream, service, cfg, meta, calib, facts, res, progress)
            stream.flush()
            os.fsync(stream.fileno())
            os.replace(partial, out)  # still locked: nobody else can have written it
        _fsync_dir(out.parent)
    except BaseException:  # an error, Ctrl-C: no half file under either name
        partial.unlink(missing_ok=True)
        raise
    return res


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _configured(stored: DaemonConfig, opts: Options) -> DaemonConfig:
    """The recording's own configuration with the options applied."""
    cfg = copy.deepcopy(stored)  # the service changes its configuration (tare at end)
    if opts.method:
        cfg.decoder.method = "paper" if opts.method == "paper" else "default"
    if opts.attitude:
        cfg.decoder.attitude = opts.attitude
    elif cfg.decoder.method == "paper":
        cfg.decoder.attitude = "integrate"  # the only one the paper's method has
    if opts.preset:
        cfg.sensor.preset = opts.preset
    return cfg


def _offline_service(cfg: DaemonConfig, model: decoder.SensorModel) -> Any:
    from sixaxis.decode import DecodeService

    # A clock that never advances: a block held for the IMU is released by IMU coverage
    # (or the imu_gap_ms rule, on data time), never by the wall-clock wait.
    service = DecodeService(cfg, model=model, clock=lambda: 0.0)
    if cfg.acquire.imu:
        service.expect_imu()  # as run() does: the first blocks get the IMU too
    return service


class _Warnings(logging.Handler):
    """Counts the decoder service's warnings of this thread (dask runs tasks in threads)."""

    def __init__(self) -> None:
        super().__init__(logging.WARNING)
        self.thread = threading.get_ident()
        self.count = 0
        self.first = ""

    def emit(self, record: logging.LogRecord) -> None:
        if record.thread != self.thread:
            return
        self.count += 1
        if not self.first:
            self.first = record.getMessage()


@dataclass
class _Out:
    """Numbers and writes the decoder's messages as its Publisher and the recorder would:
    seq per (topic, header.source) from 0, publish_time = header.utc_ns."""

    writer: Writer
    channels: dict[str, int]
    seqs: dict[tuple[str, str], int] = field(default_factory=dict)
    data_ns: tuple[int, int] = (0, 0)  # (utc, mono) of the newest force sample seen
    written: int = 0

    def write(self, msgs: list[Message], log_time: int) -> None:
        for msg in msgs:
            topic = codec.topic_of(msg)
            h = msg.header
            if isinstance(msg, Status):  # stamped with the data's time, not the wall clock
                msg = replace(msg, header=replace(h, utc_ns=self.data_ns[0],
                                                  mono_ns=self.data_ns[1]))
                h = msg.header
            k = (topic, h.source)
            h.seq = self.seqs.get(k, 0)
            self.seqs[k] = h.seq + 1
            self.writer.add_message(self.channels[topic], log_time, codec.encode(msg),
                                    h.utc_ns, h.seq & 0xFFFFFFFF)
            self.written += 1


def _is_decoder_status(payload: bytes) -> bool:
    try:
        msg = codec.decode(TOPIC_STATUS, payload)
    except codec.DecodeError:
        return False  # not readable: not ours to replace, copied as it is
    return isinstance(msg, Status) and msg.component == DECODER_COMPONENT


def _rewrite(f: IO[bytes], stream: IO[bytes], service: Any, cfg: DaemonConfig,
             meta: dict[str, str], calib: Calibration | None, facts: reader.RecordingInfo,
             res: Result, progress: Callable[[int], None] | None) -> None:
    try:
        rd = make_reader(f, validate_crcs=True)
        header = rd.get_header()
        summary = rd.get_summary()
    except Exception as exc:  # mcap raises several types on a damaged file
        raise reader.RecordingError(f"{res.source}: corrupt recording: {exc}") from None
    if summary is None:
        raise reader.RecordingError(f"{res.source}: no summary: run `sixaxis recover "
                                    f"{res.source}` first")
    w = Writer(stream, chunk_size=max(1, int(cfg.recorder.chunk_mb * 1024 * 1024)),
               compression=COMPRESSIONS.get(cfg.recorder.compression, COMPRESSIONS["zstd"]))
    w.start(profile=header.profile, library=LIBRARY)
    schema_ids = {sid: w.register_schema(s.name, s.encoding, s.data)
                  for sid, s in sorted(summary.schemas.items())}
    channel_ids: dict[int, int] = {}
    by_topic: dict[str, int] = {}
    for cid, ch in sorted(summary.channels.items()):
        channel_ids[cid] = w.register_channel(ch.topic, ch.message_encoding,
                                              schema_ids.get(ch.schema_id, 0), dict(ch.metadata))
        by_topic.setdefault(ch.topic, channel_ids[cid])
    for topic in (*REPLACED_TOPICS, TOPIC_STATUS):  # a recording made without a decoder
        if topic not in by_topic:
            name, encoding, data = codec.schema_for(topic)
            by_topic[topic] = w.register_channel(
                topic, codec.encoding_for(topic), w.register_schema(name, encoding, data))
    for a in rd.iter_attachments():
        w.add_attachment(a.create_time, a.log_time, a.name, a.media_type, a.data)
    if calib is not None:
        text = Path(meta["calibration_path"]).read_bytes()
        w.add_attachment(facts.start_ns, facts.start_ns, CALIBRATION_ATTACHMENT,
                         "application/toml", text)
    for m in rd.iter_metadata():
        if m.name != REDECODE_METADATA:  # a re-decoded file re-decoded: the new record wins
            w.add_metadata(m.name, dict(m.metadata))
    w.add_metadata(REDECODE_METADATA, meta)

    out = _Out(w, by_topic)
    warnings = _Warnings()
    svc_log = logging.getLogger("sixaxis.decode")
    svc_log.addHandler(warnings)
    span = max(1, facts.end_ns - facts.start_ns)
    period = cfg.service.status_period_s
    samples = 0  # force samples received, over restarts: the status period's clock
    rate = 0.0
    next_status = period
    last_log = facts.start_ns
    try:
        for _schema, channel, msg in _messages(rd, res.source):
            topic = channel.topic
            last_log = msg.log_time
            if topic in REPLACED_TOPICS or (topic == TOPIC_STATUS and _is_decoder_status(msg.data)):
                res.replaced += 1
            else:
                w.add_message(channel_ids[msg.channel_id], msg.log_time, msg.data,
                              msg.publish_time, msg.sequence)
            if topic not in INPUT_TOPICS:
                continue
            try:
                item = codec.decode(topic, msg.data)
            except codec.DecodeError:
                continue  # the live service drops such a message too (bus.Subscriber)
            if isinstance(item, ForceBlock):
                if calib is not None:
                    item = replace(item, scale_n_per_v=calib.scale_n_per_v,
                                   offset_v=calib.offset_v)
                h, n = item.header, len(item.volts)
                if h.rate_hz > 0:
                    rate = h.rate_hz
                    samples += n
                    end = round(n * 1e9 / h.rate_hz)
                    out.data_ns = (h.utc_ns + end, h.mono_ns + end)
            try:
                out.write(service.handle(item), msg.log_time)
            except ValueError as exc:  # as live: a malformed block is dropped, not fatal
                service.stats.bad_blocks += 1
                log.warning("%s: dropped a %s message: %s", res.source, topic, exc)
            if rate > 0 and samples / rate >= next_status:
                next_status = (samples / rate // period + 1) * period
                out.write(service.status(), msg.log_time)
            if progress is not None:
                progress(int(res.bytes * (msg.log_time - facts.start_ns) / span))
        out.write(service.finish() + service.status(), last_log)
    finally:
        svc_log.removeHandler(warnings)
    w.finish()
    res.seconds = samples / rate if rate > 0 else 0.0
    res.decoded_samples = service.stats.samples_out
    res.written = out.written
    res.warnings, res.first_warning = warnings.count, warnings.first


def _messages(rd: Any, source: str) -> Iterator[Any]:
    try:
        yield from rd.iter_messages(log_time_order=True)
    except Exception as exc:  # CRC mismatch, bad chunk: mcap raises several types
        raise reader.RecordingError(f"{source}: corrupt recording: {exc}") from None


# -- many files ----------------------------------------------------------------------


@dataclass
class _Tracker:
    """Progress over files and bytes; running files' bytes estimated from the size of
    their partial outputs (the raw topics are most of a file, copied as they are)."""

    sources: list[Path]
    out_dir: Path
    progress: Progress | None
    sizes: dict[str, int] = field(default_factory=dict)
    done_bytes: int = 0
    done_files: int = 0
    results: list[dict[str, Any]] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.sizes = {str(p): p.stat().st_size for p in self.sources}
        if self.progress is not None:
            self.progress.total = float(sum(self.sizes.values()))
            self._label()

    def _label(self) -> None:
        if self.progress is not None:
            self.progress.label = f"redecode {self.done_files}/{len(self.sources)} files"

    def finished(self, res: dict[str, Any]) -> None:
        self.results.append(res)
        self.done_files += 1
        self.done_bytes += self.sizes.get(res["source"], 0)
        self._label()
        if self.done_files < len(self.sources):
            self.show()
        elif self.progress is not None:  # the last state is drawn once, by close()
            self.progress.done = float(self.done_bytes)

    def show(self, running: Iterable[str] = (), extra: int = 0) -> None:
        if self.progress is None:
            return
        now = self.done_bytes + extra
        for src in running:
            part = partial_path(output_path(src, self.out_dir))
            try:
                now += min(part.stat().st_size, self.sizes.get(src, 0))
            except OSError:
                pass
        self.progress.update(now)


def default_jobs() -> int:
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not Linux
        return max(1, os.cpu_count() or 1)


def run_local(sources: list[Path], out_dir: Path, opts: Options, *, jobs: int = 0,
              force: bool = False, progress: Progress | None = None) -> list[dict[str, Any]]:
    """Re-decode `sources` on this machine, `jobs` files at a time (0: one per core).
    Results in the order the files finished."""
    jobs = jobs or default_jobs()
    track = _Tracker(sources, out_dir, progress)
    plain = opts.plain()
    if jobs == 1 or len(sources) == 1:
        for src in sources:
            track.finished(_task(src, out_dir, opts, force,
                                 progress=lambda b: track.show(extra=b)))
        return track.results
    # forkserver: workers forked from a fresh single-threaded server, nothing inherited
    # from this process's threads or state, that has loaded the decoder's kernels once
    ctx = multiprocessing.get_context("forkserver")
    ctx.set_forkserver_preload(["lab.redecode_preload"])
    pool = cf.ProcessPoolExecutor(max_workers=min(jobs, len(sources)), mp_context=ctx,
                                  initializer=_worker_init)
    futures = {pool.submit(redecode_file, str(s), str(out_dir), force=force, **plain): str(s)
               for s in sources}
    pending = set(futures)
    try:
        while pending:
            finished, pending = cf.wait(pending, timeout=POLL_S, return_when=cf.FIRST_COMPLETED)
            for fut in finished:
                track.finished(_result_of(fut, futures[fut], out_dir))
            if pending:
                track.show(running=[futures[f] for f in pending if f.running()])
    except BaseException:  # Ctrl-C (or a bug here): stop now, not after the queued files
        running = [futures[f] for f in pending if f.running()]
        _stop_workers(pool)
        for name in running:
            _remove_partial(partial_path(output_path(name, out_dir)))
        raise
    finally:
        pool.shutdown(wait=True, cancel_futures=True)
    return track.results


def _worker_init() -> None:
    # Ctrl-C reaches the whole process group: the command stops its workers itself
    # (_stop_workers), so that none goes on with the next queued file meanwhile.
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def _stop_workers(pool: cf.ProcessPoolExecutor) -> None:
    """Terminate the pool's worker processes (Python 3.14 has terminate_workers)."""
    stop = getattr(pool, "terminate_workers", None)
    if stop is not None:
        stop()
        return
    procs = list(getattr(pool, "_processes", {}).values())
    for proc in procs:
        proc.terminate()
    for proc in procs:
        proc.join(timeout=5)


def _remove_partial(path: Path) -> None:
    """Delete a partial output no process is writing any more (its lock is free)."""
    try:
        fd = os.open(path, os.O_WRONLY)
    except OSError:
        return
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        path.unlink(missing_ok=True)
    except OSError:
        pass  # still locked: another run writes it
    finally:
        os.close(fd)


def _result_of(fut: cf.Future[dict[str, Any]], source: str, out_dir: Path) -> dict[str, Any]:
    try:
        return fut.result()
    except cf.CancelledError:
        return _lost(source, out_dir, "cancelled")
    except Exception as exc:  # BrokenProcessPool: a worker was killed (OOM killer, kill -9)
        return _lost(source, out_dir, f"worker process died ({type(exc).__name__}); "
                     "rerun to redo it")


def _lost(source: str, out_dir: Path, why: str) -> dict[str, Any]:
    return Result(source=source, output=str(output_path(source, out_dir)), status="error",
                  error=f"{source}: {why}").as_dict()


def run_dask(sources: list[Path], out_dir: Path, opts: Options, address: str, *,
             force: bool = False, progress: Progress | None = None,
             timeout_s: float = 30.0) -> list[dict[str, Any]]:
    """The same per-file tasks on a dask.distributed cluster (its workers must see
    `sources` and `out_dir` at the same paths, and have sixaxis installed)."""
    try:
        from distributed import Client
    except ImportError:
        raise RedecodeError("--dask needs dask.distributed: pip install 'sixaxis[dask]'"
                            ) from None
    track = _Tracker(sources, out_dir, progress)
    try:
        client = Client(address, timeout=timeout_s)
    except (OSError, TimeoutError) as exc:
        raise RedecodeError(f"--dask {address}: cannot reach the scheduler: {exc}") from None
    with client:
        futures = {}
        for src in sources:
            # pure=False: a rerun must run again (the task looks at the output folder)
            fut = client.submit(redecode_file, str(src), str(out_dir), force=force,
                                pure=False, **opts.plain())
            futures[fut] = str(src)
        pending = set(futures)
        try:
            while pending:
                for fut in [f for f in pending if f.done()]:
                    pending.discard(fut)
                    try:
                        track.finished(fut.result())
                    except Exception as exc:  # the worker died, or the task was lost
                        track.finished(_lost(futures[fut], out_dir,
                                             f"dask task failed ({type(exc).__name__}: {exc})"))
                if pending:
                    track.show(running=[futures[f] for f in pending])
                    time.sleep(POLL_S / 5)
        except BaseException:  # Ctrl-C: what has not started never will; what runs finishes
            client.cancel(list(pending))
            raise
    return track.results


def summary_line(res: dict[str, Any]) -> str:
    """One line per file for the command's output."""
    if res["status"] == "error":
        return f"error: {res['error']}"
    if res["status"] == "skipped":
        return f"up to date: {res['output']}"
    speed = res["seconds"] / res["elapsed_s"] if res["elapsed_s"] > 0 else 0.0
    line = (f"{res['output']}: {res['seconds']:.1f} s of data re-decoded ({res['method']}, "
            f"attitude {res['attitude']}) in {res['elapsed_s']:.1f} s ({speed:.0f}x real time)")
    if res["warnings"]:
        line += f"; {res['warnings']} decoder warning(s), first: {res['first_warning']}"
    return line
