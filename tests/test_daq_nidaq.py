"""The nidaqmx backend against the real nidaqmx package with a fake driver interpreter.

`nidaqmx.utils._select_interpreter` is what `nidaqmx.Task()`, `System()` and `Device()`
call to get the object that talks to the driver (LibraryInterpreter, or
GrpcStubInterpreter for gRPC). Replacing it with `FakeInterpreter` makes the real Task,
channel collection, Timing, InStream, Device, PhysicalChannel and
AnalogMultiChannelReader code run. The fake models an X Series board (differential
pairs aiN/aiN+8, a multiplexed ADC with an aggregate rate limit), a circular input
buffer with DAQmx's read position, overwrite mode and read offset, fills the read
buffers like DAQmxReadAnalogF64 (group-by-channel, short reads packed at the start,
issue 528), checks the buffer the way the C library does (float64, C-ordered,
writable, here also the exact (channels, samples) shape), and raises the real error
and warning classes with the real codes. The gRPC interpreter runs against a fake
gRPC server in test_daq_nidaq_grpc.py.
"""

from __future__ import annotations

import itertools
import math
import re
import sys
import threading
import types
import warnings
from typing import Any

import nidaqmx
import nidaqmx.errors
import nidaqmx.system
import nidaqmx.utils
import numpy as np
import pytest
from nidaqmx.constants import AcquisitionType, OverwriteMode, TaskMode, TerminalConfiguration
from nidaqmx.error_codes import DAQmxErrors

from config.calibration import ChannelCalibration, uniform
from config.urls import SourceURLError
from daq import DaqUnavailable, open_source
from daq.errors import DaqFailed
from daq.nidaq import NidaqForceSource
from wire.messages import ForceBlock, Gap, Status

URL = "nidaqmx://Dev1/ai0:11?rate=1000&block_ms=100&buffer_s=2&terminal=rse"
DIFF12 = "Dev1/ai0:7,Dev1/ai16:19"  # 12 differential channels on an X Series board
ATTR_TASK_NAME = 0x1276
ATTR_SAMP_CLK_RATE = 0x1344
ATTR_INPUT_BUF_SIZE = 0x186C
ATTR_NUM_CHANS = 0x217B
ATTR_CURR_READ_POS = 0x1221
ATTR_TOTAL_ACQUIRED = 0x192A
ATTR_OVERWRITE = 0x1211
ATTR_READ_OFFSET = 0x190B
ATTR_TERM_CFGS = 0x2342
DEV_PRODUCT_TYPE = 0x631
DEV_SIMULTANEOUS = 0x298F
DEV_MAX_MULTI = 0x298D
DEV_MAX_SINGLE = 0x298C
DEV_MIN_RATE = 0x298E
RSE, NRSE, DIFF = 1, 2, 4  # DAQmx_PhysicalChan_AI_TermCfgs bits


def expected_volts(g: np.ndarray, nch: int = 12) -> np.ndarray:
    """(nch, n) the fake device's signal: channel c near 0.5 c, sample number in the fraction."""
    return 0.5 * np.arange(nch)[:, None] + 1e-4 * (g % 1000)[None, :]


def rpc_error(code: str, text: str = "rpc failed") -> nidaqmx.errors.RpcError:
    import grpc

    return nidaqmx.errors.RpcError(getattr(grpc.StatusCode, code), text)


class FakeInterpreter:
    """Stands in for nidaqmx._library_interpreter.LibraryInterpreter (only what is called).

    Time is virtual (`now_ns`): device sample g is converted at t0 + g / rate; a read
    returns when its last sample is converted plus a random delay (jitter). Within a
    run (start..stop) the task has acquired floor((t - t_start) rate) samples into a
    circular buffer of `buf_size`; a read starts at curr_read_pos + offset.
    `script` is a list of per-read actions: ("ok",), ("short", k), ("stall", s) (the
    reader comes s seconds late: an overrun if s exceeds the buffer),
    ("error", code, k_partial, outage_s) (the driver stops the task), ("raise", exc).
    """

    driver_version = (24, 8, 0)

    def __init__(self, script: list[tuple[Any, ...]] | None = None,
                 coerce: float = 1.0, jitter_s: float = 0.0, fail_starts: int = 0, *,
                 product: str = "PCIe-6363", simultaneous: bool = False,
                 max_multi: float = 2e6, max_single: float = 2e6, min_rate: float = 0.1,
                 ai_count: int = 32, overwrite_supported: bool = True,
                 commit_warnings: tuple[int, ...] = (),
                 read_warnings: tuple[int, ...] = ()) -> None:
        self.script = list(script or [])
        self.coerce = coerce
        self.jitter_s = jitter_s
        self.fail_starts = fail_starts
        self.start_errors: list[BaseException] = []  # raised by starts after the first
        self.devices = {"Dev1": dict(product=product, simultaneous=simultaneous,
                                     max_multi=max_multi, max_single=max_single,
                                     min_rate=min_rate, ai_count=ai_count)}
        self.overwrite_supported = overwrite_supported
        self.commit_warnings = commit_warnings
        self.read_warnings = read_warnings  # on the first read of each run
        self.calls: list[tuple[Any, ...]] = []
        self.channels: list[dict[str, Any]] = []
        self.tasks_created = 0
        self.name = ""
        self.rate = 0.0
        self.buf_size = 0
        self.overwrite = OverwriteMode.DO_NOT_OVERWRITE_UNREAD_SAMPLES.value
        self.offset = 0
        self.running = False
        self.t_ns = 1_000_000_000_000
        self.t0_ns: int | None = None  # device time zero (first start)
        self.g_start = 0  # device sample number of the run's first sample
        self.t_start_ns = 0
        self.read_pos = 0  # curr_read_pos: samples per channel read in this run
        self.acquired_at_stop: int | None = None
        self.lost_truth: list[int] = []  # per restart
        self.jumps: list[int] = []  # per overwrite-mode jump of the read position
        self._failed_at: int | None = None  # position of the last overrun read
        self.rng = np.random.default_rng(7)
        self.lock = threading.Lock()

    def now_ns(self) -> int:
        with self.lock:
            return self.t_ns

    def __getattr__(self, name: str) -> Any:
        # anything else nidaqmx calls is not implemented here: fail loudly in the test
        raise AttributeError(f"FakeInterpreter.{name} not implemented")

    # the device (nidaqmx.system.Device / PhysicalChannel)
    def _device(self, name: str) -> dict[str, Any]:
        if name not in self.devices:
            raise nidaqmx.errors.DaqError(f"Device identifier is invalid.\n\nDevice Specified: "
                                          f"{name}", DAQmxErrors.INVALID_DEVICE_ID)
        return self.devices[name]

    def get_device_attribute_string(self, dev: str, attr: int) -> str:
        assert attr == DEV_PRODUCT_TYPE
        return str(self._device(dev)["product"])

    def get_device_attribute_bool(self, dev: str, attr: int) -> bool:
        assert attr == DEV_SIMULTANEOUS
        return bool(self._device(dev)["simultaneous"])

    def get_device_attribute_double(self, dev: str, attr: int) -> float:
        key = {DEV_MAX_MULTI: "max_multi", DEV_MAX_SINGLE: "max_single",
               DEV_MIN_RATE: "min_rate"}[attr]
        return float(self._device(dev)[key])

    def get_physical_chan_attribute_int32(self, phys: str, attr: int) -> int:
        assert attr == ATTR_TERM_CFGS
        dev, _, chan = phys.rpartition("/")
        i = int(chan.removeprefix("ai"))
        if i >= self._device(dev)["ai_count"]:
            raise nidaqmx.errors.DaqError(f"Physical channel does not exist: {phys}",
                                          DAQmxErrors.PHYSICAL_CHAN_DOES_NOT_EXIST)
        # X Series: aiN (N mod 16 < 8) is the + input of the pair aiN/aiN+8
        return RSE | NRSE | (DIFF if i % 16 < 8 else 0)

    # task life cycle
    def create_task(self, name: str) -> tuple[int, bool]:
        self.tasks_created += 1
        self.channels = []
        self.name = name
        self.offset = 0
        self.overwrite = OverwriteMode.DO_NOT_OVERWRITE_UNREAD_SAMPLES.value
        self.calls.append(("create_task", name))
        return 1000 + self.tasks_created, True

    def get_task_attribute_string(self, task: int, attr: int) -> str:
        assert attr == ATTR_TASK_NAME
        return self.name

    def internal_get_last_created_chan(self) -> str:
        raise NotImplementedError  # as on drivers before 24Q3; nidaqmx falls back

    def create_ai_voltage_chan(self, task: int, phys: str, name: str, terminal: int,
                               min_val: float, max_val: float, units: int,
                               scale: str) -> None:
        bits = self.get_physical_chan_attribute_int32(phys, ATTR_TERM_CFGS)
        if terminal == TerminalConfiguration.DIFF.value and not bits & DIFF:
            raise nidaqmx.errors.DaqError("Requested value is not a supported value for this "
                                          "property.\nProperty: DAQmx_AI_TermCfg",
                                          DAQmxErrors.INVALID_ATTRIBUTE_VALUE)
        self.channels.append(dict(phys=phys, name=name, terminal=terminal,
                                  min=min_val, max=max_val))

    def cfg_samp_clk_timing(self, task: int, rate: float, source: str, edge: int,
                            mode: int, samps: int) -> None:
        self.calls.append(("cfg_samp_clk_timing", rate, mode, samps))
        self.rate = rate * self.coerce  # the device picks the nearest divisor of its timebase

    def task_control(self, task: int, action: int) -> None:
        self.calls.append(("task_control", action))
        if action == TaskMode.TASK_COMMIT.value:
            for code in self.commit_warnings:  # as LibraryInterpreter.check_for_error does
                warnings.warn(nidaqmx.errors.DaqWarning(
                    "The sample rate exceeds the rate the device can settle at.", code),
                    stacklevel=2)

    def get_timing_attribute_double(self, task: int, attr: int) -> float:
        assert attr == ATTR_SAMP_CLK_RATE
        return self.rate

    def set_buffer_attribute_uint32(self, task: int, attr: int, val: int) -> None:
        assert attr == ATTR_INPUT_BUF_SIZE
        self.buf_size = val

    def set_read_attribute_int32(self, task: int, attr: int, val: int) -> None:
        self.calls.append(("set_read_attribute_int32", attr, val))
        if attr == ATTR_OVERWRITE:
            if not self.overwrite_supported:
                raise nidaqmx.errors.DaqError(
                    "Specified property is not supported by the device",
                    DAQmxErrors.ATTRIBUTE_NOT_SUPPORTED_IN_TASK_CONTEXT)
            self.overwrite = val
        elif attr == ATTR_READ_OFFSET:
            self.offset = val
        else:
            raise AssertionError(f"read attribute {attr:#x}")

    def get_read_attribute_uint32(self, task: int, attr: int) -> int:
        assert attr == ATTR_NUM_CHANS
        self.calls.append(("num_chans",))
        return len(self.channels)

    def get_read_attribute_uint64(self, task: int, attr: int) -> int:
        if attr == ATTR_CURR_READ_POS:
            return self.read_pos
        assert attr == ATTR_TOTAL_ACQUIRED
        return self.acquired()

    def acquired(self) -> int:
        if not self.running:
            return self.acquired_at_stop or 0
        with self.lock:
            return math.floor((self.t_ns - self.t_start_ns) * self.rate / 1e9 + 1e-9)

    def start_task(self, task: int) -> None:
        self.calls.append(("start_task",))
        if self.t0_ns is not None and self.start_errors:
            raise self.start_errors.pop(0)
        if self.fail_starts > 0 and self.t0_ns is not None:
            self.fail_starts -= 1
            raise nidaqmx.errors.DaqError("device cannot be accessed",
                                          DAQmxErrors.DEV_CANNOT_BE_ACCESSED)
        with self.lock:
            if self.t0_ns is None:
                self.t0_ns = self.t_ns
            self.g_start = math.ceil((self.t_ns - self.t0_ns) * self.rate / 1e9 - 1e-9)
            self.t_start_ns = self.t0_ns + round(self.g_start * 1e9 / self.rate)
        self.read_pos = 0
        self.acquired_at_stop = None
        self.running = True

    def stop_task(self, task: int) -> None:
        self.calls.append(("stop_task",))
        self._stop_run()

    def _stop_run(self) -> None:
        if self.running:
            self.acquired_at_stop = self.acquired()
        self.running = False

    def clear_task(self, task: int) -> None:
        self.calls.append(("clear_task",))
        self._stop_run()

    # the read (DAQmxReadAnalogF64, DAQmx_Val_GroupByChannel)
    def _deliver(self, array: np.ndarray, p: int, n: int) -> None:
        nch = len(self.channels)
        g = self.g_start + p
        data = expected_volts(np.arange(g, g + n), nch)
        flat = array.reshape(-1)
        flat[:] = 99.0  # stale garbage beyond the valid samples
        flat[: nch * n] = data.reshape(-1)  # packed: channel c at [c*n : (c+1)*n]
        self.read_pos = p + n
        with self.lock:
            # the read returns after its last sample was converted, plus a scheduling delay
            done = self.t_start_ns + round((p + n) * 1e9 / self.rate)
            self.t_ns = max(self.t_ns, done) + round(self.rng.uniform(0, self.jitter_s) * 1e9)

    def read_analog_f64(self, task: int, num: int, timeout: float, fill_mode: int,
                        array: np.ndarray) -> tuple[np.ndarray, int]:
        # what DAQmxReadAnalogF64 through ctypes requires (wrapped_ndpointer(float64, C, W)),
        # and the exact shape (the source turns nidaqmx's own shape check off)
        assert isinstance(array, np.ndarray) and array.dtype == np.float64
        assert array.flags.c_contiguous and array.flags.writeable
        assert array.shape == (len(self.channels), num), array.shape
        assert fill_mode == 0  # GROUP_BY_CHANNEL
        if not self.running:
            raise nidaqmx.errors.DaqReadError(
                "task not running",
                DAQmxErrors.CANNOT_READ_WHEN_AUTO_START_FALSE_AND_TASK_NOT_RUNNING_OR_COMMITTED, 0)
        action = self.script.pop(0) if self.script else ("ok",)
        if action[0] == "raise":
            raise action[1]
        if action[0] == "stall":
            with self.lock:
                self.t_ns += round(action[1] * 1e9)
        p = self.read_pos + self.offset
        if action[0] in ("ok", "short", "stall"):
            if p < self.acquired() - self.buf_size:  # the samples at p were overwritten
                if self.overwrite == OverwriteMode.OVERWRITE_UNREAD_SAMPLES.value:
                    self._failed_at = self._failed_at if self._failed_at is not None else p
                    raise nidaqmx.errors.DaqReadError(  # the task runs on
                        "Attempted to read samples that are no longer available.",
                        DAQmxErrors.SAMPLES_NO_LONGER_AVAILABLE, 0)
                # DoNotOverwrite: the acquisition stopped when the buffer was full
                full_at = self.read_pos + self.buf_size
                self.running = False
                self.acquired_at_stop = full_at
                self.lost_truth.append(round((self.t_ns - self.t0_ns) * self.rate / 1e9)
                                       - (self.g_start + self.read_pos))
                raise nidaqmx.errors.DaqReadError("fake overrun", -200279, 0)
            if self._failed_at is not None:
                self.jumps.append(p - self._failed_at)
                self._failed_at = None
            n = action[1] if action[0] == "short" else num
            for code in self.read_warnings if p == 0 else ():
                warnings.warn(nidaqmx.errors.DaqWarning("ADC conversion rate too high.", code),
                              stacklevel=2)
            self._deliver(array, p, n)
            return array, n
        _, code, partial, outage_s = action
        self._deliver(array, p, partial)
        with self.lock:
            self.t_ns += round(outage_s * 1e9)
        self._stop_run()  # the driver stops the task on these errors
        # what the device would be at when restarted now:
        assert self.t0_ns is not None
        self.lost_truth.append(round((self.t_ns - self.t0_ns) * self.rate / 1e9)
                               - (self.g_start + self.read_pos))
        raise nidaqmx.errors.DaqReadError(f"fake error {code}", code, partial)


@pytest.fixture
def fake(monkeypatch: pytest.MonkeyPatch) -> FakeInterpreter:
    f = FakeInterpreter()
    monkeypatch.setattr(nidaqmx.utils, "_select_interpreter",
                        lambda grpc_options=None, interpreter=None: f)
    return f


def open_fake(fake: FakeInterpreter, url: str = URL, **kw: Any) -> NidaqForceSource:
    src = NidaqForceSource(url, mono_ns=fake.now_ns, **kw)
    src.start()
    return src


def collect(src: NidaqForceSource, n_events: int,
            statuses: list[Status] | None = None) -> list[Any]:
    """The next n blocks and gaps; Status events go to `statuses` (if given)."""
    out: list[Any] = []
    while len(out) < n_events:
        ev = src.read(timeout=5.0)
        assert ev is not None, "source produced nothing within 5 s"
        if isinstance(ev, Status):
            if statuses is not None:
                statuses.append(ev)
            continue
        out.append(ev)
    return out


def until_failed(src: NidaqForceSource, limit_s: float = 20.0) -> tuple[list[Any], DaqFailed]:
    """All events until read() raises DaqFailed."""
    import time

    out: list[Any] = []
    deadline = time.monotonic() + limit_s
    while time.monotonic() < deadline:
        try:
            ev = src.read(timeout=0.5)
        except DaqFailed as exc:
            return out, exc
        if ev is not None:
            out.append(ev)
    raise AssertionError(f"no DaqFailed within {limit_s} s: {out[-5:]}")


def check_block_data(b: ForceBlock) -> None:
    """Channel identity and sample continuity within the block (data unpacked correctly)."""
    v = b.volts
    assert v.shape[1] == 12
    assert np.all(v < 10.0), "stale buffer content leaked into the block"
    chan = np.round((v - 1e-4 * 500) / 0.5)
    np.testing.assert_array_equal(chan, np.broadcast_to(np.arange(12), v.shape))
    frac = (v - 0.5 * np.arange(12)) / 1e-4
    steps = np.diff(frac[:, 0])
    assert np.all(np.isclose(steps, 1.0) | np.isclose(steps, -999.0))
    np.testing.assert_allclose(frac, frac[:, :1] * np.ones(12), atol=1e-6)


def device_sample(b: ForceBlock) -> int:
    """The device sample number (mod 1000) of the block's first sample."""
    return round(float(b.volts[0, 0]) / 1e-4) % 1000


# -- acquisition -------------------------------------------------------------------------


def test_normal_acquisition_configures_task_and_reads_blocks(fake: FakeInterpreter) -> None:
    statuses: list[Status] = []
    src = open_fake(fake, URL + "&range=8")
    try:
        events = collect(src, 5, statuses)
    finally:
        src.close()
    # configuration reached the driver
    assert [c["phys"] for c in fake.channels] == [f"Dev1/ai{i}" for i in range(12)]
    assert all(c["terminal"] == TerminalConfiguration.RSE.value for c in fake.channels)
    assert all(c["min"] == -8.0 and c["max"] == 8.0 for c in fake.channels)
    cfg = next(c for c in fake.calls if c[0] == "cfg_samp_clk_timing")
    # buffer: max(buffer_s x rate, DAQmx's default for the rate: 10 kS at 101..10000 S/s)
    assert cfg[1] == 1000.0 and cfg[2] == AcquisitionType.CONTINUOUS.value and cfg[3] == 10_000
    assert ("task_control", TaskMode.TASK_COMMIT.value) in fake.calls
    assert fake.buf_size == 10_000 and src.buffer_samples == 10_000
    assert fake.overwrite == OverwriteMode.OVERWRITE_UNREAD_SAMPLES.value and src.overwrite
    assert fake.calls[-1] == ("clear_task",)
    # nidaqmx checked the array shape once (one NumChans query), then no more round trips
    assert fake.calls.count(("num_chans",)) == 1
    blocks = [e for e in events if isinstance(e, ForceBlock)]
    assert len(blocks) == 5
    for i, b in enumerate(blocks):
        assert b.volts.shape == (100, 12) and b.volts.dtype == np.float64
        assert b.header.first_sample == 100 * i
        assert b.header.rate_hz == 1000.0
        np.testing.assert_allclose(b.volts, expected_volts(np.arange(100 * i, 100 * i + 100)).T)
        assert not b.saturated.any()
        check_block_data(b)
    # block timestamps step by the block duration
    dt = np.diff([b.header.mono_ns for b in blocks])
    np.testing.assert_allclose(dt, 100e6, atol=1e3)
    assert src.counters()["blocks"] >= 5
    # the device's capabilities are reported at start
    assert any(s.component == "daq" and "PCIe-6363, multiplexed" in s.text for s in statuses)


def test_buffer_is_at_least_buffer_s_and_the_daqmx_default(fake: FakeInterpreter) -> None:
    src = open_fake(fake, URL.replace("rate=1000", "rate=50000").replace("buffer_s=2",
                                                                         "buffer_s=3"))
    try:
        collect(src, 1)
    finally:
        src.close()
    assert src.buffer_samples == fake.buf_size == 150_000  # 3 s > DAQmx's 100 kS
    src = open_fake(fake, URL.replace("rate=1000", "rate=50000").replace("buffer_s=2",
                                                                         "buffer_s=1"))
    try:
        collect(src, 1)
    finally:
        src.close()
    assert src.buffer_samples == fake.buf_size == 100_000  # DAQmx's default > 1 s


def test_rate_read_back_from_device_is_used(fake: FakeInterpreter) -> None:
    fake.coerce = 0.9998  # e.g. 1000 Hz requested, 999.8 Hz set
    statuses: list[Status] = []
    src = open_fake(fake, URL.replace("block_ms=100", "block_ms=50"))
    try:
        blocks = collect(src, 4, statuses)
    finally:
        src.close()
    assert src.rate_hz == pytest.approx(999.8)
    assert all(b.header.rate_hz == pytest.approx(999.8) for b in blocks)
    assert blocks[0].volts.shape[0] == round(0.05 * 999.8)
    assert fake.buf_size == 10_000
    assert any("999.8" in s.text for s in statuses)
    dt = np.diff([b.header.mono_ns for b in blocks])
    np.testing.assert_allclose(dt, 50 * 1e9 / 999.8, rtol=1e-6)


def test_short_read_unpacks_only_valid_columns(fake: FakeInterpreter) -> None:
    fake.script = [("ok",), ("short", 37), ("ok",)]
    src = open_fake(fake)
    try:
        events = collect(src, 3)
    finally:
        src.close()
    b0, b1, b2 = events
    assert b1.volts.shape == (37, 12)
    assert b1.header.first_sample == 100 and b2.header.first_sample == 137
    for b in (b0, b1, b2):
        check_block_data(b)
        n0 = b.header.first_sample
        np.testing.assert_allclose(b.volts, expected_volts(np.arange(n0, n0 + len(b.volts))).T)
    assert src.counters()["short_reads"] == 1


def test_fake_checks_the_buffer_like_the_c_library(fake: FakeInterpreter) -> None:
    fake.channels = [{}] * 12
    fake.running = True
    for bad in (np.zeros((100, 12)).T,  # Fortran-ordered view
                np.zeros((12, 100), dtype=np.float32),
                np.zeros((12, 101)),  # big enough, but not the shape asked for
                np.zeros((12, 100))[:, ::1].copy().view()):
        if bad.shape == (12, 100) and bad.dtype == np.float64 and bad.flags.c_contiguous:
            bad.flags.writeable = False
        with pytest.raises(AssertionError):
            fake.read_analog_f64(1, 100, 1.0, 0, bad)


# -- point 5: exact overrun counts in overwrite mode, estimated ones across a restart -----


def test_overrun_in_overwrite_mode_jumps_with_exact_count(fake: FakeInterpreter) -> None:
    # the reader comes 15 s late with a 10 s buffer: 5 s+ of samples are overwritten
    fake.script = [("ok",)] * 3 + [("stall", 15.0)] + [("ok",)] * 3
    statuses: list[Status] = []
    src = open_fake(fake)
    try:
        events = collect(src, 7, statuses)
    finally:
        src.close()
    gaps = [e for e in events if isinstance(e, Gap)]
    assert len(gaps) == 1
    gap = gaps[0]
    assert fake.jumps == [gap.lost]  # exactly what the device skipped
    assert "exact" in gap.reason and "-200279" in gap.reason
    assert gap.lost > 5000
    assert fake.calls.count(("start_task",)) == 1  # the task ran on: no restart
    c = src.counters()
    assert c["overruns"] == 1 and c["restarts"] == 0 and c["lost_samples"] == gap.lost
    blocks = [e for e in events if isinstance(e, ForceBlock)]
    for b in blocks:  # every index is the device's sample number: nothing mis-numbered
        check_block_data(b)
        assert device_sample(b) == b.header.first_sample % 1000
    after = [b for b in blocks if b.header.first_sample >= gap.header.first_sample]
    assert after[0].header.first_sample == gap.header.first_sample == 300 + gap.lost
    # the offset was used for the one read after the jump only
    offsets = [c[2] for c in fake.calls
               if c[:2] == ("set_read_attribute_int32", ATTR_READ_OFFSET)]
    assert offsets == [gap.lost, 0] and fake.offset == 0


@pytest.mark.parametrize("code", [-200279, -200010, -200361, -200714, -200284])
def test_error_restarts_task_with_estimated_gap(monkeypatch: pytest.MonkeyPatch,
                                               code: int) -> None:
    assert DAQmxErrors(code)  # a real DAQmx error code
    fake = FakeInterpreter(overwrite_supported=False)  # -200279 then stops the task
    monkeypatch.setattr(nidaqmx.utils, "_select_interpreter",
                        lambda grpc_options=None, interpreter=None: fake)
    outage_s = 0.75
    if code == -200279:
        fake.script = [("ok",)] * 12 + [("stall", 10.0 + outage_s)]
    else:
        fake.script = [("ok",)] * 12 + [("error", code, 0, outage_s)]
    fake.jitter_s = 0.01
    src = open_fake(fake)
    try:
        events = collect(src, 16)
    finally:
        src.close()
    gaps = [e for e in events if isinstance(e, Gap)]
    assert len(gaps) == 1
    gap = gaps[0]
    assert str(code) in gap.reason and gap.stream == "raw/forces"
    assert "estimated" in gap.reason  # the count across a stop/start is an estimate
    # lost ~ outage x rate (the estimate's error is the clock filter's, a few samples)
    assert abs(gap.lost - fake.lost_truth[0]) <= 12
    if code != -200279:
        assert gap.lost == pytest.approx(outage_s * 1000, abs=25)
    blocks = [e for e in events if isinstance(e, ForceBlock)]
    starts = [b.header.first_sample for b in blocks]
    assert all(b > a for a, b in itertools.pairwise(starts))
    after = [b for b in blocks if b.header.first_sample >= gap.header.first_sample]
    assert after and after[0].header.first_sample == gap.header.first_sample
    before = [b for b in blocks if b.header.first_sample < gap.header.first_sample]
    assert gap.header.first_sample == before[-1].header.first_sample + 100 + gap.lost
    c = src.counters()
    assert c["restarts"] == 1 and c["gaps"] == 1 and c["lost_samples"] == gap.lost
    assert c["read_errors"] == 1
    assert fake.calls.count(("start_task",)) == 2
    for b in blocks:
        check_block_data(b)


def test_timeout_with_partial_samples_keeps_them(fake: FakeInterpreter) -> None:
    fake.script = [("ok",), ("error", -200284, 40, 0.5)]
    src = open_fake(fake)
    try:
        events = collect(src, 4)
    finally:
        src.close()
    assert isinstance(events[1], ForceBlock) and events[1].volts.shape == (40, 12)
    check_block_data(events[1])
    assert isinstance(events[2], Gap) and events[2].header.first_sample == 140 + events[2].lost
    assert isinstance(events[3], ForceBlock)
    assert events[3].header.first_sample == events[2].header.first_sample


def test_failed_restart_recreates_task(fake: FakeInterpreter) -> None:
    fake.script = [("ok",), ("ok",), ("error", -200010, 0, 0.3)]
    fake.fail_starts = 1
    statuses: list[Status] = []
    src = open_fake(fake)
    try:
        events = collect(src, 6, statuses)
    finally:
        src.close()
    assert fake.tasks_created == 2
    assert any("re-creating the task" in s.text for s in statuses)
    assert sum(isinstance(e, Gap) for e in events) == 1
    assert len(fake.channels) == 12  # the new task got its channels again
    assert src.counters()["reopens"] == 1


# -- point 1: nothing ends the reader thread silently -------------------------------------


def test_rpc_error_from_start_in_a_restart_is_fatal_and_visible(fake: FakeInterpreter) -> None:
    """nidaqmx.errors.RpcError is not a DaqError: it used to end the thread silently."""
    fake.script = [("ok",), ("error", -200010, 0, 0.1)]
    fake.start_errors = [rpc_error("UNIMPLEMENTED", "This operation is not supported")]
    src = open_fake(fake)
    try:
        events, exc = until_failed(src)
        with pytest.raises(DaqFailed):  # and stays failed
            src.read(0.1)
        assert src._thread is not None and not src._thread.is_alive()
    finally:
        src.close()
    assert "UNIMPLEMENTED" in str(exc) and "\n" not in str(exc)
    errors = [e for e in events if isinstance(e, Status) and e.level == "error"]
    assert errors and "UNIMPLEMENTED" in errors[-1].text
    assert errors[-1].counters["fatal"] == 1
    assert src.failed and fake.calls[-1] == ("clear_task",)


def test_rpc_unavailable_from_start_reopens(fake: FakeInterpreter) -> None:
    fake.script = [("ok",), ("error", -200010, 0, 0.1)]
    fake.start_errors = [rpc_error("UNAVAILABLE", "Failed to connect to server")] * 2
    src = open_fake(fake, backoff_s=(0.01, 0.05))
    try:
        events = collect(src, 5)
    finally:
        src.close()
    assert sum(isinstance(e, Gap) for e in events) == 1
    assert src.counters()["reopens"] >= 1 and not src.failed


@pytest.mark.parametrize("exc", [TypeError("bug in the reader"), KeyError("x")])
def test_any_other_exception_in_the_reader_is_fatal(fake: FakeInterpreter,
                                                    exc: BaseException) -> None:
    fake.script = [("ok",), ("raise", exc)]
    src = open_fake(fake)
    try:
        events, failed = until_failed(src)
    finally:
        src.close()
    # what came before the failure is delivered
    assert next(e for e in events if not isinstance(e, Status)).header.first_sample == 0
    assert type(exc).__name__ in str(failed) and failed.__cause__ is exc
    assert any(isinstance(e, Status) and e.level == "error" and "reader thread failed" in e.text
               for e in events)


# -- point 2: classified errors, back-off, a bound ----------------------------------------


def test_repeating_error_backs_off_and_gives_up(fake: FakeInterpreter) -> None:
    """A repeating -200019 (ADC overrun) used to restart 200 times back to back."""
    fake.script = [("ok",)] + [("error", -200019, 0, 0.0)] * 50
    src = open_fake(fake, URL + "&restarts=4", backoff_s=(0.01, 0.04))
    try:
        events, exc = until_failed(src)
    finally:
        src.close()
    assert "giving up after 4 consecutive restarts" in str(exc) and "-200019" in str(exc)
    delays = [float(m.group(1)) for e in events if isinstance(e, Status)
              for m in [re.search(r"restart \d+ of 4 in ([\d.]+) s", e.text)] if m]
    assert delays == [0.01, 0.02, 0.04]  # the first restart is immediate
    assert fake.calls.count(("start_task",)) == 1 + 4
    assert src.counters()["restarts"] == 4


def test_isolated_errors_restart_immediately_every_time(fake: FakeInterpreter) -> None:
    # an overflow every 6 blocks; 0.5 s of clean reading resets the consecutive count
    fake.script = ([("ok",)] * 6 + [("error", -200361, 0, 0.05)]) * 6
    src = open_fake(fake, URL + "&restarts=2", backoff_s=(5.0, 5.0), settled_s=0.5)
    try:
        events = collect(src, 6 * 7 + 1)
    finally:
        src.close()
    assert sum(isinstance(e, Gap) for e in events) == 6 and not src.failed
    assert src.counters()["restarts"] == 6


def test_device_gone_reopens_with_backoff_without_limit(fake: FakeInterpreter) -> None:
    # then, right after the replug, an overflow: the reopen attempts do not count
    # towards the bound of consecutive restarts
    fake.script = [("ok",), ("error", -50405, 0, 2.0), ("ok",), ("error", -200010, 0, 0.1)]
    # unplugged: the re-created task cannot start for 5 attempts (more than restarts=2)
    fake.start_errors = [nidaqmx.errors.DaqError("Device cannot be accessed", -201003)] * 5
    statuses: list[Status] = []
    src = open_fake(fake, URL + "&restarts=2", backoff_s=(0.01, 0.02))
    try:
        events = collect(src, 5, statuses)
    finally:
        src.close()
    assert isinstance(events[3], Gap) and "-200010" in events[3].reason
    assert isinstance(events[1], Gap) and "device connection lost" in events[1].reason
    assert events[1].lost == pytest.approx(2000, abs=20)
    assert fake.tasks_created == 1 + 6 and src.counters()["reopens"] == 6
    assert any(s.level == "error" and "-50405" in s.text for s in statuses)
    assert not src.failed


def test_configuration_error_during_a_restart_is_fatal(fake: FakeInterpreter) -> None:
    fake.script = [("ok",), ("error", -200010, 0, 0.1)]
    fake.start_errors = [nidaqmx.errors.DaqError("The specified resource is reserved.",
                                                 -50103)] * 3
    fake.fail_starts = 0
    src = open_fake(fake)
    try:
        _, exc = until_failed(src)
    finally:
        src.close()
    assert "-50103" in str(exc) and "reserved" in str(exc)


# -- point 3: channel layout, rate and crosstalk on multiplexed boards --------------------


def test_diff_on_paired_channels_is_rejected_with_a_layout_that_works(
        fake: FakeInterpreter) -> None:
    src = NidaqForceSource("nidaqmx://Dev1/ai0:11?terminal=diff", mono_ns=fake.now_ns)
    with pytest.raises(DaqUnavailable) as err:
        src.start()
    msg = str(err.value)
    assert "\n" not in msg and "terminal=diff" in msg
    for bad in ("Dev1/ai8", "Dev1/ai9", "Dev1/ai10", "Dev1/ai11"):
        assert f"{bad} (rse, nrse)" in msg
    assert "Dev1/ai7 " not in msg and "Dev1/ai0:7,Dev1/ai16:19" in msg
    assert fake.tasks_created == 0  # checked before the driver saw a task


def test_documented_differential_layout_works(fake: FakeInterpreter) -> None:
    src = open_fake(fake, f"nidaqmx://{DIFF12}?terminal=diff")
    try:
        (b,) = collect(src, 1)
    finally:
        src.close()
    assert [c["phys"] for c in fake.channels] == (
        [f"Dev1/ai{i}" for i in range(8)] + [f"Dev1/ai{i}" for i in range(16, 20)])
    assert all(c["terminal"] == TerminalConfiguration.DIFF.value for c in fake.channels)
    check_block_data(b)


def test_rate_beyond_a_multiplexed_device_is_rejected(fake: FakeInterpreter) -> None:
    src = NidaqForceSource(URL.replace("rate=1000", "rate=200000"), mono_ns=fake.now_ns)
    with pytest.raises(DaqUnavailable) as err:
        src.start()
    msg = str(err.value)
    assert "rate=200000 Hz" in msg and "multiplexed, 2e+06 S/s aggregate" in msg
    assert "at most at 166667 Hz" in msg and fake.tasks_created == 0
    open_fake(fake, URL.replace("rate=1000", "rate=166000")).close()  # within the limit


def test_simultaneous_device_limit_is_per_channel(monkeypatch: pytest.MonkeyPatch) -> None:
    fake = FakeInterpreter(product="PXIe-4499", simultaneous=True, max_multi=204800.0,
                           max_single=204800.0)
    monkeypatch.setattr(nidaqmx.utils, "_select_interpreter",
                        lambda grpc_options=None, interpreter=None: fake)
    statuses: list[Status] = []
    src = open_fake(fake, URL.replace("rate=1000", "rate=200000"))
    try:
        collect(src, 1, statuses)
    finally:
        src.close()
    assert any("PXIe-4499, simultaneous, max 204800 Hz" in s.text for s in statuses)
    with pytest.raises(DaqUnavailable, match="simultaneous"):
        NidaqForceSource(URL.replace("rate=1000", "rate=250000"), mono_ns=fake.now_ns).start()


def test_no_such_device_is_one_line(fake: FakeInterpreter) -> None:
    src = NidaqForceSource(URL.replace("Dev1", "Dev9"), mono_ns=fake.now_ns)
    with pytest.raises(DaqUnavailable) as err:
        src.start()
    assert "no device 'Dev9'" in str(err.value) and "-200220" in str(err.value)
    assert "\n" not in str(err.value)


def test_crosstalk_warnings_become_status_warnings(monkeypatch: pytest.MonkeyPatch) -> None:
    fake = FakeInterpreter(commit_warnings=(200011,), read_warnings=(200012,))
    monkeypatch.setattr(nidaqmx.utils, "_select_interpreter",
                        lambda grpc_options=None, interpreter=None: fake)
    statuses: list[Status] = []
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        src = open_fake(fake)
        try:
            collect(src, 1, statuses)
        finally:
            src.close()
    assert not [w for w in caught if issubclass(w.category, nidaqmx.errors.DaqWarning)]
    texts = [s.text for s in statuses if s.level == "warning"]
    assert any("DAQmx warning 200011" in t and "cross-talk" in t for t in texts), texts
    assert any("DAQmx warning 200012" in t and "ADC" in t for t in texts), texts
    assert src.counters()["daq_warnings"] == 2


# -- configuration, missing pieces --------------------------------------------------------


def test_saturation_from_channel_limit(fake: FakeInterpreter) -> None:
    # channel 11 reads ~5.5 V: at a 5.5 V limit it is saturated, the others are not
    cal = uniform(5.0)
    chans = list(cal.channels)
    chans = [ChannelCalibration(c.name, c.sensitivity_n_per_v, 0.0,
                                5.5 if i == 11 else 10.0) for i, c in enumerate(chans)]
    cal = type(cal)(tuple(chans), source="test")
    src = open_fake(fake, URL, calibration=cal)
    try:
        (b,) = collect(src, 1)
    finally:
        src.close()
    assert [c["max"] for c in fake.channels] == [10.0] * 11 + [5.5]
    assert b.saturated[:, 11].all() and not b.saturated[:, :11].any()
    np.testing.assert_array_equal(b.scale_n_per_v, np.full(12, 5.0))


def test_configuration_error_is_one_line(fake: FakeInterpreter,
                                         monkeypatch: pytest.MonkeyPatch) -> None:
    def bad_range(*args: Any) -> None:
        raise nidaqmx.errors.DaqError("Requested value is not a supported value for this "
                                      "property.\n\nProperty: DAQmx_AI_Max",
                                      DAQmxErrors.INVALID_ATTRIBUTE_VALUE)

    monkeypatch.setattr(fake, "create_ai_voltage_chan", bad_range, raising=False)
    src = NidaqForceSource(URL + "&range=42", mono_ns=fake.now_ns)
    with pytest.raises(DaqUnavailable) as err:
        src.start()
    assert "\n" not in str(err.value) and "Requested value is not a supported" in str(err.value)
    assert str(int(DAQmxErrors.INVALID_ATTRIBUTE_VALUE.value)) in str(err.value)
    assert ("clear_task",) in fake.calls  # the half-built task was released


def test_driver_missing_gives_one_line_hint(monkeypatch: pytest.MonkeyPatch) -> None:
    def no_driver(grpc_options: Any = None, interpreter: Any = None) -> Any:
        raise nidaqmx.errors.DaqNotFoundError("Could not find an installation of NI-DAQmx.")

    monkeypatch.setattr(nidaqmx.utils, "_select_interpreter", no_driver)
    with pytest.raises(DaqUnavailable) as err:
        open_source(URL)
    msg = str(err.value)
    assert "\n" not in msg
    assert "installdriver" in msg and "grpc=" in msg and "sim://" in msg


def test_driver_missing_on_this_machine_real_package() -> None:
    # no patching: the real LibraryInterpreter; meaningful where no NI driver is installed
    try:
        nidaqmx.system.System.local().driver_version  # noqa: B018
    except nidaqmx.errors.DaqNotFoundError:
        pass
    else:
        pytest.skip("an NI-DAQmx driver is installed here")
    with pytest.raises(DaqUnavailable, match="NI-DAQmx driver not found"):
        open_source(URL)


class StubChannel:
    def __init__(self, target: str, options: Any = None) -> None:
        self.target, self.options, self.closed = target, dict(options or []), False

    def close(self) -> None:
        self.closed = True


def test_grpc_session_options(monkeypatch: pytest.MonkeyPatch) -> None:
    from nidaqmx.grpc_session_options import SessionInitializationBehavior

    fake = FakeInterpreter()
    seen: list[Any] = []

    def select(grpc_options: Any = None, interpreter: Any = None) -> Any:
        seen.append(grpc_options)
        return fake

    grpc_mod = types.ModuleType("grpc")
    grpc_mod.insecure_channel = StubChannel  # type: ignore[attr-defined]
    monkeypatch.setitem(sys.modules, "grpc", grpc_mod)
    monkeypatch.setattr(nidaqmx.utils, "_select_interpreter", select)
    src = NidaqForceSource(URL.replace("block_ms=100", "block_ms=1000") +
                           "&grpc=daq-host:31763&session=rig1", mono_ns=fake.now_ns)
    src.start()
    try:
        (b,) = collect(src, 1)
    finally:
        src.close()
    opts = seen[-1]
    assert isinstance(opts, nidaqmx.GrpcSessionOptions)
    assert opts.session_name == "rig1" and fake.name == "rig1"
    assert opts.initialization_behavior == SessionInitializationBehavior.INITIALIZE_SERVER_SESSION
    ch = opts.grpc_channel
    assert ch.target == "daq-host:31763" and ch.closed
    # a 1 s block of 12 x 1000 doubles fits; the limit is never below grpc's default 4 MB
    assert ch.options["grpc.max_receive_message_length"] >= 4 * 1024 * 1024
    assert isinstance(b, ForceBlock)


def test_grpc_unreachable_at_task_creation_is_one_line(monkeypatch: pytest.MonkeyPatch) -> None:
    fake = FakeInterpreter()

    def unreachable(name: str) -> Any:
        raise rpc_error("UNAVAILABLE", "Failed to connect to server")

    monkeypatch.setattr(fake, "create_task", unreachable, raising=False)
    grpc_mod = types.ModuleType("grpc")
    grpc_mod.insecure_channel = StubChannel  # type: ignore[attr-defined]
    real_grpc = pytest.importorskip("grpc")
    grpc_mod.StatusCode = real_grpc.StatusCode  # type: ignore[attr-defined]
    monkeypatch.setitem(sys.modules, "grpc", grpc_mod)
    monkeypatch.setattr(nidaqmx.utils, "_select_interpreter",
                        lambda grpc_options=None, interpreter=None: fake)
    src = NidaqForceSource(URL + "&grpc=daq-host:31763", mono_ns=fake.now_ns)
    with pytest.raises(DaqUnavailable) as err:
        src.start()
    msg = str(err.value)
    assert "cannot reach the NI gRPC Device Server at daq-host:31763" in msg
    assert "UNAVAILABLE" in msg and "\n" not in msg


def test_grpc_missing_says_what_to_install(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "grpc", None)  # import grpc -> ImportError
    with pytest.raises(DaqUnavailable, match=r"pip install 'nidaqmx\[grpc\]'"):
        open_source(URL + "&grpc=daq-host:31763")


@pytest.mark.parametrize("bad, part", [
    ("nidaqmx://Dev1/ai0:11?rate=fast", "expected float"),
    ("nidaqmx://Dev1/ai0:11?colour=red", "unknown option 'colour'"),
    ("nidaqmx://Dev1/ai0:7", "expected 12 physical channels"),
    ("nidaqmx://Dev1/ai0:7,Dev1/ai4:7", "listed twice"),
    ("nidaqmx://Dev1/ai0:11?terminal=single", "terminal='single'"),
    ("nidaqmx://Dev1/ai0:11?block_ms=100&buffer_s=0.1", "at least two blocks"),
    ("nidaqmx://Dev1/ai0:11?grpc=host", "HOST:PORT"),
    ("nidaqmx://Dev1/ai0:11?restarts=0", "restarts=0"),
])
def test_bad_urls_rejected_with_form(bad: str, part: str) -> None:
    with pytest.raises(SourceURLError) as err:
        NidaqForceSource(bad)
    assert part in str(err.value) and "form: nidaqmx://" in str(err.value)


def test_close_with_full_queue_is_prompt_and_idempotent(fake: FakeInterpreter) -> None:
    import time

    src = open_fake(fake)
    deadline = time.monotonic() + 2.0
    while src._queue.qsize() < src._queue.maxsize and time.monotonic() < deadline:
        time.sleep(0.01)
    assert src._queue.full()  # the reader waits on the consumer, nothing is dropped
    t0 = time.monotonic()
    src.close()
    src.close()
    assert time.monotonic() - t0 < 1.0
    assert fake.calls.count(("clear_task",)) == 1
    assert src.counters()["gaps"] == 0


def test_acquisition_exits_nonzero_and_closes_a_failed_source(
        fake: FakeInterpreter, tmp_path: Any) -> None:
    """The service publishes why, closes the task and ends with the error (`sixaxis
    acquire` exits 1 on it, and its supervisor restarts it)."""
    from config.daemon import DaemonConfig
    from sixaxis.acquire import AcquireService

    class Publisher:
        def __init__(self) -> None:
            self.messages: list[Any] = []

        def publish(self, msg: Any) -> None:
            self.messages.append(msg)

    fake.script = [("ok",), ("raise", rpc_error("PERMISSION_DENIED", "bad api key"))]
    cfg = DaemonConfig()
    cfg.acquire.daq, cfg.acquire.imu = URL, ""
    cfg.service.state_dir = str(tmp_path)
    pub = Publisher()
    svc = AcquireService(cfg, publisher=pub)  # type: ignore[arg-type]
    with pytest.raises(DaqFailed, match="PERMISSION_DENIED"):
        svc.run(threading.Event(), duration_s=20.0)
    assert fake.calls[-1] == ("clear_task",)  # the source was closed
    errors = [m for m in pub.messages if isinstance(m, Status) and m.level == "error"]
    assert errors and errors[0].component == "daq" and "PERMISSION_DENIED" in errors[0].text
    assert any(isinstance(m, ForceBlock) for m in pub.messages)
    assert svc.stats.source_events >= 1
    final = pub.messages[-1]
    assert isinstance(final, Status) and final.component == "acquire"
    assert final.text.startswith("acquisition ended: source failed: nidaqmx://")
    assert "PERMISSION_DENIED" in final.text and final.counters["daq.fatal"] == 1


@pytest.mark.parametrize("query, block_ms", [
    ("rate=1000", 100.0),
    ("rate=100000", 100.0),
    ("rate=200000", 50.0),  # above 100 kHz: half the samples per block (latency)
    ("rate=200000&block_ms=100", 100.0),  # an explicit block_ms wins
    ("rate=1000&block_ms=20", 20.0),
])
def test_default_block_ms_depends_on_the_rate(query: str, block_ms: float) -> None:
    from daq.nidaq import parse_url

    assert parse_url(f"nidaqmx://Dev1/ai0:11?{query}").block_ms == block_ms
