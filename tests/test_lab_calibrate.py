"""`sixaxis calibrate` (lab/calibrate.py) on recordings made by the daemon itself.

The simulated amplifiers are the nominal chain (2 N/V, no offset: `sim://...&nominal=true`)
while the acquisition applies a deliberately wrong calibration file (gains off by up to
10 %, offsets up to 20 mV), and the simulated Table-3 IMU is mounted 2 deg off the
pedestal axes (`mount=`). The fit must find the truth to within its own 1-sigma (stated
bound: 4 sigma; sigma is about 0.03 % on gains and 0.01 deg on the mount over 10 s of the
vehicle scenario), and the errors of the decoded motion against the IMU must drop when the
daemon runs again with the fitted file.
"""

from __future__ import annotations

import argparse
import io
import json
import logging
import math
import subprocess
import sys
import tomllib
from pathlib import Path

import numpy as np
import pytest
from recordings import RecordingFactory

from config import calibration as calmod
from config.calibration import CalibrationError, load_calibration
from config.presets import load_model
from config.urls import SourceURLError
from decoder import quaternion as quat_ops
from decoder.metrics import error_percent
from lab import calibrate as cal
from lab.inputs import open_run
from wire.messages import TOPIC_DECODED, TOPIC_FORCES, TOPIC_IMU

NOMINAL_N_PER_V = 2.0  # daq.charge_amp.ChargeAmpParams: 4 pC/N x 0.125 V/pC
GAINS = np.array([1.06, 0.94, 1.0, 0.91, 1.10, 0.97, 1.03, 0.90, 1.08, 0.95, 1.02, 1.09])
OFFSETS_V = np.array([12, -8, 20, -15, 5, 0, -20, 9, -3, 17, -11, 6]) * 1e-3
_AXIS = np.array([1.0, 2.0, -1.0]) / math.sqrt(6.0)
MOUNT = np.array([*(_AXIS * math.sin(math.radians(1.0))), math.cos(math.radians(1.0))])  # 2 deg
SCENARIO = "vehicle"  # within the Table-3 IMU's range (paper-table1 clips its gyro)
DAQ = f"sim://{SCENARIO}?rate=1000&ac=false&noise=0.0002&nominal=true"
IMU = f"sim://{SCENARIO}?rate=200&mount=" + ",".join(f"{v:.12f}" for v in MOUNT)
DURATION_S = 10.0
SIGMAS = 4.0  # the stated bound, in the fit's own 1-sigma


def wrong_calibration() -> str:
    lines = ["[meta]", 'sensor = "deliberately wrong"']
    for g, o in zip(GAINS, OFFSETS_V, strict=True):
        lines += ["[[channels]]", f"sensitivity_n_per_v = {NOMINAL_N_PER_V * float(g)!r}",
                  f"offset_v = {float(o)!r}"]
    return "\n".join(lines) + "\n"


@pytest.fixture(scope="module")
def recording(daemon_recordings: RecordingFactory) -> Path:
    return daemon_recordings.get(daq=DAQ, imu=IMU, duration_s=DURATION_S,
                                 calibration=wrong_calibration())


@pytest.fixture(scope="module")
def result(recording: Path) -> cal.Result:
    return cal.calibrate(recording)


def _angle_deg(p: np.ndarray, q: np.ndarray) -> float:
    d = quat_ops.multiply(p, quat_ops.conjugate(q))
    return float(np.degrees(np.linalg.norm(quat_ops.to_rotvec(d))))


def test_fit_recovers_gains_mount_and_time_offset(result: cal.Result) -> None:
    sens = result.calibration.scale_n_per_v
    sigma = result.sensitivity_sigma
    # what the recording was acquired with (the wrong file), and that it was wrong
    assert np.allclose(result.prior.scale_n_per_v, NOMINAL_N_PER_V * GAINS)
    assert np.all(sigma < 1e-3 * NOMINAL_N_PER_V)  # the bound means something: < 0.1 %
    assert np.all(np.abs(sens - NOMINAL_N_PER_V) < SIGMAS * sigma), (sens, sigma)
    assert result.mount_sigma_deg < 0.05
    assert _angle_deg(result.mount, MOUNT) < SIGMAS * result.mount_sigma_deg
    assert abs(result.mount_change_deg - 2.0) < 0.1  # from the recording's identity
    assert abs(result.time_offset_s) < 0.2e-3  # the sim's IMU and DAQ share one clock
    assert np.all(result.correlation > 0.999)
    assert not result.warnings


def test_imu_time_offset_is_found(recording: Path) -> None:
    """IMU stamps 7.3 ms late (a USB latency, a filter delay the IMU does not report):
    the correlation finds it to a force sample, the fit to a small fraction of one."""
    run = open_run(recording, need=[TOPIC_FORCES, TOPIC_IMU])
    run.topics[TOPIC_IMU].arrays["sample_mono_ns"] += 7_300_000
    r = cal.calibrate(run)
    assert abs(r.time_offset_s - 7.3e-3) < 0.05e-3, r.time_offset_s
    assert r.offset_confidence > 0.99
    assert np.all(np.abs(r.calibration.scale_n_per_v - NOMINAL_N_PER_V)
                  < SIGMAS * r.sensitivity_sigma)
    assert _angle_deg(r.mount, MOUNT) < SIGMAS * r.mount_sigma_deg


def test_dead_channel_keeps_its_calibration_and_spoils_nothing(recording: Path) -> None:
    """Channel 3 reads only amplifier noise (a broken cable, like sim://...&dead=3): it
    keeps its recorded values with a warning, and the other 11, the mount and the held-out
    errors (the wrench from the healthy channels) are as good as without it."""
    run = open_run(recording, need=[TOPIC_FORCES, TOPIC_IMU])
    volts = run.topics[TOPIC_FORCES].arrays["volts"]
    volts[:, 3] = OFFSETS_V[3] + np.random.default_rng(7).normal(0.0, 2e-4, len(volts))
    r = cal.calibrate(run)
    assert len(r.warnings) == 1 and "channel f4" in r.warnings[0]
    assert r.calibration.scale_n_per_v[3] == pytest.approx(r.prior.scale_n_per_v[3], rel=1e-12)
    ok = np.arange(12) != 3
    sens = r.calibration.scale_n_per_v[ok]
    assert np.all(np.abs(sens - NOMINAL_N_PER_V) < SIGMAS * r.sensitivity_sigma[ok])
    assert _angle_deg(r.mount, MOUNT) < SIGMAS * r.mount_sigma_deg
    assert r.after.specific_force_pct < 1.0 and r.after.force_rms_n < 0.005


def test_offsets_carry_the_imus_accelerometer_bias(result: cal.Result) -> None:
    """The true offsets are 0; a constant IMU accelerometer bias b (IMU frame) is a
    constant wrench m R(mount) b that the offsets absorb: o = -(forward @ wrench) / s."""
    from imu.samples import G0
    from imu.sim import ImuErrorModel, ImuSimulator

    model = load_model("paper-sim")
    bias = ImuSimulator(200.0, ImuErrorModel.table3(), seed=0).acc_bias_g * G0  # URL seed 0
    wrench = np.r_[model.mass * quat_ops.rotate(MOUNT, bias), np.zeros(3)]
    expected = -(model.forward @ wrench) / NOMINAL_N_PER_V
    got = result.calibration.offset_v
    assert np.abs(expected).max() > 1e-3  # the IMU's bias is seen: mV, not noise
    assert np.all(np.abs(got - expected) < SIGMAS * result.offset_sigma_v + 2e-5), (
        got, expected, result.offset_sigma_v)


def test_held_out_errors_drop(result: cal.Result) -> None:
    b, a = result.before, result.after
    assert result.eval_samples > 0.25 * (result.fit_samples + result.eval_samples)
    assert b.specific_force_pct > 2.0 and a.specific_force_pct < b.specific_force_pct / 4
    assert b.eps_body_pct > 50.0 and a.eps_body_pct < b.eps_body_pct / 10
    assert a.force_rms_n < b.force_rms_n / 10


def _decoded_vs_imu(path: Path, mount: np.ndarray) -> tuple[float, float]:
    """Eq. 39 (%) of the recorded decoded body-frame specific force against the IMU's
    (rotated by `mount`), both in the IMU's band, and against the simulated truth."""
    run = open_run(path, need=[TOPIC_DECODED, TOPIC_IMU, TOPIC_FORCES])
    dec = run[TOPIC_DECODED]
    t_imu = cal._imu_times(run)
    t_dec = dec.sample_index / run.rate_hz
    keep = (t_imu > t_dec[0] + 1.0) & (t_imu < t_dec[-1])
    sf = np.column_stack([np.interp(t_imu, t_dec, dec["specific_force"][:, k])
                          for k in range(3)])
    sf = cal._lowpass(sf, 20.0, 2, 200.0)[keep]
    ref = quat_ops.rotate(mount, run[TOPIC_IMU]["acc"])[keep]
    truth = run.sim_truth(dec.sample_index)
    assert truth is not None
    from imu.sim import rotate_inverse

    true_sf = rotate_inverse(truth.quat, truth.acc - run.gravity)
    return error_percent(sf, ref), error_percent(dec["specific_force"][1000:], true_sf[1000:])


def test_daemon_with_the_fitted_file_decodes_closer_to_the_imu(
        result: cal.Result, recording: Path, daemon_recordings: RecordingFactory,
        tmp_path: Path) -> None:
    """Acquisition and decoding load the written file: the errors of the decoded motion
    (what `sixaxis report` shows) drop against the IMU and against the truth."""
    fitted = result.calibration.to_toml()
    again = daemon_recordings.get(daq=DAQ, imu=IMU, duration_s=DURATION_S / 2,
                                  calibration=fitted)
    stored = tomllib.loads(open_run(again).info.calibration_text)
    assert stored["imu"]["mount"] == pytest.approx(list(result.mount))
    before_imu, before_truth = _decoded_vs_imu(recording, np.array([0.0, 0, 0, 1]))
    after_imu, after_truth = _decoded_vs_imu(again, result.mount)
    assert before_imu > 2.0 and after_imu < before_imu / 4, (before_imu, after_imu)
    assert after_truth < before_truth / 4, (before_truth, after_truth)


def _cli(argv: list[str]) -> tuple[int, str, str]:
    from sixaxis.commands import calibrate as cmd

    parser = argparse.ArgumentParser()
    cmd.configure(parser)
    out, err = io.StringIO(), io.StringIO()
    old = sys.stdout, sys.stderr
    sys.stdout, sys.stderr = out, err
    try:
        code = cmd.run(parser.parse_args(argv))
    finally:
        sys.stdout, sys.stderr = old
    return code, out.getvalue(), err.getvalue()


def test_cli_writes_a_file_acquisition_loads_json_and_plot(recording: Path,
                                                           tmp_path: Path) -> None:
    out = tmp_path / "calibration.toml"
    proc = subprocess.run([sys.executable, "-m", "sixaxis.cli", "calibrate", str(recording),
                           "-o", str(out), "--json", str(tmp_path / "s.json"),
                           "--plot", str(tmp_path / "p.png"), "--decoupling"],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert "held-out errors" in proc.stdout and f"wrote {out}" in proc.stdout
    assert "calibrate: 5 of 5 steps (100.0 %)" in proc.stderr  # progress, off a terminal
    assert proc.stderr.count("5 of 5 steps") == 1
    c = load_calibration(out)
    assert c.imu_mount is not None and _angle_deg(np.array(c.imu_mount), MOUNT) < 0.1
    assert c.decoupling is not None and len(c.decoupling) == 6
    assert np.allclose(c.scale_n_per_v, NOMINAL_N_PER_V, rtol=2e-3)
    summary = json.loads((tmp_path / "s.json").read_text())
    assert summary["after"]["force_rms_n"] < summary["before"]["force_rms_n"]
    assert summary["after_decoupling"]["specific_force_pct"] < 1.0
    assert (tmp_path / "p.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    from daq.sim import SimForceSource  # acquisition reads it

    assert np.allclose(SimForceSource(DAQ, calibration=str(out)).calibration.scale_n_per_v,
                       c.scale_n_per_v)
    code, _, err = _cli([str(recording), "-o", str(out), "-q"])
    assert code == 2 and "exists; give --force" in err


def test_bad_input_one_line_errors(recording: Path, daemon_recordings: RecordingFactory,
                                   tmp_path: Path) -> None:
    no_imu = daemon_recordings.without_imu()
    cut = tmp_path / "cut.mcap"
    data = recording.read_bytes()
    cut.write_bytes(data[: len(data) // 2])
    cases = [([str(no_imu)], "no raw/imu topic"),
             ([str(cut)], "truncated recording"),
             ([str(recording), "--preset", "nope"], "unknown sensor preset"),
             ([str(tmp_path / "absent.mcap")], "no such file"),
             ([str(recording), "--holdout", "2"], "holdout")]
    for argv, text in cases:
        code, _out, err = _cli([*argv, "-o", str(tmp_path / "x.toml"), "-q"])
        assert code == 2 and text in err, (argv, err)
        assert len(err.strip().splitlines()) == 1 and "Traceback" not in err
        assert not (tmp_path / "x.toml").exists()


def test_ac_coupled_recording_is_refused(recording: Path) -> None:
    """The fit needs the static forces (gravity turning in the pedestal frame), which an
    AC-coupled chain removes: a recording whose stored sim:// source says ac=true."""
    run = open_run(recording, need=[TOPIC_FORCES, TOPIC_IMU])
    run.config.acquire.daq = DAQ.replace("ac=false", "ac=true")
    with pytest.raises(cal.LabInputError, match=r"AC-coupled force chain.*ac=false"):
        cal.calibrate(run)


def test_wrong_preset_is_flagged(recording: Path, tmp_path: Path) -> None:
    """A valid but wrong preset (another mass and size) fits, with gains off by the
    mass ratio: the tool says so instead of writing it silently."""
    r = cal.calibrate(recording, preset="prototype")
    assert any("wrong sensor preset" in w for w in r.warnings), r.warnings


# --- the calibration file format ----------------------------------------------------

def _doc(extra: str) -> str:
    chans = "".join("[[channels]]\nsensitivity_n_per_v = 2.0\n" for _ in range(12))
    return chans + extra


def test_file_imu_mount_and_decoupling_round_trip(tmp_path: Path) -> None:
    m = np.eye(6, 12) * 0.5
    text = _doc("[imu]\nmount = [0.0, 0.0, 0.7071068, 0.7071068]\n[decoupling]\nmatrix = "
                + json.dumps(m.tolist()) + "\n")
    p = tmp_path / "c.toml"
    p.write_text(text)
    c = load_calibration(p)
    assert c.imu_mount == pytest.approx((0.0, 0.0, math.sqrt(0.5), math.sqrt(0.5)))
    assert np.allclose(np.array(c.decoupling), m)
    p.write_text(c.to_toml())
    again = load_calibration(p)
    assert again.imu_mount == c.imu_mount and again.decoupling == c.decoupling
    assert calmod.from_dict(tomllib.loads(_doc(""))).imu_mount is None  # optional


def test_file_errors_all_at_once(tmp_path: Path) -> None:
    p = tmp_path / "bad.toml"
    p.write_text(_doc("[imu]\nmount = [0.0, 0.0, 0.5, 0.5]\ntilt = 1\n"
                      "[decoupling]\nmatrix = [[1.0, 2.0]]\n[extra]\n"))
    with pytest.raises(CalibrationError) as exc:
        load_calibration(p)
    errors = exc.value.errors
    assert any(e.startswith("imu.mount: expected a unit quaternion") and "[0.0, 0.0, 0.5, 0.5]"
               in e for e in errors), errors
    assert any(e.startswith("imu.tilt: unknown key") for e in errors)
    assert any(e.startswith("decoupling.matrix: expected 6 rows of 12") for e in errors)
    assert any(e.startswith("extra: unknown key") for e in errors)
    assert all(str(p) in line for line in str(exc.value).splitlines()[1:])


def test_decode_service_uses_the_files_mount(tmp_path: Path,
                                             caplog: pytest.LogCaptureFixture) -> None:
    from config.daemon import from_dict
    from sixaxis.decode import DecodeService

    p = tmp_path / "c.toml"
    q = [0.0, 0.0, math.sin(0.05), math.cos(0.05)]
    p.write_text(_doc(f"[imu]\nmount = {q}\n"))
    svc = DecodeService(from_dict({"acquire": {"calibration": str(p)}}))
    assert np.allclose(svc.imu_mount, q) and "[imu] mount" in svc.imu_mount_source
    with caplog.at_level(logging.WARNING):
        svc = DecodeService(from_dict({"acquire": {"calibration": str(p)},
                                       "decoder": {"imu_mount": [0.0, 1.0, 0.0, 0.0]}}))
    assert np.allclose(svc.imu_mount, q)  # the file's (measured) mount wins
    assert "overridden by [imu] mount" in caplog.text
    p.write_text(_doc(""))
    svc = DecodeService(from_dict({"acquire": {"calibration": str(p)},
                                   "decoder": {"imu_mount": [0.0, 1.0, 0.0, 0.0]}}))
    assert np.allclose(svc.imu_mount, [0.0, 1.0, 0.0, 0.0])  # no [imu]: the configuration's


# --- the simulators' options ----------------------------------------------------------

def test_sim_imu_mount_option_rotates_the_readings() -> None:
    from imu.sim import SimImuSource

    plain = SimImuSource("sim://vehicle?rate=200&realtime=false&ideal=true")
    url = "sim://vehicle?rate=200&realtime=false&ideal=true&mount=" + ",".join(map(str, MOUNT))
    mounted = SimImuSource(url)
    for _ in range(5):
        a, b = plain.read(1.0), mounted.read(1.0)
    assert a is not None and b is not None
    assert np.allclose(b.acc, quat_ops.rotate_inverse(MOUNT, a.acc), atol=1e-12)
    assert np.allclose(b.gyro, quat_ops.rotate_inverse(MOUNT, a.gyro), atol=1e-12)
    assert np.allclose(b.quat, quat_ops.multiply(a.quat, MOUNT), atol=1e-12)
    with pytest.raises(SourceURLError, match=r"mount='1,2'.*unit quaternion"):
        SimImuSource("sim://vehicle?mount=1,2")


def test_sim_daq_nominal_option_keeps_the_true_chain(tmp_path: Path) -> None:
    from daq.sim import SimForceSource

    p = tmp_path / "wrong.toml"
    p.write_text(wrong_calibration())
    url = "sim://vehicle?rate=1000&realtime=false&ac=false&noise=0"
    blocks = []
    for nominal in ("false", "true"):
        src = SimForceSource(f"{url}&nominal={nominal}", calibration=str(p))
        src.start()
        blk = src.read(1.0)
        assert blk is not None and src.truth is not None
        blocks.append((blk, src.truth.forces))
    (as_file, forces), (nominal_blk, _) = blocks
    newtons = (as_file.volts - as_file.offset_v) * as_file.scale_n_per_v
    assert np.allclose(newtons, forces, atol=1e-9)  # default: the chain is what the file says
    assert np.allclose(nominal_blk.volts, forces / NOMINAL_N_PER_V, atol=1e-12)
    assert np.allclose(nominal_blk.scale_n_per_v, NOMINAL_N_PER_V * GAINS)  # the file's
