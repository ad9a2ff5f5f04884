"""Simulated pedestal motions (the virtual prototype's input), independent of the decoder.

A `Scenario` gives the ground-frame linear acceleration a(t) and angular acceleration
e(t) analytically, per axis i:

    a_i(t) = offset_i + A_i sin(2 pi f t + psi_i)              m/s^2
    e_i(t) = E_i cos(2 pi f t + phi_i)                         rad/s^2
    omega_i(t) = E_i / (2 pi f) (sin(2 pi f t + phi_i) - sin(phi_i))   (from rest)

The orientation R01 starts at identity (eq. 37) and follows q' = 1/2 [omega, 0] * q
(omega the ground-frame rate, known in closed form). `MotionStream` integrates it
per sample interval with classical RK4 on `substeps` sub-intervals (all intervals of
a call at once, vectorised), then chains the interval propagators sequentially, so
consecutive `next()` calls concatenate bit for bit to one long call. This solver
shares nothing with the decoder (which integrates body-frame rates from forces).
`simulate_reference` solves the same ODE with scipy's DOP853 at tight tolerances, as
a cross-check of `MotionStream`.

Built-in scenarios (`SCENARIOS`):
- "paper-table1": the paper's section 4 case. 5 Hz; A_i = 19.7 m/s^2 (1.97e4
  mm/s^2) on each axis with phases psi = (0, 2pi/3, 4pi/3); e of magnitude 517
  rad/s^2 along the fixed axis (1, -1, 1)/sqrt(3) (E_i = +-298.5 rad/s^2, phi = 0).
  With one frequency, a rotation that oscillates (zero mean rate, started from
  rest) needs phi_i in {0, pi}, i.e. a fixed axis; rate amplitude 16.5 rad/s, angle
  up to 1.05 rad. (Reading 517 as the per-axis amplitude instead, the paper's own
  method gives 0.068 % / 0.038 %, outside Table 1's order; with |e| = 517 it gives
  0.030 % / 0.013 %, Table 1 says 0.014 % / 0.013 %.) Note e is parallel to the
  axis, so R01 e = e: the e error is blind to orientation errors in this case.
- "sustained-rotation": 517 rad/s^2 per axis, e_i = 517 sin(2 pi 5 t + 2 pi i / 3): the
  rate keeps a mean of 16.5 (1, -0.5, -0.5) rad/s (|mean| 20 rad/s) plus a 5 Hz
  oscillation about a moving axis (non-commuting rotations: coning).
- "wave-buoy": a sum of sinusoids at 0.02-0.3 Hz: heave (x0) and orbital surge/sway of
  0.4-2 m, roll and pitch (ground rates about y0, z0) swinging over a few degrees (the
  sum within +-15 deg), a slow yaw oscillation about x0 (+-30 deg range).
- "vehicle": 0.7-3 Hz, 1-3 m/s^2 per term, roll/pitch within +-15 deg, yaw range 20
  deg at 0.7 Hz, rates under 200 deg/s.
- "jonswap": a random sea: heave (along -g, i.e. -x0) of a JONSWAP spectrum with
  Hs = 2 m, Tp = 8 s (gamma 3.3) as 64 random-phase components over 0.05-0.5 Hz, the
  orbital surge/sway that goes with it, and roll/pitch swinging a few degrees
  (`jonswap()` makes other seas; its `Scenario.description` states the true Hs).
- "rest": no motion (gravity only).

The last two are multi-frequency (`Scenario.components`), within the ranges of a
WitMotion WT901 (+-2000 deg/s, +-16 g) and of the paper's Table-3 IMU (+-300 deg/s, +-6 g).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
import numpy.typing as npt

from decoder import quaternion as quat_ops

F64 = npt.NDArray[np.float64]

PAPER_ACC_AMPLITUDE = 19.7  # m/s^2 (1.97e4 mm/s^2)
PAPER_EPS_AMPLITUDE = 517.0  # rad/s^2
PAPER_FREQUENCY = 5.0  # Hz
_E_AXIS = PAPER_EPS_AMPLITUDE / math.sqrt(3.0)  # per axis: |e| = 517 rad/s^2 on a fixed axis


Triple = tuple[float, float, float]


@dataclass(frozen=True)
class Component:
    """One more sinusoidal term of a Scenario, with its own frequency (same formulas)."""

    frequency_hz: float
    acc_amplitude: Triple = (0.0, 0.0, 0.0)  # A_i, m/s^2
    acc_phase: Triple = (0.0, 0.0, 0.0)  # psi_i, rad
    eps_amplitude: Triple = (0.0, 0.0, 0.0)  # E_i, rad/s^2
    eps_phase: Triple = (0.0, 0.0, 0.0)  # phi_i, rad


@dataclass(frozen=True)
class Scenario:
    """Analytic pedestal motion (see the module docstring for the formulas).

    The motion is the sum of the base term (frequency_hz, acc_*, eps_*) and of the
    `components` (each its own frequency); without components the arithmetic is that of
    the single-frequency form exactly.
    """

    name: str
    description: str
    frequency_hz: float
    acc_amplitude: Triple  # A_i, m/s^2
    acc_phase: Triple  # psi_i, rad
    eps_amplitude: Triple  # E_i, rad/s^2
    eps_phase: Triple  # phi_i, rad
    acc_offset: Triple = (0.0, 0.0, 0.0)  # m/s^2
    start_s: float = 0.0  # the pedestal rests until then; the motion's t = 0 is start_s
    ramp_s: float = 0.0  # raised-cosine onset of the amplitudes over this long; 0 = a step
    components: tuple[Component, ...] = ()  # further sinusoids (multi-frequency motions)

    def __post_init__(self) -> None:
        for c in self.components:
            if not (math.isfinite(c.frequency_hz) and c.frequency_hz > 0):
                raise ValueError(f"component frequency must be > 0, got {c.frequency_hz!r}")

    def delayed(self, rest_s: float) -> Scenario:
        """The same motion after `rest_s` seconds at rest (so a tare at rest can be taken),
        ramped in over one period: a step in e between two samples is ambiguous by up to
        h * step in the integral of e, a permanent rate error no decoder can avoid."""
        if not (math.isfinite(rest_s) and rest_s >= 0.0):
            raise ValueError(f"rest_s must be a finite number >= 0, got {rest_s!r}")
        if rest_s == 0.0:
            return self
        ramp = 1.0 / self.frequency_hz if self.frequency_hz > 0 else 0.0
        if self.components:  # over the slowest period; no term at half its frequency
            f_min = min([c.frequency_hz for c in self.components]
                        + ([self.frequency_hz] if self.frequency_hz > 0 else []))
            ramp = 1.0 / f_min
            for c in self.components:
                if abs(c.frequency_hz - 0.5 * f_min) < 1e-9 * f_min:
                    raise ValueError("delayed(): a component at half the slowest frequency")
        return replace(self, start_s=self.start_s + float(rest_s), ramp_s=ramp)

    def _omega(self) -> float:
        return 2.0 * math.pi * self.frequency_hz

    def _local(self, t: F64) -> tuple[F64, F64]:
        """(time since the motion started (N, 1), onset envelope in [0, 1] (N, 1))."""
        tt = np.asarray(t, float)[:, None] - self.start_s
        env = (tt >= 0.0).astype(float)
        if self.ramp_s > 0.0:
            r = np.clip(tt / self.ramp_s, 0.0, 1.0)
            env = 0.5 * (1.0 - np.cos(math.pi * r))
        return tt, env

    def acc(self, t: F64) -> F64:
        """a(t) (N, 3), ground frame, m/s^2, for times t (N,) s."""
        tt, env = self._local(t)
        amp, ph = np.array(self.acc_amplitude), np.array(self.acc_phase)
        out: F64 = env * (np.array(self.acc_offset) + amp * np.sin(self._omega() * tt + ph))
        for c in self.components:
            w = 2.0 * math.pi * c.frequency_hz
            out = out + env * (np.array(c.acc_amplitude) * np.sin(w * tt + np.array(c.acc_phase)))
        return out

    def eps(self, t: F64) -> F64:
        """e(t) (N, 3), ground frame, rad/s^2."""
        tt, env = self._local(t)
        amp, ph = np.array(self.eps_amplitude), np.array(self.eps_phase)
        out: F64 = env * amp * np.cos(self._omega() * tt + ph)
        for c in self.components:
            if not any(c.eps_amplitude):  # adds exact zeros: skipped (a random sea's terms)
                continue
            w = 2.0 * math.pi * c.frequency_hz
            out = out + env * np.array(c.eps_amplitude) * np.cos(w * tt + np.array(c.eps_phase))
        return out

    def rate(self, t: F64) -> F64:
        """omega(t) (N, 3) = integral of e from rest at the start, ground frame, rad/s."""
        out = self._rate_term(t, self._omega(), np.array(self.eps_amplitude),
                              np.array(self.eps_phase))
        for c in self.components:
            if not any(c.eps_amplitude):  # a purely linear term (most of a random sea)
                continue
            out = out + self._rate_term(t, 2.0 * math.pi * c.frequency_hz,
                                        np.array(c.eps_amplitude), np.array(c.eps_phase))
        return out

    def _rate_term(self, t: F64, w: float, amp: F64, ph: F64) -> F64:
        """The rate of one term E cos(w t + phi) of e, from rest at the start."""
        tt, _ = self._local(t)
        if w == 0.0:  # constant e (only the step form: delayed() ramps periodic motions)
            out: F64 = (tt >= 0.0) * amp * np.cos(ph) * tt
            return out
        if self.ramp_s == 0.0:
            out = (tt >= 0.0) * amp / w * (np.sin(w * tt + ph) - np.sin(ph))
            return out
        # Integral of 1/2 (1 - cos(p u)) cos(w u + ph) du, p = pi / T, over the ramp
        # (cos(p u) cos(w u + ph) = 1/2 [cos((w + p) u + ph) + cos((w - p) u + ph)]);
        # delayed() sets T to one period, so w - p = w / 2 is never 0.
        big_t = self.ramp_s
        p = math.pi / big_t

        def ramp_integral(u: F64) -> F64:
            def prim(k: float) -> F64:
                return np.asarray((np.sin(k * u + ph) - np.sin(ph)) / k)
            return np.asarray(0.5 * prim(w) - 0.25 * (prim(w + p) + prim(w - p)))

        u = np.clip(tt, 0.0, big_t)
        out = amp * ramp_integral(u)
        after = tt > big_t
        out = out + after * amp / w * (np.sin(w * np.maximum(tt, big_t) + ph)
                                       - np.sin(w * big_t + ph))
        return np.asarray(out)

    def rate_bound(self) -> float:
        """An upper bound of |omega(t)| for t in one period, rad/s (for step sizes)."""
        w = self._omega()
        amp = np.abs(np.array(self.eps_amplitude))
        out = float(np.linalg.norm(2.0 * amp / w)) if w > 0 else float(np.linalg.norm(amp))
        for c in self.components:
            out += float(np.linalg.norm(2.0 * np.abs(np.array(c.eps_amplitude))
                                        / (2.0 * math.pi * c.frequency_hz)))
        return out


def _orbit(f_hz: float, metres: float) -> Triple:
    """Acceleration amplitudes (heave x0, surge y0, sway z0) of a wave orbit of `metres`
    displacement amplitude (sway half of it)."""
    a = metres * (2.0 * math.pi * f_hz) ** 2
    return (a, a, 0.5 * a)


def _swing(f_hz: float, deg1: float, deg2: float) -> tuple[float, float]:
    """Angular-acceleration amplitudes whose angles (from rest) swing over deg1, deg2
    degrees peak to peak: 2 E / w^2 = angle range."""
    w = 2.0 * math.pi * f_hz
    return (0.5 * math.radians(deg1) * w * w, 0.5 * math.radians(deg2) * w * w)


def jonswap_spectrum(f: F64, hs_m: float, tp_s: float, gamma: float = 3.3) -> F64:
    """The JONSWAP heave spectrum S(f) in m^2/Hz, scaled so that 4 sqrt(m0) = hs_m over
    f > 0 (numerically, on a fine grid to 10 / tp_s)."""
    def shape(x: F64) -> F64:
        x = np.asarray(x, float)
        fp = 1.0 / tp_s
        sigma = np.where(x <= fp, 0.07, 0.09)
        with np.errstate(divide="ignore", over="ignore", invalid="ignore"):
            r = np.exp(-((x - fp) ** 2) / (2.0 * sigma**2 * fp**2))
            out = x**-5.0 * np.exp(-1.25 * (fp / x) ** 4) * gamma**r
        return np.asarray(np.where(x > 0, out, 0.0))

    grid = np.linspace(1e-4, 10.0 / tp_s, 200_001)
    m0 = float(np.sum(shape(grid)) * (grid[1] - grid[0]))
    return np.asarray(shape(f) * (hs_m / 4.0) ** 2 / m0)


def jonswap(hs_m: float = 2.0, tp_s: float = 8.0, seed: int = 1, n: int = 64,
            band_hz: tuple[float, float] = (0.05, 0.5), gamma: float = 3.3,
            tilt_deg: float = 10.0) -> Scenario:
    """A random sea of significant wave height `hs_m` (4 sqrt(m0) of the heave).

    Heave: `n` components over `band_hz`, one per equal bin at a random frequency within
    it, amplitude sqrt(2 S(f) df) of `jonswap_spectrum`, random phase; the amplitudes are
    then scaled so that 4 sqrt(sum a^2 / 2) is exactly `hs_m` (the truth of the discrete
    sea; a long record's 4 std(heave) converges to it). Heave is up, along -g (g is
    (9.80665, 0, 0): x0 points down). A floating buoy also moves on the wave orbit:
    surge along y0 (the same amplitude, in quadrature: deep water) and a third of it as
    sway along z0. Roll and pitch (ground rates about y0, z0) swing over `tilt_deg`
    peak to peak in 4 terms near the peak; their phases are 0 or pi, so the rate has
    no mean (not phase-locked to the wave slope: the buoy's tilt is what the attitude
    filter has to take out, not a signal here).
    """
    if not (hs_m > 0 and tp_s > 0 and n >= 1 and 0 < band_hz[0] < band_hz[1]):
        raise ValueError(f"jonswap: expected hs_m > 0, tp_s > 0, n >= 1 and a band "
                         f"0 < f1 < f2, got {hs_m}, {tp_s}, {n}, {band_hz}")
    rng = np.random.default_rng(seed)
    edges = np.linspace(band_hz[0], band_hz[1], n + 1)
    freqs = edges[:-1] + rng.uniform(0.0, 1.0, n) * np.diff(edges)
    amp = np.sqrt(2.0 * jonswap_spectrum(freqs, hs_m, tp_s, gamma) * np.diff(edges))
    amp *= (hs_m / 4.0) / math.sqrt(float(np.sum(amp**2)) / 2.0)
    phase = rng.uniform(0.0, 2.0 * math.pi, n)
    comps: list[Component] = []
    for f, a, ph in zip(freqs.tolist(), amp.tolist(), phase.tolist(), strict=True):
        acc = a * (2.0 * math.pi * f) ** 2
        # heave z = a sin(w t + ph) up = -x0, so a_x0 = +a w^2 sin(w t + ph)
        comps.append(Component(f, (acc, acc, acc / 3.0),
                               (ph, ph + 0.5 * math.pi, ph + 0.5 * math.pi)))
    fp = 1.0 / tp_s
    for i, f in enumerate((fp * np.array([0.8, 1.0, 1.2, 1.5])).tolist()):
        swing = _swing(f, tilt_deg / 3.0 * rng.uniform(0.5, 1.0),
                       tilt_deg / 3.0 * rng.uniform(0.5, 1.0))
        signs = rng.choice([0.0, math.pi], 2)
        comps.append(Component(f * (1.0 + 0.01 * i), eps_amplitude=(0.0, *swing),
                               eps_phase=(0.0, float(signs[0]), float(signs[1]))))
    first, rest = comps[0], tuple(comps[1:])
    return Scenario(
        name="jonswap",
        description=f"Random sea: JONSWAP heave Hs = {hs_m:g} m, Tp = {tp_s:g} s "
        f"(gamma {gamma:g}), {n} components {band_hz[0]:g}-{band_hz[1]:g} Hz, seed {seed}; "
        f"orbital surge/sway; roll/pitch within {tilt_deg:g} deg",
        frequency_hz=first.frequency_hz, acc_amplitude=first.acc_amplitude,
        acc_phase=first.acc_phase, eps_amplitude=first.eps_amplitude,
        eps_phase=first.eps_phase, components=rest)


def heave_amplitudes(sc: Scenario, up: F64) -> tuple[F64, F64]:
    """(frequencies Hz, displacement amplitudes m) of the heave along the unit vector
    `up` of a multi-frequency scenario's linear terms: a = A sin(w t + psi) displaces
    by -A / w^2 sin(w t + psi) (the oscillating part; from rest a motion also drifts
    at the constant velocity of its start, which no wave sensor keeps)."""
    terms = [(sc.frequency_hz, sc.acc_amplitude, sc.acc_phase)] + [
        (c.frequency_hz, c.acc_amplitude, c.acc_phase) for c in sc.components]
    phasors: dict[float, complex] = {}
    for f, amp, ph in terms:
        if f > 0:  # sinusoids of one frequency (axes, terms) add up to one sinusoid
            z = complex(np.sum(np.asarray(up) * np.array(amp) * np.exp(1j * np.array(ph))))
            phasors[f] = phasors.get(f, 0j) + z
    f_out = np.array(sorted(phasors))
    a_out = np.array([abs(phasors[f]) / (2.0 * math.pi * f) ** 2 for f in f_out])
    return f_out, a_out


SCENARIOS: dict[str, Scenario] = {
    "paper-table1": Scenario(
        name="paper-table1",
        description="Paper section 4: 5 Hz, 19.7 m/s^2 per axis, |e| = 517 rad/s^2 "
        "oscillating about the fixed axis (1,-1,1)/sqrt(3)",
        frequency_hz=PAPER_FREQUENCY,
        acc_amplitude=(PAPER_ACC_AMPLITUDE,) * 3,
        acc_phase=(0.0, 2.0 * math.pi / 3.0, 4.0 * math.pi / 3.0),
        eps_amplitude=(_E_AXIS, -_E_AXIS, _E_AXIS),
        eps_phase=(0.0, 0.0, 0.0),
    ),
    "sustained-rotation": Scenario(
        name="sustained-rotation",
        description="Paper amplitudes, e_i = 517 sin(2 pi 5 t + 2 pi i/3): mean rate "
        "16.5 (1,-0.5,-0.5) rad/s plus coning",
        frequency_hz=PAPER_FREQUENCY,
        acc_amplitude=(PAPER_ACC_AMPLITUDE,) * 3,
        acc_phase=(0.0, 2.0 * math.pi / 3.0, 4.0 * math.pi / 3.0),
        eps_amplitude=(PAPER_EPS_AMPLITUDE,) * 3,
        eps_phase=(-math.pi / 2.0, -math.pi / 2.0 + 2.0 * math.pi / 3.0,
                   -math.pi / 2.0 + 4.0 * math.pi / 3.0),
    ),
    # Within a WitMotion WT901's range (+-2000 deg/s, +-16 g) and the Table-3 IMU's
    # (+-300 deg/s, +-6 g). Rotations are ground-frame rates (x0 vertical): about y0 and
    # z0 (roll, pitch: each angle swings between 0 and 2 E / w^2 from rest) and about
    # x0 (yaw, which leaves the tilt alone); tested to stay within +-15 deg over 600 s.
    # The phases of e are 0 or pi: started from rest, any other phase leaves a mean rate.
    "wave-buoy": Scenario(
        name="wave-buoy",
        description="Wave buoy: heave and orbital surge/sway of a few metres at "
        "0.05-0.3 Hz, roll and pitch within +-15 deg, slow yaw oscillation (+-30 deg)",
        frequency_hz=0.1,
        acc_amplitude=_orbit(0.1, 2.0),
        acc_phase=(0.0, 0.5 * math.pi, 0.0),
        eps_amplitude=(0.0, *_swing(0.1, 8.0, 6.0)),
        eps_phase=(0.0, 0.0, math.pi),
        components=(
            Component(0.05, _orbit(0.05, 1.5), (0.3, 0.3 + 0.5 * math.pi, 0.3)),
            Component(0.17, _orbit(0.17, 1.0), (1.1, 1.1 + 0.5 * math.pi, 1.1),
                      (0.0, *_swing(0.17, 7.0, 7.0)), (0.0, math.pi, 0.0)),
            Component(0.3, _orbit(0.3, 0.4), (2.0, 2.0 + 0.5 * math.pi, 2.0),
                      (0.0, *_swing(0.3, 3.0, 4.0)), (0.0, 0.0, math.pi)),
            Component(0.02, eps_amplitude=(_swing(0.02, 30.0, 0.0)[0], 0.0, 0.0)),
        ),
    ),
    "vehicle": Scenario(
        name="vehicle",
        description="Vehicle: 0.5-3 Hz, a few m/s^2, roll/pitch within +-15 deg, yaw "
        "+-20 deg, rates under 200 deg/s",
        frequency_hz=1.2,
        acc_amplitude=(3.0, 1.5, 1.0),
        acc_phase=(0.0, 1.0, 2.0),
        eps_amplitude=(0.0, *_swing(1.2, 8.0, 7.0)),
        eps_phase=(0.0, 0.0, math.pi),
        components=(
            Component(0.7, (1.0, 2.0, 1.5), (0.5, 0.0, 1.3),
                      (_swing(0.7, 20.0, 0.0)[0], 0.0, 0.0), (0.0, 0.0, 0.0)),
            Component(2.5, (1.5, 1.0, 2.0), (2.1, 0.4, 0.9),
                      (0.0, *_swing(2.5, 2.5, 3.0)), (0.0, math.pi, 0.0)),
            Component(3.0, (0.8, 0.5, 0.5), (1.7, 2.9, 0.2),
                      (0.0, *_swing(3.0, 1.5, 1.5)), (0.0, 0.0, math.pi)),
        ),
    ),
    "jonswap": jonswap(),
    "rest": Scenario(
        name="rest",
        description="Pedestal at rest (gravity only)",
        frequency_hz=0.0,
        acc_amplitude=(0.0, 0.0, 0.0),
        acc_phase=(0.0, 0.0, 0.0),
        eps_amplitude=(0.0, 0.0, 0.0),
        eps_phase=(0.0, 0.0, 0.0),
    ),
}


@dataclass
class Motion:
    """Samples of a pedestal motion.

    t (N,) s; acc (N, 3) m/s^2 and eps (N, 3) rad/s^2 in the ground frame; quat (N, 4)
    [x, y, z, w] orientation R01; body_rate (N, 3) rad/s in the pedestal frame.
    """

    t: F64
    acc: F64
    eps: F64
    quat: F64
    body_rate: F64

    def __len__(self) -> int:
        return int(self.t.shape[0])


def _rk4_propagators(sc: Scenario, t0: F64, h: float, substeps: int) -> F64:
    """Unit quaternions u (N, 4) with q(t0 + h) = u * q(t0), by RK4 on each interval."""
    u = np.zeros((t0.shape[0], 4))
    u[:, 3] = 1.0
    dt = h / substeps

    def deriv(t: F64, x: F64) -> F64:
        om = np.zeros_like(x)
        om[:, :3] = sc.rate(t)
        return 0.5 * quat_ops.multiply(om, x)

    for s in range(substeps):
        t = t0 + s * dt
        k1 = deriv(t, u)
        k2 = deriv(t + 0.5 * dt, u + 0.5 * dt * k1)
        k3 = deriv(t + 0.5 * dt, u + 0.5 * dt * k2)
        k4 = deriv(t + dt, u + dt * k3)
        u = u + dt / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
    return quat_ops.normalize(u)


class MotionStream:
    """An endless motion sampled at `rate_hz`; `next(n)` returns the next n samples.

    Sample k is at t = k / rate_hz (k counted from 0 across calls; no accumulated
    time). State carried across calls: the sample counter and the orientation.
    """

    def __init__(self, scenario: Scenario, rate_hz: float, substeps: int | None = None) -> None:
        if not (math.isfinite(rate_hz) and rate_hz > 0.0):
            raise ValueError(f"rate_hz must be a positive finite number, got {rate_hz!r}")
        self.scenario = scenario
        self.rate_hz = float(rate_hz)
        h = 1.0 / self.rate_hz
        # RK4 local error ~ (|omega| dt)^5: keep |omega| dt <= 4e-3 rad (error ~1e-14).
        need = math.ceil(scenario.rate_bound() * h / 4e-3)
        self.substeps = int(substeps) if substeps is not None else max(4, need)
        self.index = 0
        self._q = [0.0, 0.0, 0.0, 1.0]

    def next(self, n: int) -> Motion:
        """The next `n` samples (n >= 0)."""
        if n < 0:
            raise ValueError(f"n must be >= 0, got {n}")
        k = self.index + np.arange(n, dtype=np.float64)
        t = k / self.rate_hz
        u = _rk4_propagators(self.scenario, t, 1.0 / self.rate_hz, self.substeps)
        quat = np.empty((n, 4))
        x, y, z, w = self._q
        # Sequential chaining in plain floats: exact concatenation across calls.
        for i, (ux, uy, uz, uw) in enumerate(u.tolist()):
            quat[i] = (x, y, z, w)
            x, y, z, w = (
                uw * x + ux * w + uy * z - uz * y,
                uw * y + uy * w + uz * x - ux * z,
                uw * z + uz * w + ux * y - uy * x,
                uw * w - ux * x - uy * y - uz * z,
            )
        self._q = [x, y, z, w]
        self.index += n
        rate = self.scenario.rate(t)
        return Motion(
            t=t,
            acc=self.scenario.acc(t),
            eps=self.scenario.eps(t),
            quat=quat,
            body_rate=quat_ops.rotate_inverse(quat, rate),
        )


def simulate(scenario: Scenario, rate_hz: float, duration_s: float) -> Motion:
    """round(duration_s * rate_hz) samples from t = 0 (one long `MotionStream.next`)."""
    n = round(duration_s * rate_hz)
    return MotionStream(scenario, rate_hz).next(n)


def simulate_reference(scenario: Scenario, rate_hz: float, duration_s: float) -> Motion:
    """Like `simulate` but with scipy's DOP853 (rtol 1e-13): slower, for cross-checks."""
    from scipy.integrate import solve_ivp

    n = round(duration_s * rate_hz)
    t = np.arange(n, dtype=np.float64) / rate_hz

    def f(tt: float, q: F64) -> F64:
        om = np.zeros(4)
        om[:3] = scenario.rate(np.array([tt]))[0]
        out: F64 = 0.5 * quat_ops.multiply(om, q)
        return out

    sol = solve_ivp(f, (0.0, float(t[-1]) if n else 0.0), quat_ops.IDENTITY, method="DOP853",
                    t_eval=t, rtol=1e-13, atol=1e-15)
    quat = quat_ops.normalize(sol.y.T)
    return Motion(t=t, acc=scenario.acc(t), eps=scenario.eps(t), quat=quat,
                  body_rate=quat_ops.rotate_inverse(quat, scenario.rate(t)))
