"""A recorder that catches up: what is durable in the folder, the rest from the backlogs.

At start (`prepare`): every truncated recording among the newest files is salvaged in
place (`salvage_in_place`: the `sixaxis recover` rewrite, then an atomic rename over the
original), and the newest files are read back for the last durable message of every
(topic, header.source) stream.

Then `CatchUp` asks each publisher's backlog (`wire.backlog`) for what followed, and
filters the live stream: every message is written once, in seq order per stream
(dedupe on (topic, source, seq)). A seq jump in the live stream (a slow-joiner or HWM
drop) is filled from the backlog too. What cannot be had any more (the backlog was
exceeded, the publisher restarted and took its unsent messages with it, the backlog
does not answer) becomes a `wire.messages.Gap` record on topic "gap" (header.source
"recorder", header.first_sample = the first sample after the hole, `lost` = samples)
and is counted in `counters`.
"""

from __future__ import annotations

import functools
import logging
import os
import socket
import time
from collections import deque
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path

from mcap.reader import make_reader

from recording import reader
from recording.recover import RecoverResult, recover
from recording.writer import RECORDING_METADATA, Recorder
from wire import codec
from wire.backlog import (
    BacklogClient,
    BacklogUnavailable,
    Reply,
    backlog_endpoint_for,
)
from wire.messages import (
    TOPIC_DECODED,
    TOPIC_FORCES,
    TOPIC_GAP,
    TOPIC_IMU,
    TOPIC_VIEW,
    Gap,
    Header,
    Message,
)

log = logging.getLogger(__name__)

StreamKey = tuple[str, str]  # (topic, header.source)
StatusCallback = Callable[[str, str, dict[str, int]], None]
BLOCK_TOPICS = (TOPIC_FORCES, TOPIC_IMU, TOPIC_DECODED)  # holes counted in samples
RECORDER_SOURCE = "recorder"  # header.source of the recorder's own gap records


Live = Message | codec.Head  # a live message, decoded or read as far as its header


def block_len(msg: Live) -> int:
    """Samples in a block message; 1 for a view sample; 0 for the rest."""
    if isinstance(msg, codec.Head):
        return msg.samples if msg.header.first_sample >= 0 else 0
    if msg.header.first_sample < 0:
        return 0
    fields = reader.SAMPLE_FIELDS.get(type(msg))
    if fields:
        return len(getattr(msg, fields[0]))
    return 1 if codec.topic_of(msg) == TOPIC_VIEW else 0


@dataclass
class StreamState:
    """The last message written of one stream."""

    seq: int
    end_sample: int  # first_sample + samples of it (-1: not sampled)
    rate_hz: float
    utc_ns: int  # its header.utc_ns: tells a restarted publisher's messages from old ones

    @classmethod
    def of(cls, msg: Live) -> StreamState:
        h = msg.header
        return cls(h.seq, h.first_sample + block_len(msg) if h.first_sample >= 0 else -1,
                   h.rate_hz, h.utc_ns)


# -- the folder ----------------------------------------------------------------------


def _writer_alive(path: Path) -> bool:
    """True when the file's recorder (metadata hostname + pid) is another live process."""
    try:
        for rec in reader.Salvager(path):
            name = getattr(rec, "name", None)
            if name == RECORDING_METADATA:
                meta: dict[str, str] = dict(rec.metadata)  # type: ignore[union-attr]
                pid = int(meta.get("pid", "0"))
                if meta.get("hostname") != socket.gethostname() or pid in (0, os.getpid()):
                    return False
                try:
                    os.kill(pid, 0)
                except ProcessLookupError:
                    return False
                except PermissionError:
                    return True
                return True
            if type(rec).__name__ == "Message":
                return False  # metadata comes before the first message
    except (OSError, reader.RecordingError):
        return False
    return False


def salvage_in_place(path: Path) -> RecoverResult:
    """Rewrite a truncated recording as a properly closed one under the same name.

    The rewrite (`recording.recover.recover`) goes to `<name>.salvage`, then replaces
    the original atomically: every complete chunk is kept; the incomplete tail was
    unreadable anyway (its messages come back from the publishers' backlogs). The name,
    and so the time order of the folder, stays.
    """
    tmp = path.with_name(path.name + ".salvage")
    try:
        res = recover(path, tmp)
        os.replace(tmp, path)
    except BaseException:
        for litter in (tmp, tmp.with_name(tmp.name + ".part")):  # e.g. the disk is full
            litter.unlink(missing_ok=True)
        raise
    res.output = path
    return res


@dataclass
class Durable:
    """What the folder holds: last message per stream, and what was salvaged."""

    streams: dict[StreamKey, StreamState] = field(default_factory=dict)
    salvaged: list[RecoverResult] = field(default_factory=list)
    skipped: list[Path] = field(default_factory=list)  # truncated, but a live writer's
    files_read: int = 0


def prepare(directory: str | os.PathLike[str], window_s: float = 40.0,
            max_files: int = 4) -> Durable:
    """Salvage truncated recordings among the newest and find each stream's last message.

    Reads the newest files (at most `max_files`) newest first, in reverse log-time
    order, down to `window_s` before the newest message: older messages cannot be asked
    from a backlog anyway, so the scan stays short however big the files are.
    """
    d = Durable()
    folder = Path(directory)
    if not folder.is_dir():
        return d
    files = sorted(folder.glob("sixaxis-*.mcap"), reverse=True)[:max_files]
    cutoff: int | None = None
    for path in files:
        try:
            if not reader.is_complete(path):
                if _writer_alive(path):
                    log.warning("%s is truncated but its recorder is still running: "
                                "not touched", path)
                    d.skipped.append(path)
                    continue
                res = salvage_in_place(path)
                d.salvaged.append(res)
                log.warning("salvaged the truncated recording %s in place: kept %d "
                            "messages of %d chunks (%d bytes of an unfinished chunk were "
                            "unreadable; they are caught up from the backlog)",
                            path, res.messages, res.chunks, res.unreadable_bytes)
            d.files_read += 1
            with open(path, "rb") as f:
                newest_in_file: int | None = None
                for _s, ch, m in make_reader(f, validate_crcs=True).iter_messages(
                        log_time_order=True, reverse=True):
                    if newest_in_file is None:
                        newest_in_file = m.log_time
                        if cutoff is None:
                            cutoff = m.log_time - int(window_s * 1e9)
                    if cutoff is not None and m.log_time < cutoff:
                        break
                    try:
                        msg = codec.decode(ch.topic, m.data)
                    except codec.DecodeError:
                        continue
                    key = (ch.topic, msg.header.source)
                    if key not in d.streams:  # reverse order: the first seen is the last
                        d.streams[key] = StreamState.of(msg)
            if cutoff is not None and newest_in_file is not None and newest_in_file < cutoff:
                break
        except (OSError, reader.RecordingError, ValueError) as exc:
            log.error("cannot read %s for the catch-up: %s", path, exc)
    return d


# -- catching up ---------------------------------------------------------------------


@dataclass
class _Publisher:
    endpoint: str  # the PUB endpoint
    client: BacklogClient
    down_until: float = 0.0  # monotonic: not asked again before (it did not answer)
    instance: str = ""
    started_utc_ns: int = 0


class CatchUp:
    """Joins the durable state, the publishers' backlogs and the live stream.

    `admit` every live message (instead of writing it); `start` once, right after
    subscribing. All writes go through `recorder.write`; status events through
    `on_status` (level, text, counters).
    """

    def __init__(
        self,
        recorder: Recorder,
        endpoints: Iterable[str],
        durable: Durable | None = None,
        *,
        curve: tuple[bytes, bytes, bytes] | None = None,
        timeout_s: float = 3.0,
        retry_s: float = 10.0,
        on_status: StatusCallback | None = None,
    ) -> None:
        self.recorder = recorder
        self.durable = durable or Durable()
        self.state: dict[StreamKey, StreamState] = dict(self.durable.streams)
        self.timeout_s = timeout_s
        self.retry_s = retry_s
        self.on_status = on_status
        self._pubs: list[_Publisher] = []
        for ep in endpoints:
            try:
                bep = backlog_endpoint_for(ep)
            except ValueError as exc:
                log.warning("no backlog to catch up from for %s: %s", ep, exc)
                continue
            self._pubs.append(_Publisher(ep, BacklogClient(bep, curve=curve, timeout=timeout_s)))
        self._owner: dict[StreamKey, _Publisher] = {}
        self._pending: dict[StreamKey, str] = {}  # why a hole not yet closed by a message
        self._seen_gaps: deque[Gap] = deque(maxlen=1000)  # producers' gap records written
        self._gap_seq = 0
        self.gaps: list[Gap] = []
        self.counters: dict[str, int] = {
            "caught_up": 0,  # messages written from a backlog
            "duplicates": 0,  # live messages already written (from the backlog)
            "gaps": 0,  # gap records written
            "lost_samples": 0,  # samples in those gap records
            "lost_messages": 0,  # messages lost for good (any topic)
            "salvaged": len(self.durable.salvaged),
        }

    # -- public ------------------------------------------------------------------------

    def start(self) -> float:
        """Salvage report, then catch up every stream the publishers hold; seconds taken."""
        t0 = time.monotonic()
        for res in self.durable.salvaged:
            self._status("warning", f"salvaged the truncated recording {res.output} in place "
                                    f"(the previous recorder was killed): kept {res.messages} "
                                    f"messages; the unfinished chunk is caught up from the "
                                    f"publishers' backlogs")
        for p in self.durable.skipped:
            self._status("warning", f"{p} is truncated but its recorder is still running")
        before = self.counters["caught_up"]
        for pub in self._pubs:
            reply = self._call(pub, lambda c: c.streams(timeout=self.timeout_s))
            if reply is None:
                continue
            for s in reply.header["streams"]:
                key = (s["topic"], s["source"])
                self._owner.setdefault(key, pub)
                self._reconcile(key, pub, reply, None)
        took = time.monotonic() - t0
        n = self.counters["caught_up"] - before
        text = (f"caught up {n} messages from {len(self._pubs)} publishers' backlogs in "
                f"{took:.2f} s; {self.counters['gaps']} gap records, "
                f"{self.counters['lost_samples']} samples lost for good")
        log.info("%s", text)
        self._status("info" if not self.counters["gaps"] else "warning", text)
        return took

    def admit(self, topic: str, payload: bytes, msg: Live,
              log_time_ns: int | None = None) -> None:
        """One live message: written unless already written; holes before it filled.

        `msg` is the decoded message or its `codec.Head` (`codec.peek`): only the header,
        the sample count and, for a gap record, the message itself are used.
        `log_time_ns`: its receive time (default: now)."""
        key = (topic, msg.header.source)
        st = self.state.get(key)
        seq = msg.header.seq
        if (st is None and seq == 0) or (st is not None and seq == st.seq + 1):
            self._write(key, topic, payload, msg, log_time_ns=log_time_ns)
            return
        if st is not None and seq <= st.seq and msg.header.utc_ns <= st.utc_ns:
            self.counters["duplicates"] += 1  # also fetched from the backlog
            return
        # A hole before it (a jump), a publisher that restarted (seq back, newer data) or
        # a stream first seen after its start: the backlog has what came before.
        pub = self._owner.get(key) or self._find_owner(key)
        answered = pub is not None and self._reconcile(key, pub, None, (seq, msg))
        st = self.state.get(key)
        if st is not None and seq <= st.seq and msg.header.utc_ns <= st.utc_ns:
            self.counters["duplicates"] += 1
            return
        # A hole only if the backlog said so (pending) or could not be asked: a backlog
        # that answered without a gap means nothing is missing (seq numbered per topic,
        # not per source, jumps between one source's messages).
        if st is not None and seq != st.seq + 1 and (not answered or key in self._pending):
            restarted = seq <= st.seq
            reason = self._pending.pop(key, None) or (
                "publisher restarted (its unsent messages are lost)" if restarted
                else "not in the publisher's backlog (unreachable)")
            self._hole(key, st, msg, None if restarted else seq - st.seq - 1, reason, pub)
        self._pending.pop(key, None)
        self._write(key, topic, payload, msg, log_time_ns=log_time_ns)

    def close(self) -> None:
        for p in self._pubs:
            p.client.close()

    # -- internals ---------------------------------------------------------------------

    def _status(self, level: str, text: str) -> None:
        if level != "info":
            log.warning("%s", text)
        if self.on_status is not None:
            try:
                self.on_status(level, text, dict(self.counters))
            except Exception:  # a status failure must never stop the recording
                log.exception("status callback failed")

    def _call(self, pub: _Publisher, fn: Callable[[BacklogClient], Reply]) -> Reply | None:
        now = time.monotonic()
        if now < pub.down_until:
            return None
        try:
            r = fn(pub.client)
        except BacklogUnavailable as exc:
            pub.down_until = now + self.retry_s
            log.warning("%s (not asked again for %g s)", exc, self.retry_s)
            return None
        pub.instance = r.header.get("instance", "")
        pub.started_utc_ns = int(r.header.get("started_utc_ns", 0))
        return r

    def _find_owner(self, key: StreamKey) -> _Publisher | None:
        for pub in self._pubs:
            r = self._call(pub, lambda c: c.since(key[0], key[1], 1 << 62, max_messages=1,
                                                  timeout=self.timeout_s))
            if r is not None and r.header.get("known"):
                self._owner[key] = pub
                return pub
        return None

    def _restarted(self, key: StreamKey, pub: _Publisher, st: StreamState) -> bool | None:
        """Whether `pub` is a newer instance than the one of our last message (None: no answer).

        The backlog still holding our last seq settles it (same message or not); if it
        holds fewer messages it restarted; otherwise its start time decides (beyond a
        margin, as block stamps may precede the publisher's start a little).
        """
        r = self._call(pub, lambda c: c.since(key[0], key[1], st.seq, max_messages=1,
                                              timeout=self.timeout_s))
        if r is None:
            return None
        h = r.header
        if not h.get("known") or h["next"] <= st.seq:
            return bool(h.get("known"))
        if h["seqs"] and h["seqs"][0] == st.seq:
            try:
                return codec.decode(key[0], r.payloads[0]).header.utc_ns != st.utc_ns
            except codec.DecodeError:
                return False
        return pub.started_utc_ns > st.utc_ns + 2_000_000_000

    def _reconcile(self, key: StreamKey, pub: _Publisher, listing: Reply | None,
                   live: tuple[int, Live] | None) -> bool:
        """Write the backlog's messages of `key` after what is written (before `live`).

        False when the backlog did not answer. A hole it reports with nothing after it
        yet is left in `_pending` for the next live message to close.
        """
        topic, source = key
        st = self.state.get(key)
        until = live[0] if live is not None else None
        restarted = False
        start = 0
        if st is not None:
            r = self._restarted(key, pub, st)
            if r is None:
                return False
            restarted = r
            start = 0 if restarted else st.seq + 1
        first = True
        while True:
            rep = self._call(pub, functools.partial(_since, topic, source, start,
                                                    self.timeout_s))
            if rep is None:
                return False
            h = rep.header
            items = list(zip(h["seqs"], rep.payloads, strict=True))
            if until is not None:
                items = [(s, p) for s, p in items if s < until]
            if first and st is not None and (restarted or h["gap"] > 0):
                reason = ("publisher restarted (its unsent messages are lost)" if restarted
                          else f"backlog exceeded ({h['gap']} messages no longer held)")
                if items:
                    try:
                        after = codec.decode(topic, items[0][1])
                        self._hole(key, st, after, None if restarted else int(h["gap"]),
                                   reason, pub)
                    except codec.DecodeError:
                        pass
                else:  # nothing after the hole yet: the next live message closes it
                    self._pending[key] = reason
            first = False
            for _seq, payload in items:
                try:
                    msg = codec.decode(topic, payload)
                except codec.DecodeError:
                    continue
                self._write(key, topic, payload, msg, caught_up=True)
            if not h["more"] or not items or (until is not None and items[-1][0] + 1 >= until):
                break
            start = items[-1][0] + 1
        return True

    def _producer_gaps(self, pub: _Publisher | None, topic: str, lo: int, hi: int) -> int:
        """Samples of `topic` in (lo, hi] that its producers' own gap records already mark.

        A restarted acquisition publishes a Gap for the samples it did not acquire; the
        recorder only adds what is not covered by one (the messages a killed publisher
        never sent), so that no sample is counted lost twice. Gaps seen live, and those
        in the publisher's backlog (a catch-up may reach the block before the gap).
        """
        found: dict[tuple[str, int, int], Gap] = {}
        for g in self._seen_gaps:
            found[(g.header.source, g.header.first_sample, g.lost)] = g
        if pub is not None:
            listing = self._call(pub, lambda c: c.streams(timeout=self.timeout_s))
            for st in listing.header["streams"] if listing is not None else []:
                if st["topic"] != TOPIC_GAP:
                    continue
                r = self._call(pub, functools.partial(_since, TOPIC_GAP, st["source"],
                                                      int(st["first"]), self.timeout_s))
                for payload in r.payloads if r is not None else []:
                    try:
                        m = codec.decode(TOPIC_GAP, payload)
                    except codec.DecodeError:
                        continue
                    if isinstance(m, Gap):
                        found[(m.header.source, m.header.first_sample, m.lost)] = m
        return sum(g.lost for g in found.values()
                   if g.stream == topic and g.header.source != RECORDER_SOURCE
                   and lo < g.header.first_sample <= hi)

    def _hole(self, key: StreamKey, st: StreamState, after: Live, messages: int | None,
              reason: str, pub: _Publisher | None = None) -> None:
        topic, source = key
        h = after.header
        first_after = h.first_sample
        self.counters["lost_messages"] += messages if messages is not None else 0
        if topic not in (*BLOCK_TOPICS, TOPIC_VIEW) or st.end_sample < 0 or h.first_sample < 0:
            if messages:
                log.warning("%s (%s): %d messages lost for good: %s", topic, source, messages,
                            reason)
            return
        if topic == TOPIC_VIEW:
            lost = messages if messages is not None else 0
        elif h.first_sample >= st.end_sample:
            lost = h.first_sample - st.end_sample
            covered = min(lost, self._producer_gaps(pub, topic, st.end_sample, h.first_sample))
            if covered:
                lost -= covered
                first_after -= covered  # our part of the hole ends where theirs starts
                if lost <= 0:
                    log.info("hole in %s (%s) before sample %d: marked by the producer's own "
                             "gap record", topic, source, h.first_sample)
                    return
                reason += f"; {covered} more samples are in the producer's own gap record"
        else:  # the sample index restarted too: estimate from the time between them
            lost = max(0, round((h.utc_ns - st.utc_ns) * 1e-9 * (h.rate_hz or st.rate_hz)))
            reason += "; sample index restarted, count estimated from time"
        if lost <= 0 and not messages:
            return
        gap = Gap(
            header=Header(seq=self._gap_seq, first_sample=first_after, rate_hz=h.rate_hz,
                          utc_ns=h.utc_ns, mono_ns=h.mono_ns, source=RECORDER_SOURCE),
            stream=topic, lost=int(lost),
            reason=f"{reason}; source {source}, after seq {st.seq}"
                   + (f", {messages} messages" if messages is not None else ""),
        )
        self._gap_seq += 1
        self.gaps.append(gap)
        self.counters["gaps"] += 1
        self.counters["lost_samples"] += int(lost)
        utc = time.time_ns()
        self.recorder.write(TOPIC_GAP, codec.encode(gap), utc, h.utc_ns, gap.header.seq)
        self._status("warning", f"gap in {topic} ({source}): {lost} samples before sample "
                                f"{first_after} lost for good: {reason}")

    def _write(self, key: StreamKey, topic: str, payload: bytes, msg: Live,
               caught_up: bool = False, log_time_ns: int | None = None) -> None:
        h = msg.header
        self.recorder.write(topic, payload, time.time_ns() if log_time_ns is None
                            else log_time_ns, h.utc_ns, h.seq)
        self.state[key] = StreamState.of(msg)
        whole = msg.message if isinstance(msg, codec.Head) else msg
        if isinstance(whole, Gap):
            self._seen_gaps.append(whole)
        if caught_up:
            self.counters["caught_up"] += 1


def _since(topic: str, source: str, seq: int, timeout: float, c: BacklogClient) -> Reply:
    return c.since(topic, source, seq, timeout=timeout)


def curve_keys(curve_dir: str | None) -> tuple[bytes, bytes, bytes] | None:
    """The recorder's CURVE client keys for the backlogs (same as for subscribing)."""
    if not curve_dir:
        return None
    from wire import bus

    return bus.client_curve_keys(bus.client_keys(curve_dir))


