"""Compiled (numba) kernel of the fused attitude estimator (decoder.attitude).

`fused_block` runs, for one block of samples, the nominal integrator (the existing
`decoder.kernel.magnus4_block`, called on sub-chunks that end at the filter's update
samples) interleaved with the error-state Kalman filter: per sample it accumulates what
the covariance propagation and the updates need (rotation integrals, ground-frame
velocity, residual statistics, IMU innovations); at every update sample (global index
j with (j + 1 + offset) % K == 0) it propagates the covariance, applies the velocity,
gyro and magnetometer updates and injects the correction into the integrator's state
(orientation, body rate, biases) before the next sub-chunk starts. The layout of the
state arrays is given by the index constants below (shared with decoder.attitude).

Compiled lazily on first use (types inferred), cached on disk where numba can.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np
from numba import njit, types
from numba.extending import intrinsic

from decoder.kernel import magnus4_block

# Error state (N_ERR): ground attitude error, body rate error, alpha bias, gyro bias,
# velocity error, mean velocity, the motion about the mean path per ground axis (velocity
# u, displacement y, and z, the integral of y: a stationary 3rd-order process, so neither
# the displacement nor the velocity has content at low frequency), the position error and
# the mean path (integral of the mean velocity, plus a constant).
# With motion_order 4, w (the integral of z) too: displacement y = w'', one more order
# of roll-off below the motion's frequency (a constant, unused state with order 3).
TH, OM, BA, BG, DV, VC, VU, VY, DP, PC, VZ, VW = 0, 3, 6, 9, 12, 15, 18, 21, 24, 27, 30, 33
# The second motion band (motion_bands 2): another stationary 3rd-order process per axis
# (z2, y2 = z2', u2 = z2''), the slow band; the first is then the fast band. The ground
# velocity about the mean is u + u2, the displacement y + y2.
VZ2, VY2, VU2 = 36, 39, 42
N_ERR = 45

YAW_SIGMA_MAX = math.pi / math.sqrt(3.0)  # rad: the std of a yaw uniform on the circle
YOUNG = 2.0  # relative variance of a variance estimated from one sample (chi-square: 2 / n)

# Nominal / bookkeeping state `s` (float64 vector).
S_V = 0  # (3) integrated ground velocity v_est
S_C = 3  # (3) mean velocity estimate
S_U = 6  # (3) motion velocity estimate
S_BA = 9  # (3) alpha bias estimate, body, rad/s^2
S_BG = 12  # (3) gyro bias estimate, pedestal frame, rad/s
S_SU2 = 15  # (3) OU variance sigma_u^2 per ground axis
S_TAU = 18  # (3) OU time constant per ground axis
S_SV2 = 21  # (3) EMA of (v - c)^2
S_SA2 = 24  # (3) EMA of a_est^2
S_SF2 = 27  # force noise variance per channel estimate, N^2 (-1: none yet)
S_SIG = 28  # (2) tilt, yaw sigma
S_PREV_R = 30  # (6) previous residuals
S_HAVE_R = 36  # 1 if S_PREV_R valid
S_LAST_T = 37  # time of the last IMU sample processed (stream clock), s; -inf none
S_SETTLE = 38  # IMU samples left before the gyro low-pass model has settled
S_MREF = 39  # (3) learned ground magnetic direction
S_MSUM = 42  # (3) sum while learning
S_MN = 45  # mag samples learned (>= learn count: reference fixed)
S_OMPREV = 46  # (3) body rate of the previous processed sample (IMU interpolation)
S_HAVE_PREV = 49  # 1 if S_OMPREV valid
S_SKIP0 = 50  # 1: sample 0 of this stream is a restored state (already processed)
S_Y = 51  # (3) motion displacement estimate
S_P = 54  # (3) integrated ground position p_est
S_PC = 57  # (3) mean path estimate
S_YT = 60  # s since the last magnetometer update (the start if none)
S_GYRO = 61  # 1 once the gyro has been used
S_YAW0 = 62  # yaw variance after the last magnetometer update
S_Z = 63  # (3) integral of the displacement
S_SY2 = 66  # (3) EMA of (p - mean path)^2
S_OSC_KEY = 69  # (7) tau (3), sigma_u^2 (3), T of the cached motion F and Q
S_OSC_F = 76  # (48) cached F per axis (4 x 4: w, z, y, u)
S_OSC_Q = 124  # (48) cached Q per axis
S_W = 172  # (3) integral of z (motion_order 4)
S_MREFV = 175  # yaw variance of the learned magnetic reference (-1: not learned yet)
S_U2 = 176  # (3) slow-band velocity estimate (motion_bands 2)
S_Y2 = 179  # (3) slow-band displacement
S_Z2 = 182  # (3) slow-band integral of the displacement
S_TAU2 = 185  # (3) slow-band 1 / w0
S_SU22 = 188  # (3) slow-band velocity variance
S_VLO = 191  # (3) v - c low-passed at the band crossover (the slow band's velocity)
S_SVLO = 194  # (3) EMA of S_VLO^2
S_SVHI = 197  # (3) EMA of (v - c - S_VLO)^2
S_OSC2_KEY = 200  # (7) as S_OSC_KEY, slow band
S_OSC2_F = 207  # (48)
S_OSC2_Q = 255  # (48)
S_T = 303  # s of stream time filtered (the start-up inflation of the gravity condition)
S_DON = 304  # 1 while the reported covariance's excess D (below) is tracked
S_D = 305  # (N_ERR^2) D = P_reported - P: the start-up misfit, through the filter's own gains
N_STATE = S_D + N_ERR * N_ERR

# Accumulators since the last update `acc`.
A_INT = 0  # (9) integral of R dt
A_S0 = 9  # (9) integral of [s x] dt
A_S1 = 18  # (9) integral of [s x] A(t) dt
A_RSUM = 27  # (9) sum of R
A_N = 36  # samples
A_D2 = 37  # sum of normalised squared residual differences
A_ND = 38  # count of those
A_ASQ = 39  # (3) sum of a_est^2
A_GZ = 42  # (3) sum of gyro innovations
A_GN = 45  # count
A_GY = 46  # sum of |low-passed decoded rate|
A_MZ = 47  # sum of yaw innovations
A_MN = 48  # count
A_P0 = 49  # (9) integral of the running integral of [s x] (position <- attitude)
A_P1 = 58  # (9) the same for [s x] A(t) (position <- rate)
N_ACC = 67

# Configuration vector `cfg` (filled by decoder.attitude.AttitudeConfig.vector).
C_K = 0
C_RATE = 1
C_IMU_DT = 2
C_GYRO_LIMIT = 3  # rad/s: samples with any |component| above are dropped
C_GYRO_VAR = 4  # rad^2/s^2 white noise per sample
C_GYRO_REL = 5  # relative model error of the low-passed rate
C_BG_WALK = 6  # rad^2/s^3
C_BA_WALK = 7  # rad^2/s^5
C_MAG_VAR = 8  # rad^2 per sample
C_MAG_LEARN = 9
C_SF2_FLOOR = 10  # N^2
C_NOISE_TIME = 11
C_ADAPT_TIME = 12  # <= 0: no adaptation
C_TAU_MIN = 13
C_TAU_MAX = 14
C_VC_WALK = 15  # m^2/s^3
C_VEL_VAR = 16  # m^2/s^2
C_SETTLE = 17  # IMU samples after a gap before the gyro is used
C_GAP = 18  # s: a gap longer than this restarts the low-pass model
C_ALPHA_W2 = 19  # sigma_alpha^2 / sigma_f^2 (decode matrix rows)
C_FORCE_W2 = 20  # sigma_specific_force^2 / sigma_f^2
C_SU_MIN = 21  # m/s floor of the OU std
C_HAS_SOS = 22
C_ZETA = 23  # damping ratio of the motion model
C_POS_VAR = 24  # m^2: white noise on the position condition
C_GATE2 = 25  # squared innovation gate of the velocity/position conditions
C_PC_WALK = 26  # m^2/s: random walk of the mean path
C_NO_YAW = 27  # 1: velocity/position conditions leave yaw alone
C_TAU_FROM_Y = 28  # 1: motion time from displacement/velocity, 0: velocity/acceleration
C_ORDER = 29  # 3 or 4: order of the motion model
C_MAG_LEARN_MAX = 30  # most samples averaged for the magnetic reference
C_BANDS = 31  # 1 or 2 motion bands per ground axis
C_WARM = 32  # s: start-up time over which the gravity condition's noise is inflated
C_WARM_GAIN = 33  # inflation at the start, in units of the model's own variance
C_WARM_SIGMA = 34  # 1: that inflation enters only the reported sigma (D), not the gains
C_SETTLE0 = 35  # as C_SETTLE, at a fresh stream's start (before its first update: at rest)
C_VAR_MARGIN = 36  # >0: the learnt motion variances at their upper bound (see _update)
N_CFG = 37


def _fma_intrinsic(typingctx, a, b, c):  # type: ignore[no-untyped-def]  # pragma: no cover
    """a * b + c rounded once (llvm.fma): the 4 x 4 products below in loops round as
    the BLAS call they replace did (OpenBLAS's FMA kernel: bit for bit, checked on 20,000
    random products), so the filter's output did not change."""
    sig = types.float64(types.float64, types.float64, types.float64)

    def codegen(context, builder, signature, args):  # type: ignore[no-untyped-def]
        return builder.fma(*args)
    return sig, codegen


_fma: Any = intrinsic(_fma_intrinsic)  # called as _fma(a, b, c) in compiled code


def _jit(fn: Callable[..., Any]) -> Any:
    try:
        return njit(cache=True, nogil=True)(fn)
    except RuntimeError:  # pragma: no cover - read-only package, no cache dir
        return njit(cache=False, nogil=True)(fn)


def _jit_inline(fn: Callable[..., Any]) -> Any:
    """For the per-sample helpers: inlined (a call with ~30 array arguments costs more
    than the arithmetic)."""
    try:
        return njit(cache=True, nogil=True, inline="always")(fn)
    except RuntimeError:  # pragma: no cover
        return njit(cache=False, nogil=True, inline="always")(fn)


@_jit_inline
def _rot(q, r):  # type: ignore[no-untyped-def]  # pragma: no cover - compiled
    """r (9,) row-major R(q), q [x, y, z, w] (unit)."""
    qx, qy, qz, qw = q[0], q[1], q[2], q[3]
    xx, yy, zz, ww = qx * qx, qy * qy, qz * qz, qw * qw
    xy, xz, yz = qx * qy, qx * qz, qy * qz
    wx, wy, wz = qw * qx, qw * qy, qw * qz
    r[0] = ww + xx - yy - zz
    r[1] = 2.0 * (xy - wz)
    r[2] = 2.0 * (xz + wy)
    r[3] = 2.0 * (xy + wz)
    r[4] = ww - xx + yy - zz
    r[5] = 2.0 * (yz - wx)
    r[6] = 2.0 * (xz - wy)
    r[7] = 2.0 * (yz + wx)
    r[8] = ww - xx - yy + zz


@_jit
def _sigmas(p, gu, s, q_rate):  # type: ignore[no-untyped-def]  # pragma: no cover - compiled
    """Tilt and yaw 1-sigma from the attitude block of P (gu: unit vertical).

    The yaw sigma is never below that of a free drift since the last magnetometer
    update (rate random walk q_rate integrated: q t^3 / 3): the velocity and position
    conditions see yaw only through a linearisation in the horizontal accelerations,
    which makes P's yaw block optimistic once the yaw error is large."""
    tr = p[TH, TH] + p[TH + 1, TH + 1] + p[TH + 2, TH + 2]
    yaw = 0.0
    for i in range(3):
        for j in range(3):
            yaw += gu[i] * p[TH + i, TH + j] * gu[j]
    s[S_SIG] = math.sqrt(max(tr - yaw, 0.0))
    t = s[S_YT]
    free = s[S_YAW0] + q_rate * t * t * t / 3.0
    # The magnetic reference is learnt once, from the first samples: its error is a
    # constant offset of every later yaw measurement, which P does not hold (no state
    # for it); the yaw error settles at that offset, so it is a floor of the sigma.
    ref = s[S_MREFV] if s[S_MREFV] > 0.0 else 0.0
    # at most that of a yaw uniform over the circle (pi / sqrt(3)): a sigma beyond says
    # nothing more, and the free drift's t^3 would otherwise reach thousands of degrees
    s[S_SIG + 1] = min(math.sqrt(max(yaw, free, 0.0) + ref), YAW_SIGMA_MAX)


# The covariance work below (F P F^T and the scalar updates, of P and of the start-up's D)
# is done in row operations over the runs of consecutive active states (contiguous
# memory, which the compiler vectorises) on work buffers allocated once per block
# (`_Work` in fused_block). Every element is the same products summed in the same order
# as the plain loops they replace, so the filter's output is unchanged bit for bit
# (tests/test_attitude_startup.py holds digests of the outputs before). The inner loops
# run over unsigned indices (np.uint64): with a signed one numba's negative-index
# wraparound keeps LLVM from vectorising them (measured: scalar code, 2-3x slower).
W_PH, W_K, W_KD, W_DH, W_DX = 0, 1, 2, 3, 4  # rows of the float work vector `fw`
N_FW = 5
NZ_MAX = 8  # most non-zeros in a row of F (the position rows: 3 + 3 + 2)


@_jit
def _runs(act, na, seg):  # type: ignore[no-untyped-def]  # pragma: no cover - compiled
    """seg[0, r], seg[1, r] = the runs [lo, hi) of consecutive states in act[:na] (sorted);
    returns their count."""
    ns = 0
    a_ = 0
    while a_ < na:
        lo = act[a_]
        hi = lo + 1
        a_ += 1
        while a_ < na and act[a_] == hi:
            hi += 1
            a_ += 1
        seg[0, ns] = lo
        seg[1, ns] = hi
        ns += 1
    return ns


@_jit
def _mirror(m, act, na, seg, ns, from_lower):  # type: ignore[no-untyped-def]  # pragma: no cover
    """The other triangle of m over the active states, copied from the lower (from_lower)
    or the upper one."""
    for a_ in range(na):
        i = act[a_]
        mi = m[i]
        for r_ in range(ns):
            for j in range(np.uint64(max(seg[0, r_], i + 1)), np.uint64(seg[1, r_])):
                if from_lower:
                    mi[j] = m[j, i]
                else:
                    m[j, i] = mi[j]


@_jit
def _sandwich(m, nz_col, nz_val, nz_n, act, na, seg, ns, g, gt):  # type: ignore[no-untyped-def]  # pragma: no cover
    """m = F m F^T in place over the active states, F given by its sparse rows (about 150
    non-zeros of 2025). G = F m row by row (rows of m combined), its transpose, then the
    lower triangle of F G^T the same way (element (j, i): the sum over row j of F of
    G[i, .], the order the upper triangle's (i, j) had in the two-pass form), mirrored.
    g, gt: (N_ERR, N_ERR) work buffers."""
    for a_ in range(na):
        i = act[a_]
        gi = g[i]
        for r_ in range(ns):
            for j in range(np.uint64(seg[0, r_]), np.uint64(seg[1, r_])):
                gi[j] = 0.0
        for t in range(nz_n[i]):
            fik = nz_val[i, t]
            mk = m[nz_col[i, t]]
            for r_ in range(ns):
                for j in range(np.uint64(seg[0, r_]), np.uint64(seg[1, r_])):
                    gi[j] += fik * mk[j]
    for a_ in range(na):
        i = act[a_]
        gi = g[i]
        for r_ in range(ns):
            for j in range(np.uint64(seg[0, r_]), np.uint64(seg[1, r_])):
                gt[j, i] = gi[j]
    for b_ in range(na):
        j = act[b_]
        mj = m[j]
        for r_ in range(ns):
            for i in range(np.uint64(seg[0, r_]), np.uint64(min(seg[1, r_], j + 1))):
                mj[i] = 0.0
        for t in range(nz_n[j]):
            fjk = nz_val[j, t]
            gk = gt[nz_col[j, t]]
            for r_ in range(ns):
                for i in range(np.uint64(seg[0, r_]), np.uint64(min(seg[1, r_], j + 1))):
                    mj[i] += gk[i] * fjk
    _mirror(m, act, na, seg, ns, True)


@_jit_inline
def _el(m, i, j, full):  # type: ignore[no-untyped-def]  # pragma: no cover - compiled
    """m[i, j]; once only the upper triangle is kept (not full), the upper element."""
    if full or i <= j:
        return m[i, j]
    return m[j, i]


@_jit
def _times_h(m, h_idx, h_val, nh, act, na, seg, ns, full, mh):  # type: ignore[no-untyped-def]  # pragma: no cover
    """mh = m h over the active states (mh (N_ERR,) zero elsewhere); returns h^T m h. h:
    the sparse row h_val on h_idx[:nh]; full: as _el; seg[:, :ns]: the runs of act."""
    mh[:] = 0.0
    # term by term (the order of each mh[i]'s sum is that of h), so that the upper
    # triangle's part (row h_idx[t] from the diagonal on) is a contiguous run
    for t in range(nh):
        hk, hv = h_idx[t], h_val[t]
        mk = m[hk]
        for a_ in range(na):
            i = act[a_]
            if i > hk and not full:
                break
            mh[i] += m[i, hk] * hv
        if not full:
            for r_ in range(ns):
                for i in range(np.uint64(max(seg[0, r_], hk + 1)), np.uint64(seg[1, r_])):
                    mh[i] += mk[i] * hv
    hmh = 0.0
    for t in range(nh):
        hmh += h_val[t] * mh[h_idx[t]]
    return hmh


@_jit
def _excess_update(d, k, h_idx, h_val, nh, dr, act, na, seg, ns, dh):  # type: ignore[no-untyped-def]  # pragma: no cover
    """D = P_reported - P through a scalar update with the filter's gain k, whose true
    noise exceeds the one the gain assumed by dr: (I - k h^T) D (I - k h^T)^T + dr k k^T
    (both covariances take the same Joseph update; P's own noise cancels). Of D only the
    upper triangle (symmetric: D enters the reported sigma only; the caller mirrors it
    once an update). dh: work."""
    c = _times_h(d, h_idx, h_val, nh, act, na, seg, ns, False, dh) + dr
    for a_ in range(na):
        i = act[a_]
        nki, dhi, cki = -k[i], dh[i], c * k[i]
        di = d[i]
        for r_ in range(ns):
            for j in range(np.uint64(max(seg[0, r_], i)), np.uint64(seg[1, r_])):
                di[j] += nki * dh[j] - dhi * k[j] + cki * k[j]


@_jit
def _scalar_update(p, dx, h_idx, h_val, nh, innov, r, no_yaw, gu, bv, act, na, seg, ns,  # type: ignore[no-untyped-def]
                   full, d, dr, fw):  # pragma: no cover
    """One scalar measurement z = sum h_val[i] x[h_idx[i]] + noise(r), innovation
    `innov` (against the current dx). With no_yaw the gain's components along the
    vertical (gu for the attitude, the body-frame vertical bv for rate and biases) are
    removed: the velocity and position conditions see yaw only through the horizontal
    accelerations, to first order, and a large yaw error there is not linear at all, so
    they must leave yaw (and its sigma) to the gyro and magnetometer. Joseph form keeps P
    consistent for any gain. Only the states act[:na] are touched (the others have no
    covariance with anything: the gyro bias before any gyro sample, the unused motion
    state of order 3), and of P only the upper triangle: the caller mirrors it (`full`:
    whether the lower one is still valid, as _el). With d of size > 1, the reported
    covariance's excess takes the same gain with the misfit dr (_excess_update).
    Returns False (no change) when the innovation variance is not positive."""
    n = p.shape[0]
    ph, k = fw[W_PH], fw[W_K]
    sv = _times_h(p, h_idx, h_val, nh, act, na, seg, ns, full, ph) + r
    if not (sv > 0.0):
        return False
    hdx = 0.0
    for t in range(nh):
        hdx += h_val[t] * dx[h_idx[t]]
    nu = innov - hdx
    k[:] = 0.0
    for a_ in range(na):
        i = act[a_]
        k[i] = ph[i] / sv
    if no_yaw:  # remove the vertical parts: these conditions must not move yaw
        for blk, axis in ((TH, gu), (OM, bv), (BA, bv), (BG, bv)):
            dd = k[blk] * axis[0] + k[blk + 1] * axis[1] + k[blk + 2] * axis[2]
            for i in range(3):
                k[blk + i] -= dd * axis[i]
    for i in range(n):
        dx[i] += k[i] * nu
    if d.shape[0] > 1:
        _excess_update(d, k, h_idx, h_val, nh, dr, act, na, seg, ns, fw[W_DH])
    for a_ in range(na):
        i = act[a_]
        ki, phi, svk = k[i], ph[i], sv * k[i]
        pi = p[i]
        for r_ in range(ns):
            lo = max(seg[0, r_], i)
            if no_yaw:  # Joseph: P - k ph^T - ph k^T + (hPh + r) k k^T (any gain)
                for j in range(np.uint64(lo), np.uint64(seg[1, r_])):
                    pi[j] = pi[j] - ki * ph[j] - phi * k[j] + svk * k[j]
            else:  # the optimal gain: P - k ph^T, symmetric
                for j in range(np.uint64(lo), np.uint64(seg[1, r_])):
                    pi[j] = pi[j] - ki * ph[j]
    return True


@_jit
def _companion(w0, zeta, order4, c):  # type: ignore[no-untyped-def]  # pragma: no cover
    """Coefficients c = [a0, a1, a2, a3] of the motion's characteristic polynomial:
    order 3: (s + w0)(s^2 + 2 zeta w0 s + w0^2) (a3 unused); order 4: two pairs at w0,
    damping 0.3827 and 0.9239 (Butterworth)."""
    if order4:
        z1, z2 = 0.38268343236508984, 0.9238795325112867
        b1, b2 = 2.0 * z1 * w0, 2.0 * z2 * w0
        w2 = w0 * w0
        # (s^2 + b1 s + w2)(s^2 + b2 s + w2)
        c[3] = b1 + b2
        c[2] = 2.0 * w2 + b1 * b2
        c[1] = w2 * (b1 + b2)
        c[0] = w2 * w2
    else:
        c[2] = w0 * (1.0 + 2.0 * zeta)
        c[1] = w0 * w0 * (1.0 + 2.0 * zeta)
        c[0] = w0 * w0 * w0
        c[3] = 0.0


@_jit
def _motion_model(w0, zeta, su2, order4, sig):  # type: ignore[no-untyped-def]  # pragma: no cover
    """Stationary covariance (4, 4) of (w, z, y, u) with var(u) = su2 (closed forms for
    the companion form; w is a constant, unused state with order 3)."""
    c = np.zeros(4)
    _companion(w0, zeta, order4, c)
    a0, a1, a2, a3 = c[0], c[1], c[2], c[3]
    sig[:, :] = 0.0
    if order4:
        d = a1 * a2 * a3 - a1 * a1 - a0 * a3 * a3
        q = 2.0 * su2 * d / (a1 * a2 - a0 * a3)
        sig[0, 0] = q * (a2 * a3 - a1) / (2.0 * a0 * d)
        sig[1, 1] = q * a3 / (2.0 * d)
        sig[2, 2] = q * a1 / (2.0 * d)
        sig[3, 3] = su2
        sig[0, 2] = sig[2, 0] = -sig[1, 1]
        sig[1, 3] = sig[3, 1] = -sig[2, 2]
    else:
        d = a1 * a2 - a0
        q = 2.0 * su2 * d / a1
        sig[1, 1] = q * a2 / (2.0 * a0 * d)
        sig[2, 2] = q / (2.0 * d)
        sig[3, 3] = su2
        sig[1, 3] = sig[3, 1] = -sig[2, 2]


@_jit_inline
def _mul4(a, b, out):  # type: ignore[no-untyped-def]  # pragma: no cover - compiled
    """out = a @ b for 4 x 4 arrays (out distinct), in loops rounded as the BLAS call did."""
    for i in range(4):
        for j in range(4):
            v = a[i, 0] * b[0, j]
            for e in range(1, 4):
                v = _fma(a[i, e], b[e, j], v)
            out[i, j] = v


@_jit
def _expm_companion(c, order4, t, out):  # type: ignore[no-untyped-def]  # pragma: no cover
    """expm(A t) (4, 4) of the motion's companion matrix on (w, z, y, u) (order 3: w
    constant): scaling and squaring with a 10-term Taylor series."""
    a = np.zeros((4, 4))
    a[1, 2] = 1.0
    a[2, 3] = 1.0
    if order4:
        a[0, 1] = 1.0
        a[3, 0], a[3, 1], a[3, 2], a[3, 3] = -c[0], -c[1], -c[2], -c[3]
    else:
        a[3, 1], a[3, 2], a[3, 3] = -c[0], -c[1], -c[2]
    nrm = max(1.0, abs(c[0]), abs(c[1]), abs(c[2]), abs(c[3])) * t
    sq = 0
    while nrm > 0.5:
        nrm *= 0.5
        sq += 1
    a *= t / (2.0 ** sq)
    # 4 x 4 products in loops: `@` here was a BLAS call with its own arrays each time,
    # ~9 us per expm against ~1 us (it runs up to six times an update)
    term = np.eye(4)
    res = np.eye(4)
    tmp = np.empty((4, 4))
    for k in range(1, 11):
        _mul4(term, a, tmp)
        for i in range(4):
            for j in range(4):
                term[i, j] = tmp[i, j] / k
                res[i, j] += term[i, j]
    for _ in range(sq):
        _mul4(res, res, tmp)
        for i in range(4):
            for j in range(4):
                res[i, j] = tmp[i, j]
    out[:, :] = res


@_jit_inline
def _put_block(m, idx4, blk, add):  # type: ignore[no-untyped-def]  # pragma: no cover
    """m[idx4, idx4] = blk (or += with add), skipping indices < 0 (no such state)."""
    for r_ in range(4):
        if idx4[r_] < 0:
            continue
        for c_ in range(4):
            if idx4[c_] >= 0:
                if add:
                    m[idx4[r_], idx4[c_]] += blk[r_, c_]
                else:
                    m[idx4[r_], idx4[c_]] = blk[r_, c_]


@_jit
def _gated_update(p, dx, idx, val, nh, innov, r, mean_i, gate2, no_yaw, gu, bv, act, na,  # type: ignore[no-untyped-def]
                  seg, ns, full, d, dr, fw):  # pragma: no cover
    """A velocity or position condition (h = ones on idx[:nh]): an innovation beyond the
    gate is a manoeuvre, which the mean state mean_i takes (its variance grows by the
    innovation squared), not the tilt; then the scalar update (and, with d of size > 1,
    the reported covariance's excess with the misfit dr). Returns as _scalar_update."""
    nu = innov
    sv = 0.0
    for a_ in range(nh):
        nu -= dx[idx[a_]]
        for b_ in range(nh):
            sv += _el(p, idx[a_], idx[b_], full)
    if nu * nu > gate2 * (sv + r):
        p[mean_i, mean_i] += nu * nu
    if dr < 0.0:  # -dr: a fraction of the innovation variance the gain assumed
        dr = -dr * (sv + r)
    return _scalar_update(p, dx, idx, val, nh, innov, r, no_yaw, gu, bv, act, na, seg, ns,
                          full, d, dr, fw)


@_jit_inline
def _nz_add(nz_col, nz_val, nz_n, i, k, v):  # type: ignore[no-untyped-def]  # pragma: no cover
    """F[i, k] = v into F's sparse row i (columns in ascending order; zeros are left out)."""
    if v != 0.0:
        nz_col[i, nz_n[i]] = k
        nz_val[i, nz_n[i]] = v
        nz_n[i] += 1


@_jit
def _f_rows(acc, T, osc, act, na, nz_col, nz_val, nz_n):  # type: ignore[no-untyped-def]  # pragma: no cover
    """The sparse rows of the transition F over the active states (about 150 non-zeros of
    2025), each in ascending column order: identity but for the attitude (<- rate, alpha
    bias), rate (<- alpha bias), velocity and position error (<- attitude, rate) and the
    mean path (<- mean velocity) rows, and the motion blocks osc[band, axis] on (w, z, y, u)
    (_band_idx)."""
    for a_ in range(na):
        i = act[a_]
        nz_n[i] = 0
        if i < OM:  # attitude <- rate, alpha bias
            e = i - TH
            _nz_add(nz_col, nz_val, nz_n, i, i, 1.0)
            for j in range(3):
                _nz_add(nz_col, nz_val, nz_n, i, OM + j, acc[A_INT + 3 * e + j])
            for j in range(3):
                _nz_add(nz_col, nz_val, nz_n, i, BA + j, -0.5 * T * acc[A_INT + 3 * e + j])
        elif i < BA:  # rate <- alpha bias
            _nz_add(nz_col, nz_val, nz_n, i, i, 1.0)
            _nz_add(nz_col, nz_val, nz_n, i, BA + i - OM, -T)
        elif DV <= i < DV + 3 or DP <= i < DP + 3:  # velocity / position <- attitude, rate
            e = i - DV if i < DV + 3 else i - DP
            a0, a1 = (A_S0, A_S1) if i < DV + 3 else (A_P0, A_P1)
            for j in range(3):
                _nz_add(nz_col, nz_val, nz_n, i, TH + j, acc[a0 + 3 * e + j])
            for j in range(3):
                _nz_add(nz_col, nz_val, nz_n, i, OM + j, acc[a1 + 3 * e + j])
            if i >= DP:  # position <- velocity error
                _nz_add(nz_col, nz_val, nz_n, i, DV + e, T)
            _nz_add(nz_col, nz_val, nz_n, i, i, 1.0)
        elif PC <= i < PC + 3:  # mean path <- mean velocity
            _nz_add(nz_col, nz_val, nz_n, i, VC + i - PC, T)
            _nz_add(nz_col, nz_val, nz_n, i, i, 1.0)
        elif VU <= i < VY + 3 or VZ <= i < VW + 3:  # band 1: columns u, y, z, w ascending
            e = (i - VU) % 3
            rr = 3 if i < VY else (2 if i < VY + 3 else (1 if i < VW else 0))
            for cc, k in ((3, VU + e), (2, VY + e), (1, VZ + e), (0, VW + e)):
                _nz_add(nz_col, nz_val, nz_n, i, k, osc[0, e, rr, cc])
        elif i >= VZ2:  # band 2: columns z, y, u ascending (no w)
            e = (i - VZ2) % 3
            rr = 1 if i < VY2 else (2 if i < VU2 else 3)
            for cc, k in ((1, VZ2 + e), (2, VY2 + e), (3, VU2 + e)):
                _nz_add(nz_col, nz_val, nz_n, i, k, osc[1, e, rr, cc])
        else:  # alpha and gyro bias, mean velocity: identity
            _nz_add(nz_col, nz_val, nz_n, i, i, 1.0)


@_jit_inline
def _band_idx(b, i, out):  # type: ignore[no-untyped-def]  # pragma: no cover - compiled
    """Error-state indices of (w, z, y, u) of band b, axis i (-1: no such state)."""
    if b == 0:
        out[0], out[1], out[2], out[3] = VW + i, VZ + i, VY + i, VU + i
    else:
        out[0], out[1], out[2], out[3] = -1, VZ2 + i, VY2 + i, VU2 + i


@_jit
def _update(p, s, acc, cfg, chain, omega, zi, zi_unit, gu, h, g, gt, nz_col, nz_val, nz_n,  # type: ignore[no-untyped-def]
            iw, fw, mo, fv):  # pragma: no cover
    """Covariance propagation over the accumulated samples, measurement updates,
    injection of the correction into chain (4,), omega (3,) and the nominal states.
    g, gt, nz_col, nz_val, nz_n, iw, fw, mo, fv: work buffers (_Work in fused_block; an
    allocation in here cost ~0.1-0.3 us each, a dozen of them an update)."""
    n_s = acc[A_N]
    if n_s <= 0:
        return
    T = n_s * h
    # -- noise estimate from the compatibility residuals (differences: offsets cancel)
    if acc[A_ND] > 0:
        est = acc[A_D2] / acc[A_ND]
        if s[S_SF2] < 0.0:
            s[S_SF2] = est
        else:
            beta = min(T / cfg[C_NOISE_TIME], 1.0)
            s[S_SF2] += beta * (est - s[S_SF2])
    sf2 = max(s[S_SF2], cfg[C_SF2_FLOOR])
    q_a = sf2 * cfg[C_ALPHA_W2] * h  # rad^2/s^3: white alpha noise PSD
    q_f = sf2 * cfg[C_FORCE_W2] * h  # m^2/s^3: white specific-force noise PSD
    # -- motion model adaptation (per ground axis)
    two = cfg[C_BANDS] > 1.5
    if cfg[C_ADAPT_TIME] > 0.0:
        beta = min(T / cfg[C_ADAPT_TIME], 1.0)
        for i in range(3):
            dv = s[S_V + i] - s[S_C + i]
            s[S_SV2 + i] += beta * (dv * dv - s[S_SV2 + i])
            s[S_SA2 + i] += beta * (acc[A_ASQ + i] / n_s - s[S_SA2 + i])
            dy = s[S_P + i] - s[S_PC + i]
            s[S_SY2 + i] += beta * (dy * dy - s[S_SY2 + i])
            su2 = max(s[S_SV2 + i], cfg[C_SU_MIN] ** 2)
            sa2 = max(s[S_SA2 + i], 1e-12)
            if two:
                # Split v - c at the crossover w_c = sqrt(w_y w_a) of the two moment
                # frequencies (w_y = std v / std y weighs the slow terms, w_a = std a /
                # std v the fast ones) with a first-order low-pass: the slow band gets
                # the low-passed velocity's variance and w0 = std v_lo / std y, the fast
                # band the rest and w0 = std a / std v_hi.
                wy = math.sqrt(su2 / max(s[S_SY2 + i], 1e-12))
                wa = math.sqrt(sa2 / su2)
                wc = math.sqrt(wy * wa)
                bl = 1.0 - math.exp(-wc * T)
                s[S_VLO + i] += bl * (dv - s[S_VLO + i])
                vlo = s[S_VLO + i]
                vhi = dv - vlo
                s[S_SVLO + i] += beta * (vlo * vlo - s[S_SVLO + i])
                s[S_SVHI + i] += beta * (vhi * vhi - s[S_SVHI + i])
                # The split runs at the update rate: a crossover near its Nyquist
                # frequency (the paper's 5 Hz at 20 Hz updates) is aliased, so the slow
                # band fades out between wc T = 0.5 and 1 (one band, as motion_bands 1).
                frac = min(max(2.0 - 2.0 * wc * T, 0.0), 1.0)
                floor2 = 0.5 * cfg[C_SU_MIN] ** 2
                slo = max(frac * s[S_SVLO + i], floor2)
                shi = max(s[S_SVHI + i] + (1.0 - frac) * s[S_SVLO + i], floor2)
                s[S_SU22 + i] = slo
                s[S_SU2 + i] = shi
                tau2 = math.sqrt(max(s[S_SY2 + i], 1e-12) / max(s[S_SVLO + i], floor2))
                tau = frac * math.sqrt(shi / sa2)
                if frac < 1.0:  # the single band's rule for what is not split
                    one = math.sqrt(s[S_SY2 + i] / su2) if cfg[C_TAU_FROM_Y] > 0.0 \
                        else math.sqrt(su2 / sa2)
                    tau += (1.0 - frac) * one
                s[S_TAU2 + i] = min(max(tau2, cfg[C_TAU_MIN]), cfg[C_TAU_MAX])
            else:
                s[S_SU2 + i] = su2
                if cfg[C_TAU_FROM_Y] > 0.0:  # displacement / velocity: the slow terms
                    tau = math.sqrt(s[S_SY2 + i] / su2)
                else:  # velocity / acceleration
                    tau = math.sqrt(su2 / sa2)
            s[S_TAU + i] = min(max(tau, cfg[C_TAU_MIN]), cfg[C_TAU_MAX])
            if cfg[C_VAR_MARGIN] > 0.0:
                # A variance learnt over the adaptation's memory holds n ~ memory / (pi
                # tau) independent samples (tau: the band's correlation time, at most
                # std v / std a), so its relative std is sqrt(2 / n) (chi-square): the
                # model takes it at that upper bound times the margin. On a slow motion
                # (a wave buoy: n ~ 5-15) the model then admits the slow waves it has
                # not seen enough of, rather than read them as tilt (docs/decoder.md).
                tau_a = math.sqrt(su2 / sa2)
                for b in range(2 if two else 1):
                    k_tau = S_TAU if b == 0 else S_TAU2
                    k_su2 = S_SU2 if b == 0 else S_SU22
                    n_eff = max(cfg[C_ADAPT_TIME] / (math.pi * min(s[k_tau + i], tau_a)), 0.5)
                    s[k_su2 + i] *= 1.0 + cfg[C_VAR_MARGIN] * math.sqrt(2.0 / n_eff)
    # -- transition (F: _f_rows)
    n = N_ERR
    rbar = fv[0]
    for i in range(9):
        rbar[i] = acc[A_RSUM + i] / n_s
    # motion model per axis (z, y = z', u = z''): u' = -a0 z - a1 y - a2 u + white, poles
    # -w0 and -w0 (zeta +- i sqrt(1 - zeta^2)), w0 = 1 / tau; stationary covariance S
    # with var(u) = sigma_u^2 in closed form; Q = S - F S F^T (exact for a stationary
    # process), F = expm(A T) by scaling and squaring.
    zeta = cfg[C_ZETA]
    nb = 2 if two else 1
    osc = mo[0]  # per band and axis: F of (w, z, y, u)
    qm = mo[1]  # per band and axis: Q
    sig = mo[2, 0, 0]
    fs_ = mo[2, 0, 1]
    order4 = cfg[C_ORDER] > 3.5
    comp = fv[1, :4]
    for b in range(nb):
        o4 = order4 and b == 0  # the slow band is always of order 3
        k_key = S_OSC_KEY if b == 0 else S_OSC2_KEY
        k_f = S_OSC_F if b == 0 else S_OSC2_F
        k_q = S_OSC_Q if b == 0 else S_OSC2_Q
        k_tau = S_TAU if b == 0 else S_TAU2
        k_su2 = S_SU2 if b == 0 else S_SU22
        for i in range(3):
            # F and Q are recomputed only when the learnt motion (or T) moved by 1e-3
            # relative since the last time (the adaptation is slow; an expm per axis per
            # update is not)
            key_ok = abs(s[k_key + 6] - T) <= 1e-12 * T
            for e in (0, 3):
                ref = s[k_key + e + i]
                cur = s[k_tau + i] if e == 0 else s[k_su2 + i]
                if not abs(cur - ref) <= 1e-3 * abs(ref):
                    key_ok = False
            if key_ok:
                for r_ in range(4):
                    for c_ in range(4):
                        osc[b, i, r_, c_] = s[k_f + 16 * i + 4 * r_ + c_]
                        qm[b, i, r_, c_] = s[k_q + 16 * i + 4 * r_ + c_]
                continue
            _motion_model(1.0 / s[k_tau + i], zeta, s[k_su2 + i], o4, sig)
            _companion(1.0 / s[k_tau + i], zeta, o4, comp)
            _expm_companion(comp, o4, T, osc[b, i])
            fo = osc[b, i]
            _mul4(fo, sig, fs_)  # fs_ = fo @ sig
            for r_ in range(4):
                for c_ in range(4):
                    acc_q = sig[r_, c_]
                    for k_ in range(4):
                        acc_q -= fs_[r_, k_] * fo[c_, k_]
                    qm[b, i, r_, c_] = acc_q
                    s[k_f + 16 * i + 4 * r_ + c_] = fo[r_, c_]
                    s[k_q + 16 * i + 4 * r_ + c_] = acc_q
            s[k_key + i] = s[k_tau + i]
            s[k_key + 3 + i] = s[k_su2 + i]
            s[k_key + 6] = T
    idx4 = iw[3, :4]
    # P = F P F^T (F is identity but for a few blocks: _f_rows)
    # Active states: the gyro bias has no covariance with anything before the first gyro
    # sample, nor has the unused motion state of order 3: skipping them is exact and
    # saves a third of the work.
    act = iw[0]
    na = 0
    gyro_on = s[S_GYRO] > 0.0 or acc[A_GN] > 0
    for i in range(n):
        if (BG <= i < BG + 3 and not gyro_on) or (VW <= i < VW + 3 and not order4) \
                or (VZ2 <= i < VU2 + 3 and not two):
            continue
        act[na] = i
        na += 1
    seg = iw[1:3]
    ns = _runs(act, na, seg)
    _f_rows(acc, T, osc, act, na, nz_col, nz_val, nz_n)
    _sandwich(p, nz_col, nz_val, nz_n, act, na, seg, ns, g, gt)
    # Q
    for i in range(3):
        p[TH + i, TH + i] += q_a * T * T * T / 3.0
        p[OM + i, OM + i] += q_a * T
        for j in range(3):
            c = q_a * T * T * 0.5 * rbar[3 * i + j]
            p[TH + i, OM + j] += c
            p[OM + j, TH + i] += c
        p[BA + i, BA + i] += cfg[C_BA_WALK] * T
        p[BG + i, BG + i] += cfg[C_BG_WALK] * T
        p[DV + i, DV + i] += q_f * T
        p[VC + i, VC + i] += cfg[C_VC_WALK] * T
        p[PC + i, PC + i] += cfg[C_PC_WALK] * T
        s[S_PC + i] += T * s[S_C + i]
        for b in range(nb):
            fo = osc[b, i]
            _band_idx(b, i, idx4)
            _put_block(p, idx4, qm[b, i], True)
            if b == 0:
                ww, zz, yy, uu = s[S_W + i], s[S_Z + i], s[S_Y + i], s[S_U + i]
            else:
                ww, zz, yy, uu = 0.0, s[S_Z2 + i], s[S_Y2 + i], s[S_U2 + i]
            nw_ = fo[0, 0] * ww + fo[0, 1] * zz + fo[0, 2] * yy + fo[0, 3] * uu
            nz_ = fo[1, 0] * ww + fo[1, 1] * zz + fo[1, 2] * yy + fo[1, 3] * uu
            ny_ = fo[2, 0] * ww + fo[2, 1] * zz + fo[2, 2] * yy + fo[2, 3] * uu
            nu_ = fo[3, 0] * ww + fo[3, 1] * zz + fo[3, 2] * yy + fo[3, 3] * uu
            if b == 0:
                s[S_W + i], s[S_Z + i], s[S_Y + i], s[S_U + i] = nw_, nz_, ny_, nu_
            else:
                s[S_Z2 + i], s[S_Y2 + i], s[S_U2 + i] = nz_, ny_, nu_
    # The reported covariance's excess D over P (start-up, C_WARM_SIGMA): the same
    # transition, no process noise of its own (P has it)
    d_on = cfg[C_WARM_SIGMA] > 0.0 and (s[S_T] < cfg[C_WARM] or s[S_DON] > 0.0)
    dmat = s[S_D:S_D + n * n].reshape((n, n)) if d_on else s[S_D:S_D + 1].reshape((1, 1))
    if d_on:
        _sandwich(dmat, nz_col, nz_val, nz_n, act, na, seg, ns, g, gt)
    # -- measurements (sequential scalar updates on the error state dx)
    r_last = fv[2]
    _rot(chain, r_last)
    bv = fv[3, :3]  # the vertical in the body frame: R^T gu
    for i in range(3):
        bv[i] = r_last[i] * gu[0] + r_last[3 + i] * gu[1] + r_last[6 + i] * gu[2]
    dx = fw[W_DX]
    dx[:] = 0.0
    # Of P only the upper triangle is kept by the scalar updates (full: the lower one is
    # still valid; Q's motion blocks are not exactly symmetric, and the first update reads
    # them as they are)
    full = True
    idx = iw[3, 4:8]
    val = fv[4, :4]
    val[:] = 1.0
    nh = 4 if two else 3
    # Start-up: while the motion model is still at its initial guess (the adaptation has
    # seen little of the motion), the gravity condition's error is the model's misfit,
    # not the white noise: its noise is inflated by warm_gain x the model's own variance,
    # fading linearly over C_WARM s (docs/decoder.md, "Start transient").
    s[S_T] += T
    warm = 0.0
    if cfg[C_WARM] > 0.0 and s[S_T] < cfg[C_WARM]:
        warm = cfg[C_WARM_GAIN] * (1.0 - s[S_T] / cfg[C_WARM])
    # C_WARM_SIGMA: the gains keep the model's noise, the misfit goes to D only. Its size
    # there: moments learnt from n independent samples have a relative variance YOUNG / n
    # (n: the stream time over the motion's correlation time pi std v / std a), times the
    # gain, of the innovation variance the gain assumed; so a fast motion leaves its
    # youth in seconds, a wave buoy in minutes (docs/decoder.md, "Start-up").
    sig_only = cfg[C_WARM_SIGMA] > 0.0
    warm_r = 0.0 if sig_only else warm
    young = fv[5, :3]  # per axis
    young[:] = 0.0
    for i in range(3 if sig_only else 0):
        tau_a = math.sqrt(max(s[S_SV2 + i], cfg[C_SU_MIN] ** 2) / max(s[S_SA2 + i], 1e-12))
        n_eff = max(s[S_T] / (math.pi * tau_a), 1.0)
        young[i] = cfg[C_WARM_GAIN] * YOUNG / n_eff
    no_yaw = cfg[C_NO_YAW] > 0.0
    for i in range(3):  # velocity: v_est = c + u (+ u2) + dv
        idx[0], idx[1], idx[2], idx[3] = DV + i, VC + i, VU + i, VU2 + i
        innov = s[S_V + i] - s[S_C + i] - s[S_U + i] - (s[S_U2 + i] if two else 0.0)
        mis = s[S_SU2 + i] + (s[S_SU22 + i] if two else 0.0)
        dr = warm * mis
        if sig_only:
            dr = -young[i]
        if _gated_update(p, dx, idx, val, nh, innov, cfg[C_VEL_VAR] + warm_r * mis, VC + i,
                         cfg[C_GATE2], no_yaw, gu, bv, act, na, seg, ns, full, dmat, dr, fw):
            full = False
    for i in range(3):  # position: p_est = mean path + displacement (+ y2) + dp
        idx[0], idx[1], idx[2], idx[3] = DP + i, PC + i, VY + i, VY2 + i
        innov = s[S_P + i] - s[S_PC + i] - s[S_Y + i] - (s[S_Y2 + i] if two else 0.0)
        mis = s[S_SY2 + i] if s[S_SY2 + i] > 0.0 else 0.0
        dr = warm * mis
        if sig_only:  # the displacement is the slow band's (the last)
            dr = -young[i]
        if _gated_update(p, dx, idx, val, nh, innov, cfg[C_POS_VAR] + warm_r * mis, PC + i,
                         cfg[C_GATE2], no_yaw, gu, bv, act, na, seg, ns, full, dmat, dr, fw):
            full = False
    if acc[A_GN] > 0:  # gyro: mean(gyro - LP(omega_est)) = d_omega + b_g
        ng = acc[A_GN]
        ybar = acc[A_GY] / ng
        r = cfg[C_GYRO_VAR] / ng + (cfg[C_GYRO_REL] * ybar) ** 2
        for i in range(3):
            idx[0], idx[1] = OM + i, BG + i
            val[0], val[1] = 1.0, 1.0
            if _scalar_update(p, dx, idx, val, 2, acc[A_GZ + i] / ng - s[S_BG + i], r, False,
                              gu, bv, act, na, seg, ns, full, dmat, 0.0, fw):
                full = False
    if acc[A_MN] > 0:  # magnetometer: yaw innovation = -gu . dtheta; yaw-only gain
        nm = acc[A_MN]
        # The measured angle is that of the horizontal field, which a tilt error moves
        # too: with h_r the horizontal and d_r the vertical part of the reference
        # direction, angle = (-gu + d_r / |h_r|^2 h_r) . dtheta (tan(inclination) per rad
        # of tilt about h_r: 1.7 at 60 deg). Leaving that term out made the yaw sigma
        # overconfident by the tilt error times 1.7. The direction noise (per axis, of
        # the unit vector) becomes angle noise / |h_r|.
        d_r = s[S_MREF] * gu[0] + s[S_MREF + 1] * gu[1] + s[S_MREF + 2] * gu[2]
        hr2 = 0.0
        for i in range(3):
            hr2 += (s[S_MREF + i] - d_r * gu[i]) ** 2
        hr2 = max(hr2, 1e-4)
        idx[0], idx[1], idx[2] = TH, TH + 1, TH + 2
        for i in range(3):
            val[i] = -gu[i] + d_r / hr2 * (s[S_MREF + i] - d_r * gu[i])
        if not full:  # the yaw update takes the whole of P (symmetric here)
            _mirror(p, act, na, seg, ns, False)
            full = True
        _yaw_update(p, dx, idx, val, acc[A_MZ] / nm, cfg[C_MAG_VAR] / (hr2 * nm), gu, bv,
                    act, na, seg, ns, dmat, fw)
    if d_on:  # the excess updates kept D's upper triangle
        _mirror(dmat, act, na, seg, ns, False)
    # -- injection
    th = fv[6, :3]
    for i in range(3):
        th[i] = dx[TH + i]
    ang = math.sqrt(th[0] * th[0] + th[1] * th[1] + th[2] * th[2])
    if ang > 0.0:
        kk = math.sin(0.5 * ang) / ang
        dqx, dqy, dqz, dqw = th[0] * kk, th[1] * kk, th[2] * kk, math.cos(0.5 * ang)
        qx, qy, qz, qw = chain[0], chain[1], chain[2], chain[3]
        nx = dqw * qx + qw * dqx + (dqy * qz - dqz * qy)
        ny = dqw * qy + qw * dqy + (dqz * qx - dqx * qz)
        nz = dqw * qz + qw * dqz + (dqx * qy - dqy * qx)
        nw = dqw * qw - (dqx * qx + dqy * qy + dqz * qz)
        sc = 1.0 / math.sqrt(nx * nx + ny * ny + nz * nz + nw * nw)
        chain[0], chain[1], chain[2], chain[3] = nx * sc, ny * sc, nz * sc, nw * sc
    for i in range(3):
        d = dx[OM + i]
        omega[i] += d
        # The gyro model low-pass sees the corrected rate as if it had always been so.
        for sec in range(zi.shape[0]):
            zi[sec, 0, i] += zi_unit[sec, 0] * d
            zi[sec, 1, i] += zi_unit[sec, 1] * d
        s[S_BA + i] += dx[BA + i]
        s[S_BG + i] += dx[BG + i]
        s[S_V + i] -= dx[DV + i]
        s[S_C + i] += dx[VC + i]
        s[S_U + i] += dx[VU + i]
        s[S_Y + i] += dx[VY + i]
        s[S_Z + i] += dx[VZ + i]
        s[S_W + i] += dx[VW + i]
        s[S_U2 + i] += dx[VU2 + i]
        s[S_Y2 + i] += dx[VY2 + i]
        s[S_Z2 + i] += dx[VZ2 + i]
        s[S_P + i] -= dx[DP + i]
        s[S_PC + i] += dx[PC + i]
    # symmetrise (the active states: the others have no covariance); only the upper
    # triangle kept: that one (0.5 (v + v) = v)
    if full:
        for a_ in range(na):
            i = act[a_]
            for b_ in range(a_ + 1, na):
                j = act[b_]
                v = 0.5 * (p[i, j] + p[j, i])
                p[i, j] = v
                p[j, i] = v
    else:
        _mirror(p, act, na, seg, ns, False)
    if acc[A_GN] > 0:
        s[S_GYRO] = 1.0
    if acc[A_MN] > 0:
        s[S_YT] = 0.0
        s[S_YAW0] = 0.0
        for i in range(3):
            for j in range(3):
                s[S_YAW0] += gu[i] * p[TH + i, TH + j] * gu[j]
    else:
        s[S_YT] += T
    q_rate = q_a if s[S_GYRO] <= 0.0 else min(q_a, cfg[C_BG_WALK])
    if d_on:  # the reported sigma from P + D; D is dropped once it is negligible
        pr = g[:3, :3]  # the attitude block of P + D (TH = 0: what _sigmas reads)
        tr_p = 0.0
        tr_d = 0.0
        for i in range(3):
            tr_p += p[TH + i, TH + i]
            tr_d += dmat[TH + i, TH + i]
            for j in range(3):
                pr[TH + i, TH + j] = p[TH + i, TH + j] + dmat[TH + i, TH + j]
        _sigmas(p, gu, s, q_rate)
        yaw_sig = s[S_SIG + 1]  # the yaw sigma stays P's (its own floors, the magnetometer)
        _sigmas(pr, gu, s, q_rate)
        s[S_SIG + 1] = yaw_sig
        s[S_DON] = 1.0
        if s[S_T] >= cfg[C_WARM] and not (abs(tr_d) > 1e-2 * tr_p):
            dmat[:, :] = 0.0
            s[S_DON] = 0.0
    else:
        _sigmas(p, gu, s, q_rate)
    for i in range(N_ACC):
        acc[i] = 0.0


@_jit
def _yaw_update(p, dx, idx, val, innov, r, gu, bv, act, na, seg, ns, d, fw):  # type: ignore[no-untyped-def]  # pragma: no cover
    """Scalar yaw update whose gain is projected: attitude onto the vertical gu, rate and
    biases onto the body-frame vertical bv, nothing else (so a magnetic disturbance can
    move yaw but not tilt). Joseph form (valid for any gain), on the whole of P (both
    triangles: the caller symmetrises). Only the states act[:na] are touched (the others
    have no covariance with the attitude: exact). With d of size > 1, the reported
    covariance's excess takes the same gain (no misfit of its own)."""
    n = p.shape[0]
    ph, k, kd = fw[W_PH], fw[W_K], fw[W_KD]
    hph = _times_h(p, idx, val, 3, act, na, seg, ns, True, ph)
    sv = hph + r
    if not (sv > 0.0):
        return
    k[:] = 0.0
    kd[:] = 0.0
    for a_ in range(na):
        i = act[a_]
        # the gain's rows: attitude, rate and biases (TH, OM, BA, BG come first)
        k[i] = ph[i] / sv * (1.0 if i < BG + 3 else 0.0)
        if i < BG + 3:
            kd[i] = k[i]
    for blk, axis in ((TH, gu), (OM, bv), (BA, bv), (BG, bv)):
        dd = k[blk] * axis[0] + k[blk + 1] * axis[1] + k[blk + 2] * axis[2]
        for i in range(3):
            k[blk + i] = dd * axis[i]
            kd[blk + i] = dd * axis[i]
    if d.shape[0] > 1:
        _excess_update(d, kd, idx, val, 3, 0.0, act, na, seg, ns, fw[W_DH])
    hdx = 0.0
    for t in range(3):
        hdx += val[t] * dx[idx[t]]
    nu = innov - hdx
    for i in range(n):
        dx[i] += k[i] * nu
    for a_ in range(na):
        i = act[a_]
        nki, phi, svk = -k[i], ph[i], sv * k[i]
        pi = p[i]
        for r_ in range(ns):
            for j in range(np.uint64(seg[0, r_]), np.uint64(seg[1, r_])):
                pi[j] += nki * ph[j] - phi * k[j] + svk * k[j]


@_jit
def imu_screen(t, gyro, mag, has_mag, last_t, rate, late_to, limit, q_t, q_gyro, q_mag, q_ok,  # type: ignore[no-untyped-def]
               counts):  # pragma: no cover - compiled
    """The IMU samples (t (M,), gyro (M, 3), mag (M, 3)) screened and appended to the queue
    (q_t, q_gyro, q_mag, q_ok): dropped if t or the gyro is not finite (counts[0]), not
    strictly after the last accepted time last_t (counts[1]: out of order) or at most
    late_to in samples (t rate, counts[2]: the filter has passed it); a gyro sample with a
    component at or above limit is kept, flagged unusable (counts[3]); a magnetometer
    sample not finite likewise (ok bit 2 clear, counted in counts[4] if has_mag). Returns
    the new queue arrays and the last accepted time."""
    n = t.shape[0]
    m0 = q_t.shape[0]
    nt = np.empty(m0 + n)
    ng = np.empty((m0 + n, 3))
    nm = np.empty((m0 + n, 3))
    nok = np.empty(m0 + n, dtype=np.int64)
    for i in range(m0):
        nt[i] = q_t[i]
        nok[i] = q_ok[i]
        for c in range(3):
            ng[i, c] = q_gyro[i, c]
            nm[i, c] = q_mag[i, c]
    m = m0
    for i in range(n):
        if not (np.isfinite(t[i]) and np.isfinite(gyro[i, 0]) and np.isfinite(gyro[i, 1])
                and np.isfinite(gyro[i, 2])):
            counts[0] += 1
            continue
        if not t[i] > last_t:
            counts[1] += 1
            continue
        last_t = t[i]
        if t[i] * rate <= late_to:
            counts[2] += 1
            continue
        ok = 1
        if abs(gyro[i, 0]) >= limit or abs(gyro[i, 1]) >= limit or abs(gyro[i, 2]) >= limit:
            counts[3] += 1
            ok = 0
        mag_ok = np.isfinite(mag[i, 0]) and np.isfinite(mag[i, 1]) and np.isfinite(mag[i, 2])
        if mag_ok:
            ok |= 2
        elif has_mag:
            counts[4] += 1
        nt[m] = t[i]
        nok[m] = ok
        for c in range(3):
            ng[m, c] = gyro[i, c]
            nm[m, c] = mag[i, c] if mag_ok else 0.0
        m += 1
    return nt[:m], ng[:m], nm[:m], nok[:m], last_t


@_jit_inline
def _sample(j, q, w, xcol, x, s, acc, g, gu, h, rate, m6, cfg, imu_t, imu_gyro, imu_mag,  # type: ignore[no-untyped-def]
            imu_ok, ptr, n_imu, mount, sos, zi, zi_unit, counters, r, sk):  # pragma: no cover
    """Filter bookkeeping of sample j (q (4,), w (3,) its nominal state; x[:, xcol] its
    decoded rows); processes the IMU samples whose time is <= t_j. Returns the new ptr.
    r, sk (9,): work arrays (no allocation per sample)."""
    _rot(q, r)
    fx, fy, fz = x[0, xcol], x[1, xcol], x[2, xcol]
    sx = r[0] * fx + r[1] * fy + r[2] * fz
    sy = r[3] * fx + r[4] * fy + r[5] * fz
    sz = r[6] * fx + r[7] * fy + r[8] * fz
    ax, ay, az = sx + g[0], sy + g[1], sz + g[2]
    s[S_V] += h * ax
    s[S_V + 1] += h * ay
    s[S_V + 2] += h * az
    s[S_P] += h * s[S_V]
    s[S_P + 1] += h * s[S_V + 1]
    s[S_P + 2] += h * s[S_V + 2]
    acc[A_ASQ] += ax * ax
    acc[A_ASQ + 1] += ay * ay
    acc[A_ASQ + 2] += az * az
    # [s x] = [[0, -sz, sy], [sz, 0, -sx], [-sy, sx, 0]]
    sk[0], sk[1], sk[2] = 0.0, -sz, sy
    sk[3], sk[4], sk[5] = sz, 0.0, -sx
    sk[6], sk[7], sk[8] = -sy, sx, 0.0
    for i in range(3):
        for k in range(3):
            t = 0.0
            for e in range(3):
                t += sk[3 * i + e] * (acc[A_INT + 3 * e + k] + 0.5 * h * r[3 * e + k])
            acc[A_S1 + 3 * i + k] += t * h
    for i in range(9):
        acc[A_INT + i] += r[i] * h
        acc[A_RSUM + i] += r[i]
        acc[A_S0 + i] += sk[i] * h
        acc[A_P0 + i] += acc[A_S0 + i] * h
        acc[A_P1 + i] += acc[A_S1 + i] * h
    acc[A_N] += 1.0
    # residual differences -> force noise (per channel variance)
    if s[S_HAVE_R] > 0.0:
        for k in range(6):
            d = x[6 + k, xcol] - s[S_PREV_R + k]
            acc[A_D2] += d * d * m6[k]  # m6: 1 / (2 sum of the squared row weights)
        acc[A_ND] += 6.0
    for k in range(6):
        s[S_PREV_R + k] = x[6 + k, xcol]
    s[S_HAVE_R] = 1.0
    # IMU samples up to t_j
    t_j = j * h
    while ptr < n_imu and imu_t[ptr] * rate <= j + 1e-9:
        ti = imu_t[ptr]
        ok = imu_ok[ptr]
        # rate at ti: linear between the previous sample and this one
        if s[S_HAVE_PREV] > 0.0:
            fr = 1.0 - (t_j - ti) * rate
            if fr < 0.0:
                fr = 0.0
            wx = s[S_OMPREV] + fr * (w[0] - s[S_OMPREV])
            wy = s[S_OMPREV + 1] + fr * (w[1] - s[S_OMPREV + 1])
            wz = s[S_OMPREV + 2] + fr * (w[2] - s[S_OMPREV + 2])
        else:
            wx, wy, wz = w[0], w[1], w[2]
        # the IMU's low-pass, modelled on the decoded rate at the IMU's own samples
        gap = ti - s[S_LAST_T]
        yx, yy, yz = wx, wy, wz
        if cfg[C_HAS_SOS] > 0.0:
            if not (gap <= cfg[C_GAP]):  # first sample or a gap: restart in steady state
                for sec in range(zi.shape[0]):
                    for e in range(2):
                        zi[sec, e, 0] = zi_unit[sec, e] * wx
                        zi[sec, e, 1] = zi_unit[sec, e] * wy
                        zi[sec, e, 2] = zi_unit[sec, e] * wz
                # at a fresh stream's start the sensor is at rest (the convention): the
                # model's steady state is the IMU's own, so it may be used at once there
                s[S_SETTLE] = cfg[C_SETTLE] if s[S_T] > 0.0 else cfg[C_SETTLE0]
            for comp in range(3):
                xin = wx if comp == 0 else (wy if comp == 1 else wz)
                for sec in range(sos.shape[0]):
                    b0, b1, b2 = sos[sec, 0], sos[sec, 1], sos[sec, 2]
                    a1, a2 = sos[sec, 4], sos[sec, 5]
                    y = b0 * xin + zi[sec, 0, comp]
                    zi[sec, 0, comp] = b1 * xin - a1 * y + zi[sec, 1, comp]
                    zi[sec, 1, comp] = b2 * xin - a2 * y
                    xin = y
                if comp == 0:
                    yx = xin
                elif comp == 1:
                    yy = xin
                else:
                    yz = xin
        elif not (gap <= cfg[C_GAP]):
            s[S_SETTLE] = 0.0
        s[S_LAST_T] = ti
        used = False
        if ok & 1:  # gyro usable
            u0, u1, u2 = imu_gyro[ptr, 0], imu_gyro[ptr, 1], imu_gyro[ptr, 2]
            gx = mount[0] * u0 + mount[1] * u1 + mount[2] * u2
            gy = mount[3] * u0 + mount[4] * u1 + mount[5] * u2
            gz = mount[6] * u0 + mount[7] * u1 + mount[8] * u2
            if s[S_SETTLE] <= 0.0:
                acc[A_GZ] += gx - yx
                acc[A_GZ + 1] += gy - yy
                acc[A_GZ + 2] += gz - yz
                acc[A_GN] += 1.0
                acc[A_GY] += math.sqrt(yx * yx + yy * yy + yz * yz)
                used = True
        if s[S_SETTLE] > 0.0:
            s[S_SETTLE] -= 1.0
        if ok & 2:  # magnetometer usable
            u0, u1, u2 = imu_mag[ptr, 0], imu_mag[ptr, 1], imu_mag[ptr, 2]
            mx = mount[0] * u0 + mount[1] * u1 + mount[2] * u2
            my = mount[3] * u0 + mount[4] * u1 + mount[5] * u2
            mz = mount[6] * u0 + mount[7] * u1 + mount[8] * u2
            nn = math.sqrt(mx * mx + my * my + mz * mz)
            if nn > 0.0:
                mx, my, mz = mx / nn, my / nn, mz / nn
                # The field was measured at ti, up to one force sample before t_j, whose
                # orientation r is: R(ti) = R(t_j) exp([w dtb x]), dtb = ti - t_j <= 0,
                # w the body rate. At the paper motion's 16 rad/s one sample is 0.9 deg,
                # which the daemon's IMU times (a few us off the force grid) used to
                # turn into yaw error.
                dtb = ti - t_j
                cx = w[1] * mz - w[2] * my
                cy = w[2] * mx - w[0] * mz
                cz = w[0] * my - w[1] * mx
                mx, my, mz = mx + dtb * cx, my + dtb * cy, mz + dtb * cz
                gx_ = r[0] * mx + r[1] * my + r[2] * mz
                gy_ = r[3] * mx + r[4] * my + r[5] * mz
                gz_ = r[6] * mx + r[7] * my + r[8] * mz
                if s[S_MREFV] < 0.0:  # learning the reference direction
                    s[S_MSUM] += gx_
                    s[S_MSUM + 1] += gy_
                    s[S_MSUM + 2] += gz_
                    s[S_MN] += 1.0
                    if s[S_MN] >= cfg[C_MAG_LEARN]:
                        nr = math.sqrt(s[S_MSUM] ** 2 + s[S_MSUM + 1] ** 2 + s[S_MSUM + 2] ** 2)
                        for i in range(3):
                            s[S_MREF + i] = s[S_MSUM + i] / nr
                        # Averaging on pays while the mean's own noise is above the
                        # uncertainty of the attitude it is rotated with (last update):
                        # its yaw, and its tilt about the horizontal field times
                        # tan(inclination) (the vertical field leaks into the horizontal
                        # direction). The error of the mean then stays in every later yaw
                        # measurement (the yaw sigma's floor, S_MREFV).
                        d_r = s[S_MREF] * gu[0] + s[S_MREF + 1] * gu[1] + s[S_MREF + 2] * gu[2]
                        hr2 = max(1.0 - d_r * d_r, 1e-4)
                        var_ref = cfg[C_MAG_VAR] / (hr2 * s[S_MN])
                        ysig2 = (s[S_SIG + 1] * s[S_SIG + 1]
                                 + 0.5 * d_r * d_r / hr2 * s[S_SIG] * s[S_SIG])
                        if s[S_MN] >= cfg[C_MAG_LEARN_MAX] or var_ref <= ysig2:
                            s[S_MREFV] = var_ref + ysig2
                    used = True
                else:
                    # horizontal parts (perpendicular to gravity) of reference and measurement
                    dr = s[S_MREF] * gu[0] + s[S_MREF + 1] * gu[1] + s[S_MREF + 2] * gu[2]
                    hr0 = s[S_MREF] - dr * gu[0]
                    hr1 = s[S_MREF + 1] - dr * gu[1]
                    hr2 = s[S_MREF + 2] - dr * gu[2]
                    dm = gx_ * gu[0] + gy_ * gu[1] + gz_ * gu[2]
                    hm0, hm1, hm2 = gx_ - dm * gu[0], gy_ - dm * gu[1], gz_ - dm * gu[2]
                    cr0 = hr1 * hm2 - hr2 * hm1
                    cr1 = hr2 * hm0 - hr0 * hm2
                    cr2 = hr0 * hm1 - hr1 * hm0
                    sn = cr0 * gu[0] + cr1 * gu[1] + cr2 * gu[2]
                    cs = hr0 * hm0 + hr1 * hm1 + hr2 * hm2
                    if cs * cs + sn * sn > 1e-4:  # field not (nearly) vertical
                        acc[A_MZ] += math.atan2(sn, cs)
                        acc[A_MN] += 1.0
                        used = True
        if used:
            counters[0] += 1
        ptr += 1
    s[S_OMPREV], s[S_OMPREV + 1], s[S_OMPREV + 2] = w[0], w[1], w[2]
    s[S_HAVE_PREV] = 1.0
    return ptr


@_jit
def fused_block(a, a0, lo, m, total, coef, taps, h, omega, chain, renorm, first, offset,  # type: ignore[no-untyped-def]
                x, s, p, acc, cfg, g, gu, m6, imu_t, imu_gyro, imu_mag, imu_ok, mount,
                sos, zi, zi_unit, counters, q_out, w_out, sig_out):  # pragma: no cover
    """Samples first .. lo + m (n = lo + m - first + 1) of a stream of `total`: the
    nominal by magnus4_block on sub-chunks ending at update samples, the filter in
    between. chain (4,), omega (3,): state of sample lo (updated in place to the last
    sample's). x (12, >= n): decoded rows of samples first.. (column 0 = sample first).
    Writes q_out (n, 4), w_out (3, n), sig_out (2, n). Returns IMU samples consumed."""
    k_every = int(cfg[C_K])
    rate = cfg[C_RATE]
    ptr = 0
    n_imu = imu_t.shape[0]
    last = lo + m
    cur = lo
    wtmp = np.empty(3)
    q = np.empty(4)
    r9 = np.empty(9)
    sk9 = np.empty(9)
    # _Work: the covariance work buffers of _update, once per block
    wg = np.empty((N_ERR, N_ERR))
    wgt = np.empty((N_ERR, N_ERR))
    nz_col = np.empty((N_ERR, NZ_MAX), dtype=np.int64)
    nz_val = np.empty((N_ERR, NZ_MAX))
    nz_n = np.zeros(N_ERR, dtype=np.int64)
    iw = np.zeros((4, N_ERR), dtype=np.int64)
    fw = np.zeros((N_FW, N_ERR))
    mo = np.empty((3, 2, 3, 4, 4))
    fv = np.empty((7, 9))
    if first == lo:  # sample lo (= 0) is emitted too: the starting state
        if s[S_SKIP0] > 0.0:  # a restored state: already filtered by the previous stream
            s[S_SKIP0] = 0.0
            s[S_OMPREV], s[S_OMPREV + 1], s[S_OMPREV + 2] = omega[0], omega[1], omega[2]
            s[S_HAVE_PREV] = 1.0
        else:
            ptr = _sample(lo, chain, omega, 0, x, s, acc, g, gu, h, rate, m6, cfg, imu_t,
                          imu_gyro, imu_mag, imu_ok, ptr, n_imu, mount, sos, zi, zi_unit,
                          counters, r9, sk9)
            if (lo + 1 + offset) % k_every == 0:
                _update(p, s, acc, cfg, chain, omega, zi, zi_unit, gu, h, wg, wgt, nz_col,
                        nz_val, nz_n, iw, fw, mo, fv)
        for c in range(4):
            q_out[0, c] = chain[c]
        for c in range(3):
            w_out[c, 0] = omega[c]
        sig_out[0, 0], sig_out[1, 0] = s[S_SIG], s[S_SIG + 1]
    while cur < last:
        # next update sample after cur: smallest j > cur with (j + 1 + offset) % K == 0
        rem = (cur + 1 + offset) % k_every
        end = cur + (k_every - rem)
        if end > last:
            end = last
        ms = end - cur
        c0 = cur - 1 - a0
        a_sub = np.empty((3, ms + 3))
        for comp in range(3):
            b = s[S_BA + comp]
            for j in range(ms + 3):
                a_sub[comp, j] = a[comp, c0 + j] - b
        qb = np.empty((4, ms + 1))
        wb = np.empty((3, ms))
        magnus4_block(a_sub, cur - 1, cur, ms, total, coef, taps, 1.0, 1.0, 1.0, h, omega,
                      chain, renorm, qb, wb)
        for k in range(1, ms + 1):
            j = cur + k
            o = j - first
            for c in range(4):
                q[c] = qb[c, k]
            for c in range(3):
                wtmp[c] = wb[c, k - 1]
            ptr = _sample(j, q, wtmp, o, x, s, acc, g, gu, h, rate, m6, cfg, imu_t, imu_gyro,
                          imu_mag, imu_ok, ptr, n_imu, mount, sos, zi, zi_unit, counters,
                          r9, sk9)
            if j == end and (j + 1 + offset) % k_every == 0:
                _update(p, s, acc, cfg, q, wtmp, zi, zi_unit, gu, h, wg, wgt, nz_col, nz_val,
                        nz_n, iw, fw, mo, fv)
                s[S_OMPREV], s[S_OMPREV + 1], s[S_OMPREV + 2] = wtmp[0], wtmp[1], wtmp[2]
            for c in range(4):
                q_out[o, c] = q[c]
            for c in range(3):
                w_out[c, o] = wtmp[c]
            sig_out[0, o], sig_out[1, o] = s[S_SIG], s[S_SIG + 1]
            if j == end:
                for c in range(4):
                    chain[c] = q[c]
                for c in range(3):
                    omega[c] = wtmp[c]
        cur = end
    return ptr
