"""sixaxis redecode (lab.redecode) on recordings made by the daemon itself."""

from __future__ import annotations

import contextlib
import hashlib
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from mcap.reader import make_reader
from ports import free_port
from recordings import RecordingFactory

import decoder
from config.presets import load_model
from lab import redecode as rd
from recording import reader
from recording.writer import Recorder
from sixaxis import cli
from wire import codec

ROOT = Path(__file__).resolve().parents[1]
DECODER_TOPICS = ("decoded", "view")
ARRAYS = ("acc", "eps", "quat", "body_rate", "residuals", "specific_force", "eps_body")


@pytest.fixture(scope="module")
def rec(daemon_recordings: RecordingFactory) -> Path:
    return daemon_recordings.get()


def _copies(src: Path, folder: Path, n: int) -> list[Path]:
    folder.mkdir(parents=True, exist_ok=True)
    out = []
    for i in range(n):
        p = folder / f"run{i}.mcap"
        shutil.copy(src, p)
        out.append(p)
    return out


def _same_bytes(a: Path, b: Path) -> None:
    """Byte for byte; a failure names the first differing offset (pytest's own diff of
    two multi-megabyte strings runs for minutes)."""
    x, y = a.read_bytes(), b.read_bytes()
    if x != y:
        at = next((i for i, (p, q) in enumerate(zip(x, y, strict=False)) if p != q),
                  min(len(x), len(y)))
        pytest.fail(f"{a} and {b} differ: {len(x)} and {len(y)} bytes, first at byte {at}")


def _one(src: Path, out: Path, **opts: str) -> dict[str, Any]:
    options = rd.check_options(rd.Options(**opts))
    [res] = rd.run_local([src], out, options, jobs=1)
    assert res["status"] == "done", res
    return res


def _records(path: Path) -> dict[str, Any]:
    """Everything of a file as the mcap reader sees it, CRCs validated."""
    with open(path, "rb") as f:
        r = make_reader(f, validate_crcs=True)
        summary = r.get_summary()
        assert summary is not None
        channels = {c.topic: (c.message_encoding, dict(c.metadata),
                              summary.schemas[c.schema_id].name,
                              summary.schemas[c.schema_id].encoding,
                              summary.schemas[c.schema_id].data)
                    for c in summary.channels.values()}
        msgs = [(ch.topic, m.log_time, m.publish_time, m.sequence, m.data)
                for _s, ch, m in r.iter_messages(log_time_order=True)]
        meta = {m.name: dict(m.metadata) for m in r.iter_metadata()}
        atts = {a.name: bytes(a.data) for a in r.iter_attachments()}
    return {"channels": channels, "messages": msgs, "metadata": meta, "attachments": atts}


def _is_decoder_message(topic: str, data: bytes) -> bool:
    if topic in DECODER_TOPICS:
        return True
    return topic == "status" and codec.decode(topic, data).component == "decoder"


def _kept(records: dict[str, Any]) -> list[Any]:
    return [m for m in records["messages"] if not _is_decoder_message(m[0], m[4])]


def _decoded(path: Path) -> reader.TopicData:
    return reader.load(path, topics=["decoded"])["decoded"]


def test_raw_topics_copied_byte_for_byte_decoded_replaced_and_recorded(
        rec: Path, tmp_path: Path) -> None:
    res = _one(rec, tmp_path / "out", attitude="integrate")
    out = tmp_path / "out" / rec.name
    a, b = _records(rec), _records(out)
    # every message that is not the decoder's: same payload, times, sequence, order
    raw = _kept(a)
    assert {m[0] for m in raw} >= {"raw/forces", "raw/imu", "status"}
    assert _kept(b) == raw
    assert b["channels"] == a["channels"]  # topics, encodings, schemas, channel metadata
    for name, data in a["attachments"].items():
        assert b["attachments"][name] == data
    assert b["metadata"]["sixaxis.recording"] == a["metadata"]["sixaxis.recording"]
    # the decoder's messages replaced: as many samples, by the new attitude mode
    old, new = _decoded(rec), _decoded(out)
    np.testing.assert_array_equal(new.sample_index, old.sample_index)
    assert set(new["attitude"]) == {"integrate"} and set(old["attitude"]) == {"fused"}
    assert not np.array_equal(new["quat"], old["quat"])
    views = [m for m in b["messages"] if m[0] == "view"]
    assert len(views) == len([m for m in a["messages"] if m[0] == "view"])
    status = [codec.decode("status", m[4]) for m in b["messages"] if m[0] == "status"]
    mine = [s for s in status if s.component == "decoder"]
    assert mine and mine[-1].counters["samples_out"] == len(new.sample_index)
    assert [s.header.seq for s in mine] == list(range(len(mine)))
    # ... equal to a direct decode of the same forces (the split does not matter)
    forces = reader.load(rec, topics=["raw/forces"])["raw/forces"]
    model = load_model("paper-sim")
    ref = decoder.decode(model, forces.newtons(), 1000.0, attitude="integrate")
    for key in ARRAYS:
        np.testing.assert_allclose(new[key], getattr(ref, key), rtol=0, atol=1e-9, err_msg=key)
    # what was used, in the file
    meta = b["metadata"]["sixaxis.redecode"]
    assert meta["method"] == "magnus4" and meta["attitude"] == "integrate"
    assert meta["preset"] == "paper-sim" and meta["calibration_sha256"] == ""
    assert meta["source_file"] == str(rec.resolve())
    assert meta["sixaxis_version"] == rd._version() != ""
    assert res["seconds"] == pytest.approx(len(forces.sample_index) / 1000.0)
    # a report of the output names (and times) the estimator that made its samples, not
    # the one in the stored configuration
    from lab.report import build

    assert build(out).data["recording"]["attitude"] == "integrate"


def test_same_options_reproduce_the_live_decoder(rec: Path, tmp_path: Path) -> None:
    """Fused, as recorded: the IMU put on the force clock as the service does live."""
    live = [m for m in reader.iter_messages(rec, topics=["status"]) if m.component == "decoder"]
    c = live[-1].counters
    if c["imu.wait_expired"] or c["gaps"] or c["imu.late"]:
        pytest.skip(f"the live decoder did not get every IMU sample in time here: {c}")
    _one(rec, tmp_path / "out")
    old, new = _decoded(rec), _decoded(tmp_path / "out" / rec.name)
    np.testing.assert_array_equal(new.sample_index, old.sample_index)
    assert set(new["attitude"]) == {"fused"}
    for key in (*ARRAYS, "attitude_sigma", "flags"):
        np.testing.assert_array_equal(new[key], old[key], err_msg=key)


def test_calibration_method_and_preset(rec: Path, tmp_path: Path) -> None:
    forces = reader.load(rec, topics=["raw/forces"])["raw/forces"]
    scale = forces["scale_n_per_v"][0] * np.linspace(0.9, 1.1, 12)
    offset = np.linspace(-0.01, 0.01, 12)
    cal = tmp_path / "cal.toml"
    cal.write_text("".join(f"[[channels]]\nsensitivity_n_per_v = {float(s)!r}\n"
                           f"offset_v = {float(o)!r}\n"
                           for s, o in zip(scale, offset, strict=True)))
    _one(rec, tmp_path / "out", method="paper", calibration=str(cal), preset="prototype")
    out = tmp_path / "out" / rec.name
    new = _decoded(out)
    assert set(new["attitude"]) == {"integrate"}  # what the paper's method has
    newtons = (forces["volts"] - offset) * scale
    ref = decoder.decode(load_model("prototype"), newtons, 1000.0, method="paper")
    for key in ("acc", "eps", "quat", "body_rate"):
        np.testing.assert_allclose(new[key], getattr(ref, key), rtol=0, atol=1e-9, err_msg=key)
    facts = reader.info(out)
    meta = facts.metadata["sixaxis.redecode"]
    assert (meta["method"], meta["attitude"], meta["preset"]) == ("paper", "integrate",
                                                                  "prototype")
    assert meta["calibration_path"] == str(cal.resolve())
    assert meta["calibration_sha256"] == hashlib.sha256(cal.read_bytes()).hexdigest()
    assert facts.attachments[rd.CALIBRATION_ATTACHMENT] == cal.read_bytes()
    assert facts.calibration_text == reader.info(rec).calibration_text  # the acquisition's


def test_rerun_skips_what_is_done_and_redoes_other_options(rec: Path, tmp_path: Path) -> None:
    src = _copies(rec, tmp_path / "in", 1)[0]
    out = tmp_path / "out"
    _one(src, out, attitude="integrate")
    target = out / src.name
    before = target.stat().st_mtime_ns
    [again] = rd.run_local([src], out, rd.check_options(rd.Options(attitude="integrate")))
    assert again["status"] == "skipped" and target.stat().st_mtime_ns == before
    _one(src, out, attitude="fused")  # other options: redone, in place
    assert reader.info(target).metadata["sixaxis.redecode"]["attitude"] == "fused"
    assert set(_decoded(target)["attitude"]) == {"fused"}
    # an output that is complete but of another source file state is redone too
    os.utime(src, ns=(before, before))
    [third] = rd.run_local([src], out, rd.check_options(rd.Options(attitude="fused")))
    assert third["status"] == "done"
    # a file of that name that redecode did not write is never overwritten
    other = tmp_path / "other"
    other.mkdir()
    shutil.copy(rec, other / src.name)
    [res] = rd.run_local([src], other, rd.Options())
    assert res["status"] == "error" and "not an output of sixaxis redecode" in res["error"]
    _same_bytes(other / src.name, rec)


class _Crash(BaseException):
    """Stands in for a crash (or Ctrl-C) in the middle of writing a file."""


def test_a_crash_mid_file_leaves_no_file_under_the_final_name(
        rec: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    src = _copies(rec, tmp_path / "in", 1)[0]
    out = tmp_path / "out"
    _one(src, out, attitude="integrate")  # an earlier output, of other options
    target = out / src.name
    earlier = target.read_bytes()
    calls = {"n": 0}
    real_add = rd.Writer.add_message

    def crashing(self: Any, *args: Any, **kwargs: Any) -> None:
        calls["n"] += 1
        if calls["n"] == 300:
            raise _Crash
        real_add(self, *args, **kwargs)

    monkeypatch.setattr(rd.Writer, "add_message", crashing)
    with pytest.raises(_Crash):
        rd.run_local([src], out, rd.check_options(rd.Options(attitude="fused")), jobs=1)
    assert target.read_bytes() == earlier  # the complete earlier file, untouched
    assert not rd.partial_path(target).exists()
    monkeypatch.undo()
    [res] = rd.run_local([src], out, rd.check_options(rd.Options(attitude="fused")), jobs=1)
    assert res["status"] == "done" and reader.is_complete(target)
    assert reader.info(target).metadata["sixaxis.redecode"]["attitude"] == "fused"


def _children(pid: int) -> list[int]:
    try:
        return [int(x) for x in Path(f"/proc/{pid}/task/{pid}/children").read_text().split()]
    except OSError:
        return []


def _workers(pid: int) -> list[int]:
    """The pool's worker processes: the children of the command's forkserver."""
    out = []
    for c in _children(pid):
        try:
            if b"forkserver" in Path(f"/proc/{c}/cmdline").read_bytes():
                out += _children(c)
        except OSError:
            pass
    return out


def _start(cmd: list[str]) -> subprocess.Popen[str]:
    # its own process group, with the default Ctrl-C action (a background job ignores it)
    return subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, start_new_session=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))


def _when_writing(proc: subprocess.Popen[str], out: Path) -> bool:
    """Wait until a partial output exists (a file in the middle of being written)."""
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and proc.poll() is None:
        if any(p.name.endswith(rd.PARTIAL_SUFFIX) for p in out.glob("*")):
            return True
        time.sleep(0.002)
    return False


def _check_finals(out: Path, sources: list[Path]) -> list[Path]:
    finals = sorted(out.glob("*.mcap"))
    assert len(finals) < len(sources)  # interrupted mid-way
    for p in finals:
        assert reader.is_complete(p)  # whatever has the final name is complete
        assert reader.info(p).metadata["sixaxis.redecode"]["attitude"] == "integrate"
    return finals


def test_interrupted_or_killed_runs_leave_only_complete_files_and_a_rerun_finishes(
        rec: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """The command over a folder with 2 worker processes: Ctrl-C mid-file, then its workers
    killed with SIGKILL mid-file, then a rerun."""
    sources = _copies(rec, tmp_path / "in", 5)
    out = tmp_path / "out"
    args = ["redecode", str(tmp_path / "in"), "-o", str(out), "--attitude", "integrate", "-q"]
    cmd = [sys.executable, "-m", "sixaxis.cli", *args, "-j", "2"]
    # Ctrl-C: the command stops its workers at once and removes their partial files
    proc = _start(cmd)
    assert _when_writing(proc, out), proc.communicate()
    os.killpg(proc.pid, signal.SIGINT)
    _, stderr = proc.communicate(timeout=60)
    assert proc.returncode == 130, stderr
    assert stderr.strip().endswith("interrupted: finished files are complete; rerun to do "
                                   "the rest") and "Traceback" not in stderr
    assert not list(out.glob("*" + rd.PARTIAL_SUFFIX))
    _check_finals(out, sources)
    # kill -9 of the workers: the files they had are failed, one line each
    proc = _start(cmd)
    killed = []
    if _when_writing(proc, out):
        for pid in _workers(proc.pid):  # (a fork does not change /proc/PID/cmdline)
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)
                killed.append(pid)
    stdout, stderr = proc.communicate(timeout=120)
    assert killed, f"no partial file seen: {proc.returncode} {stdout} {stderr}"
    assert proc.returncode == 1, stderr
    assert "worker process died" in stderr and "Traceback" not in stderr
    finals = _check_finals(out, sources)
    # the rerun (here in this process, one file at a time) does what is left
    assert cli.main([*args, "-j", "1"]) == 0
    assert (f"{len(sources) - len(finals)} re-decoded, {len(finals)} up to date"
            in capsys.readouterr().out)
    assert sorted(p.name for p in out.iterdir()) == sorted(p.name for p in sources)
    reference = tmp_path / "reference"
    _one(sources[0], reference, attitude="integrate")
    want = _records(reference / sources[0].name)["messages"]
    for p in sources:  # the same messages as an uninterrupted run
        assert _records(out / p.name)["messages"] == want


def test_dask_local_cluster_gives_the_same_files(rec: Path, tmp_path: Path) -> None:
    distributed = pytest.importorskip("distributed")
    sources = _copies(rec, tmp_path / "in", 2)
    opts = rd.check_options(rd.Options(attitude="integrate"))
    local = rd.run_local(sources, tmp_path / "local", opts, jobs=1)
    with distributed.LocalCluster(n_workers=1, threads_per_worker=2, processes=False,
                                  dashboard_address=None) as cluster:
        results = rd.run_dask(sources, tmp_path / "dask", opts, cluster.scheduler_address)
        assert sorted(r["status"] for r in results) == ["done", "done"]
        again = rd.run_dask(sources, tmp_path / "dask", opts, cluster.scheduler_address)
        assert [r["status"] for r in again] == ["skipped", "skipped"]
    assert {r["status"] for r in local} == {"done"}
    for p in sources:  # byte for byte: nothing in a file depends on where or when it ran
        _same_bytes(tmp_path / "dask" / p.name, tmp_path / "local" / p.name)
    with pytest.raises(rd.RedecodeError, match=r"^--dask tcp://127\.0\.0\.1:\d+: cannot "
                       "reach the scheduler"):
        rd.run_dask(sources, tmp_path / "none", opts, f"tcp://127.0.0.1:{free_port()}",
                    timeout_s=1.0)


def _cli(capsys: pytest.CaptureFixture[str], *args: str) -> tuple[int, str]:
    code = cli.main(["redecode", *args, "-q"])
    err = capsys.readouterr().err
    lines = [x for x in err.splitlines() if x.startswith("sixaxis redecode:")]
    assert "Traceback" not in err
    return code, "\n".join(lines)


def _without_forces(rec: Path, dest: Path) -> Path:
    """A recording of the same run with no raw/forces messages (acquisition not recorded)."""
    facts = reader.info(rec)
    with Recorder(dest, config_text=facts.config_text,
                  calibration_text=facts.calibration_text) as r:
        for raw in reader.iter_raw(rec, topics=["raw/imu", "status"]):
            r.write(raw.topic, raw.payload, raw.log_time_ns, raw.publish_time_ns, raw.sequence)
        path = r.current_path
    assert path is not None
    return path


def test_bad_input_gets_one_line_errors(rec: Path, tmp_path: Path,
                                        capsys: pytest.CaptureFixture[str]) -> None:
    out = str(tmp_path / "out")
    code, err = _cli(capsys, str(rec), "-o", out, "--method", "euler")
    assert code == 2 and err == ("sixaxis redecode: --method 'euler': unknown decoding method "
                                 "(known: magnus4, paper, default)")
    code, err = _cli(capsys, str(rec), "-o", out, "--preset", "nope")
    assert code == 2 and "--preset 'nope': unknown sensor preset (known: paper-sim" in err
    code, err = _cli(capsys, str(rec), "-o", out, "--attitude", "fused", "--method", "paper")
    assert code == 2 and "--attitude fused needs --method magnus4" in err
    bad_cal = tmp_path / "bad.toml"
    bad_cal.write_text("[[channels]]\nsensitivity_n_per_v = 0\n")
    code, err = _cli(capsys, str(rec), "-o", out, "--calibration", str(bad_cal))
    assert code == 2 and err.count("\n") == 0 and f"--calibration {bad_cal}: channels" in err
    code, err = _cli(capsys, str(tmp_path / "absent.mcap"), "-o", out)
    assert code == 2 and "absent.mcap: no such file or folder" in err
    # per file: the others still run, each failure one line naming the file and the cause
    files = tmp_path / "in"
    files.mkdir()
    data = rec.read_bytes()
    (files / "cut.mcap").write_bytes(data[: len(data) // 2])
    (files / "text.mcap").write_text("not a recording\n")
    _without_forces(rec, files / "noforces")
    shutil.copy(rec, files / "good.mcap")
    for p in (files / "noforces").glob("*.mcap"):
        p.rename(files / "noforces.mcap")
    code, err = _cli(capsys, str(files), "-o", out, "-j", "1", "--attitude", "integrate")
    lines = err.splitlines()
    assert code == 1 and len(lines) == 3, err
    assert (f"sixaxis redecode: error: {files / 'cut.mcap'}: truncated recording (no footer); "
            f"run `sixaxis recover {files / 'cut.mcap'}` first") in lines
    assert any("noforces.mcap: no raw/forces topic" in x for x in lines)
    assert any("text.mcap: not an MCAP file" in x for x in lines)
    assert sorted(p.name for p in Path(out).iterdir()) == ["good.mcap"]


def test_the_python_example_of_the_docs_runs(rec: Path, tmp_path: Path,
                                             capsys: pytest.CaptureFixture[str]) -> None:
    text = (ROOT / "docs" / "redecode.md").read_text()
    [code] = re.findall(r"```python\n(.*?)```", text, re.S)
    exec(code, {"IN": str(rec), "OUT": tmp_path / "out"})
    assert f"{tmp_path / 'out' / rec.name}: " in capsys.readouterr().out
    assert set(_decoded(tmp_path / "out" / rec.name)["attitude"]) == {"integrate"}
