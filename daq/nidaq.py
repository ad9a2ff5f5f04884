"""NI DAQ force source through `nidaqmx`: one long-lived, hardware-clocked continuous task.

``nidaqmx://Dev1/ai0:7,Dev1/ai16:19?rate=1000&range=10&terminal=diff&block_ms=100&buffer_s=2``
``nidaqmx://Dev1/ai0:11?terminal=rse&grpc=daq-host:31763`` (NI gRPC Device Server)

A reader thread calls `AnalogMultiChannelReader.read_many_sample` for blocks of
`block_ms` into one preallocated (12, N) float64 array and puts ForceBlocks in
a bounded queue that `read(timeout)` drains. If the consumer stalls, the
thread waits on the queue and the DAQ buffer overruns: there is one loss
mechanism, not two.

The task reads in overwrite mode (OverwriteMode.OVERWRITE_UNREAD_SAMPLES): a
host-side overrun (-200279) does not stop the acquisition; the reader moves its
read position forward and the jump is the exact number of samples lost. Errors
that stop the task (device FIFO overflow, driver too slow, read timeout, ...)
restart it, with back-off on consecutive restarts and a bounded number of them;
the loss across a stop/start is estimated from the host time. A device that is
gone (USB unplug, gRPC server down) is reopened with back-off, like the serial
IMU. A configuration error, too many restarts or any unexpected failure of the
reader thread is fatal: a Status "error" says why and `read()` raises DaqFailed.
"""

from __future__ import annotations

import contextlib
import importlib
import math
import queue
import threading
import time
import warnings
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np

from config.calibration import Calibration, resolve
from config.urls import Option, SourceURLError, parse
from daq.base import ForceEvent, ForceSource, default_block_ms
from daq.clock import SampleClock
from daq.errors import DaqFailed, DaqUnavailable
from wire.messages import TOPIC_FORCES, ForceBlock, Gap, Header, Status

SCHEME = "nidaqmx"
USAGE = (
    "nidaqmx://DEV/aiA:B[,DEV/aiC:D]?rate=HZ&range=V&terminal=diff|rse|nrse|pseudodiff|default"
    "&block_ms=MS&buffer_s=S&restarts=N[&grpc=HOST:PORT&session=NAME]"
)
OPTIONS: dict[str, Option] = {
    "rate": Option(float, 1000.0, "requested sample clock rate, Hz (the device's is read back)"),
    "range": Option(float, 0.0, "input range +-V on all channels; 0 = each channel's range_v "
                    "from the calibration"),
    "terminal": Option(str, "diff", "terminal configuration"),
    "block_ms": Option(float, None, "block length, ms (default 100, 50 above 100 kHz)"),
    "buffer_s": Option(float, 2.0, "driver input buffer, s (at least DAQmx's default)"),
    "grpc": Option(str, "", "HOST:PORT of an NI gRPC Device Server; empty = local driver"),
    "session": Option(str, "sixaxis", "task name (and gRPC session name)"),
    "timeout_s": Option(float, 0.0, "read timeout, s; 0 = max(1 s, 10 blocks)"),
    "restarts": Option(int, 8, "consecutive task restarts before the source gives up"),
}

# Errors after which restarting the task resumes acquisition (the task stopped, the
# device is fine). -200279 in overwrite mode is a read-position jump, not a restart.
RECOVERABLE: dict[int, str] = {
    -200279: "daq buffer overrun",
    -200010: "device FIFO overflow",
    -200361: "device onboard memory overflow",
    -200714: "driver could not transfer data fast enough",
    -200284: "read timeout",
}
# The device went away (USB unplug, power, network): reopen it with back-off, never give up.
DEVICE_GONE: dict[int, str] = {
    -50405: "device connection lost",
    -201003: "device cannot be accessed",
}
# The device or driver rejects the configuration: retrying cannot help.
CONFIGURATION: dict[int, str] = {
    -200220: "no such device",
    -200170: "no such physical channel",
    -200086: "bad physical channel range",
    -200430: "not an analog input channel",
    -200077: "value not supported by the device",
    -200081: "rate not possible with this number of channels",
    -200332: "rate too high",
    -200331: "rate too low",
    -200022: "device reserved by another task",
    -50103: "device reserved by another task or process",
    -201105: "resource reserved with conflicting settings",
    -200089: "task name already in use",
}
# gRPC status codes (nidaqmx.errors.RpcError without an NI code) that mean the server or
# network went away; any other (RESOURCE_EXHAUSTED, UNIMPLEMENTED, ...) is configuration.
RPC_GONE = {"UNAVAILABLE", "DEADLINE_EXCEEDED", "CANCELLED", "ABORTED", "UNKNOWN",
            "INTERNAL", "NOT_FOUND"}
# DAQmx warnings that mean the multiplexed ADC cannot settle: adjacent channels cross-talk.
CROSSTALK_WARNINGS = {200011: "rate violates the settling time",
                      200012: "rate exceeds the ADC's maximum conversion rate"}

BACKOFF_S = (0.1, 5.0)  # first and longest delay between consecutive restarts
SETTLED_S = 10.0  # clean acquisition after which a restart is no longer "consecutive"
STATUS_REPEAT_S = 5.0  # while a device is gone, how often to say so
GRPC_DEFAULT_MAX_RECEIVE = 4 * 1024 * 1024  # grpc-python's default receive limit

INSTALL_HINT = (
    "NI-DAQmx driver not found on this machine: install it (Linux: "
    "`python -m nidaqmx installdriver` or NI's installer), or read a DAQ on another host with "
    "?grpc=HOST:31763 (NI gRPC Device Server), or use sim://paper-table1 or replay:///FILE.mcap"
)
GRPC_HINT = "gRPC support of nidaqmx is not installed: pip install 'nidaqmx[grpc]'"
DIFF_HINT = ("X and M Series boards pair aiN with aiN+8 in differential mode, so only ai0-7, "
             "ai16-23, ... can be differential: e.g. DEV/ai0:7,DEV/ai16:19 (docs/daq.md)")


def daqmx_default_buffer(rate_hz: float) -> int:
    """DAQmx's own input buffer for a continuous task at `rate_hz` (samples per channel)."""
    if rate_hz <= 100:
        return 1_000
    if rate_hz <= 10_000:
        return 10_000
    if rate_hz <= 1_000_000:
        return 100_000
    return 1_000_000


def grpc_message_limit(block_samples: int) -> int:
    """Receive limit for a ReadAnalogF64 response of 12 x block_samples doubles."""
    return max(GRPC_DEFAULT_MAX_RECEIVE, 2 * 12 * 8 * block_samples + (1 << 20))


def first_line(exc: BaseException) -> str:
    return next((ln.strip() for ln in str(exc).splitlines() if ln.strip()), type(exc).__name__)


def classify(exc: BaseException) -> tuple[str, str]:
    """(kind, one-line description) of an error during acquisition.

    kind: "recover" (restart the task, bounded), "gone" (reopen with back-off),
    "config" (fatal, retrying cannot help), "bug" (fatal, not an nidaqmx error).
    """
    import nidaqmx.errors

    if isinstance(exc, nidaqmx.errors.DaqError):
        code = exc.error_code
        if code in DEVICE_GONE:
            return "gone", f"{DEVICE_GONE[code]} (DAQmx error {code})"
        if code in CONFIGURATION:
            return "config", f"{CONFIGURATION[code]} (DAQmx error {code}): {first_line(exc)}"
        what = RECOVERABLE.get(code, "daq error")
        return "recover", f"{what} (DAQmx error {code})"
    if isinstance(exc, nidaqmx.errors.RpcError):
        name = getattr(exc.rpc_code, "name", str(exc.rpc_code))
        kind = "gone" if name in RPC_GONE else "config"
        return kind, f"gRPC {name}: {exc.description.splitlines()[0] if exc.description else ''}"
    if isinstance(exc, nidaqmx.errors.Error):  # DaqNotFoundError, FunctionNotSupported...
        return "config", f"{type(exc).__name__}: {first_line(exc)}"
    if isinstance(exc, DaqUnavailable):
        return "config", str(exc)
    return "bug", f"{type(exc).__name__}: {first_line(exc)}"


@dataclass(frozen=True)
class NidaqSettings:
    """What the URL asks for (validated)."""

    channels: tuple[str, ...]
    rate_hz: float
    range_v: float
    terminal: str
    block_ms: float
    buffer_s: float
    grpc: str
    session: str
    timeout_s: float
    restarts: int = 8


def parse_url(url: str) -> NidaqSettings:
    """Validate a nidaqmx:// URL; every problem in one SourceURLError."""
    from nidaqmx.utils import unflatten_channel_string  # pure Python, no driver needed

    su = parse(url, SCHEME, OPTIONS, USAGE)
    o = su.options
    errors: list[str] = []
    block_ms = o["block_ms"] if o["block_ms"] is not None else default_block_ms(o["rate"])
    channels: list[str] = []
    try:
        channels = unflatten_channel_string(su.target) if su.target else []
    except Exception as exc:  # nidaqmx raises DaqError on a malformed range
        errors.append(f"bad channel list {su.target!r}: {str(exc).splitlines()[0]}")
    if not errors and len(channels) != 12:
        errors.append(f"expected 12 physical channels (e.g. Dev1/ai0:7,Dev1/ai16:19), "
                      f"got {len(channels)}")
    if not errors and len(set(channels)) != len(channels):
        errors.append("a physical channel is listed twice")
    if not errors and any("/" not in c for c in channels):
        errors.append("each channel must name its device (DEV/aiN)")
    if o["terminal"].lower() not in _terminals():
        errors.append(f"terminal={o['terminal']!r}: expected one of {', '.join(_terminals())}")
    if not o["rate"] > 0:
        errors.append(f"rate={o['rate']}: expected > 0")
    if not (o["range"] == 0 or o["range"] > 0):
        errors.append(f"range={o['range']}: expected > 0 (or 0 for the calibration's ranges)")
    if not 1 <= block_ms <= 1000:
        errors.append(f"block_ms={block_ms}: expected 1..1000")
    if not o["buffer_s"] * 1000 >= 2 * block_ms:
        errors.append(f"buffer_s={o['buffer_s']}: expected at least two blocks")
    if o["grpc"] and ":" not in o["grpc"]:
        errors.append(f"grpc={o['grpc']!r}: expected HOST:PORT (the server's default port "
                      "is 31763)")
    if o["restarts"] < 1:
        errors.append(f"restarts={o['restarts']}: expected >= 1")
    if errors:
        raise SourceURLError(f"{url!r}: " + "; ".join(errors) + f" (form: {USAGE})")
    return NidaqSettings(tuple(channels), float(o["rate"]), float(o["range"]),
                         o["terminal"].lower(), float(block_ms), float(o["buffer_s"]),
                         o["grpc"], o["session"], float(o["timeout_s"]), int(o["restarts"]))


def _terminals() -> dict[str, Any]:
    from nidaqmx.constants import TerminalConfiguration as T

    return {"diff": T.DIFF, "rse": T.RSE, "nrse": T.NRSE, "pseudodiff": T.PSEUDO_DIFF,
            "default": T.DEFAULT}


class NidaqForceSource(ForceSource):
    """12 charge-amplifier voltages from an NI DAQ (local driver or gRPC)."""

    def __init__(
        self,
        url: str,
        calibration: Calibration | str | None = None,
        *,
        mono_ns: Callable[[], int] = time.monotonic_ns,
        utc_ns: Callable[[], int] = time.time_ns,
        queue_blocks: int = 0,
        backoff_s: tuple[float, float] = BACKOFF_S,
        settled_s: float = SETTLED_S,
    ) -> None:
        self.url = url
        self.settings = parse_url(url)
        self.calibration = resolve(calibration)
        s = self.settings
        self.limits_v = (np.full(12, s.range_v) if s.range_v > 0
                         else self.calibration.range_v.copy())
        self.rate_hz = s.rate_hz  # replaced by the device's rate at start()
        self.block = 0
        self.buffer_samples = 0
        self.overwrite = False  # the task reads in overwrite mode (exact overrun counts)
        self.device_info: dict[str, str] = {}  # per device: product, sampling, max rate
        self._mono_ns = mono_ns
        self._utc_ns = utc_ns
        self._backoff_s = backoff_s
        self._settled_s = settled_s
        self._task: Any = None
        self._reader: Any = None
        self._grpc_channel: Any = None
        self._grpc_limit = 0
        nq = queue_blocks or max(4, math.ceil(s.buffer_s * 1000 / s.block_ms))
        self._queue: queue.Queue[ForceEvent] = queue.Queue(maxsize=nq)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._fatal: BaseException | None = None
        self._fatal_text = ""
        self._next = 0  # index of the next sample to be read
        self._clock: SampleClock | None = None
        self._started_at: tuple[int, int] = (0, 0)  # (index, mono ns) at the last task start
        self._streak = 0  # consecutive restart attempts (reset after settled_s clean reads)
        self._restarts_in_row = 0  # of them, restarts of a task that stopped (bounded)
        self._clean = 0  # samples read since the last error
        self._offset = 0  # read offset in force after an overrun jump (0 = none)
        self._jumps_in_row = 0
        self._counters = {"blocks": 0, "samples": 0, "gaps": 0, "lost_samples": 0,
                          "restarts": 0, "short_reads": 0, "read_errors": 0, "saturated": 0,
                          "overruns": 0, "reopens": 0, "daq_warnings": 0, "fatal": 0}
        self._lock = threading.Lock()
        self._probe()

    # -- set-up -------------------------------------------------------------------------

    def _probe(self) -> None:
        """Fail at open time, with the one-line hint, when the driver or grpc is missing."""
        import nidaqmx.errors

        if self.settings.grpc:
            try:
                importlib.import_module("grpc")
            except ImportError as exc:
                raise DaqUnavailable(f"{self.url}: {GRPC_HINT}") from exc
            return
        try:
            import nidaqmx.system

            nidaqmx.system.System.local()
        except nidaqmx.errors.DaqNotFoundError as exc:
            raise DaqUnavailable(f"{self.url}: {INSTALL_HINT}") from exc
        except nidaqmx.errors.DaqNotSupportedError as exc:
            raise DaqUnavailable(f"{self.url}: NI-DAQmx is not supported on this platform; "
                                 "use ?grpc=HOST:31763 or sim:// / replay://") from exc

    def _grpc_options(self, behavior: Any = None, session: str | None = None) -> Any:
        """Session options on the one channel (created here, with a receive limit that fits
        a block: grpc-python's default 4 MB is ~218 ms at 200 kHz x 12 channels)."""
        import nidaqmx
        from nidaqmx.grpc_session_options import SessionInitializationBehavior as B

        s = self.settings
        if self._grpc_channel is None:
            grpc = importlib.import_module("grpc")  # optional: nidaqmx[grpc]
            # the coerced rate is not known yet: allow for it being a few % higher
            self._grpc_limit = grpc_message_limit(math.ceil(s.block_ms * 1.05e-3 * s.rate_hz))
            self._grpc_channel = grpc.insecure_channel(
                s.grpc, options=[("grpc.max_receive_message_length", self._grpc_limit)])
        return nidaqmx.GrpcSessionOptions(
            grpc_channel=self._grpc_channel,
            session_name=s.session if session is None else session,
            initialization_behavior=B.INITIALIZE_SERVER_SESSION if behavior is None
            else behavior)

    def _new_task(self) -> Any:
        """A new task; over gRPC a new server session, clearing a stale one of that name."""
        import nidaqmx
        import nidaqmx.errors
        from nidaqmx.grpc_session_options import SessionInitializationBehavior as B

        s = self.settings
        if not s.grpc:
            return nidaqmx.Task(s.session)
        try:
            importlib.import_module("grpc")
        except ImportError as exc:
            raise DaqUnavailable(f"{self.url}: {GRPC_HINT} ({exc})") from exc
        # INITIALIZE_SERVER_SESSION, not AUTO: attaching to a session left by a crashed
        # client would fail later, at adding channels that already exist in it.
        # (nidaqmx requires the session name to equal the task name.)
        try:
            return nidaqmx.Task(s.session, grpc_options=self._grpc_options())
        except nidaqmx.errors.RpcError as exc:
            if getattr(exc.rpc_code, "name", "") != "ALREADY_EXISTS":
                raise
        stale = nidaqmx.Task(s.session, grpc_options=self._grpc_options(B.ATTACH_TO_SERVER_SESSION))
        stale.close()
        self._emit_status("warning", f"cleared the gRPC session {s.session!r} left on "
                                     f"{s.grpc} by an earlier client")
        return nidaqmx.Task(s.session, grpc_options=self._grpc_options())

    def _check_device(self) -> None:
        """Before creating the task: each channel supports the terminal configuration and
        each device can sample its channels at the rate. One DaqUnavailable for all."""
        import nidaqmx.errors
        import nidaqmx.system

        s = self.settings
        terminal = _terminals()[s.terminal]
        per_device: dict[str, list[str]] = {}
        for phys in s.channels:
            per_device.setdefault(phys.rpartition("/")[0], []).append(phys)
        problems: list[str] = []
        opts = self._grpc_options(session="") if s.grpc else None
        for name, chans in per_device.items():
            dev = nidaqmx.system.Device(name, grpc_options=opts)
            try:
                product = str(dev.product_type)
            except nidaqmx.errors.DaqError as exc:
                kind, what = classify(exc)
                if exc.error_code == -200220:
                    problems.append(f"no device {name!r} (DAQmx error -200220; see "
                                    "`nidaqmx.system.System.local().devices` or NI MAX)")
                    continue
                if kind == "config":
                    problems.append(f"{name}: {what}")
                    continue
                raise
            if s.terminal != "default":
                bad = []
                for phys in chans:
                    try:
                        cfgs = dev.ai_physical_chans[phys].ai_term_cfgs
                    except nidaqmx.errors.DaqError as exc:
                        problems.append(f"{phys}: {classify(exc)[1]}")
                        continue
                    if terminal not in cfgs:
                        can = ", ".join(c.name.lower().replace("_", "") for c in cfgs) or "none"
                        bad.append(f"{phys} ({can})")
                if bad:
                    problems.append(f"terminal={s.terminal} is not supported by "
                                    f"{', '.join(bad)}"
                                    + (f"; {DIFF_HINT.replace('DEV', name)}"
                                       if s.terminal == "diff" else ""))
            try:
                simultaneous = bool(dev.ai_simultaneous_sampling_supported)
                multi = float(dev.ai_max_multi_chan_rate)
                single = float(dev.ai_max_single_chan_rate)
                low = float(dev.ai_min_rate)
            except nidaqmx.errors.DaqError as exc:  # attribute not supported: let DAQmx judge
                self._emit_status("info", f"{name} ({product}): rate limits not readable "
                                          f"({classify(exc)[1]})")
                continue
            n = len(chans)
            # simultaneous: one ADC per channel; multiplexed: one ADC shared by the n channels
            top = multi if simultaneous else min(single, multi / n)
            how = "simultaneous" if simultaneous else f"multiplexed, {multi:g} S/s aggregate"
            self.device_info[name] = f"{product}, {how}, max {top:g} Hz for {n} channels"
            if s.rate_hz > top * (1 + 1e-9):
                problems.append(f"rate={s.rate_hz:g} Hz: {name} ({product}, {how}) samples "
                                f"{n} channels at most at {top:g} Hz")
            elif s.rate_hz < low:
                problems.append(f"rate={s.rate_hz:g} Hz: below {name}'s minimum {low:g} Hz")
            else:
                self._emit_status("info", f"{name}: {self.device_info[name]}")
        if problems:
            raise DaqUnavailable(f"{self.url}: " + "; ".join(problems))

    def _configure(self) -> None:
        """Create the task, channels, clock and buffer; read the device's rate back."""
        import nidaqmx.errors
        from nidaqmx.constants import AcquisitionType, OverwriteMode, TaskMode, VoltageUnits
        from nidaqmx.stream_readers import AnalogMultiChannelReader

        s = self.settings
        task = self._new_task()
        try:
            terminal = _terminals()[s.terminal]
            names = self.calibration.names
            for i, phys in enumerate(s.channels):
                lim = float(self.limits_v[i])
                task.ai_channels.add_ai_voltage_chan(
                    phys, name_to_assign_to_channel=names[i], terminal_config=terminal,
                    min_val=-lim, max_val=lim, units=VoltageUnits.VOLTS)
            buf = self._buffer_for(s.rate_hz)
            task.timing.cfg_samp_clk_timing(
                s.rate_hz, sample_mode=AcquisitionType.CONTINUOUS, samps_per_chan=buf)
            task.in_stream.input_buf_size = buf
            try:
                task.in_stream.overwrite = OverwriteMode.OVERWRITE_UNREAD_SAMPLES
                overwrite = True
            except nidaqmx.errors.DaqError as exc:  # not on every device: restart on overrun
                overwrite = False
                self._emit_status("info", f"overwrite mode not available ({classify(exc)[1]}):"
                                          " an overrun restarts the task (estimated loss)")
            # commit so the driver coerces the rate; the device's rate is what we use
            task.control(TaskMode.TASK_COMMIT)
            rate = float(task.timing.samp_clk_rate)
            self.block = max(1, round(s.block_ms * 1e-3 * rate))
            self.buffer_samples = max(2 * self.block, self._buffer_for(rate))
            if self.buffer_samples != buf:  # keep buffer_s seconds at the coerced rate
                task.in_stream.input_buf_size = self.buffer_samples
            if s.grpc and 12 * 8 * self.block + (1 << 16) > self._grpc_limit:
                raise DaqUnavailable(f"{self.url}: a block of {self.block} samples exceeds the "
                                     f"gRPC receive limit {self._grpc_limit} B: lower block_ms")
            reader = AnalogMultiChannelReader(task.in_stream)
        except BaseException:
            with contextlib.suppress(Exception):
                task.close()
            raise
        if self._clock is not None and rate != self.rate_hz:
            self._emit_status("warning", f"sample rate changed to {rate:g} Hz on re-creation")
        self.rate_hz = rate
        self.overwrite = overwrite
        self._offset = 0
        self._task, self._reader = task, reader
        # C-ordered, writable float64 (12, block): what DAQmxReadAnalogF64 and nidaqmx require
        self._buf = np.zeros((12, self.block), dtype=np.float64)
        self._clock = SampleClock(rate)

    def _buffer_for(self, rate: float) -> int:
        """buffer_s of samples, never less than DAQmx's own default for the rate."""
        s = self.settings
        return max(2, round(s.buffer_s * rate), daqmx_default_buffer(rate),
                   round(2e-3 * s.block_ms * rate))

    @contextlib.contextmanager
    def _daq_warnings(self) -> Iterator[None]:
        """DaqWarnings raised inside (commit, start, a task's first read) become Status
        warnings, not Python warnings nobody sees. catch_warnings is process-wide and not
        thread-safe: used only around set-up, never around every read."""

        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            try:
                yield
            finally:
                self._report_warnings(caught)

    def _report_warnings(self, caught: list[warnings.WarningMessage]) -> None:
        import nidaqmx.errors

        for w in caught:
            if not isinstance(w.message, nidaqmx.errors.DaqWarning):
                warnings.warn_explicit(w.message, w.category, w.filename, w.lineno)
                continue
            code = w.message.error_code
            desc = next((ln.strip() for ln in str(w.message).splitlines()
                         if ln.strip() and not ln.strip().startswith("Warning ")), "")
            hint = (f" ({CROSSTALK_WARNINGS[code]}: adjacent channels cross-talk; lower the "
                    "rate or use fewer channels)" if code in CROSSTALK_WARNINGS else "")
            self._count("daq_warnings")
            self._emit_status("warning", f"DAQmx warning {code}{hint}: {desc}")

    def start(self) -> None:
        if self._thread is not None:
            return
        import nidaqmx.errors

        try:
            with self._daq_warnings():
                self._check_device()
                self._configure()
                self._start_task()
        except (nidaqmx.errors.Error, DaqUnavailable) as exc:
            if self._task is not None:
                with contextlib.suppress(Exception):
                    self._task.close()
                self._task = None
            self._close_channel()
            if isinstance(exc, DaqUnavailable):
                raise
            raise DaqUnavailable(self._start_error(exc)) from exc
        if self.rate_hz != self.settings.rate_hz:
            self._emit_status("info", f"requested {self.settings.rate_hz:g} Hz, "
                                      f"device set {self.rate_hz:g} Hz")
        self._thread = threading.Thread(target=self._run, name="nidaq-reader", daemon=True)
        self._thread.start()

    def _start_error(self, exc: BaseException) -> str:
        """One line for an error at start: e.g. no such device (-200220), an unsupported
        range, device reserved (-50103), the gRPC server unreachable."""
        import nidaqmx.errors

        if isinstance(exc, nidaqmx.errors.DaqNotFoundError):
            return f"{self.url}: {INSTALL_HINT}"
        if isinstance(exc, nidaqmx.errors.RpcError):
            return (f"{self.url}: cannot reach the NI gRPC Device Server at "
                    f"{self.settings.grpc}: {classify(exc)[1]}")
        if isinstance(exc, nidaqmx.errors.DaqError):
            return (f"{self.url}: cannot start the DAQ task: {first_line(exc)} "
                    f"(DAQmx error {exc.error_code})")
        return f"{self.url}: cannot start the DAQ task: {classify(exc)[1]}"

    def _start_task(self) -> None:
        self._task.start()
        self._started_at = (self._next, self._mono_ns())

    # -- the reader thread ---------------------------------------------------------------

    def _run(self) -> None:
        try:
            self._loop()
        except BaseException as exc:  # a bug or an unclassified failure: never end silently
            self._die(f"reader thread failed: {classify(exc)[1]}", exc)
            return
        if not self._stop.is_set() and self._fatal is None:
            self._die("reader thread ended unexpectedly", None)

    def _loop(self) -> None:
        import nidaqmx.errors

        s = self.settings
        while not self._stop.is_set():
            timeout = s.timeout_s or max(1.0, 10 * self.block / self.rate_hz)
            try:
                if self._reader.verify_array_shape:
                    # the first read of a task: its DaqWarnings (settling) become statuses too
                    with self._daq_warnings():
                        n = self._reader.read_many_sample(self._buf, self.block,
                                                          timeout=timeout)
                    # it checked the shape; each check costs a round trip over gRPC
                    self._reader.verify_array_shape = False
                else:
                    n = self._reader.read_many_sample(self._buf, self.block, timeout=timeout)
                t = self._mono_ns()
                if n < self.block:
                    self._count("short_reads")
                if n > 0:
                    self._emit_block(n, t)
                if self._offset:
                    self._task.in_stream.offset = 0  # the jump is done: read on from here
                    self._offset = 0
                self._jumps_in_row = 0
                self._clean += n
                if self._streak and self._clean >= self._settled_s * self.rate_hz:
                    # acquisition settled: the next restart is a fresh one
                    self._streak = self._restarts_in_row = 0
            except nidaqmx.errors.Error as exc:
                if self._stop.is_set():
                    break
                self._count("read_errors")
                self._clean = 0
                partial = int(getattr(exc, "samps_per_chan_read", 0) or 0)
                if 0 < partial <= self.block:
                    self._emit_block(partial, self._mono_ns())  # valid samples before the error
                if not self._recover(exc):
                    return

    def _recover(self, exc: BaseException) -> bool:
        """Handle an error of the running task; False when the source is dead."""
        import nidaqmx.errors

        kind, what = classify(exc)
        if kind in ("config", "bug"):
            self._die(what, exc)
            return False
        code = getattr(exc, "error_code", 0)
        if kind == "recover" and code == -200279 and self.overwrite and self._jumps_in_row < 3:
            try:
                self._jump(what)
                return True
            except nidaqmx.errors.Error as exc2:  # the task stopped after all: restart it
                kind, what = classify(exc2)
                if kind == "config":
                    self._die(what, exc2)
                    return False
        return self._restart(kind, what)

    def _jump(self, what: str) -> None:
        """Overwrite mode: the task runs on; move the read position to data still in the
        buffer. The jump is the exact number of samples lost (no clock reset either)."""
        ins = self._task.in_stream
        pos = int(ins.curr_read_pos)  # where the last read ended
        acquired = int(ins.total_samp_per_chan_acquired)
        # keep the newest 3/4 of the buffer (at most buffer - 1 block), so that the jump
        # target is not overwritten again before the next read gets there
        keep = self.buffer_samples - max(self.block, self.buffer_samples // 4)
        target = max(pos + self._offset, acquired - keep)
        lost = target - (pos + self._offset)
        ins.offset = target - pos  # relative to the current read position (RelativeTo)
        self._offset = target - pos
        self._jumps_in_row += 1
        self._next += lost
        with self._lock:
            self._counters["overruns"] += 1
            self._counters["gaps"] += 1
            self._counters["lost_samples"] += lost
        now = self._mono_ns()
        self._put(Gap(header=Header(seq=0, first_sample=self._next, rate_hz=self.rate_hz,
                                    utc_ns=now + self._utc_ns() - self._mono_ns(),
                                    mono_ns=now, source=self.url),
                      stream=TOPIC_FORCES, lost=lost,
                      reason=f"{what}: read position jumped {lost} samples (exact count)"))

    def _restart(self, kind: str, what: str) -> bool:
        """Restart the task ("recover": stop/start, re-create if that fails; "gone": close and
        re-create), with back-off on consecutive restarts; account the lost samples.
        False when the source gives up (too many consecutive restarts, or configuration)."""
        import nidaqmx.errors

        assert self._clock is not None
        if self._clock.ready:
            expected_ns = self._clock.mono_ns(self._next)
        else:
            i0, t0 = self._started_at
            expected_ns = t0 + round((self._next - i0) * 1e9 / self.rate_hz)
        first_what = what
        last_status = -math.inf
        while not self._stop.is_set():
            self._streak += 1  # sets the back-off; only restarts count towards the bound
            self._restarts_in_row += kind == "recover"
            if kind == "recover" and self._restarts_in_row > self.settings.restarts:
                self._die(f"giving up after {self.settings.restarts} consecutive restarts: "
                          f"{what}", None)
                return False
            lo, hi = self._backoff_s
            delay = 0.0 if self._streak == 1 else min(hi, lo * 2 ** (self._streak - 2))
            now_s = time.monotonic()
            if (delay and kind == "recover") or (
                    kind == "gone" and now_s - last_status >= STATUS_REPEAT_S):
                last_status = now_s
                last = f" (last attempt: {what})" if what != first_what else ""
                if kind == "recover":
                    self._emit_status("warning", f"{first_what}: restart {self._restarts_in_row}"
                                                 f" of {self.settings.restarts} in "
                                                 f"{delay:.3g} s{last}")
                else:
                    self._emit_status("error", f"{first_what}: reopening the device, attempt "
                                               f"{self._streak} in {delay:.3g} s{last}")
            if delay and self._stop.wait(delay):
                return True
            try:
                with self._daq_warnings():
                    if kind == "recover":
                        try:
                            with contextlib.suppress(nidaqmx.errors.DaqError):
                                self._task.stop()
                            self._start_task()
                            if self._offset:  # a jump that did not complete
                                self._task.in_stream.offset = 0
                                self._offset = 0
                        except nidaqmx.errors.DaqError as exc:
                            self._emit_status("warning", f"restart after {what} failed: "
                                                         f"{classify(exc)[1]}; re-creating "
                                                         "the task")
                            self._reopen()
                    else:
                        self._reopen()
                break
            except (nidaqmx.errors.Error, DaqUnavailable) as exc:
                kind2, what2 = classify(exc)
                if kind2 in ("config", "bug"):
                    self._die(f"re-creating the task after {first_what} failed: {what2}", exc)
                    return False
                kind, what = ("gone", what2) if "gone" in (kind, kind2) else (kind2, what2)
        if self._stop.is_set():
            return True
        now = self._mono_ns()
        lost = max(0, round((now - expected_ns) * self.rate_hz / 1e9))
        self._next += lost
        self._started_at = (self._next, now)
        self._clock.reset()  # the index-time relation has a step at the restart
        with self._lock:
            self._counters["restarts"] += 1
            self._counters["gaps"] += 1
            self._counters["lost_samples"] += lost
        utc = now + (self._utc_ns() - self._mono_ns())
        self._put(Gap(header=Header(seq=0, first_sample=self._next, rate_hz=self.rate_hz,
                                    utc_ns=utc, mono_ns=now, source=self.url),
                      stream=TOPIC_FORCES, lost=lost,
                      reason=f"{first_what}: task restarted, lost count estimated "
                             "(host time x rate)"))
        return True

    def _reopen(self) -> None:
        """Close the task and create it again (the device came back, or a new session)."""
        if self._task is not None:
            with contextlib.suppress(Exception):
                self._task.close()
            self._task = None
        self._count("reopens")
        self._configure()
        self._start_task()

    def _die(self, text: str, exc: BaseException | None) -> None:
        """Fatal: a Status says why, then read() raises (after the events before it)."""
        with self._lock:
            self._counters["fatal"] = 1
        self._fatal_text = text
        self._emit_status("error", f"acquisition stopped: {text}")
        self._fatal = exc if exc is not None else DaqFailed(text)

    def _emit_block(self, n: int, t_read_ns: int) -> None:
        assert self._clock is not None
        # issue 528: a short group-by-channel read packs the n valid samples per channel
        # contiguously at the start of the buffer, so row c of the array is NOT channel c
        valid = self._buf.reshape(-1)[: 12 * n].reshape(12, n)
        volts = np.ascontiguousarray(valid.T)
        first = self._next
        self._next += n
        self._clock.update(self._next, t_read_ns, self._utc_ns() - self._mono_ns())
        utc, mono = self._clock.times_ns(first)
        sat = self.calibration.saturated(volts, self.limits_v)
        block = ForceBlock(
            header=Header(seq=0, first_sample=first, rate_hz=self.rate_hz, utc_ns=utc,
                          mono_ns=mono, source=self.url),
            volts=volts, scale_n_per_v=self.calibration.scale_n_per_v,
            offset_v=self.calibration.offset_v, saturated=sat)
        with self._lock:
            self._counters["blocks"] += 1
            self._counters["samples"] += n
            self._counters["saturated"] += int(sat.any(axis=1).sum())
        self._put(block)

    def _emit_status(self, level: str, text: str) -> None:
        now = self._mono_ns()
        # component "daq": the acquisition logs and counts source events, not its own
        self._put(Status(header=Header(seq=0, first_sample=-1, rate_hz=0.0,
                                       utc_ns=now + self._utc_ns() - self._mono_ns(),
                                       mono_ns=now, source=self.url),
                         level=level, component="daq", text=text,
                         counters=self.counters()))

    def _put(self, event: ForceEvent) -> None:
        if threading.current_thread() is not self._thread:
            # start() (no consumer yet): never block; a full queue drops the status
            with contextlib.suppress(queue.Full):
                self._queue.put_nowait(event)
            return
        # wait rather than drop: a stalled consumer shows up as a DAQ overrun + Gap
        while not self._stop.is_set():
            try:
                self._queue.put(event, timeout=0.1)
                return
            except queue.Full:
                continue

    def _count(self, key: str) -> None:
        with self._lock:
            self._counters[key] += 1

    # -- consumer side -------------------------------------------------------------------

    def read(self, timeout: float) -> ForceEvent | None:
        """The next event; raises DaqFailed once the source is dead and drained."""
        try:
            if self._fatal is not None:
                return self._queue.get_nowait()
            return self._queue.get(timeout=timeout)
        except queue.Empty:
            if self._fatal is not None:
                raise DaqFailed(f"{self.url}: {self._fatal_text}") from self._fatal
            return None

    @property
    def failed(self) -> str:
        """Why the source is dead ("" while it runs)."""
        return self._fatal_text if self._fatal is not None else ""

    def counters(self) -> dict[str, int]:
        with self._lock:
            return dict(self._counters)

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0 + 10 * self.block / max(self.rate_hz, 1.0))
            self._thread = None
        if self._task is not None:
            with contextlib.suppress(Exception):
                self._task.stop()
            with contextlib.suppress(Exception):
                self._task.close()
            self._task = None
        self._close_channel()

    def _close_channel(self) -> None:
        if self._grpc_channel is not None:
            with contextlib.suppress(Exception):
                self._grpc_channel.close()
            self._grpc_channel = None
