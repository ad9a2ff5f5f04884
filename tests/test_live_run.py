"""The live line of `sixaxis run`, and `sixaxis tap --stats` beside it, on a live daemon.

One daemon (real processes, free ports, the paper's motion) runs for 12 s; once its
live lines flow, `sixaxis tap --stats` watches the same bus in an 80-column terminal
(COLUMNS=80) for 5 s.
"""

from __future__ import annotations

import os
import re
import shutil
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from ports import free_ports

from decoder.simulate import SCENARIOS, simulate

CMD = [sys.executable, "-m", "sixaxis.cli"]
LINE = re.compile(
    r"^\s*(?P<t>[\d.]+) s  a rms\s*(?P<a_rms>[\d.]+) pk\s*(?P<a_pk>[\d.]+) m/s2"
    r"  e rms\s*(?P<e_rms>[\d.]+) pk\s*(?P<e_pk>[\d.]+) rad/s2"
    r"  rpy\s*(?P<roll>[+-][\d.]+)\s*(?P<pitch>[+-][\d.]+)\s*(?P<yaw>[+-][\d.]+) deg"
    r" sd (?P<sd_tilt>[\d.]+)/(?P<sd_yaw>[\d.]+)"
    r"  ch ok (?P<ok>\d+)/12"
    r"  imu\s*(?P<imu_hz>\d+) Hz offset (?P<offset>[+-][\d.]+) ms"
    r"  lag ms acq (?P<acq>\d+) dec (?P<dec>\d+) rec (?P<rec>\d+)"
    r"  rec (?P<file>\S+) (?P<free>[\d.]+) GB free"
    r"  raw\s*(?P<raw>\d+) dec\s*(?P<decoded>\d+) imu\s*(?P<imu>\d+)  gaps (?P<gaps>\d+)$")


@dataclass
class Outputs:
    run: str
    run_err: str
    run_code: int
    tap: str
    tap_err: str
    tap_code: int
    folder: Path


@pytest.fixture(scope="module")
def live(tmp_path_factory: pytest.TempPathFactory) -> Outputs:
    tmp = tmp_path_factory.mktemp("live")
    p1, p2, p3 = free_ports(3)
    cfg = tmp / "daemon.toml"
    cfg.write_text(
        "[acquire]\n"
        'daq = "sim://paper-table1?rate=1000&ac=false&noise=0.0002&block_ms=50"\n'
        'imu = "sim://paper-table1?rate=200"\n'
        f'endpoint = "tcp://127.0.0.1:{p1}"\n'
        f'[decoder]\nendpoint = "tcp://127.0.0.1:{p2}"\n'
        f'[recorder]\ndirectory = "{tmp / "rec"}"\nstatus_endpoint = "tcp://127.0.0.1:{p3}"\n'
        f'[service]\nstate_dir = "{tmp / "state"}"\n')
    env = {k: v for k, v in os.environ.items() if k != "COLUMNS"}  # a pipe: every field
    # stopped (SIGTERM) once the tap beside it is done: > 6 live lines by then
    run = subprocess.Popen([*CMD, "run", "--config", str(cfg)],
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    try:
        assert run.stdout is not None
        head: list[str] = []
        deadline = time.monotonic() + 120
        while sum(" a rms " in x for x in head) < 2 and time.monotonic() < deadline:
            line = run.stdout.readline()
            if not line:
                break
            head.append(line)
        tap = subprocess.run([*CMD, "tap", "--stats", "--config", str(cfg), "--duration", "5"],
                             capture_output=True, text=True, timeout=120,
                             env=dict(env, COLUMNS="80"))
        run.send_signal(signal.SIGTERM)
        rest, err = run.communicate(timeout=120)
    finally:
        if run.poll() is None:
            run.kill()
            run.communicate()
    return Outputs("".join(head) + rest, err, run.returncode, tap.stdout, tap.stderr,
                   tap.returncode, tmp)


def _lines(text: str) -> list[dict[str, str]]:
    out = []
    for line in text.splitlines():
        m = LINE.match(line)
        if m:
            out.append(m.groupdict())
    return out


def _truth_a_rms() -> tuple[float, float]:
    """RMS of |a| over one second of the true paper motion, and the peak of |e|."""
    truth = simulate(SCENARIOS["paper-table1"], 1000.0, 3.0)
    a = np.linalg.norm(truth.acc[1000:2000], axis=1)
    e = np.linalg.norm(truth.eps[1000:2000], axis=1)
    return float(np.sqrt(np.mean(a * a))), float(e.max())


def test_run_prints_per_second_statistics_that_are_stable(live: Outputs) -> None:
    assert live.run_code == 0, live.run_err[-3000:]
    assert "self-check: OK" in live.run
    lines = _lines(live.run)
    raw = [x for x in live.run.splitlines() if " a rms " in x]
    assert len(lines) >= 6 and len(lines) >= len(raw) - 2, live.run  # the first may lack rec
    a_truth, e_peak_truth = _truth_a_rms()
    steady = lines[1:]
    a_rms = np.array([float(x["a_rms"]) for x in steady])
    # over whole seconds of samples the RMS is the same from line to line (5 Hz: 5 cycles)
    assert np.ptp(a_rms) <= 0.03 * np.median(a_rms), a_rms
    assert np.median(a_rms) == pytest.approx(a_truth, rel=0.03)
    for x in steady:
        assert float(x["a_pk"]) >= float(x["a_rms"])
        assert float(x["e_pk"]) == pytest.approx(e_peak_truth, rel=0.03)
        assert float(x["e_rms"]) == pytest.approx(e_peak_truth / np.sqrt(2), rel=0.05)
        assert x["ok"] == "12" and x["gaps"] == "0"
        assert all(abs(float(x[k])) <= 180 for k in ("roll", "pitch", "yaw"))
        assert 0 < float(x["sd_tilt"]) < 5 and 0 < float(x["sd_yaw"]) < 5
        for stage in ("acq", "dec", "rec"):
            assert 0 <= int(x[stage]) < 5000, x
    # the IMU at its 200 Hz once running, in IMU mode (no "NO-IMU")
    hz = np.array([int(x["imu_hz"]) for x in steady[1:]])
    assert np.all((hz > 120) & (hz < 280)), hz
    files = sorted((live.folder / "rec").glob("*.mcap"))
    assert len(files) == 1 and {x["file"] for x in steady} == {files[0].name}
    free_gb = shutil.disk_usage(live.folder).free / 2**30
    assert float(steady[-1]["free"]) == pytest.approx(free_gb, rel=0.1, abs=1.0)
    counts = [int(x["raw"]) for x in steady]
    assert counts == sorted(counts) and counts[-1] > counts[0]


def test_tap_stats_shows_the_same_line_in_80_columns(live: Outputs) -> None:
    assert live.tap_code == 0, live.tap_err[-3000:]
    lines = [x for x in live.tap.splitlines() if " s  a rms " in x]
    assert len(lines) >= 3, live.tap
    assert all(len(x) <= 80 for x in live.tap.splitlines()), live.tap
    run_a = np.median([float(x["a_rms"]) for x in _lines(live.run)])
    for line in lines[1:]:
        m = re.match(r"^\s*[\d.]+ s  a rms\s*([\d.]+) pk\s*[\d.]+ m/s2  e rms\s*([\d.]+) "
                     r"pk\s*[\d.]+ rad/s2  ch ok 12/12$", line)
        assert m, line
        assert float(m.group(1)) == pytest.approx(run_a, rel=0.03)


def test_tap_stats_rejects_a_bad_period() -> None:
    proc = subprocess.run([*CMD, "tap", "--stats", "0", "--duration", "0.1"],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2
    assert proc.stderr.strip() == ("sixaxis tap: --stats: expected a period in seconds > 0, "
                                   "got 0.0")
