"""Simulated reference IMU: the paper's Table 3 IMU mounted on the pedestal.

The motion comes from `decoder.simulate` (the same scenarios the simulated DAQ uses);
two small built-in scenarios ("imu-rest", "imu-shake") exist so the IMU part can be
tested on its own. The IMU axes are the pedestal axes, so

    gyro = body_rate                      (pedestal frame, rad/s)
    acc  = R01^T (a - g)                  (specific force, pedestal frame, m/s^2)
    mag  = R01^T m0                       (magnetic field, pedestal frame, uT)

with `g` the model gravity vector (default (9.80665, 0, 0): x0 is vertical in the
paper's ground frame). Error model (Table 3, and our reading of it, see docs/imu.md):
20 Hz Butterworth low-pass on the true signals, constant turn-on biases, a random-walk
gyro bias, white noise, saturation at the range, quantisation at the resolution. The
magnetometer (not in Table 3; assumed) reads the ground-frame field `mag_field_ut`
(default 50 uT inclined 60 deg below the horizontal plane, the plane perpendicular to
gravity x0: (50 sin 60, 50 cos 60, 0) uT) in the IMU frame, unfiltered, plus white
noise; its noise comes from a separate random stream, so the gyro and accelerometer
outputs are those of the model without a magnetometer.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any, Protocol

import numpy as np
import numpy.typing as npt

from config.urls import Option, SourceURLError, parse
from imu.base import ImuEvent, ImuSource
from imu.samples import G0
from wire.messages import Header, ImuBlock

F64 = npt.NDArray[np.float64]
DEG = math.pi / 180.0


INSTABILITY_MODELS = ("random-walk", "gauss-markov")
# Allan deviation maximum of a first-order Gauss-Markov process / its std (reached at an
# averaging time of 1.89 correlation times): a bias instability B is met by std B / 0.618
GM_ALLAN_PEAK = 0.6175


class MotionLike(Protocol):
    """What `decoder.simulate.MotionStream.next` returns (only these fields are used)."""

    t: F64  # (N,) s
    acc: F64  # (N, 3) pedestal linear acceleration, ground frame, m/s^2
    eps: F64  # (N, 3) angular acceleration, ground frame, rad/s^2
    quat: F64  # (N, 4) [x, y, z, w], R01 (pedestal -> ground)
    body_rate: F64  # (N, 3) rad/s, pedestal frame


class MotionStreamLike(Protocol):
    def next(self, n: int) -> Any: ...


@dataclass(frozen=True)
class ImuErrorModel:
    """IMU errors; defaults are the paper's Table 3 (assumed values marked); presets:
    `table3()` (the same), `wt901()` (a WitMotion WT901 / MPU-9250, from datasheets),
    `ideal()`."""

    gyro_range_dps: float = 300.0  # Table 3: range +-300 deg/s
    acc_range_g: float = 6.0  # Table 3: range +-6 g
    gyro_zero_error_dps: float = 0.5  # Table 3: zero error < 0.5 deg/s (turn-on bias bound)
    gyro_instability_dps: float = 6.0  # Table 3: zero instability 6 deg/s ...
    gyro_instability_horizon_s: float = 3600.0  # ... read as the random-walk std after 1 h
    # "random-walk": the std reaches gyro_instability_dps after the horizon (unbounded);
    # "gauss-markov": gyro_instability_dps is a bias instability (the Allan deviation
    # floor), modelled as a first-order Gauss-Markov bias (bounded) of std
    # gyro_instability_dps / GM_ALLAN_PEAK and correlation time gyro_instability_corr_s,
    # whose Allan deviation peaks at that floor (docs/imu.md)
    gyro_instability_model: str = "random-walk"
    gyro_instability_corr_s: float = 100.0
    gyro_resolution_dps: float = 0.01  # Table 3
    acc_resolution_g: float = 0.001  # Table 3
    acc_bias_g: float = 0.007  # Table 3: bias stability < 0.007 g (bias bound)
    bandwidth_hz: float = 20.0  # Table 3: measurement bandwidth
    filter_order: int = 2  # assumed: 2nd-order Butterworth
    gyro_noise_dps: float = 0.05  # assumed (Table 3 gives no noise density)
    acc_noise_g: float = 0.002  # assumed
    gravity: tuple[float, float, float] = (G0, 0.0, 0.0)
    # assumed magnetometer: ground-frame field (x0 along gravity: inclination 60 deg)
    mag_field_ut: tuple[float, float, float] = (50.0 * math.sin(math.radians(60.0)),
                                                50.0 * math.cos(math.radians(60.0)), 0.0)
    mag_noise_ut: float = 0.3  # assumed white noise per axis
    mag_resolution_ut: float = 0.0  # quantisation of the magnetometer (0: none)
    # Mounting: the IMU->pedestal rotation [x, y, z, w] (decoder.imu_mount's convention:
    # v_pedestal = R(mount) v_imu); identity = IMU axes along the pedestal's.
    mount: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 1.0)

    def __post_init__(self) -> None:
        if self.gyro_instability_model not in INSTABILITY_MODELS:
            raise ValueError(f"gyro_instability_model must be one of "
                             f"{', '.join(INSTABILITY_MODELS)}, got "
                             f"{self.gyro_instability_model!r}")
        if not (self.gyro_instability_corr_s > 0 and math.isfinite(self.gyro_instability_corr_s)):
            raise ValueError(f"gyro_instability_corr_s must be a finite number > 0, got "
                             f"{self.gyro_instability_corr_s!r}")

    def gyro_bias_walk_dps(self) -> float:
        """The rate random walk (deg/s per sqrt(s)) of the in-run bias: the model's own for
        "random-walk", sqrt(2 / corr) std for "gauss-markov" (its short-term growth, what
        a Kalman filter's random-walk bias state should be told)."""
        if self.gyro_instability_model == "gauss-markov":
            sd = self.gyro_instability_dps / GM_ALLAN_PEAK
            return sd * math.sqrt(2.0 / self.gyro_instability_corr_s)
        return self.gyro_instability_dps / math.sqrt(self.gyro_instability_horizon_s)

    @classmethod
    def table3_dph(cls, gravity: tuple[float, float, float] = (G0, 0.0, 0.0)
                   ) -> ImuErrorModel:
        """Table 3 with its zero instability read as 6 deg/h (not deg/s), a bias
        instability: a first-order Gauss-Markov bias whose Allan deviation floor is 6
        deg/h (std 2.7e-3 deg/s), correlation time 100 s (assumed; Table 3 gives none).
        Why this reading is offered beside `table3`: docs/imu.md."""
        return cls(gravity=gravity, gyro_instability_dps=6.0 / 3600.0,
                   gyro_instability_model="gauss-markov", gyro_instability_corr_s=100.0)

    @classmethod
    def table3(cls, gravity: tuple[float, float, float] = (G0, 0.0, 0.0)) -> ImuErrorModel:
        """The paper's Table-3 IMU (the defaults), zero instability read as a bias random
        walk of 6 deg/s std after 1 h (0.1 deg/s per sqrt(s)): a pessimistic reading."""
        return cls(gravity=gravity)

    @classmethod
    def wt901(cls, gravity: tuple[float, float, float] = (G0, 0.0, 0.0)) -> ImuErrorModel:
        """A WitMotion WT901 class IMU (InvenSense MPU-9250: MPU-6500 gyro/accelerometer,
        AK8963 magnetometer), at its +-2000 deg/s and +-16 g ranges.

        Sources: WT901 datasheet v20-0702 (sec. 5.1: 16-bit words scaled to +-16 g and
        +-2000 deg/s, so 1 LSB = 16/32768 g and 2000/32768 deg/s; 20 Hz is its default
        bandwidth); MPU-9250 Product Specification PS-MPU-9250A-01 rev 1.1 (gyro rate
        noise density 0.01 deg/s/sqrt(Hz), total RMS noise 0.1 deg/s, initial ZRO
        tolerance +-5 deg/s; accelerometer noise density 300 ug/sqrt(Hz), zero-g initial
        tolerance +-60 mg (x, y; +-80 mg on z); magnetometer 0.15 uT/LSB in 16-bit mode).
        The white noise per sample is the density at 200 Hz output (std = density *
        sqrt(100 Hz)): 0.1 deg/s and 3 mg. Assumed (no datasheet figure): the bias
        instability, as a random walk reaching 0.003 deg/s (~10 deg/h, typical of Allan
        deviation minima of MPU-6500-class gyros) in 100 s, i.e. 3e-4 deg/s per sqrt(s),
        300x below the Table-3 reading; magnetometer noise 0.6 uT (4 LSB) per axis.
        """
        return cls(gyro_range_dps=2000.0, acc_range_g=16.0, gyro_zero_error_dps=5.0,
                   gyro_instability_dps=0.003, gyro_instability_horizon_s=100.0,
                   gyro_resolution_dps=2000.0 / 32768.0, acc_resolution_g=16.0 / 32768.0,
                   acc_bias_g=0.06, bandwidth_hz=20.0, filter_order=2,
                   gyro_noise_dps=0.1, acc_noise_g=0.003, gravity=gravity,
                   mag_noise_ut=0.6, mag_resolution_ut=0.15)

    @classmethod
    def preset(cls, name: str,
               gravity: tuple[float, float, float] = (G0, 0.0, 0.0)) -> ImuErrorModel:
        """"table3" (the paper's IMU, the default), "table3-dph" (the same, its zero
        instability read as 6 deg/h), "wt901" or "ideal"."""
        makers = {"table3": cls.table3, "wt901": cls.wt901, "ideal": cls.ideal,
                  "table3-dph": cls.table3_dph}
        if name not in makers:
            raise KeyError(f"unknown IMU error preset {name!r} (known: {', '.join(makers)})")
        return makers[name](gravity)

    @classmethod
    def ideal(cls, gravity: tuple[float, float, float] = (G0, 0.0, 0.0)) -> ImuErrorModel:
        """No errors at all: the IMU reports the true signals."""
        return cls(gyro_range_dps=math.inf, acc_range_g=math.inf, gyro_zero_error_dps=0.0,
                   gyro_instability_dps=0.0, gyro_resolution_dps=0.0, acc_resolution_g=0.0,
                   acc_bias_g=0.0, bandwidth_hz=math.inf, gyro_noise_dps=0.0,
                   acc_noise_g=0.0, gravity=gravity, mag_noise_ut=0.0)


@dataclass
class ImuSamples:
    """A block of simulated IMU output (SI units)."""

    t: F64  # (N,) s since the scenario start
    acc: F64  # (N, 3) m/s^2, specific force in the IMU (pedestal) frame
    gyro: F64  # (N, 3) rad/s
    quat: F64  # (N, 4) [x, y, z, w] true orientation R01
    mag: F64 = field(default_factory=lambda: np.zeros((0, 3)))  # (N, 3) uT, IMU frame


def rotate_inverse(quat: F64, v: F64) -> F64:
    """R(q)^T v per row, q = [x, y, z, w] (Hamilton): rotation by the conjugate."""
    u = -quat[:, :3]
    w = quat[:, 3:4]
    t = 2.0 * np.cross(u, v)
    return np.asarray(v + w * t + np.cross(u, t), dtype=np.float64)


def _multiply(p: F64, q: F64) -> F64:
    """Hamilton product p * q per row ([x, y, z, w]; q may be one quaternion (4,))."""
    q = np.broadcast_to(q, p.shape)
    pv, pw, qv, qw = p[:, :3], p[:, 3:4], q[:, :3], q[:, 3:4]
    out = np.empty_like(p)
    out[:, :3] = pw * qv + qw * pv + np.cross(pv, qv)
    out[:, 3:4] = pw * qw - np.sum(pv * qv, axis=1, keepdims=True)
    return out


def specific_force(motion: MotionLike, gravity: F64) -> F64:
    """Accelerometer reading of an ideal IMU on the pedestal: R01^T (a - g)."""
    return rotate_inverse(np.asarray(motion.quat), np.asarray(motion.acc) - gravity)


class ImuSimulator:
    """Turns blocks of motion into IMU output, carrying filter and bias state across blocks."""

    def __init__(self, rate_hz: float, model: ImuErrorModel | None = None, seed: int = 0) -> None:
        self.rate_hz = float(rate_hz)
        self.model = model if model is not None else ImuErrorModel()
        self._rng = np.random.default_rng(seed)
        self._mag_rng = np.random.default_rng([seed, 1])  # separate: gyro/acc streams unchanged
        m = self.model
        self.gyro_bias0_dps = self._rng.uniform(-1.0, 1.0, 3) * m.gyro_zero_error_dps
        self.acc_bias_g = self._rng.uniform(-1.0, 1.0, 3) * m.acc_bias_g
        self.gyro_walk_dps = np.zeros(3)
        self._sos: Any = None
        self._zi: Any = None
        if math.isfinite(m.bandwidth_hz) and m.bandwidth_hz > 0:
            if m.bandwidth_hz >= 0.5 * self.rate_hz:
                raise ValueError(f"IMU bandwidth {m.bandwidth_hz} Hz needs a rate above "
                                 f"{2 * m.bandwidth_hz} Hz (got {self.rate_hz})")
            from scipy.signal import butter

            self._sos = butter(m.filter_order, m.bandwidth_hz, fs=self.rate_hz, output="sos")

    def _lowpass(self, x: F64) -> F64:
        """Filter the (N, 6) true signals; the first block starts the filter in steady state
        so a constant input (gravity) has no start transient."""
        if self._sos is None or len(x) == 0:
            return x
        from scipy.signal import sosfilt, sosfilt_zi

        if self._zi is None:
            zi0 = sosfilt_zi(self._sos)  # (sections, 2) for a unit step
            self._zi = zi0[:, :, None] * x[0][None, None, :]
        y, self._zi = sosfilt(self._sos, x, axis=0, zi=self._zi)
        return np.asarray(y, dtype=np.float64)

    def _bias_walk(self, n: int) -> F64:
        """Gyro bias random walk (deg/s), one value per sample."""
        m = self.model
        if m.gyro_instability_dps <= 0 or n == 0:
            return np.tile(self.gyro_walk_dps, (n, 1))
        if m.gyro_instability_model == "gauss-markov":
            # b[k+1] = phi b[k] + w[k], stationary std sd (started at 0: the turn-on bias
            # is the zero error); a linear recursion, as scipy's lfilter per axis
            from scipy.signal import lfilter

            sd = m.gyro_instability_dps / GM_ALLAN_PEAK
            phi = math.exp(-1.0 / (self.rate_hz * m.gyro_instability_corr_s))
            w = self._rng.normal(0.0, sd * math.sqrt(1.0 - phi * phi), (n, 3))
            walk = np.asarray(lfilter([1.0], [1.0, -phi], w, axis=0,
                                      zi=phi * self.gyro_walk_dps[None, :])[0])
        else:
            k = m.gyro_instability_dps / math.sqrt(m.gyro_instability_horizon_s)
            steps = self._rng.normal(0.0, k / math.sqrt(self.rate_hz), (n, 3))
            walk = self.gyro_walk_dps + np.cumsum(steps, axis=0)
        self.gyro_walk_dps = walk[-1].copy()
        return walk

    def apply(self, motion: MotionLike) -> ImuSamples:
        m = self.model
        g = np.asarray(m.gravity, dtype=np.float64)
        true_acc_g = specific_force(motion, g) / G0
        true_gyro_dps = np.asarray(motion.body_rate, dtype=np.float64) / DEG
        mounted = m.mount != (0.0, 0.0, 0.0, 1.0)
        if mounted:  # the IMU measures in its own axes: R(mount)^T v_pedestal
            mq = np.tile(np.asarray(m.mount, dtype=np.float64), (len(true_acc_g), 1))
            true_acc_g = rotate_inverse(mq, true_acc_g)
            true_gyro_dps = rotate_inverse(mq, true_gyro_dps)
        filt = self._lowpass(np.hstack([true_acc_g, true_gyro_dps]))
        n = len(filt)
        acc_g = filt[:, :3] + self.acc_bias_g
        gyro_dps = filt[:, 3:] + self.gyro_bias0_dps + self._bias_walk(n)
        if m.acc_noise_g > 0:
            acc_g = acc_g + self._rng.normal(0.0, m.acc_noise_g, (n, 3))
        if m.gyro_noise_dps > 0:
            gyro_dps = gyro_dps + self._rng.normal(0.0, m.gyro_noise_dps, (n, 3))
        acc_g = np.clip(acc_g, -m.acc_range_g, m.acc_range_g)
        gyro_dps = np.clip(gyro_dps, -m.gyro_range_dps, m.gyro_range_dps)
        if m.acc_resolution_g > 0:
            acc_g = np.round(acc_g / m.acc_resolution_g) * m.acc_resolution_g
        if m.gyro_resolution_dps > 0:
            gyro_dps = np.round(gyro_dps / m.gyro_resolution_dps) * m.gyro_resolution_dps
        quat = np.asarray(motion.quat, dtype=np.float64)
        if mounted:  # the IMU's own orientation: IMU -> pedestal -> ground
            quat = _multiply(quat, np.asarray(m.mount, dtype=np.float64))
        mag = rotate_inverse(quat, np.broadcast_to(np.asarray(m.mag_field_ut, float), (n, 3)))
        if m.mag_noise_ut > 0:
            mag = mag + self._mag_rng.normal(0.0, m.mag_noise_ut, (n, 3))
        if m.mag_resolution_ut > 0:
            mag = np.round(mag / m.mag_resolution_ut) * m.mag_resolution_ut
        return ImuSamples(np.asarray(motion.t, dtype=np.float64).copy(), acc_g * G0,
                          gyro_dps * DEG, quat.copy(), mag)


# --- motion sources -----------------------------------------------------------------------

@dataclass
class Motion:
    """Same fields as decoder.simulate's Motion (built-in scenarios only)."""

    t: F64
    acc: F64
    eps: F64
    quat: F64
    body_rate: F64


class BuiltinMotionStream:
    """Small analytic scenarios for testing the IMU part without decoder.simulate.

    "imu-rest": at rest, identity orientation. "imu-shake": 5 Hz linear shake along
    x0 (2 m/s^2) and a 1 Hz rotation about the z axis (rate amplitude 1 rad/s).
    """

    NAMES = ("imu-rest", "imu-shake")

    def __init__(self, name: str, rate_hz: float) -> None:
        if name not in self.NAMES:
            raise KeyError(name)
        self.name = name
        self.rate_hz = rate_hz
        self._k = 0

    def next(self, n: int) -> Motion:
        t = (self._k + np.arange(n)) / self.rate_hz
        self._k += n
        zeros = np.zeros((n, 3))
        if self.name == "imu-rest":
            quat = np.tile([0.0, 0.0, 0.0, 1.0], (n, 1))
            return Motion(t, zeros.copy(), zeros.copy(), quat, zeros.copy())
        fl, al = 5.0, 2.0
        fr, ar = 1.0, 1.0
        wr = 2 * math.pi * fr
        acc = zeros.copy()
        acc[:, 0] = al * np.sin(2 * math.pi * fl * t)
        rate = zeros.copy()
        rate[:, 2] = ar * np.sin(wr * t)
        eps = zeros.copy()
        eps[:, 2] = ar * wr * np.cos(wr * t)
        theta = ar / wr * (1.0 - np.cos(wr * t))  # integral of the rate from rest
        quat = np.zeros((n, 4))
        quat[:, 2] = np.sin(theta / 2)
        quat[:, 3] = np.cos(theta / 2)
        return Motion(t, acc, eps, quat, rate)


def scenario_names() -> list[str]:
    names = list(BuiltinMotionStream.NAMES)
    try:
        from decoder.simulate import SCENARIOS
    except ImportError:
        return names
    return sorted(SCENARIOS) + names


def motion_stream(scenario: str, rate_hz: float, rest_s: float = 0.0) -> MotionStreamLike:
    """A motion stream for `scenario` (after `rest_s` s at rest): decoder.simulate's
    scenarios, or a built-in one (which has no rest period)."""
    if scenario in BuiltinMotionStream.NAMES:
        return BuiltinMotionStream(scenario, rate_hz)
    try:
        from decoder.simulate import SCENARIOS, MotionStream
    except ImportError as e:
        raise KeyError(f"scenario {scenario!r} needs decoder.simulate ({e}); built-in: "
                       f"{', '.join(BuiltinMotionStream.NAMES)}") from e
    if scenario not in SCENARIOS:
        raise KeyError(f"unknown scenario {scenario!r} (known: {', '.join(scenario_names())})")
    stream: MotionStreamLike = MotionStream(SCENARIOS[scenario].delayed(rest_s),
                                            rate_hz=rate_hz)
    return stream


def imu_samples(motion: MotionLike, simulator: ImuSimulator) -> ImuSamples:
    """Generic helper: IMU output for a block of motion (used by the sim source and the
    emulator)."""
    return simulator.apply(motion)


# --- the source -------------------------------------------------------------------------

SIM_OPTIONS: dict[str, Option] = {
    "rate": Option(float, 200.0, "output rate, Hz"),
    "seed": Option(int, 0, "noise and bias seed"),
    "realtime": Option(bool, True, "pace output to the wall clock"),
    "duration": Option(float, 0.0, "stop (EOFError) after this many seconds; 0 = never"),
    "ideal": Option(bool, False, "no IMU errors (true signals)"),
    "model": Option(str, "table3", "error model: table3 (the paper's IMU), table3-dph or wt901"),
    "rest_s": Option(float, 0.0, "seconds at rest before the scenario starts"),
    "block": Option(int, 0, "samples per block; 0 = rate/50"),
    "gravity": Option(str, "", "gravity vector GX,GY,GZ in m/s^2, ground frame; "
                      "default 9.80665,0,0"),
    "mount": Option(str, "", "IMU->pedestal rotation X,Y,Z,W (decoder.imu_mount's "
                    "convention); default 0,0,0,1 (IMU axes = pedestal axes)"),
    # As the sim DAQ's speed: sample times stay on the stream's own axis (index / rate).
    "speed": Option(float, 1.0, "with realtime: stream seconds per wall-clock second"),
}
SIM_USAGE = ("sim://SCENARIO?rate=200&seed=0&realtime=true&duration=0&ideal=false&block=0"
             "&rest_s=0&model=table3"
             "&gravity=9.80665,0,0&mount=0,0,0,1&speed=1")


def _parse_mount(url: str, text: str) -> tuple[float, float, float, float]:
    """`mount=X,Y,Z,W`: a unit quaternion (normalised here), else SourceURLError."""
    try:
        q = np.array([float(v) for v in text.split(",")], dtype=np.float64)
    except ValueError:
        q = np.zeros(0)
    norm = float(np.linalg.norm(q)) if q.shape == (4,) else 0.0
    if not (math.isfinite(norm) and abs(norm - 1.0) < 1e-3):
        raise SourceURLError(f"{url!r}: mount={text!r}, expected a unit quaternion X,Y,Z,W "
                             f"(form: {SIM_USAGE})")
    x, y, z, w = (float(v) for v in q / norm)
    return (x, y, z, w)


class SimImuSource(ImuSource):
    """`sim://paper-table1?rate=200&seed=1&realtime=true`: simulated IMU blocks.

    Sample times are exact: sample k is at ``epoch + k / rate`` on CLOCK_MONOTONIC
    (`ImuBlock.sample_mono_ns`), its UTC (`host_ns`) ``epoch_utc + k / rate``. The epoch
    is the scenario's time zero. By default it is taken at `start()`; to put the
    simulated DAQ and this IMU on one scenario time base, give both the same epoch:
    `set_epoch(mono_ns, utc_ns)` before `start()` (or ``epoch=(mono_ns, utc_ns)`` to the
    constructor). An epoch in the past is fine: the samples already due are produced
    on the next reads (catching up, as after a slow consumer). `read_mono_ns` is the
    monotonic time the block was handed out with realtime=true, -1 otherwise (there is
    no read to time). `mag` comes from the simulator when it models a magnetometer,
    else NaN; `pressure_pa` is NaN.
    """

    def __init__(self, url: str, model: ImuErrorModel | None = None,
                 epoch: tuple[int, int] | None = None) -> None:
        self.url = url
        u = parse(url, "sim", SIM_OPTIONS, SIM_USAGE)
        self.scenario = u.target.strip("/")
        self.rate_hz = float(u.options["rate"])
        if self.rate_hz <= 0:
            raise SourceURLError(f"{url!r}: rate must be > 0 (form: {SIM_USAGE})")
        self.seed = int(u.options["seed"])
        self.realtime = bool(u.options["realtime"])
        self.duration = float(u.options["duration"])
        self.rest_s = float(u.options["rest_s"])
        if not (math.isfinite(self.rest_s) and self.rest_s >= 0):
            raise SourceURLError(f"{url!r}: rest_s must be >= 0 (form: {SIM_USAGE})")
        self.block = int(u.options["block"]) or max(1, round(self.rate_hz / 50.0))
        self.speed = float(u.options["speed"])
        if not (math.isfinite(self.speed) and self.speed > 0):
            raise SourceURLError(f"{url!r}: speed must be a number > 0 (form: {SIM_USAGE})")
        if self.scenario not in scenario_names():
            raise SourceURLError(f"{url!r}: unknown scenario {self.scenario!r} "
                                 f"(known: {', '.join(scenario_names())}; form: {SIM_USAGE})")
        gravity = (G0, 0.0, 0.0)
        if u.options["gravity"]:
            try:
                gx, gy, gz = (float(v) for v in u.options["gravity"].split(","))
            except ValueError:
                raise SourceURLError(f"{url!r}: gravity={u.options['gravity']!r}, expected "
                                     f"three numbers GX,GY,GZ (form: {SIM_USAGE})") from None
            gravity = (gx, gy, gz)
        if model is None:
            try:
                model = ImuErrorModel.preset("ideal" if u.options["ideal"] else
                                             str(u.options["model"]), gravity)
            except KeyError as e:
                raise SourceURLError(f"{url!r}: model={u.options['model']!r}: {e.args[0]} "
                                     f"(form: {SIM_USAGE})") from None
            model = replace(model, gravity=gravity)
        if u.options["mount"]:
            model = replace(model, mount=_parse_mount(url, u.options["mount"]))
        self.model = model
        self._stream: MotionStreamLike | None = None
        self._sim: ImuSimulator | None = None
        self._index = 0
        self._seq = 0
        self._t0_utc = 0
        self._t0_mono = 0
        self._epoch: tuple[int, int] | None = None
        self._follow: Callable[[], int] | None = None
        self._follow_slack_ns = 0
        if epoch is not None:
            self.set_epoch(*epoch)

    def follow(self, produced_mono_ns: Callable[[], int], slack_s: float = 1.0) -> None:
        """Hand out no sample later than `produced_mono_ns() + slack_s` (the simulated
        DAQ's progress, daq.sim.SimForceSource.produced_mono_ns). Real devices share
        time; two simulators share only the wall clock, and a DAQ simulator that falls
        behind it would leave the IMU further ahead than the decoder buffers. Within the
        slack (a DAQ that keeps up) pacing is by the wall clock alone, as without it."""
        self._follow = produced_mono_ns
        self._follow_slack_ns = round(slack_s * 1e9)

    def _followed(self, n: int) -> int:
        """n, reduced so that the block ends within the followed source's progress."""
        if self._follow is None:
            return n
        limit_ns = self._follow() + self._follow_slack_ns
        allowed = math.floor((limit_ns - self._t0_mono) * self.rate_hz / 1e9) + 1 - self._index
        return max(0, min(n, allowed))

    def set_epoch(self, mono_ns: int, utc_ns: int) -> None:
        """Scenario time zero on CLOCK_MONOTONIC and in UTC (ns); call before `start()`."""
        if self._stream is not None:
            raise RuntimeError(f"{self.url}: set_epoch after start (sample times are fixed)")
        self._epoch = (int(mono_ns), int(utc_ns))

    def start(self) -> None:
        if self._stream is not None:
            return
        try:
            self._stream = motion_stream(self.scenario, self.rate_hz, self.rest_s)
        except KeyError as e:
            raise SourceURLError(f"{self.url!r}: {e}") from e
        self._sim = ImuSimulator(self.rate_hz, self.model, self.seed)
        if self._epoch is not None:
            self._t0_mono, self._t0_utc = self._epoch
        else:
            self._t0_utc, self._t0_mono = time.time_ns(), time.monotonic_ns()

    def _limit(self) -> int | None:
        return round(self.duration * self.rate_hz) if self.duration > 0 else None

    def read(self, timeout: float) -> ImuEvent | None:
        if self._stream is None or self._sim is None:
            self.start()
        assert self._stream is not None and self._sim is not None
        limit = self._limit()
        if limit is not None and self._index >= limit:
            raise EOFError(f"{self.url}: {self.duration} s simulated")
        n = self.block
        if limit is not None:
            n = min(n, limit - self._index)
        if self.realtime:
            # The block is due when its last sample's time has passed.
            due_ns = self._t0_mono + int((self._index + n) * 1e9 / (self.rate_hz * self.speed))
            wait = (due_ns - time.monotonic_ns()) / 1e9
            if wait > timeout:
                time.sleep(max(timeout, 0.0))
                return None
            if wait > 0:
                time.sleep(wait)
            # Catch up with everything due (bounded) after a slow consumer.
            behind = (int((time.monotonic_ns() - self._t0_mono) * self.rate_hz * self.speed / 1e9)
                      - self._index)
            n = max(n, min(behind, 50 * self.block))
            if limit is not None:
                n = min(n, limit - self._index)
            n = self._followed(n)
            if n == 0:
                return None
        motion = self._stream.next(n)
        out = imu_samples(motion, self._sim)
        first = self._index
        self._index += n
        # Exact times: epoch + k / rate, rounded once per sample (no accumulation).
        rel_ns = np.round(np.arange(first, first + n) * (1e9 / self.rate_hz)).astype(np.int64)
        host_ns = self._t0_utc + rel_ns
        mono_ns = self._t0_mono + rel_ns
        read_ns = -1
        if self.realtime:  # on the stream's time axis, like the sample times (speed != 1)
            read_ns = self._t0_mono + round((time.monotonic_ns() - self._t0_mono) * self.speed)
        header = Header(seq=self._seq, first_sample=first, rate_hz=self.rate_hz,
                        utc_ns=int(host_ns[0]), mono_ns=int(mono_ns[0]), source=self.url)
        self._seq += 1
        mag = getattr(out, "mag", None)  # the simulator may model a magnetometer
        mag_arr = (np.full((n, 3), np.nan) if mag is None
                   else np.asarray(mag, dtype=np.float64).reshape(n, 3))
        return ImuBlock(header=header, host_ns=host_ns, device_ns=rel_ns.copy(),
                        acc=out.acc, gyro=out.gyro, quat=out.quat,
                        temperature_c=np.full(n, 25.0), sample_mono_ns=mono_ns,
                        read_mono_ns=np.full(n, read_ns, dtype=np.int64), mag=mag_arr,
                        pressure_pa=np.full(n, np.nan))

    def close(self) -> None:
        self._stream = None
        self._sim = None

    def counters(self) -> dict[str, int]:
        return {"samples": self._index, "blocks": self._seq}

    def resume(self, next_index: int, t0_utc_ns: int, t0_mono_ns: int) -> bool:
        """After start(): continue an interrupted stream (the acquisition restarted) at the
        index the wall clock says, never below `next_index`, on the stream's clocks."""
        self.start()
        assert self._stream is not None
        first = max(next_index, math.ceil((time.monotonic_ns() - t0_mono_ns) * self.rate_hz
                                          * self.speed / 1e9))
        for done in range(self._index, first, 100_000):  # the motion up to there, in steps
            self._stream.next(min(100_000, first - done))
        self._index, self._t0_utc, self._t0_mono = first, t0_utc_ns, t0_mono_ns
        return True
