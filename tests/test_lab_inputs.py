"""lab.inputs and lab.progress: what every lab tool shares."""

from __future__ import annotations

import io
import shutil
from pathlib import Path

import numpy as np
import pytest
from recordings import RecordingFactory

from lab.inputs import LabInputError, open_run
from lab.progress import Progress


def test_open_run_reads_config_model_rate_and_truth(daemon_recordings: RecordingFactory) -> None:
    path = daemon_recordings.get()
    run = open_run(path, need=["raw/forces", "raw/imu", "decoded"])
    assert run.rate_hz == 1000.0
    assert run.is_sim and run.config.sensor.preset == "paper-sim"
    forces = run["raw/forces"]
    assert forces.newtons().shape == (len(forces.sample_index), 12)
    truth = run.sim_truth()
    assert truth is not None and truth.acc.shape == (forces.sample_index.size, 3)
    # the FDE of the truth is what was recorded (noise 0.2 mV)
    from decoder import forward_forces

    f_model = forward_forces(run.model, truth.acc, truth.eps, truth.quat)
    assert np.sqrt(np.mean((forces.newtons() - f_model) ** 2)) < 0.05 * np.std(f_model)


def test_missing_topic_truncated_file_and_wrong_preset_are_one_line(
        daemon_recordings: RecordingFactory, tmp_path: Path) -> None:
    path = daemon_recordings.without_imu()
    with pytest.raises(LabInputError) as e:
        open_run(path, need=["raw/forces", "raw/imu"])
    assert "no raw/imu topic" in str(e.value) and "\n" not in str(e.value)
    with pytest.raises(LabInputError, match="--preset 'nope': unknown sensor preset"):
        open_run(path, preset="nope")
    cut = tmp_path / "cut.mcap"
    data = path.read_bytes()
    cut.write_bytes(data[: len(data) // 2])
    with pytest.raises(LabInputError, match=r"truncated recording.*sixaxis recover"):
        open_run(cut)
    with pytest.raises(LabInputError, match="no such file"):
        open_run(tmp_path / "absent.mcap")
    shutil.copy(path, tmp_path / "copy.mcap")
    assert open_run(tmp_path / "copy.mcap").rate_hz == 1000.0


def test_progress_plain_lines_off_a_terminal() -> None:
    out = io.StringIO()
    p = Progress("redecode", total=4, unit="files", stream=out, plain_every_s=0.0)
    for i in range(1, 5):
        p.update(i)
    p.close()
    lines = out.getvalue().splitlines()
    assert lines[-1].startswith("redecode: 4 of 4 files (100.0 %)")
    assert "ETA" in lines[0] and "\r" not in out.getvalue()


def test_progress_draws_the_end_once_and_a_bar_on_a_terminal() -> None:
    class Tty(io.StringIO):
        def isatty(self) -> bool:
            return True

    plain = io.StringIO()
    p = Progress("x", total=2, stream=plain, plain_every_s=3600.0)
    p.update(1)
    p.update(2)
    p.update(2)
    p.close()
    assert plain.getvalue().count("(100.0 %)") == 1
    tty = Tty()
    p = Progress("x", total=2, stream=tty)
    p.update(2)
    p.close()
    assert "\r" in tty.getvalue() and "[" + "#" * 24 + "]" in tty.getvalue()
