"""The recorder process loop: a `bus.Subscriber` feeding a `Recorder`, status on the bus."""

from __future__ import annotations

import logging
import queue
import shutil
import threading
import time
from collections.abc import Callable
from typing import TYPE_CHECKING

from recording import chunks, heap
from recording.writer import Recorder
from wire import bus, codec
from wire.messages import TOPIC_DECODED, TOPIC_FORCES, TOPIC_STATUS, Header, Status, now_ns

if TYPE_CHECKING:
    from recording.catchup import CatchUp

log = logging.getLogger(__name__)


RECEIVE_QUEUE = 256  # messages received, not yet written (then the ZeroMQ queue fills)
DRAIN_QUIET_S = 0.3  # at the stop: the queue is drained until nothing came for this long
DRAIN_MAX_S = 2.0  # ... or for at most this long (live publishers that go on)


class RecorderService:
    """Receives every topic and records it; never blocks the publishers.

    A slow disk shows as ZeroMQ queue overflow (seq gaps, counted in `missed`), never as
    back-pressure: the publishers' XPUB sockets drop instead of waiting. Disk errors are
    the Recorder's (dropped and counted, retried). Status events and, every
    `status_period_s`, the counters go out on `status_publisher` (component
    "recorder") and into the recording itself.

    Two threads: a receiver takes each message off the socket as it arrives, reads it
    only as far as its header (`Subscriber.peek`: the payload is written as it came,
    its arrays are never converted) and stamps the MCAP log_time; the loop in `run`
    writes. Closing a chunk (compression, the write to the file) takes tens of ms at
    200 kHz and releases the GIL: the receiver goes on meanwhile, so log_time is the
    receive time, not the end of the previous chunk's write. At most `RECEIVE_QUEUE`
    messages wait between the two; beyond that the ZeroMQ queue fills as before.
    """

    def __init__(
        self,
        recorder: Recorder,
        subscriber: bus.Subscriber,
        status_publisher: bus.Publisher | None = None,
        *,
        status_period_s: float = 1.0,
        poll_s: float = 0.1,
        catchup: CatchUp | None = None,
    ) -> None:
        self.recorder = recorder
        self.subscriber = subscriber
        if subscriber is not None:
            subscriber.peek = True  # the arrays are written as received, never converted
        self.status_publisher = status_publisher
        self.status_period_s = status_period_s
        self.poll_s = poll_s
        self.rejected = 0  # messages that did not decode: not recorded
        self.missed = 0  # upstream seq gaps seen by the subscriber
        self._events: list[tuple[str, str]] = []
        # Worst delay from a force or decoded sample to its arrival here, over the status
        # period (ns; -1: none): the last stage of the live line's lags (sixaxis/liveline.py).
        self._lag_max_ns = -1

        self._leftover: tuple[bus.Received, int] | None = None  # see _receive
        recorder.on_status = self._on_status
        self.catchup = catchup  # recording.catchup: backlog catch-up, dedupe, gap records
        if catchup is not None:
            catchup.on_status = self._on_status

    def _on_status(self, level: str, text: str, counters: dict[str, int]) -> None:
        # Called from inside the Recorder: queue, publish from the loop (no re-entry).
        self._events.append((level, text))

    def counters(self) -> dict[str, int]:
        c = self.recorder.counters.as_dict()
        c["rejected"] = self.rejected
        c["missed_upstream"] = self.missed
        if self.catchup is not None:
            c.update(self.catchup.counters)
        if self._lag_max_ns >= 0:
            c["lag_max_us"] = self._lag_max_ns // 1000
        try:
            c["disk_free_mb"] = shutil.disk_usage(self.recorder.directory).free // 2**20
        except OSError:  # no folder yet, or the disk is gone: the status text says why
            pass
        return c

    def _send_status(self, level: str, text: str) -> None:
        utc, mono = now_ns()
        msg = Status(
            header=Header(seq=0, first_sample=-1, rate_hz=0.0, utc_ns=utc, mono_ns=mono,
                          source="recorder"),
            level=level, component="recorder", text=text, counters=self.counters(),
        )
        if self.status_publisher is not None:
            self.status_publisher.publish(msg)  # sets msg.header.seq
        else:
            msg.header.seq = 0
        if self.recorder.healthy:
            self.recorder.write(TOPIC_STATUS, codec.encode(msg), utc, utc, msg.header.seq)

    def status_text(self) -> str:
        """What the periodic status says: the file in use, or why there is none."""
        if not self.recorder.healthy:
            return self.recorder.last_error
        path = self.recorder.current_path
        if path is None:  # a file is opened with the first message
            return f"waiting for messages (recording to {self.recorder.directory}/)"
        return f"recording to {path}"

    def run(self, stop: threading.Event, notify: Callable[[str], object] | None = None) -> None:
        """Until `stop` is set; the current file is closed (summary written) on return.

        `notify` gets the systemd notifications (e.g. `sixaxis.sdnotify.notify`): READY=1
        once subscribed, WATCHDOG=1 and STATUS=... from this loop every status period
        (so a loop stuck on a hung disk misses its watchdog), STOPPING=1 at the end.
        """
        notify = notify or (lambda state: None)
        # This loop is the recorder process (recording.heap; glibc only): blocks above
        # 256 KB get their own mappings, unmapped when freed, so they never fragment the
        # heap. With the chunk buffers reused (recording.chunks), what churns is messages;
        # when they are that large (200 kHz) the recorder keeps them in the heap instead,
        # where their pages are reused (Recorder.adaptive_heap).
        heap.pin_mmap_threshold()
        self.recorder.adaptive_heap = self.recorder.buffers is not None and chunks.available()
        notify("READY=1")
        if self.catchup is not None:
            self.catchup.start()  # subscribed already: the live stream waits in the queue
        inbox: queue.Queue[tuple[bus.Received, int]] = queue.Queue(RECEIVE_QUEUE)
        done = threading.Event()  # the receiver's stop: after `stop`, once it has returned
        receiver = threading.Thread(target=self._receive, args=(inbox, done),
                                    name="recorder-receive", daemon=True)
        receiver.start()
        next_status = time.monotonic() + self.status_period_s
        try:
            while not stop.is_set():
                try:
                    rx, log_time = inbox.get(timeout=self.poll_s)
                except queue.Empty:
                    self.recorder.tick()
                else:
                    self._handle(rx, log_time)
                while self._events:
                    level, text = self._events.pop(0)
                    self._send_status(level, text)
                if time.monotonic() >= next_status:
                    next_status += self.status_period_s
                    level = "info" if self.recorder.healthy else "error"
                    self._send_status(level, self.status_text())
                    self._lag_max_ns = -1
                    notify("WATCHDOG=1")
                    c = self.recorder.counters
                    notify(f"STATUS={c.written} messages recorded, {c.dropped} dropped")
        finally:
            done.set()
            receiver.join(timeout=10.0)  # it returns within poll_s; the socket is then ours
            while True:  # received before the stop: written too
                try:
                    rx, log_time = inbox.get_nowait()
                except queue.Empty:
                    break
                self._handle(rx, log_time)
            if self._leftover is not None:
                self._handle(*self._leftover)
                self._leftover = None
            self._drain()
            notify("STOPPING=1")
            self.recorder.close()

    def _drain(self) -> None:
        """At the stop, what is already queued on the socket is recorded too (upstream
        stops first under `sixaxis run`): until it is quiet for `DRAIN_QUIET_S`, for at
        most `DRAIN_MAX_S` (live publishers that go on must not hold the stop)."""
        if self.subscriber is None:
            return
        end = time.monotonic() + DRAIN_MAX_S
        while time.monotonic() < end:
            rx = self.subscriber.recv(timeout=DRAIN_QUIET_S)
            if rx is None:
                break
            self._handle(rx, time.time_ns())

    def _receive(self, inbox: queue.Queue[tuple[bus.Received, int]],
                 done: threading.Event) -> None:
        """The receiver thread: the only user of the subscriber's socket once `run` is on."""
        while not done.is_set():
            rx = self.subscriber.recv(timeout=self.poll_s)
            if rx is None:
                continue
            item = (rx, time.time_ns())
            while True:
                try:
                    inbox.put(item, timeout=self.poll_s)
                    break
                except queue.Full:  # the writer is behind: the ZeroMQ queue takes the rest
                    if done.is_set():  # taken off the socket: `run` writes it after the rest
                        self._leftover = item
                        return

    def _handle(self, rx: bus.Received, log_time: int | None = None) -> None:
        log_time = time.time_ns() if log_time is None else log_time
        self.missed += rx.missed
        head = rx.head
        if head is None and rx.message is not None:  # a subscriber not in peek mode
            head = codec.peek(rx.topic, rx.payload)
        if head is None:
            self.rejected += 1
            if self.rejected == 1 or self.rejected % 1000 == 0:
                log.warning("not recorded (%d so far): %s: %s", self.rejected, rx.topic, rx.error)
            return
        if head.topic in (TOPIC_FORCES, TOPIC_DECODED) and head.samples and \
                head.header.rate_hz > 0:
            # from the block's last sample to its handling here (the header is enough)
            lag = time.monotonic_ns() - head.header.sample_mono_ns(head.samples - 1)
            self._lag_max_ns = max(self._lag_max_ns, lag)
        if self.catchup is not None:  # writes it unless already written, fills holes
            self.catchup.admit(rx.topic, rx.payload, head, log_time)
            return
        h = head.header
        self.recorder.write(rx.topic, rx.payload, log_time, h.utc_ns, h.seq)
