"""Attitude under noise: "integrate" vs "fused" (without and with the reference IMU), and
the x-io Fusion AHRS (imufusion) on the same IMU data, over long runs.

    .venv/bin/python bench/bench_attitude.py            # 600 s per scenario (a few minutes)
    .venv/bin/python bench/bench_attitude.py --seconds 120

Forces: decoder.forward_forces of the scenario (1 kHz) plus the white noise the simulated
DAQ adds (0.2 mV RMS at the amplifier output through the default charge-amplifier chain,
DC-coupled: daq.charge_amp). IMU: imu.sim.ImuSimulator at 200 Hz with the simulated
magnetometer and each error model of --imu: "table3" (the paper's Table 3, its zero
instability read as a bias random walk of 0.1 deg/s per sqrt(s)) and "wt901" (a WT901 /
MPU-9250 from its datasheets, imu.sim.ImuErrorModel.wt901); the fused filter is told the
matching spec (AttitudeConfig() / AttitudeConfig.wt901()). Figures per window: da per
ground axis (eq. 39 on the window), tilt and yaw error (RMS, max), the filter's own tilt
sigma (RMS over the window; compare with the tilt error), body-frame specific force and
eps_body (eq. 39, and RMS error in m/s^2, rad/s^2 against the noise floor the force noise
gives through the decode matrix). Throughput: StreamDecoder in blocks of 1000, median of
repeats, fused / integrate in the same run. Needs `pip install -e '.[bench]'` for the
imufusion baseline (skipped without it).
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

import decoder
from config.presets import load_model
from daq.charge_amp import ChargeAmpParams
from decoder import quaternion as quat_ops
from decoder.attitude import AttitudeConfig
from decoder.metrics import attitude_error
from decoder.simulate import SCENARIOS, Motion, MotionStream
from imu.sim import ImuErrorModel, ImuSimulator

F64 = npt.NDArray[np.float64]
RATE = 1000.0
IMU_RATE = 200.0
REST_S = 10.0  # IMU data at rest given to imufusion before the run (gyro offset calibration)


# the filter's model of each simulated IMU (what a user would take from its datasheet):
# AttitudeConfig.for_imu, as the decode service takes it from decoder.imu_model
FILTER_CONFIG: dict[str, Callable[[], AttitudeConfig]] = {
    name: (lambda name=name: AttitudeConfig.for_imu(name))  # type: ignore[misc]
    for name in ("table3", "table3-dph", "wt901")
}


@dataclass
class Case:
    motion: Motion
    forces: F64
    noise_n: float  # force noise per branch, N RMS
    imu: dict[str, tuple[F64, F64, F64, F64]]  # IMU model -> (t, gyro, acc, mag)
    # the same IMU (same seed: same turn-on biases) at rest before the run, for imufusion's
    # gyro offset calibration (its Bias algorithm needs a stationary period)
    imu_rest: dict[str, tuple[F64, F64, F64]]  # IMU model -> (gyro, acc, mag)


def make_case(name: str, seconds: float, noise_v: float, seed: int,
              imu_models: list[str]) -> Case:
    model = load_model("paper-sim")
    stream = MotionStream(SCENARIOS[name], RATE)
    n = round(seconds * RATE)
    parts = [stream.next(min(50_000, n - i)) for i in range(0, n, 50_000)]
    motion = Motion(*(np.concatenate([getattr(p, k) for p in parts])
                      for k in ("t", "acc", "eps", "quat", "body_rate")))
    forces = decoder.forward_forces(model, motion.acc, motion.eps, motion.quat)
    noise_n = noise_v / ChargeAmpParams().v_per_n  # volts -> newtons, as daq.sim
    forces = forces + np.random.default_rng(seed).normal(0.0, noise_n, forces.shape)
    step = round(RATE / IMU_RATE)
    sub = Motion(*(getattr(motion, k)[::step] for k in ("t", "acc", "eps", "quat", "body_rate")))
    imu = {}
    imu_rest = {}
    nr = round(REST_S * IMU_RATE)
    rest = Motion(np.arange(nr) / IMU_RATE, np.zeros((nr, 3)), np.zeros((nr, 3)),
                  np.tile([0.0, 0.0, 0.0, 1.0], (nr, 1)), np.zeros((nr, 3)))
    for kind in imu_models:
        out = ImuSimulator(IMU_RATE, ImuErrorModel.preset(kind), seed=seed).apply(sub)
        imu[kind] = (out.t, out.gyro, out.acc, out.mag)
        pre = ImuSimulator(IMU_RATE, ImuErrorModel.preset(kind), seed=seed).apply(rest)
        imu_rest[kind] = (pre.gyro, pre.acc, pre.mag)
    return Case(motion, forces, noise_n, imu, imu_rest)


# imufusion works in its own IMU frame (NWU: z up at rest); ours has gravity along +x0.
# IMU axes from pedestal axes: x = y_b, y = -z_b, z = -x_b (right-handed).
_TO_FUSION = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, -1.0], [-1.0, 0.0, 0.0]])


def fusion_tilt(case: Case, kind: str, use_mag: bool) -> F64 | None:
    """Tilt error (deg) of imufusion's AHRS at the IMU samples, or None if not installed.

    Settings as x-io's own advanced example (Python/imufusion, v1.3): gain 0.5,
    acceleration and magnetic rejection 10 deg, rejection timeout 5 s (AhrsSettings
    takes it in seconds, scaled by sample_rate internally), the IMU's gyro range, sample
    rate 200 Hz; the gyro through imufusion.Bias (its run-time gyro offset correction,
    active when stationary) first, fed REST_S s of the same IMU at rest before the run,
    whose mean gyro is subtracted as the offset (a power-on calibration; the fused
    decoder gets no such head start). The tilt is the angle between the true and the
    estimated up direction in the body frame (frame-agnostic)."""
    try:
        import imufusion
    except ImportError:
        return None
    imu_t, imu_gyro, imu_acc, imu_mag = case.imu[kind]
    ahrs = imufusion.Ahrs()
    settings = imufusion.AhrsSettings()
    settings.convention = imufusion.CONVENTION_NWU
    settings.gain = 0.5
    settings.gyroscope_range = ImuErrorModel.preset(kind).gyro_range_dps
    settings.acceleration_rejection = 10.0
    settings.magnetic_rejection = 10.0
    settings.sample_rate = IMU_RATE
    settings.rejection_timeout = 5.0  # seconds
    ahrs.set_settings(settings)
    bias = imufusion.Bias()
    bias_settings = imufusion.BiasSettings()
    bias_settings.sample_rate = IMU_RATE
    bias.set_settings(bias_settings)
    rest_gyro, rest_acc, rest_mag = case.imu_rest[kind]
    nr = len(rest_gyro)
    # power-on calibration: the mean gyro at rest is the offset (imufusion.Bias alone
    # cannot: its stationary threshold, 3 deg/s, is below the WT901's +-5 deg/s turn-on
    # bias); Bias then tracks what is left
    offset = np.degrees(rest_gyro.mean(axis=0))
    gyro = np.ascontiguousarray((np.degrees(np.vstack([rest_gyro, imu_gyro])) - offset)
                                @ _TO_FUSION.T)
    acc = np.ascontiguousarray(np.vstack([rest_acc, imu_acc]) / 9.80665 @ _TO_FUSION.T)
    mag = np.ascontiguousarray(np.vstack([rest_mag, imu_mag]) @ _TO_FUSION.T)
    n = len(imu_t)
    up_est = np.empty((n, 3))
    for i in range(nr + n):
        g_i = bias.update(gyro[i])
        if use_mag:
            ahrs.update(g_i, acc[i], mag[i])
        else:
            ahrs.update_no_magnetometer(g_i, acc[i])
        if i >= nr:
            w, x, y, z = ahrs.get_quaternion()
            # earth up (z) in the IMU frame: third row of R(q)
            up_est[i - nr] = (2 * (x * z - w * y), 2 * (y * z + w * x),
                              w * w - x * x - y * y + z * z)
    up_body = up_est @ _TO_FUSION  # back to pedestal axes
    step = round(RATE / IMU_RATE)
    q_true = case.motion.quat[::step][:n]
    up_true = quat_ops.rotate_inverse(q_true, np.tile([-1.0, 0.0, 0.0], (n, 1)))
    c = np.clip(np.einsum("ij,ij->i", up_body, up_true)
                / np.linalg.norm(up_body, axis=1), -1.0, 1.0)
    out: F64 = np.degrees(np.arccos(c))
    return out


def noise_floor(noise_n: float) -> tuple[float, float]:
    """Expected RMS (per component) of the body-frame specific force (m/s^2) and eps_body
    (rad/s^2) errors from white force noise `noise_n` N RMS per branch: through the
    decode matrix's rows (both outputs are linear in the forces)."""
    dec = decoder.StreamDecoder(load_model("paper-sim"), RATE, attitude="integrate")
    rows = dec._map[:6]  # F_a / m and alpha_b per N of each branch force
    w2 = np.sum(rows**2, axis=1)
    return (noise_n * math.sqrt(float(np.mean(w2[:3]))),
            noise_n * math.sqrt(float(np.mean(w2[3:6]))))


def rms(x: F64) -> float:
    return math.sqrt(float(np.mean(np.square(x))))


def windows(seconds: float) -> list[tuple[float, float]]:
    first = (50.0, 60.0) if seconds >= 70 else (max(seconds / 2 - 5, 0.0), seconds / 2 + 5)
    return [first, (seconds - 10.0, seconds)]


def parse_windows(text: str) -> list[tuple[float, float]]:
    """"50-60,590-600" -> [(50, 60), (590, 600)]."""
    out = []
    for part in text.split(","):
        a, _, b = part.partition("-")
        lo, hi = float(a), float(b)
        if not 0 <= lo < hi:
            raise ValueError(f"--windows: bad window {part!r} (want lo-hi, 0 <= lo < hi)")
        out.append((lo, hi))
    return out


START_S = (15.0, 60.0)  # the start window: the transient has peaked, the model is young


def start_row(name: str, label: str, r: decoder.DecodeResult, tilt: F64, acc_true: F64,
              seconds: float) -> str:
    """The start transient and the worst late window of one fused run: peak tilt in the
    first 60 s (and when), tilt RMS / sigma RMS over 0-15 s, 15-60 s and the whole run,
    the largest |error| / sigma ratio's 99th percentile over 15-60 s, the worst da z0
    over the aligned 10 s windows of the second half (300-600 s of a 600 s run) and da z0
    (eq. 39) over that whole half."""
    sig = np.degrees(r.attitude_sigma[:, 0])
    head = slice(0, round(min(60.0, seconds) * RATE))
    k = int(np.argmax(tilt[head]))
    cells = [f"{tilt[k]:.3g} at {k / RATE:.0f} s"]
    for a, b in ((0.0, START_S[0]), START_S, (0.0, seconds)):
        sl = slice(round(a * RATE), round(min(b, seconds) * RATE))
        cells.append(f"{rms(tilt[sl]):.3g} / {rms(sig[sl]):.3g}" if sl.stop > sl.start else "-")
    sl = slice(round(START_S[0] * RATE), round(min(START_S[1], seconds) * RATE))
    cells.append(f"{np.percentile(tilt[sl] / sig[sl], 99):.2g}" if sl.stop > sl.start else "-")
    worst = []
    for a in np.arange(seconds / 2, seconds - 9.999, 10.0):
        ws = slice(round(a * RATE), round((a + 10.0) * RATE))
        worst.append((decoder.error_percent(r.acc[ws, 2:3], acc_true[ws, 2:3]), a))
    w, at = max(worst) if worst else (math.nan, 0.0)
    cells.append(f"{w:.3g} at {at:g}-{at + 10:g} s")
    half = slice(round(seconds / 2 * RATE), round(seconds * RATE))
    cells.append(f"{decoder.error_percent(r.acc[half, 2:3], acc_true[half, 2:3]):.3g}")
    return f"| {name} | {label} | " + " | ".join(cells) + " |"


RUNS = ("integrate", "noimu", "imu", "imufusion")


def run_case(name: str, case: Case, seconds: float,
             wins: list[tuple[float, float]] | None = None,
             runs_wanted: tuple[str, ...] = RUNS
             ) -> tuple[list[str], list[str], list[str]]:
    """(attitude rows, body-frame rows, start rows) of the markdown tables."""
    model = load_model("paper-sim")
    m = case.motion
    sf_true = quat_ops.rotate_inverse(m.quat, m.acc - model.g)
    eb_true = quat_ops.rotate_inverse(m.quat, m.eps)
    rows: list[str] = []
    body: list[str] = []
    start: list[str] = []
    wins = wins if wins is not None else windows(seconds)
    runs: list[tuple[str, str, str | None]] = []
    if "integrate" in runs_wanted:
        runs.append(("integrate", "integrate", None))
    if "noimu" in runs_wanted:
        runs.append(("fused, no IMU", "fused", None))
    if "imu" in runs_wanted:
        runs += [(f"fused + {k} IMU (gyro, mag)", "fused", k) for k in case.imu]
    for label, att, kind in runs:
        imu_in = None
        cfg = None
        if kind is not None:
            imu_in = decoder.ImuInput(*case.imu[kind])
            cfg = FILTER_CONFIG[kind]()
        t0 = time.perf_counter()
        r = decoder.decode(model, case.forces, RATE, attitude=att, imu=imu_in,
                           attitude_config=cfg)
        dt = time.perf_counter() - t0
        tilt, yaw = np.degrees(attitude_error(r.quat, m.quat, model.g))
        if att == "fused":
            start.append(start_row(name, label, r, tilt, m.acc, seconds))
        for a, b in wins:
            sl = slice(round(a * RATE), round(b * RATE))
            da = [decoder.error_percent(r.acc[sl, i:i + 1], m.acc[sl, i:i + 1]) for i in range(3)]
            tw, yw = tilt[sl], yaw[sl]
            sig = sigy = "-"
            if att == "fused":
                sig = f"{np.degrees(rms(r.attitude_sigma[sl, 0])):.3g}"
                sigy = f"{np.degrees(rms(r.attitude_sigma[sl, 1])):.3g}"
            rows.append(
                f"| {name} | {label} | {a:g}-{b:g} s | {da[0]:.3g} | {da[1]:.3g} | {da[2]:.3g} | "
                f"{rms(tw):.3g} / {tw.max():.3g} | {sig} | {rms(yw):.3g} / {yw.max():.3g} | "
                f"{sigy} | {dt:.1f} s |")
            if label == "integrate":  # body-frame outputs do not depend on the attitude
                sf = decoder.error_percent(r.specific_force[sl], sf_true[sl])
                eb = decoder.error_percent(r.eps_body[sl], eb_true[sl])
                fl_f, fl_e = noise_floor(case.noise_n)
                rng_f = float(np.ptp(sf_true[sl], axis=0).min())
                rng_e = float(np.ptp(eb_true[sl], axis=0).min())
                ef = rms(r.specific_force[sl] - sf_true[sl])
                ee = rms(r.eps_body[sl] - eb_true[sl])
                body.append(
                    f"| {name} | {a:g}-{b:g} s | {sf:.2g} | {ef:.3g} | {fl_f:.3g} | {rng_f:.3g} "
                    f"| {eb:.2g} | {ee:.3g} | {fl_e:.3g} | {rng_e:.3g} |")
    for kind in (case.imu if "imufusion" in runs_wanted else {}):
        for use_mag in (False, True):
            ft = fusion_tilt(case, kind, use_mag)
            if ft is None:
                rows.append(f"| {name} | imufusion | - | (not installed: pip install -e "
                            "'.[bench]') | | | | | | | |")
                return rows, body, start
            for a, b in wins:
                sl = slice(round(a * IMU_RATE), round(b * IMU_RATE))
                tw = ft[sl]
                what = "gyro, acc, mag" if use_mag else "gyro, acc"
                rows.append(f"| {name} | imufusion AHRS, {kind} IMU ({what}) "
                            f"| {a:g}-{b:g} s | | | | {rms(tw):.3g} / {tw.max():.3g} | | | | |")
    return rows, body, start


def throughput(forces: F64, repeats: int) -> tuple[float, float]:
    """Median samples/s of integrate and fused in blocks of 1000 (same forces, same run)."""
    model = load_model("paper-sim")

    def once(att: str) -> float:
        dec = decoder.StreamDecoder(model, RATE, attitude=att)
        t0 = time.perf_counter()
        for i in range(0, len(forces), 1000):
            dec.push(forces[i:i + 1000])
        return time.perf_counter() - t0

    res = {}
    for att in ("integrate", "fused"):
        once(att)  # compile / warm caches
    times: dict[str, list[float]] = {"integrate": [], "fused": []}
    for _ in range(repeats):  # interleaved: both see the same machine load
        for att in ("integrate", "fused"):
            times[att].append(once(att))
    for att, ts in times.items():
        res[att] = len(forces) / float(np.median(ts))
    return res["integrate"], res["fused"]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--seconds", type=float, default=600.0)
    ap.add_argument("--noise", type=float, default=0.0002, help="amplifier noise, V RMS")
    ap.add_argument("--scenarios", default="paper-table1,wave-buoy,vehicle")
    ap.add_argument("--imu", default="table3,table3-dph,wt901",
                    help="simulated IMU error models (imu.sim.ImuErrorModel.preset)")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--repeats", type=int, default=5,
                    help="throughput repeats (median; 0: no throughput run)")
    ap.add_argument("--windows", default=None,
                    help="windows of the table, s, e.g. 50-60,590-600 (default: 50-60 and "
                         "the last 10 s)")
    ap.add_argument("--runs", default=",".join(RUNS),
                    help=f"which estimators to run, of {','.join(RUNS)} (imu: fused with "
                         "each --imu model)")
    args = ap.parse_args()
    runs_wanted = tuple(k for k in args.runs.split(",") if k)
    for k in runs_wanted:
        if k not in RUNS:
            ap.error(f"--runs: unknown run {k!r} (known: {', '.join(RUNS)})")
    try:
        wins = parse_windows(args.windows) if args.windows else windows(args.seconds)
    except ValueError as e:
        ap.error(str(e))
    imu_models = [k for k in args.imu.split(",") if k]
    for k in imu_models:
        if k not in FILTER_CONFIG:
            ap.error(f"--imu: unknown model {k!r} (known: {', '.join(FILTER_CONFIG)})")
    cmd = "bench/bench_attitude.py" + (f" --seconds {args.seconds:g}"
                                      if args.seconds != 600 else "")
    print(f"`.venv/bin/python {cmd}`")
    print()
    print(f"{args.seconds:g} s at 1 kHz per scenario, amplifier noise {args.noise * 1e3:g} mV RMS "
          f"({args.noise / ChargeAmpParams().v_per_n * 1e3:.2g} mN per branch), IMU at 200 Hz "
          f"({', '.join(imu_models)} errors + magnetometer); tilt/yaw in deg (RMS / max), "
          "sigma: the filter's own tilt / yaw 1-sigma (RMS over the window); da per ground axis "
          "in % (eq. 39 on the window)")
    print()
    print("| scenario | attitude | window | da x0 | da y0 | da z0 | tilt | tilt sigma | yaw | "
          "yaw sigma | decode |")
    print("|---|---|---|---:|---:|---:|---:|---:|---:|---:|---:|")
    first_forces = None
    body_rows: list[str] = []
    start_rows: list[str] = []
    for name in args.scenarios.split(","):
        case = make_case(name, args.seconds, args.noise, args.seed, imu_models)
        if first_forces is None:
            first_forces = case.forces[:60_000]
        rows, body, start = run_case(name, case, args.seconds, wins, runs_wanted)
        for row in rows:
            print(row, flush=True)
        body_rows += body
        start_rows += start
    if start_rows:
        print()
        print("Start transient and late worst case (fused runs): peak tilt in the first 60 s; "
              "tilt RMS / the filter's tilt sigma RMS, deg, over 0-15 s, 15-60 s and the "
              "whole run; the 99th percentile of tilt error / sigma over 15-60 s; the worst "
              "da z0 (%) over the aligned 10 s windows of the run's second half, and da z0 "
              "(eq. 39) over that whole half")
        print()
        print("| scenario | attitude | peak tilt (0-60 s) | 0-15 s | 15-60 s | whole run | "
              "p99 error/sigma 15-60 s | worst 10 s da z0 | da z0, 2nd half |")
        print("|---|---|---:|---:|---:|---:|---:|---:|---:|")
        for row in start_rows:
            print(row)
    print()
    print("Body-frame outputs (algebraic in the forces, the same for every attitude "
          "estimator): eq. 39 in %, RMS error per component, the noise floor (force noise "
          "through the decode matrix) and the smallest per-axis range of the reference in "
          "the window (eq. 39's denominator)")
    print()
    print("| scenario | window | f % | f RMS err m/s^2 | f floor | f range | eps % | "
          "eps RMS err rad/s^2 | eps floor | eps range |")
    print("|---|---|---:|---:|---:|---:|---:|---:|---:|---:|")
    for row in body_rows:
        print(row)
    if first_forces is not None and args.repeats > 0:
        si, sf = throughput(first_forces, args.repeats)
        print()
        print(f"Throughput, StreamDecoder in blocks of 1000 ({len(first_forces):,} samples, median "
              f"of {args.repeats}): integrate {si / 1e6:.2f} M samples/s, fused {sf / 1e6:.2f} M "
              f"samples/s (fused / integrate = {sf / si:.2f})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
