"""The decoder service: raw force and IMU blocks in, decoded blocks, view samples and health out.

Where a sample is decoded: `handle()` turns each `ForceBlock` into newtons and
pushes it through `decoder.StreamDecoder`, which carries the orientation across
blocks, together with the reference IMU's samples of the same time span.
`handle()` and `poll()` have no sockets, so tests drive them directly; `run()`
connects them to the bus. docs/decode-service.md has the details.

Stream rules:
- Output sample indices are acquisition indices: a DecodedBlock's
  `first_sample` is the index of its first decoded sample.
- IMU samples are put on the force stream's sample clock by their CLOCK_MONOTONIC
  times (`sample_mono_ns`, else the IMU header's mono_ns + k / rate_hz) against the
  latest force header. A force block is held until the IMU has covered its time span
  or `decoder.imu_wait_ms` has passed since it arrived; IMU samples that arrive after
  their time was decoded are counted late and dropped. No IMU sample for
  `decoder.imu_gap_ms` of force data: no-IMU mode (nothing held) until one arrives.
- A jump in `first_sample` (a Gap from the source, or blocks dropped on the bus)
  ends the decoder's stream (flush) and starts a new one at the next block,
  which continues from the orientation and body rate reached before the gap,
  advanced at that rate over the lost samples.
  The samples after a gap carry FLAG_AFTER_GAP until the status period ends.
- A restarted decoder process resumes from its checkpoint (`service.state_dir`/
  decoder.json, written every status period and at stop): it decodes the samples it
  missed from the recorder's file (`catch_up`, nothing lost) or, when they are not
  there in `decoder.catch_up_s`, bridges them as a gap.
- Where the bridged attitude cannot be trusted (the predicted bridge error or, fused,
  the attitude sigma above `decoder.reset_sigma_deg`; a start in the middle of an
  acquisition without a usable checkpoint) the samples carry FLAG_RESET: with the
  fused attitude until its sigma is below the threshold (when that sigma covers the
  bridge's error), otherwise for the rest of the acquisition.
- A channel the health monitor implicates for two status periods in a row is
  masked (auto_mask): decoding goes on from the healthy channels.
"""

from __future__ import annotations

import gc
import json
import logging
import math
import os
import tempfile
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

import decoder
from config.daemon import DaemonConfig, state_directory
from config.presets import load_model
from decoder import health
from decoder import quaternion as quat_ops
from decoder.clock_offset import ClockOffsetEstimator
from decoder.stream import DecodeResult, StreamDecoder
from sixaxis import sdnotify
from wire import bus, codec
from wire.messages import (
    TOPIC_DECODED,
    TOPIC_FORCES,
    TOPIC_GAP,
    TOPIC_IMU,
    DecodedBlock,
    ForceBlock,
    Gap,
    Header,
    ImuBlock,
    Message,
    Status,
    ViewSample,
    now_ns,
)

log = logging.getLogger("sixaxis.decode")

F64 = npt.NDArray[np.float64]
I64 = npt.NDArray[np.int64]

# Service-level flag bits (decoder.health uses bits 0-6 and 8-19).
FLAG_AFTER_GAP = 1 << 7
FLAG_RESET = 1 << 20  # attitude not trustworthy after a restart or gap (see the docstring)

CHECKPOINT_FILE = "decoder.json"
CHECKPOINT_VERSION = 1
# A checkpoint continues the acquisition when its last sample's time, advanced to the
# first new block, matches that block's mono_ns within this (plus 1e-3 of the span):
# the DAQ's filtered sample times are smooth, a new acquisition's are unrelated.
RESUME_TOLERANCE_NS = 50_000_000
CATCHUP_MARGIN_NS = 3_000_000_000  # read the recording from this long before the checkpoint
RESUBSCRIBE_WAIT_S = 2.0  # a restarted decoder waits this long for its first subscriber
IMU_BUFFER_S = 10.0  # IMU samples kept while no force block takes them
OFFSET_MIN_CONFIDENCE = 0.9  # the online clock-offset estimate is applied from here on ...
OFFSET_MIN_SECONDS = 3.0  # ... with at least this much IMU data in its window
CHANNEL_BAD_FRACTION = 0.01  # health.channel_ok's min_fraction: implicated in 1 % of a period
_CHANNEL_BITS = ((1 << health.N_CHANNELS) - 1) << health.FLAG_CHANNEL_SHIFT



@dataclass
class DecodeStats:
    blocks_in: int = 0
    samples_in: int = 0
    samples_out: int = 0
    blocks_out: int = 0
    gaps: int = 0
    lost_samples: int = 0
    restarts: int = 0  # the source restarted (index went back)
    process_restarts: int = 0  # this decoder resumed from a checkpoint of an earlier process
    recovered_samples: int = 0  # samples missed while restarting, decoded from the recording
    reset_flagged: int = 0  # samples flagged FLAG_RESET (over restarts, via the checkpoint)
    tare_samples: int = 0
    bad_blocks: int = 0
    imu_blocks: int = 0
    imu_samples: int = 0  # received
    imu_used: int = 0  # handed to the decoder
    imu_late: int = 0  # arrived after their time was decoded
    imu_dropped: int = 0  # non-finite, before the stream, or over the buffer
    imu_wait_expired: int = 0  # force blocks released by the wait, not by IMU coverage
    imu_mode_changes: int = 0

    def as_counters(self) -> dict[str, int]:
        return {(f"imu.{k[4:]}" if k.startswith("imu_") else k): v
                for k, v in self.__dict__.items()}


class _ImuBuffer:
    """IMU samples received and not yet handed to the decoder, by CLOCK_MONOTONIC time."""

    def __init__(self) -> None:
        self.mono: I64 = np.zeros(0, dtype=np.int64)
        self.gyro: F64 = np.zeros((0, 3))
        self.acc: F64 = np.zeros((0, 3))
        self.mag: F64 = np.zeros((0, 3))
        self.last_mono: int | None = None  # newest sample time ever received
        self.period_ns = 5e6  # from the headers' rate

    def __len__(self) -> int:
        return len(self.mono)

    @staticmethod
    def sample_times(block: ImuBlock) -> I64:
        """Per-sample CLOCK_MONOTONIC ns: sample_mono_ns where known, else the header's."""
        h = block.header
        n = len(block.gyro)
        fallback = (h.mono_ns + np.round(np.arange(n) * (1e9 / h.rate_hz)).astype(np.int64)
                    if h.rate_hz > 0 else np.full(n, h.mono_ns, dtype=np.int64))
        if block.sample_mono_ns is None:
            return fallback
        t = np.asarray(block.sample_mono_ns, dtype=np.int64)
        return np.where(t >= 0, t, fallback)

    def add(self, mono: I64, gyro: F64, acc: F64, mag: F64, rate_hz: float) -> None:
        if rate_hz > 0:
            self.period_ns = 1e9 / rate_hz
        self.mono = np.concatenate([self.mono, mono])
        self.gyro = np.concatenate([self.gyro, gyro])
        self.acc = np.concatenate([self.acc, acc])
        self.mag = np.concatenate([self.mag, mag])
        if len(mono) and np.any(np.diff(self.mono) < 0):
            order = np.argsort(self.mono, kind="stable")
            self.mono, self.gyro = self.mono[order], self.gyro[order]
            self.acc, self.mag = self.acc[order], self.mag[order]
        if len(mono):
            newest = int(mono.max())
            self.last_mono = newest if self.last_mono is None else max(self.last_mono, newest)

    def take(self, until_ns: float) -> tuple[I64, F64, F64, F64]:
        """Remove and return the samples with time < until_ns."""
        k = int(np.searchsorted(self.mono, until_ns, side="left"))
        out = self.mono[:k], self.gyro[:k], self.acc[:k], self.mag[:k]
        self.mono, self.gyro = self.mono[k:], self.gyro[k:]
        self.acc, self.mag = self.acc[k:], self.mag[k:]
        return out

    def limit(self, keep_s: float) -> int:
        """Drop the oldest samples beyond keep_s seconds' worth; return how many."""
        cap = max(1, round(keep_s * 1e9 / self.period_ns))
        extra = len(self) - cap
        if extra <= 0:
            return 0
        self.take(float(self.mono[extra]))
        return extra


@dataclass
class _Resume:
    """What a checkpoint gives a new stream: state to start from and how far to trust it."""

    quat: F64
    body_rate: F64
    attitude_state: dict[str, Any] | None
    gap_s: float = 0.0  # lost time the fused filter grows its uncertainty over


def _calibration_mount(path: str) -> npt.NDArray[np.float64] | None:
    """The [imu] mount of the calibration file at `path` ("" or no such table: None)."""
    if not path:
        return None
    from config.calibration import load_calibration

    mount = load_calibration(path).imu_mount
    return None if mount is None else np.asarray(mount, dtype=float)


def write_state(path: Path, state: dict[str, Any]) -> None:
    """Write a checkpoint `state` to `path` atomically (temporary file, fsync, rename)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    try:
        with os.fdopen(fd, "w") as f:
            json.dump(state, f, allow_nan=False)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


class CheckpointWriter:
    """Writes the checkpoints of `run()` in a thread of its own, newest state first.

    A write ends in an fsync, which waits for the disk: while the recorder writes a
    200 kHz recording that took 37 ms at the median and up to 250 ms, every second, and
    the decode loop waited with it (the blocks queued meanwhile were the decoded
    topic's p99 latency: BENCHMARKS.md, latency section). `submit` only hands the state
    over; a state not yet written when the next one comes is replaced (counted), since
    only the newest matters. `close` writes what is pending and waits for it.
    """

    def __init__(self, path: Path,
                 write: Callable[[Path, dict[str, Any]], None] | None = None) -> None:
        self.path = path
        self._write = write
        self._cond = threading.Condition()
        self._pending: dict[str, Any] | None = None
        self._busy = False
        self._closed = False
        self.writes = 0
        self.replaced = 0  # states superseded before they were written
        self.errors = 0
        self.write_max_us = 0  # longest write since the last counters()
        self._thread = threading.Thread(target=self._run, name="decoder-checkpoint",
                                        daemon=True)
        self._thread.start()

    def submit(self, state: dict[str, Any]) -> None:
        with self._cond:
            if self._pending is not None:
                self.replaced += 1
            self._pending = state
            self._cond.notify()

    def _run(self) -> None:
        while True:
            with self._cond:
                while self._pending is None and not self._closed:
                    self._cond.wait()
                state, self._pending = self._pending, None
                if state is None:
                    return  # closed, nothing left
                self._busy = True
            t0 = time.monotonic_ns()
            try:
                (self._write or write_state)(self.path, state)  # None: write_state
            except (OSError, ValueError) as exc:  # a full disk must not stop decoding
                self.errors += 1
                log.error("cannot write the decoder checkpoint %s: %s", self.path, exc)
            else:
                self.writes += 1
            finally:
                us = (time.monotonic_ns() - t0) // 1000
                with self._cond:
                    self.write_max_us = max(self.write_max_us, us)
                    self._busy = False
                    self._cond.notify_all()

    def flush(self, timeout: float | None = None) -> bool:
        """Wait until every submitted state is written; False on timeout."""
        with self._cond:
            return self._cond.wait_for(lambda: self._pending is None and not self._busy,
                                       timeout)

    def close(self, timeout: float = 30.0) -> None:
        """Write what is pending, then stop the thread."""
        with self._cond:
            self._closed = True
            self._cond.notify_all()
        self._thread.join(timeout)

    def counters(self) -> dict[str, int]:
        with self._cond:
            c = {"checkpoint.writes": self.writes, "checkpoint.replaced": self.replaced,
                 "checkpoint.errors": self.errors,
                 "checkpoint.write_max_us": self.write_max_us}
            self.write_max_us = 0
        return c


class GcPauses:
    """The garbage collector's pauses in this process (gc.callbacks), for the status.

    A collection stops the decode loop for its whole duration; `counters()` gives the
    collections and the longest pause since it was last called."""

    def __init__(self) -> None:
        self.collections = 0
        self.full = 0  # of the oldest generation (2)
        self.pause_max_us = 0
        self._t0 = 0

    def __call__(self, phase: str, info: dict[str, int]) -> None:
        if phase == "start":
            self._t0 = time.monotonic_ns()
            return
        self.collections += 1
        self.full += info.get("generation") == 2
        self.pause_max_us = max(self.pause_max_us, (time.monotonic_ns() - self._t0) // 1000)

    def install(self) -> None:
        gc.callbacks.append(self)

    def remove(self) -> None:
        if self in gc.callbacks:
            gc.callbacks.remove(self)

    def counters(self) -> dict[str, int]:
        c = {"gc.collections": self.collections, "gc.full_collections": self.full,
             "gc.pause_max_us": self.pause_max_us}
        self.pause_max_us = 0
        return c


def freeze_startup_objects() -> int:
    """Move every object alive now (modules, compiled kernels, the configuration: 150,000
    objects after the warm-up) out of the garbage collector's reach; returns how many.

    A full collection traversed them all, 45-120 ms with the decode loop stopped, a few
    times a minute at 200 kHz; frozen, a full collection sees only what was made since
    (well under a millisecond). They are alive for the whole process anyway."""
    gc.collect()
    gc.freeze()
    return gc.get_freeze_count()


class DecodeService:
    """Turns raw topics into decoded topics (see the module docstring)."""

    def __init__(self, cfg: DaemonConfig, model: decoder.SensorModel | None = None,
                 auto_mask: bool = True, clock: Callable[[], float] = time.monotonic) -> None:
        self.cfg = cfg
        self.model = model or load_model(cfg.sensor.preset)
        if cfg.sensor.gravity is not None:
            self.model = decoder.SensorModel(
                mass=self.model.mass, half_edge=self.model.half_edge,
                branch_length=self.model.branch_length, stiffness=self.model.stiffness,
                gravity=tuple(cfg.sensor.gravity))
        self.method = decoder.DEFAULT_METHOD if cfg.decoder.method == "default" else "paper"
        self.leak_hz = cfg.decoder.leak_hz or None
        # The attitude estimator in use: "fused" needs magnus4 without the leak.
        self.attitude = cfg.decoder.attitude
        if self.attitude == "fused" and (self.method != "magnus4" or self.leak_hz):
            log.warning("decoder.attitude = 'fused' needs decoder.method = 'default' and "
                        "leak_hz = 0: integrating the forces alone")
            self.attitude = "integrate"
        d = cfg.decoder
        changes: dict[str, Any] = {"imu_rate_hz": d.imu_rate_hz,
                                   "imu_bandwidth_hz": d.imu_bandwidth_hz,
                                   "update_hz": d.attitude_update_hz}
        if d.imu_gyro_range_dps > 0:
            changes["gyro_range_dps"] = d.imu_gyro_range_dps
        self.attitude_config = decoder.AttitudeConfig.for_imu(d.imu_model, **changes)
        self.imu_mount = np.asarray(cfg.decoder.imu_mount, dtype=float)
        self.imu_mount /= np.linalg.norm(self.imu_mount)
        self.imu_mount_source = "decoder.imu_mount"
        measured = _calibration_mount(cfg.acquire.calibration)
        if measured is not None:
            # The calibration file's [imu] mount (measured by `sixaxis calibrate`) wins.
            if abs(float(np.dot(measured, self.imu_mount))) < 1.0 - 1e-9:
                log.warning("decoder.imu_mount %s is overridden by [imu] mount %s of %s",
                            list(cfg.decoder.imu_mount), list(measured),
                            cfg.acquire.calibration)
            self.imu_mount = measured
            self.imu_mount_source = f"{cfg.acquire.calibration} [imu] mount"
        self.reset_rad = math.radians(cfg.decoder.reset_sigma_deg)
        self.auto_mask = auto_mask
        self.clock = clock  # monotonic seconds (tests drive the IMU wait with their own)
        self.stats = DecodeStats()
        self.stream: StreamDecoder | None = None
        self.rate = 0.0
        self.stream_start = 0  # acquisition index of the stream's first sample
        self.next_in = -1  # acquisition index expected next (-1: nothing yet)
        self.ref: tuple[int, int, int] = (0, 0, 0)  # (index, utc_ns, mono_ns) of a known sample
        self.source = ""
        self.mask = np.ones(12, dtype=bool)
        self.tare: np.ndarray | None = None
        self._tare_blocks: list[ForceBlock] = []
        # Per-channel counts of the samples health implicates, over the status period
        # (counted per block: one pass over the flags, instead of a (samples, 12) table of
        # the whole period at the status, 15-35 ms at 200 kHz).
        self._period_hits = np.zeros(health.N_CHANNELS, dtype=np.int64)
        self._period_samples = 0
        self._suspect = np.zeros(12, dtype=bool)
        self._after_gap = False
        self._carry: _Resume | None = None  # state for the next stream (gap, checkpoint)
        self._last_state: tuple[np.ndarray, np.ndarray] | None = None
        self._last_sample = -1  # acquisition index of the last decoded sample
        self._last_mono = 0  # and its CLOCK_MONOTONIC ns
        self._last_attitude_state: dict[str, Any] | None = None
        self._alpha_max = (0.0, 0.0)  # max |angular acceleration|: (previous, this period)
        self.channel_ok: list[bool] = [True] * 12
        # Trust in the attitude (FLAG_RESET): untrusted for good (no sigma can clear it)
        # or resetting until the fused sigma is below reset_sigma_deg.
        self.untrusted = False
        self.resetting = False
        self._bridge_bound: float | None = None  # bridge error the fused sigma must cover
        # Predicted bridge error: (rad at sample i0, rad/s growth, i0) (see _judge_bridge).
        self._drift: tuple[float, float, int] | None = None
        self._checkpoint: dict[str, Any] | None = None  # loaded, used by the first block
        # IMU alignment.
        self._imu = _ImuBuffer()
        self.imu_active = False
        self._imu_since: int | None = None  # mono ns from which an expected IMU is missing
        self._held: deque[tuple[ForceBlock, float]] = deque()
        self._latest_header: Header | None = None  # latest force header received
        self._latest_end = 0.0  # mono ns of its last sample
        self._pushed_until = -math.inf  # mono ns before which IMU samples are late
        self._recent: deque[tuple[int, F64]] = deque()  # (first index, newtons) for views
        self._wait_sum = 0.0
        self._wait_max = 0.0
        self._wait_n = 0
        self._mono0: int | None = None  # time origin of the offset estimator
        self.offset: ClockOffsetEstimator | None = None
        # Subtracted from the IMU's times: decoder.imu_offset_ms, or the online estimate
        # once confident (decoder.imu_offset_auto).
        self.offset_applied_s = cfg.decoder.imu_offset_ms / 1e3
        self._offset_estimate: tuple[int, int] | None = None  # (us, confidence %) of status
        self._offset_second = 0  # whole seconds of force data at the last estimate
        self._events: list[Message] = []
        self.subscribers = 0  # to the decoded topic, as last seen by run() (checkpointed)
        self.suppress_until = -1  # decoded samples up to this index are not published again
        self._imu_dedupe_until = -1  # IMU samples up to this mono ns were fed from the recording
        self._rate_correction = np.zeros(3)  # subtracted from a caught-up restart's body rate
        self._resume_subscribers = 1

    # -- the stream ---------------------------------------------------------------------
    def _new_stream(self, block: ForceBlock) -> None:
        h = block.header
        self.rate = h.rate_hz
        fused = self.attitude == "fused"
        self.stream = StreamDecoder(
            self.model, self.rate, method=self.method, mask=self.mask, tare=self.tare,
            leak_hz=self.leak_hz, attitude=self.attitude,
            imu_mount=self.imu_mount if fused else None,
            attitude_config=self.attitude_config if fused else None)
        carry, self._carry = self._carry, None
        if carry is not None:
            self._start_from(self.stream, carry)
        self.stream_start = h.first_sample
        self.source = h.source
        if self.offset is None or self.offset.rate != self.rate:
            d = self.cfg.decoder
            self.offset = ClockOffsetEstimator(self.rate, lowpass_hz=d.imu_bandwidth_hz,
                                               filter_rate_hz=d.imu_rate_hz)

    def warm_up(self, rate_hz: float = 1000.0) -> float:
        """Decode a short stream at rest, IMU included, and throw it away; returns seconds.

        The compiled kernels (numba) compile on first use, or load from their cache: that
        can take tens of seconds on a new installation, and must happen before READY, not
        while the first blocks of a live stream queue up."""
        t0 = time.monotonic()
        fused = self.attitude == "fused"
        dec = StreamDecoder(self.model, rate_hz, method=self.method, attitude=self.attitude,
                            leak_hz=self.leak_hz,
                            imu_mount=self.imu_mount if fused else None,
                            attitude_config=self.attitude_config if fused else None)
        n = 400
        forces = np.tile(self.model.rest_forces(), (n, 1))
        t_imu = np.arange(0.0, n / rate_hz, 0.005)
        imu = decoder.ImuInput(t_imu, np.zeros((t_imu.size, 3)),
                               np.tile(-np.asarray(self.model.g), (t_imu.size, 1)),
                               np.tile([20.0, 0.0, 40.0], (t_imu.size, 1)))
        dec.push(forces, imu=imu if fused else None)
        dec.flush()
        return time.monotonic() - t0

    def _start_from(self, stream: StreamDecoder, carry: _Resume) -> None:
        state = carry.attitude_state if stream.attitude == "fused" else None
        try:
            stream.set_state(carry.quat, carry.body_rate, attitude_state=state,
                             gap_s=carry.gap_s)
        except ValueError as exc:  # e.g. a checkpoint of another rate or update interval
            log.warning("the fused filter cannot continue from its saved state (%s): "
                        "starting it afresh, attitude not trusted", exc)
            stream.set_state(carry.quat, carry.body_rate)
            self._distrust()

    def _bridge(self, lost: int) -> tuple[np.ndarray, np.ndarray] | None:
        """The state to resume from after `lost` samples: the last decoded orientation
        advanced at the last body rate (the angular acceleration in the gap is unknown;
        zero is the least-biased guess). None when nothing was decoded yet."""
        if self._last_state is None:
            return None
        return self._advance(*self._last_state, (lost + 1) / self.rate)

    @staticmethod
    def _advance(q: np.ndarray, w: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
        return quat_ops.multiply(q, quat_ops.from_rotvec(w * dt)), w.copy()

    def _judge_bridge(self, dt: float, first: int, what: str) -> None:
        """After a constant-rate bridge over dt s up to sample `first`: predict its error.

        The angular acceleration in the gap is unknown, up to |alpha| (the largest of the
        last two status periods): the bridge's orientation is off by up to 1/2 |alpha| dt^2
        at `first`, and its body rate by |alpha| dt, which keeps turning the orientation
        away at that rate afterwards (nothing corrects it with "integrate"). FLAG_RESET
        goes on where that prediction passes reset_sigma_deg; with "fused", the filter's
        sigma decides instead when it covers the error (see _flag_reset).
        """
        a = max(self._alpha_max)
        theta, rate_err = 0.5 * a * dt * dt, a * dt
        if self._drift is not None:  # a bridge on top of an earlier one: errors add up
            t0, r0, i0 = self._drift
            theta += t0 + r0 * (first - i0) / self.rate
            rate_err += r0
        if theta == 0.0 and rate_err == 0.0:
            return
        self._drift = (theta, rate_err, first)
        lasts = (self.reset_rad - theta) / rate_err if rate_err > 0 else math.inf
        log.warning("%s: attitude bridged over %.3g s, off by up to %.3g deg, drifting by up "
                    "to %.3g deg/s: trusted for %.3g s more (decoder.reset_sigma_deg = %g)",
                    what, dt, math.degrees(theta), math.degrees(rate_err), max(0.0, lasts),
                    self.cfg.decoder.reset_sigma_deg)
        if self.attitude == "fused":
            self.resetting = True
            self._bridge_bound = theta

    def _bridge_error_now(self) -> list[float]:
        """[rad, rad/s] of the running bridge prediction at the last decoded sample."""
        assert self._drift is not None
        theta, rate_err, i0 = self._drift
        return [theta + rate_err * (self._last_sample - i0) / self.rate, rate_err]

    def _distrust(self) -> None:
        """Flag FLAG_RESET for the rest of the acquisition (no sigma can clear it)."""
        self.untrusted = True

    def _end_stream(self) -> list[Message]:
        if self.stream is None:
            return []
        out = self._emit(self.stream.flush())
        self._last_attitude_state = self._attitude_state()
        self.stream = None
        return out

    def _attitude_state(self) -> dict[str, Any] | None:
        if self.stream is None or self.stream.attitude != "fused":
            return self._last_attitude_state
        return self.stream.attitude_state()

    def _view_forces(self, first: int, n: int) -> list[tuple[int, F64]] | None:
        """The pushed force blocks (first index, newtons) holding samples first ..
        first + n - 1 (decoded blocks lag force blocks by the decoder's look-ahead), or
        None when some are missing. Not joined: the view takes a few rows of them."""
        while self._recent and self._recent[0][0] + len(self._recent[0][1]) <= first:
            self._recent.popleft()
        parts, idx = [], first
        for start, f in self._recent:
            if idx >= first + n:
                break
            if start > idx or start + len(f) <= idx:
                continue
            parts.append((start, f))
            idx = min(start + len(f), first + n)
        return parts if idx == first + n else None

    def _views(self, block: DecodedBlock, n: int) -> list[ViewSample]:
        """The view samples of a decoded block, with the branch forces of their samples.

        Only the decimated rows of the forces are read (a 200 kHz block has 20,000
        samples and 5 view samples): joining and rescaling the whole block for them
        cost more than the rest of the view."""
        first = block.header.first_sample
        views = list(codec.view_samples(block, None, max_rate_hz=self.cfg.decoder.view_rate_hz))
        parts = self._view_forces(first, n)
        if parts is not None:
            for v in views:
                i = v.header.first_sample
                for start, f in parts:
                    if start <= i < start + len(f):
                        v.forces_n = [float(x) for x in f[i - start]]
                        break
        return views

    def _emit(self, res: DecodeResult) -> list[Message]:
        n = len(res)
        if n == 0:
            return []
        first = self.stream_start + res.start
        skip = self.suppress_until - first + 1
        if skip > 0:  # already published by the process before a restart (caught up)
            res = _tail(res, min(skip, n))
            first += min(skip, n)
            n = len(res)
            if n == 0:
                return []
        flags = res.flags.astype(np.uint32, copy=True)
        if self._after_gap:
            flags |= np.uint32(FLAG_AFTER_GAP)
        sigma = res.attitude_sigma if res.attitude == "fused" else None
        self._flag_reset(flags, sigma, first)
        ref_idx, ref_utc, ref_mono = self.ref
        dt_ns = (first - ref_idx) * 1e9 / self.rate
        block = DecodedBlock(
            header=Header(seq=0, first_sample=first, rate_hz=self.rate,
                          utc_ns=ref_utc + round(dt_ns), mono_ns=ref_mono + round(dt_ns),
                          source=self.source),
            acc=res.acc, eps=res.eps, quat=res.quat, body_rate=res.body_rate,
            residuals=res.residuals, flags=flags, method=res.method,
            specific_force=res.specific_force, eps_body=res.eps_body,
            attitude_sigma=res.attitude_sigma, attitude=res.attitude,
        )
        self._last_state = (res.quat[-1].copy(), res.body_rate[-1].copy())
        self._last_sample = first + n - 1
        self._last_mono = ref_mono + round((first + n - 1 - ref_idx) * 1e9 / self.rate)
        alpha = float(np.sqrt(np.max(np.einsum("ij,ij->i", res.eps, res.eps))))
        if math.isfinite(alpha):
            self._alpha_max = (self._alpha_max[0], max(self._alpha_max[1], alpha))
        if self.offset is not None and self._mono0 is not None and self.stats.imu_samples:
            t = (ref_mono - self._mono0 + (first - ref_idx + np.arange(n)) * 1e9 / self.rate)
            self.offset.add_body_rate(t / 1e9, res.body_rate)
        self._count_channel_flags(res.flags)
        self.stats.samples_out += n
        self.stats.blocks_out += 1
        out: list[Message] = [block]
        out.extend(self._views(block, n))
        return out

    def _count_channel_flags(self, flags: npt.NDArray[np.uint32]) -> None:
        """Add a block's flags to the period's per-channel counts (status: channel_ok)."""
        self._period_samples += len(flags)
        hit = flags[(flags & np.uint32(_CHANNEL_BITS)) != 0]  # usually none
        if len(hit):
            self._period_hits += health.channels_flagged(hit).sum(axis=0)

    def _flag_reset(self, flags: npt.NDArray[np.uint32], sigma: F64 | None,
                    first: int) -> None:
        """Set FLAG_RESET on samples first .. first + len(flags) - 1 where the attitude is
        not trustworthy (module docstring, _judge_bridge)."""
        n = len(flags)
        if self.untrusted:
            bad = np.ones(n, dtype=bool)
        else:
            bad = np.zeros(n, dtype=bool)

            def worst(rows: slice = slice(None)) -> F64:
                # the larger sigma of each sample (NaN: untrusted); only when needed
                assert sigma is not None
                out: F64 = np.nan_to_num(np.max(sigma[rows], axis=1), nan=math.inf)
                return out

            bound, self._bridge_bound = self._bridge_bound, None
            if (bound is not None and sigma is not None and n
                    and worst(slice(0, 1))[0] >= 0.5 * bound):
                self._drift = None  # the filter knows how uncertain it is: its sigma decides
            if self._drift is not None:
                theta, rate_err, i0 = self._drift
                pred = theta + rate_err * (first + np.arange(n) - i0) / self.rate
                over = pred > self.reset_rad
                if over.any():
                    k = int(np.argmax(over))
                    bad[k:] = True
                    log.warning("bridged attitude off by more than %g deg from sample %d on: "
                                "FLAG_RESET for the rest of the acquisition",
                                self.cfg.decoder.reset_sigma_deg, first + k)
                    self._distrust()
            if self.resetting:
                if sigma is None:
                    bad[:] = True
                else:
                    good = worst() <= self.reset_rad
                    k = int(np.argmax(good)) if good.any() else n
                    bad[:k] = True
                    if k < n:
                        self.resetting = False
                        if not self.untrusted:
                            log.info("attitude sigma <= %g deg again from sample %d",
                                     self.cfg.decoder.reset_sigma_deg, first + k)
        if bad.any():
            flags[bad] |= np.uint32(FLAG_RESET)
            self.stats.reset_flagged += int(bad.sum())

    # -- input ---------------------------------------------------------------------------
    def handle(self, msg: Message) -> list[Message]:
        """Messages to publish in answer to one received message."""
        if isinstance(msg, ForceBlock):
            return self._on_forces(msg)
        if isinstance(msg, ImuBlock):
            return self._on_imu(msg)
        if isinstance(msg, Gap) and msg.stream == TOPIC_FORCES:
            log.warning("source reports %d samples lost before %d: %s",
                        msg.lost, msg.header.first_sample, msg.reason)
        return []

    def poll(self) -> list[Message]:
        """Release the force blocks whose IMU wait has expired (call it often)."""
        return self._release()

    def _on_forces(self, block: ForceBlock) -> list[Message]:
        h = block.header
        if block.volts.ndim != 2 or block.volts.shape[1] != 12 or h.rate_hz <= 0:
            self.stats.bad_blocks += 1
            log.error("dropped a force block of shape %s at %g Hz", block.volts.shape, h.rate_hz)
            return []
        self._latest_header = h
        self._latest_end = self._block_end_ns(block)
        if self._mono0 is None:
            self._mono0 = h.mono_ns
        self._held.append((block, self.clock()))
        return self._release()

    def _on_imu(self, block: ImuBlock) -> list[Message]:
        h = block.header
        n = len(block.gyro)
        self.stats.imu_blocks += 1
        self.stats.imu_samples += n
        if n == 0:
            return self._release()
        mono = _ImuBuffer.sample_times(block)
        gyro = np.asarray(block.gyro, dtype=float).reshape(n, 3)
        acc = np.asarray(block.acc, dtype=float).reshape(n, 3)
        mag = (np.full((n, 3), math.nan) if block.mag is None
               else np.asarray(block.mag, dtype=float).reshape(n, 3))
        fresh = mono > self._imu_dedupe_until  # not already fed from the recording
        if not fresh.all():
            mono, gyro, acc, mag = mono[fresh], gyro[fresh], acc[fresh], mag[fresh]
        ok = np.isfinite(gyro).all(axis=1) & np.isfinite(acc).all(axis=1)
        self.stats.imu_dropped += int((~ok).sum())
        late = ok & (mono < self._pushed_until)
        self.stats.imu_late += int(late.sum())
        keep = ok & ~late
        self._imu.add(mono[keep], gyro[keep], acc[keep], mag[keep], h.rate_hz)
        self.stats.imu_dropped += self._imu.limit(IMU_BUFFER_S)
        if keep.any() and not self.imu_active:
            self._set_imu_mode(True, f"IMU samples arriving ({h.source or 'imu'}): "
                               "decoding with the IMU")
        return self._release()

    def expect_imu(self) -> None:
        """An IMU is configured: hold force blocks for it from the start (so the first
        blocks get its samples too, the same in a live run and in its replay), until
        imu_gap_ms of force data have no IMU sample."""
        self.imu_active = True

    def _set_imu_mode(self, on: bool, text: str) -> None:
        self.imu_active = on
        self.stats.imu_mode_changes += 1
        (log.info if on else log.warning)("%s", text)
        self._events.append(self._status("info" if on else "warning", text,
                                         {"imu.mode": int(on)}))

    def _block_end_ns(self, block: ForceBlock) -> float:
        """CLOCK_MONOTONIC ns of the block's last sample."""
        h = block.header
        return h.mono_ns + (block.volts.shape[0] - 1) * 1e9 / h.rate_hz

    def _release(self) -> list[Message]:
        out: list[Message] = []
        now = self.clock()
        wait = self.cfg.decoder.imu_wait_ms / 1e3
        gap_ns = self.cfg.decoder.imu_gap_ms * 1e6
        while self._held:
            block, arrived = self._held[0]
            end = self._block_end_ns(block)
            if self.imu_active:
                last = self._imu.last_mono
                if last is None:  # expected (run()) but not seen yet: waited for since then
                    if self._imu_since is None:
                        self._imu_since = block.header.mono_ns
                    last = self._imu_since
                # The block takes the IMU samples before `until`. It is covered once the
                # next IMU sample is due at or past `until` (IMU samples come in order, one
                # period apart; 10 % of a period of margin for jitter): which samples go with
                # which block then does not depend on when they arrived, and a block does
                # not wait for the IMU sample after its end.
                until = end + 0.5e9 / block.header.rate_hz - 0.9 * self._imu.period_ns
                newest = self._latest_end  # the newest force data received
                if newest - last > gap_ns:
                    self._set_imu_mode(False, f"no IMU sample for {(newest - last) / 1e6:.0f} ms "
                                       f"of force data (> decoder.imu_gap_ms = "
                                       f"{self.cfg.decoder.imu_gap_ms:g}): decoding without the "
                                       "IMU until it returns")
                elif last < until:  # the IMU has not covered the span yet (see above)
                    if now - arrived < wait:
                        break
                    self.stats.imu_wait_expired += 1
            self._held.popleft()
            held_s = now - arrived
            self._wait_sum += held_s
            self._wait_max = max(self._wait_max, held_s)
            self._wait_n += 1
            out += self._process(block)
        return self._take_events() + out

    def _take_events(self) -> list[Message]:
        ev, self._events = self._events, []
        return ev

    def _process(self, block: ForceBlock) -> list[Message]:
        """Stream bookkeeping and decoding of one force block, in arrival order."""
        h = block.header
        n = int(block.volts.shape[0])
        self.stats.blocks_in += 1
        self.stats.samples_in += n
        out: list[Message] = []
        if self.next_in < 0:
            self._first_block(block)
        elif h.first_sample > self.next_in:
            lost = h.first_sample - self.next_in
            self.stats.gaps += 1
            self.stats.lost_samples += lost
            log.warning("%d samples missing before %d: new decoder stream", lost,
                        h.first_sample)
            out += self._end_stream()
            bridged = self._bridge(lost)
            if bridged is not None:
                self._carry = _Resume(*bridged, self._last_attitude_state,
                                      (lost + 1) / self.rate)
                self._judge_bridge((lost + 1) / self.rate, h.first_sample,
                                   f"{lost} samples lost")
            self._after_gap = True
        elif h.first_sample < self.next_in or h.rate_hz != self.rate:
            log.warning("source restarted (index %d after %d, %g Hz): new decoder stream",
                        h.first_sample, self.next_in, h.rate_hz)
            self.stats.restarts += 1
            out += self._end_stream()
            self._last_attitude_state = None
            self._last_state = None
            # A new acquisition starts at rest (eq. 37); one that resumes mid-way does not.
            self.untrusted = h.first_sample != 0
            self.resetting = False
            self._drift = None
            if self.offset is not None:
                self.offset.reset()
            self._mono0 = h.mono_ns
            self._recent.clear()
        self.next_in = h.first_sample + n
        self.rate = h.rate_hz  # also while the tare is collected, before any stream exists
        self.ref = (h.first_sample, h.utc_ns, h.mono_ns)
        if self.tare is None and self.cfg.decoder.tare_seconds > 0:
            return out + self._collect_tare(block)
        return out + self._decode(block)

    def _decode(self, block: ForceBlock) -> list[Message]:
        if self.stream is None:
            self._new_stream(block)
        assert self.stream is not None
        h = block.header
        newtons = block.newtons()
        self._recent.append((h.first_sample, newtons))
        # The IMU samples up to half a force period past the block's last sample: later
        # ones belong to the next block.
        until = self._block_end_ns(block) + 0.5e9 / h.rate_hz
        self._pushed_until = max(self._pushed_until, until)
        mono, gyro, acc, mag = self._imu.take(until)
        start_ns = h.mono_ns - 0.5e9 / h.rate_hz
        if self.stream.received == 0:  # samples before the stream's first sample: unusable
            early = mono < start_ns
            self.stats.imu_dropped += int(early.sum())
            mono, gyro, acc, mag = mono[~early], gyro[~early], acc[~early], mag[~early]
        if len(mono) and self.offset is not None and self._mono0 is not None:
            self.offset.add_gyro((mono - self._mono0) / 1e9,
                                 quat_ops.rotate(self.imu_mount, gyro))
        # The offset estimate is updated at whole seconds of force data (not of the wall
        # clock), so that a replay at any speed applies it at the same samples.
        second = int((h.first_sample + len(newtons)) // h.rate_hz)
        if second > self._offset_second:
            self._offset_second = second
            self._update_offset()
        imu = None
        if len(mono) and self.stream.attitude == "fused":
            # IMU stamps late by the clock offset: the samples describe t_s - offset.
            t_s = self._stream_time(h, mono) - self.offset_applied_s
            imu = decoder.ImuInput(t_s=t_s, gyro=gyro, acc=acc,
                                   mag=mag if np.isfinite(mag).all() else None)
            self.stats.imu_used += len(mono)
        return self._emit(self.stream.push(newtons, block.saturated, imu=imu))

    def _stream_time(self, h: Header, mono: I64) -> F64:
        """IMU times on the stream's sample clock: sample i of the stream is at i / rate.
        The latest force header is the reference (the freshest DAQ-to-host mapping)."""
        ref = self._latest_header
        if ref is None or ref.first_sample < h.first_sample or ref.rate_hz != h.rate_hz:
            ref = h  # a later header from another stream (restart): use this block's
        t: F64 = ((ref.first_sample - self.stream_start) / ref.rate_hz
                  + (mono - ref.mono_ns) / 1e9)
        return t

    def _collect_tare(self, block: ForceBlock) -> list[Message]:
        """Hold blocks until tare_seconds are in, take the tare, then decode them all."""
        self._tare_blocks.append(block)
        held = sum(b.volts.shape[0] for b in self._tare_blocks)
        if held < self.cfg.decoder.tare_seconds * block.header.rate_hz:
            return []
        forces = np.concatenate([b.newtons() for b in self._tare_blocks])
        self.tare = decoder.tare(self.model, forces)
        self.stats.tare_samples = held
        log.info("tare from %d samples at rest: offsets %s N", held,
                 np.array2string(self.tare, precision=4))
        blocks, self._tare_blocks = self._tare_blocks, []
        out: list[Message] = []
        for b in blocks:
            out += self._decode(b)
        return out

    def finish(self) -> list[Message]:
        """End of input: decode what is held (IMU wait, tare not complete, look-ahead)."""
        out: list[Message] = []
        while self._held:
            out += self._process(self._held.popleft()[0])
        if self._tare_blocks:
            log.warning("input ended before the tare was complete: decoding without tare")
            blocks, self._tare_blocks = self._tare_blocks, []
            self.cfg.decoder.tare_seconds = 0.0
            for b in blocks:
                out += self._decode(b)
        return self._take_events() + out + self._end_stream()

    # -- continuity ------------------------------------------------------------------------
    def checkpoint(self) -> dict[str, Any] | None:
        """The state a restarted decoder resumes from (JSON-serialisable), or None when
        nothing was decoded yet. docs/decode-service.md describes the fields."""
        if self._last_state is None:
            return None
        q, w = self._last_state
        return {
            "version": CHECKPOINT_VERSION,
            "written_utc_ns": time.time_ns(),
            "source": self.source,
            "rate_hz": self.rate,
            "method": self.method,
            "attitude": self.attitude,
            "last_sample": self._last_sample,
            "last_mono_ns": self._last_mono,
            "quat": [float(x) for x in q],
            "body_rate": [float(x) for x in w],
            "alpha_max": float(max(self._alpha_max)),
            "tare": None if self.tare is None else [float(x) for x in self.tare],
            "mask": [bool(x) for x in self.mask],
            "attitude_state": self._attitude_state() if self.stream is not None
            else self._last_attitude_state,
            "trusted": not self.untrusted,
            "bridge_error": None if self._drift is None else self._bridge_error_now(),
            "process_restarts": self.stats.process_restarts,
            "reset_flagged": self.stats.reset_flagged,
            "subscribers": self.subscribers,
            "imu_offset_s": self.offset_applied_s,
        }

    def write_checkpoint(self, path: Path) -> bool:
        """Write the checkpoint atomically (temporary file, fsync, rename)."""
        state = self.checkpoint()
        if state is None:
            return False
        write_state(path, state)
        return True

    def load_checkpoint(self, path: Path) -> bool:
        """Use the checkpoint at `path` (if any) when the first force block arrives."""
        try:
            state = json.loads(path.read_text())
        except FileNotFoundError:
            return False
        except (OSError, ValueError) as exc:
            log.warning("ignored the decoder checkpoint %s: %s", path, exc)
            return False
        problem = _checkpoint_problem(state)
        if problem:
            log.warning("ignored the decoder checkpoint %s: %s", path, problem)
            return False
        self._checkpoint = state
        subs = state.get("subscribers")
        self._resume_subscribers = subs if isinstance(subs, int) and 0 <= subs < 1000 else 1
        return True

    def _first_block(self, block: ForceBlock) -> None:
        """Decide how the first force block this process sees continues (see docstring)."""
        h = block.header
        ck, self._checkpoint = self._checkpoint, None
        if h.first_sample == 0:
            if ck is not None:
                log.info("a new acquisition: the checkpoint of sample %d is not used",
                         ck["last_sample"])
            return  # the acquisition starts here, at rest (eq. 37)
        same = (ck is not None and ck["source"] == h.source and ck["rate_hz"] == h.rate_hz
                and ck["last_sample"] <= h.first_sample)
        if ck is None or not same:
            log.warning("decoding starts at sample %d of an acquisition without a checkpoint "
                        "of it: attitude unknown, samples flagged FLAG_RESET", h.first_sample)
            self._distrust()
            return
        self.stats.process_restarts = int(ck["process_restarts"]) + 1
        offset = ck.get("imu_offset_s")
        if isinstance(offset, float) and math.isfinite(offset) and abs(offset) < 1.0:
            self.offset_applied_s = offset  # the fused filter's IMU times stay continuous
        self.stats.reset_flagged = int(ck["reset_flagged"])
        self.tare = None if ck["tare"] is None else np.asarray(ck["tare"], dtype=float)
        mask = np.asarray(ck["mask"], dtype=bool)
        if mask.shape == (12,) and mask.sum() >= 6:
            self.mask = mask
            self.channel_ok = [bool(x) for x in mask]
        span = h.first_sample - int(ck["last_sample"])
        dt = span / h.rate_hz
        expected = int(ck["last_mono_ns"]) + dt * 1e9
        if abs(h.mono_ns - expected) > RESUME_TOLERANCE_NS + 1e-3 * dt * 1e9:
            log.warning("the checkpoint's sample %d does not fit this block's time (%.3f s "
                        "off): attitude unknown, samples flagged FLAG_RESET",
                        ck["last_sample"], (h.mono_ns - expected) / 1e9)
            self._distrust()
            return
        self.rate = h.rate_hz
        self._alpha_max = (float(ck["alpha_max"]), 0.0)
        state = ck["attitude_state"] if ck["attitude"] == self.attitude else None
        if span == 0:  # the input starts at the checkpoint's sample (caught up): seamless
            w = np.asarray(ck["body_rate"], dtype=float) - self._rate_correction
            self._carry = _Resume(np.asarray(ck["quat"], dtype=float), w,
                                  state if isinstance(state, dict) else None)
            log.info("resumed from the checkpoint of sample %d, no sample lost (restart %d)",
                     ck["last_sample"], self.stats.process_restarts)
            if not bool(ck["trusted"]):
                self._distrust()
            drift = ck.get("bridge_error")
            if isinstance(drift, list) and len(drift) == 2:
                self._drift = (float(drift[0]), float(drift[1]), int(ck["last_sample"]))
            return
        lost = span - 1
        self.stats.gaps += 1
        self.stats.lost_samples += lost
        q, w = self._advance(np.asarray(ck["quat"], dtype=float),
                             np.asarray(ck["body_rate"], dtype=float), dt)
        self._carry = _Resume(q, w, state if isinstance(state, dict) else None, dt)
        self._after_gap = True
        log.warning("resumed from the checkpoint of sample %d: %d samples lost, bridged over "
                    "%.3g s (restart %d)", ck["last_sample"], lost, dt,
                    self.stats.process_restarts)
        if not bool(ck["trusted"]):
            self._distrust()
            return
        drift = ck.get("bridge_error")
        if isinstance(drift, list) and len(drift) == 2:  # a bridge still running at the kill
            self._drift = (float(drift[0]), float(drift[1]), int(ck["last_sample"]))
        self._judge_bridge(dt, h.first_sample, "decoder restarted")

    # -- health --------------------------------------------------------------------------
    def status(self, extra: dict[str, int] | None = None) -> list[Message]:
        """The periodic status message, after the channel-health verdict of the period."""
        out: list[Message] = self._take_events()
        # health.channel_ok's verdict over the period's samples: a channel implicated in
        # 1 % of them or more is bad (the same division, so the same verdict).
        n, hits = self._period_samples, self._period_hits
        self._period_hits = np.zeros(health.N_CHANNELS, dtype=np.int64)
        self._period_samples = 0
        frac = hits / n if n else np.zeros(health.N_CHANNELS)
        ok = (frac < CHANNEL_BAD_FRACTION) | ~self.mask
        bad_now = ~ok
        confirmed = bad_now & self._suspect
        self._suspect = bad_now
        self.channel_ok = [bool(x) for x in ok & self.mask]
        if self.auto_mask and confirmed.any() and self.stream is not None:
            new_mask = self.mask & ~confirmed
            chans = ", ".join(str(i + 1) for i in np.flatnonzero(confirmed))
            try:
                self.stream.set_mask(new_mask)
            except ValueError as exc:
                out.append(self._status("error", f"channel(s) {chans} failing; cannot mask: {exc}"))
            else:
                self.mask = new_mask
                self.channel_ok = [bool(x) for x in self.mask]
                out.append(self._status(
                    "warning", f"channel(s) {chans} failing: masked, decoding from "
                    f"{int(self.mask.sum())} channels"))
        self._after_gap = False
        self._alpha_max = (self._alpha_max[1], 0.0)
        counters = self.stats.as_counters()
        counters.update(self.imu_counters())
        counters.update(extra or {})
        level = "info" if self.mask.all() else "warning"
        out.append(self._status(level, "running", counters))
        return out

    def _update_offset(self) -> None:
        """Estimate the IMU clock offset (once per second of data: ~10 ms of work) and
        apply it when confident."""
        if self.offset is None:
            return
        e = self.offset.estimate()
        if not math.isfinite(e.offset_s):
            self._offset_estimate = (0, 0)
            return
        self._offset_estimate = (round(e.offset_s * 1e6), round(100 * e.confidence))
        d = self.cfg.decoder
        if (d.imu_offset_auto and e.confidence >= OFFSET_MIN_CONFIDENCE
                and e.samples >= OFFSET_MIN_SECONDS * d.imu_rate_hz):
            if abs(e.offset_s - self.offset_applied_s) > 50e-6:
                log.info("IMU clock offset %.3f ms (confidence %.0f %%): applied",
                         e.offset_s * 1e3, 100 * e.confidence)
            self.offset_applied_s = e.offset_s

    def imu_counters(self) -> dict[str, int]:
        """IMU mode, wait latency, clock offset and the attitude filter's counters."""
        c = {"imu.mode": int(self.imu_active), "imu.held_blocks": len(self._held),
             "imu.wait_max_us": round(self._wait_max * 1e6),
             "imu.wait_mean_us": round(self._wait_sum / self._wait_n * 1e6) if self._wait_n
             else 0,
             "attitude.trusted": int(not (self.untrusted or self.resetting))}
        if self._drift is not None and self._last_sample >= 0:
            c["attitude.bridge_error_urad"] = round(self._bridge_error_now()[0] * 1e6)
        if self._offset_estimate is not None:
            c["imu.offset_us"], c["imu.offset_confidence_pct"] = self._offset_estimate
        c["imu.offset_applied_us"] = round(self.offset_applied_s * 1e6)
        if self.stream is not None:
            c.update({f"attitude.{k}": int(v) for k, v in self.stream.attitude_counters().items()})
        return c

    def _status(self, level: str, text: str, counters: dict[str, int] | None = None) -> Status:
        utc, mono = now_ns()
        return Status(
            header=Header(seq=0, first_sample=-1, rate_hz=0.0, utc_ns=utc, mono_ns=mono,
                          source="decode"),
            level=level, component="decoder", text=text, counters=counters or {},
            channel_ok=list(self.channel_ok),
        )

    # -- the process ---------------------------------------------------------------------
    def run(self, stop: threading.Event, duration_s: float | None = None) -> int:
        cfg = self.cfg
        ckpt = state_directory(cfg) / CHECKPOINT_FILE
        resuming = self.load_checkpoint(ckpt)
        if cfg.acquire.imu:
            self.expect_imu()
        if resuming:
            log.info("found the decoder checkpoint %s", ckpt)
        sub = bus.Subscriber([cfg.acquire.endpoint], topics=[TOPIC_FORCES, TOPIC_IMU, TOPIC_GAP],
                             curve_dir=cfg.bus.curve_dir or None)
        pub = bus.Publisher(cfg.decoder.endpoint, curve_dir=cfg.bus.curve_dir or None,
                            allow_insecure=cfg.bus.allow_insecure,
                            backlog_s=cfg.bus.backlog_s, backlog_mb=cfg.bus.backlog_mb,
                            lossless=cfg.bus.lossless)
        period = cfg.service.status_period_s
        wd = sdnotify.watchdog_period_s()
        if wd is not None:
            period = min(period, wd)
        log.info("decoding %s with %s (attitude %s), publishing on %s", cfg.acquire.endpoint,
                 self.method, self.attitude, cfg.decoder.endpoint)
        took = self.warm_up()
        if took > 1.0:
            log.info("compiled the decoder's kernels in %.1f s (cached for the next start)", took)
        # What start-up made stays (kernels, modules): out of the collector's way (see
        # freeze_startup_objects); its pauses and the checkpoint writes are on the status.
        frozen = freeze_startup_objects()
        log.debug("%d start-up objects frozen for the garbage collector", frozen)
        pauses = GcPauses()
        pauses.install()
        writer = CheckpointWriter(ckpt)
        sdnotify.notify("READY=1")
        if resuming:
            # A restart: the recorder and others reconnect to the new socket within ~0.1-1 s
            # (ZeroMQ's reconnect interval); what is published before that is lost to them.
            # The raw input queues meanwhile (subscriber high-water mark).
            # Wait for as many as the previous process had (at least one).
            want = max(1, self._resume_subscribers)
            if not pub.wait_for_subscribers(want, timeout=RESUBSCRIBE_WAIT_S,
                                            topic=TOPIC_DECODED):
                log.warning("%d of %d subscribers to the decoded topic after %g s: decoding "
                            "anyway", pub.subscriptions(TOPIC_DECODED), want,
                            RESUBSCRIBE_WAIT_S)

        def publish(msgs: list[Message]) -> None:
            for m in msgs:
                pub.publish(m)

        def take(item: bus.Received) -> None:
            if item.message is None:
                log.warning("dropped a %s message: %s", item.topic, item.error)
                return
            try:
                publish(self.handle(item.message))
            except ValueError as exc:  # a malformed block must not stop the service
                self.stats.bad_blocks += 1
                log.error("dropped a %s message: %s", item.topic, exc)

        def save() -> None:
            self.subscribers = pub.subscriptions(TOPIC_DECODED)
            state = self.checkpoint()
            if state is not None:
                writer.submit(state)  # written by the writer's thread (fsync)

        def counters() -> dict[str, int]:
            return {**self._bus_counters(sub), **writer.counters(), **pauses.counters()}

        pending: list[bus.Received] = []
        if resuming and cfg.recorder.enabled and cfg.decoder.catch_up_s > 0:
            sdnotify.notify("WATCHDOG=1")
            pending = self.catch_up(sub, Path(cfg.recorder.directory), publish)
        for queued in pending:
            take(queued)
        started = time.monotonic()
        next_status = started + period
        try:
            while not stop.is_set():
                if duration_s is not None and time.monotonic() - started >= duration_s:
                    break
                # Blocks held for the IMU are released by time: look again soon.
                item = sub.recv(timeout=0.01 if self._held else 0.1)
                if item is not None:
                    take(item)
                publish(self.poll())
                now = time.monotonic()
                if now >= next_status:
                    next_status = now + period
                    publish(self.status(counters()))
                    save()
                    sdnotify.notify("WATCHDOG=1")
                    sdnotify.notify(f"STATUS={self.stats.samples_out} samples decoded")
        finally:
            sdnotify.notify("STOPPING=1")
            # Upstream stops first: take what is still queued, then finish the stream.
            while (item := sub.recv(timeout=0.3)) is not None:
                take(item)
            publish(self.finish())
            publish(self.status(counters()))
            save()
            writer.close()  # the final state is on disk before the process ends
            pauses.remove()
            time.sleep(0.2)  # let the last messages leave before the socket closes
            # Lossless: up to a full queue still waits for the recorder.
            pub.close(linger_ms=10_000 if pub.lossless else 1000)
            sub.close()
        log.info("decoder ended: %s", self.stats.as_counters())
        return 0

    def catch_up(self, sub: bus.Subscriber, directory: Path,
                 publish: Callable[[list[Message]], None]) -> list[bus.Received]:
        """After a restart: decode the samples between the checkpoint and the first live
        block from the recorder's file, so nothing is lost or bridged.

        The live messages received meanwhile are returned, to be handled next. The
        recorder flushes every second, so the samples up to the first live block are on
        disk within about that; after decoder.catch_up_s without them, the gap is bridged.
        Decoded samples the recording already has are not published again.
        """
        ck = self._checkpoint
        pending: list[bus.Received] = []
        if ck is None:
            return pending
        wait_s = self.cfg.decoder.catch_up_s
        deadline = time.monotonic() + wait_s
        first_live = None
        while first_live is None and time.monotonic() < deadline:
            item = sub.recv(timeout=0.1)
            if item is not None:
                pending.append(item)
                if isinstance(item.message, ForceBlock):
                    first_live = item.message.header.first_sample
        start = int(ck["last_sample"])
        if first_live is None or first_live <= start + 1:
            return pending  # no live data, a new acquisition, or nothing missing
        since = int(ck.get("written_utc_ns", 0)) - CATCHUP_MARGIN_NS
        while True:
            forces, imus, last_decoded = recorded_since(directory, since)
            blocks = covering(forces, start, first_live)
            if blocks is not None and blocks[0].header.source == ck["source"]:
                break
            if time.monotonic() >= deadline:
                log.warning("catch-up: samples %d..%d not in the recording after %g s: "
                            "bridging the gap", start, first_live - 1, wait_s)
                return pending
            until = time.monotonic() + 0.25
            while (left := until - time.monotonic()) > 0:
                item = sub.recv(timeout=left)
                if item is not None:
                    pending.append(item)
        self._rate_correction = self._restart_correction(forces, start)
        end_ns = self._block_end_ns(blocks[-1])
        out: list[Message] = []
        fed = -1
        for ib in sorted(imus, key=lambda b: b.header.mono_ns):
            t = _ImuBuffer.sample_times(ib)
            if len(t) and t[0] <= end_ns:
                out += self.handle(ib)
                fed = max(fed, int(t.max()))
        self._imu_dedupe_until = fed  # the live copies of these are dropped
        self.suppress_until = max(last_decoded, start)
        for b in blocks:
            out += self.handle(b)
        publish(out)
        self.stats.recovered_samples += first_live - start - 1
        log.info("caught up from the recording: samples %d..%d decoded (%d new to the "
                 "decoded topic)", start + 1, first_live - 1,
                 max(0, first_live - 1 - self.suppress_until))
        return pending

    def _restart_correction(self, forces: list[ForceBlock], start: int) -> F64:
        """Body-rate correction that makes a restart at sample `start` seamless ("integrate").

        magnus4 takes the Hermite slope of alpha at a stream's first sample from a one-sided
        difference, (-3 a0 + 4 a1 - a2) / 2h, instead of the central (a1 - a-1) / 2h it
        uses inside a stream: the first interval's rate increment (h^2 / 12 per unit slope)
        is off by h / 24 (a-1 - 3 a0 + 3 a1 - a2), and that rate error would turn the
        orientation away for good (4e-7 rad/s on the paper's motion: da 2e-6 % -> 3e-4 %
        in 10 s). With alpha at start - 1 .. start + 2 from the recording, the body rate
        handed to set_state is lowered by that amount (divided by the leak factor).
        """
        zero = np.zeros(3)
        if self.attitude != "integrate" or self.method != "magnus4" or start < 1:
            return zero
        blocks = covering(forces, start - 1, start + 3)
        if blocks is None:
            return zero
        probe = StreamDecoder(self.model, blocks[0].header.rate_hz, mask=self.mask,
                              tare=self.tare, attitude="integrate")
        parts = [probe.push(b.newtons()) for b in blocks] + [probe.flush()]
        alpha = DecodeResult.concatenate(parts).eps_body  # alpha_b, algebraic in the forces
        if alpha.shape != (4, 3) or not np.isfinite(alpha).all():
            return zero
        h = 1.0 / blocks[0].header.rate_hz
        lam = math.exp(-2.0 * math.pi * self.leak_hz * h) if self.leak_hz else 1.0
        delta = h / 24.0 * (alpha[0] - 3.0 * alpha[1] + 3.0 * alpha[2] - alpha[3])
        return np.asarray(delta / lam, dtype=float)

    @staticmethod
    def _bus_counters(sub: bus.Subscriber) -> dict[str, int]:
        c = {f"bus.{k}": v for k, v in sub.counters.items()}
        c["bus.missed_messages"] = sub.missed
        return c


_CHECKPOINT_KEYS: dict[str, tuple[type, ...]] = {
    "version": (int,), "source": (str,), "rate_hz": (float, int), "method": (str,),
    "attitude": (str,), "last_sample": (int,), "last_mono_ns": (int,), "quat": (list,),
    "body_rate": (list,), "alpha_max": (float, int), "tare": (list, type(None)),
    "mask": (list,), "attitude_state": (dict, type(None)), "trusted": (bool,),
    "process_restarts": (int,), "reset_flagged": (int,),
}


def _checkpoint_problem(state: Any) -> str:
    """Why a parsed checkpoint cannot be used ('' when it can)."""
    if not isinstance(state, dict):
        return "not a JSON object"
    if state.get("version") != CHECKPOINT_VERSION:
        return f"version {state.get('version')!r}, expected {CHECKPOINT_VERSION}"
    for key, types in _CHECKPOINT_KEYS.items():
        if key not in state:
            return f"no {key!r}"
        if not isinstance(state[key], types):
            return f"{key!r} is {state[key]!r}"
    if len(state["quat"]) != 4 or len(state["body_rate"]) != 3 or len(state["mask"]) != 12:
        return "quat, body_rate or mask has the wrong length"
    vals = [*state["quat"], *state["body_rate"], *(state["tare"] or [])]
    if not all(isinstance(v, float | int) and math.isfinite(v) for v in vals):
        return "non-finite state"
    return ""


def _tail(res: DecodeResult, k: int) -> DecodeResult:
    """The samples of `res` after its first k."""
    return DecodeResult(
        res.acc[k:], res.eps[k:], res.quat[k:], res.body_rate[k:], res.residuals[k:],
        res.flags[k:], res.start + k, res.method, res.specific_force[k:], res.eps_body[k:],
        res.attitude_sigma[k:], res.attitude)


def _force_tail(block: ForceBlock, k: int) -> ForceBlock:
    """The samples of a force block from its k-th on (header moved accordingly)."""
    h = block.header
    dt_ns = round(k * 1e9 / h.rate_hz)
    header = Header(seq=h.seq, first_sample=h.first_sample + k, rate_hz=h.rate_hz,
                    utc_ns=h.utc_ns + dt_ns, mono_ns=h.mono_ns + dt_ns, source=h.source,
                    schema_version=h.schema_version)
    return ForceBlock(header=header, volts=block.volts[k:], scale_n_per_v=block.scale_n_per_v,
                      offset_v=block.offset_v, saturated=block.saturated[k:])


def recorded_since(directory: Path, since_utc_ns: int) -> tuple[list[ForceBlock], list[ImuBlock],
                                                                int]:
    """Force and IMU blocks the recorder has written since `since_utc_ns` (log time), from
    the recordings in `directory` modified since then (the newest may still be open), and
    the last decoded sample index recorded (-1: none)."""
    from recording import reader

    forces: list[ForceBlock] = []
    imus: list[ImuBlock] = []
    last_decoded = -1
    since_s = since_utc_ns / 1e9 - 60.0
    try:
        files = sorted(p for p in directory.glob("sixaxis-*.mcap") if p.stat().st_mtime >= since_s)
    except OSError:
        return forces, imus, last_decoded
    for path in files:
        try:
            for raw in reader.iter_recent(path, since_utc_ns,
                                          [TOPIC_FORCES, TOPIC_IMU, TOPIC_DECODED]):
                msg = codec.decode(raw.topic, raw.payload)
                if isinstance(msg, ForceBlock):
                    forces.append(msg)
                elif isinstance(msg, ImuBlock):
                    imus.append(msg)
                elif isinstance(msg, DecodedBlock):
                    last_decoded = max(last_decoded, msg.header.first_sample + len(msg.acc) - 1)
        except (OSError, ValueError) as exc:  # unreadable: that file does not help
            log.warning("catch-up: cannot read %s: %s", path, exc)
    return forces, imus, last_decoded


def covering(blocks: list[ForceBlock], start: int, end: int) -> list[ForceBlock] | None:
    """Blocks (trimmed) that hold every sample start .. end - 1 in order, or None."""
    out: list[ForceBlock] = []
    at = start
    for b in sorted(blocks, key=lambda b: b.header.first_sample):
        f, n = b.header.first_sample, len(b.volts)
        if f + n <= at:
            continue
        if f > at:
            return None
        piece = _force_tail(b, at - f)
        keep = min(len(piece.volts), end - at)
        if keep < len(piece.volts):
            piece = ForceBlock(header=piece.header, volts=piece.volts[:keep],
                               scale_n_per_v=piece.scale_n_per_v, offset_v=piece.offset_v,
                               saturated=piece.saturated[:keep])
        out.append(piece)
        at += keep
        if at >= end:
            return out
    return None
