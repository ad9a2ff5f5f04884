"""Attitude estimators of the decoder: "integrate" and "fused" (see docs/decoder.md).

- "integrate": the orientation integrated from the decoded body angular acceleration
  (`decoder.ide.Magnus4Integrator`, or the paper's method), nothing else. Exact on
  noise-free forces (the paper's figures, `sixaxis demo`); with noisy forces it
  random-walks (error ~ t^1.5).
- "fused" (`FusedIntegrator`): the same integrator propagates the nominal orientation and
  body rate per sample; a multiplicative error-state Kalman filter, updated
  `AttitudeConfig.update_hz` times a second (20: every 50 samples at 1 kHz, every 10,000
  at 200 kHz; resolved to whole samples of the stream's rate and aligned to the stream's
  sample indices, so the result does not depend on how the stream is split into blocks;
  `update_every` fixes the samples instead), corrects it from
  (1) the ground-frame velocity integrated from the sensor's own specific force (the
  ground-frame acceleration R f + g has no long-term mean: tilt), (2) the reference IMU's
  gyro (through a model of its low-pass, saturation and bias) and (3) its magnetometer
  (yaw only). Its process noise comes from the 6 compatibility residuals (the force noise
  measured sample by sample).

`ImuInput(t_s, gyro, acc, mag=None)` carries reference-IMU samples on the force stream's
clock (force sample i is at i / rate).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields
from typing import Any

import numpy as np
import numpy.typing as npt

from decoder import fused_kernel as fk
from decoder import quaternion as quat_ops
from decoder.ide import RENORM_EVERY, Magnus4Integrator

F64 = npt.NDArray[np.float64]
DEG = math.pi / 180.0

ATTITUDES = ("integrate", "fused")
DEFAULT_ATTITUDE = "fused"
STATE_VERSION = 4  # 3: the second motion band (45 error states); 4: the reported excess D


@dataclass
class ImuInput:
    """Reference-IMU samples.

    t_s (M,): sample times, s, on the force stream's clock (force sample i is at
    i / rate, i counted from the stream's first sample); gyro (M, 3) rad/s and acc
    (M, 3) m/s^2 in the IMU frame (`acc` is not used by the filter: the decoder's own
    specific force is far better); mag (M, 3) any unit, or None (only its direction is
    used).
    """

    t_s: npt.ArrayLike
    gyro: npt.ArrayLike
    acc: npt.ArrayLike
    mag: npt.ArrayLike | None = None

    def arrays(self) -> tuple[F64, F64, F64]:
        """(t (M,), gyro (M, 3), mag (M, 3), NaN where absent), validated shapes."""
        t = np.asarray(self.t_s, dtype=float).reshape(-1)
        gyro = np.asarray(self.gyro, dtype=float)
        if gyro.shape != (t.shape[0], 3):
            raise ValueError(f"ImuInput.gyro must have shape ({t.shape[0]}, 3), got {gyro.shape}")
        acc = np.asarray(self.acc, dtype=float)
        if acc.shape != (t.shape[0], 3):
            raise ValueError(f"ImuInput.acc must have shape ({t.shape[0]}, 3), got {acc.shape}")
        if self.mag is None:
            mag = np.full((t.shape[0], 3), np.nan)
        else:
            mag = np.asarray(self.mag, dtype=float)
            if mag.shape != (t.shape[0], 3):
                raise ValueError(f"ImuInput.mag must have shape ({t.shape[0]}, 3), "
                                 f"got {mag.shape}")
        return t, gyro, mag


# The motion model of the stable-gyro presets (wt901, table3-dph): two bands per ground
# axis, damping 0.3 (600 s, wave buoy, WT901: da z0 0.84 / 0.97 % in the 50-60 / 590-600
# s windows against 0.86 / 1.05 with one band at 0.5; docs/decoder.md), the learnt
# variances at their upper bound x 2 (0.79 / 0.97 -> 0.73 / 0.83 %)
STABLE_GYRO_MOTION: dict[str, Any] = {"motion_bands": 2, "motion_damping": 0.3,
                                      "variance_margin": 2.0}
# Their start-up: the gravity condition's misfit while the motion model is young (warm_gain
# x the chi-square variance 2 / n of moments from n independent samples, of the
# innovation variance the gain assumed) in the reported tilt sigma only, through the
# filter's own gains: the estimate is unchanged (wave buoy, WT901, tilt 15-60 s: 0.37 deg
# RMS against a sigma of 0.12 before, 0.21 now); and the gyro used from the first sample of
# a fresh stream (at rest: its low-pass model is exact), which learns the turn-on bias
# against a decoded rate 0.1 s younger (peak tilt 1.33 -> 0.89 deg; docs/decoder.md,
# "Start transient")
STABLE_GYRO_START: dict[str, Any] = {"warm_time_s": 120.0, "warm_gain": 300.0,
                                     "warm_sigma_only": True, "gyro_settle_start_samples": 0}


@dataclass(frozen=True)
class AttitudeConfig:
    """Tuning of the fused estimator (docs/decoder.md, "Attitude: fused").

    Defaults suit the paper's sensor and a Table-3 class reference IMU; noise figures of
    the forces need no tuning (measured online from the compatibility residuals).
    """

    # Filter updates per second, resolved to round(rate / update_hz) samples of the stream
    # (20 Hz: 50 samples at 1 kHz, 10,000 at 200 kHz). Every term of an update is
    # integrated over its time span, so the accuracy is that of the interval, not of the
    # samples in it, while the CPU of the updates grows with their number (BENCHMARKS.md).
    update_hz: float = 20.0
    update_every: int | None = None  # samples between updates: overrides update_hz if set
    # reference IMU
    imu_rate_hz: float = 200.0  # rate of the IMU's samples (its internal low-pass runs there)
    imu_bandwidth_hz: float = 20.0  # Table 3: measurement bandwidth (Butterworth corner)
    imu_filter_order: int = 2  # assumed 2nd-order Butterworth (imu.sim.ImuErrorModel)
    gyro_range_dps: float = 300.0  # Table 3: +-300 deg/s
    gyro_range_margin: float = 0.9  # samples above margin * range on any axis are dropped
    gyro_noise_dps: float = 0.1  # white noise per sample (+ resolution)
    gyro_rel_error: float = 0.01  # model error of the low-passed rate, fraction of |rate|
    gyro_bias_dps: float = 1.0  # initial bias uncertainty (Table 3: zero error < 0.5)
    gyro_bias_walk_dps: float = 0.1  # bias random walk, deg/s per sqrt(s) (6 deg/s in 1 h)
    gyro_settle_samples: int = 20  # IMU samples after a start or gap before the gyro is used
    # the same at a fresh stream's start (its first update interval: at rest by convention,
    # so the low-pass model starts exact); None: gyro_settle_samples
    gyro_settle_start_samples: int | None = None
    # noise of the field direction per sample and axis (noise / |field|, rad); the yaw
    # noise is this / the horizontal fraction of the field (0.5 at 60 deg inclination).
    # imu.sim's assumed magnetometer: 0.3 uT on 50 uT = 0.006 (table3), 0.6 uT = 0.012
    # (wt901); a little margin for what a simulation leaves out
    mag_noise_rad: float = 0.008
    # the reference direction is the mean of the first samples (in the ground frame): at
    # least mag_learn_samples, and on while that mean's noise is above the attitude's
    # sigma (yaw, and tilt times tan(inclination)), up to mag_learn_max_samples. Off by
    # default (max = min): it helps on clean forces (paper case, noise-free, Table-3 IMU:
    # da 0.08 -> 0.03 %) but the sigmas of the first second are optimistic under the
    # start transient (wave buoy, WT901, 0.2 mV: yaw 0.23 -> 0.37 deg; docs/decoder.md)
    mag_learn_samples: int = 50
    mag_learn_max_samples: int = 50
    # decoded angular acceleration
    alpha_bias_rad_s2: float = 1e-6  # initial uncertainty of an alpha_b offset (tare first)
    alpha_bias_walk: float = 1e-6  # its random walk, rad/s^2 per sqrt(s) (docs/decoder.md)
    force_noise_floor_n: float = 1e-9  # floor of the measured force noise, N RMS
    noise_time_s: float = 1.0  # smoothing of the force-noise estimate
    # the motion: ground velocity = mean (random walk) + the velocity of a bounded
    # displacement (a damped oscillator per axis, angular frequency 1 / velocity_time_s)
    velocity_std_m_s: float = 1.0  # initial std of the motion velocity per axis
    velocity_time_s: float = 1.0  # initial 1 / angular frequency of the motion, s
    motion_damping: float = 0.5  # damping ratio of the complex pole pair (order 3)
    motion_order: int = 3  # 3, or 4 (one more order of low-frequency roll-off)
    # 2: two stationary processes per ground axis, a slow and a fast band, each with its
    # own learnt w0 and variance (docs/decoder.md; the stable-gyro presets); 1: one
    motion_bands: int = 1
    slow_band_ratio: float = 1.0  # initial 1 / w0 of the slow band / velocity_time_s
    adapt_time_s: float = 30.0  # both learned online with this time constant (0: fixed)
    # the learnt variances used at their upper bound, x (1 + margin sqrt(2 / n)), n the
    # independent samples in the adaptation's memory (adapt_time_s / (pi tau)); 0: off
    variance_margin: float = 0.0
    velocity_time_bounds: tuple[float, float] = (0.02, 30.0)
    velocity_std_floor_m_s: float = 0.02
    mean_velocity_walk: float = 0.01  # m/s per sqrt(s)
    mean_path_walk: float = 0.01  # m per sqrt(s)
    velocity_noise_m_s: float = 0.01  # white noise on the velocity condition
    position_noise_m: float = 0.01  # white noise on the position condition
    manoeuvre_gate: float = 5.0  # innovations beyond this many sigma move the mean, not tilt
    # True: the velocity/position conditions may correct yaw too (through the horizontal
    # accelerations, to first order); it helps the tilt without IMU. False: yaw from the
    # IMU only.
    velocity_updates_yaw: bool = True
    # motion time (1 / angular frequency) learnt as std(displacement) / std(velocity)
    # (weighted to the slow terms of a broad-band motion) instead of std(velocity) /
    # std(acceleration)
    motion_time_from_displacement: bool = False
    # start-up: the gravity condition's noise is inflated by warm_gain x the motion
    # model's own variance, fading linearly over warm_time_s (0: off), while the model
    # is still at its initial guess
    warm_time_s: float = 0.0
    warm_gain: float = 1.0
    # True: the misfit enters only the reported tilt sigma (the covariance of the same
    # gains under it: P + D), not the gains, so the estimate is that of warm_time_s 0; its
    # size is warm_gain x 2 / n of the innovation variance, n the samples of the motion
    # seen (time / (pi std v / std a)), tracked for at least warm_time_s
    warm_sigma_only: bool = False
    # start (the convention: at rest, identity orientation)
    initial_tilt_rad: float = 1e-5
    initial_yaw_rad: float = 1e-6
    initial_rate_rad_s: float = 1e-6

    @classmethod
    def wt901(cls, **changes: Any) -> AttitudeConfig:
        """Tuned for a WitMotion WT901 / MPU-9250 class reference IMU at +-2000 deg/s, 20 Hz
        bandwidth (imu.sim.ImuErrorModel.wt901 has the sources): gyro white noise 0.1
        deg/s per 200 Hz sample (0.01 deg/s/sqrt(Hz)) plus its 0.061 deg/s LSB, turn-on
        bias up to +-5 deg/s, bias random walk 3e-4 deg/s per sqrt(s) (assumed:
        ~10 deg/h bias instability); other fields as the defaults, or `changes`.

        Two settings differ from the defaults because this gyro is ~300x more stable:
        its low-pass model is trusted to 0.2 % of the rate (gyro_rel_error; true of a
        known 2nd-order 20 Hz filter, as simulated: check it on a real unit), else the
        model error, not the noise, limits the rate; and the motion time is learnt from
        displacement / velocity (weighted to the slow terms), since with a good gyro the
        gravity condition is needed only at low frequency, where the slowest motion
        terms (a wave buoy's 0.05 Hz) must not be read as tilt (600 s, both changes:
        wave-buoy tilt 0.13 -> 0.08 deg RMS over 300-600 s, vehicle 0.08 -> 0.04; with the
        Table-3 gyro the second is worse, docs/decoder.md); and the two-band motion model
        (STABLE_GYRO_MOTION)."""
        base: dict[str, Any] = dict(gyro_range_dps=2000.0, gyro_noise_dps=0.1, gyro_bias_dps=5.0,
                    gyro_bias_walk_dps=3e-4, imu_bandwidth_hz=20.0, imu_filter_order=2,
                    gyro_rel_error=0.002, motion_time_from_displacement=True,
                    mag_noise_rad=0.014, **STABLE_GYRO_MOTION, **STABLE_GYRO_START)
        base.update(changes)
        return cls(**base)

    @classmethod
    def table3_dph(cls, **changes: Any) -> AttitudeConfig:
        """The paper's Table-3 IMU with its zero instability read as 6 deg/h, a Gauss-Markov
        bias (imu.sim.ImuErrorModel.table3_dph, correlation time 100 s assumed): the filter
        is told the short-term growth of that bias, sqrt(2 / 100 s) of its std, 3.8e-4
        deg/s per sqrt(s), and, the gyro being stable, the stable-gyro settings of `wt901`."""
        base: dict[str, Any] = dict(gyro_bias_walk_dps=3.817e-4, gyro_rel_error=0.002,
                                    motion_time_from_displacement=True, **STABLE_GYRO_MOTION,
                                    **STABLE_GYRO_START)
        base.update(changes)
        return cls(**base)

    @classmethod
    def for_imu(cls, imu_model: str, **changes: Any) -> AttitudeConfig:
        """The tuning for a reference-IMU error model (config decoder.imu_model): "table3"
        (the defaults), "table3-dph" or "wt901"."""
        makers = {"table3": cls, "table3-dph": cls.table3_dph, "wt901": cls.wt901}
        if imu_model not in makers:
            raise ValueError(f"unknown IMU model {imu_model!r} (known: {', '.join(makers)})")
        return makers[imu_model](**changes)  # type: ignore[operator]

    def __post_init__(self) -> None:
        if self.update_every is not None and not (
                isinstance(self.update_every, int) and not isinstance(self.update_every, bool)
                and self.update_every >= 1):
            raise ValueError(f"update_every must be None or an integer >= 1, "
                             f"got {self.update_every!r}")
        u = self.update_hz
        if isinstance(u, bool) or not isinstance(u, int | float) or not (
                math.isfinite(u) and u > 0):
            raise ValueError(f"update_hz must be a finite number > 0, got {u!r}")
        for f in fields(self):
            v = getattr(self, f.name)
            if f.name == "velocity_time_bounds":
                lo, hi = v
                if not (0 < lo <= hi < math.inf):
                    raise ValueError(f"velocity_time_bounds must be 0 < lo <= hi, got {v!r}")
            elif isinstance(v, float) and not (math.isfinite(v) and v >= 0):
                raise ValueError(f"{f.name} must be a finite number >= 0, got {v!r}")
        if not self.motion_damping < 1.0:
            raise ValueError(f"motion_damping must be < 1, got {self.motion_damping}")
        if self.motion_order not in (3, 4):
            raise ValueError(f"motion_order must be 3 or 4, got {self.motion_order!r}")
        if self.motion_bands not in (1, 2):
            raise ValueError(f"motion_bands must be 1 or 2, got {self.motion_bands!r}")
        if not self.slow_band_ratio > 0:
            raise ValueError(f"slow_band_ratio must be > 0, got {self.slow_band_ratio!r}")
        if self.gyro_settle_start_samples is not None and not (
                isinstance(self.gyro_settle_start_samples, int)
                and self.gyro_settle_start_samples >= 0):
            raise ValueError("gyro_settle_start_samples must be None or an integer >= 0, got "
                             f"{self.gyro_settle_start_samples!r}")
        if self.imu_filter_order < 0:
            raise ValueError(f"imu_filter_order must be >= 0, got {self.imu_filter_order}")

    def samples_per_update(self, rate_hz: float) -> int:
        """Samples between filter updates at this sample rate: update_every if set, else
        round(rate_hz / update_hz) (ValueError if that is less than one sample)."""
        if self.update_every is not None:
            return self.update_every
        k = round(rate_hz / self.update_hz)
        if k < 1:
            raise ValueError(f"update_hz {self.update_hz:g} is above the sample rate "
                             f"{rate_hz:g} Hz: at most one update per sample")
        return int(k)

    def vector(self, rate: float, alpha_w2: float, force_w2: float, has_sos: bool) -> F64:
        c = np.zeros(fk.N_CFG)
        c[fk.C_K] = self.samples_per_update(rate)
        c[fk.C_RATE] = rate
        c[fk.C_IMU_DT] = 1.0 / self.imu_rate_hz
        c[fk.C_GYRO_LIMIT] = self.gyro_range_margin * self.gyro_range_dps * DEG
        c[fk.C_GYRO_VAR] = (self.gyro_noise_dps * DEG) ** 2
        c[fk.C_GYRO_REL] = self.gyro_rel_error
        c[fk.C_BG_WALK] = (self.gyro_bias_walk_dps * DEG) ** 2
        c[fk.C_BA_WALK] = self.alpha_bias_walk**2
        c[fk.C_MAG_VAR] = self.mag_noise_rad**2
        c[fk.C_MAG_LEARN] = max(self.mag_learn_samples, 1)
        c[fk.C_MAG_LEARN_MAX] = max(self.mag_learn_max_samples, self.mag_learn_samples, 1)
        c[fk.C_SF2_FLOOR] = self.force_noise_floor_n**2
        c[fk.C_NOISE_TIME] = max(self.noise_time_s, 1e-9)
        c[fk.C_ADAPT_TIME] = self.adapt_time_s
        c[fk.C_TAU_MIN], c[fk.C_TAU_MAX] = self.velocity_time_bounds
        c[fk.C_VC_WALK] = self.mean_velocity_walk**2
        c[fk.C_VEL_VAR] = self.velocity_noise_m_s**2
        c[fk.C_SETTLE] = self.gyro_settle_samples
        c[fk.C_SETTLE0] = (self.gyro_settle_samples if self.gyro_settle_start_samples is None
                           else self.gyro_settle_start_samples)
        c[fk.C_GAP] = 2.5 / self.imu_rate_hz
        c[fk.C_ALPHA_W2] = alpha_w2
        c[fk.C_FORCE_W2] = force_w2
        c[fk.C_SU_MIN] = self.velocity_std_floor_m_s
        c[fk.C_HAS_SOS] = 1.0 if has_sos else 0.0
        c[fk.C_ZETA] = self.motion_damping
        c[fk.C_POS_VAR] = self.position_noise_m**2
        c[fk.C_GATE2] = self.manoeuvre_gate**2 if self.manoeuvre_gate > 0 else math.inf
        c[fk.C_PC_WALK] = self.mean_path_walk**2
        c[fk.C_NO_YAW] = 0.0 if self.velocity_updates_yaw else 1.0
        c[fk.C_TAU_FROM_Y] = 1.0 if self.motion_time_from_displacement else 0.0
        c[fk.C_ORDER] = self.motion_order
        c[fk.C_BANDS] = self.motion_bands
        c[fk.C_WARM] = self.warm_time_s
        c[fk.C_WARM_GAIN] = self.warm_gain
        c[fk.C_WARM_SIGMA] = 1.0 if self.warm_sigma_only else 0.0
        c[fk.C_VAR_MARGIN] = self.variance_margin
        return c


def mount_matrix(imu_mount: npt.ArrayLike | None) -> F64:
    """R (3, 3) mapping IMU-frame vectors to the pedestal frame, from [x, y, z, w]."""
    if imu_mount is None:
        return np.eye(3)
    q = np.asarray(imu_mount, dtype=float)
    if q.shape != (4,) or not np.all(np.isfinite(q)) or not np.linalg.norm(q) > 0:
        raise ValueError(f"imu_mount must be a quaternion [x, y, z, w], got {imu_mount!r}")
    out: F64 = quat_ops.to_matrix(quat_ops.normalize(q))
    return out


COUNTERS = ("imu_used", "imu_dropped_nonfinite", "imu_dropped_saturated",
            "imu_dropped_late", "imu_dropped_out_of_order", "imu_mag_dropped_nonfinite",
            "imu_pending")


class FusedIntegrator(Magnus4Integrator):
    """The magnus4 integrator with the error-state Kalman filter in the loop.

    Use: `set_rows(x)` (the decoder's (12, L) rows of the samples from `done` on: F_a/m,
    alpha_b, the 6 residuals), then `push(alpha)` as the base class; `sigma` holds the
    (2, n) tilt/yaw sigma of the samples returned by the last push. `queue_imu(imu)` adds
    reference-IMU samples (validated, bad ones counted and dropped).
    """

    def __init__(self, rate_hz: float, gravity: F64, decode_rows: F64, residual_rows: F64,
                 mask: npt.NDArray[np.bool_], config: AttitudeConfig | None = None,
                 imu_mount: npt.ArrayLike | None = None) -> None:
        super().__init__(rate_hz, None, kernel="numba")
        self.config = config if config is not None else AttitudeConfig()
        cfg = self.config
        self.rate = float(rate_hz)
        self.update_every = cfg.samples_per_update(self.rate)  # resolved: samples per update
        g = np.asarray(gravity, dtype=float)
        gn = float(np.linalg.norm(g))
        if not gn > 0:
            raise ValueError("the fused attitude needs a non-zero gravity vector")
        self.g = g.copy()
        self.gu = g / gn
        self.mount = np.ascontiguousarray(mount_matrix(imu_mount).reshape(9))
        self._sos = np.zeros((0, 6))
        if cfg.imu_filter_order > 0 and math.isfinite(cfg.imu_bandwidth_hz) \
                and cfg.imu_bandwidth_hz > 0:
            if cfg.imu_bandwidth_hz >= 0.5 * cfg.imu_rate_hz:
                raise ValueError(f"imu_bandwidth_hz {cfg.imu_bandwidth_hz} needs imu_rate_hz "
                                 f"above {2 * cfg.imu_bandwidth_hz}")
            from scipy.signal import butter, sosfilt_zi

            self._sos = np.ascontiguousarray(butter(cfg.imu_filter_order, cfg.imu_bandwidth_hz,
                                                    fs=cfg.imu_rate_hz, output="sos"))
            self._zi_unit = np.ascontiguousarray(sosfilt_zi(self._sos))
        else:
            self._zi_unit = np.zeros((0, 2))
        self.zi = np.zeros((self._sos.shape[0], 2, 3))
        self.set_weights(decode_rows, residual_rows, mask)
        # filter state
        n = fk.N_ERR
        self.p = np.zeros((n, n))
        tilt, yaw = cfg.initial_tilt_rad, cfg.initial_yaw_rad
        self.p[fk.TH:fk.TH + 3, fk.TH:fk.TH + 3] = (
            tilt**2 * (np.eye(3) - np.outer(self.gu, self.gu))
            + yaw**2 * np.outer(self.gu, self.gu))
        self.p[fk.OM:fk.OM + 3, fk.OM:fk.OM + 3] = np.eye(3) * cfg.initial_rate_rad_s**2
        self.p[fk.BA:fk.BA + 3, fk.BA:fk.BA + 3] = np.eye(3) * cfg.alpha_bias_rad_s2**2
        self.p[fk.BG:fk.BG + 3, fk.BG:fk.BG + 3] = np.eye(3) * (cfg.gyro_bias_dps * DEG)**2
        sv2 = cfg.velocity_std_m_s**2
        tau1 = cfg.velocity_time_s
        two = cfg.motion_bands == 2
        tau2 = tau1 * cfg.slow_band_ratio
        sv2_1 = 0.5 * sv2 if two else sv2  # the initial variance split over the bands
        # The motion (w, z, y, u per band) per axis from its stationary covariance (as in
        # decoder.fused_kernel._update); at rest at the start, so the mean velocity is
        # c = -(u(0) + u2(0)) and the mean path -(y(0) + y2(0)) (plus a little
        # independent uncertainty).
        sig = np.zeros((8, 8))
        fk._motion_model(1.0 / tau1, cfg.motion_damping, sv2_1, cfg.motion_order == 4,
                         sig[:4, :4])
        if two:
            fk._motion_model(1.0 / tau2, cfg.motion_damping, sv2_1, False, sig[4:, 4:])
        for i in range(3):
            idx = [fk.VW + i, fk.VZ + i, fk.VY + i, fk.VU + i,
                   fk.VZ2 + i, fk.VY2 + i, fk.VU2 + i, fk.VC + i, fk.PC + i]
            j = np.zeros((9, 8))
            for k in range(4):
                j[k, k] = 1.0
            j[4, 5] = j[5, 6] = j[6, 7] = 1.0  # band 2 has no w
            j[7, 3] = j[7, 7] = -1.0  # c = -u(0) - u2(0)
            j[8, 2] = j[8, 6] = -1.0  # mean path = -y(0) - y2(0)
            blk = j @ sig @ j.T
            blk[7, 7] += 1e-3 * sv2
            blk[8, 8] += 1e-3 * (sig[2, 2] + sig[6, 6])
            self.p[np.ix_(idx, idx)] = blk
        self.s = np.zeros(fk.N_STATE)
        self.s[fk.S_SU2:fk.S_SU2 + 3] = sv2_1
        self.s[fk.S_TAU:fk.S_TAU + 3] = tau1
        self.s[fk.S_SV2:fk.S_SV2 + 3] = sv2
        self.s[fk.S_SA2:fk.S_SA2 + 3] = sv2_1 / tau1**2 + (sv2_1 / tau2**2 if two else 0.0)
        self.s[fk.S_SY2:fk.S_SY2 + 3] = sv2_1 * tau1**2 + (sv2_1 * tau2**2 if two else 0.0)
        if two:
            self.s[fk.S_SU22:fk.S_SU22 + 3] = sv2_1
            self.s[fk.S_TAU2:fk.S_TAU2 + 3] = tau2
            self.s[fk.S_SVLO:fk.S_SVLO + 3] = sv2_1
            self.s[fk.S_SVHI:fk.S_SVHI + 3] = sv2_1
        self.s[fk.S_SF2] = -1.0
        self.s[fk.S_LAST_T] = -math.inf
        self.s[fk.S_SIG] = tilt * math.sqrt(2.0)
        self.s[fk.S_SIG + 1] = yaw
        self.s[fk.S_YAW0] = yaw**2
        self.s[fk.S_MREFV] = -1.0
        self.acc = np.zeros(fk.N_ACC)
        self.offset = 0  # global index of this stream's sample 0 (restored streams)
        self.counters = {k: 0 for k in COUNTERS}
        self._used = np.zeros(1, dtype=np.int64)
        self._q_t = np.zeros(0)
        self._q_gyro = np.zeros((0, 3))
        self._q_mag = np.zeros((0, 3))
        self._q_ok = np.zeros(0, dtype=np.int64)
        self._last_t = -math.inf  # last queued IMU time
        self._rows = np.zeros((12, 0))
        self.sigma = np.zeros((2, 0))
        self._fused = self._run

    # -- configuration -------------------------------------------------------------------
    def set_weights(self, decode_rows: F64, residual_rows: F64,
                    mask: npt.NDArray[np.bool_]) -> None:
        """Noise gains from the decoder's matrices (rows 0-5: F_a/m, alpha_b per N;
        residual rows per N) and the channels in use."""
        d = np.asarray(decode_rows)[:, mask]
        r = np.asarray(residual_rows)[:, mask]
        self._force_w2 = float(np.mean(np.sum(d[:3] ** 2, axis=1)))
        self._alpha_w2 = float(np.mean(np.sum(d[3:6] ** 2, axis=1)))
        w2 = np.sum(r**2, axis=1)  # noise gain of each residual row
        self.m6 = np.ascontiguousarray(np.where(w2 > 0, 0.5 / np.where(w2 > 0, w2, 1.0), 0.0))
        self.cfg = self.config.vector(self.rate, self._alpha_w2, self._force_w2,
                                      self._sos.shape[0] > 0)

    def set_rows(self, x: F64) -> None:
        """Decoded rows (12, L) of the samples from `done` on (F_a/m, alpha_b, residuals)."""
        self._rows = x

    # -- IMU input -----------------------------------------------------------------------
    def queue_imu(self, imu: ImuInput) -> None:
        """Validate and queue IMU samples; bad ones are counted and dropped."""
        t, gyro, mag = imu.arrays()
        if t.shape[0] == 0:
            return
        # one compiled pass (fused_kernel.imu_screen): a few dozen numpy calls on ~200
        # samples a block were ~100 us of it (5 us per 50 force samples, BENCHMARKS.md)
        counts = np.zeros(5, dtype=np.int64)
        limit = self.config.gyro_range_margin * self.config.gyro_range_dps * DEG
        self._q_t, self._q_gyro, self._q_mag, self._q_ok, last = fk.imu_screen(
            t, gyro, mag, imu.mag is not None, self._last_t, self.rate,
            (self.done - 1) + 1e-9, limit, self._q_t, self._q_gyro, self._q_mag, self._q_ok,
            counts)
        self._last_t = float(last)
        for name, c in zip(("imu_dropped_nonfinite", "imu_dropped_out_of_order",
                            "imu_dropped_late", "imu_dropped_saturated",
                            "imu_mag_dropped_nonfinite"), counts.tolist(), strict=True):
            self.counters[name] += c

    def attitude_counters(self) -> dict[str, int]:
        out = dict(self.counters)
        out["imu_used"] = int(self._used[0])
        out["imu_pending"] = int(self._q_t.shape[0])
        return out

    # -- the block computation (called by Magnus4Integrator.push) ------------------------
    def _run(self, a: F64, a0: int, lo: int, m: int, total: int, first: int
             ) -> tuple[F64, F64]:
        last = lo + max(m, 0)
        n = last - first + 1
        q = np.empty((n, 4))
        w = np.empty((3, n))
        sig = np.empty((2, n))
        chain = np.ascontiguousarray(self.chain, dtype=float)
        omega = np.ascontiguousarray(self.omega, dtype=float)
        # a must be C-contiguous for the compiled magnus4 kernel
        a_c = np.ascontiguousarray(a)
        used = fk.fused_block(
            a_c, a0, lo, max(m, 0), total, self.coef, self.taps, self.h, omega, chain,
            RENORM_EVERY, first, self.offset, self._rows, self.s, self.p, self.acc, self.cfg,
            self.g, self.gu, self.m6, self._q_t, self._q_gyro, self._q_mag, self._q_ok,
            self.mount, self._sos, self.zi, self._zi_unit, self._used, q, w, sig)
        if used:
            self._q_t = self._q_t[used:]
            self._q_gyro = np.ascontiguousarray(self._q_gyro[used:])
            self._q_mag = np.ascontiguousarray(self._q_mag[used:])
            self._q_ok = self._q_ok[used:]
        self.chain = chain
        self.sigma = sig
        return q, w

    def push(self, alpha: F64, final: bool = False) -> tuple[F64, F64]:
        self.sigma = np.zeros((2, 0))
        return super().push(alpha, final)

    # -- snapshot ------------------------------------------------------------------------
    def state(self) -> dict[str, Any]:
        """JSON-serialisable filter state after the last finished sample (done - 1)."""
        ref = (self.done - 1) / self.rate  # the new stream's sample 0 is this sample
        pend_t = (self._q_t - ref).tolist()
        s = self.s.copy()
        if math.isfinite(s[fk.S_LAST_T]):
            s[fk.S_LAST_T] -= ref
        return {
            "version": STATE_VERSION,
            "rate_hz": self.rate,
            "update_every": self.update_every,  # resolved (samples), whatever set it
            "phase": int((self.offset + self.done - 1) % self.update_every),
            "p": self.p.tolist(),
            "s": [float(v) if math.isfinite(v) else None for v in s],
            "acc": self.acc.tolist(),
            "zi": self.zi.tolist(),
            "counters": self.attitude_counters(),
            "imu_pending": {"t_s": pend_t, "gyro": self._q_gyro.tolist(),
                            "mag": self._q_mag.tolist(), "ok": self._q_ok.tolist()},
            "config": {k: (list(v) if isinstance(v, tuple) else v)
                       for k, v in asdict(self.config).items()},
        }

    def restore(self, state: dict[str, Any], gap_s: float = 0.0) -> None:
        """Continue from `state()` of a previous stream; this stream's sample 0 is the
        previous stream's last finished sample (its quat and body rate given to
        set_state). Only before the first push."""
        if self.seen:
            raise RuntimeError("restore() after samples were pushed")
        try:
            if int(state["version"]) != STATE_VERSION:
                raise ValueError(f"attitude state version {state['version']!r} not supported")
            if float(state["rate_hz"]) != self.rate or \
                    int(state["update_every"]) != self.update_every:
                raise ValueError(
                    f"attitude state from a stream with another rate or update interval "
                    f"({float(state['rate_hz']):g} Hz, an update every "
                    f"{int(state['update_every'])} samples; this stream: {self.rate:g} Hz, "
                    f"every {self.update_every})")
            p = np.array(state["p"], dtype=float)
            s = np.array([math.nan if v is None else v for v in state["s"]], dtype=float)
            acc = np.array(state["acc"], dtype=float)
            zi = np.array(state["zi"], dtype=float).reshape(self.zi.shape)
            phase = int(state["phase"])
            pend = state["imu_pending"]
            qt = np.array(pend["t_s"], dtype=float).reshape(-1)
            qg = np.array(pend["gyro"], dtype=float).reshape(-1, 3)
            qm = np.array(pend["mag"], dtype=float).reshape(-1, 3)
            qo = np.array(pend["ok"], dtype=np.int64).reshape(-1)
            counters = {k: int(v) for k, v in state["counters"].items()}
        except (KeyError, TypeError, ValueError) as e:
            raise ValueError(f"not a valid attitude state: {e}") from e
        if p.shape != self.p.shape or s.shape != self.s.shape or acc.shape != self.acc.shape:
            raise ValueError("not a valid attitude state: array sizes differ")
        if np.isnan(s[fk.S_LAST_T]):
            s[fk.S_LAST_T] = -math.inf
        if gap_s > 0:  # samples lost between the streams: uncertainty grows meanwhile
            sf2 = max(s[fk.S_SF2], self.config.force_noise_floor_n**2)
            q_a = sf2 * self._alpha_w2 / self.rate
            p[fk.TH:fk.TH + 3, fk.TH:fk.TH + 3] += np.eye(3) * q_a * gap_s**3 / 3.0
            p[fk.OM:fk.OM + 3, fk.OM:fk.OM + 3] += np.eye(3) * q_a * gap_s
            s[fk.S_LAST_T] = -math.inf
        self.p, self.s, self.acc, self.zi = p, s, acc, np.ascontiguousarray(zi)
        self.s[fk.S_SKIP0] = 1.0
        # sample 0 here is the previous stream's sample with phase `phase`
        self.offset = phase
        self._q_t, self._q_gyro, self._q_mag, self._q_ok = (
            qt, np.ascontiguousarray(qg), np.ascontiguousarray(qm), qo)
        self._last_t = float(qt[-1]) if qt.shape[0] else (
            float(s[fk.S_LAST_T]) if math.isfinite(s[fk.S_LAST_T]) else -math.inf)
        self._used[0] = counters.get("imu_used", 0)
        for k in COUNTERS:
            if k in counters and k not in ("imu_used", "imu_pending"):
                self.counters[k] = counters[k]
