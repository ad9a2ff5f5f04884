"""Calibrate a sensor from a run with the reference IMU: least squares through the FDE.

What is observable. The IMU reads, in its own axes, the specific force `f` and the body
rate `w` of the pedestal it is fixed to; rotated by the mounting `M` (IMU -> pedestal,
decoder.imu_mount's convention) they give the pedestal-frame wrench of the FDE
(decoder/fde.py) without any orientation: `[m M f, (2/3) m n M dw/dt]`, hence the 12
branch forces `F = forward @ wrench`. The recorded volts of channel i are
`v_i = F_i / s_i + o_i + noise` (s: sensitivity N/V, o: offset V). So, sample by sample,

    v_i(k) = g_i F_i(k; M) + o_i,      g_i = 1 / s_i,

linear in (g_i, o_i) for a given M: the fit is a variable projection, a nonlinear least
squares over the mount's small rotation (3) and the IMU's time offset (1), with the 24
per-channel values solved in closed form at every step.

Alignment. IMU times are mapped onto the force sample clock through CLOCK_MONOTONIC; their
remaining offset is found by cross-correlating the volts with the FDE forces of the IMU's
motion (`estimate_time_offset`), then refined inside the fit, jointly with the mount. The
volts are taken at the IMU's sample times and passed
through the IMU's own low-pass (a Butterworth of its bandwidth, run at its rate), so both
sides of the fit are filtered alike; the gyro is differentiated by a 4th-order central
difference (1.5e-4 relative error at 5 Hz and 200 Hz).

Limits. The IMU's accelerometer bias `b` is a constant wrench `m M b`, which a set of
offsets reproduces exactly: the fitted offsets carry it, so the calibrated sensor's zero
of specific force is the IMU's (Table 3: < 0.007 g per axis). Everything else (gains,
mount, the rest of the offsets) is limited by noise; the fit reports 1-sigma values from
its residuals, corrected for their correlation (the filtering). A lever arm between the
IMU and the pedestal centre is not modelled.

Held-out check: the fit uses the first `1 - holdout` of the run; the rest gives the errors
before (the recording's own calibration and mount) and after: eq. 39 of the body-frame
specific force and angular acceleration decoded from the forces against the IMU's, and
the RMS force residual against the FDE of the IMU's motion.

    result = calibrate("run.mcap")
    result.calibration.to_toml()     # the file acquisition and decoding load
"""

from __future__ import annotations

import itertools
import math
import time
import tomllib
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from config.calibration import (
    N_CHANNELS,
    Calibration,
    CalibrationError,
    ChannelCalibration,
    from_dict,
)
from decoder import quaternion as quat_ops
from decoder.metrics import error_percent
from decoder.model import SensorModel
from lab.inputs import LabInputError, Run, open_run
from recording import reader
from wire.messages import TOPIC_FORCES, TOPIC_IMU

F64 = npt.NDArray[np.float64]
IDENTITY = np.array([0.0, 0.0, 0.0, 1.0])
SETTLE_S = 0.5  # dropped at the start of each IMU segment: filter start transients
EDGE_S = 0.05  # dropped around a saturated force sample or a clipped IMU value
MIN_FIT_SAMPLES = 200
MAX_LAG_S = 0.1  # IMU time offsets searched within +-this
MIN_CORRELATION = 0.9  # below this a channel's fit is not trusted (dead or disconnected)
MAX_PLAUSIBLE_CHANGE = 0.3  # a larger change of sensitivity is flagged (wrong preset?)


@dataclass(frozen=True)
class Errors:
    """Held-out errors of one calibration (decoded from the forces vs the IMU reference)."""

    specific_force_pct: float  # eq. 39, body frame, in the IMU's band
    eps_body_pct: float  # eq. 39, body-frame angular acceleration
    force_rms_n: float  # RMS over samples and channels of forces minus FDE(IMU motion)
    channel_rms_n: tuple[float, ...]  # the same per channel

    def as_dict(self) -> dict[str, Any]:
        return {"specific_force_pct": self.specific_force_pct,
                "eps_body_pct": self.eps_body_pct, "force_rms_n": self.force_rms_n,
                "channel_rms_n": list(self.channel_rms_n)}


@dataclass
class Aligned:
    """Both sides of the fit at the IMU's sample times, filtered alike."""

    t: F64  # (N,) s on the force sample clock (index / rate)
    volts: F64  # (N, 12) V, through the IMU's low-pass
    newtons: F64  # (N, 12) N with the recording's own calibration, same filter
    acc: F64  # (N, 3) m/s^2, IMU specific force, IMU frame
    alpha: F64  # (N, 3) rad/s^2, derivative of the IMU gyro, IMU frame
    imu_rate_hz: float
    time_offset_s: float  # subtracted from the IMU's times
    offset_confidence: float  # of the cross-correlation estimate (0: not estimated)
    # To take the volts again at another time offset (the fit refines it): the IMU's
    # segments (times on the force clock, kept rows), the force times and volts, the filter.
    segments: list[tuple[F64, npt.NDArray[np.bool_]]] = field(default_factory=list)
    t_force: F64 = field(default_factory=lambda: np.zeros(0))
    raw_volts: F64 = field(default_factory=lambda: np.zeros((0, N_CHANNELS)))
    raw_newtons: F64 = field(default_factory=lambda: np.zeros((0, N_CHANNELS)))
    bandwidth_hz: float = math.inf
    order: int = 2

    def volts_at(self, delta_s: float, newtons: bool = False) -> F64:
        """The volts (or the recorded newtons) of the kept samples with the IMU's times
        moved by a further -delta_s (same samples, same filter)."""
        raw = self.raw_newtons if newtons else self.raw_volts
        out = []
        for t_seg, ok in self.segments:
            v = np.column_stack([np.interp(t_seg - delta_s, self.t_force, raw[:, c])
                                 for c in range(N_CHANNELS)])
            out.append(_lowpass(v, self.bandwidth_hz, self.order, self.imu_rate_hz)[ok])
        return np.vstack(out)


@dataclass
class Result:
    """A fitted calibration and what it changes."""

    calibration: Calibration  # the new file (channels, [imu] mount, maybe [decoupling])
    prior: Calibration  # what the recording was acquired with
    prior_mount: F64  # (4,) the mount the recording's decoder used
    mount: F64  # (4,) fitted IMU -> pedestal
    sensitivity_sigma: F64  # (12,) N/V, 1-sigma
    offset_sigma_v: F64  # (12,) V, 1-sigma (noise only; the IMU's bias comes on top)
    mount_sigma_deg: float  # 1-sigma of the rotation angle, deg
    correlation: F64  # (12,) per channel, volts vs FDE forces
    before: Errors
    after: Errors
    after_decoupling: Errors | None
    fit_samples: int
    eval_samples: int
    bandwidth_hz: float
    imu_rate_hz: float
    time_offset_s: float
    offset_confidence: float
    warnings: list[str] = field(default_factory=list)

    @property
    def mount_change_deg(self) -> float:
        d = quat_ops.multiply(self.mount, quat_ops.conjugate(self.prior_mount))
        return float(np.degrees(np.linalg.norm(quat_ops.to_rotvec(d))))

    def summary(self) -> list[str]:
        """The lines a person reads."""
        s0, s1 = self.prior.scale_n_per_v, self.calibration.scale_n_per_v
        o0, o1 = self.prior.offset_v, self.calibration.offset_v
        lines = [f"fit on {self.fit_samples} IMU samples, checked on {self.eval_samples} "
                 f"held out ({self.imu_rate_hz:g} Hz, both sides low-passed at "
                 f"{self.bandwidth_hz:g} Hz); IMU time offset {1e3 * self.time_offset_s:+.2f}"
                 f" ms (confidence {self.offset_confidence:.2f})",
                 "channel  sensitivity N/V (was)           offset mV (was)      corr"]
        for i, name in enumerate(self.calibration.names):
            lines.append(f"{name:>7}  {s1[i]:9.5f} +- {self.sensitivity_sigma[i]:.1e} "
                         f"({s0[i]:8.5f}, {100 * (s1[i] / s0[i] - 1):+6.2f} %)  "
                         f"{1e3 * o1[i]:+8.3f} ({1e3 * o0[i]:+8.3f})  "
                         f"{self.correlation[i]:.5f}")
        m = self.mount
        lines.append(f"IMU mount [x, y, z, w] = [{m[0]:+.6f}, {m[1]:+.6f}, {m[2]:+.6f}, "
                     f"{m[3]:+.6f}]: {self.mount_change_deg:.3f} deg from the recording's "
                     f"(+- {self.mount_sigma_deg:.3f} deg)")
        rows = [("before", self.before), ("after", self.after)]
        if self.after_decoupling is not None:
            rows.append(("decoupled", self.after_decoupling))
        lines.append("held-out errors vs the IMU (eq. 39):  specific force  angular acc.  "
                     "force RMS")
        for label, e in rows:
            lines.append(f"  {label:>9}  {e.specific_force_pct:30.3f} %  "
                         f"{e.eps_body_pct:10.3f} %  {e.force_rms_n:8.4f} N")
        lines.append("offsets carry the IMU's accelerometer bias (the calibrated zero of "
                     "specific force is the IMU's)")
        lines += [f"warning: {w}" for w in self.warnings]
        return lines

    def as_dict(self) -> dict[str, Any]:
        """A JSON-shaped summary."""
        return {
            "sensitivity_n_per_v": self.calibration.scale_n_per_v.tolist(),
            "sensitivity_sigma": self.sensitivity_sigma.tolist(),
            "offset_v": self.calibration.offset_v.tolist(),
            "offset_sigma_v": self.offset_sigma_v.tolist(),
            "prior_sensitivity_n_per_v": self.prior.scale_n_per_v.tolist(),
            "prior_offset_v": self.prior.offset_v.tolist(),
            "mount": self.mount.tolist(), "prior_mount": self.prior_mount.tolist(),
            "mount_change_deg": self.mount_change_deg, "mount_sigma_deg": self.mount_sigma_deg,
            "correlation": self.correlation.tolist(),
            "before": self.before.as_dict(), "after": self.after.as_dict(),
            "after_decoupling": (None if self.after_decoupling is None
                                 else self.after_decoupling.as_dict()),
            "fit_samples": self.fit_samples, "eval_samples": self.eval_samples,
            "bandwidth_hz": self.bandwidth_hz, "imu_rate_hz": self.imu_rate_hz,
            "time_offset_s": self.time_offset_s, "offset_confidence": self.offset_confidence,
            "warnings": list(self.warnings),
        }


# --- inputs ---------------------------------------------------------------------------

def recorded_calibration(run: Run) -> Calibration:
    """The calibration the recording was acquired with: its calibration.toml attachment,
    else the scale and offset its first force block carries."""
    text = run.info.calibration_text
    if text:
        try:
            return from_dict(tomllib.loads(text), f"{run.path}:calibration.toml")
        except (tomllib.TOMLDecodeError, CalibrationError):
            pass  # fall back on the values the blocks carry
    f = run[TOPIC_FORCES]
    scale, offset = f["scale_n_per_v"][0], f["offset_v"][0]
    return Calibration(tuple(ChannelCalibration(f"f{i + 1}", float(scale[i]), float(offset[i]))
                             for i in range(N_CHANNELS)), source=f"{run.path} (force blocks)")


def recorded_mount(run: Run, prior: Calibration) -> F64:
    """The mount the recording's decoder used: the calibration's [imu] mount, else the
    configuration's decoder.imu_mount (the decode service's rule)."""
    q = prior.imu_mount if prior.imu_mount is not None else run.config.decoder.imu_mount
    arr = np.asarray(q, dtype=float)
    return np.asarray(arr / np.linalg.norm(arr), dtype=float)


def _force_mono0_ns(run: Run) -> tuple[int, int]:
    """(CLOCK_MONOTONIC ns, UTC ns) of force sample 0, from the first raw/forces header."""
    for msg in reader.iter_messages(run.path, topics=[TOPIC_FORCES]):
        h = msg.header
        shift = round(h.first_sample * 1e9 / h.rate_hz)
        return int(h.mono_ns) - shift, int(h.utc_ns) - shift
    raise LabInputError(f"{run.path}: no raw/forces message")


def _imu_times(run: Run) -> F64:
    """IMU sample times in s on the force sample clock (before the offset correction)."""
    imu = run[TOPIC_IMU]
    mono0, utc0 = _force_mono0_ns(run)
    mono = np.asarray(imu["sample_mono_ns"], dtype=np.int64)
    if mono.size and (mono > 0).all():
        return np.asarray((mono - mono0) / 1e9, dtype=float)
    host = np.asarray(imu["host_ns"], dtype=np.int64)  # older IMU blocks: UTC stamps
    return np.asarray((host - utc0) / 1e9, dtype=float)


def _segments(t: F64) -> list[slice]:
    """Runs of consecutive IMU samples (a gap is more than 1.5 sample periods)."""
    if len(t) < 2:
        return [slice(0, len(t))]
    dt = np.diff(t)
    step = float(np.median(dt))
    cuts = np.flatnonzero((dt > 1.5 * step) | (dt <= 0)) + 1
    edges = [0, *cuts.tolist(), len(t)]
    return [slice(a, b) for a, b in itertools.pairwise(edges) if b > a]


def _derivative(x: F64, h: float) -> F64:
    """4th-order central difference along axis 0; the 2 samples at each end are NaN."""
    out = np.full_like(x, np.nan)
    if len(x) >= 5:
        out[2:-2] = (-x[4:] + 8.0 * x[3:-1] - 8.0 * x[1:-3] + x[:-4]) / (12.0 * h)
    return out


def _lowpass(x: F64, bandwidth_hz: float, order: int, rate_hz: float) -> F64:
    """The IMU's low-pass (Butterworth) at its rate, started in steady state like the
    simulated IMU's (imu/sim.py); inf bandwidth: unfiltered."""
    if not math.isfinite(bandwidth_hz) or len(x) == 0:
        return x
    from scipy.signal import butter, sosfilt, sosfilt_zi

    sos = butter(order, bandwidth_hz, fs=rate_hz, output="sos")
    zi = sosfilt_zi(sos)[:, :, None] * x[0][None, None, :]
    y, _ = sosfilt(sos, x, axis=0, zi=zi)
    return np.asarray(y, dtype=float)


def _antialias(x: F64, force_rate_hz: float, imu_rate_hz: float) -> F64:
    """Zero-phase low-pass (4th-order Butterworth, both ways) at 0.4 of the IMU's rate:
    no delay, and a gain within 1e-9 of 1 at a tenth of that."""
    fc = 0.4 * min(imu_rate_hz, force_rate_hz)
    if len(x) < 30 or fc >= 0.45 * force_rate_hz:
        return x
    from scipy.signal import butter, sosfiltfilt

    sos = butter(4, fc, fs=force_rate_hz, output="sos")
    return np.asarray(sosfiltfilt(sos, x, axis=0), dtype=float)


def _clipped(x: F64) -> npt.NDArray[np.bool_]:
    """Samples at an axis's range limit (its extreme value held by > 1 % of samples)."""
    peak = np.abs(x).max(axis=0)
    at = np.abs(x) >= peak * (1 - 1e-3)
    return np.asarray((at & (at.mean(axis=0) > 0.01)).any(axis=1))


def _widen(bad: npt.NDArray[np.bool_], n: int) -> npt.NDArray[np.bool_]:
    if n <= 0 or not bad.any():
        return bad
    return np.asarray(np.convolve(bad.astype(float), np.ones(2 * n + 1), "same") > 0)


def estimate_time_offset(t_imu: F64, acc: F64, gyro: F64, t_f: F64, volts: F64,
                         model: SensorModel, mount: F64, bandwidth_hz: float, order: int,
                         max_lag_s: float = MAX_LAG_S, span_s: float = 60.0,
                         ) -> tuple[float, float]:
    """(offset s, confidence) of the IMU's times: the lag that best correlates the volts
    (low-passed like the IMU) with the FDE forces of the IMU's motion, averaged over the
    channels, on a grid of one force sample refined by a parabola; over the first
    `span_s` of the first IMU segment. `offset > 0`: the IMU's stamps are late.

    decoder/clock_offset.py correlates the gyro with the decoded body rate instead; that
    rate is integrated from the forces, and with the mis-calibrated forces calibrate
    starts from it drifts (tens of rad/s in 10 s), so the comparison is made through the
    FDE, which needs no integration and is indifferent to gains and offsets."""
    seg = _segments(t_imu)[0]
    t = t_imu[seg]
    rate = float(1.0 / np.median(np.diff(t))) if len(t) > 1 else 0.0
    keep = (t >= t_f[0] + max_lag_s) & (t <= min(t_f[-1] - max_lag_s, t[0] + span_s))
    if keep.sum() < 4 * max(1, round(SETTLE_S * rate)) or rate <= 0:
        return math.nan, 0.0
    first, last = np.flatnonzero(keep)[[0, -1]]
    t = t[first:last + 1]
    al = _derivative(gyro[seg][first:last + 1], 1.0 / rate)
    ref = fde_forces(model, mount, acc[seg][first:last + 1], np.nan_to_num(al))
    settle = max(round(SETTLE_S * rate), 2)
    ok = np.zeros(len(t), dtype=bool)
    ok[settle:-2] = True
    ok &= ~(_clipped(acc[seg][first:last + 1]) | _clipped(gyro[seg][first:last + 1]))
    rc = ref[ok] - ref[ok].mean(axis=0)
    if ok.sum() < 20 or not (rc.std(axis=0) > 0).all():
        return math.nan, 0.0
    step = float(np.median(np.diff(t_f)))
    half = max(1, round(max_lag_s / step))
    lags = np.arange(-half, half + 1) * step
    per = np.empty((len(lags), N_CHANNELS))
    for k, lag in enumerate(lags):
        v = np.column_stack([np.interp(t - lag, t_f, volts[:, c]) for c in range(N_CHANNELS)])
        vc = _lowpass(v, bandwidth_hz, order, rate)[ok]
        vc = vc - vc.mean(axis=0)
        den = np.sqrt((vc * vc).sum(axis=0) * (rc * rc).sum(axis=0))
        per[k] = np.abs((vc * rc).sum(axis=0)) / np.maximum(den, 1e-300)
    live = per.max(axis=0) >= MIN_CORRELATION  # a dead channel only adds noise
    if not live.any():
        return math.nan, 0.0
    rho = per[:, live].mean(axis=1)
    k = int(np.argmax(rho))
    if k == 0 or k == len(lags) - 1:
        return math.nan, 0.0  # at the edge of the search: not found
    y0, y1, y2 = rho[k - 1], rho[k], rho[k + 1]
    curv = y0 - 2 * y1 + y2
    frac = 0.5 * (y0 - y2) / curv if curv < 0 else 0.0
    return float(lags[k] + frac * step), float(y1)


def align(run: Run, model: SensorModel, mount: F64, bandwidth_hz: float, order: int = 2,
          time_offset_s: float | None = None) -> Aligned:
    """Both sides of the fit at the IMU's times, low-passed alike, bad samples removed."""
    forces = run[TOPIC_FORCES]
    imu = run[TOPIC_IMU]
    t_imu = _imu_times(run)
    t_f = forces.sample_index / run.rate_hz
    volts = np.asarray(forces["volts"], dtype=float)
    newtons = forces.newtons()
    sat = np.asarray(forces["saturated"], dtype=bool).any(axis=1)
    acc = np.asarray(imu["acc"], dtype=float)
    gyro = np.asarray(imu["gyro"], dtype=float)
    confidence = 0.0
    if time_offset_s is None:
        est, confidence = estimate_time_offset(t_imu, acc, gyro, t_f, volts, model, mount,
                                               bandwidth_hz, order)
        if not (math.isfinite(est) and confidence >= MIN_CORRELATION):
            est, confidence = run.config.decoder.imu_offset_ms / 1e3, 0.0
        time_offset_s = est
    t_imu = t_imu - time_offset_s
    finite = np.isfinite(acc).all(axis=1) & np.isfinite(gyro).all(axis=1) & np.isfinite(t_imu)
    inside = finite & (t_imu >= t_f[0]) & (t_imu <= t_f[-1])
    t_imu, acc, gyro = t_imu[inside], acc[inside], gyro[inside]
    if len(t_imu) < MIN_FIT_SAMPLES:
        raise LabInputError(f"{run.path}: only {len(t_imu)} IMU samples overlap the force "
                            f"samples; need at least {MIN_FIT_SAMPLES}")
    rate = float(1.0 / np.median(np.diff(t_imu)))
    edge = max(1, round(EDGE_S * rate))
    # Force-clock holes (gaps in raw/forces) would be interpolated across: mark them bad.
    hole = np.zeros(len(t_imu), dtype=bool)
    jumps = np.flatnonzero(np.diff(forces.sample_index) != 1)
    for j in jumps:
        hole |= (t_imu >= t_f[j]) & (t_imu <= t_f[j + 1])
    bad_sat = np.interp(t_imu, t_f, sat.astype(float)) > 0
    bad = _widen(hole | bad_sat | _clipped(acc) | _clipped(gyro), edge)
    # The force noise band-limited before it is taken at the IMU's times: the variance
    # of interpolated white noise depends on where between two samples it is taken,
    # which would pull the fitted time offset towards the midpoints.
    volts, newtons = _antialias(volts, run.rate_hz, rate), _antialias(newtons, run.rate_hz, rate)
    cols_v = np.column_stack([np.interp(t_imu, t_f, volts[:, c]) for c in range(N_CHANNELS)])
    cols_n = np.column_stack([np.interp(t_imu, t_f, newtons[:, c]) for c in range(N_CHANNELS)])
    out_t, out_v, out_n, out_a, out_al = [], [], [], [], []
    segments: list[tuple[F64, npt.NDArray[np.bool_]]] = []
    settle = round(SETTLE_S * rate)
    for seg in _segments(t_imu):
        if seg.stop - seg.start <= settle + 4:
            continue
        both = _lowpass(np.hstack([cols_v[seg], cols_n[seg]]), bandwidth_hz, order, rate)
        al = _derivative(gyro[seg], 1.0 / rate)
        ok = ~bad[seg] & np.isfinite(al).all(axis=1)
        ok[:settle] = False
        segments.append((t_imu[seg], ok))
        out_t.append(t_imu[seg][ok])
        out_v.append(both[ok, :N_CHANNELS])
        out_n.append(both[ok, N_CHANNELS:])
        out_a.append(acc[seg][ok])
        out_al.append(al[ok])
    if not out_t or sum(len(t) for t in out_t) < MIN_FIT_SAMPLES:
        raise LabInputError(f"{run.path}: fewer than {MIN_FIT_SAMPLES} usable IMU samples "
                            "(saturated forces, clipped IMU values or gaps)")
    return Aligned(t=np.concatenate(out_t), volts=np.vstack(out_v), newtons=np.vstack(out_n),
                   acc=np.vstack(out_a), alpha=np.vstack(out_al), imu_rate_hz=rate,
                   time_offset_s=float(time_offset_s), offset_confidence=confidence,
                   segments=segments, t_force=t_f, raw_volts=volts, raw_newtons=newtons,
                   bandwidth_hz=bandwidth_hz, order=order)


# --- the model and the fit ------------------------------------------------------------

def reference_wrench(model: SensorModel, mount: F64, acc: F64, alpha: F64) -> F64:
    """(N, 6) [F_a, F_e] N of the IMU's motion: [m M f, (2/3) m n M dw/dt]."""
    w = np.empty((len(acc), 6))
    w[:, :3] = model.mass * quat_ops.rotate(mount, acc)
    w[:, 3:] = model.inertia / model.half_edge * quat_ops.rotate(mount, alpha)
    return w


def fde_forces(model: SensorModel, mount: F64, acc: F64, alpha: F64) -> F64:
    """(N, 12) branch forces N of the FDE (eq. 18) for the IMU's motion."""
    out: F64 = reference_wrench(model, mount, acc, alpha) @ model.forward.T
    return out


def _channel_fits(volts: F64, forces: F64) -> tuple[F64, F64, F64]:
    """Per channel v = g F + o in least squares: (g, o, residual (N, 12))."""
    fm, vm = forces.mean(axis=0), volts.mean(axis=0)
    fc, vc = forces - fm, volts - vm
    g = (fc * vc).sum(axis=0) / np.maximum((fc * fc).sum(axis=0), 1e-300)
    o = vm - g * fm
    return g, o, volts - forces * g - o


def _correlation(volts: F64, forces: F64) -> F64:
    """(12,) per-channel correlation of the volts with the FDE forces."""
    fc = forces - forces.mean(axis=0)
    vc = volts - volts.mean(axis=0)
    den = np.sqrt((fc * fc).sum(axis=0) * (vc * vc).sum(axis=0))
    return np.asarray((fc * vc).sum(axis=0) / np.maximum(den, 1e-300), dtype=float)


def _rotated(mount0: F64, theta: F64) -> F64:
    return np.asarray(quat_ops.normalize(quat_ops.multiply(quat_ops.from_rotvec(theta),
                                                           mount0)), dtype=float)


def _effective_fraction(res: F64, max_lag: int = 60) -> float:
    """n_eff / n of correlated residuals: 1 / (1 + 2 sum rho_k), rho_k up to the first
    lag where the mean autocorrelation turns negative."""
    r = res - res.mean(axis=0)
    var = float((r * r).sum())
    if var <= 0 or len(r) < 3 * max_lag:
        return 1.0
    total = 0.0
    for k in range(1, max_lag):
        rho = float((r[k:] * r[:-k]).sum()) / var
        if rho <= 0:
            break
        total += rho
    return 1.0 / (1.0 + 2.0 * total)


@dataclass(frozen=True)
class Fit:
    gain: F64  # (12,) V/N
    offset_v: F64  # (12,)
    mount: F64  # (4,)
    gain_sigma: F64
    offset_sigma: F64
    rot_sigma_rad: float
    correlation: F64
    lag_s: float = 0.0  # further IMU time offset found by the fit
    lag_sigma_s: float = 0.0


def fit(model: SensorModel, data: Aligned, sel: npt.NDArray[np.bool_], mount0: F64,
        fit_mount: bool = True, fit_lag: bool = True) -> Fit:
    """Gains, offsets and (optionally) the mount's correction and a refinement of the IMU
    time offset, on the samples `sel`: the lag is fitted jointly because it trades off
    against the mount (a rotation mixes axes of other phases into each channel)."""
    from scipy.optimize import least_squares

    a, al = data.acc[sel], data.alpha[sel]
    v0 = data.volts[sel]
    # Channels weigh alike whatever their gain; one that does not follow its FDE force at
    # the starting mount (dead, disconnected) is left out of the mount and the lag.
    scale = np.std(v0, axis=0) + 1e-12
    live = _correlation(v0, fde_forces(model, mount0, a, al)) >= MIN_CORRELATION
    if not live.any():
        live[:] = True
    n_rot = 3 if fit_mount else 0

    def unpack(x: F64) -> tuple[F64, float]:
        theta = x[:3] if fit_mount else np.zeros(3)
        lag_ms = float(x[n_rot]) if fit_lag else 0.0
        return theta, lag_ms * 1e-3

    def volts(lag: float) -> F64:
        return v0 if lag == 0.0 else data.volts_at(lag)[sel]

    def residual(x: F64) -> F64:
        theta, lag = unpack(x)
        _, _, res = _channel_fits(volts(lag), fde_forces(model, _rotated(mount0, theta), a, al))
        return np.asarray((res[:, live] / scale[live]).ravel(), dtype=float)

    x = np.zeros(n_rot + (1 if fit_lag else 0))
    if len(x):
        # theta in rad, lag in ms: both of order 1e-2..1 near the answer
        sol = least_squares(residual, x, x_scale=np.r_[np.full(n_rot, 1e-2),
                                                       np.ones(len(x) - n_rot)],
                            xtol=1e-12, ftol=1e-12)
        x = np.asarray(sol.x, dtype=float)
    theta, lag = unpack(x)
    mount = _rotated(mount0, theta)
    v = volts(lag)
    forces = fde_forces(model, mount, a, al)
    g, o, res = _channel_fits(v, forces)
    # 1-sigma from the Jacobian of all the parameters, the residual variance per channel
    # and the residuals' correlation (both sides are low-passed: fewer independent samples).
    sigma_v = res.std(axis=0)
    n_eff = _effective_fraction(res / sigma_v) * len(v)
    cols = []  # (n, 12) derivative of the scaled residuals per dense parameter
    step = 1e-6
    for k in range(n_rot):
        d = np.zeros(3)
        d[k] = step
        df = (fde_forces(model, _rotated(mount0, theta + d), a, al) - forces) / step
        cols.append(df * g / sigma_v)
    if fit_lag:
        h = 1e-5
        cols.append((volts(lag + h) - volts(lag - h)) / (2 * h) / sigma_v)
    n = len(v)
    nc = len(cols)
    # J^T J block by block (J itself would be 12 n x (nc + 24): gigabytes for an hour):
    # dense parameters, then per channel its gain and its offset.
    size = nc + 2 * N_CHANNELS
    jtj = np.zeros((size, size))
    fs = forces / sigma_v
    inv = 1.0 / sigma_v
    for i in range(nc):
        for j in range(nc):
            jtj[i, j] = float((cols[i] * cols[j]).sum())
        jtj[i, nc:nc + N_CHANNELS] = (cols[i] * fs).sum(axis=0)
        jtj[i, nc + N_CHANNELS:] = cols[i].sum(axis=0) * inv
    jtj[nc:, :nc] = jtj[:nc, nc:].T
    gi, oi = nc + np.arange(N_CHANNELS), nc + N_CHANNELS + np.arange(N_CHANNELS)
    jtj[gi, gi] = (fs * fs).sum(axis=0)
    jtj[oi, oi] = n * inv * inv
    jtj[gi, oi] = jtj[oi, gi] = fs.sum(axis=0) * inv
    cov = np.linalg.pinv(jtj) * (n / max(n_eff, 1.0))
    sig = np.sqrt(np.clip(np.diag(cov), 0.0, None))
    rot_sigma = float(np.linalg.norm(sig[:n_rot])) if n_rot else 0.0
    corr = _correlation(v, forces)
    return Fit(gain=g, offset_v=o, mount=mount, gain_sigma=sig[nc:nc + N_CHANNELS],
               offset_sigma=sig[nc + N_CHANNELS:], rot_sigma_rad=rot_sigma,
               correlation=np.asarray(corr, dtype=float), lag_s=lag,
               lag_sigma_s=float(sig[n_rot]) if fit_lag else 0.0)


def errors(model: SensorModel, newtons: F64, mount: F64, acc: F64, alpha: F64,
           decoupling: F64 | None = None,
           healthy: npt.NDArray[np.bool_] | None = None) -> Errors:
    """Held-out errors of forces `newtons` (N, 12) against the IMU's motion. With some
    channels not `healthy`, the wrench comes from the others in least squares through
    the FDE (as the decoder carries on without a failed channel), and the force RMS is
    theirs."""
    ref_w = reference_wrench(model, mount, acc, alpha)
    ref_f = ref_w @ model.forward.T
    h = np.ones(N_CHANNELS, dtype=bool) if healthy is None else healthy
    if decoupling is not None:
        w = newtons @ decoupling.T
    elif h.all():
        w = newtons @ model.equilibrium.T  # eqs. 1-2: what the decoder's outputs are
    else:
        w = newtons[:, h] @ np.linalg.pinv(model.forward[h]).T
    inv_m, inv_e = model.wrench_to_motion()
    per_channel = np.sqrt(np.mean((newtons - ref_f) ** 2, axis=0))
    return Errors(
        specific_force_pct=error_percent(w[:, :3] * inv_m, ref_w[:, :3] * inv_m),
        eps_body_pct=error_percent(w[:, 3:] * inv_e, ref_w[:, 3:] * inv_e),
        force_rms_n=float(np.sqrt(np.mean((newtons - ref_f)[:, h] ** 2))),
        channel_rms_n=tuple(float(x) for x in per_channel))


def fit_decoupling(model: SensorModel, newtons: F64, mount: F64, acc: F64,
                   alpha: F64) -> F64:
    """A 6x12 matrix K with wrench = K @ forces in least squares, near the model's
    equilibrium matrix: the 12 forces span only 6 motions plus noise (the compatibility
    equations), so K is fitted as equilibrium + a correction on the forces' 6-dimensional
    signal subspace (their principal directions), leaving the noise directions alone."""
    ref = reference_wrench(model, mount, acc, alpha)
    x = newtons - newtons.mean(axis=0)
    y = ref - ref.mean(axis=0)
    _, _, vt = np.linalg.svd(x, full_matrices=False)
    basis = vt[:6].T  # (12, 6) the forces' signal subspace
    z = x @ basis
    resid = y - x @ model.equilibrium.T
    corr, *_ = np.linalg.lstsq(z, resid, rcond=None)  # (6 subspace, 6 wrench)
    out: F64 = model.equilibrium + (basis @ corr).T
    return out


# --- the whole job --------------------------------------------------------------------

def calibrate(path: str | Path | Run, *, holdout: float = 0.3, bandwidth_hz: float | None = None,
              order: int = 2, time_offset_s: float | None = None, fit_mount: bool = True,
              decoupling: bool = False, preset: str | None = None,
              progress: Callable[[float, float], None] | None = None) -> Result:
    """Fit a calibration to the recording at `path`, or to a Run already opened with
    raw/forces and raw/imu (see the module docstring)."""
    if not 0.05 <= holdout <= 0.9:
        raise ValueError(f"holdout: expected a fraction in [0.05, 0.9], got {holdout!r}")
    steps = 5.0

    def step(k: float) -> None:
        if progress is not None:
            progress(k, steps)

    step(0)
    run = (path if isinstance(path, Run)
           else open_run(path, need=[TOPIC_FORCES, TOPIC_IMU], preset=preset))
    _check_dc_coupled(run)
    model = run.model
    if run.config.sensor.gravity is not None:
        model = SensorModel(mass=model.mass, half_edge=model.half_edge,
                            branch_length=model.branch_length, stiffness=model.stiffness,
                            gravity=tuple(run.config.sensor.gravity))
    step(1)
    prior = recorded_calibration(run)
    mount0 = recorded_mount(run, prior)
    bw = run.config.decoder.imu_bandwidth_hz if bandwidth_hz is None else bandwidth_hz
    data = align(run, model, mount0, bw, order, time_offset_s)
    step(2)
    n = len(data.t)
    cut = data.t[0] + (1.0 - holdout) * (data.t[-1] - data.t[0])
    sel = data.t < cut
    held = ~sel
    if sel.sum() < MIN_FIT_SAMPLES or held.sum() < MIN_FIT_SAMPLES // 4:
        raise LabInputError(f"{run.path}: {n} usable IMU samples are too few to fit on "
                            f"{1 - holdout:.0%} and check on {holdout:.0%} (need about "
                            f"{MIN_FIT_SAMPLES / (1 - holdout):.0f}): record longer")
    f = fit(model, data, sel, mount0, fit_mount, fit_lag=time_offset_s is None)
    if f.lag_s != 0.0:  # the volts at the refined offset, for the held-out check too
        data.volts = data.volts_at(f.lag_s)
        data.newtons = data.volts_at(f.lag_s, newtons=True)
        data.time_offset_s += f.lag_s
    step(3)
    warnings: list[str] = []
    gain = f.gain.copy()
    offset = f.offset_v.copy()
    for i in range(N_CHANNELS):
        if not (f.correlation[i] >= MIN_CORRELATION and gain[i] > 0):
            warnings.append(f"channel {prior.names[i]}: correlation {f.correlation[i]:.3f} "
                            "with the FDE forces (dead or disconnected?): kept its recorded "
                            "calibration")
            gain[i] = 1.0 / prior.scale_n_per_v[i]
            offset[i] = prior.offset_v[i]
    sens = 1.0 / gain
    kept = ~((f.correlation >= MIN_CORRELATION) & (f.gain > 0))
    sens[kept] = prior.scale_n_per_v[kept]  # exactly the recorded values
    change = np.abs(sens / prior.scale_n_per_v - 1.0)
    if change.max() > MAX_PLAUSIBLE_CHANGE:
        warnings.append(f"sensitivities change by up to {100 * change.max():.0f} % "
                        f"(channel {prior.names[int(np.argmax(change))]}): a wrong sensor "
                        f"preset ({preset or run.config.sensor.preset!r}; --preset) or a "
                        "calibration file of another sensor?")
    sens_sigma = f.gain_sigma / gain**2
    new_channels = tuple(replace(c, sensitivity_n_per_v=float(sens[i]),
                                 offset_v=float(offset[i]))
                         for i, c in enumerate(prior.channels))
    hv = data.volts[held]
    newtons_after = (hv - offset) * sens
    a, al = data.acc[held], data.alpha[held]
    healthy = ~kept
    before = errors(model, data.newtons[held], mount0, a, al, healthy=healthy)
    after = errors(model, newtons_after, f.mount, a, al, healthy=healthy)
    step(4)
    matrix: F64 | None = None
    after_dec: Errors | None = None
    if decoupling:
        fit_newtons = (data.volts[sel] - offset) * sens
        matrix = fit_decoupling(model, fit_newtons, f.mount, data.acc[sel], data.alpha[sel])
        after_dec = errors(model, newtons_after, f.mount, a, al, matrix, healthy)
    meta: dict[str, Any] = {
        "fitted_by": "sixaxis calibrate",
        "fitted_from": str(run.path),
        "fitted_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "preset": preset or run.config.sensor.preset,
        "holdout_fraction": holdout,
        "specific_force_error_pct_before": before.specific_force_pct,
        "specific_force_error_pct_after": after.specific_force_pct,
        "eps_body_error_pct_before": before.eps_body_pct,
        "eps_body_error_pct_after": after.eps_body_pct,
    }
    mq = f.mount
    cal = Calibration(new_channels, source="sixaxis calibrate", meta=meta,
                      imu_mount=(float(mq[0]), float(mq[1]), float(mq[2]), float(mq[3])),
                      decoupling=None if matrix is None else tuple(
                          tuple(float(v) for v in row) for row in matrix))
    step(5)
    return Result(calibration=cal, prior=prior, prior_mount=mount0, mount=f.mount,
                  sensitivity_sigma=sens_sigma, offset_sigma_v=f.offset_sigma,
                  mount_sigma_deg=math.degrees(f.rot_sigma_rad),
                  correlation=f.correlation, before=before, after=after,
                  after_decoupling=after_dec, fit_samples=int(sel.sum()),
                  eval_samples=int(held.sum()), bandwidth_hz=bw,
                  imu_rate_hz=data.imu_rate_hz, time_offset_s=data.time_offset_s,
                  offset_confidence=data.offset_confidence, warnings=warnings)


def _check_dc_coupled(run: Run) -> None:
    """The fit needs the static part of the forces (gravity turning in the pedestal frame):
    an AC-coupled chain has removed it. Only the simulator's URL says so."""
    url = run.config.acquire.daq
    if url.startswith("sim://") and run.is_sim:
        from config.urls import parse
        from daq.sim import OPTIONS, SCHEME, USAGE

        o = parse(url, SCHEME, OPTIONS, USAGE).options
        if o["ac"] and math.isfinite(o["tau"]):
            raise LabInputError(f"{run.path}: AC-coupled force chain ({url}): calibrate "
                                "needs a DC-coupled recording (ac=false); AC coupling is "
                                "not supported yet")


def write(result: Result, path: str | Path) -> Path:
    """Write the fitted calibration file (atomically: a temporary file renamed)."""
    p = Path(path)
    tmp = p.with_name(p.name + ".tmp")
    tmp.write_text(result.calibration.to_toml())
    tmp.replace(p)
    return p


def plot(result: Result, path: str | Path) -> Path:
    """Two panels: each channel's sensitivity change (fitted against recorded, with its
    1-sigma), and its held-out force residual RMS before and after. Raises
    lab.plots.PlotsUnavailable without matplotlib."""
    from lab.plots import pyplot

    plt = pyplot()
    names = result.calibration.names
    x = np.arange(len(names))
    s0, s1 = result.prior.scale_n_per_v, result.calibration.scale_n_per_v
    fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(7.0, 5.2), sharex=True)
    ax1.bar(x, 100.0 * (s1 / s0 - 1.0), yerr=100.0 * result.sensitivity_sigma / s0,
            color="tab:blue", capsize=2)
    ax1.axhline(0.0, color="k", lw=0.6)
    ax1.set_ylabel("sensitivity change, %")
    ax1.set_title(f"sixaxis calibrate: fitted vs recorded; mount changed "
                  f"{result.mount_change_deg:.2f} deg", fontsize=10)
    w = 0.4
    ax2.bar(x - w / 2, result.before.channel_rms_n, w, label="before", color="tab:red")
    ax2.bar(x + w / 2, result.after.channel_rms_n, w, label="after", color="tab:green")
    ax2.set_yscale("log")
    top = max(max(result.before.channel_rms_n), max(result.after.channel_rms_n))
    ax2.set_ylim(top=top * 8.0)  # room for the legend above the bars
    ax2.set_ylabel("held-out force residual\nRMS vs FDE(IMU), N")
    ax2.set_xticks(x, names)
    title = (f"eq. 39 specific force {result.before.specific_force_pct:.2f} -> "
             f"{result.after.specific_force_pct:.2f} %")
    ax2.legend(fontsize=8, ncol=2, loc="upper center", title=title, title_fontsize=8)
    fig.tight_layout()
    p = Path(path)
    fig.savefig(p, dpi=80)
    plt.close(fig)
    return p
