"""Issue 10, "Survive every fault and say so": one test per fault of the fault report.

Real `sixaxis run` processes on free ports of 127.0.0.1 with files under tmp_path;
every process a test starts is stopped at teardown, even when an assertion fails.
Timeouts are generous (a loaded 2-core machine); nothing asserts tight timing.
"""

from __future__ import annotations

import json
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from liverun import Run, start_run
from ports import free_ports

from config.daemon import DaemonConfig
from recording import reader
from recording.catchup import RECORDER_SOURCE
from sixaxis.supervisor import Child, Supervisor


def _config(tmp: Path, daq: str, imu: str = "sim://paper-table1?rate=200") -> Path:
    p1, p2, p3 = free_ports(3)
    path = tmp / "daemon.toml"
    path.write_text(
        "[acquire]\n"
        f'daq = "{daq}"\n'
        f'imu = "{imu}"\n'
        f'endpoint = "tcp://127.0.0.1:{p1}"\n'
        "[decoder]\n"
        f'endpoint = "tcp://127.0.0.1:{p2}"\n'
        "[recorder]\n"
        f'directory = "{tmp / "rec"}"\n'
        f'status_endpoint = "tcp://127.0.0.1:{p3}"\n'
        "[service]\n"
        f'state_dir = "{tmp / "state"}"\n'
    )
    return path


@pytest.fixture
def runs() -> Iterator[list[Run]]:
    made: list[Run] = []
    yield made
    for r in made:
        r.kill()


def _start(cfg: Path, *args: str) -> Run:
    return start_run(cfg, "--quiet", *args)


def _kill(pid: int) -> None:
    try:
        import os

        os.kill(pid, signal.SIGKILL)
    except ProcessLookupError:
        pass


def _load_all(directory: Path, topics: list[str]) -> dict[str, list[reader.TopicData]]:
    out: dict[str, list[reader.TopicData]] = {}
    for p in sorted(directory.glob("*.mcap")):
        for topic, d in reader.load(p, topics=topics, allow_truncated=True).items():
            out.setdefault(topic, []).append(d)
    return out


# --- acquire killed ------------------------------------------------------------------

@pytest.fixture(scope="module")
def killed_acquire(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[Path, Run, int]]:
    """One run (1 kHz) whose acquisition is SIGKILLed once after ~2 s of data, stopped
    (SIGTERM) once the restarted one has published ~2 s more."""
    tmp = tmp_path_factory.mktemp("killed-acquire")
    cfg = _config(tmp, "sim://paper-table1?rate=1000&ac=false&noise=0&block_ms=50")
    run = start_run(cfg)  # with live lines: their sample counts say how far it got
    try:
        pid = run.pid_of("acquire")
        run.wait_samples("raw", 2000)
        _kill(pid)
        at_kill = run.counts()[0]
        run.pid_of("acquire", after=1)  # restarted
        run.wait_samples("raw", at_kill + 2000)  # and acquiring again for ~2 s
        run.proc.send_signal(signal.SIGTERM)
        code = run.finish()
        yield tmp, run, code
    finally:
        run.kill()


def test_acquire_killed_continues_index_and_marks_gap(
        killed_acquire: tuple[Path, Run, int]) -> None:
    tmp, run, _ = killed_acquire
    data = _load_all(tmp / "rec", ["raw/forces", "raw/imu", "gap"])
    idx = np.concatenate([d.sample_index for d in data["raw/forces"]])
    assert idx.size > 3000, run.out
    assert np.unique(idx).size == idx.size, "an index was reused after the restart"
    assert np.all(np.diff(idx) > 0), "indices must keep increasing"
    holes = np.flatnonzero(np.diff(idx) > 1)
    assert holes.size == 1, holes  # exactly the restart
    before, after = int(idx[holes[0]]), int(idx[holes[0] + 1])
    missing = after - before - 1
    gaps = [g for d in data["gap"] for g in d.messages if g.stream == "raw/forces"]
    # The restarted acquisition announces what it did not acquire. A block the killed
    # process had handed to ZeroMQ but not yet sent is announced by the recorder instead
    # (recording/catchup.py), when the kill lands on one: together, every missing sample
    # is announced exactly once.
    producer = [g for g in gaps if g.header.source != RECORDER_SOURCE]
    assert len(producer) == 1, gaps
    assert producer[0].header.first_sample == after and "restarted" in producer[0].reason
    assert sum(g.lost for g in gaps) == missing, gaps
    # the wall-clock time lost: at least the supervisor's 1 s restart delay
    assert 1000 <= missing < 30000
    # the IMU stream continues as well, with its own gap record
    imu = np.concatenate([d.sample_index for d in data["raw/imu"]])
    assert np.unique(imu).size == imu.size and np.all(np.diff(imu) > 0)
    assert any(g.stream == "raw/imu" for d in data["gap"] for g in d.messages)
    # The simulator went on where the wall clock says: the volts after the restart are
    # those of an uninterrupted simulated stream at the same index (noise 0, DC coupled).
    from daq.sim import SimForceSource

    ref = SimForceSource("sim://paper-table1?rate=1000&ac=false&noise=0&block_ms=50"
                         "&realtime=false")
    ref.start()
    from wire.messages import ForceBlock

    blocks: list[ForceBlock] = []
    while sum(b.volts.shape[0] for b in blocks) < after + 50:
        ev = ref.read(0.0)
        assert isinstance(ev, ForceBlock)
        blocks.append(ev)
    expected = np.concatenate([b.volts for b in blocks])[after:after + 50]
    volts = np.concatenate([d["volts"] for d in data["raw/forces"]])
    got = volts[holes[0] + 1:holes[0] + 51]
    np.testing.assert_allclose(got, expected, rtol=0, atol=1e-9)


def test_self_check_problem_makes_run_exit_nonzero(
        killed_acquire: tuple[Path, Run, int]) -> None:
    tmp, run, code = killed_acquire
    print(run.out)  # the figures, with pytest -s
    assert code == 3, "".join(run.err[-20:])
    m = re.search(r"raw/forces: (\d+) samples, indices 0\.\.(\d+): (\d+) missing, 0 "
                  r"duplicated, 0 out of order; ([0-9.]+) s without samples", run.out)
    assert m, run.out
    gap = [g for d in _load_all(tmp / "rec", ["gap"]).get("gap", []) for g in d.messages
           if g.stream == "raw/forces"]
    assert int(m.group(3)) == sum(g.lost for g in gap)  # exactly what the gap records say
    assert "self-check: PROBLEMS" in run.out and "samples missing" in run.out
    assert "exit code 3" in "".join(run.err) and "raw/forces" in "".join(run.err)


# --- a child that dies now and then --------------------------------------------------

DIES_SOON = r"""
import sys, time
from sixaxis import sdnotify
sdnotify.notify("READY=1")
time.sleep(float(sys.argv[1]))
sys.exit(4)
"""




def test_child_dying_six_times_far_apart_is_restarted_every_time(
        supervisors: list[Supervisor]) -> None:
    # "far apart" scaled down: each death is alone in a 0.2 s window (burst 3)
    sup = Supervisor([Child("decode", [sys.executable, "-c", DIES_SOON, "0.4"])],
                     restart_burst=3, restart_interval_s=0.2, restart_delay_s=0.05)
    supervisors.append(sup)
    assert sup.start()
    stop = threading.Event()
    deadline = time.monotonic() + 60
    while sup.children[0].restarts < 7 and time.monotonic() < deadline and not sup.failed:
        sup.run(stop, duration_s=0.5)
    assert sup.failed is None
    assert sup.children[0].restarts >= 7 and len(sup.children[0].exit_codes) >= 7
    sup.stop()


def test_child_dying_in_a_burst_ends_the_run(supervisors: list[Supervisor]) -> None:
    sup = Supervisor([Child("decode", [sys.executable, "-c", DIES_SOON, "0.3"])],
                     restart_burst=3, restart_interval_s=60.0, restart_delay_s=0.05)
    supervisors.append(sup)
    sup.start()
    assert not sup.run(threading.Event(), duration_s=60)
    assert sup.failed is not None and "3 times within 60 s" in sup.failed
    sup.stop()


# --- SIGTERM at 200 kHz --------------------------------------------------------------

def test_sigterm_at_200khz_stops_within_timeout_and_recording_has_footer(
        tmp_path: Path, runs: list[Run]) -> None:
    cfg = _config(tmp_path, "sim://paper-table1?rate=200000&ac=false&noise=0&block_ms=100")
    run = _start(cfg)
    runs.append(run)
    run.pid_of("acquire")
    run.wait_for(r"acquiring from")
    time.sleep(2.5)
    t0 = time.monotonic()
    run.proc.send_signal(signal.SIGTERM)
    # the units' TimeoutStopSec (15 s) per service, stopped one after the other
    run.wait_for(r"record stopped in", timeout=3 * 15.0 + 10)
    stop_s = time.monotonic() - t0
    code = run.finish()
    log = "".join(run.err)
    assert "did not stop" not in log and "killing it" not in log, log[-3000:]
    for name in ("acquire", "decode", "record"):
        m = re.search(rf"{name} stopped in ([0-9.]+) s \(code 0\)", log)
        assert m and float(m.group(1)) < 15.0, log[-3000:]
    assert stop_s < 45.0
    files = sorted((tmp_path / "rec").glob("*.mcap"))
    assert files
    from mcap.reader import make_reader

    for p in files:
        assert reader.is_complete(p), p
        with open(p, "rb") as f:
            summary = make_reader(f, validate_crcs=True).get_summary()
        assert summary is not None and summary.statistics is not None
        assert summary.statistics.message_count > 0
    print(f"SIGTERM at 200 kHz: stopped in {stop_s:.1f} s; exit code {code}")


# --- recorder killed, disk full ------------------------------------------------------

def test_recorder_killed_loses_nothing(
        tmp_path: Path, runs: list[Run]) -> None:
    """SIGKILL of the recorder: the restarted one salvages the truncated file in place and
    catches up from the publishers' backlogs (issue 9): nothing missing, nothing twice."""
    cfg = _config(tmp_path, "sim://paper-table1?rate=1000&ac=false&noise=0&block_ms=50")
    run = start_run(cfg)
    runs.append(run)
    pid = run.pid_of("record")
    run.wait_samples("raw", 2500)  # data flowing for ~2.5 s
    run.wait_for(r"caught up \d+ messages from")  # the first recorder's start-up catch-up
    caught = run.count(r"caught up \d+ messages from")
    _kill(pid)
    run.pid_of("record", after=1)
    run.wait_for(r"caught up \d+ messages from", times=caught + 1)  # the new recorder's
    run.proc.send_signal(signal.SIGTERM)
    code = run.finish()
    print(run.out)
    assert code == 0, run.out
    # the killed recorder's file was repaired in place: every file is complete
    assert "TRUNCATED" not in run.out and run.out.count("complete, CRCs valid") >= 2, run.out
    m = re.search(r"raw/forces: (\d+) samples, indices (\d+)\.\.(\d+): (\d+) missing", run.out)
    assert m, run.out
    data = _load_all(tmp_path / "rec", ["raw/forces"])
    idx = np.concatenate([d.sample_index for d in data["raw/forces"]])
    state = json.loads((tmp_path / "state" / "acquire-state.json").read_text())
    last = state["streams"]["raw/forces"]["next_index"] - 1
    assert int(m.group(4)) == 0 and idx.size == np.unique(idx).size == last + 1


def _closed_stream_config(tmp_path: Path, next_index: int) -> DaemonConfig:
    """A configuration whose acquisition state file says the run's force stream (1 kHz,
    from index 0) ended before `next_index`: what the self-check expects to find."""
    cfg = DaemonConfig()
    cfg.acquire.daq, cfg.acquire.imu = "nidaqmx://Dev1/ai0:11", ""
    cfg.service.state_dir = str(tmp_path / "state")
    (tmp_path / "state").mkdir()
    (tmp_path / "state" / "acquire-state.json").write_text(json.dumps({
        "format": 1, "open": False, "streams": {"raw/forces": {
            "url": cfg.acquire.daq, "rate_hz": 1000.0, "t0_utc_ns": 0, "t0_mono_ns": 0,
            "next_index": next_index, "checkpoint": {}}}}))
    return cfg


def test_self_check_counts_a_truncated_file_through_the_salvage_reader(
        tmp_path: Path) -> None:
    """A file cut in the middle (a crash nobody repaired) is read by the salvage reader:
    the self-check names it TRUNCATED and counts exactly the samples it lost."""
    import io

    from recording import synth
    from recording.writer import Recorder
    from sixaxis.selfcheck import report_recording
    from wire import codec

    rec = Recorder(tmp_path / "rec", flush_seconds=0.0)
    for i in range(100):  # 10 000 samples
        rec.write("raw/forces", codec.encode(synth.force_block(i * 100, 100)))
    rec.close()
    (path,) = (tmp_path / "rec").glob("*.mcap")
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])  # the crash: no summary, no footer
    cfg = _closed_stream_config(tmp_path, next_index=10000)
    out = io.StringIO()
    problems = report_recording(tmp_path / "rec", since_ns=0, cfg=cfg, out=out)
    text = out.getvalue()
    print(text)
    assert "TRUNCATED" in text and "1 truncated recording file" in text, text
    m = re.search(r"raw/forces: (\d+) samples, indices \d+\.\.\d+: (\d+) missing", text)
    assert m, text
    found = _load_all(tmp_path / "rec", ["raw/forces"])
    n = int(np.unique(np.concatenate([d.sample_index for d in found["raw/forces"]])).size)
    assert 0 < n < 10000 and int(m.group(1)) == n and int(m.group(2)) == 10000 - n, text
    assert problems, text


def test_disk_full_self_check_counts_the_lost_data(tmp_path: Path) -> None:
    import errno
    import os

    from recording import synth
    from recording.writer import Recorder
    from sixaxis.selfcheck import report_recording
    from wire import codec

    full = threading.Event()

    class FullDisk:
        def __init__(self, f: object) -> None:
            self._f = f

        def write(self, data: bytes) -> int:
            if full.is_set():
                raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
            return self._f.write(data)  # type: ignore[attr-defined]

        def __getattr__(self, name: str) -> object:
            return getattr(self._f, name)

    rec = Recorder(tmp_path / "rec", opener=lambda p: FullDisk(open(p, "xb")),  # type: ignore
                   flush_seconds=0.0, retry_min_s=3600, retry_max_s=3600)
    for i in range(100):  # 10 000 samples, the second half on a full disk
        if i == 50:
            full.set()
        rec.write("raw/forces", codec.encode(synth.force_block(i * 100, 100)))
    rec.close()
    cfg = _closed_stream_config(tmp_path, next_index=10000)
    import io

    out = io.StringIO()
    problems = report_recording(tmp_path / "rec", since_ns=0, cfg=cfg, out=out)
    text = out.getvalue()
    print(text)
    m = re.search(r"raw/forces: (\d+) samples, indices \d+\.\.\d+: (\d+) missing", text)
    assert m, text
    assert int(m.group(1)) + int(m.group(2)) == 10000 and int(m.group(2)) >= 5000, text
    assert any("raw/forces" in p and "missing" in p for p in problems), problems


# --- check-config --------------------------------------------------------------------

def test_check_config_rejects_what_run_rejects(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text('[sensor]\npreset = "no-such-preset"\n'
                   '[acquire]\ndaq = "sim://nonexistent"\n'
                   'imu = "sim://paper-table1?rate=abc"\n'
                   f'[bus]\ncurve_dir = "{tmp_path / "nokeys"}"\n')
    cmd = [sys.executable, "-m", "sixaxis.cli"]
    proc = subprocess.run([*cmd, "check-config", str(bad)], capture_output=True, text=True,
                          timeout=60)
    assert proc.returncode == 2
    err = proc.stderr
    assert f"{bad}: 4 configuration errors" in err, err
    assert re.search(r"sensor\.preset: .*'no-such-preset'", err)
    assert re.search(r"acquire\.daq: 'sim://nonexistent': unknown scenario 'nonexistent' "
                     r"\(known: .*\).*\(form: sim://", err), err
    assert re.search(r"acquire\.imu: .*rate='abc': expected float \(form: sim://", err), err
    assert re.search(r"bus\.curve_dir: expected a folder made by `sixaxis keygen`", err), err
    nidaq = tmp_path / "nidaq.toml"
    nidaq.write_text('[acquire]\ndaq = "nidaqmx://Dev1/ai0:11?rate=abc"\n')
    proc = subprocess.run([*cmd, "check-config", str(nidaq)], capture_output=True, text=True,
                          timeout=60)
    assert proc.returncode == 2 and "acquire.daq: 'nidaqmx://Dev1/ai0:11?rate=abc': option " \
        "rate='abc': expected float (form: nidaqmx://" in proc.stderr, proc.stderr
    # run rejects the same file the same way, before starting anything
    proc = subprocess.run([*cmd, "run", "--config", str(bad), "--duration", "1"],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and "4 configuration errors" in proc.stderr
    assert "started" not in proc.stderr


# --- IMU status events and seq -------------------------------------------------------

def test_imu_status_events_are_not_counted_as_missed() -> None:
    from sixaxis.acquire import AcquireService
    from wire import bus
    from wire.messages import Header, Status

    class ImuWithEvents:
        url = "serial:///dev/ttyUSB0"

        def __init__(self) -> None:
            self.pending = 0

        def read(self, timeout: float) -> Status | None:
            if not self.pending:
                return None
            self.pending -= 1
            return Status(header=Header(seq=0, first_sample=-1, rate_hz=0.0, utc_ns=0,
                                        mono_ns=0, source=self.url),
                          level="warning", component="imu", text="unplugged")

        def counters(self) -> dict[str, int]:
            return {}

    class Force:
        url = "sim://paper-table1"

        def counters(self) -> dict[str, int]:
            return {}

    cfg = DaemonConfig()
    with bus.Publisher("tcp://127.0.0.1:*") as pub, \
            bus.Subscriber([pub.endpoint], topics=["status"]) as sub:
        assert pub.wait_for_subscribers(1, timeout=10)
        svc = AcquireService(cfg, publisher=pub)
        imu = ImuWithEvents()
        sent = 0
        for i in range(20):  # acquire's own status, interleaved with IMU events
            svc._publish(svc._status(Force(), imu, "running"))  # type: ignore[arg-type]
            imu.pending = i % 3
            sent += 1 + imu.pending
            svc._drain_imu(imu)  # type: ignore[arg-type]
        got: list[bus.Received] = []
        deadline = time.monotonic() + 10
        while len(got) < sent and time.monotonic() < deadline:
            rx = sub.recv(timeout=0.5)
            if rx is not None:
                got.append(rx)
    assert len(got) == sent
    assert sub.missed == 0 and sum(r.missed for r in got) == 0
    sources = {r.message.header.source for r in got if r.message is not None}
    assert sources == {f"acquire:{cfg.acquire.daq}", "imu:serial:///dev/ttyUSB0"}


def test_sd_notify_never_blocks_on_a_full_queue(tmp_path: Path,
                                                monkeypatch: pytest.MonkeyPatch) -> None:
    """The wedge at 200 kHz: a blocking send to a supervisor that is not reading."""
    from sixaxis import sdnotify

    path = tmp_path / "notify.sock"
    with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as server:  # never read
        server.bind(str(path))
        monkeypatch.setenv("NOTIFY_SOCKET", str(path))
        before = sdnotify.dropped
        t0 = time.monotonic()
        sent = sum(sdnotify.notify(f"STATUS={i}") for i in range(2000))
        assert time.monotonic() - t0 < 10.0  # returned: no wait on the full queue
        assert 0 < sent < 2000
        assert sdnotify.dropped - before == 2000 - sent


def test_daq_count_restarting_at_zero_is_offset_onto_the_stream(tmp_path: Path) -> None:
    """A real DAQ's hardware count restarts at 0 with its task: a restarted acquisition
    publishes it on the continued index (the wall clock's, never one already used)."""
    from daq.base import ForceSource
    from sixaxis.acquire import AcquireService
    from sixaxis.streamstate import STATE_FILE, boot_id
    from wire import bus
    from wire.messages import ForceBlock, Gap, Header

    class CountsFromZero(ForceSource):
        url = "nidaqmx://Dev1/ai0:11?rate=1000"
        rate_hz = 1000.0

        def start(self) -> None: ...

        def read(self, timeout: float) -> ForceBlock | None:
            return None

        def close(self) -> None: ...

    def block(first: int) -> ForceBlock:
        utc, mono = time.time_ns(), time.monotonic_ns()
        return ForceBlock(Header(seq=0, first_sample=first, rate_hz=1000.0, utc_ns=utc,
                                 mono_ns=mono, source=CountsFromZero.url),
                          np.zeros((100, 12)), np.ones(12), np.zeros(12),
                          np.zeros((100, 12), bool))

    for ago_s, next_index, expect in ((5.0, 3000, 5000), (1.0, 3000, 3000)):
        state = tmp_path / f"state-{ago_s}"
        state.mkdir()
        now_utc, now_mono = time.time_ns(), time.monotonic_ns()
        (state / STATE_FILE).write_text(json.dumps({
            "format": 1, "boot_id": boot_id(), "open": True, "streams": {"raw/forces": {
                "url": CountsFromZero.url, "rate_hz": 1000.0,
                "t0_utc_ns": now_utc - int(ago_s * 1e9),
                "t0_mono_ns": now_mono - int(ago_s * 1e9),
                "next_index": next_index, "checkpoint": {}}}}))
        cfg = DaemonConfig()
        cfg.service.state_dir = str(state)
        with bus.Publisher("tcp://127.0.0.1:*") as pub, \
                bus.Subscriber([pub.endpoint], topics=["raw/forces", "gap"]) as sub:
            assert pub.wait_for_subscribers(1, timeout=10)
            svc = AcquireService(cfg, publisher=pub)
            svc._continuity(CountsFromZero(), None)
            svc._publish(block(0), "raw/forces")
            svc._publish(block(100), "raw/forces")
            got = [sub.recv(timeout=10) for _ in range(3)]
        msgs = [r.message for r in got if r is not None]
        assert isinstance(msgs[0], Gap) and isinstance(msgs[1], ForceBlock)
        first = msgs[1].header.first_sample
        assert expect <= first < expect + 1000  # loaded machine: the wall clock moved on
        assert msgs[0].lost == first - next_index and msgs[0].header.first_sample == first
        assert isinstance(msgs[2], ForceBlock) and msgs[2].header.first_sample == first + 100
        saved = json.loads((state / STATE_FILE).read_text())["streams"]["raw/forces"]
        assert saved["next_index"] == first + 200 and saved["t0_mono_ns"] == now_mono - int(
            ago_s * 1e9)


def test_state_file_continues_only_an_open_stream_of_this_boot(tmp_path: Path) -> None:
    from sixaxis.streamstate import STATE_FILE, StateFile, StreamState

    st = StateFile(tmp_path)
    assert st.previous == {}
    st.update("raw/forces", StreamState("sim://x", 1000.0, 1, 2, 500, {"index": 500}))
    st.flush()
    again = StateFile(tmp_path)  # as after a kill: the stream is open
    prev = again.resumable("raw/forces", "sim://x")
    assert prev is not None and prev.next_index == 500 and prev.checkpoint == {"index": 500}
    assert again.resumable("raw/forces", "sim://other") is None  # another source
    again.close()  # a clean stop ends the stream
    assert StateFile(tmp_path).previous == {}
    data = json.loads((tmp_path / STATE_FILE).read_text())
    data["open"], data["boot_id"] = True, "another-boot"
    (tmp_path / STATE_FILE).write_text(json.dumps(data))
    assert StateFile(tmp_path).previous == {}  # CLOCK_MONOTONIC of another boot: new stream
