"""The acquisition service: sources in, raw topics out.

Where a sample enters the daemon: `daq.open_source` / `imu.open_source` give the
12-channel force blocks and the IMU samples; this loop publishes them on the raw
endpoint, sends systemd watchdog pings from the loop that does the work, and on
stop publishes every block already acquired before it closes the sources.

Continuity (sixaxis.streamstate): before each block is published, the index one past
it is written to the state file. A restarted acquisition (killed, crashed, watchdog)
continues each stream at the index the wall clock says, publishes the samples it did
not acquire as a `Gap` (topic `gap`), and never reuses an index. Sources that can
continue their own state (the simulator) resume; for the others (a DAQ whose count
restarts at 0, a serial IMU) the published indices are offset onto the stream.
Replays carry the recorded indices and are not continued.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import daq
import imu
from config.daemon import DaemonConfig, state_directory
from daq.base import ForceSource
from daq.errors import DaqFailed
from imu.base import ImuSource
from sixaxis import sdnotify
from sixaxis.streamstate import StateFile, StreamState
from wire import bus
from wire.messages import (
    TOPIC_FORCES,
    TOPIC_IMU,
    ForceBlock,
    Gap,
    Header,
    ImuBlock,
    Status,
    now_ns,
)

log = logging.getLogger("sixaxis.acquire")
LOSSLESS_LINGER_MS = 10_000  # bus.lossless: the queued tail leaves before the exit


@dataclass
class AcquireStats:
    force_blocks: int = 0
    force_samples: int = 0
    imu_blocks: int = 0
    imu_samples: int = 0
    gaps: int = 0
    lost_samples: int = 0
    source_events: int = 0
    imu_errors: int = 0
    restart_gaps: int = 0  # streams continued after a restart of this service
    restart_lost_samples: int = 0

    def as_counters(self) -> dict[str, int]:
        return dict(self.__dict__)


def open_sources(cfg: DaemonConfig) -> tuple[ForceSource, ImuSource | None]:
    """Open (not start) the configured sources; raises with a one-line reason on failure."""
    force = daq.open_source(
        cfg.acquire.daq,
        calibration=cfg.acquire.calibration or None,
        preset=cfg.sensor.preset,
    )
    reference = imu.open_source(cfg.acquire.imu) if cfg.acquire.imu else None
    return force, reference


class _Stream:
    """Continuity of one sampled topic (raw/forces or raw/imu) from one source."""

    def __init__(self, topic: str, url: str, states: StateFile | None,
                 checkpoint: Callable[[], dict[str, Any]]) -> None:
        self.topic = topic
        self.url = url
        self.states = states  # None: not continued (replay)
        self.previous = states.resumable(topic, url) if states is not None else None
        self.resumed = False  # the source itself continued the stream
        self.state: StreamState | None = None
        self.shift = 0  # added to the source's indices
        self._checkpoint = checkpoint

    def begin(self, block: ForceBlock | ImuBlock, n: int) -> Gap | None:
        """At the first block: place it on the stream; a Gap for what the restart lost."""
        h = block.header
        rate = h.rate_hz
        prev = self.previous
        if prev is None or self.states is None:
            dt = round(h.first_sample * 1e9 / rate) if rate > 0 else 0
            self.state = StreamState(self.url, rate, h.utc_ns - dt, h.mono_ns - dt,
                                     h.first_sample + n)
            return None
        if abs(rate - prev.rate_hz) > 1e-9 * prev.rate_hz:
            # the device set another rate: no common clock, but still no reused index
            first = prev.next_index
            dt = round(first * 1e9 / rate)
            self.state = StreamState(self.url, rate, h.utc_ns - dt, h.mono_ns - dt, first)
            log.warning("%s: rate %g Hz, was %g Hz: the stream goes on at index %d",
                        self.url, rate, prev.rate_hz, first)
        else:
            first = h.first_sample if self.resumed else prev.wall_index(h.mono_ns)
            first = max(first, prev.next_index)
            self.state = StreamState(self.url, rate, prev.t0_utc_ns, prev.t0_mono_ns, first)
        self.shift = first - h.first_sample
        lost = first - prev.next_index
        log.warning("%s continued after a restart at index %d: %d samples (%.3f s) not "
                    "acquired", self.topic, first, lost, lost / rate)
        return Gap(header=Header(seq=0, first_sample=first, rate_hz=rate, utc_ns=h.utc_ns,
                                 mono_ns=h.mono_ns, source=h.source),
                   stream=self.topic, lost=lost,
                   reason=f"acquisition restarted: {lost / rate:.3f} s without samples")

    def persist(self, end_index: int) -> None:
        """Before a block ending at `end_index` (shifted) is published."""
        if self.states is None or self.state is None:
            return
        self.state.next_index = end_index
        self.state.checkpoint = self._checkpoint()
        self.states.update(self.topic, self.state)


class AcquireService:
    """The acquisition loop: runs until `stop`, the duration, or the end of a finite source."""

    def __init__(self, cfg: DaemonConfig, publisher: bus.Publisher | None = None,
                 wait_subscribers: int = 0) -> None:
        self.cfg = cfg
        # Subscribers to wait for before the sources start (sixaxis run knows how many it
        # started): ZeroMQ drops what is published before a subscription has arrived.
        self.wait_subscribers = wait_subscribers
        self._own_publisher = publisher is None
        self.publisher = publisher or bus.Publisher(
            cfg.acquire.endpoint,
            curve_dir=cfg.bus.curve_dir or None,
            allow_insecure=cfg.bus.allow_insecure,
            backlog_s=cfg.bus.backlog_s,
            backlog_mb=cfg.bus.backlog_mb,
            lossless=cfg.bus.lossless,
        )
        self.stats = AcquireStats()
        self._status_seq_source = f"acquire:{cfg.acquire.daq}"
        self.states: StateFile | None = None
        self._streams: dict[str, _Stream] = {}

    def _place(self, stream: _Stream | None, msg: object) -> list[object]:
        """`msg` on the stream's indices, preceded by a restart Gap at its first block."""
        if stream is None:
            return [msg]
        out: list[object] = []
        if isinstance(msg, ForceBlock | ImuBlock):
            n = int(msg.volts.shape[0] if isinstance(msg, ForceBlock) else msg.acc.shape[0])
            if stream.state is None:
                gap = stream.begin(msg, n)
                if gap is not None:
                    out.append(gap)
            msg.header.first_sample += stream.shift
            stream.persist(msg.header.first_sample + n)
        elif isinstance(msg, Gap) and msg.header.first_sample >= 0:
            msg.header.first_sample += stream.shift
        out.append(msg)
        return out

    def _continuity(self, force: ForceSource, reference: ImuSource | None) -> None:
        """Open the state file and let the sources resume their open streams (after start)."""
        try:
            self.states = StateFile(state_directory(self.cfg))
        except OSError as exc:
            log.error("no acquisition state (%s): a restart will begin a new stream", exc)
            return
        pairs: list[tuple[str, Any]] = [(TOPIC_FORCES, force)]
        if reference is not None:
            pairs.append((TOPIC_IMU, reference))
        for topic, source in pairs:
            url = str(source.url)
            replay = url.lower().startswith("replay:")
            stream = _Stream(topic, url, None if replay else self.states,
                             getattr(source, "checkpoint", dict))
            self._streams[topic] = stream
            prev = stream.previous
            if prev is None:
                continue
            resume = getattr(source, "resume", None)
            try:
                if topic == TOPIC_FORCES and resume is not None:
                    stream.resumed = bool(resume(prev.next_index, prev.t0_utc_ns,
                                                 prev.t0_mono_ns, prev.checkpoint))
                elif resume is not None:
                    stream.resumed = bool(resume(prev.next_index, prev.t0_utc_ns,
                                                 prev.t0_mono_ns))
            except Exception as exc:  # continuity must never stop the acquisition
                log.error("%s could not resume its stream (%s): offsetting its indices",
                          url, exc)

    def _publish(self, msg: object, stream: str | None = None) -> None:
        self._publish_many([msg], stream)

    def _publish_many(self, msgs: list[object], stream: str | None) -> None:
        """Place `msgs` on their stream, write the state file once, then publish them:
        the state is on disk before any of them can have been received."""
        placed: list[object] = []
        for msg in msgs:
            placed += self._place(self._streams.get(stream) if stream else None, msg)
        if self.states is not None:
            self.states.flush()
        for m in placed:
            self._publish_one(m)

    def _publish_one(self, msg: object) -> None:
        if isinstance(msg, ForceBlock):
            self.stats.force_blocks += 1
            self.stats.force_samples += int(msg.volts.shape[0])
        elif isinstance(msg, ImuBlock):
            self.stats.imu_blocks += 1
            self.stats.imu_samples += int(msg.acc.shape[0])
        elif isinstance(msg, Gap):
            self.stats.gaps += 1
            self.stats.lost_samples += int(msg.lost)
            if msg.reason.startswith("acquisition restarted"):
                self.stats.restart_gaps += 1
                self.stats.restart_lost_samples += int(msg.lost)
            log.warning("gap in %s: %d samples lost (%s)", msg.stream, msg.lost, msg.reason)
        elif isinstance(msg, Status) and msg.component != "acquire":
            # Events from a source (IMU unplugged, rate read back...), not our own heartbeat.
            self.stats.source_events += 1
            log.log(
                logging.WARNING if msg.level != "info" else logging.INFO,
                "%s: %s",
                msg.component,
                msg.text,
            )
        self.publisher.publish(msg)  # type: ignore[arg-type]

    def _status(
        self, force: ForceSource, reference: ImuSource | None, text: str, level: str = "info"
    ) -> Status:
        counters = self.stats.as_counters()
        counters["notify_dropped"] = sdnotify.dropped  # sd_notify messages the queue refused
        for k, v in force.counters().items():
            counters[f"daq.{k}"] = int(v)
        if reference is not None:
            for k, v in reference.counters().items():
                counters[f"imu.{k}"] = int(v)
        utc, mono = now_ns()
        return Status(
            header=Header(
                seq=0,
                first_sample=-1,
                rate_hz=0.0,
                utc_ns=utc,
                mono_ns=mono,
                source=self._status_seq_source,
            ),
            level=level,
            component="acquire",
            text=text,
            counters=counters,
        )

    def _drain_imu(self, reference: ImuSource | None) -> None:
        if reference is None:
            return
        events: list[object] = []  # published together: one state write for all of them
        for _ in range(1000):  # bounded: the force loop must not starve
            try:
                ev = reference.read(0.0)
            except EOFError:
                break
            except Exception as exc:  # a broken IMU must never stop force acquisition
                self.stats.imu_errors += 1
                log.error("reference IMU read failed: %s", exc)
                break
            if ev is None:
                break
            if isinstance(ev, Status):
                # the IMU's events have their own source, so their own seq counter
                ev.header.source = f"imu:{reference.url}"
            events.append(ev)
        if events:
            self._publish_many(events, TOPIC_IMU)

    def run(self, stop: threading.Event, duration_s: float | None = None) -> int:
        force, reference = open_sources(self.cfg)
        if self.wait_subscribers > 0:
            if not self.publisher.wait_for_subscribers(self.wait_subscribers, timeout=30.0):
                log.warning("only %d of %d subscribers after 30 s: starting anyway",
                            self.publisher.subscribers, self.wait_subscribers)
        force.start()
        if reference is not None:
            # A simulated DAQ and a simulated IMU of the same scenario share its time zero,
            # so that their samples describe the same motion at the same clock time.
            epoch, set_epoch = getattr(force, "epoch", None), getattr(reference, "set_epoch", None)
            if epoch is not None and set_epoch is not None:
                set_epoch(*epoch)
            # ... and the IMU simulator keeps within a second of the DAQ simulator's progress
            follow = getattr(reference, "follow", None)
            produced = getattr(force, "produced_mono_ns", None)
            if follow is not None and produced is not None:
                follow(produced)
            reference.start()
        self._continuity(force, reference)
        period = self.cfg.service.status_period_s
        wd = sdnotify.watchdog_period_s()
        if wd is not None:
            period = min(period, wd)
        log.info(
            "acquiring from %s (%.6g Hz)%s, publishing on %s",
            force.url,
            force.rate_hz,
            f" and {reference.url}" if reference else "",
            self.cfg.acquire.endpoint,
        )
        sdnotify.notify("READY=1")
        started = time.monotonic()
        next_status = started + period
        finished_reason = "stopped"
        clean = False  # an exception is a crash: the stream stays open for the restart
        try:
            while not stop.is_set():
                if duration_s is not None and time.monotonic() - started >= duration_s:
                    finished_reason = "duration reached"
                    break
                try:
                    ev = force.read(0.05)
                except EOFError:
                    finished_reason = "source exhausted"
                    break
                except DaqFailed as exc:  # the final status says why; the exit code is 1
                    finished_reason = f"source failed: {exc}"
                    raise
                if ev is not None:
                    self._publish(ev, TOPIC_FORCES)
                self._drain_imu(reference)
                now = time.monotonic()
                if now >= next_status:
                    next_status = now + period
                    self._publish(self._status(force, reference, "running"))
                    sdnotify.notify("WATCHDOG=1")
                    sdnotify.notify(
                        f"STATUS={self.stats.force_samples} samples, {self.stats.gaps} gaps"
                    )
            clean = True
        finally:
            sdnotify.notify("STOPPING=1")
            # Publish what the sources already hold before closing them: nothing acquired is lost.
            self._drain_force(force)
            if finished_reason == "source exhausted" and reference is not None:
                self._finish_imu(reference)  # a replayed IMU runs to its own end
            self._drain_imu(reference)
            self._publish(self._status(force, reference, f"acquisition ended: {finished_reason}"))
            force.close()
            if reference is not None:
                reference.close()
            if self.states is not None and clean:
                self.states.close()  # a clean stop ends the stream
            if self._own_publisher:
                time.sleep(0.2)  # let ZeroMQ flush the last messages before closing (linger)
                # Lossless: a full queue (1000 blocks) waits for the decoder; give it time.
                self.publisher.close(linger_ms=LOSSLESS_LINGER_MS if self.publisher.lossless
                                     else 100)
        log.info("acquisition ended (%s): %s", finished_reason, self.stats.as_counters())
        return 0

    def _finish_imu(self, reference: ImuSource, limit_s: float = 5.0) -> None:
        """Publish the IMU until it ends too (EOFError) or `limit_s` passes."""
        end = time.monotonic() + limit_s
        while time.monotonic() < end:
            try:
                ev = reference.read(0.1)
            except EOFError:
                return
            except Exception as exc:  # the force data is already published
                log.error("reference IMU read failed: %s", exc)
                return
            if ev is not None:
                if isinstance(ev, Status):
                    ev.header.source = f"imu:{reference.url}"
                self._publish(ev, TOPIC_IMU)

    def _drain_force(self, force: ForceSource, limit_s: float = 2.0) -> None:
        # Bounded in time too: a source that is behind real time (the simulator at 200 kHz
        # on a loaded machine) always has one more block due, and stopping must not wait
        # for it to catch up (the units' TimeoutStopSec is 15 s).
        end = time.monotonic() + limit_s
        for _ in range(10_000):
            if time.monotonic() > end:
                log.warning("stopping: %s still had blocks due after %.0f s of draining",
                            force.url, limit_s)
                return
            try:
                ev = force.read(0.0)
            except EOFError:
                return
            except Exception as exc:  # a failed source (it raised in the loop): still close it
                log.error("stopping: %s", exc)
                return
            if ev is None:
                return
            self._publish(ev, TOPIC_FORCES)
