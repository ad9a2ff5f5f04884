"""The whole daemon (`sixaxis run`): real processes, real sockets, a real MCAP file.

This is the README's main job on free ports and a temporary folder: acquire
(simulated DAQ and IMU) -> decode -> record, then the run reads its recording back.
"""

from __future__ import annotations

import re
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from ports import free_ports
from recordings import RecordingFactory

from recording import reader


def _config(tmp: Path, noise: float) -> Path:
    p1, p2, p3 = free_ports(3)
    path = tmp / "daemon.toml"
    path.write_text(
        "[acquire]\n"
        f'daq = "sim://paper-table1?rate=1000&ac=false&noise={noise}&block_ms=50"\n'
        'imu = "sim://paper-table1?rate=200"\n'
        f'endpoint = "tcp://127.0.0.1:{p1}"\n'
        "[decoder]\n"
        f'endpoint = "tcp://127.0.0.1:{p2}"\n'
        # The decode of a block waits for the IMU samples of its time span; on a loaded
        # machine 100 ms can pass, and a late IMU sample is dropped, so a replay would not
        # decode exactly the same samples. Wait long enough that it never happens here.
        "imu_wait_ms = 3000.0\nimu_gap_ms = 6000.0\n"
        "[recorder]\n"
        f'directory = "{tmp / "rec"}"\n'
        f'status_endpoint = "tcp://127.0.0.1:{p3}"\n'
        f'[service]\nstate_dir = "{tmp / "state"}"\n'
    )
    return path


def _sixaxis(*args: str) -> list[str]:
    return [sys.executable, "-m", "sixaxis.cli", *args]


SHADOWS = {  # files that would break the daemon if its processes imported them
    "coverage.py": "raise SystemExit('the working folder shadowed coverage')\n",
    "config/__init__.py": "raise SystemExit('the working folder shadowed config')\n",
    "decoder/__init__.py": "raise SystemExit('the working folder shadowed decoder')\n",
    "wire/__init__.py": "raise SystemExit('the working folder shadowed wire')\n",
}


@dataclass
class Finished:
    proc: subprocess.CompletedProcess[str]
    folder: Path


@pytest.fixture(scope="module")
def noise_free_run(tmp_path_factory: pytest.TempPathFactory) -> Finished:
    """`sixaxis run --duration 4` on the noise-free simulator, started as a person does
    (the installed `sixaxis` command) from a folder holding modules named like the
    daemon's own: one run for the two tests below."""
    tmp = tmp_path_factory.mktemp("noise-free")
    work = tmp / "work"
    for name, text in SHADOWS.items():
        (work / name).parent.mkdir(parents=True, exist_ok=True)
        (work / name).write_text(text)
    cfg = _config(tmp, noise=0.0)
    entry = Path(sys.executable).parent / "sixaxis"
    proc = subprocess.run([str(entry), "run", "--config", str(cfg), "--duration", "4"],
                          cwd=work, capture_output=True, text=True, timeout=180)
    return Finished(proc, tmp)


def test_run_from_a_folder_with_shadowing_modules(noise_free_run: Finished) -> None:
    """`sixaxis run` behaves the same whatever folder it is started from. The folder a
    person starts the daemon from may hold anything: a `coverage.py` (numba imports
    `coverage` when it is importable), or folders named like the daemon's own packages
    (`config/`, `decoder/`). None of them may be imported by the daemon's processes: the
    supervisor starts its children with `python -P`."""
    proc = noise_free_run.proc
    out = proc.stdout + proc.stderr
    assert "shadowed" not in out, out[-3000:]
    assert proc.returncode == 0, out[-3000:]
    assert "self-check: OK" in proc.stdout, out[-3000:]


def test_run_for_a_duration_records_and_decodes_everything(noise_free_run: Finished) -> None:
    proc, tmp_path = noise_free_run.proc, noise_free_run.folder
    assert proc.returncode == 0, proc.stderr[-3000:]
    out = proc.stdout
    assert "self-check: OK" in out, out
    m = re.search(r"(\d+) force samples recorded \(0 missing\), (\d+) decoded \(0 missing\)", out)
    assert m, out
    assert int(m.group(1)) >= 2000 and int(m.group(1)) == int(m.group(2))
    err = re.search(r"da = ([0-9.e+-]+) %, de = ([0-9.e+-]+) %", out)
    assert err, out
    assert float(err.group(1)) < 1e-3 and float(err.group(2)) < 1e-3
    assert re.search(r"^\s*[\d.]+ s  ", out, re.M), "live lines missing"

    files = sorted((tmp_path / "rec").glob("*.mcap"))
    assert len(files) == 1
    facts = reader.info(files[0])
    assert "[acquire]" in facts.config_text and "sim://paper-table1" in facts.config_text
    assert "sensitivity_n_per_v" in facts.calibration_text
    data = reader.load(files[0])
    for topic in ("raw/forces", "raw/imu", "decoded", "status", "view"):
        assert topic in data, topic
        seq = data[topic].seq
        if topic != "status":  # status comes from three publishers, each numbering its own
            np.testing.assert_array_equal(seq, np.arange(seq.size))


def test_sigterm_stops_cleanly_with_nothing_lost(tmp_path: Path) -> None:
    cfg = _config(tmp_path, noise=0.0002)
    proc = subprocess.Popen(_sixaxis("run", "--config", str(cfg)), stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    assert proc.stdout is not None
    deadline = time.monotonic() + 60
    lines = 0
    while lines < 3 and time.monotonic() < deadline:  # three live lines: data is flowing
        line = proc.stdout.readline()
        if not line:
            break
        if re.match(r"\s*[\d.]+ s  ", line):  # a live line
            lines += 1
    assert lines == 3
    proc.send_signal(signal.SIGTERM)
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 0, err[-3000:]
    assert "self-check: OK" in out, out
    m = re.search(r"(\d+) force samples recorded \(0 missing\), (\d+) decoded \(0 missing\)", out)
    assert m and int(m.group(1)) == int(m.group(2)), out
    # the noisy run reports the body-frame errors and the attitude error against the truth
    assert "body frame: specific force" in out and "attitude error: tilt RMS" in out, out


def test_replay_in_place_of_the_hardware_gives_the_same_decoded_motion(
        tmp_path: Path, daemon_recordings: RecordingFactory) -> None:
    # the session's default run (noise 0.2 mV, the IMU, the same decoder settings)
    original = daemon_recordings.get()

    second = tmp_path / "second"
    second.mkdir()
    cfg2 = _config(second, noise=0.0)
    text = cfg2.read_text()
    text = text.replace(text.split("\n")[1], f'daq = "replay://{original}?speed=4"')
    text = text.replace('imu = "sim://paper-table1?rate=200"', f'imu = "replay://{original}?speed=4"')
    cfg2.write_text(text)
    proc = subprocess.run(_sixaxis("run", "--config", str(cfg2), "--duration", "60"),
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "acquire finished" in proc.stdout  # the replay's end ends the run
    (replayed,) = sorted((second / "rec").glob("*.mcap"))

    a, b = reader.load(original), reader.load(replayed)
    np.testing.assert_array_equal(b["raw/forces"].sample_index, a["raw/forces"].sample_index)
    np.testing.assert_array_equal(b["raw/forces"]["volts"], a["raw/forces"]["volts"])
    assert b["raw/imu"]["acc"].shape == a["raw/imu"]["acc"].shape
    np.testing.assert_array_equal(b["raw/imu"]["acc"], a["raw/imu"]["acc"])
    # the decoder cannot tell: the same forces give the same motion
    np.testing.assert_array_equal(b["decoded"].sample_index, a["decoded"].sample_index)
    np.testing.assert_allclose(b["decoded"]["acc"], a["decoded"]["acc"], rtol=1e-12, atol=1e-9)
    np.testing.assert_allclose(b["decoded"]["quat"], a["decoded"]["quat"], rtol=1e-12,
                               atol=1e-12)
