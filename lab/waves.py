"""Wave height from a buoy-mounted sensor: the paper's section 5.2 (docs/waves.md).

From the decoded ground-frame acceleration `acc` of a recording:

1. the vertical acceleration, positive up: `a_up = -acc . g/|g|` with the recording's
   gravity vector (the paper's `(9.80665, 0, 0)`: x0 points down). The decoder's `acc`
   is the kinematic acceleration (`a = R f + g`: gravity is already removed), so its
   mean is ~0 and is reported as a check; what is left of a static offset or a slow
   tilt error lies below the wave band and is filtered out with the drift;
2. the significant wave height from the spectrum, per window: the Welch spectrum of
   `a_up` divided by `(2 pi f)^4` is the heave spectrum; `m0` its integral over the wave
   band, `Hs = 4 sqrt(m0)`; also the peak period Tp and the mean periods Tm01, Tm02;
3. the heave by double integration in the frequency domain: `Z(f) = -A(f) / (2 pi f)^2`
   times a band-pass (cosine roll-offs below `f1` and above `f2`): the drift a time-domain
   double integral accumulates from any offset or low-frequency error (it grows as t^2) is
   never formed, because nothing below the band is integrated;
4. zero up-crossing waves of that heave: `H1/3`, the mean of the highest third of the
   wave heights, with `Hmax`, the number of waves and their mean period Tz (leaving out
   the first and last SETTLE_PERIODS / f1 seconds of the recording, where the
   integration has data on one side only).

Windows are consecutive and whole (`window_s`, 20 minutes by default, as a wave buoy's
burst); a recording shorter than one window is an error that says how long it needs.
For a recording of the sim:// source the same processing runs on the simulated true
acceleration, next to the nominal Hs of the scenario (`decoder.simulate.heave_amplitudes`).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from lab.inputs import LabInputError, Run, open_run
from wire.messages import TOPIC_DECODED

F64 = npt.NDArray[np.float64]

SCHEMA = "sixaxis.waves/1"
# A window with more of its samples missing (filled by interpolation) than this is
# reported but marked invalid: the filled stretch carries no waves.
MAX_MISSING_FRACTION = 0.01
LOW_ROLLOFF = 0.5  # the integration's high-pass rises from LOW_ROLLOFF * f1 to f1
HIGH_ROLLOFF = 1.25  # and its low-pass falls from f2 to HIGH_ROLLOFF * f2
# The heave within this many periods of the band's lower edge of either end of the
# recording is left out of the zero-crossing analysis: there the integration has data on
# one side only (with the mirrored end its error is up to 2-6 % of the heave 2 periods
# from the end, under 1 % after 4; tests/test_lab_waves.py).
SETTLE_PERIODS = 2.0


@dataclass(frozen=True)
class WaveSettings:
    window_s: float = 1200.0  # analysis window (consecutive, whole windows)
    band_hz: tuple[float, float] = (0.04, 0.5)  # the wave band: below is drift, above noise
    segment_s: float = 256.0  # Welch segment (Hann, 50 % overlap): resolution 1 / segment_s

    def check(self, rate_hz: float) -> None:
        """One-line errors naming the option at fault."""
        f1, f2 = self.band_hz
        nyquist = 0.5 * rate_hz
        if not (math.isfinite(f1) and math.isfinite(f2) and 0 < f1 < f2):
            raise LabInputError(f"--band {f1:g} {f2:g}: expected 0 < F1 < F2 (Hz)")
        if f2 * HIGH_ROLLOFF >= nyquist:
            raise LabInputError(f"--band {f1:g} {f2:g}: the upper edge (with its roll-off to "
                                f"{HIGH_ROLLOFF * f2:g} Hz) must stay below the Nyquist "
                                f"frequency {nyquist:g} Hz of the {rate_hz:g} Hz recording")
        if not (math.isfinite(self.window_s) and self.window_s > 0):
            raise LabInputError(f"--window {self.window_s:g}: expected seconds > 0")
        if not (math.isfinite(self.segment_s) and self.segment_s > 0):
            raise LabInputError(f"--segment {self.segment_s:g}: expected seconds > 0")
        if self.segment_s * f1 < 4.0:
            raise LabInputError(f"--segment {self.segment_s:g}: a Welch segment must hold 4 "
                                f"periods of the band's lower edge {f1:g} Hz, i.e. at least "
                                f"{4.0 / f1:g} s (or raise --band F1)")
        if self.segment_s > self.window_s:
            raise LabInputError(f"--segment {self.segment_s:g}: longer than the window "
                                f"(--window {self.window_s:g})")


@dataclass
class Spectrum:
    f_hz: F64  # bins in the wave band
    heave_m2_per_hz: F64  # S_eta(f) = S_a(f) / (2 pi f)^4
    acc_m2s4_per_hz: F64  # S_a(f), the vertical acceleration's own spectrum


@dataclass
class ZeroCrossing:
    heights_m: F64  # one per zero up-crossing wave
    periods_s: F64

    @property
    def waves(self) -> int:
        return int(self.heights_m.size)

    @property
    def h13(self) -> float:
        """Mean of the highest third of the waves (NaN below 3 waves)."""
        n = self.waves // 3
        if n == 0:
            return math.nan
        return float(np.mean(np.sort(self.heights_m)[-n:]))

    @property
    def hmax(self) -> float:
        return float(self.heights_m.max()) if self.waves else math.nan

    @property
    def tz(self) -> float:
        return float(self.periods_s.mean()) if self.waves else math.nan


@dataclass
class WaveStats:
    """What one window of one vertical acceleration gives."""

    spectrum: Spectrum
    crossing: ZeroCrossing
    heave: F64  # m, the window's samples
    m0: float
    m1: float
    m2: float
    sampling_rel: float  # 1-sigma relative error of Hs from a finite record of a random sea

    @property
    def hs(self) -> float:
        return 4.0 * math.sqrt(self.m0)

    @property
    def tp(self) -> float:
        s = self.spectrum
        return 1.0 / float(s.f_hz[int(np.argmax(s.heave_m2_per_hz))]) if s.f_hz.size else math.nan

    @property
    def tm01(self) -> float:
        return self.m0 / self.m1 if self.m1 > 0 else math.nan

    @property
    def tm02(self) -> float:
        return math.sqrt(self.m0 / self.m2) if self.m2 > 0 else math.nan

    def summary(self) -> dict[str, float | int]:
        c = self.crossing
        return {"hs_m0_m": self.hs, "h13_m": c.h13, "hmax_m": c.hmax, "waves": c.waves,
                "tp_s": self.tp, "tm01_s": self.tm01, "tm02_s": self.tm02, "tz_s": c.tz,
                "m0_m2": self.m0, "heave_rms_m": float(np.std(self.heave)),
                "hs_sampling_sigma_pct": 100.0 * self.sampling_rel}


@dataclass
class Window:
    start_s: float  # stream time of the first sample (sample index / rate)
    end_s: float
    samples: int
    missing: int  # samples filled by interpolation
    mean_acc_up: float  # m/s^2, before filtering (~0: gravity is removed by the decoder)
    measured: WaveStats
    truth: WaveStats | None = None  # the same processing of the simulated true acceleration

    @property
    def valid(self) -> bool:
        return self.missing <= MAX_MISSING_FRACTION * self.samples


@dataclass
class WavesResult:
    path: Path
    rate_hz: float
    up: F64  # unit vector, ground frame
    settings: WaveSettings
    record_s: float  # decoded span, s
    samples: int
    missing: int
    holes: int
    windows: list[Window] = field(default_factory=list)
    scenario: str = ""  # sim:// scenario name, or ""
    hs_nominal_m: float | None = None  # the scenario's own Hs (4 sqrt(sum a^2 / 2))
    notes: list[str] = field(default_factory=list)

    def time_of(self, w: Window) -> F64:
        return np.asarray(w.start_s + np.arange(w.samples) / self.rate_hz, dtype=float)


# --- the processing --------------------------------------------------------------------

def vertical_up(gravity: F64) -> F64:
    """The unit vector pointing up (against gravity) in the ground frame."""
    g = np.asarray(gravity, dtype=float)
    norm = float(np.linalg.norm(g))
    if not (math.isfinite(norm) and norm > 0):
        raise LabInputError(f"gravity {g.tolist()}: cannot tell up from it (sensor.gravity)")
    return np.asarray(-g / norm)


def fill_holes(sample_index: npt.NDArray[np.int64], values: F64
               ) -> tuple[F64, npt.NDArray[np.bool_], int, int]:
    """Values on the contiguous index grid first..last (of the finite values), holes (and
    non-finite values) linearly interpolated: (values, which samples were there, holes,
    first index)."""
    idx = np.asarray(sample_index, dtype=np.int64)
    order = np.argsort(idx, kind="stable")
    idx, vals = idx[order], np.asarray(values, dtype=float)[order]
    keep = np.concatenate([[True], np.diff(idx) > 0]) & np.isfinite(vals)
    idx, vals = idx[keep], vals[keep]
    if idx.size < 2:
        return vals, np.ones(vals.size, dtype=bool), 0, int(idx[0]) if idx.size else 0
    grid = np.arange(idx[0], idx[-1] + 1)
    have = np.zeros(grid.size, dtype=bool)
    have[idx - idx[0]] = True
    holes = int(np.count_nonzero(np.diff(have.astype(np.int8)) == -1))
    out = np.interp(grid, idx, vals) if not have.all() else vals
    return np.asarray(out, dtype=float), have, holes, int(idx[0])


def band_weights(f: F64, band_hz: tuple[float, float]) -> F64:
    """1 in the band, raised-cosine roll-offs outside it (see LOW_/HIGH_ROLLOFF), 0 beyond."""
    f1, f2 = band_hz
    lo, hi = LOW_ROLLOFF * f1, HIGH_ROLLOFF * f2
    w = np.zeros_like(f, dtype=float)
    w[(f >= f1) & (f <= f2)] = 1.0
    up = (f > lo) & (f < f1)
    w[up] = 0.5 * (1.0 - np.cos(math.pi * (f[up] - lo) / (f1 - lo)))
    down = (f > f2) & (f < hi)
    w[down] = 0.5 * (1.0 + np.cos(math.pi * (f[down] - f2) / (hi - f2)))
    return w


def integrate_heave(acc_up: F64, rate_hz: float, band_hz: tuple[float, float]) -> F64:
    """Heave (m) from vertical acceleration (m/s^2) by double integration in the frequency
    domain, band-limited to `band_hz`.

    The record is mirrored at both ends over two periods of the band's lower edge (so
    the ends meet without a step), tapered over the mirrored part and zero-padded to
    twice its length (so the FFT's circular wrap-around cannot fold one end into the
    other); the first and last ~SETTLE_PERIODS / f1 seconds are less certain than the rest."""
    from scipy.fft import irfft, next_fast_len, rfft, rfftfreq

    x = np.asarray(acc_up, dtype=float)
    n = x.size
    x = x - x.mean()
    m = min(round(2.0 * rate_hz / band_hz[0]), n - 1)
    if m > 0:
        x = np.pad(x, m, mode="reflect")
        ramp = 0.5 * (1.0 - np.cos(math.pi * np.arange(m) / m))
        x[:m] *= ramp
        x[-m:] *= ramp[::-1]
    size = next_fast_len(2 * x.size, real=True)
    f = rfftfreq(size, 1.0 / rate_hz)
    gain = np.zeros_like(f)
    gain[1:] = -band_weights(f[1:], band_hz) / (2.0 * math.pi * f[1:]) ** 2
    z = irfft(rfft(x, size) * gain, size)
    return np.asarray(z[m:m + n], dtype=float)


def heave_spectrum(acc_up: F64, rate_hz: float, settings: WaveSettings) -> Spectrum:
    """Welch spectrum of the acceleration (Hann, 50 % overlap) and S_eta = S_a / w^4 in
    the band."""
    from scipy.signal import welch

    nper = min(round(settings.segment_s * rate_hz), acc_up.size)
    f, s_a = welch(acc_up, fs=rate_hz, window="hann", nperseg=nper, noverlap=nper // 2,
                   detrend="constant")
    f1, f2 = settings.band_hz
    sel = (f >= f1) & (f <= f2)
    fb = np.asarray(f[sel], dtype=float)
    sa = np.asarray(s_a[sel], dtype=float)
    return Spectrum(fb, sa / (2.0 * math.pi * fb) ** 4, sa)


def zero_upcrossing(heave: F64, rate_hz: float) -> ZeroCrossing:
    """The waves between consecutive zero up-crossings of `heave` (mean removed): each
    one's height (crest to trough) and period (between interpolated crossings)."""
    z = np.asarray(heave, dtype=float) - float(np.mean(heave))
    up = np.flatnonzero((z[:-1] < 0.0) & (z[1:] >= 0.0))
    if up.size < 2:
        return ZeroCrossing(np.zeros(0), np.zeros(0))
    t_cross = (up + z[up] / (z[up] - z[up + 1])) / rate_hz  # linear interpolation
    heights = np.array([z[a:b + 1].max() - z[a:b + 1].min()
                        for a, b in zip(up[:-1].tolist(), up[1:].tolist(), strict=True)])
    return ZeroCrossing(heights, np.diff(t_cross))


def wave_stats(acc_up: F64, heave: F64, rate_hz: float, settings: WaveSettings,
               crossing: slice = slice(None)) -> WaveStats:
    """Spectrum and moments of `acc_up`, zero up-crossing waves of `heave[crossing]`."""
    spec = heave_spectrum(acc_up, rate_hz, settings)
    f, s = spec.f_hz, spec.heave_m2_per_hz
    df = float(f[1] - f[0]) if f.size > 1 else 0.0
    m0, m1, m2 = (float(np.sum(s * f**k) * df) for k in (0, 1, 2))
    # Var(m0 estimate) of a Gaussian sea over T seconds ~ (1/T) integral S^2 df
    duration = acc_up.size / rate_hz
    rel_m0 = math.sqrt(float(np.sum(s**2) * df) / duration) / m0 if m0 > 0 else math.nan
    return WaveStats(spec, zero_upcrossing(heave[crossing], rate_hz), heave, m0, m1, m2,
                     0.5 * rel_m0)


def _decoded_span(run: Run) -> tuple[float, int]:
    d = run[TOPIC_DECODED]
    idx = d.sample_index
    return (float(idx.max() - idx.min() + 1) / run.rate_hz if idx.size else 0.0), int(idx.size)


def analyse(path: str | Path, settings: WaveSettings | None = None,
            progress: Callable[[float, float], None] | None = None) -> WavesResult:
    """Open `path` and compute the wave statistics of each whole window."""
    settings = settings or WaveSettings()
    run = open_run(path, need=[TOPIC_DECODED])
    rate = run.rate_hz
    if not rate > 0:
        raise LabInputError(f"{run.path}: no sample rate in its decoded headers")
    settings.check(rate)
    span_s, count = _decoded_span(run)
    per_window = round(settings.window_s * rate)
    d = run[TOPIC_DECODED]
    up = vertical_up(run.gravity)
    acc_up, have, holes, first = fill_holes(d.sample_index, np.asarray(d["acc"]) @ up)
    n_win = acc_up.size // per_window
    if n_win == 0:  # (non-finite samples at the ends do not count)
        raise LabInputError(
            f"{run.path}: too short for the window: {span_s:.1f} s of decoded data "
            f"({count} samples at {rate:g} Hz); a {settings.window_s:g} s window needs "
            f"{settings.window_s:g} s ({per_window} samples). Record longer, or shorten "
            f"--window (at least --segment {settings.segment_s:g} s; Hs wants many waves)")
    missing = int((~have).sum())
    result = WavesResult(path=run.path, rate_hz=rate, up=up, settings=settings,
                         record_s=acc_up.size / rate, samples=count, missing=missing,
                         holes=holes)
    truth_up = _truth_acc_up(run, result, first, acc_up.size, up)
    heave = integrate_heave(acc_up, rate, settings.band_hz)
    heave_true = (integrate_heave(truth_up, rate, settings.band_hz)
                  if truth_up is not None else None)
    settle = round(SETTLE_PERIODS / settings.band_hz[0] * rate)
    for k in range(n_win):
        sl = slice(k * per_window, (k + 1) * per_window)
        cross = slice(max(settle - sl.start, 0),
                      per_window - max(sl.stop - (acc_up.size - settle), 0))
        a = acc_up[sl]
        w = Window(start_s=(first + sl.start) / rate, end_s=(first + sl.stop) / rate,
                   samples=per_window, missing=int((~have[sl]).sum()),
                   mean_acc_up=float(np.mean(a)),
                   measured=wave_stats(a, heave[sl], rate, settings, cross))
        if truth_up is not None and heave_true is not None:
            w.truth = wave_stats(truth_up[sl], heave_true[sl], rate, settings, cross)
        result.windows.append(w)
        if progress is not None:
            progress(k + 1, n_win)
    _notes(result)
    return result


def _truth_acc_up(run: Run, result: WavesResult, first: int, n: int, up: F64) -> F64 | None:
    """The simulated true vertical acceleration on the analysed grid (sim:// only)."""
    from decoder.simulate import heave_amplitudes

    try:
        scenario = run.sim_scenario()
    except (KeyError, ValueError):  # a scenario this version does not know
        return None
    if scenario is None:
        return None
    result.scenario = scenario.name
    _f, amp = heave_amplitudes(scenario, up)
    result.hs_nominal_m = 4.0 * math.sqrt(float(np.sum(amp**2)) / 2.0)
    t = (first + np.arange(n)) / run.rate_hz
    return np.asarray(scenario.acc(t) @ up, dtype=float)


def _notes(r: WavesResult) -> None:
    g = 9.80665
    for w in r.windows:
        if abs(w.mean_acc_up) > 0.1 * g:
            r.notes.append(f"window {w.start_s:.0f}-{w.end_s:.0f} s: the vertical acceleration "
                           f"has a mean of {w.mean_acc_up:+.3g} m/s^2: gravity does not look "
                           "removed (an AC-coupled chain without a tare? decoder.tare_seconds)")
        if not w.valid:
            r.notes.append(f"window {w.start_s:.0f}-{w.end_s:.0f} s: {w.missing} of "
                           f"{w.samples} samples missing (filled by interpolation): invalid")
        if w.measured.crossing.waves < 50:
            r.notes.append(f"window {w.start_s:.0f}-{w.end_s:.0f} s: only "
                           f"{w.measured.crossing.waves} waves: H1/3 is uncertain")


# --- output ----------------------------------------------------------------------------

def _num(x: float) -> float | None:
    return None if not math.isfinite(x) else float(x)


def to_json(r: WavesResult) -> dict[str, Any]:
    """The JSON summary (schema `sixaxis.waves/1`, docs/waves.md)."""
    def stats(s: WaveStats) -> dict[str, Any]:
        out: dict[str, Any] = {k: (_num(v) if isinstance(v, float) else v)
                               for k, v in s.summary().items()}
        out["spectrum"] = {"f_hz": s.spectrum.f_hz.tolist(),
                           "heave_m2_per_hz": s.spectrum.heave_m2_per_hz.tolist()}
        return out

    windows = []
    for w in r.windows:
        item: dict[str, Any] = {"start_s": w.start_s, "end_s": w.end_s, "samples": w.samples,
                                "missing": w.missing, "valid": w.valid,
                                "mean_acc_up_m_s2": w.mean_acc_up, **stats(w.measured)}
        if w.truth is not None:
            item["truth"] = stats(w.truth)
            item["hs_error_pct"] = _num(100.0 * (w.measured.hs / w.truth.hs - 1.0))
            if r.hs_nominal_m:
                item["hs_error_vs_nominal_pct"] = _num(
                    100.0 * (w.measured.hs / r.hs_nominal_m - 1.0))
        windows.append(item)
    f1, f2 = r.settings.band_hz
    return {
        "schema": SCHEMA,
        "recording": str(r.path),
        "rate_hz": r.rate_hz,
        "up": r.up.tolist(),
        "settings": {"window_s": r.settings.window_s, "band_hz": [f1, f2],
                     "segment_s": r.settings.segment_s,
                     "integration": "frequency domain, -A(f)/(2 pi f)^2, band-passed",
                     "spectrum": "Welch of the vertical acceleration / (2 pi f)^4, Hann, "
                                 "50 % overlap"},
        "record_s": r.record_s,
        "samples": r.samples,
        "missing": r.missing,
        "holes": r.holes,
        "scenario": r.scenario or None,
        "hs_nominal_m": r.hs_nominal_m,
        "windows": windows,
        "notes": r.notes,
    }


def summary(r: WavesResult) -> str:
    """The human-readable report."""
    s = r.settings
    f1, f2 = s.band_hz
    lines = [
        f"waves: {r.path}: {r.record_s:.1f} s of decoded data at {r.rate_hz:g} Hz "
        f"({r.samples} samples, {r.missing} missing in {r.holes} holes)",
        f"up = {np.array2string(r.up, precision=3, suppress_small=True)} (against gravity); "
        f"wave band {f1:g}-{f2:g} Hz; windows of {s.window_s:g} s; Welch segments "
        f"{s.segment_s:g} s (resolution {1.0 / s.segment_s:.3g} Hz)",
        "",
        f"{'window':>14}  {'Hs (m0)':>8}  {'H1/3':>7}  {'Hmax':>7}  {'waves':>5}  "
        f"{'Tp':>6}  {'Tm02':>6}  {'Tz':>6}  {'mean a_up':>10}",
    ]
    for w in r.windows:
        m = w.measured
        c = m.crossing
        flag = "" if w.valid else "  (invalid: samples missing)"
        lines.append(
            f"{w.start_s:6.0f}-{w.end_s:<6.0f}s  {m.hs:7.3f}m  {c.h13:6.3f}m  {c.hmax:6.3f}m  "
            f"{c.waves:5d}  {m.tp:5.2f}s  {m.tm02:5.2f}s  {c.tz:5.2f}s  "
            f"{w.mean_acc_up:+8.4f}{flag}")
    if r.windows:
        sig = np.nanmean([w.measured.sampling_rel for w in r.windows])
        lines.append(f"sampling uncertainty of Hs over {s.window_s:g} s of a random "
                     f"(Gaussian) sea with this spectrum: {100 * sig:.1f} % (1 sigma)")
    if any(w.truth is not None for w in r.windows):
        lines.append("")
        nominal = f"{r.hs_nominal_m:.3f} m" if r.hs_nominal_m else "?"
        lines.append(f"simulated truth (scenario {r.scenario}: nominal Hs {nominal}); the same "
                     "processing of the true acceleration:")
        for w in r.windows:
            if w.truth is None:
                continue
            t, m = w.truth, w.measured
            vs_nom = (f", {100 * (m.hs / r.hs_nominal_m - 1):+.2f} % vs nominal"
                      if r.hs_nominal_m else "")
            lines.append(
                f"{w.start_s:6.0f}-{w.end_s:<6.0f}s  Hs {t.hs:.3f} m, H1/3 {t.crossing.h13:.3f} "
                f"m, {t.crossing.waves} waves; measured Hs {100 * (m.hs / t.hs - 1):+.2f} %, "
                f"H1/3 {100 * (m.crossing.h13 / t.crossing.h13 - 1):+.2f} %{vs_nom}")
        lines.append("(the paper, section 5.2: up to 8.2 % against a TRIAXYS buoy)")
    lines += [f"note: {n}" for n in r.notes]
    return "\n".join(lines)


def plot(r: WavesResult, outdir: Path, stem: str = "waves") -> list[Path]:
    """waves-spectrum.png (heave spectra of the windows) and waves-heave.png (the first
    window's heave, with a close-up); raises lab.plots.PlotsUnavailable without matplotlib."""
    from lab.plots import pyplot

    plt = pyplot()
    outdir.mkdir(parents=True, exist_ok=True)
    paths = []
    f1, f2 = r.settings.band_hz
    fig, ax = plt.subplots(figsize=(6.4, 3.6), dpi=100)
    for i, w in enumerate(r.windows):
        s = w.measured.spectrum
        label = (f"measured {w.start_s:.0f}-{w.end_s:.0f} s: Hs {w.measured.hs:.2f} m"
                 if len(r.windows) <= 4 or i == 0 else None)
        ax.plot(s.f_hz, s.heave_m2_per_hz, lw=1.2, color="C0", alpha=1.0 if i == 0 else 0.5,
                label=label)
        if w.truth is not None and i == 0:
            ax.plot(w.truth.spectrum.f_hz, w.truth.spectrum.heave_m2_per_hz, "--", lw=1.0,
                    color="C1", label=f"simulated truth: Hs {w.truth.hs:.2f} m")
    ax.set_xlim(0.0, f2)
    ax.axvspan(0.0, f1, color="0.9", lw=0)
    ax.set_xlabel("frequency (Hz)")
    ax.set_ylabel("heave spectrum (m$^2$/Hz)")
    ax.set_title(f"{r.path.name}: heave spectrum (Welch, {r.settings.segment_s:g} s segments)",
                 fontsize=9)
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    paths.append(outdir / f"{stem}-spectrum.png")
    fig.savefig(paths[-1])
    plt.close(fig)

    w = r.windows[0]
    t = r.time_of(w)
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(6.4, 4.4), dpi=100)
    zoom = t < t[0] + min(120.0, r.settings.window_s)
    for ax, sel in ((a1, slice(None)), (a2, zoom)):
        ax.plot(t[sel], w.measured.heave[sel], lw=0.8, color="C0", label="measured")
        if w.truth is not None:
            ax.plot(t[sel], w.truth.heave[sel], "--", lw=0.8, color="C1", label="truth")
        ax.set_ylabel("heave (m)")
        ax.grid(alpha=0.3)
    a1.set_title(f"heave, {w.start_s:.0f}-{w.end_s:.0f} s: H1/3 {w.measured.crossing.h13:.2f} m, "
                 f"Hmax {w.measured.crossing.hmax:.2f} m, {w.measured.crossing.waves} waves",
                 fontsize=9)
    a2.set_xlabel("time (s)")
    a1.legend(fontsize=8, loc="upper right")
    fig.tight_layout()
    paths.append(outdir / f"{stem}-heave.png")
    fig.savefig(paths[-1])
    plt.close(fig)
    return paths
