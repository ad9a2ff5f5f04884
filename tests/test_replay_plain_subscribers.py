"""`sixaxis replay` and plain ZeroMQ SUB clients (pyzmq + cbor2 only, no sixaxis code in
the client): they are counted by --wait-subscribers, and at --speed 0 a client that
connected before the replay started gets every sample, even when it reads slowly."""

from __future__ import annotations

import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import cbor2
import pytest
import zmq

from recording import synth
from recording.writer import Recorder
from wire import codec

BLOCKS = 3000  # force blocks of 100 samples: far more messages than both queues hold
N = 100


@pytest.fixture(scope="module")
def recording(tmp_path_factory: pytest.TempPathFactory) -> Path:
    rec = Recorder(tmp_path_factory.mktemp("plain"))
    t = 10**18
    for i in range(BLOCKS):
        m = synth.force_block(i * N, N)
        m.header.seq = i
        t += 1000
        rec.write(m.TOPIC, codec.encode(m), t, m.header.utc_ns, i)
    rec.close()
    return rec.files[0]


def _endpoint() -> str:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp://127.0.0.1:{s.getsockname()[1]}"


@pytest.fixture
def ctx() -> Iterator[zmq.Context[zmq.Socket[bytes]]]:
    c: zmq.Context[zmq.Socket[bytes]] = zmq.Context()
    yield c
    c.destroy(linger=0)


def _plain_sub(ctx: zmq.Context[zmq.Socket[bytes]], ep: str) -> zmq.Socket[bytes]:
    s = ctx.socket(zmq.SUB)
    s.setsockopt(zmq.SUBSCRIBE, b"")  # one subscription, as most clients do
    s.connect(ep)
    return s


def _replay(recording: Path, ep: str, *extra: str) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [sys.executable, "-m", "sixaxis.cli", "replay", str(recording), "--endpoint", ep,
         "--speed", "0", *extra],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _read_until_end(sock: zmq.Socket[bytes]) -> tuple[list[int], list[int]]:
    """(seqs, first_sample) of the raw/forces messages up to the replay's final status."""
    seqs: list[int] = []
    firsts: list[int] = []
    while True:
        assert sock.poll(60_000), f"stalled after {len(seqs)} force blocks"
        topic, payload = sock.recv_multipart()
        doc = cbor2.loads(payload)
        if topic == b"raw/forces":
            seqs.append(doc["header"]["seq"])
            firsts.append(doc["header"]["first_sample"])
        elif topic == b"status" and doc["text"].startswith("acquisition ended"):
            return seqs, firsts


def _stop(proc: subprocess.Popen[str]) -> str:
    if proc.poll() is None:
        proc.terminate()
    try:
        _, err = proc.communicate(timeout=60)
    except subprocess.TimeoutExpired:
        proc.kill()
        _, err = proc.communicate()
    return err


def test_a_slow_plain_subscriber_connected_first_gets_every_sample(
        recording: Path, ctx: zmq.Context[zmq.Socket[bytes]]) -> None:
    ep = _endpoint()
    sock = _plain_sub(ctx, ep)  # connects (and retries) before anything is bound
    proc = _replay(recording, ep, "--wait-subscribers", "1")
    try:
        # Read nothing for a while: the replay fills the queues and must wait, not drop.
        assert sock.poll(60_000)
        time.sleep(2.0)
        seqs, firsts = _read_until_end(sock)
    finally:
        err = _stop(proc)
        sock.close(linger=0)
    assert seqs == list(range(BLOCKS)), err
    assert firsts == list(range(0, BLOCKS * N, N))
    assert proc.returncode == 0, err
    assert f"raw/forces: {BLOCKS * N} samples" in err


def test_two_plain_subscribers_are_both_counted(
        recording: Path, ctx: zmq.Context[zmq.Socket[bytes]]) -> None:
    ep = _endpoint()
    first = _plain_sub(ctx, ep)
    proc = _replay(recording, ep, "--wait-subscribers", "2", "--wait-timeout", "120")
    second = None
    try:
        # The replay must still be waiting for the second client: nothing arrives.
        assert not first.poll(1500)
        assert proc.poll() is None
        second = _plain_sub(ctx, ep)
        # Both read at once: a lossless replay goes at the pace of the slower one.
        seqs: dict[zmq.Socket[bytes], list[int]] = {first: [], second: []}
        done: set[zmq.Socket[bytes]] = set()
        poller = zmq.Poller()
        for sock in seqs:
            poller.register(sock, zmq.POLLIN)
        while len(done) < 2:
            ready = dict(poller.poll(60_000))
            assert ready, f"stalled: {[len(v) for v in seqs.values()]}"
            for sock in ready:
                topic, payload = sock.recv_multipart()
                doc = cbor2.loads(payload)
                if topic == b"raw/forces":
                    seqs[sock].append(doc["header"]["seq"])
                elif topic == b"status" and doc["text"].startswith("acquisition ended"):
                    done.add(sock)
        assert seqs[first] == seqs[second] == list(range(BLOCKS))
    finally:
        err = _stop(proc)
        first.close(linger=0)
        if second is not None:
            second.close(linger=0)
    assert proc.returncode == 0, err


def test_too_few_plain_subscribers_times_out(
        recording: Path, ctx: zmq.Context[zmq.Socket[bytes]]) -> None:
    ep = _endpoint()
    sock = _plain_sub(ctx, ep)
    proc = _replay(recording, ep, "--wait-subscribers", "2", "--wait-timeout", "2")
    try:
        err = proc.communicate(timeout=120)[1]
    finally:
        _stop(proc)
        sock.close(linger=0)
    assert proc.returncode == 1
    assert "fewer than 2 subscribers" in err


def test_publisher_counts_plain_and_marked_subscribers(
        ctx: zmq.Context[zmq.Socket[bytes]]) -> None:
    from wire import bus

    with bus.Publisher("tcp://127.0.0.1:*") as pub:
        plain = _plain_sub(ctx, pub.endpoint)
        try:
            assert pub.wait_for_subscribers(1, timeout=20, plain=True)
            assert pub.subscribers == 0 and pub.ready_subscribers == 1
            with bus.Subscriber(pub.endpoint, topics=["raw/forces", "status"]):
                assert pub.wait_for_subscribers(2, timeout=20, plain=True)
                assert pub.subscribers == 1 and pub.ready_subscribers == 2
        finally:
            plain.close(linger=0)
        deadline = time.monotonic() + 20
        # the two counts are updated by separate events (disconnect, unsubscribe): wait for both
        while (pub.peers or pub.ready_subscribers) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert pub.peers == 0 and pub.ready_subscribers == 0
