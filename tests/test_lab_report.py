"""`sixaxis report` on recordings made by the daemon (tests/recordings.py).

The default recording is the paper's Table 1 motion on the simulated DAQ (0.2 mV noise)
with the simulated Table-3 IMU, 6 s. Variants are copies of it, written with the mcap
writer: the IMU stream shifted in time and rotated into a mounted frame (with and
without the matching `decoder.imu_mount`), a configuration that is not the simulator
(no truth), and one without the decoded topic.
"""

from __future__ import annotations

import dataclasses
import json
import math
import re
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from recordings import RecordingFactory

from sixaxis.cli import main

ROOT = Path(__file__).resolve().parents[1]
MOUNT = [0.2588190451, 0.0, 0.0, 0.9659258263]  # 30 deg about x, IMU -> pedestal
OFFSET_NS = 7_000_000  # IMU stamps made 7 ms late


def _report(capsys: pytest.CaptureFixture[str], *args: str) -> tuple[int, str, str]:
    rc = main(["report", *args])
    out, err = capsys.readouterr()
    return rc, out, err


def _copy(src: Path, dst: Path, *, drop: tuple[str, ...] = (),
          skip: Callable[[Any], bool] | None = None,
          imu: Callable[[Any], Any] | None = None,
          config: Callable[[str], str] | None = None) -> Path:
    """A copy of a recording with topics left out, IMU blocks transformed, the stored
    configuration edited (what a recording of that kind would hold)."""
    from mcap.writer import Writer

    from recording import reader
    from recording.writer import CONFIG_ATTACHMENT
    from wire import codec

    facts = reader.info(src)
    with open(dst, "wb") as f:
        w = Writer(f)
        w.start()
        for name, data in facts.attachments.items():
            if name == CONFIG_ATTACHMENT and config is not None:
                data = config(data.decode()).encode()
            w.add_attachment(create_time=facts.start_ns, log_time=facts.start_ns, name=name,
                             media_type="application/toml", data=data)
        for name, meta in facts.metadata.items():
            w.add_metadata(name, meta)
        channels: dict[str, int] = {}
        for raw in reader.iter_raw(src):
            if raw.topic in drop or (skip is not None and skip(raw)):
                continue
            if raw.topic not in channels:
                sname, enc, sdata = codec.schema_for(raw.topic)
                sid = w.register_schema(name=sname, encoding=enc, data=sdata)
                channels[raw.topic] = w.register_channel(raw.topic, codec.encoding_for(raw.topic),
                                                         sid)
            payload = raw.payload
            if raw.topic == "raw/imu" and imu is not None:
                payload = codec.encode(imu(codec.decode(raw.topic, payload)))
            w.add_message(channels[raw.topic], log_time=raw.log_time_ns, data=payload,
                          publish_time=raw.publish_time_ns, sequence=raw.sequence)
        w.finish()
    return dst


def _mounted_and_late(block: Any) -> Any:
    """The IMU block as a sensor mounted at MOUNT would give it, stamped 7 ms late."""
    from decoder import quaternion as quat_ops

    q = np.tile(np.asarray(MOUNT), (len(block.gyro), 1))
    h = dataclasses.replace(block.header, utc_ns=block.header.utc_ns + OFFSET_NS,
                            mono_ns=block.header.mono_ns + OFFSET_NS)
    mag = block.mag
    if mag is not None:
        mag = quat_ops.rotate_inverse(q, np.asarray(mag))
    return dataclasses.replace(
        block, header=h, host_ns=np.asarray(block.host_ns) + OFFSET_NS,
        sample_mono_ns=np.asarray(block.sample_mono_ns) + OFFSET_NS,
        gyro=quat_ops.rotate_inverse(q, np.asarray(block.gyro)),
        acc=quat_ops.rotate_inverse(q, np.asarray(block.acc)), mag=mag)


def _with_mount(text: str) -> str:
    new, n = re.subn(r"(?m)^imu_mount = .*$", f"imu_mount = {MOUNT}", text)
    assert n == 1
    return new


@pytest.fixture(scope="module")
def default_report(daemon_recordings: RecordingFactory, tmp_path_factory: pytest.TempPathFactory
                   ) -> dict[str, Any]:
    """`sixaxis report` of the default recording: exit code, stdout, stderr, folder."""
    import contextlib
    import io

    rec = daemon_recordings.get()
    out_dir = tmp_path_factory.mktemp("report")
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = main(["report", str(rec), "-o", str(out_dir)])
    return {"rc": rc, "out": out.getvalue(), "err": err.getvalue(), "dir": out_dir,
            "rec": rec, "json": json.loads((out_dir / "report.json").read_text())}


def test_report_figures_of_merit_on_a_simulated_recording(default_report: dict[str, Any]
                                                          ) -> None:
    assert default_report["rc"] == 0, default_report["err"]
    d = default_report["json"]
    vi, vt, bf = d["vs_imu"], d["vs_truth"], d["branch_force"]
    # against the Table-3 IMU: its accelerometer bias (< 0.007 g) over a ~40 m/s^2 range
    # and its noise dominate δa; the gyro's derivative is good to its resolution
    assert 0.02 < vi["da_percent"] < 1.0
    assert vi["de_percent"] < 0.3
    # in absolute terms: the IMU's errors (docs/imu.md) bound the differences. Bias up to
    # 0.007 g and 0.002 g noise per axis: at most 0.124 m/s^2 RMS over 3 axes; its gyro
    # noise (0.05 deg/s) through the central difference at 200 Hz: 0.21 rad/s^2 RMS
    assert vi["da_rms"] < 0.13
    assert 0.15 < vi["de_rms"] < 0.3
    for k in ("x", "y", "z"):
        assert vi["da_axes_percent"][k] < 1.5 and vi["de_axes_percent"][k] < 0.5
    # the paper's gyro range (300 deg/s) is far below this motion's 945 deg/s: most gyro
    # samples are clipped and left out, but some remain at each reversal
    assert 0.5 < vi["gyro_clipped_fraction"] < 0.9
    assert vi["samples_e"] > 100 and vi["samples_a"] > 0.9 * vi["samples_total"]
    # against the truth: the self-check's body-frame figures (README: 0.02 % / 0.08 %)
    assert vt is not None and vt["df_body_percent"] < 0.05 and vt["de_body_percent"] < 0.2
    # the noise floor per sample (README: 0.0016 m/s^2, 0.11 rad/s^2 per axis)
    assert vt["df_body_rms"] < 0.004 and vt["de_body_rms"] < 0.3
    # the IMU reference agrees with the truth where it is usable: δe within 0.1 % of it
    assert abs(vi["de_percent"] - vt["de_body_percent"]) < 0.1
    # branch 1 against the FDE of the true motion: the amplifier noise only (0.2 mV is
    # 4e-5 of the force scale): a few hundredths of a percent, of both signs
    assert bf["reference"] == "truth"
    assert 0 < bf["df1max_percent"] < 0.2 and -0.2 < bf["df1min_percent"] < 0
    assert d["table4"]["df1max_percent"] == bf["df1max_percent"]
    assert len(bf["max_percent"]) == 12 and max(bf["max_percent"]) < 0.2
    # the IMU shares the DAQ's time base in `sixaxis run` (the simulator's true offset 0)
    off = d["imu_offset"]
    assert off["sim_true_s"] == pytest.approx(0.0, abs=1e-6)
    assert abs(off["estimate_s"] - off["sim_true_s"]) < 2e-4 and off["confidence"] > 0.9
    assert off["source"] == "estimate" and off["applied_s"] == off["estimate_s"]
    assert d["imu_mount"]["quat_xyzw"] == [0.0, 0.0, 0.0, 1.0]
    # decoding is far faster than real time, and reproduces the recorded decode
    t = d["decode_time"]
    assert t["duration_s"] == pytest.approx(6.0, abs=1.5)  # a loaded machine starts late
    assert 0 < t["seconds"] and t["ratio"] == pytest.approx(t["seconds"] / t["duration_s"])
    assert t["ratio"] < 0.5 and t["fresh_vs_recorded"] < 1e-9
    # no channel fault in the simulation: nothing but the odd sample after a restart gap
    assert d["health"]["flagged_fraction"] < 0.02 and d["health"]["residual_max"] < 0.01
    assert sum(d["health"]["channel_flag_counts"]) == 0


def test_report_agrees_with_the_self_check(default_report: dict[str, Any]) -> None:
    """The truth figures are the ones `sixaxis run`'s self-check prints."""
    from lab.inputs import open_run
    from sixaxis.selfcheck import DECODED_FIELDS, sim_truth_error

    run = open_run(default_report["rec"], need=["decoded"])
    dec = run["decoded"]
    te = sim_truth_error(run.config, dec.sample_index, run.rate_hz,
                         {k: dec[k] for k in DECODED_FIELDS})
    assert te is not None
    vt = default_report["json"]["vs_truth"]
    assert vt["df_body_percent"] == pytest.approx(te.df_body, rel=1e-6)
    assert vt["de_body_percent"] == pytest.approx(te.de_body, rel=1e-6)
    assert vt["da_percent"] == pytest.approx(te.da, rel=1e-6)
    assert vt["tilt_rms_deg"] == pytest.approx(te.tilt_rms, rel=1e-6)


def test_report_writes_summary_json_and_decodable_pngs(default_report: dict[str, Any]) -> None:
    import matplotlib.image

    out_dir: Path = default_report["dir"]
    d = default_report["json"]
    assert d["plots"]["skipped"] is None
    assert d["plots"]["files"] == ["fig10-forces.png", "fig11-acceleration.png",
                                   "fig12-error.png", "health.png"]
    for name in d["plots"]["files"]:
        img = matplotlib.image.imread(out_dir / name)
        assert img.ndim == 3 and img.shape[0] > 300 and img.shape[1] > 600
        assert img[..., :3].std() > 0.05  # not blank
    summary = (out_dir / "summary.txt").read_text()
    out = default_report["out"]
    assert summary.strip() in out
    t4 = d["table4"]
    assert "δf1max/%" in out and f"{t4['df1max_percent']:.3g}" in out
    assert f"{t4['da_percent']:.3g}" in out and f"{t4['de_percent']:.3g}" in out
    assert "simulator's true offset" in out
    # progress off a terminal: plain lines, the last one complete, shown once
    err_lines = default_report["err"].splitlines()
    done = [ln for ln in err_lines if ln.startswith("report: 8 of 8 steps (100.0 %)")]
    assert len(done) == 1 and "\r" not in default_report["err"]


def _documented_keys() -> set[str]:
    text = (ROOT / "docs" / "report.md").read_text()
    section = text.split("## report.json", 1)[1].split("\n## ", 1)[0]
    return set(re.findall(r"^\| `([a-z0-9_.]+)` \|", section, flags=re.M))


def _flatten(d: dict[str, Any], prefix: str = "") -> set[str]:
    keys = set()
    for k, v in d.items():
        name = f"{prefix}{k}"
        if isinstance(v, dict):
            keys |= _flatten(v, name + ".")
        else:
            keys.add(name)
    return keys


def test_report_json_has_exactly_the_documented_keys(default_report: dict[str, Any]) -> None:
    d = default_report["json"]
    documented = _documented_keys()
    assert len(documented) > 40
    assert _flatten(d) == documented
    # and the documented example (a copy of a real report's keys) parses as JSON
    text = (ROOT / "docs" / "report.md").read_text()
    example = text.split("```json", 1)[1].split("```", 1)[0]
    assert _flatten(json.loads(example)) == documented


def test_report_finds_an_injected_offset_and_uses_the_mount(
        daemon_recordings: RecordingFactory, default_report: dict[str, Any],
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rec = daemon_recordings.get()
    base = default_report["json"]["vs_imu"]
    mounted = _copy(rec, tmp_path / "mounted.mcap", imu=_mounted_and_late, config=_with_mount)
    rc, out, err = _report(capsys, str(mounted), "-o", str(tmp_path / "m"), "--no-plots")
    assert rc == 0, err
    d = json.loads((tmp_path / "m" / "report.json").read_text())
    off = d["imu_offset"]
    assert off["sim_true_s"] == pytest.approx(0.007, abs=1e-6)
    assert abs(off["estimate_s"] - 0.007) < 2e-4 and off["confidence"] > 0.9
    assert d["imu_mount"]["angle_deg"] == pytest.approx(30.0, abs=1e-6)
    assert d["imu_mount"]["axis"] == pytest.approx([1.0, 0.0, 0.0])
    # rotated back and re-aligned in time, the IMU gives the same figures as unmounted
    assert d["vs_imu"]["da_percent"] == pytest.approx(base["da_percent"], abs=0.02)
    assert d["vs_imu"]["de_percent"] == pytest.approx(base["de_percent"], abs=0.02)
    assert "+7.0" in out and "30 deg" in out
    assert d["plots"]["skipped"] == "plots skipped: --no-plots"
    # the same data with the mount left out of the configuration: a 30 deg error shows
    unmounted = _copy(rec, tmp_path / "unmounted.mcap", imu=_mounted_and_late)
    rc, _, err = _report(capsys, str(unmounted), "-o", str(tmp_path / "u"), "--no-plots", "-q")
    assert rc == 0 and err == ""
    d = json.loads((tmp_path / "u" / "report.json").read_text())
    assert d["vs_imu"]["da_percent"] > 10 * base["da_percent"]


def test_report_leaves_out_a_hole_in_the_decoded_samples(
        daemon_recordings: RecordingFactory, default_report: dict[str, Any],
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """Two decoded blocks lost in the middle: the IMU samples over the hole (where the
    decoded signal would be interpolated) are left out, and the figures stay."""
    from wire import codec

    rec = daemon_recordings.get()

    def lost(raw: Any) -> bool:
        if raw.topic != "decoded":
            return False
        return 2500 <= codec.decode(raw.topic, raw.payload).header.first_sample <= 2700

    holed = _copy(rec, tmp_path / "holed.mcap", skip=lost)
    rc, _, err = _report(capsys, str(holed), "-o", str(tmp_path / "h"), "--no-plots", "-q")
    assert rc == 0, err
    d = json.loads((tmp_path / "h" / "report.json").read_text())
    base = default_report["json"]
    missing = base["recording"]["compared_samples"] - d["recording"]["compared_samples"]
    assert 100 <= missing <= 300
    # at 200 Hz the hole and the filter's settling take at least 20 + 20 IMU samples
    assert d["vs_imu"]["samples_a"] <= base["vs_imu"]["samples_a"] - 40
    assert d["vs_imu"]["da_percent"] == pytest.approx(base["vs_imu"]["da_percent"], abs=0.05)
    assert d["vs_imu"]["de_percent"] == pytest.approx(base["vs_imu"]["de_percent"], abs=0.05)


def test_report_of_a_real_sensor_uses_the_fde_of_the_decoded_motion(
        daemon_recordings: RecordingFactory, tmp_path: Path,
        capsys: pytest.CaptureFixture[str]) -> None:
    rec = daemon_recordings.get()
    real = _copy(rec, tmp_path / "real.mcap", config=lambda t: re.sub(
        r'(?m)^daq = .*$', 'daq = "nidaqmx://Dev1/ai0:7,Dev1/ai16:19?rate=1000"', t))
    rc, out, err = _report(capsys, str(real), "-o", str(tmp_path / "r"), "--no-plots", "-q")
    assert rc == 0, err
    d = json.loads((tmp_path / "r" / "report.json").read_text())
    assert d["vs_truth"] is None and not d["recording"]["simulated"]
    assert d["branch_force"]["reference"] == "decoded" and d["imu_offset"]["sim_true_s"] is None
    assert "FDE of the decoded motion: not a simulation, no truth" in out
    # the decoded motion explains the forces up to what the 6 redundant equations see
    bf = d["branch_force"]
    assert 0 < bf["df1max_percent"] < 0.2 and -0.2 < bf["df1min_percent"] < 0
    assert d["vs_imu"]["da_percent"] < 1.0


def test_report_without_matplotlib_still_writes_the_numbers(
        daemon_recordings: RecordingFactory, tmp_path: Path,
        capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "matplotlib", None)  # `import matplotlib` fails
    rc, out, _ = _report(capsys, str(daemon_recordings.get()), "-o", str(tmp_path / "n"), "-q")
    assert rc == 0
    d = json.loads((tmp_path / "n" / "report.json").read_text())
    assert d["plots"]["files"] == [] and "pip install 'sixaxis[plots]'" in d["plots"]["skipped"]
    lines = [ln for ln in out.splitlines() if "plots" in ln and "written:" not in ln]
    assert lines == ["  plots skipped: matplotlib is not installed; pip install 'sixaxis[plots]' "
                     "(matplotlib)"]
    assert not list((tmp_path / "n").glob("*.png")) and math.isfinite(d["vs_imu"]["da_percent"])


def _one_line_error(rc: int, out: str, err: str) -> str:
    assert rc == 2 and out == ""
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("sixaxis report: "), err
    assert "Traceback" not in err
    return lines[0]


def test_report_bad_input_is_one_line_and_exit_2(
        daemon_recordings: RecordingFactory, tmp_path: Path,
        capsys: pytest.CaptureFixture[str]) -> None:
    rec = daemon_recordings.get()
    no_imu = daemon_recordings.without_imu()
    line = _one_line_error(*_report(capsys, str(no_imu), "-q", "-o", str(tmp_path / "a")))
    assert f"{no_imu}: no raw/imu topic" in line
    no_dec = _copy(rec, tmp_path / "nodec.mcap", drop=("decoded",))
    line = _one_line_error(*_report(capsys, str(no_dec), "-q", "-o", str(tmp_path / "b")))
    assert f"{no_dec}: no decoded topic" in line
    cut = tmp_path / "cut.mcap"
    data = rec.read_bytes()
    cut.write_bytes(data[: len(data) // 2])
    line = _one_line_error(*_report(capsys, str(cut), "-q", "-o", str(tmp_path / "c")))
    assert f"{cut}: truncated recording" in line and "sixaxis recover" in line
    line = _one_line_error(*_report(capsys, str(rec), "-q", "--preset", "nope",
                                    "-o", str(tmp_path / "d")))
    assert "--preset 'nope': unknown sensor preset" in line and "paper-sim" in line
    line = _one_line_error(*_report(capsys, str(tmp_path / "absent.mcap"), "-q"))
    assert "absent.mcap: no such file" in line
    (tmp_path / "file").write_text("")
    line = _one_line_error(*_report(capsys, str(rec), "-q", "--no-plots",
                                    "-o", str(tmp_path / "file")))
    assert f"{tmp_path / 'file'}: exists and is not a folder" in line
    assert not any((tmp_path / x).exists() for x in "abcd")  # nothing written on error
