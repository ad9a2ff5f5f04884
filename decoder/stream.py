"""Streaming and one-shot decoding: branch forces -> motion, residuals and health flags.

`StreamDecoder.push(block)` takes (N, 12) forces (N >= 0, any N per call), carries
all state, and returns the samples it can finish: with "magnus4" (one sample of
look-ahead) every sample but the last one received so far; with "paper" all of
them. `flush()` returns the rest and ends the stream. Concatenated outputs do not
depend on the block boundaries (to rounding, ~1e-15 relative); `decode()` pushes
everything (in chunks of DECODE_CHUNK samples) and flushes.

Per sample: tare offsets are subtracted; [F_a, F_e] comes from the equilibrium rows
(eqs. 1-2) or, with a channel mask, from the least-squares fit of the 6-dimensional
FDE force subspace to the healthy channels (pinv of the healthy rows of C^-1);
the 6 compatibility residuals (eq. 16, scaled by mean k) are divided by m*9.80665 N;
then the attitude estimator gives R01, and a = R01 F_a / m + g, e = R01 alpha_b.
The body-frame outputs `specific_force` = F_a / m and `eps_body` = alpha_b are algebraic
in the forces (no integration, no drift). `attitude` chooses the estimator
(decoder.attitude): "integrate" (the orientation integrated from alpha_b only: the
paper's figures) or "fused" (the same integration corrected by an error-state Kalman
filter from the ground-frame velocity condition, the reference IMU's gyro and
magnetometer; the default with method "magnus4").

Non-finite input: `nonfinite="raise"` (default of `decode`) raises ValueError naming
the sample and channel; `nonfinite="hold"` (default of `StreamDecoder`, for the
service) replaces the sample by the previous valid one (the model's rest forces if
there is none yet), sets FLAG_NONFINITE and goes on, so one bad sample cannot
poison the state. Masked channels are ignored (they may hold NaN).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt

from decoder import quaternion as quat_ops
from decoder.attitude import (
    ATTITUDES,
    DEFAULT_ATTITUDE,
    AttitudeConfig,
    FusedIntegrator,
    ImuInput,
)
from decoder.health import (
    FLAG_END,
    FLAG_MASKED,
    FLAG_NONFINITE,
    HealthConfig,
    HealthMonitor,
    column_absmax,
)
from decoder.ide import (
    DEFAULT_KERNEL,
    DEFAULT_METHOD,
    KERNELS,
    METHODS,
    Magnus4Integrator,
    PaperIntegrator,
)
from decoder.model import SensorModel

F64 = npt.NDArray[np.float64]
DECODE_CHUNK = 1024  # samples per internal push of decode() (cache-sized)
U32 = npt.NDArray[np.uint32]
BOOL = npt.NDArray[np.bool_]


@dataclass
class DecodeResult:
    """Decoded samples `start` .. `start + len - 1` of a stream.

    acc (N, 3) m/s^2 and eps (N, 3) rad/s^2: pedestal accelerations, ground frame;
    quat (N, 4) [x, y, z, w]: R01 (unit for magnus4; as integrated, not
    renormalised, for paper); body_rate (N, 3) rad/s, pedestal frame; residuals
    (N, 6) normalised compatibility residuals (dimensionless); flags (N,) uint32
    (bits in decoder.health). Body frame, from the equilibrium rows alone (no
    integration): specific_force (N, 3) m/s^2 = F_a / m = R01^T (a - g); eps_body (N, 3)
    rad/s^2 = alpha_b. attitude_sigma (N, 2) rad: 1-sigma tilt (RMS of the attitude
    error's horizontal part) and yaw (about gravity) of the "fused" estimator; NaN for
    "integrate" (no uncertainty model). attitude: the estimator. The float arrays may be
    transposed views (Fortran order) of the decoder's component-major work arrays.
    """

    acc: F64
    eps: F64
    quat: F64
    body_rate: F64
    residuals: F64
    flags: U32
    start: int = 0
    method: str = DEFAULT_METHOD
    specific_force: F64 = field(default_factory=lambda: np.zeros((0, 3)))
    eps_body: F64 = field(default_factory=lambda: np.zeros((0, 3)))
    attitude_sigma: F64 = field(default_factory=lambda: np.zeros((0, 2)))
    attitude: str = "integrate"

    def __post_init__(self) -> None:
        # Results built without the body-frame fields (older callers): NaN of the right length.
        n = len(self)
        for name, width in (("specific_force", 3), ("eps_body", 3), ("attitude_sigma", 2)):
            if getattr(self, name).shape[0] != n:
                setattr(self, name, np.full((n, width), np.nan))

    def __len__(self) -> int:
        return int(self.acc.shape[0])

    @staticmethod
    def empty(start: int = 0, method: str = DEFAULT_METHOD,
              attitude: str = "integrate") -> DecodeResult:
        z3 = np.zeros((0, 3))
        return DecodeResult(z3, z3.copy(), np.zeros((0, 4)), z3.copy(), np.zeros((0, 6)),
                            np.zeros(0, dtype=np.uint32), start, method, z3.copy(), z3.copy(),
                            np.zeros((0, 2)), attitude)

    @staticmethod
    def concatenate(parts: list[DecodeResult]) -> DecodeResult:
        """Consecutive results joined into one."""
        if not parts:
            return DecodeResult.empty()
        cat = np.concatenate
        return DecodeResult(
            acc=cat([p.acc for p in parts]), eps=cat([p.eps for p in parts]),
            quat=cat([p.quat for p in parts]), body_rate=cat([p.body_rate for p in parts]),
            residuals=cat([p.residuals for p in parts]), flags=cat([p.flags for p in parts]),
            start=parts[0].start, method=parts[0].method,
            specific_force=cat([p.specific_force for p in parts]),
            eps_body=cat([p.eps_body for p in parts]),
            attitude_sigma=cat([p.attitude_sigma for p in parts]),
            attitude=parts[0].attitude,
        )


def _validate_mask(mask: npt.ArrayLike | None) -> BOOL:
    if mask is None:
        return np.ones(12, dtype=bool)
    arr = np.asarray(mask)
    if arr.shape != (12,) or arr.dtype != bool:
        raise ValueError(f"mask must be 12 booleans (True = healthy), got {mask!r}")
    return arr.copy()


class StreamDecoder:
    """Decoder for a stream of force blocks (see the module docstring).

    Args:
        model: the sensor.
        rate: sample rate, Hz.
        method: "magnus4" (default) or "paper".
        mask: (12,) bool, True for channels to use; None = all. At least 6 channels
            whose FDE rows have rank 6 are needed.
        tare: (12,) N offsets subtracted from every sample (see decoder.drift.tare).
        leak_hz: corner frequency of the body-rate leak, Hz (magnus4 only); None: off.
        health: detector thresholds (decoder.health.HealthConfig).
        nonfinite: "hold" (default) or "raise".
        kernel: "numba" (default) or "numpy": the implementation of magnus4's
            integrator and of the rotation of a and e (decoder.kernel; "numpy" is the
            vectorised reference). Ignored by "paper"; "fused" needs "numba".
        attitude: "fused" or "integrate" (decoder.attitude). None (default): "fused" with
            method "magnus4", "integrate" with "paper" (which supports nothing else).
            "fused" rejects leak_hz (the filter bounds the drift itself).
        imu_mount: quaternion [x, y, z, w] mapping IMU-frame vectors to the pedestal
            frame (identity by default). "fused" only.
        attitude_config: decoder.attitude.AttitudeConfig (tuning of "fused").

    Fused-attitude extras: `push(..., imu=ImuInput(...))` feeds reference-IMU samples
    (times on this stream's clock: force sample i at i / rate; they may come with the
    force block that covers their time or earlier; samples whose time the filter has
    already passed are dropped as late). `attitude_counters()` counts used and dropped
    IMU samples. `attitude_state()` returns a JSON-serialisable snapshot of the filter
    (plain floats and lists) after the last returned sample; a new StreamDecoder resumes
    from it with `set_state(res.quat[-1], res.body_rate[-1], attitude_state=snapshot)`
    before its first push (its sample 0 then stands for that last returned sample).
    """

    def __init__(self, model: SensorModel, rate: float, method: str = DEFAULT_METHOD,
                 mask: npt.ArrayLike | None = None, tare: npt.ArrayLike | None = None,
                 leak_hz: float | None = None, health: HealthConfig | None = None,
                 nonfinite: str = "hold", kernel: str = DEFAULT_KERNEL,
                 attitude: str | None = None, imu_mount: npt.ArrayLike | None = None,
                 attitude_config: AttitudeConfig | None = None) -> None:
        if not isinstance(model, SensorModel):
            raise ValueError(f"model must be a SensorModel, got {type(model).__name__}")
        try:
            rate_f = float(rate)
        except (TypeError, ValueError):
            raise ValueError(f"rate must be a positive finite number (Hz), got {rate!r}") from None
        if not (math.isfinite(rate_f) and rate_f > 0):
            raise ValueError(f"rate must be a positive finite number (Hz), got {rate!r}")
        if method not in METHODS:
            raise ValueError(f"method must be one of {METHODS}, got {method!r}")
        if kernel not in KERNELS:
            raise ValueError(f"kernel must be one of {KERNELS}, got {kernel!r}")
        if nonfinite not in ("hold", "raise"):
            raise ValueError(f"nonfinite must be 'hold' or 'raise', got {nonfinite!r}")
        if attitude is None:
            attitude = DEFAULT_ATTITUDE if method == "magnus4" else "integrate"
        if attitude not in ATTITUDES:
            raise ValueError(f"attitude must be one of {ATTITUDES}, got {attitude!r}")
        if attitude == "fused":
            if method != "magnus4":
                raise ValueError(f"attitude 'fused' needs method 'magnus4' (method {method!r} "
                                 "supports only attitude='integrate')")
            if kernel != "numba":
                raise ValueError("attitude 'fused' needs kernel 'numba'")
            if leak_hz is not None:
                raise ValueError("leak_hz is only supported with attitude='integrate' (the "
                                 "fused filter bounds the drift itself)")
        if attitude_config is not None and not isinstance(attitude_config, AttitudeConfig):
            raise ValueError(f"attitude_config must be an AttitudeConfig, got "
                             f"{type(attitude_config).__name__}")
        if leak_hz is not None:
            if method != "magnus4":
                raise ValueError("leak_hz is only supported by method 'magnus4'")
            if not (math.isfinite(leak_hz) and leak_hz > 0):
                raise ValueError(f"leak_hz must be a positive finite number, got {leak_hz!r}")
        offsets = np.zeros(12) if tare is None else np.asarray(tare, dtype=float)
        if offsets.shape != (12,) or not np.all(np.isfinite(offsets)):
            raise ValueError(f"tare must be 12 finite offsets in N, got {tare!r}")
        self.model = model
        self.rate = rate_f
        self.method = method
        self.nonfinite = nonfinite
        self.offsets = offsets
        self.inv_mass, self.alpha_gain = model.wrench_to_motion()
        self.attitude = attitude
        self.integrator: Magnus4Integrator | PaperIntegrator
        self._fused: FusedIntegrator | None = None
        if attitude == "fused":
            # its noise weights are set in set_mask (below)
            self._fused = FusedIntegrator(rate_f, model.g, np.zeros((6, 12)), np.zeros((6, 12)),
                                          np.ones(12, dtype=bool), attitude_config, imu_mount)
            self.integrator = self._fused
        elif method == "magnus4":
            self.integrator = Magnus4Integrator(rate_f, leak_hz, kernel=kernel)
        else:
            self.integrator = PaperIntegrator(rate_f, model.mass, model.half_edge)
        self._scaled = method == "magnus4"  # see set_mask
        self.kernel = kernel
        self._rotate_pairs: Callable[[F64, F64, F64, F64], None] | None = None
        self._g = np.array(model.g, dtype=float)  # a writable copy (numba signature)
        if self._scaled and kernel == "numba":
            from decoder import kernel as _kernel

            self._rotate_pairs = _kernel.rotate_pairs
        self.received = 0  # samples pushed
        self.emitted = 0  # samples returned
        self.closed = False
        self._pending_x = np.zeros((12, 0))
        self._pending_flags = np.zeros(0, dtype=np.uint32)
        self._last_good = model.rest_forces() + offsets
        self.set_mask(mask)
        self.health = HealthMonitor(self.residual_matrix, health)

    def set_mask(self, mask: npt.ArrayLike | None) -> None:
        """Use only the channels where `mask` is True from the next push on."""
        m = _validate_mask(mask)
        model = self.model
        p = model.forward
        if m.all():
            w = np.array(model.equilibrium)
        else:
            if m.sum() < 6 or np.linalg.matrix_rank(p[m]) < 6:
                raise ValueError(f"mask leaves channels {np.flatnonzero(m) + 1} whose forces "
                                 "do not determine the motion (need rank 6)")
            w = np.zeros((6, 12))
            w[:, m] = np.linalg.pinv(p[m])
        # Residuals of the forces with masked channels replaced by their FDE fit.
        fill = np.diag(m.astype(float)) + np.diag((~m).astype(float)) @ p @ w
        self.mask = m
        self._masked = not m.all()
        self.decode_matrix = w  # (6, 12): [F_a, F_e] = decode_matrix @ f
        self.residual_matrix = model.compatibility @ fill / model.force_scale  # (6, 12)
        self._map = np.vstack([w, self.residual_matrix])
        if self._scaled:  # magnus4 needs only F_a / m and alpha_b: fold the gains in
            self._map[:3] *= self.inv_mass
            self._map[3:6] *= self.alpha_gain
        tare = self._map @ self.offsets
        self._map_offsets = tare[:, None] if np.any(self.offsets) else None
        if hasattr(self, "health"):
            self.health.set_residual_matrix(self.residual_matrix)
        if getattr(self, "_fused", None) is not None:
            assert self._fused is not None
            self._fused.set_weights(self._map[:6], self._map[6:], m)

    def set_state(self, quat: npt.ArrayLike, body_rate: npt.ArrayLike,
                  attitude_state: dict[str, Any] | None = None, gap_s: float = 0.0) -> None:
        """Start from orientation `quat` (4,) [x, y, z, w] and body rate (3,) rad/s instead
        of rest, e.g. to continue a stream across lost samples. Only before the first push.

        attitude_state: a previous stream's `attitude_state()` ("fused" only): the filter
        (covariance, biases, velocity model, IMU low-pass, magnetic reference, counters)
        continues from it; sample 0 of this stream stands for the previous stream's last
        returned sample (pass that sample's quat and body_rate, or a state bridged over
        a gap of `gap_s` seconds, over which the attitude uncertainty is grown)."""
        q = np.asarray(quat, dtype=float)
        w = np.asarray(body_rate, dtype=float)
        if q.shape != (4,) or not np.all(np.isfinite(q)) or not np.linalg.norm(q) > 0:
            raise ValueError(f"quat must be 4 finite numbers, not all zero, got {quat!r}")
        if w.shape != (3,) or not np.all(np.isfinite(w)):
            raise ValueError(f"body_rate must be 3 finite numbers (rad/s), got {body_rate!r}")
        if self.received:
            raise RuntimeError("set_state() after samples were pushed")
        if attitude_state is not None:
            if self._fused is None:
                raise ValueError("attitude_state needs attitude='fused'")
            self._fused.restore(attitude_state, gap_s=float(gap_s))
        self.integrator.set_state(q, w)

    def attitude_state(self) -> dict[str, Any]:
        """JSON-serialisable snapshot of the fused filter after the last returned sample
        (see set_state). Plain floats, ints, lists and dicts; no arrays, no pickle."""
        if self._fused is None:
            raise RuntimeError("attitude_state() needs attitude='fused'")
        return self._fused.state()

    def attitude_counters(self) -> dict[str, int]:
        """IMU samples used and dropped (by reason) by the fused filter; zeros otherwise.
        Keys: imu_used, imu_dropped_nonfinite, imu_dropped_saturated, imu_dropped_late,
        imu_dropped_out_of_order, imu_mag_dropped_nonfinite, imu_pending."""
        from decoder.attitude import COUNTERS

        if self._fused is None:
            return {k: 0 for k in COUNTERS}
        return self._fused.attitude_counters()

    @property
    def lookahead(self) -> int:
        """Samples held back by push() until later samples (or flush) arrive."""
        return self.integrator.lookahead

    def _prepare(self, forces: npt.ArrayLike) -> tuple[F64, U32, F64]:
        """Validated forces (N, 12) with masked channels zeroed and bad samples held,
        their flags, and max |force| per channel (12,) (for the health monitor)."""
        f = np.asarray(forces, dtype=float)
        if f.ndim != 2 or f.shape[1] != 12:
            raise ValueError(f"forces must have shape (N, 12), got {f.shape}")
        flags = np.zeros(f.shape[0], dtype=np.uint32)
        if self._masked:
            f = f.copy()
            f[:, ~self.mask] = 0.0
        absmax = column_absmax(f)
        if not absmax.max(initial=0.0) < math.inf:  # NaN or inf somewhere (they propagate)
            finite = np.isfinite(f)
            valid = finite.all(axis=1)
            if self.nonfinite == "raise":
                row, col = np.argwhere(~finite)[0]
                raise ValueError(f"forces has a non-finite value {f[row, col]!r} at "
                                 f"sample {self.received + row}, channel {col + 1}")
            f = f.copy()
            last = np.maximum.accumulate(np.where(valid, np.arange(f.shape[0]), -1))
            bad = np.flatnonzero(~valid)
            src = last[bad]
            f[bad] = np.where(src[:, None] >= 0, f[np.maximum(src, 0)], self._last_good)
            flags[bad] |= np.uint32(FLAG_NONFINITE)
            absmax = column_absmax(f)
        if f.shape[0]:
            self._last_good = f[-1].copy()
        return f, flags, absmax

    def push(self, forces: npt.ArrayLike, saturated: npt.ArrayLike | None = None,
             imu: ImuInput | None = None) -> DecodeResult:
        """Decode a block of branch forces (N, 12) N; returns the finished samples.

        `saturated` (N, 12) bool (e.g. ForceBlock.saturated) adds FLAG_SATURATED.
        `imu`: reference-IMU samples for the fused attitude (ignored by "integrate").
        """
        if self.closed:
            raise RuntimeError("push() after flush(): the stream has ended")
        if imu is not None and self._fused is not None:
            self._fused.queue_imu(imu)
        raw, flags, absmax = self._prepare(forces)
        sat = None
        if saturated is not None:
            sat = np.asarray(saturated, dtype=bool)
            if sat.shape != raw.shape:
                raise ValueError(f"saturated must have shape {raw.shape}, got {sat.shape}")
        # One 12x12 product: rows 0-2 F_a, 3-5 F_e (magnus4: a - g and alpha_b, the
        # gains folded into the matrix), 6-11 normalised residuals; written after the
        # samples held back from the previous push, so that no concatenate is needed.
        p = self._pending_x.shape[1]
        x = np.empty((12, p + raw.shape[0]))
        x[:, :p] = self._pending_x
        new = x[:, p:]
        np.matmul(self._map, raw.T, out=new)
        if self._map_offsets is not None:
            new -= self._map_offsets
        self.health.update(raw, new[6:].T, sat, absmax=absmax, flags=flags)
        if self._masked:
            flags |= np.uint32(FLAG_MASKED)
        self.received += raw.shape[0]
        if self._fused is not None:
            self._fused.set_rows(x)
        if isinstance(self.integrator, Magnus4Integrator):
            quat, rate = self.integrator.push(new[3:6])
        else:
            quat, rate = self.integrator.push_wrench(new[3:6])
        if p:
            flags = np.concatenate([self._pending_flags, flags])
        return self._emit(x, flags, quat, rate)

    def flush(self) -> DecodeResult:
        """Finish the samples held back for look-ahead and end the stream."""
        if self.closed:
            return DecodeResult.empty(self.emitted, self.method, self.attitude)
        self.closed = True
        if self._fused is not None:
            self._fused.set_rows(self._pending_x)
        if isinstance(self.integrator, Magnus4Integrator):
            quat, rate = self.integrator.push(np.zeros((3, 0)), final=True)
        else:
            quat, rate = np.zeros((0, 4)), np.zeros((3, 0))
        out = self._emit(self._pending_x, self._pending_flags, quat, rate)
        if len(out) and self.method == "magnus4":
            out.flags[-1] |= np.uint32(FLAG_END)
        return out

    def _emit(self, x: F64, flags: U32, quat: F64, rate: F64) -> DecodeResult:
        """Return the first len(quat) samples of x (held-back ones included), hold the rest."""
        n = quat.shape[0]
        self._pending_x, self._pending_flags = x[:, n:], flags[n:]
        x, flags = x[:, :n], flags[:n]
        if self._rotate_pairs is not None:  # magnus4, compiled: one loop, g added, (n, 3)
            pair = np.empty((2, n, 3))
            self._rotate_pairs(quat, x, self._g, pair)
            acc, eps = pair[0], pair[1]
        elif self._scaled:  # magnus4: rows 0-5 of x are already a - g and alpha_b
            both = self._rotate(quat, x, n)
            acc = (both[0] + self.model.g[:, None]).T
            eps = both[1].T
        else:
            with np.errstate(over="ignore", invalid="ignore"):  # "paper" may overflow (drift)
                both = self._rotate(quat, x, n)
                acc = (both[0] * self.inv_mass + self.model.g[:, None]).T
                eps = (both[1] * self.alpha_gain).T
        if self._fused is not None:
            sigma = self._fused.sigma.T
        else:
            sigma = np.full((n, 2), np.nan)
        if self._scaled:
            fa, eb = x[0:3].T, x[3:6].T
        else:  # "paper": rows are F_a and F_e in N
            fa, eb = (x[0:3] * self.inv_mass).T, (x[3:6] * self.alpha_gain).T
        out = DecodeResult(acc, eps, quat, rate.T, x[6:].T, flags, self.emitted,
                           self.method, fa, eb, sigma, self.attitude)
        self.emitted += n
        return out

    @staticmethod
    def _rotate(quat: F64, x: F64, n: int) -> F64:
        """R(q) F_a and R(q) F_e (2, 3, n) (rows 0-5 of x), both in one product."""
        r = quat_ops.matrices_from_aos(quat)
        out: F64 = np.einsum("ijn,kjn->kin", r, x[:6].reshape(2, 3, n))
        return out


def decode(model: SensorModel, forces: npt.ArrayLike, rate: float,
           method: str = DEFAULT_METHOD, mask: npt.ArrayLike | None = None,
           tare: npt.ArrayLike | None = None, leak_hz: float | None = None,
           health: HealthConfig | None = None, nonfinite: str = "raise",
           saturated: npt.ArrayLike | None = None, kernel: str = DEFAULT_KERNEL,
           attitude: str | None = None, imu: ImuInput | None = None,
           imu_mount: npt.ArrayLike | None = None,
           attitude_config: AttitudeConfig | None = None) -> DecodeResult:
    """Decode a whole recording of branch forces (N, 12) N sampled at `rate` Hz.

    Same arguments as `StreamDecoder`; non-finite samples raise ValueError by default.
    `attitude` defaults to "fused" (method "magnus4"); `imu`: the reference IMU's samples
    of the whole recording (times on the force clock, sample i at i / rate), fed with
    the force chunks that cover them.
    Internally the samples are pushed in chunks of DECODE_CHUNK (cache-sized arrays
    are faster; the result does not depend on the split), then flushed.
    """
    dec = StreamDecoder(model, rate, method=method, mask=mask, tare=tare, leak_hz=leak_hz,
                        health=health, nonfinite=nonfinite, kernel=kernel, attitude=attitude,
                        imu_mount=imu_mount, attitude_config=attitude_config)
    f = np.asarray(forces, dtype=float)
    if f.ndim != 2 or f.shape[1] != 12:
        raise ValueError(f"forces must have shape (N, 12), got {f.shape}")
    sat = None if saturated is None else np.asarray(saturated, dtype=bool)
    if sat is not None and sat.shape != f.shape:
        raise ValueError(f"saturated must have shape {f.shape}, got {sat.shape}")
    # Each chunk's result is copied into the (component-major) outputs at once, so that
    # its memory is reused by the next chunk instead of piling up until a final join.
    n = f.shape[0]
    out = DecodeResult(np.empty((3, n)).T, np.empty((3, n)).T, np.empty((4, n)).T,
                       np.empty((3, n)).T, np.empty((6, n)).T, np.empty(n, dtype=np.uint32),
                       0, method, np.empty((3, n)).T, np.empty((3, n)).T, np.empty((2, n)).T,
                       dec.attitude)
    done = 0

    def put(part: DecodeResult) -> None:
        nonlocal done
        for name in ("acc", "eps", "quat", "body_rate", "residuals", "flags",
                     "specific_force", "eps_body", "attitude_sigma"):
            getattr(out, name)[done:done + len(part)] = getattr(part, name)
        done += len(part)

    imu_parts: list[ImuInput | None] = [None] * ((n + DECODE_CHUNK - 1) // DECODE_CHUNK)
    if imu is not None and dec.attitude == "fused" and imu_parts:
        # each IMU sample with the chunk that covers its time (late ones with the first)
        t, gyro, mag = imu.arrays()
        acc_imu = np.asarray(imu.acc, dtype=float)
        with np.errstate(invalid="ignore"):
            chunk = np.floor(np.nan_to_num(t * dec.rate, nan=0.0) / DECODE_CHUNK)
        chunk = np.clip(chunk, 0, len(imu_parts) - 1).astype(np.int64)
        bounds = np.searchsorted(chunk, np.arange(len(imu_parts) + 1), side="left") \
            if np.all(np.diff(chunk) >= 0) else None
        for c in range(len(imu_parts)):
            if bounds is not None:
                sel: npt.NDArray[np.intp] | slice = slice(int(bounds[c]), int(bounds[c + 1]))
            else:
                sel = np.flatnonzero(chunk == c)
            imu_parts[c] = ImuInput(t[sel], gyro[sel], acc_imu[sel],
                                    None if imu.mag is None else mag[sel])
    for c, i in enumerate(range(0, n, DECODE_CHUNK)):
        put(dec.push(f[i:i + DECODE_CHUNK], None if sat is None else sat[i:i + DECODE_CHUNK],
                     imu=imu_parts[c]))
    put(dec.flush())
    return out
