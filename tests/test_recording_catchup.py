"""Lose nothing: `sixaxis record` killed with SIGKILL at random moments catches up.

A publisher (a thread of this test, real ZeroMQ on 127.0.0.1, backlog on port + 1000)
publishes force blocks, IMU blocks and a status stream in real time; a real `sixaxis
record` process is killed with SIGKILL at random moments and started again; at the
end every sample of every topic must be in the recordings exactly once.
"""

from __future__ import annotations

import random
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest

from recording import reader, synth
from wire import bus, codec
from wire.messages import TOPIC_FORCES, TOPIC_GAP, TOPIC_IMU, TOPIC_STATUS, Gap, Status, now_ns


def free_port_pair() -> int:
    """A port p with p and p + 1000 free (the PUB socket and its backlog)."""
    for _ in range(200):
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            p = int(s.getsockname()[1])
        if p + 1000 > 65535:
            continue
        try:
            with socket.socket() as s2:
                s2.bind(("127.0.0.1", p + 1000))
        except OSError:
            continue
        return p
    raise RuntimeError("no free port pair")


@dataclass
class Feed:
    """Publishes in real time from its own thread (ZeroMQ sockets stay in that thread)."""

    endpoint: str
    rate_hz: float
    block_s: float = 0.05
    source: str = "sim://test"
    forces: int = 0  # samples published
    imu: int = 0
    status: int = 0  # messages published
    stop: threading.Event = field(default_factory=threading.Event)
    # set: publish nothing more but keep the socket and its backlog open (until `stop`)
    pause: threading.Event = field(default_factory=threading.Event)
    paused: threading.Event = field(default_factory=threading.Event)
    ready: threading.Event = field(default_factory=threading.Event)
    error: list[BaseException] = field(default_factory=list)

    def start(self) -> threading.Thread:
        t = threading.Thread(target=self._run, daemon=True)
        t.start()
        assert self.ready.wait(20), self.error
        return t

    def _run(self) -> None:
        try:
            with bus.Publisher(self.endpoint, backlog_s=30) as pub:
                self.ready.set()
                n = max(1, round(self.rate_hz * self.block_s))
                imu_n = 10
                t0 = time.monotonic()
                k = 0
                while not self.stop.is_set():
                    if self.pause.is_set():
                        self.paused.set()
                        self.stop.wait(0.05)
                        continue
                    block = synth.force_block(self.forces, n, rate_hz=self.rate_hz)
                    block.header.source = self.source
                    pub.publish(block)
                    self.forces += n
                    if k % 2 == 0:  # 200 Hz IMU in 10-sample blocks
                        imu = synth.imu_block(self.imu, imu_n, rate_hz=200.0)
                        imu.header.source = self.source
                        pub.publish(imu)
                        self.imu += imu_n
                    if k % 10 == 0:
                        utc, mono = now_ns()
                        from wire.messages import Header

                        pub.publish(Status(Header(0, -1, 0.0, utc, mono, "feed"), "info",
                                           "acquire", f"block {k}"))
                        self.status += 1
                    k += 1
                    delay = t0 + k * self.block_s - time.monotonic()
                    if delay > 0:
                        time.sleep(delay)
        except BaseException as exc:  # reported by the test
            self.error.append(exc)
            self.ready.set()


def start_recorder(tmp: Path, endpoint: str, log_name: str) -> subprocess.Popen[bytes]:
    return subprocess.Popen(
        [sys.executable, "-m", "sixaxis.cli", "record", "--endpoint", endpoint,
         "--dir", str(tmp / "rec"), "--status-endpoint", "", "--flush-seconds", "1"],
        stdout=subprocess.DEVNULL, stderr=(tmp / log_name).open("w"))


def logs(tmp: Path) -> str:
    return "\n".join(p.read_text()[-3000:] for p in sorted(tmp.glob("rec*.log")))


def recorded_forces(folder: Path) -> np.ndarray:
    """The force sample indices on disk so far (flushed chunks, files still open too)."""
    try:
        idx = [td.sample_index for p in sorted(folder.glob("*.mcap"))
               for td in reader.load(p, topics=[TOPIC_FORCES], allow_truncated=True).values()]
    except Exception:  # a file being salvaged in place right now: read it next time
        idx = []
    return np.concatenate(idx) if idx else np.zeros(0, dtype=np.int64)


def wait_until(what: str, done: Callable[[], bool], timeout: float = 120.0,
               required: bool = True) -> None:
    """Poll `done` (a condition, not a clock: a loaded machine is slower) until true;
    not `required`: go on after the timeout (the assertions that follow say what failed)."""
    deadline = time.monotonic() + timeout
    while not done():
        if time.monotonic() > deadline:
            assert not required, f"{what}: not within {timeout:g} s"
            return
        time.sleep(0.2)


def logged(tmp: Path, log_name: str, text: str) -> bool:
    path = tmp / log_name
    return path.exists() and text in path.read_text()


def read_all(folder: Path) -> dict[str, list[reader.TopicData]]:
    out: dict[str, list[reader.TopicData]] = {}
    for p in sorted(folder.glob("*.mcap")):
        for topic, td in reader.load(p, allow_truncated=True).items():
            out.setdefault(topic, []).append(td)
    return out


@pytest.fixture
def procs() -> Iterator[list[subprocess.Popen[bytes]]]:
    started: list[subprocess.Popen[bytes]] = []
    yield started
    for p in started:  # stopped even when an assertion failed
        if p.poll() is None:
            p.kill()
            p.wait(10)


@pytest.mark.parametrize(("rate_hz", "seed"), [(1000.0, 1), (1000.0, 2), (20000.0, 3),
                                               (20000.0, 4)])
def test_sigkill_at_random_moments_loses_nothing(
        tmp_path: Path, procs: list[subprocess.Popen[bytes]], rate_hz: float, seed: int) -> None:
    rng = random.Random(seed)
    endpoint = f"tcp://127.0.0.1:{free_port_pair()}"
    feed = Feed(endpoint, rate_hz)
    thread = feed.start()
    try:
        for i in range(3):  # two SIGKILLs at random moments, then a clean stop
            proc = start_recorder(tmp_path, endpoint, f"rec{i}.log")
            procs.append(proc)
            if i == 2:
                break
            # From "still importing" to "a few flushes in"; then down for a while.
            time.sleep(rng.uniform(0.3, 4.0))
            proc.send_signal(signal.SIGKILL)
            proc.wait(10)
            time.sleep(rng.uniform(0.0, 2.0))
        # the last recorder catches up, then records live: samples published after its
        # catch-up reach the disk
        wait_until("the last recorder's catch-up", lambda: logged(tmp_path, "rec2.log",
                                                                  "caught up"))
        live = feed.forces
        rec = tmp_path / "rec"
        wait_until("live samples on disk", lambda: recorded_forces(rec).max(initial=-1) >= live)
        feed.pause.set()  # nothing more published; the backlog stays up
        assert feed.paused.wait(10)
        wait_until("every published sample on disk",
                   lambda: recorded_forces(rec).size >= feed.forces, timeout=60, required=False)
        procs[-1].send_signal(signal.SIGTERM)
        procs[-1].wait(30)
    finally:
        feed.stop.set()
        thread.join(10)
    assert not feed.error, feed.error
    assert procs[-1].returncode == 0, logs(tmp_path)

    data = read_all(tmp_path / "rec")
    for topic, total in ((TOPIC_FORCES, feed.forces), (TOPIC_IMU, feed.imu)):
        idx = np.concatenate([td.sample_index for td in data[topic]])
        assert idx.size == total and np.array_equal(np.sort(idx), np.arange(total)), (
            f"{topic}: {idx.size} of {total} samples, {total - np.unique(idx).size} missing, "
            f"{idx.size - np.unique(idx).size} twice\n{logs(tmp_path)}")
    seqs = sorted(int(m.header.seq) for td in data[TOPIC_STATUS] for m in td.messages
                  if isinstance(m, Status) and m.header.source == "feed")
    assert seqs == list(range(feed.status)), logs(tmp_path)
    assert TOPIC_GAP not in data, [m for td in data[TOPIC_GAP] for m in td.messages]
    files = sorted((tmp_path / "rec").glob("*.mcap"))
    assert all(reader.is_complete(p) for p in files)  # salvaged in place, then closed
    assert "caught up" in logs(tmp_path)


@pytest.mark.parametrize("producer_gap", [False, True])
def test_a_killed_publisher_leaves_a_gap_record(
        tmp_path: Path, procs: list[subprocess.Popen[bytes]], producer_gap: bool) -> None:
    """Recorder down, publisher killed with unsent messages, both restarted: a gap record.

    With `producer_gap`, the new publisher marks the samples it skipped itself (as a
    restarted `sixaxis acquire` does): the recorder's record covers only the rest.
    """
    endpoint = f"tcp://127.0.0.1:{free_port_pair()}"
    script = tmp_path / "feed.py"
    script.write_text(
        "import sys, time\n"
        "from recording import synth\n"
        "from wire import bus\n"
        "from wire.messages import Gap, Header, now_ns\n"
        "first, ep, skipped = int(sys.argv[1]), sys.argv[2], int(sys.argv[3])\n"
        "pub = bus.Publisher(ep, backlog_s=30)\n"
        "if skipped:\n"
        "    utc, mono = now_ns()\n"
        "    pub.publish(Gap(Header(0, first, 1000.0, utc, mono, 'daq'), 'raw/forces', "
        "skipped, 'acquisition restarted'))\n"
        "i = 0\n"
        "while True:\n"
        "    b = synth.force_block(first + 50 * i, 50, rate_hz=1000.0)\n"
        "    b.header.source = 'daq'\n"
        "    pub.publish(b)\n"
        "    print(first + 50 * (i + 1), flush=True)\n"  # samples published so far
        "    i += 1\n"
        "    time.sleep(0.05)\n")

    def feed(first: int, skipped: int) -> subprocess.Popen[str]:
        p = subprocess.Popen([sys.executable, str(script), str(first), endpoint, str(skipped)],
                             stdout=subprocess.PIPE, text=True, cwd=Path(__file__).parents[1])
        procs.append(p)  # type: ignore[arg-type]
        return p

    folder = tmp_path / "rec"
    pub1 = feed(0, 0)
    rec = start_recorder(tmp_path, endpoint, "rec0.log")
    procs.append(rec)
    # recording: ~2 s of samples flushed to disk (what the salvage keeps) ...
    wait_until("the first recorder's samples on disk",
               lambda: recorded_forces(folder).size >= 2000)
    rec.send_signal(signal.SIGKILL)  # ... when the recorder goes down ...
    rec.wait(10)
    time.sleep(1.0)  # ... for a while, the publisher going on unseen ...
    pub1.send_signal(signal.SIGKILL)  # ... and dies: its backlog with it
    pub1.wait(10)
    assert pub1.stdout is not None
    published = [int(x) for x in pub1.stdout.read().split()]
    end1 = published[-1]
    # A DAQ whose sample counter goes on (a restarted device driver, a replay offset).
    pub2 = feed(end1 + 500, 500 if producer_gap else 0)
    assert pub2.stdout is not None
    first2 = int(pub2.stdout.readline())  # it publishes
    rec = start_recorder(tmp_path, endpoint, "rec1.log")
    procs.append(rec)
    # the new recorder caught up from the new publisher's backlog and records it live
    wait_until("the second recorder's catch-up", lambda: logged(tmp_path, "rec1.log",
                                                                "caught up"))
    live = first2 + 1000
    wait_until("live samples of the new publisher on disk",
               lambda: recorded_forces(folder).max(initial=-1) >= live)
    pub2.kill()
    pub2.wait(10)
    rec.send_signal(signal.SIGTERM)
    rec.wait(30)
    assert rec.returncode == 0, logs(tmp_path)
    data = read_all(tmp_path / "rec")
    gaps = [m for td in data.get(TOPIC_GAP, []) for m in td.messages if isinstance(m, Gap)]
    ours = [g for g in gaps if g.header.source == "recorder"]
    theirs = [g for g in gaps if g.header.source != "recorder"]
    assert len(ours) == 1 and len(theirs) == (1 if producer_gap else 0), logs(tmp_path)
    g = ours[0]
    idx = np.concatenate([td.sample_index for td in data[TOPIC_FORCES]])
    assert np.unique(idx).size == idx.size  # nothing twice
    recorded_before = idx[idx < end1 + 500]
    last = int(recorded_before.max()) + 1
    assert np.array_equal(np.sort(recorded_before), np.arange(last))
    assert g.stream == TOPIC_FORCES and "publisher restarted" in g.reason
    # The hole runs from the last sample the first recorder got on disk to the second
    # publisher's first sample: what the first publisher published unseen (lost with
    # it), plus the 500 samples its successor skipped.
    if producer_gap:  # those 500 are the producer's record; ours ends where it starts
        assert theirs[0].lost == 500 and theirs[0].header.first_sample == end1 + 500
        assert g.header.first_sample == end1 and g.lost == end1 - last > 0
    else:
        assert g.header.first_sample == end1 + 500 and g.lost == end1 + 500 - last
    assert sum(x.lost for x in gaps) == end1 + 500 - last  # every lost sample, once
    assert "gap in raw/forces" in logs(tmp_path)
    assert "salvaged the truncated recording" in logs(tmp_path)  # the first recorder's file
    assert all(reader.is_complete(p) for p in (tmp_path / "rec").glob("*.mcap"))


def test_backlog_exceeded_is_a_counted_gap_on_file_and_status(tmp_path: Path) -> None:
    """In-process: a recorder stopped longer than backlog_s gets an explicit, counted gap."""
    from recording.catchup import CatchUp, prepare
    from recording.service import RecorderService
    from recording.writer import Recorder

    endpoint = f"tcp://127.0.0.1:{free_port_pair()}"
    with bus.Publisher(endpoint, backlog_s=0.6) as pub:
        n = 0

        def publish(k: int) -> None:
            nonlocal n
            for _ in range(k):
                b = synth.force_block(n, 100, rate_hz=1000.0)
                b.header.source = "daq"
                pub.publish(b)
                n += 100
                time.sleep(0.1)

        rec = Recorder(tmp_path / "rec")
        cu = CatchUp(rec, [endpoint])
        publish(5)
        cu.start()  # all 5 from the backlog: a recorder started after the publisher
        cu.close()
        rec.close()
        assert cu.counters["caught_up"] == 5
        publish(20)  # the recorder is down for 2 s; the backlog holds the last ~0.6 s
        durable = prepare(tmp_path / "rec")
        assert durable.streams[(TOPIC_FORCES, "daq")].seq == 4
        rec2 = Recorder(tmp_path / "rec")
        sub = bus.Subscriber(endpoint)
        cu2 = CatchUp(rec2, [endpoint], durable)
        service = RecorderService(rec2, sub, None, status_period_s=0.2, catchup=cu2)
        stop = threading.Event()
        t = threading.Thread(target=service.run, args=(stop,))
        t.start()
        try:
            assert pub.wait_for_subscribers(1, timeout=10)
            publish(5)
            time.sleep(0.6)
        finally:
            stop.set()
            t.join(20)
            cu2.close()
            sub.close()
    data = read_all(tmp_path / "rec")
    gaps = [m for td in data[TOPIC_GAP] for m in td.messages]
    assert len(gaps) == 1
    g = gaps[0]
    idx = np.sort(np.concatenate([td.sample_index for td in data[TOPIC_FORCES]]))
    assert np.unique(idx).size == idx.size
    missing = np.setdiff1d(np.arange(n), idx)
    # Exactly the samples that are not in the files, as one hole right before first_sample.
    assert g.lost == missing.size > 0 and g.header.first_sample == missing[-1] + 1
    assert missing[0] == 500 and np.array_equal(missing, np.arange(500, 500 + missing.size))
    assert "backlog exceeded" in g.reason
    assert cu2.counters["gaps"] == 1 and cu2.counters["lost_samples"] == g.lost
    statuses = [m for td in data[TOPIC_STATUS] for m in td.messages
                if isinstance(m, Status) and m.component == "recorder"]
    assert any("gap in raw/forces" in s.text and s.level == "warning" for s in statuses)
    assert statuses[-1].counters["gaps"] == 1
    assert statuses[-1].counters["lost_samples"] == g.lost


def _run_service(service: object, stop: threading.Event) -> threading.Thread:
    t = threading.Thread(target=service.run, args=(stop,))  # type: ignore[attr-defined]
    t.start()
    return t


def test_live_drops_at_the_high_water_mark_are_filled_from_the_backlog(tmp_path: Path) -> None:
    from recording.catchup import CatchUp
    from recording.service import RecorderService
    from recording.writer import Recorder

    endpoint = f"tcp://127.0.0.1:{free_port_pair()}"
    with bus.Publisher(endpoint, sndhwm=5) as pub:
        rec = Recorder(tmp_path / "rec")
        sub = bus.Subscriber(endpoint, rcvhwm=5)
        cu = CatchUp(rec, [endpoint])
        service = RecorderService(rec, sub, None, catchup=cu)
        assert pub.wait_for_subscribers(1, timeout=10)
        for i in range(300):  # far faster than the recorder reads with queues of 5
            b = synth.force_block(i * 10, 10)
            b.header.source = "daq"
            pub.publish(b)
        stop = threading.Event()
        t = _run_service(service, stop)
        try:
            deadline = time.monotonic() + 30
            while time.monotonic() < deadline and rec.counters.received < 300:
                time.sleep(0.1)
            # The publisher sends one more: the recorder sees the jump and fills it.
            b = synth.force_block(3000, 10)
            b.header.source = "daq"
            pub.publish(b)
            time.sleep(1.0)
        finally:
            stop.set()
            t.join(20)
            cu.close()
            sub.close()
    idx = np.concatenate([td.sample_index for td in read_all(tmp_path / "rec")[TOPIC_FORCES]])
    assert np.array_equal(idx, np.arange(3010))
    assert cu.counters["gaps"] == 0 and cu.counters["caught_up"] > 0


def test_seq_numbered_per_topic_across_sources_is_no_hole(tmp_path: Path) -> None:
    """Today's per-topic numbering: one source's seqs jump; the backlog says nothing is lost."""
    from recording.catchup import CatchUp
    from recording.writer import Recorder

    endpoint = f"tcp://127.0.0.1:{free_port_pair()}"
    with bus.Publisher(endpoint) as pub:
        rec = Recorder(tmp_path / "rec")
        cu = CatchUp(rec, [endpoint])
        sub = bus.Subscriber(endpoint)
        assert pub.wait_for_subscribers(1, timeout=10)
        from wire.messages import Header

        for i in range(10):
            utc, mono = now_ns()
            pub.publish(Status(Header(0, -1, 0.0, utc, mono, "a" if i % 3 else "b"), "info",
                               "acquire", str(i)))
        got = 0
        while got < 10 and (rx := sub.recv(timeout=5)) is not None:
            assert rx.message is not None
            cu.admit(rx.topic, rx.payload, rx.message)
            got += 1
        cu.close()
        sub.close()
        rec.close()
    assert got == 10
    assert cu.counters["lost_messages"] == 0 and cu.counters["gaps"] == 0
    assert cu.counters["duplicates"] == 0
    statuses = read_all(tmp_path / "rec")[TOPIC_STATUS][0].messages
    assert sorted(int(s.text) for s in statuses) == list(range(10))


def test_prepare_leaves_a_live_recorders_file_alone_and_salvages_a_dead_ones(
        tmp_path: Path) -> None:
    from recording.catchup import prepare
    from recording.writer import Recorder

    other = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        rec = Recorder(tmp_path / "rec", extra_metadata={"pid": str(other.pid)})
        for i in range(5):
            rec.write(TOPIC_FORCES, codec.encode(synth.force_block(i * 10, 10)), None, None, i)
        rec.flush()  # flushed chunks, no footer: what a killed (or running) recorder leaves
        path = rec.current_path
        assert path is not None and not reader.is_complete(path)
        d = prepare(tmp_path / "rec")
        assert d.skipped == [path] and not d.salvaged and not reader.is_complete(path)
    finally:
        other.kill()
        other.wait(10)
    d = prepare(tmp_path / "rec")
    assert [r.output for r in d.salvaged] == [path] and reader.is_complete(path)
    st = d.streams[(TOPIC_FORCES, synth.SOURCE)]
    assert st.end_sample == 50  # the last block read back: samples 40..49
    assert sorted(p.name for p in (tmp_path / "rec").iterdir()) == [path.name]  # no litter


def test_backlog_config_keys() -> None:
    from config.daemon import ConfigError, from_dict

    cfg = from_dict({"bus": {"backlog_s": 10, "backlog_mb": 64}})
    assert cfg.bus.backlog_s == 10.0 and cfg.bus.backlog_mb == 64.0
    assert "backlog_s = 10.0" in cfg.to_toml()
    with pytest.raises(ConfigError, match=r"bus\.backlog_s"):
        from_dict({"bus": {"backlog_s": -1}})
