"""`sixaxis foxglove`: the live bridge, against a live daemon, with a real WebSocket client.

The client speaks the Foxglove WebSocket protocol itself (the `websockets` package and
the subprotocol the foxglove-sdk server accepts): it reads the advertisements,
subscribes, and decodes the binary message-data frames against the advertised schemas.
"""

from __future__ import annotations

import base64
import json
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import foxglove
import numpy as np
import pytest
from foxglove_schemas import SchemaDecoder
from mcap.reader import make_reader
from ports import free_port, free_ports
from websockets.sync.client import ClientConnection, connect

from config import daemon
from config.daemon import ConfigError
from sixaxis.cli import main
from viz.bridge import Bridge, BridgeSettings
from viz.channels import FoxgloveChannels
from wire import bus
from wire.messages import DecodedBlock, Header

SUBPROTOCOL = "foxglove.sdk.v1"  # what the foxglove-sdk 0.30 server accepts
OP_MESSAGE_DATA = 0x01


class FoxgloveClient:
    """A minimal Foxglove WebSocket client: advertisements, subscriptions, message data."""

    def __init__(self, url: str, timeout_s: float = 180.0) -> None:
        deadline = time.monotonic() + timeout_s
        while True:  # the daemon starts (and may compile its kernels) first
            try:
                # entered like `with connect(...)` (websockets 17 warns otherwise)
                self.ws: ClientConnection = connect(url, subprotocols=[SUBPROTOCOL],
                                                    open_timeout=5).__enter__()
                break
            except (OSError, TimeoutError):
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.5)
        assert self.ws.subprotocol == SUBPROTOCOL
        self.server_info: dict[str, Any] = {}
        self.channels: dict[int, dict[str, Any]] = {}  # id -> advertised channel
        self.decoders: dict[int, SchemaDecoder] = {}
        self.subs: dict[int, int] = {}  # subscription id -> channel id
        self.frames: dict[str, list[tuple[int, bytes]]] = {}  # topic -> (log time, payload)
        self.statuses: list[dict[str, Any]] = []

    def topic_ids(self) -> dict[str, int]:
        return {c["topic"]: cid for cid, c in self.channels.items()}

    def _decoder(self, c: dict[str, Any]) -> SchemaDecoder:
        data = c["schema"].encode()
        if c.get("schemaEncoding") == "protobuf":
            data = base64.b64decode(c["schema"])  # binary schemas travel as base64
        return SchemaDecoder(c["schemaName"], c["schemaEncoding"], data)

    def subscribe(self, topic: str) -> None:
        cid = self.topic_ids()[topic]
        sid = len(self.subs) + 1
        self.subs[sid] = cid
        self.ws.send(json.dumps({"op": "subscribe",
                                 "subscriptions": [{"id": sid, "channelId": cid}]}))

    def pump(self, seconds: float, until: Any = None) -> None:
        """Read frames for up to `seconds` (or until `until()` is true)."""
        end = time.monotonic() + seconds
        while time.monotonic() < end and not (until is not None and until()):
            try:
                frame = self.ws.recv(timeout=max(0.01, end - time.monotonic()))
            except TimeoutError:
                return
            if isinstance(frame, str):
                msg = json.loads(frame)
                if msg["op"] == "serverInfo":
                    self.server_info = msg
                elif msg["op"] == "advertise":
                    for c in msg["channels"]:
                        self.channels[c["id"]] = c
                        self.decoders[c["id"]] = self._decoder(c)
                elif msg["op"] == "status":
                    self.statuses.append(msg)
                continue
            if frame[0] != OP_MESSAGE_DATA:
                continue
            # kept raw and decoded afterwards: a client this slow would lose messages
            # (the server drops a slow client's oldest data)
            sid, log_time = struct.unpack_from("<IQ", frame, 1)
            topic = self.channels[self.subs[sid]]["topic"]
            self.frames.setdefault(topic, []).append((log_time, bytes(frame[13:])))

    def received(self, topic: str) -> list[tuple[int, dict[str, Any]]]:
        """The messages of `topic`, decoded and validated against the advertised schema."""
        decoder = self.decoders[self.topic_ids()[topic]]
        return [(t, decoder.decode(p)) for t, p in self.frames.get(topic, [])]

    def close(self) -> None:
        self.ws.close()


def _daemon_config(folder: Path, fx_port: int, extra: str = "") -> Path:
    p1, p2 = free_ports(2)
    cfg = folder / "daemon.toml"
    cfg.write_text(
        '[acquire]\ndaq = "sim://paper-table1?rate=1000&ac=false&noise=0.0002"\n'
        f'imu = "sim://paper-table1?rate=200"\nendpoint = "tcp://127.0.0.1:{p1}"\n'
        f'[decoder]\nendpoint = "tcp://127.0.0.1:{p2}"\n'
        "imu_wait_ms = 3000.0\nimu_gap_ms = 6000.0\n"
        "[recorder]\nenabled = false\n"
        f'[service]\nstate_dir = "{folder / "state"}"\n'
        f"[foxglove]\nenabled = true\nport = {fx_port}\n{extra}")
    return cfg


def test_live_daemon_serves_every_channel_per_sample(tmp_path: Path) -> None:
    port = free_port()
    cfg = _daemon_config(tmp_path, port)
    proc = subprocess.Popen([sys.executable, "-m", "sixaxis.cli", "run", "--config", str(cfg),
                             "--duration", "120", "--quiet"], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        client = FoxgloveClient(f"ws://127.0.0.1:{port}")
        want = {"/decoded", "/forces", "/imu", "/tf", "/tf_static", "/status", "/error"}
        client.pump(120, until=lambda: want <= set(client.topic_ids()))
        assert want <= set(client.topic_ids()), client.topic_ids()
        assert client.server_info["name"] == "sixaxis"
        for topic in sorted(want):
            client.subscribe(topic)
        client.pump(30, until=lambda: len(client.frames.get("/decoded", [])) >= 1500
                    and len(client.frames.get("/status", [])) >= 1)
    finally:
        proc.terminate()
        out, err = proc.communicate(timeout=60)
    client.close()
    assert not [s for s in client.statuses if s.get("level", 0) >= 2], client.statuses
    ids = client.topic_ids()
    decoded_ch = client.channels[ids["/decoded"]]
    assert (decoded_ch["encoding"], decoded_ch["schemaEncoding"]) == ("json", "jsonschema")
    assert client.channels[ids["/tf"]]["schemaName"] == "foxglove.FrameTransform"
    assert client.channels[ids["/status"]]["schemaName"] == "foxglove.Log"
    meta = decoded_ch["metadata"]
    assert (meta["sample_rate_hz"], meta["rate_hz"], meta["decimation"]) == ("1000", "1000", "1")
    # per sample at 1 kHz: consecutive indices, sample times 1 ms apart
    for topic in want:  # every message of every channel decodes against its schema
        assert client.received(topic), topic
    dec = client.received("/decoded")
    samples = np.array([m["sample"] for _, m in dec])
    assert len(dec) >= 1500 and np.all(np.diff(samples) == 1)
    times = np.array([t for t, _ in dec])
    assert np.allclose(np.diff(times), 1e6, atol=2e3)
    quat = np.array([[m["quat"][k] for k in "xyzw"] for _, m in dec])
    assert np.allclose(np.linalg.norm(quat, axis=1), 1.0, atol=1e-9)
    # the decoded motion is the paper's (the live error against the simulated truth)
    err_pct = np.array([[m["acc_pct"][a] for a in "xyz"] for _, m in client.received("/error")])
    assert err_pct.size and float(np.median(err_pct)) < 5.0
    # the attitude as FrameTransforms: the same quaternion at the same sample time
    by_time = {t: m for t, m in dec}
    tf = [(t, m) for t, m in client.received("/tf") if t in by_time]
    assert len(tf) > 100
    for t, m in tf[:50]:
        assert (m["parent_frame_id"], m["child_frame_id"]) == ("ground", "pedestal")
        assert [m["rotation"][k] for k in "xyzw"] == pytest.approx(
            [by_time[t]["quat"][k] for k in "xyzw"], abs=1e-12)
    imu = client.received("/imu")
    assert imu and all(abs(m["acc"]["x"]) < 200 for _, m in imu)
    assert {m["name"] for _, m in client.received("/status")} & {"acquire", "decoder"}
    assert "Foxglove on ws://127.0.0.1:" in out, out
    assert proc.returncode == 0, err  # the bridge stopped cleanly with the others


class _SlowChannels(FoxgloveChannels):
    """A converter slower than the bus (as with a saturated WebSocket): 20 ms a block."""

    def publish(self, msg: Any) -> int:
        time.sleep(0.02)
        return super().publish(msg)


def test_a_slow_converter_never_holds_the_bus_reader_back() -> None:
    endpoint = f"tcp://127.0.0.1:{free_port()}"
    pub = bus.Publisher(endpoint)
    settings = BridgeSettings(endpoints=[endpoint], port=0, queue_blocks=16)
    bridge = Bridge(settings)
    bridge.channels = _SlowChannels(bridge.context, max_rate_hz=1000.0, skip_unwatched=False)
    stop = threading.Event()
    ready = threading.Event()
    runner = threading.Thread(target=bridge.run, args=(stop,),
                              kwargs={"notify": lambda s: ready.set() if s == "READY=1" else None})
    runner.start()
    try:
        assert ready.wait(10)
        assert pub.wait_for_subscribers(1, timeout=10)
        n, block = 300, 100
        for k in range(n):  # 300 blocks in ~1.5 s; converting them takes 6 s
            pub.publish(DecodedBlock(
                header=Header(seq=0, first_sample=k * block, rate_hz=1000.0,
                              utc_ns=time.time_ns(), mono_ns=time.monotonic_ns()),
                acc=np.zeros((block, 3)), eps=np.zeros((block, 3)),
                quat=np.tile([0.0, 0.0, 0.0, 1.0], (block, 1)), body_rate=np.zeros((block, 3)),
                residuals=np.zeros((block, 6)), flags=np.zeros(block, np.uint32)))
            time.sleep(0.005)
        deadline = time.monotonic() + 10
        while bridge.received < n and time.monotonic() < deadline:
            time.sleep(0.05)
    finally:
        stop.set()
        runner.join(15)
        pub.close()
    assert not runner.is_alive()
    # every bus message was read, none lost on the bus; the converter's queue dropped the
    # oldest blocks instead, and says so
    assert bridge.received == n and bridge.missed == 0
    assert bridge.queue.dropped > 0
    assert f"{bridge.queue.dropped} blocks dropped" in bridge.status_line()


def test_decimation_above_max_rate_keeps_every_kth_sample_across_blocks(tmp_path: Path) -> None:
    ctx = foxglove.Context()
    out = tmp_path / "d.mcap"
    writer = foxglove.open_mcap(out, context=ctx)
    channels = FoxgloveChannels(ctx, max_rate_hz=1000.0)
    block, t0 = 37, time.time_ns()  # blocks that do not line up with the factor
    for k in range(20):
        first = 3 + k * block
        channels.publish(DecodedBlock(
            header=Header(seq=k, first_sample=first, rate_hz=5000.0,
                          utc_ns=t0 + round(first * 2e5), mono_ns=0),
            acc=np.arange(first, first + block, dtype=float)[:, None] * np.ones(3),
            eps=np.zeros((block, 3)), quat=np.tile([0.0, 0.0, 0.0, 1.0], (block, 1)),
            body_rate=np.zeros((block, 3)), residuals=np.zeros((block, 6)),
            flags=np.zeros(block, np.uint32)))
    writer.close()
    with open(out, "rb") as f:
        mcap = make_reader(f, validate_crcs=True)
        msgs = [(m.log_time, json.loads(m.data), c.metadata)
                for _, c, m in mcap.iter_messages(topics=["/decoded"])]
    samples = [m["sample"] for _, m, _ in msgs]
    assert samples == list(range(5, 3 + 20 * block, 5))
    assert all(m["acc"]["x"] == m["sample"] for _, m, _ in msgs)  # the kept sample's values
    assert np.allclose(np.diff([t for t, _, _ in msgs]), 1e6, atol=1)  # 1 kHz apart
    meta = msgs[0][2]
    assert (meta["sample_rate_hz"], meta["rate_hz"], meta["decimation"]) == ("5000", "1000", "5")


@pytest.fixture
def own_signals() -> Iterator[None]:
    """`sixaxis foxglove` run in-process sets SIGTERM/SIGINT handlers: give pytest its own
    back afterwards."""
    saved = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    yield
    for s, handler in saved.items():
        signal.signal(s, handler)


@pytest.mark.usefixtures("own_signals")
def test_a_remote_address_must_be_asked_for(tmp_path: Path,
                                            capsys: pytest.CaptureFixture[str]) -> None:
    p = tmp_path / "remote.toml"
    p.write_text('[foxglove]\nhost = "0.0.0.0"\nport = 70000\nmax_rate_hz = 0\n')
    with pytest.raises(ConfigError) as e:
        daemon.load(p)
    problems = "\n".join(e.value.problems)
    assert "foxglove.host: expected a loopback address" in problems and "'0.0.0.0'" in problems
    assert "foxglove.port: expected a port number in [0, 65535], got 70000" in problems
    assert "foxglove.max_rate_hz" in problems
    p.write_text('[foxglove]\nhost = "0.0.0.0"\nallow_remote = true\n')
    assert daemon.load(p).foxglove.allow_remote
    # the command line refuses it too, before anything is served
    code = main(["foxglove", "--host", "0.0.0.0", "--duration", "1"])
    err = capsys.readouterr().err
    assert code == 2 and "foxglove.host: expected a loopback address" in err
    assert "Traceback" not in err


@pytest.mark.usefixtures("own_signals")
def test_a_port_in_use_is_one_line(capsys: pytest.CaptureFixture[str]) -> None:
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        code = main(["foxglove", "--port", str(port), "--duration", "1"])
    err = capsys.readouterr().err.strip()
    assert code == 1 and f"cannot serve Foxglove on 127.0.0.1:{port}:" in err
    assert "in use" in err and len(err.splitlines()) == 1


def test_a_client_that_stopped_reading_cannot_keep_the_bridge_from_stopping() -> None:
    endpoint = f"tcp://127.0.0.1:{free_port()}"
    bridge = Bridge(BridgeSettings(endpoints=[endpoint], port=0))
    stop = threading.Event()
    runner = threading.Thread(target=bridge.run, args=(stop,))
    runner.start()
    # max_queue=1: the client reads one frame ahead, then TCP pushes back on the server
    ws = connect(f"ws://127.0.0.1:{bridge.port}", subprotocols=[SUBPROTOCOL],
                 max_queue=1).__enter__()
    try:
        json.loads(ws.recv(timeout=5))  # serverInfo
        channel = foxglove.Channel("/bulk", schema={"type": "object"}, context=bridge.context)
        advertised: list[dict[str, Any]] = []
        while not any(c["topic"] == "/bulk" for c in advertised):
            msg = json.loads(ws.recv(timeout=5))
            advertised += msg.get("channels", [])
        cid = next(c["id"] for c in advertised if c["topic"] == "/bulk")
        ws.send(json.dumps({"op": "subscribe", "subscriptions": [{"id": 1, "channelId": cid}]}))
        time.sleep(0.5)
        payload = json.dumps({"x": "a" * 4000}).encode()
        for _ in range(20_000):  # 80 MB the client never reads
            channel.log(payload)
        t0 = time.monotonic()
        stop.set()
        runner.join(15)
        assert not runner.is_alive() and time.monotonic() - t0 < 10
    finally:
        stop.set()
        ws.close_socket()
