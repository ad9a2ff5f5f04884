"""bench/bench_soak.py: its growth figures (a trend shows, chunk-buffer scatter does not)
and a short 200 kHz replay soak through the whole daemon."""

from __future__ import annotations

import datetime
import json
import random
import subprocess
import sys
from pathlib import Path
from types import ModuleType

import benchmods
import pytest


@pytest.fixture(scope="module")
def soak() -> ModuleType:
    return benchmods.load("bench_soak")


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


def test_a_short_200_khz_replay_soak_loses_nothing_and_reports_its_figures(
        tmp_path: Path) -> None:
    """The whole bench at 200 kHz (1.9 MB messages), flat out and lossless, for 2 s of
    wall time: every sample published is recorded, and the report gives the rate, the
    samples in and out, the loss, memory and fds per process and the recorder's heap
    switch (its INFO line, logged at the first message above 256 KB)."""
    bench = Path(__file__).resolve().parents[1] / "bench" / "bench_soak.py"
    out_json = tmp_path / "soak.json"
    proc = subprocess.run(
        [sys.executable, str(bench), "--rate", "200000", "--loop-s", "0.2", "--hours", "1",
         "--speed", "0", "--max-wall", "2", "--every", "0.25", "--warmup", "0",
         "--window", "0.5", "--rotate-mb", "64", "--keep-gb", "2", "--json", str(out_json)],
        capture_output=True, text=True, timeout=240, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr[-2000:]
    report = json.loads(out_json.read_text())["report"]
    assert report["rate_hz"] == 200000
    fs = report["samples_in"]
    assert fs >= 200000, fs  # at least 1 s of 200 kHz data went through
    assert report["samples_out"]["raw/forces"] == fs
    assert report["samples_out"]["decoded"] == fs
    assert report["lost"] == {"raw/forces": 0, "decoded": 0}
    assert report["holes"]["raw/forces"] == report["holes"]["decoded"] == 0
    assert report["recorder"]["dropped"] == 0
    assert report["errors"] == 0, report["problems"]
    assert report["heap_switch"] is not None and "raw/forces messages of" in report["heap_switch"]
    assert 0 <= report["heap_switch_s"] < 60  # at the first raw/forces message
    for name in ("record", "decode", "acquire"):
        m = report["memory"][name]
        assert m is not None, name
        for key in ("rss_start", "rss_end", "lsq_growth", "ts_growth", "ts_floor_growth",
                    "fds_start", "fds_end"):
            assert key in m, (name, key)
    text = proc.stdout
    assert "of 200 kHz data" in text
    assert f"samples in (the acquisition's final status): {fs} force samples" in text
    assert f"raw/forces {fs} (holes 0), decoded {fs} (holes 0)" in text
    assert "lost (samples in - samples out): raw/forces 0, decoded 0" in text
    assert "recorder heap switch: yes" in text
    assert "| record |" in text and "samples/s" in text


def test_the_log_gives_the_heap_switch_and_when_it_came(soak: ModuleType,
                                                         tmp_path: Path) -> None:
    log = tmp_path / "daemon.log"
    log.write_text(
        "2026-12-22 01:00:00,000 INFO sixaxis.run: started record (pid 1)\n"
        "2026-12-22 01:00:02,500 INFO recording.writer: recorder: raw/forces messages of "
        "2160546 bytes: blocks up to 32 MB now come from the heap (recording.heap)\n"
        "2026-12-22 01:00:03,000 ERROR sixaxis.run: decode missed its watchdog (10 s): "
        "killing it\n"
        "  a traceback line without a time\n")
    t0 = datetime.datetime(2026, 12, 22, 1, 0, 1).timestamp()  # local time, as logged
    got = soak.read_log(log, t0)
    assert "raw/forces messages of 2160546 bytes" in got["heap_switch"]
    assert got["heap_switch_s"] == pytest.approx(1.5)
    assert (got["warnings"], got["errors"]) == (0, 1)
    assert "missed its watchdog" in got["problems"][0]
    assert soak.read_log(tmp_path / "none.log", t0)["heap_switch"] is None


def test_samples_of_an_exited_process_are_left_out(soak: ModuleType) -> None:
    rows = series(0.0, 0.0)
    dead = [(t + 2000, 0.0, 0.0, 0) for t, _, _, _ in rows[:5]]  # a zombie reads as 0 MB
    m = soak.memory_figures(rows + dead, warmup=60, window=60)
    assert m is not None and m["rss_end"] == 240.0 and m["lsq_growth"] == pytest.approx(0.0)
