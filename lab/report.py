"""`sixaxis report`: the paper's figures of merit for one recording (section 5.1, Table 4).

What it computes (docs/report.md has every key of report.json):

- eq. 39 errors of the decoded linear and angular acceleration against the reference
  IMU, in the pedestal (body) frame: the decoded `specific_force` and `eps_body` against
  the IMU's accelerometer (a specific force too) and its differentiated gyro, both
  rotated into the pedestal frame by `decoder.imu_mount` (IMU -> pedestal);
- for a simulated recording, the same against the simulated truth (at the full rate,
  as the self-check of `sixaxis run` does), and the ground-frame figures;
- the branch-1 force error against the FDE of the reference motion (δf1max, δf1min);
- the time a fresh `decoder.decode` takes over the recording, against its length;
- the IMU-to-sensor time offset (cross-correlation, `decoder.clock_offset`) and the
  mounting rotation used;
- channel health (flags, compatibility residuals) over time.

How the decoded signals meet the IMU's. The IMU measures through its own low-pass
(`decoder.imu_bandwidth_hz`, 2nd-order Butterworth, digital at `decoder.imu_rate_hz`,
Table 3), and its angular acceleration is a central difference of its gyro. The
decoded signals are therefore put through the same operations, rather than
low-passing the IMU a second time: the specific force is sampled at the IMU's
(offset-corrected) stamps and low-passed by that filter; the angular acceleration is
integrated from the forces' `eps_body` (no gyro enters it), sampled at the IMU's
stamps, low-passed and differenced exactly like the gyro. The filter's group delay
and the difference's response thus cancel instead of counting as error. Samples where
the IMU clips (its range: the paper's case drives a ±300 deg/s gyro far past it) and
the edges (filter start) are left out, and the fraction used is reported.
"""

from __future__ import annotations

import json
import math
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TextIO

import numpy as np
import numpy.typing as npt

import decoder
from decoder import quaternion as quat_ops
from lab.inputs import LabInputError, Run, open_run
from wire.messages import TOPIC_DECODED, TOPIC_FORCES, TOPIC_IMU

F64 = npt.NDArray[np.float64]
I64 = npt.NDArray[np.int64]
BoolA = npt.NDArray[np.bool_]

SCHEMA = "sixaxis.report/1"
EDGE_S = 0.1  # left out at both ends: filter start, the decoder's first and last samples
DECODE_RUNS = 5  # the decode is timed this many times at most (median) ...
DECODE_BUDGET_S = 1.0  # ... while the runs so far took less than this
OFFSET_WINDOW_S = 60.0  # the cross-correlation uses at most the last this many seconds
OFFSET_MAX_LAG_S = 0.05
OFFSET_MIN_CONFIDENCE = 0.9  # below it the configured decoder.imu_offset_ms is used
CLIP_SHARE = 0.01  # an axis whose peak value holds on > 1 % of samples is clipping there
ACC_RANGE_FLOOR = 2 * 9.80665  # no IMU accelerometer has a range below 2 g
AXES = ("x", "y", "z")


# -- eq. 39 --------------------------------------------------------------------------


def eq39_axes(measured: F64, reference: F64) -> tuple[float, list[float]]:
    """Eq. 39 in %: (mean over axes, per axis), through decoder.error_percent."""
    from decoder import error_percent

    per = [error_percent(measured[:, a], reference[:, a]) for a in range(measured.shape[1])]
    return error_percent(measured, reference), per


def force_error_percent(measured: F64, reference: F64) -> F64:
    """Per-sample relative error of branch forces (N, 12), %: the difference over the
    range (max - min) of the reference force of that branch (eq. 39's normalisation: a
    per-sample ratio would blow up where a branch force crosses zero)."""
    span = reference.max(axis=0) - reference.min(axis=0)
    span = np.where(span > 0, span, 1.0)
    out: F64 = 100.0 * (measured - reference) / span
    return out


# -- IMU on the force clock ----------------------------------------------------------


def imu_force_clock(run: Run) -> F64:
    """IMU sample times (s) on the force stream's sample clock (force sample i at i / rate).

    Each IMU sample's UTC time (`host_ns`, the UTC of its reconstructed monotonic time)
    is placed against the latest force header at or before it (`utc_ns` of the block's
    first sample): the freshest DAQ-to-host mapping, as the decode service does with
    the monotonic times (a recording keeps the force headers' UTC, not their monotonic
    time). NaN where the IMU sample has no time."""
    forces = run[TOPIC_FORCES]
    hdr_utc = forces.publish_time_ns
    order = np.argsort(hdr_utc, kind="stable")
    hdr_utc, first = hdr_utc[order], forces.first_sample[order]
    host = run[TOPIC_IMU]["host_ns"].astype(np.int64)
    k = np.clip(np.searchsorted(hdr_utc, host, side="right") - 1, 0, len(hdr_utc) - 1)
    t: F64 = first[k] / run.rate_hz + (host - hdr_utc[k]) / 1e9
    return np.where(host > 0, t, np.nan)


def sim_imu_offset(run: Run) -> float | None:
    """The offset a simulated IMU really has (s): its scenario epoch minus the DAQ's.

    The simulated IMU's `device_ns` is its time since the scenario start, so its epoch
    is `host_ns - device_ns`; the DAQ's is the force header UTC minus index / rate.
    None when the recording is not of the simulated sources."""
    imu = run[TOPIC_IMU]
    if not (run.is_sim and run.config.acquire.imu.startswith("sim://")):
        return None
    dev, host = imu["device_ns"].astype(np.int64), imu["host_ns"].astype(np.int64)
    ok = (dev >= 0) & (host > 0)
    if not ok.any():
        return None
    forces = run[TOPIC_FORCES]
    daq = np.median(forces.publish_time_ns - forces.first_sample * (1e9 / run.rate_hz))
    return float((np.median(host[ok] - dev[ok]) - daq) / 1e9)


# -- signal helpers ------------------------------------------------------------------


def _lowpass(bandwidth_hz: float, rate_hz: float) -> Callable[[F64], F64]:
    """The IMU's own low-pass (2nd-order Butterworth at its rate), started in steady state."""
    if not (0 < bandwidth_hz < 0.5 * rate_hz):
        return lambda x: x
    from scipy.signal import butter, sosfilt, sosfilt_zi

    sos = butter(2, bandwidth_hz, fs=rate_hz, output="sos")
    zi0 = sosfilt_zi(sos)

    def run(x: F64) -> F64:
        y, _ = sosfilt(sos, x, axis=0, zi=zi0[:, :, None] * x[0][None, None, :])
        return np.asarray(y, dtype=float)

    return run


def _central_difference(t: F64, x: F64) -> F64:
    """(x[k+1] - x[k-1]) / (t[k+1] - t[k-1]); NaN at both ends."""
    out = np.full_like(x, np.nan)
    out[1:-1] = (x[2:] - x[:-2]) / (t[2:] - t[:-2])[:, None]
    return out


def _clipped(x: F64, floor: float) -> BoolA:
    """Samples (N,) where any axis sits at its peak value, on axes that hold their peak
    on more than CLIP_SHARE of the samples and whose peak is at least `floor` (a
    sensor's range limit, found as decoder.clock_offset does; the floor keeps a
    quantised signal at rest from looking clipped)."""
    if len(x) == 0:
        return np.zeros(0, dtype=bool)
    peak = np.nanmax(np.abs(x), axis=0)
    at = np.abs(x) >= peak * (1 - 1e-3)
    clipping = (at.mean(axis=0) > CLIP_SHARE) & (peak >= floor)
    out: BoolA = (at & clipping).any(axis=1)
    return out


def _cumtrapz(t: F64, x: F64) -> F64:
    out = np.zeros_like(x)
    out[1:] = np.cumsum(0.5 * (x[1:] + x[:-1]) * np.diff(t)[:, None], axis=0)
    return out


def _interp(t: F64, tp: F64, xp: F64) -> F64:
    return np.column_stack([np.interp(t, tp, xp[:, a]) for a in range(xp.shape[1])])


def health_flag_names() -> dict[int, str]:
    """The decoded `flags` bits by name: the decoder's (decoder.health) and the two the
    decode service adds (after_gap, reset)."""
    from decoder.health import FLAG_NAMES
    from sixaxis.decode import FLAG_AFTER_GAP, FLAG_RESET

    return {**FLAG_NAMES, FLAG_AFTER_GAP: "after_gap", FLAG_RESET: "reset"}


# -- the report ----------------------------------------------------------------------


@dataclass
class Series:
    """The arrays behind the figures (lab.figures)."""

    t_force: F64  # (N,) s, force clock, decoded samples that have forces
    forces: F64  # (N, 12) N as recorded (calibrated)
    forces_ref: F64  # (N, 12) N, FDE of the reference motion
    t_imu: F64  # (M,) s, IMU stamps minus the offset, on the force clock
    sf_dec: F64  # (M, 3) decoded specific force through the IMU's response
    sf_imu: F64  # (M, 3) IMU accelerometer, pedestal frame
    eps_dec: F64  # (M, 3) decoded angular acceleration through the IMU's response
    eps_imu: F64  # (M, 3) differentiated IMU gyro, pedestal frame
    valid_a: BoolA  # (M,) used for δa
    valid_e: BoolA  # (M,) used for δe
    flags: npt.NDArray[np.uint32]  # (N,)
    residual_max: F64  # (N,) max |normalised residual| per sample
    sf_true: F64 | None = None  # (M, 3) truth through the IMU's response (sim)
    eps_true: F64 | None = None


@dataclass
class Report:
    data: dict[str, Any]
    series: Series
    lines: list[str] = field(default_factory=list)  # the human summary

    def write(self, out_dir: Path) -> list[Path]:
        out_dir.mkdir(parents=True, exist_ok=True)
        js = out_dir / "report.json"
        js.write_text(json.dumps(self.data, indent=2, allow_nan=False) + "\n", encoding="utf-8")
        txt = out_dir / "summary.txt"
        txt.write_text("\n".join(self.lines) + "\n", encoding="utf-8")
        return [txt, js]


def _finite(x: float | None) -> float | None:
    """JSON has no NaN/inf: null instead."""
    if x is None or not math.isfinite(x):
        return None
    return float(x)


def _rms(diff: F64) -> float | None:
    """RMS over samples of the error vector's length."""
    return _finite(float(np.sqrt(np.mean(np.sum(diff**2, axis=1))))) if len(diff) else None


def _axes(values: list[float]) -> dict[str, float | None]:
    return {a: _finite(v) for a, v in zip(AXES, values, strict=True)}


def _decoder_settings(run: Run) -> Any:
    """The decode service's reading of the stored configuration (method, attitude,
    attitude filter, mount): built by the service itself, so both decode alike."""
    from sixaxis.decode import DecodeService

    return DecodeService(run.config, run.model)


def build(path: str | Path, preset: str | None = None,
          progress: Callable[[float], None] | None = None) -> Report:
    """Compute the report of the recording `path` (LabInputError for one it cannot use).

    `progress(done)` is called after each of the STEPS steps."""
    step = progress or (lambda _done: None)
    r0 = time.perf_counter()
    run = open_run(path, need=[TOPIC_FORCES, TOPIC_IMU, TOPIC_DECODED], preset=preset)
    read_s = time.perf_counter() - r0
    step(1)
    dec = run[TOPIC_DECODED]
    for name in ("specific_force", "eps_body"):
        if not np.isfinite(dec[name]).any():
            raise LabInputError(f"{run.path}: the decoded topic has no {name} (recorded by a "
                                f"decoder before it was added); re-decode it first")
    forces_td = run[TOPIC_FORCES]
    rate = run.rate_hz
    # decoded samples that have their forces (by acquisition sample index)
    f_idx = forces_td.sample_index
    _, fi, di = np.intersect1d(f_idx, dec.sample_index, return_indices=True)
    if fi.size < 10:
        raise LabInputError(f"{run.path}: only {fi.size} decoded samples match recorded "
                            "force samples: nothing to report on")
    newtons = forces_td.newtons()
    idx = f_idx[fi]
    t_force = idx / rate
    forces = newtons[fi]
    sf = dec["specific_force"][di]
    eb = dec["eps_body"][di]
    svc = _decoder_settings(run)
    # The estimator that made the decoded samples, as they say (a `sixaxis redecode`
    # output keeps the stored configuration but may have used another): the report
    # names it and times that one.
    recorded = [str(a) for a in np.unique(dec["attitude"])] if "attitude" in dec.arrays else []
    if len(recorded) == 1 and recorded[0] in decoder.ATTITUDES:
        svc.attitude = recorded[0]
    cfg = run.config.decoder
    mount = np.asarray(svc.imu_mount, dtype=float)

    # -- IMU: times, frame, offset ----------------------------------------------------
    from decoder.clock_offset import ClockOffsetEstimator

    imu = run[TOPIC_IMU]
    t_imu_raw = imu_force_clock(run)
    ok = np.isfinite(t_imu_raw) & np.isfinite(imu["gyro"]).all(axis=1) \
        & np.isfinite(imu["acc"]).all(axis=1)
    order = np.argsort(t_imu_raw[ok], kind="stable")
    t_imu_raw = t_imu_raw[ok][order]
    gyro_imu, acc_imu = imu["gyro"][ok][order], imu["acc"][ok][order]
    mag_imu = imu["mag"][ok][order]
    q = np.tile(mount, (len(t_imu_raw), 1))
    gyro_p = quat_ops.rotate(q, gyro_imu)
    acc_p = quat_ops.rotate(q, acc_imu)
    duration = len(idx) / rate
    est = ClockOffsetEstimator(rate, lowpass_hz=cfg.imu_bandwidth_hz,
                               filter_rate_hz=cfg.imu_rate_hz,
                               window_s=max(min(duration, OFFSET_WINDOW_S), 2 * OFFSET_MAX_LAG_S
                                            + 0.01),
                               max_lag_s=OFFSET_MAX_LAG_S)
    est.add_body_rate(t_force, dec["body_rate"][di])
    est.add_gyro(t_imu_raw, gyro_p)
    off = est.estimate()
    if math.isfinite(off.offset_s) and off.confidence >= OFFSET_MIN_CONFIDENCE:
        applied, source = off.offset_s, "estimate"
    else:
        applied, source = cfg.imu_offset_ms / 1e3, "config"
    true_offset = sim_imu_offset(run)
    step(2)

    # -- decoded through the IMU's response, at its stamps ----------------------------
    t_imu = t_imu_raw - applied
    inside = (t_imu >= t_force[0]) & (t_imu <= t_force[-1])
    t_imu, gyro_p, acc_p = t_imu[inside], gyro_p[inside], acc_p[inside]
    gyro_raw_inside = gyro_imu[inside]
    acc_raw_inside = acc_imu[inside]
    if len(t_imu) < 20:
        raise LabInputError(f"{run.path}: only {len(t_imu)} IMU samples fall within the "
                            "decoded span: nothing to compare")
    imu_rate = cfg.imu_rate_hz if cfg.imu_rate_hz > 0 else 1.0 / float(np.median(np.diff(t_imu)))
    lowpass = _lowpass(cfg.imu_bandwidth_hz, imu_rate)
    sf_dec = lowpass(_interp(t_imu, t_force, sf))
    w_dec = lowpass(_interp(t_imu, t_force, _cumtrapz(t_force, eb)))
    eps_dec = _central_difference(t_imu, w_dec)
    eps_imu = _central_difference(t_imu, gyro_p)
    edge = (t_imu >= t_force[0] + EDGE_S) & (t_imu <= t_force[-1] - EDGE_S)
    # across a hole in the decoded samples the interpolation invents data, and the
    # filter needs EDGE_S to forget it
    for g in np.flatnonzero(np.diff(t_force) > 1.5 / rate):
        edge &= ~((t_imu > t_force[g] - 2.0 / imu_rate) & (t_imu < t_force[g + 1] + EDGE_S))
    # The gyro's range is configured (decoder.imu_model / imu_gyro_range_dps): samples
    # past the share of it the fused filter trusts are left out, as the filter does.
    ac = svc.attitude_config
    gyro_limit = ac.gyro_range_margin * math.radians(ac.gyro_range_dps)
    gyro_clip = (np.abs(gyro_raw_inside) >= gyro_limit).any(axis=1)
    acc_clip = _clipped(acc_raw_inside, ACC_RANGE_FLOOR)
    near_clip = gyro_clip.copy()
    near_clip[1:] |= gyro_clip[:-1]
    near_clip[:-1] |= gyro_clip[1:]
    valid_a = edge & ~acc_clip
    valid_e = edge & ~near_clip & np.isfinite(eps_imu).all(axis=1)
    if valid_a.sum() < 10 or valid_e.sum() < 10:
        raise LabInputError(f"{run.path}: fewer than 10 usable IMU samples (clipped or at "
                            f"the edges: {int(valid_a.sum())} for acceleration, "
                            f"{int(valid_e.sum())} for angular acceleration)")
    da, da_ax = eq39_axes(sf_dec[valid_a], acc_p[valid_a])
    de, de_ax = eq39_axes(eps_dec[valid_e], eps_imu[valid_e])
    step(3)

    # -- the truth (simulated recordings) ----------------------------------------------
    truth = run.sim_truth(idx)
    vs_truth: dict[str, Any] | None = None
    sf_true = eps_true = None
    if truth is not None:
        from decoder.metrics import attitude_error

        q_true = truth.quat
        f_true = quat_ops.rotate_inverse(q_true, truth.acc - run.gravity)
        e_true = quat_ops.rotate_inverse(q_true, truth.eps)
        df_b, df_b_ax = eq39_axes(sf, f_true)
        de_b, de_b_ax = eq39_axes(eb, e_true)
        dag, dag_ax = eq39_axes(dec["acc"][di], truth.acc)
        deg, deg_ax = eq39_axes(dec["eps"][di], truth.eps)
        tilt, yaw = np.degrees(attitude_error(dec["quat"][di], q_true, run.gravity))
        vs_truth = {
            "df_body_percent": _finite(df_b), "df_body_axes_percent": _axes(df_b_ax),
            "de_body_percent": _finite(de_b), "de_body_axes_percent": _axes(de_b_ax),
            "df_body_rms": _rms(sf - f_true), "de_body_rms": _rms(eb - e_true),
            "da_percent": _finite(dag), "da_axes_percent": _axes(dag_ax),
            "de_percent": _finite(deg), "de_axes_percent": _axes(deg_ax),
            "tilt_rms_deg": float(np.sqrt(np.mean(tilt**2))), "tilt_max_deg": float(tilt.max()),
            "yaw_rms_deg": float(np.sqrt(np.mean(yaw**2))), "yaw_max_deg": float(yaw.max()),
        }
        sf_true = lowpass(_interp(t_imu, t_force, f_true))
        eps_true = _central_difference(
            t_imu, lowpass(_interp(t_imu, t_force, _cumtrapz(t_force, e_true))))
    step(4)

    # -- branch forces against the FDE of the reference motion -------------------------
    if truth is not None:
        ref_name = "truth"
        forces_ref = decoder.forward_forces(svc.model, truth.acc, truth.eps, truth.quat)
    else:
        ref_name = "decoded"
        forces_ref = decoder.forward_forces(svc.model, dec["acc"][di], dec["eps"][di],
                                            dec["quat"][di])
    tare = None
    if cfg.tare_seconds > 0:
        # the decoder subtracted these offsets from the forces before decoding
        n_tare = max(1, round(cfg.tare_seconds * rate))
        tare = decoder.tare(svc.model, newtons[:n_tare])
        forces = forces - tare
    ferr = force_error_percent(forces, forces_ref)
    step(5)

    # -- decoding time ----------------------------------------------------------------
    fused = svc.attitude == "fused"
    t0_stream = f_idx.min() / rate
    imu_in = decoder.ImuInput(t_imu_raw - applied - t0_stream, gyro_imu, acc_imu,
                              mag_imu if np.isfinite(mag_imu).all() else None)
    kw: dict[str, Any] = dict(method=svc.method, tare=tare, leak_hz=svc.leak_hz,
                              attitude=svc.attitude, imu=imu_in if fused else None,
                              imu_mount=mount if fused else None,
                              attitude_config=svc.attitude_config if fused else None)
    order_f = np.argsort(f_idx, kind="stable")
    all_forces = newtons[order_f]
    # compile or load the numba kernels first: that is start-up, not decoding time
    warm_kw: dict[str, Any] = {**kw, "imu": None}
    decoder.decode(svc.model, all_forces[: min(len(all_forces), 400)], rate, **warm_kw)
    # a loaded machine is noisy: the median of up to DECODE_RUNS runs within ~1 s
    times: list[float] = []
    while len(times) < DECODE_RUNS and (not times or sum(times) < DECODE_BUDGET_S):
        c0 = time.perf_counter()
        fresh = decoder.decode(svc.model, all_forces, rate, **kw)
        times.append(time.perf_counter() - c0)
    decode_s = float(np.median(times))
    from decoder.metrics import relative_difference

    pos = np.searchsorted(f_idx[order_f], idx)
    fresh_diff = relative_difference(fresh.specific_force[pos], sf)
    step(6)

    # -- health -----------------------------------------------------------------------
    from decoder.health import FLAG_END, channels_flagged

    flags = dec["flags"][di].astype(np.uint32)
    res = dec["residuals"][di]
    res_max = np.nanmax(np.abs(res), axis=1) if res.size else np.zeros(len(di))
    flag_counts = {name: int(((flags & np.uint32(bit)) != 0).sum())
                   for bit, name in health_flag_names().items()}
    channel_counts = [int(v) for v in channels_flagged(flags).sum(axis=0)]
    # FLAG_END only marks a stream's last sample: not a health problem
    flagged = (flags & ~np.uint32(FLAG_END)) != 0
    step(7)

    angle = 2 * math.degrees(math.acos(min(1.0, abs(float(mount[3])))))
    vec = mount[:3] * (1 if mount[3] >= 0 else -1)
    axis = (vec / np.linalg.norm(vec)).tolist() if np.linalg.norm(vec) > 0 else [0.0, 0.0, 0.0]
    data: dict[str, Any] = {
        "schema": SCHEMA,
        "recording": {
            "path": str(run.path), "duration_s": duration, "rate_hz": rate,
            "force_samples": len(f_idx), "decoded_samples": len(dec.sample_index),
            "compared_samples": len(idx), "imu_samples": len(imu.sample_index),
            "imu_rate_hz": imu_rate, "simulated": truth is not None,
            "preset": preset or run.config.sensor.preset, "method": svc.method,
            "attitude": svc.attitude,
        },
        "table4": {
            "rate_hz": rate,
            "df1max_percent": float(ferr[:, 0].max()), "df1min_percent": float(ferr[:, 0].min()),
            "da_percent": _finite(da), "de_percent": _finite(de), "t_s": decode_s,
            "acc_reference": "imu", "force_reference": ref_name,
        },
        "vs_imu": {
            "da_percent": _finite(da), "da_axes_percent": _axes(da_ax),
            "de_percent": _finite(de), "de_axes_percent": _axes(de_ax),
            "da_rms": _rms(sf_dec[valid_a] - acc_p[valid_a]),
            "de_rms": _rms(eps_dec[valid_e] - eps_imu[valid_e]),
            "bandwidth_hz": cfg.imu_bandwidth_hz, "samples_a": int(valid_a.sum()),
            "samples_e": int(valid_e.sum()), "samples_total": len(t_imu),
            "gyro_clipped_fraction": float(gyro_clip.mean()),
            "acc_clipped_fraction": float(acc_clip.mean()),
        },
        "vs_truth": vs_truth,
        "branch_force": {
            "reference": ref_name,
            "df1max_percent": float(ferr[:, 0].max()), "df1min_percent": float(ferr[:, 0].min()),
            "max_percent": [float(v) for v in ferr.max(axis=0)],
            "min_percent": [float(v) for v in ferr.min(axis=0)],
            "rms_n": [float(v) for v in np.sqrt(np.mean((forces - forces_ref) ** 2, axis=0))],
            "tare_applied": tare is not None,
        },
        "decode_time": {
            "seconds": decode_s, "runs": len(times), "duration_s": duration,
            "ratio": decode_s / duration, "read_s": read_s,
            "samples_per_s": len(all_forces) / decode_s if decode_s > 0 else None,
            "fresh_vs_recorded": _finite(fresh_diff),
        },
        "imu_offset": {
            "estimate_s": _finite(off.offset_s), "confidence": float(off.confidence),
            "samples": int(off.samples), "applied_s": float(applied), "source": source,
            "sim_true_s": _finite(true_offset),
        },
        "imu_mount": {"quat_xyzw": [float(v) for v in mount], "angle_deg": angle,
                      "axis": [float(v) for v in axis]},
        "health": {
            "flagged_fraction": float(flagged.mean()),
            "flag_counts": flag_counts, "channel_flag_counts": channel_counts,
            "residual_median": float(np.median(res_max)),
            "residual_p99": float(np.percentile(res_max, 99)),
            "residual_max": float(res_max.max()),
        },
        "plots": {"files": [], "skipped": None},
    }
    series = Series(t_force=t_force, forces=forces, forces_ref=forces_ref, t_imu=t_imu,
                    sf_dec=sf_dec, sf_imu=acc_p, eps_dec=eps_dec, eps_imu=eps_imu,
                    valid_a=valid_a, valid_e=valid_e, flags=flags, residual_max=res_max,
                    sf_true=sf_true, eps_true=eps_true)
    return Report(data=data, series=series, lines=summary_lines(data))


STEPS = 7


def _pct(x: float | None, digits: int = 3) -> str:
    return "n/a" if x is None else f"{x:.{digits}g}"


def summary_lines(d: dict[str, Any]) -> list[str]:
    """The human summary (stdout and summary.txt)."""
    r, t4, vi = d["recording"], d["table4"], d["vs_imu"]
    bf, dt, off, mt = d["branch_force"], d["decode_time"], d["imu_offset"], d["imu_mount"]
    h = d["health"]
    lines = [
        f"report: {r['path']}",
        f"  {r['duration_s']:.2f} s at {r['rate_hz']:g} Hz ({r['compared_samples']} decoded "
        f"samples with forces), IMU {r['imu_samples']} samples at {r['imu_rate_hz']:g} Hz; "
        f"preset {r['preset']}, method {r['method']}, attitude {r['attitude']}"
        + (", simulated" if r["simulated"] else ""),
        "",
        "  Table 4 (the paper's section 5.1), this recording:",
        "    rate/Hz   δf1max/%  δf1min/%  δa/%      δe/%      t/s",
        f"    {t4['rate_hz']:<9g} {t4['df1max_percent']:<9.3g} {t4['df1min_percent']:<9.3g} "
        f"{_pct(t4['da_percent']):<9} {_pct(t4['de_percent']):<9} {t4['t_s']:.3g}",
        "    (δa, δe: eq. 39 against the reference IMU, pedestal frame, at its "
        f"{vi['bandwidth_hz']:g} Hz bandwidth; δf1: branch 1 against the FDE of the "
        + ("simulated truth)" if bf["reference"] == "truth" else
           "decoded motion: not a simulation, no truth)"),
        "",
        f"  vs IMU: δa {_pct(vi['da_percent'])} % (x {_pct(vi['da_axes_percent']['x'])}, "
        f"y {_pct(vi['da_axes_percent']['y'])}, z {_pct(vi['da_axes_percent']['z'])}), "
        f"δe {_pct(vi['de_percent'])} % (x {_pct(vi['de_axes_percent']['x'])}, "
        f"y {_pct(vi['de_axes_percent']['y'])}, z {_pct(vi['de_axes_percent']['z'])}); "
        f"RMS {_pct(vi['da_rms'])} m/s^2 and {_pct(vi['de_rms'])} rad/s^2; "
        f"{vi['samples_a']} and {vi['samples_e']} of {vi['samples_total']} IMU samples used "
        f"(gyro clipped on {100 * vi['gyro_clipped_fraction']:.0f} %)",
    ]
    vt = d["vs_truth"]
    if vt is not None:
        lines.append(
            f"  vs truth (full rate): body frame specific force {_pct(vt['df_body_percent'])} %, "
            f"angular acceleration {_pct(vt['de_body_percent'])} % (RMS "
            f"{_pct(vt['df_body_rms'])} m/s^2, {_pct(vt['de_body_rms'])} rad/s^2); ground frame δa "
            f"{_pct(vt['da_percent'])} %, δe {_pct(vt['de_percent'])} %; tilt RMS "
            f"{vt['tilt_rms_deg']:.2g} deg, yaw RMS {vt['yaw_rms_deg']:.2g} deg")
    worst = int(np.argmax(np.maximum(np.abs(bf["max_percent"]), np.abs(bf["min_percent"]))))
    lines += [
        f"  branch forces vs FDE ({bf['reference']}): branch 1 {bf['df1min_percent']:+.3g} .. "
        f"{bf['df1max_percent']:+.3g} %, worst branch {worst + 1} "
        f"{bf['min_percent'][worst]:+.3g} .. {bf['max_percent'][worst]:+.3g} % "
        "(of each branch's force range)",
        f"  decoding: {dt['seconds']:.3g} s for {dt['duration_s']:.3g} s of data "
        f"(ratio {dt['ratio']:.3g}, {_pct(dt['samples_per_s'])} samples/s, median of "
        f"{dt['runs']}; reading the file took {dt['read_s']:.3g} s); the fresh decode "
        f"differs from the recorded one by {_pct(dt['fresh_vs_recorded'])} (relative)",
        f"  IMU time offset: {_offset_text(off)}",
        f"  IMU mount (IMU -> pedestal): [{', '.join(f'{v:.4g}' for v in mt['quat_xyzw'])}] "
        f"[x, y, z, w], {mt['angle_deg']:.3g} deg",
        f"  health: {100 * h['flagged_fraction']:.3g} % of samples flagged ("
        + (", ".join(f"{k} {v}" for k, v in h["flag_counts"].items() if v) or "none")
        + f"); residual max |r| median {h['residual_median']:.3g}, p99 "
        f"{h['residual_p99']:.3g}, max {h['residual_max']:.3g}",
    ]
    return lines


def _offset_text(off: dict[str, Any]) -> str:
    est = off["estimate_s"]
    text = ("no estimate" if est is None else f"{est * 1e3:+.3f} ms by cross-correlation "
            f"(confidence {100 * off['confidence']:.0f} %)")
    text += (f"; applied {off['applied_s'] * 1e3:+.3f} ms"
             f" ({'the estimate' if off['source'] == 'estimate' else 'decoder.imu_offset_ms'})")
    if off["sim_true_s"] is not None:
        text += f"; the simulator's true offset {off['sim_true_s'] * 1e3:+.3f} ms"
    return text


def default_output(path: Path) -> Path:
    """REC.report/ beside the recording (sixaxis-...Z.mcap -> sixaxis-...Z.report/)."""
    return path.with_suffix(".report")


def run_report(path: Path, out_dir: Path | None = None, *, preset: str | None = None,
               plots: bool = True, quiet: bool = False, out: TextIO = sys.stdout,
               err: TextIO = sys.stderr) -> int:
    """The `sixaxis report` command: build, write, print. Exit code 0, or 1 with one line
    on `err` for a recording it cannot use."""
    from lab.plots import PlotsUnavailable
    from lab.progress import Progress

    target = out_dir or default_output(path)
    bar = Progress("report", total=STEPS + (1 if plots else 0), unit="steps", stream=err,
                   enabled=not quiet)
    try:
        report = build(path, preset=preset, progress=bar.update)
        if target.exists() and not target.is_dir():
            raise LabInputError(f"{target}: exists and is not a folder (-o DIR)")
        written: list[Path] = []
        note = None
        if plots:
            try:
                from lab.figures import write_all

                written = write_all(report, target)
            except PlotsUnavailable as exc:
                note = str(exc)
            bar.update(STEPS + 1)
        else:
            note = "plots skipped: --no-plots"
        report.data["plots"] = {"files": [p.name for p in written], "skipped": note}
        if note:
            report.lines.append(f"  {note}")
        else:
            report.lines.append(f"  plots: {', '.join(p.name for p in written)}")
        files = report.write(target)
    except LabInputError as exc:
        bar.close()
        print(f"sixaxis report: {exc}", file=err)
        return 2  # bad input, as for every lab tool (1: a failure while writing)
    except OSError as exc:
        bar.close()
        print(f"sixaxis report: {target}: cannot write: {exc.strerror or exc}", file=err)
        return 1
    bar.close()
    print("\n".join(report.lines), file=out)
    print(f"  written: {', '.join(str(p) for p in [*files, *written])}", file=out)
    return 0
