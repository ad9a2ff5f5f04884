"""The fused filter's accuracy at several sample rates with the same update interval in time
(AttitudeConfig.update_hz), without and with the reference IMU (a script, not a test).

    .venv/bin/python bench/bench_update_interval.py --rates 1000 20000 200000 --seconds 60

The same motion (decoder.simulate.MotionStream of --scenario, sampled at each rate) through
decoder.forward_forces, plus white force noise: by default the sim:// DAQ's per-sample
noise (--noise V RMS at the amplifier output, the same at every rate, so a higher rate
has a lower noise density), with --same-density scaled by sqrt(rate / 1 kHz) (the same
noise per unit bandwidth as at 1 kHz: only the sampling differs). The IMU: imu.sim at
200 Hz on the same motion (same seed at every rate). Streamed through StreamDecoder in
blocks of 0.1 s, so 200 kHz fits in memory; the errors are taken on the 1 kHz grid of
sample times (every rate / 1000-th sample), the same instants at every rate.
Figures: da per ground axis (eq. 39) in the last 10 s, tilt and yaw error (RMS / max)
after the first 5 s, and the filter's own tilt sigma (RMS).
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time
from pathlib import Path

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402
import numpy.typing as npt  # noqa: E402

import decoder  # noqa: E402
from config.presets import load_model  # noqa: E402
from daq.charge_amp import ChargeAmpParams  # noqa: E402
from decoder.attitude import AttitudeConfig  # noqa: E402
from decoder.metrics import attitude_error  # noqa: E402
from decoder.simulate import SCENARIOS, MotionStream  # noqa: E402
from imu.sim import ImuErrorModel, ImuSimulator  # noqa: E402

F64 = npt.NDArray[np.float64]
GRID_HZ = 1000.0  # errors are compared on this grid of sample times
IMU_RATE = 200.0


def run(scenario: str, rate: float, seconds: float, noise_v: float, same_density: bool,
        imu_model: str | None, seed: int, update_hz: float,
        update_every: int | None = None) -> dict[str, float]:
    """Streams `seconds` of `scenario` at `rate` through the fused decoder; the figures."""
    model = load_model("paper-sim")
    step = round(rate / GRID_HZ)
    if abs(step * GRID_HZ - rate) > 1e-9 * rate:
        raise SystemExit(f"--rates: {rate:g} is not a multiple of {GRID_HZ:g} Hz")
    noise_n = noise_v / ChargeAmpParams().v_per_n
    if same_density:
        noise_n *= math.sqrt(rate / GRID_HZ)
    cfg = AttitudeConfig.for_imu(imu_model or "table3", update_hz=update_hz,
                                 update_every=update_every)
    dec = decoder.StreamDecoder(model, rate, attitude="fused", attitude_config=cfg)
    imu = None
    if imu_model is not None:
        mi = MotionStream(SCENARIOS[scenario], IMU_RATE).next(round(seconds * IMU_RATE))
        out = ImuSimulator(IMU_RATE, ImuErrorModel.preset(imu_model), seed=seed).apply(mi)
        imu = (out.t, out.gyro, out.acc, out.mag)
    stream = MotionStream(SCENARIOS[scenario], rate)
    rng = np.random.default_rng(seed)
    n_total = round(seconds * rate)
    block = round(0.1 * rate)
    truth_q, truth_a = [], []
    est_q, est_a, est_sig = [], [], []
    cpu = 0.0

    def keep(res: decoder.DecodeResult) -> None:
        first = (-res.start) % step  # the first grid sample in this result
        est_q.append(res.quat[first::step])
        est_a.append(res.acc[first::step])
        est_sig.append(res.attitude_sigma[first::step])

    for i in range(0, n_total, block):
        m = stream.next(min(block, n_total - i))
        truth_q.append(m.quat[(-i) % step::step])
        truth_a.append(m.acc[(-i) % step::step])
        f = decoder.forward_forces(model, m.acc, m.eps, m.quat)
        f += rng.normal(0.0, noise_n, f.shape)
        part = None
        if imu is not None:
            t0, t1 = i / rate, (i + len(m)) / rate
            sel = slice(int(np.searchsorted(imu[0], t0, "left")),
                        int(np.searchsorted(imu[0], t1, "left")))
            part = decoder.ImuInput(imu[0][sel], imu[1][sel], imu[2][sel], imu[3][sel])
        c0 = time.process_time()
        res = dec.push(f, imu=part)
        cpu += time.process_time() - c0
        keep(res)
    keep(dec.flush())
    q, a, sig = np.concatenate(est_q), np.concatenate(est_a), np.concatenate(est_sig)
    qt, at = np.concatenate(truth_q), np.concatenate(truth_a)
    assert q.shape == qt.shape, (q.shape, qt.shape)
    tilt, yaw = np.degrees(attitude_error(q, qt, model.g))
    after = slice(round(5 * GRID_HZ), None)
    last = slice(round((seconds - 10) * GRID_HZ), None)
    da = [decoder.error_percent(a[last, k:k + 1], at[last, k:k + 1]) for k in range(3)]

    def rms(x: F64) -> float:
        return math.sqrt(float(np.mean(np.square(x))))

    return {"da0": da[0], "da1": da[1], "da2": da[2],
            "tilt_rms": rms(tilt[after]), "tilt_max": float(tilt[after].max()),
            "yaw_rms": rms(yaw[after]), "yaw_max": float(yaw[after].max()),
            "sig_tilt": float(np.degrees(rms(sig[after, 0]))),
            "cpu_per_s": cpu / seconds, "noise_mn": noise_n * 1e3,
            "k": cfg.samples_per_update(rate)}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--rates", type=float, nargs="+", default=[1000.0, 20000.0, 200000.0])
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--scenario", default="paper-table1", choices=sorted(SCENARIOS))
    ap.add_argument("--noise", type=float, default=0.0002, help="amplifier noise, V RMS")
    ap.add_argument("--same-density", action="store_true",
                    help="scale the noise by sqrt(rate / 1 kHz): the same noise density")
    ap.add_argument("--imu", default="none,table3",
                    help="comma-separated: none (no IMU) and/or imu.sim error models")
    ap.add_argument("--update-hz", type=float, default=20.0)
    ap.add_argument("--update-every", type=int, default=None,
                    help="samples per update instead (the former interval: 50)")
    ap.add_argument("--seed", type=int, default=1)
    args = ap.parse_args()
    if args.seconds < 20:
        ap.error("--seconds: at least 20 (the errors are taken after 5 s, da on the last 10)")
    print(f"`.venv/bin/python bench/bench_update_interval.py --rates "
          f"{' '.join(f'{r:g}' for r in args.rates)} --seconds {args.seconds:g} --scenario "
          f"{args.scenario} --imu {args.imu}{' --same-density' if args.same_density else ''}"
          f"{f' --update-every {args.update_every}' if args.update_every else ''}"
          f"{f' --update-hz {args.update_hz:g}' if args.update_hz != 20 else ''}"
          f"{f' --seed {args.seed}' if args.seed != 1 else ''}`")
    print()
    print("| IMU | rate | samples / update | noise mN/branch | da x0 | da y0 | da z0 (last 10 s) "
          "| tilt RMS / max | tilt sigma | yaw RMS / max | decode CPU / s of data |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    warm = run(args.scenario, GRID_HZ, 20.0, args.noise, False, "table3", args.seed, 20.0)
    del warm  # compiles the kernels: the CPU column is then the decode's alone
    for kind in args.imu.split(","):
        imu_model = None if kind == "none" else kind
        for rate in args.rates:
            r = run(args.scenario, rate, args.seconds, args.noise, args.same_density,
                    imu_model, args.seed, args.update_hz, args.update_every)
            print(f"| {kind} | {rate:g} | {r['k']:g} | {r['noise_mn']:.3g} | {r['da0']:.3g} | "
                  f"{r['da1']:.3g} | {r['da2']:.3g} | {r['tilt_rms']:.3g} / {r['tilt_max']:.3g} "
                  f"| {r['sig_tilt']:.3g} | {r['yaw_rms']:.3g} / {r['yaw_max']:.3g} | "
                  f"{r['cpu_per_s'] * 1e3:.0f} ms |", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
