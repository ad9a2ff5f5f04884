"""The live line: per-period statistics of the bus and one terminal line that shows them.

Shared by `sixaxis run` (its line once a second) and `sixaxis tap --stats`. `PeriodStats`
takes the messages of the daemon's three publishers (acquire, decode, the recorder's
status) and `snapshot()` turns the latest period into a `LineFields`; `format_line`
writes it in a given width, leaving fields out by priority rather than wrapping
(docs/live-line.md).

The motion statistics cover the newest `period_s * rate_hz` decoded samples (by sample
index, so exactly one period of the sample clock, whatever the block sizes and however
late they arrive): on the paper's 5 Hz motion one second is five whole cycles, and its RMS
is the same from line to line, where one instant falls on the same phase every time.
"""

from __future__ import annotations

import math
import os
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, TextIO

import numpy as np
import numpy.typing as npt

from decoder import health
from sixaxis.decode import FLAG_AFTER_GAP, FLAG_RESET
from wire.messages import DecodedBlock, ForceBlock, Gap, ImuBlock, Message, Status

if TYPE_CHECKING:
    from config.daemon import DaemonConfig

F64 = npt.NDArray[np.float64]

# Flag bits the decode service adds to decoder.health's (docs/messages.md section 3.5).
_SERVICE_FLAGS = {FLAG_AFTER_GAP: "after-gap", FLAG_RESET: "reset"}
# A channel implicated in this fraction of a period's samples is not ok (the decode
# service's verdict, decoder.health.channel_ok).
CHANNEL_MIN_FRACTION = 0.01
_RECORDING_TO = "recording to "  # the recorder's periodic status text (recording/service.py)


def euler_deg(quat: F64, vertical: int = 0) -> tuple[float, float, float]:
    """(roll, pitch, yaw) in degrees of an orientation `[x, y, z, w]` (ground <- body).

    Tait-Bryan angles with yaw about the ground frame's vertical axis: the aerospace
    Z-Y-X sequence with the axes cycled so that Z becomes the vertical `vertical`
    (0 = x0, the paper's ground frame, DESIGN.md: gravity (9.80665, 0, 0)). With
    x0 vertical, R = Rx(yaw) Rz(pitch) Ry(roll): yaw about x0, then pitch about the new
    z, then roll about the new y. With `vertical=2` these are the usual ZYX angles.
    Pitch is in [-90, 90], roll and yaw in (-180, 180].
    """
    q = np.asarray(quat, dtype=np.float64)
    w = float(q[3])
    # Cyclic relabelling (keeps the handedness): ZYX's X, Y, Z are these ground axes.
    x, y, z = (float(q[(vertical + k) % 3]) for k in (1, 2, 0))
    n = math.sqrt(w * w + x * x + y * y + z * z)
    if not math.isfinite(n) or n == 0.0:
        return (math.nan, math.nan, math.nan)
    w, x, y, z = w / n, x / n, y / n, z / n
    roll = math.atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    pitch = math.asin(max(-1.0, min(1.0, 2.0 * (w * y - z * x))))
    yaw = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return (math.degrees(roll), math.degrees(pitch), math.degrees(yaw))


def vertical_axis(gravity: tuple[float, float, float] | list[float] | F64) -> int:
    """The ground axis gravity points along (its largest component)."""
    return int(np.argmax(np.abs(np.asarray(gravity, dtype=np.float64))))


def config_vertical(cfg: DaemonConfig) -> int:
    """The vertical axis of a daemon configuration's gravity (sensor.gravity or the
    preset's)."""
    from config.presets import load_model

    if cfg.sensor.gravity is not None:
        return vertical_axis(cfg.sensor.gravity)
    return vertical_axis(load_model(cfg.sensor.preset).g)


def config_endpoints(cfg: DaemonConfig) -> list[str]:
    """The daemon's publishers: acquire, decode and the recorder's status (if any)."""
    return [e for e in (cfg.acquire.endpoint, cfg.decoder.endpoint,
                        cfg.recorder.status_endpoint) if e]


@dataclass
class Motion:
    """RMS and peak of |a| and |e| over one period's decoded samples (NaN rows left out)."""

    samples: int
    a_rms: float  # m/s^2, sqrt(mean |a|^2)
    a_peak: float  # m/s^2, max |a|
    e_rms: float  # rad/s^2
    e_peak: float  # rad/s^2


def motion_stats(acc: F64, eps: F64) -> Motion:
    """The `Motion` of (N, 3) ground-frame `acc` and `eps`."""
    a2 = np.einsum("ij,ij->i", acc, acc)
    e2 = np.einsum("ij,ij->i", eps, eps)
    ok = np.isfinite(a2) & np.isfinite(e2)
    if not ok.any():
        return Motion(0, math.nan, math.nan, math.nan, math.nan)
    a2, e2 = a2[ok], e2[ok]
    return Motion(int(ok.sum()), math.sqrt(float(a2.mean())), math.sqrt(float(a2.max())),
                  math.sqrt(float(e2.mean())), math.sqrt(float(e2.max())))


def flag_names(flags: npt.NDArray[np.uint32]) -> list[str]:
    """Names of the flag bits seen in a period (decoder.health's and the service's),
    except `end` (a stream's last sample, not a problem)."""
    seen = int(np.bitwise_or.reduce(flags)) if flags.size else 0
    names = [n for n in health.describe(seen) if n != "end"]
    return names + [name for bit, name in _SERVICE_FLAGS.items() if seen & bit]


@dataclass
class LineFields:
    """One period's figures: what the line shows (None: not known yet)."""

    elapsed_s: float
    motion: Motion | None = None
    attitude_deg: tuple[float, float, float] | None = None  # roll, pitch, yaw at the end
    sigma_deg: tuple[float, float] | None = None  # 1-sigma tilt, yaw at the end
    channels_ok: int | None = None
    channels: int = health.N_CHANNELS
    flags: list[str] = field(default_factory=list)
    imu_rate_hz: float | None = None  # IMU samples per second of their own sample times
    imu_mode: int | None = None  # decoder: 1 IMU in use, 0 no-IMU mode
    imu_offset_ms: float | None = None  # decoder: IMU clock offset applied
    rec_file: str | None = None  # the recorder's current file (name), or its status text
    rec_error: bool = False
    disk_free_gb: float | None = None
    lag_acq_ms: float | None = None  # sample -> raw/forces published (worst of the period)
    lag_dec_ms: float | None = None  # sample -> decoded published
    lag_rec_ms: float | None = None  # sample -> received by the recorder
    raw: int = 0
    decoded: int = 0
    imu: int = 0
    gaps: int = 0


class PeriodStats:
    """Takes every message of the bus; `snapshot()` gives the figures of the last period."""

    def __init__(self, period_s: float = 1.0, vertical: int = 0) -> None:
        self.period_s = period_s
        self.vertical = vertical
        self.blocks: deque[DecodedBlock] = deque()  # the newest period of decoded samples
        self.raw = 0
        self.decoded = 0
        self.imu = 0
        self.gaps = 0
        # IMU rate on the IMU's own sample times (delivery comes in bursts): the samples
        # after `_imu_ref_ns` (the newest sample time at the last snapshot) up to the newest.
        self._imu_ref_ns: int | None = None
        self._imu_newest_ns: int | None = None
        self._imu_count = 0
        self._lag_acq: int | None = None  # ns, worst since the last snapshot
        self._lag_dec: int | None = None
        self.channel_mask: list[bool] = []  # the decoder's channel_ok (mask and verdict)
        self.decoder_counters: dict[str, int] = {}
        self.recorder: Status | None = None
        self.problems: list[str] = []  # non-info status lines since the last snapshot

    def take(self, msg: Message) -> None:
        if isinstance(msg, ForceBlock):
            n = int(msg.volts.shape[0])
            self.raw += n
            self._lag_acq = _worst(self._lag_acq, msg, n)
        elif isinstance(msg, DecodedBlock):
            n = int(msg.acc.shape[0])
            self.decoded += n
            self._lag_dec = _worst(self._lag_dec, msg, n)
            if n:
                self._keep(msg)
        elif isinstance(msg, ImuBlock):
            self.imu += int(msg.acc.shape[0])
            self._imu_times(msg)
        elif isinstance(msg, Gap):
            self.gaps += 1
        elif isinstance(msg, Status):
            if msg.component == "decoder":
                if msg.channel_ok:
                    self.channel_mask = list(msg.channel_ok)
                if msg.counters:
                    self.decoder_counters = dict(msg.counters)
            elif msg.component == "recorder" and msg.counters:
                self.recorder = msg  # the periodic status (events carry counters too)
            if msg.level != "info":
                self.problems.append(f"{msg.component}: {msg.text}")

    def _imu_times(self, msg: ImuBlock) -> None:
        """Count the block's samples by their CLOCK_MONOTONIC times (`sample_mono_ns`, else
        the header's time and rate, as the decode service does)."""
        n = int(msg.acc.shape[0])
        h = msg.header
        if n == 0:
            return
        if msg.sample_mono_ns is not None and int(msg.sample_mono_ns[0]) >= 0:
            first, last = int(msg.sample_mono_ns[0]), int(msg.sample_mono_ns[-1])
        elif h.rate_hz > 0:
            first, last = h.mono_ns, h.sample_mono_ns(n - 1)
        else:
            return
        if self._imu_ref_ns is None:
            self._imu_ref_ns, n = first, n - 1  # the first sample starts the span
        self._imu_count += n
        self._imu_newest_ns = last if self._imu_newest_ns is None else max(
            self._imu_newest_ns, last)

    def _imu_rate_hz(self) -> float:
        """Samples per second of sample time since the last call."""
        ref, newest = self._imu_ref_ns, self._imu_newest_ns
        rate = 0.0
        if ref is not None and newest is not None and newest > ref:
            rate = self._imu_count / ((newest - ref) / 1e9)
            self._imu_ref_ns, self._imu_count = newest, 0
        return rate

    def _keep(self, msg: DecodedBlock) -> None:
        """Keep the blocks that hold the newest period of samples (by sample index)."""
        rate = msg.header.rate_hz
        span = round(self.period_s * rate)
        if self.blocks and (rate != self.blocks[-1].header.rate_hz
                            or _end(msg) < self._newest() - span):
            self.blocks.clear()  # a new acquisition (its indices start again) or rate
        self.blocks.append(msg)
        if rate <= 0:
            return
        start = self._newest() - span + 1
        while len(self.blocks) > 1 and _end(self.blocks[0]) < start:
            self.blocks.popleft()

    def _newest(self) -> int:
        return max(_end(b) for b in self.blocks)

    def window(self) -> tuple[F64, F64, npt.NDArray[np.uint32], DecodedBlock | None, int]:
        """(acc, eps, flags) of the newest period's samples, the block holding the newest
        sample and its row."""
        if not self.blocks:
            empty = np.zeros((0, 3))
            return empty, empty, np.zeros(0, np.uint32), None, -1
        newest = self._newest()
        rate = self.blocks[-1].header.rate_hz
        start = newest - round(self.period_s * rate) + 1 if rate > 0 else -(2**62)
        acc, eps, flags = [], [], []
        last: DecodedBlock | None = None
        row = -1
        for b in self.blocks:
            first = b.header.first_sample
            keep = slice(max(0, start - first), max(0, newest - first + 1))
            acc.append(b.acc[keep])
            eps.append(b.eps[keep])
            flags.append(b.flags[keep])
            if _end(b) == newest:
                last, row = b, b.acc.shape[0] - 1
        return (np.concatenate(acc), np.concatenate(eps),
                np.concatenate(flags).astype(np.uint32), last, row)

    def snapshot(self, elapsed_s: float, missed: int = 0) -> LineFields:
        """The figures now (the lags and the IMU rate: since the previous snapshot);
        `missed` is the subscriber's count of messages lost on the bus."""
        f = LineFields(elapsed_s=elapsed_s, raw=self.raw, decoded=self.decoded, imu=self.imu,
                       gaps=self.gaps + missed)
        acc, eps, flags, last, row = self.window()
        if last is not None:
            f.motion = motion_stats(acc, eps)
            f.attitude_deg = euler_deg(last.quat[row], self.vertical)
            if last.attitude_sigma is not None and np.isfinite(last.attitude_sigma[row]).all():
                tilt, yaw = np.degrees(last.attitude_sigma[row])
                f.sigma_deg = (float(tilt), float(yaw))
            ok = _channels_ok(flags)
            if len(self.channel_mask) == ok.size:
                ok &= np.array(self.channel_mask, dtype=bool)
            f.channels_ok, f.channels = int(ok.sum()), int(ok.size)
            f.flags = flag_names(flags)
        elif self.channel_mask:
            f.channels_ok, f.channels = sum(self.channel_mask), len(self.channel_mask)
        if self.imu or self.decoder_counters:
            f.imu_rate_hz = self._imu_rate_hz()
        c = self.decoder_counters
        if "imu.mode" in c:
            f.imu_mode = c["imu.mode"]
        if "imu.offset_applied_us" in c:
            f.imu_offset_ms = c["imu.offset_applied_us"] / 1e3
        if self.recorder is not None:
            r = self.recorder
            text = r.text
            f.rec_file = (Path(text[len(_RECORDING_TO):]).name if text.startswith(_RECORDING_TO)
                          else text)
            f.rec_error = r.level == "error"
            if "disk_free_mb" in r.counters:
                f.disk_free_gb = r.counters["disk_free_mb"] / 1024
            if "lag_max_us" in r.counters:
                f.lag_rec_ms = r.counters["lag_max_us"] / 1e3
        f.lag_acq_ms = None if self._lag_acq is None else self._lag_acq / 1e6
        f.lag_dec_ms = None if self._lag_dec is None else self._lag_dec / 1e6
        self._lag_acq = self._lag_dec = None
        return f


def _channels_ok(flags: npt.NDArray[np.uint32]) -> npt.NDArray[np.bool_]:
    """`decoder.health.channel_ok` of a period's flags, looking only at the samples that
    implicate a channel (few, where a period may hold 200,000 samples)."""
    bits = np.uint32(((1 << health.N_CHANNELS) - 1) << health.FLAG_CHANNEL_SHIFT)
    counts = health.channels_flagged(flags[(flags & bits) != 0]).sum(axis=0)
    ok: npt.NDArray[np.bool_] = counts < CHANNEL_MIN_FRACTION * max(flags.size, 1)
    return ok


def _end(b: DecodedBlock) -> int:
    return b.header.first_sample + b.acc.shape[0] - 1


def _worst(prev: int | None, msg: ForceBlock | DecodedBlock, n: int) -> int | None:
    """The larger of `prev` and this block's lag at publication (sample -> published)."""
    h = msg.header
    if h.publish_mono_ns < 0 or n == 0 or h.rate_hz <= 0:
        return prev
    lag = h.publish_mono_ns - h.sample_mono_ns(n - 1)
    return lag if prev is None else max(prev, lag)


# -- the line ---------------------------------------------------------------------------

def _num(x: float) -> str:
    """A magnitude in about four significant digits, no exponent, in five columns (so the
    lines align; 0.001 to 99999)."""
    if not math.isfinite(x):
        return f"{'nan':>5}"
    mag = abs(x)
    decimals = 3 if mag == 0.0 else max(0, min(3, 3 - math.floor(math.log10(mag))))
    return f"{x:5.{decimals}f}"


def _ms(x: float | None) -> str:
    return "-" if x is None else f"{x:.0f}"


def fields_text(f: LineFields) -> list[tuple[int, str]]:
    """The line's fields in display order, each with its priority (0 = kept longest)."""
    out: list[tuple[int, str]] = [(0, f"{f.elapsed_s:6.1f} s")]
    if f.motion is not None and f.motion.samples:
        m = f.motion
        out.append((1, f"a rms {_num(m.a_rms)} pk {_num(m.a_peak)} m/s2"))
        out.append((2, f"e rms {_num(m.e_rms)} pk {_num(m.e_peak)} rad/s2"))
    if f.attitude_deg is not None:
        r, p, y = f.attitude_deg
        att = f"rpy {r:+6.1f} {p:+5.1f} {y:+6.1f} deg"
        if f.sigma_deg is not None:
            att += f" sd {f.sigma_deg[0]:.2f}/{f.sigma_deg[1]:.2f}"
        out.append((5, att))
    if f.channels_ok is not None:
        ch = f"ch ok {f.channels_ok}/{f.channels}"
        if f.flags:
            ch += " [" + " ".join(f.flags) + "]"
        out.append((3, ch))
    if f.imu_rate_hz is not None or f.imu_mode is not None:
        imu = f"imu {f.imu_rate_hz or 0.0:3.0f} Hz"
        if f.imu_mode == 0:
            imu += " NO-IMU mode"
        elif f.imu_offset_ms is not None:
            imu += f" offset {f.imu_offset_ms:+.2f} ms"
        out.append((6, imu))
    if f.lag_acq_ms is not None or f.lag_dec_ms is not None or f.lag_rec_ms is not None:
        out.append((7, f"lag ms acq {_ms(f.lag_acq_ms)} dec {_ms(f.lag_dec_ms)} "
                       f"rec {_ms(f.lag_rec_ms)}"))
    if f.rec_file is not None:
        rec = ("rec ERROR " if f.rec_error else "rec ") + f.rec_file
        if f.disk_free_gb is not None:
            rec += f" {f.disk_free_gb:.1f} GB free"
        out.append((8, rec))
    out.append((9, f"raw {f.raw:>8d} dec {f.decoded:>8d} imu {f.imu:>6d}"))
    out.append((4, f"gaps {f.gaps}"))
    return out


SEP = "  "


def fit(fields: list[tuple[int, str]], width: int | None) -> str:
    """Join the fields that fit in `width` columns (None: all of them), never more.

    Fields are taken by priority, and one that does not fit next to those already taken
    is left out (a shorter, lower one may still fit); the rest keep their display order.
    The first field taken is always kept, cut if the line is narrower.
    """
    if width is None:
        return SEP.join(text for _, text in fields)
    keep: set[int] = set()
    used = 0
    for i in sorted(range(len(fields)), key=lambda i: fields[i][0]):
        need = len(fields[i][1]) + (len(SEP) if keep else 0)
        if used + need <= width or not keep:
            keep.add(i)
            used += need
    line = SEP.join(text for i, (_, text) in enumerate(fields) if i in keep)
    return line[:width]


def format_line(f: LineFields, width: int | None) -> str:
    return fit(fields_text(f), width)


def terminal_width(out: TextIO) -> int | None:
    """Columns of the terminal `out` writes to: COLUMNS when set, else the terminal's
    width; None (no limit) when `out` is no terminal (a pipe or a log keeps every field)."""
    env = os.environ.get("COLUMNS", "")
    if env.isdigit() and int(env) > 0:
        return int(env)
    try:
        if out.isatty():
            return os.get_terminal_size(out.fileno()).columns
    except (OSError, ValueError, AttributeError):  # closed, or not a real file
        pass
    return None
