"""bench/bench_soak.py's growth figures: a trend shows, chunk-buffer scatter does not."""

from __future__ import annotations

import importlib.util
import random
import sys
from pathlib import Path
from types import ModuleType

import pytest


@pytest.fixture(scope="module")
def soak() -> ModuleType:
    path = Path(__file__).resolve().parents[1] / "bench" / "bench_soak.py"
    spec = importlib.util.spec_from_file_location("bench_soak", path)
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    sys.modules["bench_soak"] = mod
    spec.loader.exec_module(mod)
    return mod


Row = tuple[float, float, float, int]


def series(growth: float, scatter_mb: float, seed: int = 1) -> list[Row]:
    """Sampled every 5 s from 60 s: 240 MB growing by `growth` per 1320 s, plus
    0-3 chunk buffers of 8 MB alive at random sample instants (scatter_mb > 0)."""
    rng = random.Random(seed)
    rows = []
    for i in range(277):
        t = 60.0 + 5 * i
        base = 240.0 * (1 + growth * (t - 60) / 1320)
        extra = scatter_mb * rng.choice([0, 0, 1, 2, 3]) / 3
        rows.append((t, base + extra, 0.3 * t, 22))
    return rows


def test_scatter_without_a_trend_gives_no_growth(soak: ModuleType) -> None:
    rows = series(0.0, 24.0)
    rows[-3:] = [(t, 240.0 + 24.0, c, f) for t, _, c, f in rows[-3:]]  # buffers at the end
    m = soak.memory_figures(rows, warmup=60, window=60)
    assert m is not None
    assert abs(m["ts_floor_growth"]) < 0.001  # the floors: what stays resident
    assert abs(m["ts_growth"]) < 0.005
    assert m["rss_end"] / m["rss_start"] > 1.05  # where start / end alone would see +10 %
    assert (m["fds_start"], m["fds_end"]) == (22, 22)
    assert m["cpu_median"] == pytest.approx(30.0)


def test_a_real_trend_shows_in_every_estimator(soak: ModuleType) -> None:
    m = soak.memory_figures(series(0.02, 24.0), warmup=60, window=60)
    assert m is not None
    def expected(m: dict[str, float]) -> float:  # 4.8 MB per 1320 s, against the median RSS
        return 0.02 * 240.0 / 1320 * (m["end_s"] - m["start_s"]) / m["median"]

    for key in ("ts_growth", "ts_floor_growth"):
        assert m[key] == pytest.approx(expected(m), abs=0.002), key
    assert m["lsq_growth"] > 0.005  # the least-squares line too, within the scatter's noise
    flat = soak.memory_figures(series(0.02, 0.0), warmup=60, window=60)
    assert flat is not None and flat["lsq_growth"] == pytest.approx(expected(flat), rel=1e-6)


def test_too_short_a_series_is_reported_not_fitted(soak: ModuleType) -> None:
    assert soak.memory_figures(series(0.0, 0.0)[:2], warmup=60, window=60) is None
    assert soak.theil_sen([1.0, 2.0, 3.0], [5.0, 7.0, 9.0]) == pytest.approx(2.0)
