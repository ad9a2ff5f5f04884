"""The figures of `sixaxis report` (PNG, matplotlib through lab.plots).

- fig10-forces.png: the 12 branch forces against the FDE of the reference motion
  (the paper's Fig. 10);
- fig11-acceleration.png: decoded against reference acceleration, linear and angular,
  per axis, pedestal frame, at the IMU's bandwidth (Fig. 11);
- fig12-error.png: the error over time, per axis, in % of each reference's range
  (eq. 39's normalisation: its value is the largest |error| shown) (Fig. 12);
- health.png: decoded flags and the largest compatibility residual over time.

Time series are drawn over a window of PLOT_WINDOW_S in the middle of the recording
(a 5 Hz motion over minutes is a solid band); the error and health plots over all of it.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from lab.plots import pyplot
from lab.report import AXES, Report, Series, health_flag_names

PLOT_WINDOW_S = 1.0
DPI = 80
FILES = ("fig10-forces.png", "fig11-acceleration.png", "fig12-error.png", "health.png")


def _window(t: npt.NDArray[np.float64]) -> npt.NDArray[np.bool_]:
    mid = 0.5 * (t[0] + t[-1])
    lo, hi = mid - PLOT_WINDOW_S / 2, mid + PLOT_WINDOW_S / 2
    out: npt.NDArray[np.bool_] = (t >= lo) & (t <= hi)
    return out


def write_all(report: Report, out_dir: Path) -> list[Path]:
    """Draw every figure into out_dir; raises lab.plots.PlotsUnavailable without matplotlib."""
    plt = pyplot()
    s = report.series
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = []
    for name, draw in zip(FILES, (_forces, _acceleration, _error, _health), strict=True):
        fig = draw(plt, s, report.data)
        p = out_dir / name
        fig.savefig(p, dpi=DPI)
        plt.close(fig)
        paths.append(p)
    return paths


def _forces(plt: Any, s: Series, d: dict[str, Any]) -> Any:
    w = _window(s.t_force)
    fig, axes = plt.subplots(4, 3, figsize=(11, 8.5), sharex=True)
    ref = d["branch_force"]["reference"]
    for i, ax in enumerate(axes.flat):
        ax.plot(s.t_force[w], s.forces_ref[w, i], color="C0", lw=1.6, label=f"FDE ({ref})")
        ax.plot(s.t_force[w], s.forces[w, i], color="C3", lw=0.7, label="measured")
        ax.set_title(f"branch {i + 1}", fontsize=9)
        ax.tick_params(labelsize=7)
    for ax in axes[:, 0]:
        ax.set_ylabel("force / N", fontsize=8)
    for ax in axes[-1]:
        ax.set_xlabel("t / s", fontsize=8)
    axes.flat[0].legend(fontsize=7, loc="upper right")
    bf = d["branch_force"]
    fig.suptitle(f"Branch forces vs FDE of the {ref} motion (Fig. 10): branch 1 "
                 f"{bf['df1min_percent']:+.3g} .. {bf['df1max_percent']:+.3g} %", fontsize=10)
    fig.tight_layout()
    return fig


def _acceleration(plt: Any, s: Series, d: dict[str, Any]) -> Any:
    w = _window(s.t_imu)
    fig, axes = plt.subplots(2, 3, figsize=(11, 5.5), sharex=True)
    rows = ((s.sf_dec, s.sf_imu, s.sf_true, "specific force / m s$^{-2}$"),
            (s.eps_dec, s.eps_imu, s.eps_true, "angular acc. / rad s$^{-2}$"))
    for r, (dec, imu, true, label) in enumerate(rows):
        valid = s.valid_a if r == 0 else s.valid_e
        for a, ax in enumerate(axes[r]):
            ax.plot(s.t_imu[w], dec[w, a], color="C3", lw=1.0, label="decoded")
            used = w & valid
            ax.plot(s.t_imu[used], imu[used, a], ".", color="C0", ms=3, label="IMU (used)")
            if true is not None:
                ax.plot(s.t_imu[w], true[w, a], color="k", lw=0.6, ls="--", label="truth")
            ax.set_title(f"{'linear' if r == 0 else 'angular'} {AXES[a]}", fontsize=9)
            ax.tick_params(labelsize=7)
        axes[r, 0].set_ylabel(label, fontsize=8)
    for ax in axes[-1]:
        ax.set_xlabel("t / s", fontsize=8)
    axes[0, 0].legend(fontsize=7, loc="upper right")
    vi = d["vs_imu"]
    fig.suptitle(f"Decoded vs reference, pedestal frame, at the IMU's {vi['bandwidth_hz']:g} Hz "
                 f"(Fig. 11): δa {_p(vi['da_percent'])} %, δe {_p(vi['de_percent'])} %",
                 fontsize=10)
    fig.tight_layout()
    return fig


def _error(plt: Any, s: Series, d: dict[str, Any]) -> Any:
    fig, axes = plt.subplots(2, 1, figsize=(10, 5.5), sharex=True)
    for r, (dec, imu, valid, name) in enumerate(
            ((s.sf_dec, s.sf_imu, s.valid_a, "δa"), (s.eps_dec, s.eps_imu, s.valid_e, "δe"))):
        ax = axes[r]
        for a in range(3):
            span = float(np.ptp(imu[valid, a])) or 1.0
            err = 100.0 * (dec[valid, a] - imu[valid, a]) / span
            ax.plot(s.t_imu[valid], err, ".", ms=2, label=AXES[a])
        ax.set_ylabel(f"{name}(t) / % of range", fontsize=8)
        ax.tick_params(labelsize=7)
        ax.legend(fontsize=7, loc="upper right", markerscale=4)
    axes[-1].set_xlabel("t / s", fontsize=8)
    fig.suptitle("Decoded minus IMU over time, pedestal frame (Fig. 12)", fontsize=10)
    fig.tight_layout()
    return fig


def _health(plt: Any, s: Series, d: dict[str, Any]) -> Any:
    fig, axes = plt.subplots(2, 1, figsize=(10, 5), sharex=True,
                             gridspec_kw={"height_ratios": [1.3, 1]})
    from decoder.health import channels_flagged

    names = health_flag_names()
    rows = [(name, (s.flags & np.uint32(bit)) != 0) for bit, name in names.items()]
    per_channel = channels_flagged(s.flags)
    rows += [(f"ch {i + 1}", per_channel[:, i]) for i in range(12)]
    ax = axes[0]
    for k, (_name, on) in enumerate(rows):
        if on.any():
            ax.plot(s.t_force[on], np.full(int(on.sum()), k), "|", color="C3", ms=6)
    ax.set_yticks(range(len(rows)), [n for n, _ in rows], fontsize=6)
    ax.set_ylim(-0.5, len(rows) - 0.5)
    ax.set_title(f"flags ({100 * d['health']['flagged_fraction']:.3g} % of samples flagged)",
                 fontsize=9)
    ax = axes[1]
    ax.semilogy(s.t_force, np.maximum(s.residual_max, 1e-12), lw=0.5)
    ax.set_ylabel("max |residual|", fontsize=8)
    ax.set_xlabel("t / s", fontsize=8)
    ax.tick_params(labelsize=7)
    fig.suptitle("Channel health", fontsize=10)
    fig.tight_layout()
    return fig


def _p(x: float | None) -> str:
    return "n/a" if x is None else f"{x:.3g}"
