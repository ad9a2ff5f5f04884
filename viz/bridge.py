"""The live bridge: the daemon's bus served over the Foxglove WebSocket protocol.

Two threads, so that a slow WebSocket never holds the bus reader back: the reader
thread receives (and CBOR-decodes) the bus messages into a bounded queue; the main
thread turns them into Foxglove messages (`viz.channels`) and logs them to the
foxglove-sdk server, which queues per client and drops a slow client's oldest data
(`message_backlog_size`). When the converter itself falls behind, the queue drops its
oldest block (counted, `dropped_blocks` in the status line) instead of blocking the
reader. Channels nobody subscribes cost no conversion.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import foxglove
from foxglove.websocket import ChannelView, Client, ServerListener

from viz.channels import FoxgloveChannels, Reference
from wire import bus
from wire.messages import Message

log = logging.getLogger("sixaxis.foxglove")

BUS_TOPICS = ("raw/forces", "raw/imu", "decoded", "status", "gap")
QUEUE_BLOCKS = 256  # ~2.5 s of 1 kHz blocks of 100 samples per stream
STATIC_PERIOD_S = 1.0  # world -> ground repeated for clients that connect later
LIVE_REFERENCE_SPAN_S = 60.0  # eq. 39's range of a live sim:// truth: its first minute


class BridgeError(RuntimeError):
    """The bridge cannot start (address in use, not on this machine); one line."""


@dataclass
class BridgeSettings:
    endpoints: list[str]
    host: str = "127.0.0.1"
    port: int = 8765
    max_rate_hz: float = 1000.0
    gravity: tuple[float, ...] = (9.80665, 0.0, 0.0)
    curve_dir: str | None = None
    reference: Reference | None = None
    queue_blocks: int = QUEUE_BLOCKS


class _Listener(ServerListener):
    """Logs who subscribes to what (the server calls it from its own thread)."""

    def __init__(self) -> None:
        self.subscriptions = 0

    def on_subscribe(self, client: Client, channel: ChannelView) -> None:
        self.subscriptions += 1
        log.info("client %d subscribed to %s", client.id, channel.topic)

    def on_unsubscribe(self, client: Client, channel: ChannelView) -> None:
        self.subscriptions -= 1
        log.info("client %d unsubscribed from %s", client.id, channel.topic)


@dataclass
class _Queue:
    """Bounded hand-over from the reader thread; the oldest block goes when full."""

    size: int
    items: deque[Message] = field(default_factory=deque)
    lock: threading.Lock = field(default_factory=threading.Lock)
    ready: threading.Event = field(default_factory=threading.Event)
    dropped: int = 0

    def put(self, msg: Message) -> None:
        with self.lock:
            if len(self.items) >= self.size:
                self.items.popleft()
                self.dropped += 1
            self.items.append(msg)
        self.ready.set()

    def take_all(self) -> list[Message]:
        with self.lock:
            out = list(self.items)
            self.items.clear()
            self.ready.clear()
        return out


class Bridge:
    """Subscribe to the bus, serve Foxglove clients; `run(stop)` until the event is set."""

    def __init__(self, settings: BridgeSettings) -> None:
        self.settings = settings
        self.context = foxglove.Context()
        self.channels = FoxgloveChannels(
            self.context, max_rate_hz=settings.max_rate_hz, gravity=settings.gravity,
            reference=settings.reference, skip_unwatched=True)
        self.queue = _Queue(settings.queue_blocks)
        self.listener = _Listener()
        self.received = 0
        self.decode_errors = 0
        self.missed = 0  # messages lost on the bus (sequence gaps)
        self._sub_ready = threading.Event()
        self._reader_error: BaseException | None = None
        self.server: Any = None
        self.stopped_cleanly = True
        try:
            self.server = foxglove.start_server(
                name="sixaxis", host=settings.host, port=settings.port,
                context=self.context, server_listener=self.listener)
        except Exception as exc:  # the SDK raises its own error types (FoxgloveError)
            text = str(exc).splitlines()[0] if str(exc) else repr(exc)
            raise BridgeError(f"cannot serve Foxglove on {settings.host}:{settings.port}: "
                              f"{text}") from exc
        self.port = int(self.server.port)  # the bound one (port 0: any free port)

    @property
    def url(self) -> str:
        host = f"[{self.settings.host}]" if ":" in self.settings.host else self.settings.host
        return f"ws://{host}:{self.port}"

    def _read(self, stop: threading.Event) -> None:
        try:
            sub = bus.Subscriber(self.settings.endpoints, topics=list(BUS_TOPICS),
                                 curve_dir=self.settings.curve_dir)
        except BaseException as exc:  # reported by run()
            self._reader_error = exc
            self._sub_ready.set()
            return
        self._sub_ready.set()
        try:
            while not stop.is_set():
                item = sub.recv(timeout=0.1)
                if item is None:
                    continue
                self.received += 1
                if item.message is None:
                    self.decode_errors += 1
                    continue
                self.queue.put(item.message)
                self.missed = sub.missed
        finally:
            sub.close()

    def run(self, stop: threading.Event, notify: Callable[[str], object] | None = None,
            status_period_s: float = 1.0) -> None:
        """Serve until `stop`; `notify` gets READY=1, WATCHDOG=1 and STATUS= lines."""
        reader = threading.Thread(target=self._read, args=(stop,), name="bus-reader",
                                  daemon=True)
        reader.start()
        self._sub_ready.wait()
        if self._reader_error is not None:
            raise BridgeError(f"cannot subscribe to {', '.join(self.settings.endpoints)}: "
                              f"{self._reader_error}")
        if notify is not None:
            notify("READY=1")
        log.info("serving Foxglove on %s (bus: %s)", self.url,
                 ", ".join(self.settings.endpoints))
        next_static = next_status = time.monotonic()
        try:
            while not stop.is_set():
                now = time.monotonic()
                if now >= next_static:
                    self.channels.publish_static(time.time_ns())
                    next_static = now + STATIC_PERIOD_S
                if now >= next_status:
                    next_status = now + status_period_s
                    if notify is not None:
                        notify("WATCHDOG=1")
                        notify("STATUS=" + self.status_line())
                self.queue.ready.wait(0.05)
                for msg in self.queue.take_all():
                    self.channels.publish(msg)
        finally:
            stop.set()
            reader.join(timeout=2.0)
            self.close()

    def status_line(self) -> str:
        published = sum(self.channels.counters.values())
        return (f"{self.url}: {self.listener.subscriptions} subscriptions, "
                f"{self.received} bus messages ({self.missed} missed, {self.decode_errors} "
                f"undecodable), {published} Foxglove messages, "
                f"{self.queue.dropped} blocks dropped (converter behind)")

    def close(self, timeout_s: float = 3.0) -> bool:
        """Stop serving; False when the server did not stop within `timeout_s`.

        The SDK's stop waits for every client's connection to close, which a client that
        stopped reading (a frozen app at the end of a tunnel) never lets happen: the stop
        runs in a daemon thread, and the caller exits without it (`sixaxis foxglove` then
        leaves with os._exit, so the SDK's exit hook does not wait either)."""
        if self.server is None:
            return self.stopped_cleanly
        server, self.server = self.server, None
        done = threading.Thread(target=server.stop, name="foxglove-stop", daemon=True)
        done.start()
        done.join(timeout_s)
        self.stopped_cleanly = not done.is_alive()
        if not self.stopped_cleanly:
            log.warning("a Foxglove client did not let go of its connection within %.0f s: "
                        "stopping without it", timeout_s)
        return self.stopped_cleanly
