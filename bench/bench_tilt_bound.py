"""How good can the tilt be at all? A lower bound for each scenario and reference IMU.

Issue 7's tilt target (<= 0.2 deg RMS) is met with the WT901 and the table3-dph gyro but
missed with the literal `table3` reading (a bias random walk of 0.1 deg/s per sqrt(s)):
wave buoy 1.69 deg, vehicle 0.28 deg (BENCHMARKS.md). Is that the filter or the gyro?
This script answers with the best tilt any estimator can reach from the same sensors
when the horizontal motion is a Gaussian process (it cannot know that the scenario's
motion is a sum of sinusoids), per horizontal axis, to first order in the tilt error:

- gyro: rate + bias (random walk, q_b) + white noise (N_g): as a measurement of the
  tilt angle, noise PSD (q_b^2 / w^2 + N_g) / w^2;
- the sensor's own angular acceleration alpha_b: white noise N_a, as a tilt
  measurement N_a / w^4;
- the gravity condition (the ground-frame acceleration R f + g is the motion): a tilt
  error reads as g x tilt of horizontal acceleration, so the tilt is measured with the
  noise (S_ah(w) + N_f + q_c^2) / g^2: the horizontal motion's acceleration spectrum,
  the specific force's white noise and the filter's mean-velocity random walk q_c
  (which lets a slow drift of the mean velocity, a current or a manoeuvre, stand
  against a tilt; 0 gives the bound without it).

The motion's spectrum S_ah is the fused filter's own model class: each of the
scenario's sinusoidal terms (per horizontal axis, amplitude A at f) becomes a band of
the order-3 motion model (poles at w0 and a pair of damping zeta at w0,
decoder/fused_kernel.py `_companion`) whose acceleration variance is A^2 / 2, the
term's. zeta sets how predictable the motion is: 0 is a sinusoid (a line, perfectly
predictable), the filter's presets use 0.3 (two-band presets) and 0.5 (default).

Two figures per case:
- "smoother": the non-causal bound, sigma^2 = (1/pi) int dw / sum_k 1 / S_k(w) (the
  Wiener smoother of independent measurements of one signal with a flat prior: what a
  Rauch-Tung-Striebel smoother on the same model reaches in steady state);
- "filter": the causal one, the steady-state Kalman filter of the same model (gyro and
  gravity condition, alpha_b left out: it only matters above the motion's band, where
  the gyro is better) at 200 Hz, from the discrete Riccati equation.

Both are per axis; the tilt (the angle between true and estimated vertical) has RMS
sqrt(sigma_y^2 + sigma_z^2). They are lower bounds for the fused filter only as far as
its model holds (first order, the motion as that process, the noise figures below); a
filter that knows the scenario is a few sinusoids could do better.

    .venv/bin/python bench/bench_tilt_bound.py
    .venv/bin/python bench/bench_tilt_bound.py --zeta 0.3 --walk 0,0.01 --imu table3
"""

from __future__ import annotations

import argparse
import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from scipy import linalg

import decoder
from config.presets import load_model
from daq.charge_amp import ChargeAmpParams
from decoder.simulate import SCENARIOS, Scenario
from imu.sim import ImuErrorModel

F64 = npt.NDArray[np.float64]
G = 9.80665
RATE = 1000.0  # force samples per second (the bench_attitude runs)
IMU_RATE = 200.0
NOISE_V = 0.0002  # amplifier noise, V RMS (bench_attitude's default)

# The fused filter's tilt RMS in the 590-600 s window (BENCHMARKS.md, bench_attitude.py
# at 600 s, seed 1), to set beside the bounds
MEASURED_DEG: dict[tuple[str, str], float] = {
    ("wave-buoy", "table3"): 1.69, ("wave-buoy", "table3-dph"): 0.0557,
    ("wave-buoy", "wt901"): 0.0723,
    ("vehicle", "table3"): 0.28, ("vehicle", "table3-dph"): 0.036,
    ("vehicle", "wt901"): 0.050,
}


@dataclass(frozen=True)
class Noise:
    """White-noise intensities (two-sided PSD) and the bias walk, SI units."""

    gyro: float  # rad^2/s (N_g)
    bias_walk: float  # rad/s per sqrt(s) (q_b)
    force: float  # (m/s^2)^2 / Hz of the specific force, per axis (N_f)
    alpha: float  # (rad/s^2)^2 / Hz of alpha_b, per axis (N_a)


def sensor_noise(imu: str) -> Noise:
    """The simulated sensors' noise: the IMU preset's white noise (+ quantisation) and
    bias walk, and the decoded f and alpha_b noise from 0.2 mV on each branch through the
    decode matrix's rows (both linear in the forces)."""
    m = ImuErrorModel.preset(imu)
    gyro_var = (m.gyro_noise_dps**2 + m.gyro_resolution_dps**2 / 12.0) * (math.pi / 180) ** 2
    noise_n = NOISE_V / ChargeAmpParams().v_per_n
    dec = decoder.StreamDecoder(load_model("paper-sim"), RATE, attitude="integrate")
    rows = dec._map[:6]  # F_a / m and alpha_b per N of each branch force
    w2 = np.sum(rows**2, axis=1)
    f_var = noise_n**2 * float(np.mean(w2[:3]))
    a_var = noise_n**2 * float(np.mean(w2[3:6]))
    return Noise(gyro=gyro_var / IMU_RATE, bias_walk=math.radians(m.gyro_bias_walk_dps()),
                 force=f_var / RATE, alpha=a_var / RATE)


def horizontal_terms(sc: Scenario, axis: int) -> list[tuple[float, float]]:
    """(angular frequency, acceleration amplitude) of the scenario's terms along ground
    axis `axis` (1: y0, 2: z0; x0 is vertical), one per frequency."""
    out: dict[float, float] = {}
    terms = [(sc.frequency_hz, sc.acc_amplitude)] + [
        (c.frequency_hz, c.acc_amplitude) for c in sc.components]
    for f, amp in terms:
        if f > 0 and amp[axis] != 0.0:
            w = 2.0 * math.pi * f
            out[w] = math.hypot(out.get(w, 0.0), amp[axis])  # unknown phases: powers add
    return sorted(out.items())


def band_poly(w0: float, zeta: float) -> F64:
    """Coefficients [c0, c1, c2] of (s + w0)(s^2 + 2 zeta w0 s + w0^2) (the filter's
    order-3 motion model, decoder/fused_kernel.py `_companion`)."""
    return np.array([w0**3, w0 * w0 * (1.0 + 2.0 * zeta), w0 * (1.0 + 2.0 * zeta)])


def band_psd(w: F64, w0: float, zeta: float, acc_var: float) -> F64:
    """Acceleration PSD (two-sided) of displacement = white / poly(s), scaled so that its
    variance is acc_var: q w^4 / |poly(i w)|^2."""
    c0, c1, c2 = band_poly(w0, zeta)
    s = 1j * w
    shape = w**4 / np.abs(s**3 + c2 * s**2 + c1 * s + c0) ** 2
    grid = np.geomspace(w0 * 1e-4, w0 * 1e4, 200_001)
    sg = 1j * grid
    var1 = np.trapezoid(grid**4 / np.abs(sg**3 + c2 * sg**2 + c1 * sg + c0) ** 2,
                        grid) / math.pi
    out: F64 = shape * acc_var / var1
    return out


def smoother_sigma(terms: list[tuple[float, float]], noise: Noise, zeta: float,
                   walk: float, gyro: bool) -> float:
    """Non-causal bound (rad) for one axis: (1/pi) int_0^inf dw / sum 1/S_k."""
    w = np.geomspace(1e-6, 1e5, 400_001)
    s_grav = np.full_like(w, noise.force + walk**2)
    for w0, amp in terms:
        s_grav += band_psd(w, w0, zeta, 0.5 * amp * amp)
    inv = G * G / s_grav + w**4 / noise.alpha
    if gyro:
        inv = inv + w**2 / (noise.bias_walk**2 / w**2 + noise.gyro)
    return math.sqrt(float(np.trapezoid(1.0 / inv, w)) / math.pi)


@dataclass(frozen=True)
class StateModel:
    """The discrete model of one axis (filter_sigma's docstring): x' = f x + w (cov qd),
    y = h x + v (cov r), and a prior p0 (diffuse on theta, omega, b; stationary bands)."""

    f: F64
    qd: F64
    h: F64
    r: F64
    p0: F64


def state_model(terms: list[tuple[float, float]], noise: Noise, zeta: float,
                walk: float, dt: float) -> StateModel:
    """x = [theta, omega, b, (d, v, a) per band]: the tilt error predicted with alpha_b
    (theta'' = white N_a), the gyro bias b' = white q_b^2, each band's displacement =
    white / poly(s); measured every dt (the IMU's samples): the gyro, omega + b + white
    N_g, and the gravity condition, g theta + sum a_k + white (N_f + q_c^2) (both
    continuous measurements averaged over dt: variance / dt)."""
    nb = len(terms)
    n = 3 + 3 * nb
    a = np.zeros((n, n))
    qc = np.zeros((n, n))
    p0 = np.zeros((n, n))
    a[0, 1] = 1.0
    qc[1, 1] = noise.alpha
    qc[2, 2] = noise.bias_walk**2
    p0[0, 0] = p0[1, 1] = p0[2, 2] = 1.0  # rad, rad/s: diffuse against any figure here
    h = np.zeros((2, n))
    h[0, 1] = h[0, 2] = 1.0
    h[1, 0] = G
    for k, (w0, amp) in enumerate(terms):
        i = 3 + 3 * k
        c0, c1, c2 = band_poly(w0, zeta)
        a[i, i + 1] = 1.0
        a[i + 1, i + 2] = 1.0
        a[i + 2, i:i + 3] = (-c0, -c1, -c2)
        # the intensity that gives the band's acceleration variance A^2 / 2: the
        # stationary covariance of the band for unit intensity, then scaled
        unit = np.zeros((3, 3))
        unit[2, 2] = 1.0
        cov = linalg.solve_continuous_lyapunov(a[i:i + 3, i:i + 3], -unit)
        scale = 0.5 * amp * amp / cov[2, 2]
        qc[i + 2, i + 2] = scale
        p0[i:i + 3, i:i + 3] = cov * scale
        h[1, i + 2] = 1.0
    # Van Loan: the discrete transition and process noise of (a, qc) over dt
    m = np.zeros((2 * n, 2 * n))
    m[:n, :n] = -a
    m[:n, n:] = qc
    m[n:, n:] = a.T
    e = linalg.expm(m * dt)
    f = e[n:, n:].T
    qd = f @ e[:n, n:]
    qd = 0.5 * (qd + qd.T)
    r = np.diag([noise.gyro / dt, (noise.force + walk**2) / dt])
    return StateModel(f, qd, h, r, p0)


def _update(p_pred: F64, h: F64, r: F64) -> F64:
    s = h @ p_pred @ h.T + r
    out: F64 = p_pred - p_pred @ h.T @ np.linalg.solve(s, h @ p_pred)
    return out


def filter_sigma(terms: list[tuple[float, float]], noise: Noise, zeta: float,
                 walk: float, dt: float = 1.0 / IMU_RATE) -> float:
    """Causal bound (rad) for one axis: the tilt sigma of the steady-state Kalman filter of
    `state_model`, from the discrete Riccati equation."""
    sm = state_model(terms, noise, zeta, walk, dt)
    p_pred = linalg.solve_discrete_are(sm.f.T, sm.h.T, sm.qd, sm.r)
    return math.sqrt(float(_update(p_pred, sm.h, sm.r)[0, 0]))


def rts_sigmas(terms: list[tuple[float, float]], noise: Noise, zeta: float, walk: float,
               seconds: float, dt: float) -> tuple[F64, F64]:
    """Tilt sigma (rad) at every step of `seconds` of the same model, from the prior p0:
    the Kalman filter's and the Rauch-Tung-Striebel smoother's (covariances only: they do
    not depend on the data). A check of the frequency-domain bound: in the middle of a
    long record the smoother's sigma is that bound."""
    sm = state_model(terms, noise, zeta, walk, dt)
    n = round(seconds / dt)
    p_pred = sm.p0
    preds = []
    filts = []
    for _ in range(n):
        p = _update(p_pred, sm.h, sm.r)
        preds.append(p_pred)
        filts.append(p)
        p_pred = sm.f @ p @ sm.f.T + sm.qd
    fwd = np.sqrt(np.array([p[0, 0] for p in filts]))
    ps = filts[-1]
    back = np.empty(n)
    back[-1] = ps[0, 0]
    for k in range(n - 2, -1, -1):
        c = filts[k] @ sm.f.T @ np.linalg.inv(preds[k + 1])
        ps = filts[k] + c @ (ps - preds[k + 1]) @ c.T
        back[k] = ps[0, 0]
    return fwd, np.sqrt(back)


def tilt_deg(sc: Scenario, fn: object, *args: object) -> float:
    """RMS tilt (deg) over both horizontal axes: sqrt(sigma_y^2 + sigma_z^2)."""
    var = 0.0
    for axis in (1, 2):
        s = fn(horizontal_terms(sc, axis), *args)  # type: ignore[operator]
        var += s * s
    return math.degrees(math.sqrt(var))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenarios", default="wave-buoy,vehicle")
    ap.add_argument("--imu", default="table3,table3-dph,wt901")
    ap.add_argument("--zeta", default="0.01,0.1,0.3,0.5",
                    help="damping of the motion model's bands (comma-separated)")
    ap.add_argument("--walk", default="0.01",
                    help="mean-velocity random walk q_c, m/s per sqrt(s) (the filter's: 0.01)")
    args = ap.parse_args()
    zetas = [float(z) for z in args.zeta.split(",")]
    walks = [float(q) for q in args.walk.split(",")]
    print("Lower bounds of the tilt RMS (deg), per scenario and IMU: smoother (non-causal) / "
          "filter (causal, steady state); the fused filter's tilt RMS in 590-600 s beside "
          "them (BENCHMARKS.md)\n")
    print("| scenario | IMU | motion damping | mean-velocity walk | smoother | filter | "
          "fused filter, measured | measured / filter bound |")
    print("|---|---|---:|---:|---:|---:|---:|---:|")
    for name in args.scenarios.split(","):
        sc = SCENARIOS[name]
        for imu in args.imu.split(","):
            noise = sensor_noise(imu)
            for zeta in zetas:
                for walk in walks:
                    sm = tilt_deg(sc, smoother_sigma, noise, zeta, walk, True)
                    kf = tilt_deg(sc, filter_sigma, noise, zeta, walk)
                    meas = MEASURED_DEG.get((name, imu))
                    ms = f"{meas:.3g}" if meas is not None else ""
                    ratio = f"{meas / kf:.1f}" if meas is not None else ""
                    print(f"| {name} | {imu} | {zeta:g} | {walk:g} | {sm:.3g} | {kf:.3g} | "
                          f"{ms} | {ratio} |")


if __name__ == "__main__":
    main()
