"""The recorder reads messages only as far as their header (`codec.peek`) and writes the
payloads as they came: byte for byte, with the seq / gap accounting unchanged."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import cbor2
import pytest
from mcap.reader import make_reader

from recording import synth
from recording.service import RecorderService
from recording.writer import Recorder
from wire import bus, codec
from wire.messages import TOPIC_DECODED, TOPIC_FORCES, Message

MAKERS: list[Callable[[], Message]] = [
    lambda: synth.force_block(2000, 20_000, rate_hz=200_000.0),  # a 200 kHz block
    lambda: synth.imu_block(40, 20),
    lambda: synth.decoded_block(2000, 500),
    lambda: synth.status("peek"),
    lambda: synth.gap(300, 7),
    lambda: synth.view(2000),
]


@pytest.mark.parametrize("make", MAKERS)
def test_peek_gives_the_header_and_sample_count_of_decode(make: Callable[[], Message]) -> None:
    msg = make()
    msg.header.seq = 41
    msg.header.publish_mono_ns = 123_456
    topic = codec.topic_of(msg)
    data = codec.encode(msg)
    full = codec.decode(topic, data)
    head = codec.peek(topic, data)
    assert head.topic == topic and head.header == full.header
    if topic in codec.PEEK_BLOCK_TOPICS:
        assert head.message is None  # the arrays were not converted
        assert head.samples == len(full.volts if topic == TOPIC_FORCES  # type: ignore[union-attr]
                                   else full.acc)  # type: ignore[union-attr]
    else:
        assert head.message == full or topic == "view"  # view: NaN != NaN
        assert head.samples == (1 if topic == "view" else 0)


def _edit(data: bytes, fn: Callable[[dict[str, Any]], object]) -> bytes:
    doc = cbor2.loads(data)
    fn(doc)
    return bytes(cbor2.dumps(doc))


@pytest.mark.parametrize(
    ("edit", "match"),
    [
        (lambda d: d["header"].update(schema_version=2), "schema version 2"),
        (lambda d: d["header"].pop("utc_ns"), "missing field 'utc_ns'"),
        (lambda d: d["header"].update(seq="1"), "seq"),
        (lambda d: d["header"].update(rate_hz=1000), "rate_hz"),
        (lambda d: d.update(topic="decoded"), "'decoded' message"),
        (lambda d: d["units"].update(volts="mV"), "units"),
        (lambda d: d.pop("header"), "header"),
        (lambda d: d.update(volts=[1.0, 2.0]), "tag 40"),
    ],
)
def test_peek_rejects_a_bad_header_as_decode_does(edit: Callable[[dict[str, Any]], object],
                                                 match: str) -> None:
    data = _edit(codec.encode(synth.force_block(0, 10)), edit)
    with pytest.raises(codec.DecodeError, match=match):
        codec.decode(TOPIC_FORCES, data)
    with pytest.raises(codec.DecodeError, match=match):
        codec.peek(TOPIC_FORCES, data)


def test_peek_rejects_garbage_and_leaves_the_arrays_to_decode() -> None:
    for bad in (b"", b"\xff\xfe", cbor2.dumps([1, 2]), codec.encode(synth.status())[:5]):
        with pytest.raises(codec.DecodeError):
            codec.peek(TOPIC_FORCES, bad)
    with pytest.raises(codec.DecodeError, match="unknown topic"):
        codec.peek("bogus", b"\xa0")
    # The arrays are not read: a wrong dtype tag is decode's to find (documented contract).
    doc = cbor2.loads(codec.encode(synth.decoded_block(0, 4)))
    doc["flags"] = cbor2.CBORTag(40, [[4], cbor2.CBORTag(79, bytes(32))])
    data = bytes(cbor2.dumps(doc))
    with pytest.raises(codec.DecodeError, match="int64 LE"):
        codec.decode(TOPIC_DECODED, data)
    assert codec.peek(TOPIC_DECODED, data).samples == 4


def test_recorder_writes_payloads_byte_for_byte_and_accounts_seqs(tmp_path: Path) -> None:
    pub = bus.Publisher("tcp://127.0.0.1:0", backlog_s=0)
    sub = bus.Subscriber(pub.endpoint)
    rec = Recorder(tmp_path / "rec", compression="none")
    service = RecorderService(rec, sub, None, status_period_s=0.5)
    assert sub.peek  # the service reads headers only
    stop = threading.Event()
    t = threading.Thread(target=service.run, args=(stop,))
    t.start()
    sent: list[tuple[str, bytes, int]] = []  # (topic, payload, header.seq)
    try:
        assert pub.wait_for_subscribers(1, timeout=10)
        for i in range(12):
            for msg in synth.one_of_each(i, n=200):
                pub.publish(msg)  # sets seq and publish_mono_ns: then encode is its bytes
                sent.append((codec.topic_of(msg), codec.encode(msg), msg.header.seq))
            time.sleep(0.005)
        # A jump of 5 in the force stream's seq (5 messages lost upstream), sent as is.
        jump = synth.force_block(12 * 200, 200)
        jump.header.seq = pub.next_seq(TOPIC_FORCES, synth.SOURCE) + 5
        payload = codec.encode(jump)
        pub.send_raw(TOPIC_FORCES, payload, stamp=False)
        sent.append((TOPIC_FORCES, payload, jump.header.seq))
        pub.send_raw(TOPIC_FORCES, b"not cbor")  # rejected: not recorded, counted
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline and rec.counters.received < len(sent):
            time.sleep(0.05)
    finally:
        stop.set()
        t.join(10)
        sub.close()
        pub.close()
    assert service.rejected == 1
    assert service.missed == 5 and sub.gaps[TOPIC_FORCES].events == 1
    got: list[tuple[str, bytes, int]] = []
    with rec.files[0].open("rb") as f:
        for _, channel, m in make_reader(f, validate_crcs=True).iter_messages(
                log_time_order=False):
            if channel.topic == "status" and cbor2.loads(m.data)["component"] == "recorder":
                continue  # the recorder's own status, written beside what it received
            got.append((channel.topic, bytes(m.data), m.sequence))
    by_topic = {t: [(p, s) for tt, p, s in sent if tt == t] for t, _, _ in sent}
    for topic, want in by_topic.items():
        assert [(p, s) for tt, p, s in got if tt == topic] == want, topic
