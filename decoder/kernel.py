"""Compiled (numba) kernels of the default decoder's sequential per-sample work.

`magnus4_block` is `Magnus4Integrator.push`'s arithmetic for one block in one
compiled call (Hermite slopes, body-rate increments with or without the leak, the
4th-order Magnus rotation vector, the exponential map, the running product
renormalised at fixed sample indices); `rotate_pairs` is `StreamDecoder._rotate`
(R(q) F_a + g and R(q) F_e). The numpy implementations in decoder.ide and decoder.stream
stay the reference (`kernel="numpy"`); tests/test_decoder_kernel.py checks these
against them (1e-12 relative).

Explicit signatures: compiled when this module is first imported (by the first
`Magnus4Integrator(kernel="numba")`), cached on disk where numba can write a cache
(next to this file or in the user's cache directory); where it cannot (read-only
package directory and no writable cache directory), compiled without a cache.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np
from numba import njit

# sin(a/2)/a and cos(a/2) by their power series in a^2 (as decoder.ide._SERIES).
_SERIES_TERMS = 6
_SIN = tuple((-1.0) ** j / (2.0 ** (2 * j + 1) * math.factorial(2 * j + 1))
             for j in range(_SERIES_TERMS))
_COS = tuple((-1.0) ** j / (2.0 ** (2 * j) * math.factorial(2 * j))
             for j in range(_SERIES_TERMS))
S0, S1, S2, S3, S4, S5 = _SIN
C0, C1, C2, C3, C4, C5 = _COS
SERIES_MAX_SQ = 0.25**2

_MAGNUS4_SIG = ("void(float64[:, ::1], int64, int64, int64, int64, float64[:, ::1], "
                "float64[:, ::1], float64, float64, float64, float64, float64[::1], "
                "float64[::1], int64, float64[:, ::1], float64[:, ::1])")
_ROTATE_SIG = "void(float64[:, :], float64[:, :], float64[::1], float64[:, :, ::1])"


def _jit(signature: str) -> Callable[[Callable[..., Any]], Any]:
    """njit with an explicit signature (eager compilation), cached when possible."""
    def wrap(fn: Callable[..., Any]) -> Any:
        try:
            return njit(signature, cache=True, nogil=True)(fn)
        except RuntimeError:  # "cannot cache ...: no locator available" (read-only)
            return njit(signature, cache=False, nogil=True)(fn)
    return wrap


@_jit(_MAGNUS4_SIG)
def magnus4_block(a, a0, lo, m, total, coef, taps, lam, lam_g1, lam_g2, h,  # type: ignore[no-untyped-def]
                  omega0, chain0, renorm, q_out, w_out):  # pragma: no cover - compiled
    """Intervals lo .. lo + m - 1 of a stream of `total` samples.

    a (3, L): alpha_b, column j = global sample a0 + j, covering lo - 1 .. lo + m + 1
    (zero where outside the stream); coef, taps (3, 4): Magnus4Integrator.coef and
    .taps; omega0 (3,), chain0 (4,) [x, y, z, w]: omega and q of sample lo.
    Writes q_out (4, m + 1) (column 0 = chain0, column j = sample lo + j) and
    w_out (3, m) (omega of samples lo + 1 .. lo + m).

    Four passes over the block: the independent ones (the 4-tap filter; the Magnus
    vector and the exponential map) are plain loops that the compiler vectorises,
    the two sequential ones (the body-rate sum; the running product) are short.
    """
    # 1. Increments over the interval and at its Gauss nodes: y[r, comp], rows
    #    d_omega, part1, part2 (as Magnus4Integrator._rates). (1-D views with
    #    indices from 0: no negative-index checks, so the loops vectorise.)
    y = np.empty((3, 3, m))
    c0 = lo - a0  # column of alpha_lo
    for r in range(3):
        t0, t1, t2, t3 = taps[r, 0], taps[r, 1], taps[r, 2], taps[r, 3]
        for comp in range(3):
            src = a[comp, c0 - 1:c0 + m + 2]
            dst = y[r, comp]
            for j in range(m):
                dst[j] = t0 * src[j] + t1 * src[j + 1] + t2 * src[j + 2] + t3 * src[j + 3]
    inv2h = 0.5 / h
    s = np.empty(2)
    for j in (0, m - 1):  # intervals at the stream's ends: explicit (one-sided) slopes
        k = lo + j
        if not (k == 0 or k == total - 2):
            continue
        c = k - a0
        for comp in range(3):
            for e in range(2):
                i = k + e
                ci = i - a0
                if total == 1:
                    s[e] = 0.0
                elif total == 2:
                    s[e] = (a[comp, 1 - a0] - a[comp, -a0]) / h
                elif i == 0:
                    s[e] = (-3.0 * a[comp, ci] + 4.0 * a[comp, ci + 1]
                            - a[comp, ci + 2]) * inv2h
                elif i == total - 1:
                    s[e] = (3.0 * a[comp, ci] - 4.0 * a[comp, ci - 1]
                            + a[comp, ci - 2]) * inv2h
                else:
                    s[e] = (a[comp, ci + 1] - a[comp, ci - 1]) * inv2h
            x0, x1, x2, x3 = a[comp, c], s[0], a[comp, c + 1], s[1]
            for r in range(3):
                y[r, comp, j] = (coef[r, 0] * x0 + coef[r, 1] * x1 + coef[r, 2] * x2
                                 + coef[r, 3] * x3)
    # 2. Body rate at the samples, omega_k+1 = lam omega_k + d_omega_k (sequential),
    #    and at the left end of each interval.
    left = np.empty((3, m))
    ox, oy, oz = omega0[0], omega0[1], omega0[2]
    dx, dy, dz = y[0, 0], y[0, 1], y[0, 2]  # (the 3 components in one loop: 3 chains)
    wx, wy, wz = w_out[0], w_out[1], w_out[2]
    lx, ly, lz = left[0], left[1], left[2]
    if lam == 1.0:
        for j in range(m):
            lx[j], ly[j], lz[j] = ox, oy, oz
            ox, oy, oz = dx[j] + ox, dy[j] + oy, dz[j] + oz
            wx[j], wy[j], wz[j] = ox, oy, oz
    else:
        for j in range(m):
            lx[j], ly[j], lz[j] = ox, oy, oz
            ox, oy, oz = dx[j] + lam * ox, dy[j] + lam * oy, dz[j] + lam * oz
            wx[j], wy[j], wz[j] = ox, oy, oz
    # 3. Rates at the Gauss nodes, the 4th-order Magnus vector theta = h/2 (w1 + w2)
    #    + sqrt(3)/12 h^2 (w1 x w2), and dq = exp([theta/2, 0]) (rows x, y, z, w).
    half_h = 0.5 * h
    c_cross = math.sqrt(3.0) / 12.0 * h * h
    g1, g2 = lam_g1, lam_g2  # 1.0 without the leak (then g * x == x exactly)
    dq = np.empty((4, m))
    sq = np.empty(m)
    ux, uy, uz = y[1, 0], y[1, 1], y[1, 2]
    vx, vy, vz = y[2, 0], y[2, 1], y[2, 2]
    qx_, qy_, qz_, qw_ = dq[0], dq[1], dq[2], dq[3]
    for j in range(m):
        ax, ay, az = ux[j] + g1 * lx[j], uy[j] + g1 * ly[j], uz[j] + g1 * lz[j]
        bx, by, bz = vx[j] + g2 * lx[j], vy[j] + g2 * ly[j], vz[j] + g2 * lz[j]
        tx = (ax + bx) * half_h + (ay * bz - az * by) * c_cross
        ty = (ay + by) * half_h + (az * bx - ax * bz) * c_cross
        tz = (az + bz) * half_h + (ax * by - ay * bx) * c_cross
        qx_[j] = tx
        qy_[j] = ty
        qz_[j] = tz
        sq[j] = tx * tx + ty * ty + tz * tz
    small = True
    for j in range(m):
        if sq[j] > SERIES_MAX_SQ:
            small = False
    if small:  # the usual case: sin(a/2)/a, cos(a/2) by power series
        for j in range(m):
            t = sq[j]
            sinc = S0 + t * (S1 + t * (S2 + t * (S3 + t * (S4 + t * S5))))
            qx_[j] *= sinc
            qy_[j] *= sinc
            qz_[j] *= sinc
            qw_[j] = C0 + t * (C1 + t * (C2 + t * (C3 + t * (C4 + t * C5))))
    else:  # as the reference: sin and cos for the whole block
        for j in range(m):
            angle = math.sqrt(sq[j])
            if angle < 1e-4:
                sinc = 0.5 - angle * angle / 48.0
            else:
                sinc = math.sin(0.5 * angle) / angle
            qx_[j] *= sinc
            qy_[j] *= sinc
            qz_[j] *= sinc
            qw_[j] = math.cos(0.5 * angle)
    # 4. q_k+1 = q_k * dq_k (Hamilton, [x, y, z, w]), renormalised after the samples
    #    whose index is a multiple of renorm (fixed indices: split invariant).
    qx, qy, qz, qw = chain0[0], chain0[1], chain0[2], chain0[3]
    q_out[0, 0] = qx
    q_out[1, 0] = qy
    q_out[2, 0] = qz
    q_out[3, 0] = qw
    next_renorm = -(-(lo + 1) // renorm) * renorm
    for j in range(m):
        dx, dy, dz, dw = dq[0, j], dq[1, j], dq[2, j], dq[3, j]
        nx = qw * dx + dw * qx + (qy * dz - qz * dy)
        ny = qw * dy + dw * qy + (qz * dx - qx * dz)
        nz = qw * dz + dw * qz + (qx * dy - qy * dx)
        nw = qw * dw - (qx * dx + qy * dy + qz * dz)
        if lo + j + 1 == next_renorm:
            next_renorm += renorm
            scale = 1.0 / math.sqrt(nx * nx + ny * ny + nz * nz + nw * nw)
            nx, ny, nz, nw = nx * scale, ny * scale, nz * scale, nw * scale
        qx, qy, qz, qw = nx, ny, nz, nw
        q_out[0, j + 1] = qx
        q_out[1, j + 1] = qy
        q_out[2, j + 1] = qz
        q_out[3, j + 1] = qw


@_jit(_ROTATE_SIG)
def rotate_pairs(quat, x, g, out):  # type: ignore[no-untyped-def]  # pragma: no cover
    """out[0] = R(q) x[0:3] + g, out[1] = R(q) x[3:6] (q v q* for a non-unit q), per
    sample; quat (n, 4) [x, y, z, w], x (>= 6, >= n), g (3,), out (2, n, 3): sample-major,
    as the wire writes them (a transposed layout would cost a strided copy per block)."""
    n = quat.shape[0]
    for i in range(n):
        qx, qy, qz, qw = quat[i, 0], quat[i, 1], quat[i, 2], quat[i, 3]
        xx, yy, zz, ww = qx * qx, qy * qy, qz * qz, qw * qw
        xy, xz, yz = qx * qy, qx * qz, qy * qz
        wx, wy, wz = qw * qx, qw * qy, qw * qz
        r00 = ww + xx - yy - zz
        r11 = ww - xx + yy - zz
        r22 = ww - xx - yy + zz
        r01, r10 = 2.0 * (xy - wz), 2.0 * (xy + wz)
        r02, r20 = 2.0 * (xz + wy), 2.0 * (xz - wy)
        r12, r21 = 2.0 * (yz - wx), 2.0 * (yz + wx)
        vx, vy, vz = x[0, i], x[1, i], x[2, i]
        out[0, i, 0] = (r00 * vx + r01 * vy + r02 * vz) + g[0]
        out[0, i, 1] = (r10 * vx + r11 * vy + r12 * vz) + g[1]
        out[0, i, 2] = (r20 * vx + r21 * vy + r22 * vz) + g[2]
        vx, vy, vz = x[3, i], x[4, i], x[5, i]
        out[1, i, 0] = r00 * vx + r01 * vy + r02 * vz
        out[1, i, 1] = r10 * vx + r11 * vy + r12 * vz
        out[1, i, 2] = r20 * vx + r21 * vy + r22 * vz
