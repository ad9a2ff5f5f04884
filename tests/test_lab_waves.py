"""`sixaxis waves` (lab/waves.py) on a simulated random sea recorded by the daemon, the
JONSWAP scenario, and the sim sources' `speed=` pacing that makes the test possible."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from ports import free_ports
from recordings import RecordingFactory

from config.urls import SourceURLError
from daq.sim import SimForceSource
from decoder import quaternion as quat_ops
from decoder.simulate import SCENARIOS, jonswap, simulate
from imu.sim import SimImuSource
from lab.waves import SETTLE_PERIODS, fill_holes, integrate_heave, zero_upcrossing
from sixaxis.cli import main

# 1300 s of a random sea (Hs 2 m, Tp 8 s) in ~13 s: the sources pace at 100x the wall clock
# and end after 1300 s of stream (the run then stops by itself, loaded machine or not).
SEA_S = 1300
DAQ = (f"sim://jonswap?rate=100&ac=false&noise=0.0002&speed=100&block_ms=2000"
       f"&duration={SEA_S}")
IMU = f"sim://jonswap?rate=50&speed=100&block=100&model=wt901&duration={SEA_S}"
DECODER = 'imu_model = "wt901"\nimu_rate_hz = 50.0'


def sixaxis(*args: str, cwd: Path | None = None) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "sixaxis.cli", *args], capture_output=True,
                          text=True, timeout=300, cwd=cwd)


def waves_in_process(capsys: pytest.CaptureFixture[str], *args: str
                     ) -> subprocess.CompletedProcess[str]:
    """`sixaxis waves ARGS` through the same entry point, in this process: the argument
    and input checks without a new interpreter's start-up each (the real command line
    runs in test_waves_hs_within_5_percent_of_a_simulated_sea)."""
    capsys.readouterr()
    try:
        code = main(["waves", *args])
    except SystemExit as exc:  # argparse's usage errors
        code = int(exc.code or 0)
    out, err = capsys.readouterr()
    return subprocess.CompletedProcess(["sixaxis", "waves", *args], code, out, err)


def true_heave(t: np.ndarray, up: np.ndarray) -> np.ndarray:
    """The jonswap scenario's heave along `up`, from its terms' formulas (a = A sin(w t +
    psi) is the displacement -A / w^2 sin(w t + psi)), independent of lab.waves."""
    sc = SCENARIOS["jonswap"]
    terms = [(sc.frequency_hz, sc.acc_amplitude, sc.acc_phase)] + [
        (c.frequency_hz, c.acc_amplitude, c.acc_phase) for c in sc.components]
    z = np.zeros_like(t)
    for f, amp, ph in terms:
        w = 2 * math.pi * f
        for i in range(3):
            z -= up[i] * amp[i] / w**2 * np.sin(w * t + ph[i])
    return z


@pytest.fixture(scope="module")
def sea(daemon_recordings: RecordingFactory) -> Path:
    return daemon_recordings.get(daq=DAQ, imu=IMU, duration_s=120.0, decoder=DECODER)


def test_waves_hs_within_5_percent_of_a_simulated_sea(sea: Path, tmp_path: Path) -> None:
    out = tmp_path / "w"
    p = sixaxis("waves", str(sea), "-o", str(out))
    assert p.returncode == 0, p.stderr
    doc = json.loads((out / "waves.json").read_text())
    assert doc["schema"] == "sixaxis.waves/1" and doc["rate_hz"] == 100.0
    assert doc["missing"] == 0 and doc["record_s"] == pytest.approx(SEA_S, abs=1.0)
    (w,) = doc["windows"]  # one whole 20-minute window
    assert (w["start_s"], w["end_s"], w["valid"]) == (0.0, 1200.0, True)
    # up is against gravity (x0 points down in the paper's ground frame)
    assert doc["up"] == pytest.approx([-1.0, 0.0, 0.0])
    # gravity is removed by the decoder: the vertical acceleration has no mean
    assert abs(w["mean_acc_up_m_s2"]) < 0.05

    t = np.arange(0, 1200.0, 0.01)
    hs_true = 4.0 * float(np.std(true_heave(t, np.array(doc["up"]))))
    assert hs_true == pytest.approx(2.0, rel=0.01)  # the scenario's stated Hs
    assert doc["hs_nominal_m"] == pytest.approx(2.0, rel=1e-9)
    # the bound (the paper: 8.2 % against a TRIAXYS buoy); measured here ~0.2 %
    assert w["hs_m0_m"] == pytest.approx(hs_true, rel=0.05)
    assert w["hs_m0_m"] == pytest.approx(w["truth"]["hs_m0_m"], rel=0.02)
    # H1/3 from zero up-crossings of the integrated heave: that of the true motion, and
    # below Hs as for any real sea (Rayleigh: ~0.95 Hs; a broad spectrum less)
    assert w["h13_m"] == pytest.approx(w["truth"]["h13_m"], rel=0.05)
    assert 0.85 * w["hs_m0_m"] < w["h13_m"] < w["hs_m0_m"]
    assert w["waves"] == pytest.approx(w["truth"]["waves"], abs=5) and w["waves"] > 150
    assert w["tp_s"] == pytest.approx(8.0, rel=0.05)  # the JONSWAP peak
    # the spectrum is in the band and integrates to m0
    f, s = np.array(w["spectrum"]["f_hz"]), np.array(w["spectrum"]["heave_m2_per_hz"])
    assert f[0] >= 0.04 and f[-1] <= 0.5
    assert 4 * math.sqrt(float(np.sum(s)) * (f[1] - f[0])) == pytest.approx(w["hs_m0_m"])

    text = p.stdout
    assert "Hs (m0)" in text and "H1/3" in text and "simulated truth" in text
    for name in ("waves-spectrum.png", "waves-heave.png"):
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # --json prints the same document
    pj = sixaxis("waves", str(sea), "-o", str(tmp_path / "j"), "--json", "--no-plots", "-q")
    assert pj.returncode == 0 and json.loads(pj.stdout)["windows"][0]["hs_m0_m"] == w["hs_m0_m"]
    assert not (tmp_path / "j" / "waves-spectrum.png").exists()


def test_heave_of_a_sine_and_its_zero_crossings() -> None:
    rate, amp = 20.0, 1.5
    t = np.arange(round(1200 * rate)) / rate
    settle = round(SETTLE_PERIODS / 0.04 * rate)  # the ends lack data on one side
    for f in (0.06, 0.1, 0.3):
        w = 2 * math.pi * f
        # acceleration of z = amp sin(w t + 2), plus an offset and a slow drift (a tilt
        # error's g (1 - cos)) that the band leaves out
        acc = (-amp * w**2 * np.sin(w * t + 2.0) + 0.05
               + 0.02 * np.sin(2 * math.pi * 0.005 * t))
        z = integrate_heave(acc, rate, (0.04, 0.5))
        err = np.abs(z - amp * np.sin(w * t + 2.0))
        assert err[2 * settle:-2 * settle].max() < 0.015 * amp, f
        assert err[settle:-settle].max() < 0.08 * amp, f
    # holes and non-finite samples are filled by interpolation and counted
    idx = np.array([3, 4, 5, 8, 9, 10])
    vals, have, holes, first = fill_holes(idx, np.array([0.0, 1, 2, 5, np.nan, 7]))
    assert vals.tolist() == [0, 1, 2, 3, 4, 5, 6, 7] and (holes, first) == (2, 3)
    assert have.tolist() == [True, True, True, False, False, True, False, True]
    zc = zero_upcrossing(amp * np.sin(2 * math.pi * 0.1 * t[:12000] + 0.3), rate)
    assert zc.waves == 59 and zc.h13 == pytest.approx(2 * amp, rel=1e-3)
    assert zc.tz == pytest.approx(10.0, rel=1e-4)


def test_waves_bad_input_is_one_line(daemon_recordings: RecordingFactory, sea: Path,
                                     tmp_path: Path,
                                     capsys: pytest.CaptureFixture[str]) -> None:
    short = daemon_recordings.get()  # the default 6 s run
    p = waves_in_process(capsys, str(short), "-o", str(tmp_path / "s"))
    assert p.returncode == 2 and p.stdout == ""
    (line,) = p.stderr.strip().splitlines()
    assert "too short for the window" in line and "needs 1200 s" in line and "--window" in line
    cut = tmp_path / "cut.mcap"
    data = sea.read_bytes()
    cut.write_bytes(data[: len(data) // 2])
    p = waves_in_process(capsys, str(cut))
    (line,) = p.stderr.strip().splitlines()
    assert p.returncode == 2 and "truncated recording" in line and "sixaxis recover" in line
    for args, what in ((["--band", "0.04", "60"], "Nyquist"),
                       (["--segment", "10"], "--segment 10"),
                       (["--window", "100"], "longer than the window")):
        p = waves_in_process(capsys, str(sea), "-o", str(tmp_path / "b"), *args)
        (line,) = p.stderr.strip().splitlines()
        assert p.returncode == 2 and what in line, line
    p = waves_in_process(capsys, str(tmp_path / "absent.mcap"))
    assert p.returncode == 2 and "no such file" in p.stderr


def test_waves_without_decoded_topic(tmp_path: Path,
                                     capsys: pytest.CaptureFixture[str]) -> None:
    """A recording of the acquisition alone (the decoder was not running)."""
    raw, status = free_ports(2)
    cfg = tmp_path / "daemon.toml"
    cfg.write_text(f'[acquire]\ndaq = "sim://rest?rate=100&block_ms=100"\nimu = ""\n'
                   f'endpoint = "tcp://127.0.0.1:{raw}"\n'
                   f'[recorder]\ndirectory = "{tmp_path / "rec"}"\n'
                   f'status_endpoint = "tcp://127.0.0.1:{status}"\n'
                   f'[service]\nstate_dir = "{tmp_path / "state"}"\n')
    env = dict(os.environ)
    rec = subprocess.Popen([sys.executable, "-m", "sixaxis.cli", "record", "--config", str(cfg),
                            "--endpoint", f"tcp://127.0.0.1:{raw}"], env=env,
                           stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        acq = sixaxis("acquire", "--config", str(cfg), "--wait-subscribers", "1",
                      "--duration", "1.5")
        assert acq.returncode == 0, acq.stderr
        deadline = time.monotonic() + 60
        while not list((tmp_path / "rec").glob("*.mcap")) and time.monotonic() < deadline:
            time.sleep(0.05)  # the recorder has opened its file
    finally:
        rec.send_signal(signal.SIGTERM)
        rec.wait(timeout=30)
    (path,) = sorted((tmp_path / "rec").glob("*.mcap"))
    p = waves_in_process(capsys, str(path))
    (line,) = p.stderr.strip().splitlines()
    assert p.returncode == 2 and "no decoded topic" in line and "decoder was not running" in line


def test_jonswap_scenario_has_its_hs_and_no_mean_rate() -> None:
    sc = jonswap(hs_m=3.0, tp_s=10.0, seed=4)
    m = simulate(sc, 10.0, 1800.0)
    # the double integral of its vertical acceleration, term by term, is its heave
    z = np.zeros(len(m.t))
    for c in (sc, *sc.components):
        w = 2 * math.pi * c.frequency_hz
        z -= c.acc_amplitude[0] / w**2 * np.sin(w * m.t + c.acc_phase[0])
    assert 4 * np.std(z) == pytest.approx(3.0, rel=0.03)
    # roll/pitch swing without a mean rate: the tilt stays bounded over 30 minutes
    body_x = quat_ops.rotate(m.quat, np.tile([1.0, 0.0, 0.0], (len(m.t), 1)))
    tilt = np.degrees(np.arccos(np.clip(body_x[:, 0], -1, 1)))
    assert 1.0 < tilt.max() < 15.0
    with pytest.raises(ValueError, match="hs_m > 0"):
        jonswap(hs_m=0.0)


def test_sim_sources_speed_option() -> None:
    daq = SimForceSource("sim://jonswap?rate=100&speed=40&block_ms=500")
    daq.start()
    t0 = time.monotonic()
    firsts = []
    while time.monotonic() - t0 < 30 and len(firsts) < 8:  # 4 s of stream at 40x: 0.1 s
        b = daq.read(1.0)
        if b is not None:
            firsts.append(b.header.first_sample)
            # sample times stay on the stream's axis: index / rate from the epoch
            assert b.header.mono_ns == daq.epoch[0] + round(b.header.first_sample * 1e7)
    wall = time.monotonic() - t0
    # paced (a block is due when its last sample is), 40 times faster than the wall clock
    assert firsts == list(range(0, 400, 50)) and 0.09 < wall < 3.0
    with pytest.raises(SourceURLError, match=r"speed=0.0: expected a number > 0"):
        SimForceSource("sim://rest?speed=0")
    with pytest.raises(SourceURLError, match=r"speed must be a number > 0"):
        SimImuSource("sim://rest?speed=-1")


def imu_samples_due(imu: SimImuSource) -> int:
    n = 0
    while (ev := imu.read(0.0)) is not None:
        n += len(getattr(ev, "acc", ()))
    return n


@pytest.mark.parametrize("follow", [True, False])
def test_sim_imu_follows_a_lagging_sim_daq(follow: bool) -> None:
    """A DAQ simulator that falls behind (a loaded machine, speed > 1) must not leave the
    simulated IMU further ahead than its slack (1 s): the decoder buffers only 10 s."""
    daq = SimForceSource("sim://jonswap?rate=100&speed=40&block_ms=500")
    imu = SimImuSource("sim://jonswap?rate=50&speed=40&block=25")
    daq.start()
    imu.set_epoch(*daq.epoch)
    if follow:
        imu.follow(daq.produced_mono_ns)
    imu.start()
    while daq.read(1.0) is None:  # the first 0.5 s of stream
        pass
    time.sleep(0.25)  # 10 s of stream at 40x: the DAQ is 9.5 s behind
    n = imu_samples_due(imu)
    if follow:
        assert n == round((0.5 + 1.0) * 50) + 1  # samples 0..75: up to 0.5 s + the slack
    else:
        assert n >= 9 * 50
