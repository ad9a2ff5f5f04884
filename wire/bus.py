"""ZeroMQ transport: one publisher per producing process, any number of subscribers.

Each ZeroMQ message is two frames: [topic (UTF-8), payload (wire.codec bytes)].
The publisher is an XPUB socket that never blocks: a slow subscriber loses
messages (per-subscriber high-water mark) and sees them as sequence gaps.
XPUB also delivers the subscriptions to the publisher, which is how
`wait_for_subscribers` knows who is listening.

Sockets are not thread-safe: use a Publisher or Subscriber from one thread.
"""

from __future__ import annotations

import ipaddress
import logging
import os
import stat
import threading
import time
import uuid
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Final

import zmq
import zmq.auth
from zmq.auth.thread import ThreadAuthenticator
from zmq.utils.monitor import parse_monitor_message

from wire import backlog as _backlog
from wire import codec
from wire.messages import Message

log = logging.getLogger(__name__)

DEFAULT_ENDPOINT: Final = "tcp://127.0.0.1:5600"
DEFAULT_SNDHWM: Final = 1000  # messages queued per subscriber before dropping
DEFAULT_RCVHWM: Final = 1000
LATEST_RCVHWM: Final = 16  # latest mode: a small queue, drained to the newest per topic
LATEST_DRAIN_S: Final = 0.05  # latest mode: longest a recv spends draining

# A subscriber also subscribes to this prefix + its own id. No topic starts with
# NUL, so it never matches data; it tells the publisher a subscriber is ready
# (sent after its topic subscriptions) and, by its unsubscription, that it left.
HELLO_PREFIX: Final = b"\x00sixaxis-sub/"


class InsecureEndpointError(ValueError):
    """Plain TCP on a non-loopback address without curve and without allow_insecure."""


class KeyFileError(ValueError):
    """A key file that is missing, malformed or readable by group/others."""


class BindError(zmq.ZMQError):
    """An endpoint that cannot be bound (address not on this machine, port in use...).

    Its text is one line naming the endpoint; commands print it without a traceback.
    """


# --- refused CURVE clients ------------------------------------------------------


class _ZapLog:
    """The ZAP handler's logger: refusals at WARNING, at most one line per `period_s`.

    pyzmq's authenticator logs every decision at DEBUG; a refused client is a
    security event an operator must see, but a client retrying in a loop must not
    flood the journal, so further refusals within the period are only counted.
    """

    def __init__(self, logger: logging.Logger, period_s: float = 10.0) -> None:
        self._log = logger
        self.period_s = period_s
        self.refused = 0  # every refusal, logged or not
        self._suppressed = 0
        self._last = -1e18
        self._address = "?"

    def debug(self, fmt: str, *args: Any) -> None:
        text = fmt % args if args else fmt
        if text.startswith("version:") and "address: " in text:
            self._address = text.split("address: ", 1)[1].split(",", 1)[0].strip("'")
        if text.startswith("DENIED"):
            self.refused += 1
            now = time.monotonic()
            if now - self._last >= self.period_s:
                more = (f" ({self._suppressed} more refused in the last {self.period_s:g} s)"
                        if self._suppressed else "")
                self._log.warning("refused a CURVE client from %s: %s%s",
                                  self._address, text, more)
                self._last, self._suppressed = now, 0
            else:
                self._suppressed += 1
        else:
            self._log.debug("%s", text)

    def info(self, fmt: str, *args: Any) -> None:
        self._log.info(fmt, *args)

    def warning(self, fmt: str, *args: Any) -> None:
        self._log.warning(fmt, *args)

    warn = warning

    def error(self, fmt: str, *args: Any) -> None:
        self._log.error(fmt, *args)

    def exception(self, fmt: str, *args: Any) -> None:
        self._log.exception(fmt, *args)


# --- CurveZMQ keys ------------------------------------------------------------


def check_secret_file(path: Path) -> None:
    """Refuse a secret key file that group or others can read (or that is missing)."""
    try:
        st = path.stat()
    except OSError as exc:
        raise KeyFileError(f"secret key file {path}: {exc.strerror}") from exc
    mode = stat.S_IMODE(st.st_mode)
    if mode & 0o077:
        raise KeyFileError(
            f"secret key file {path} has mode {mode:04o}: it must not be accessible by "
            f"group or others (chmod 600 {path})")


def load_secret(path: str | os.PathLike[str]) -> tuple[bytes, bytes]:
    """(public, secret) Z85 keys from a zmq.auth `.key_secret` file, checked for mode."""
    p = Path(path)
    check_secret_file(p)
    try:
        public, secret = zmq.auth.load_certificate(p)
    except (OSError, ValueError) as exc:
        raise KeyFileError(f"cannot read key file {p}: {exc}") from exc
    if secret is None:
        raise KeyFileError(f"key file {p} holds no secret key (is it the public .key file?)")
    return public, secret


def load_public(path: str | os.PathLike[str]) -> bytes:
    """Z85 public key from a zmq.auth `.key` (or `.key_secret`) file."""
    p = Path(path)
    try:
        public, _ = zmq.auth.load_certificate(p)
    except (OSError, ValueError) as exc:
        raise KeyFileError(f"cannot read key file {p}: {exc}") from exc
    return public


@dataclass(frozen=True)
class CurveServer:
    """Publisher side of CurveZMQ.

    secret_file: the server's `.key_secret` file (mode 0600).
    authorized_dir: directory of client public `.key` files allowed to connect;
    None accepts any client that knows the server key (encryption only).
    """

    secret_file: Path
    authorized_dir: Path | None = None


@dataclass(frozen=True)
class CurveClient:
    """Subscriber side of CurveZMQ: own `.key_secret` and the server's public `.key`."""

    secret_file: Path
    server_public_file: Path


def server_keys(directory: str | os.PathLike[str]) -> CurveServer:
    """CurveServer from a `sixaxis keygen` directory (server.key_secret, authorized/)."""
    d = Path(directory)
    return CurveServer(d / "server.key_secret", d / "authorized")


def client_keys(directory: str | os.PathLike[str], name: str = "client") -> CurveClient:
    """CurveClient from a `sixaxis keygen` directory (<name>.key_secret, server.key)."""
    d = Path(directory)
    return CurveClient(d / f"{name}.key_secret", d / "server.key")


def client_curve_keys(curve: CurveClient) -> tuple[bytes, bytes, bytes]:
    """(public, secret, server public) Z85 keys of a CurveClient, for a backlog client."""
    public, secret = load_secret(curve.secret_file)
    return public, secret, load_public(curve.server_public_file)


def is_loopback_endpoint(endpoint: str) -> bool:
    """True for ipc://, inproc:// and tcp:// on a loopback address."""
    scheme, _, rest = endpoint.partition("://")
    if scheme in ("ipc", "inproc"):
        return True
    if scheme != "tcp":
        return False
    host = rest.rsplit(":", 1)[0]
    host = host.split(";")[-1].strip("[]")  # "src;dst" form and IPv6 brackets
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False  # "*", interface names, other host names


# --- publisher ----------------------------------------------------------------


class Publisher:
    """Binds `endpoint` and publishes messages; never blocks."""

    def __init__(
        self,
        endpoint: str = DEFAULT_ENDPOINT,
        *,
        curve: CurveServer | None = None,
        curve_dir: str | os.PathLike[str] | None = None,
        allow_insecure: bool = False,
        sndhwm: int = DEFAULT_SNDHWM,
        context: zmq.Context[Any] | None = None,
        backlog_s: float = _backlog.DEFAULT_BACKLOG_S,
        backlog_mb: float = _backlog.DEFAULT_BACKLOG_MB,
        backlog_endpoint: str | None = None,
        lossless: bool = False,
    ) -> None:
        """`curve_dir` is shorthand for curve=server_keys(curve_dir).

        `lossless`: a subscriber whose queue is full makes `publish` wait (ZMQ_XPUB_NODROP)
        instead of losing messages: for a replay as fast as possible, where the slowest
        subscriber sets the pace. `abort` (a threading.Event) ends such a wait: the
        message is then dropped and counted.

        Backlog (wire.backlog): the messages of the last `backlog_s` seconds (at most
        `backlog_mb` MB) are kept and served on `backlog_endpoint`; None derives it
        from the bound endpoint (`wire.backlog.backlog_endpoint_for`: tcp port + 1000),
        "" or backlog_s = 0 turns the backlog off.
        """
        if curve_dir is not None:
            if curve is not None:
                raise ValueError("give curve or curve_dir, not both")
            curve = server_keys(curve_dir)
        if curve is None and not allow_insecure and not is_loopback_endpoint(endpoint):
            raise InsecureEndpointError(
                f"refusing to bind {endpoint} without CurveZMQ: plain TCP is only allowed on "
                f"loopback (use curve=..., or allow_insecure=True to accept the risk)")
        self._own_context = context is None
        # Curve needs its own context: the ZAP handler is per context.
        self._ctx: zmq.Context[Any] = context if context is not None else zmq.Context()
        self._auth: ThreadAuthenticator | None = None
        self._curve_keys: tuple[bytes, bytes] | None = None
        self.backlog: _backlog.Backlog | None = None
        self.backlog_server: _backlog.BacklogServer | None = None
        self._sock: zmq.Socket[bytes] = self._ctx.socket(zmq.XPUB)
        try:
            self._sock.setsockopt(zmq.LINGER, 0)
            self._sock.setsockopt(zmq.SNDHWM, sndhwm)
            self._sock.setsockopt(zmq.XPUB_VERBOSE, 1)  # every subscription, not only the first
            if lossless:
                self._sock.setsockopt(zmq.XPUB_NODROP, 1)
            # Connected peers, for counting plain SUB clients (they send no hello marker):
            # started before bind so that no connection is missed.
            self._monitor: zmq.Socket[bytes] | None = self._sock.get_monitor_socket(
                zmq.EVENT_ACCEPTED | zmq.EVENT_DISCONNECTED)
            if curve is not None:
                self._setup_curve(curve)
            try:
                self._sock.bind(endpoint)
            except zmq.ZMQError as exc:  # libzmq's message does not name the endpoint
                raise BindError(exc.errno, f"cannot bind {endpoint}: {exc.strerror}") from None
        except BaseException:
            self._teardown()
            raise
        self.endpoint: str = self._sock.getsockopt_string(zmq.LAST_ENDPOINT)
        # One counter per (topic, header.source): a subscriber counts a jump of seq per
        # source as missed messages, so two sources sharing a counter would show as losses.
        self._seqs: dict[tuple[str, str], int] = {}
        self.lossless = lossless
        self.abort: threading.Event | None = None
        self._subscribers: dict[bytes, int] = {}  # hello marker -> its topic subscriptions
        self._subscriptions: dict[bytes, int] = {}
        self._peers: set[int] = set()  # fds of connected peers (monitor)
        self.counters: dict[str, int] = {"published": 0, "bytes": 0, "dropped": 0}
        if backlog_s > 0 and backlog_endpoint != "":
            try:
                self._start_backlog(backlog_s, backlog_mb, backlog_endpoint)
            except BaseException:
                self._teardown()
                raise

    def _setup_curve(self, curve: CurveServer) -> None:
        if not zmq.has("curve"):
            raise RuntimeError("libzmq was built without CURVE support")
        public, secret = load_secret(curve.secret_file)
        self._curve_keys = (public, secret)
        self.zap_log = _ZapLog(log.getChild("auth"))
        self._auth = ThreadAuthenticator(self._ctx, log=self.zap_log)
        self._auth.start()
        if curve.authorized_dir is not None:
            if not Path(curve.authorized_dir).is_dir():
                raise KeyFileError(f"authorized keys directory {curve.authorized_dir} not found")
            self._auth.configure_curve(domain="*", location=str(curve.authorized_dir))
        else:
            self._auth.configure_curve(domain="*", location=zmq.auth.CURVE_ALLOW_ANY)
        self._sock.curve_secretkey = secret
        self._sock.curve_publickey = public
        self._sock.curve_server = True

    def _start_backlog(self, seconds: float, mb: float, endpoint: str | None) -> None:
        explicit = endpoint is not None
        try:
            ep = endpoint if endpoint is not None else _backlog.backlog_endpoint_for(self.endpoint)
        except ValueError as exc:
            log.error("no backlog for %s: %s", self.endpoint, exc)
            return
        self.backlog = _backlog.Backlog(seconds, int(mb * 1e6))
        try:
            # Same context, so the same ZAP handler checks the backlog's CURVE clients.
            self.backlog_server = _backlog.BacklogServer(self.backlog, ep, self._ctx,
                                                         self._curve_keys)
        except zmq.ZMQError as exc:
            self.backlog = None
            if explicit:
                raise BindError(exc.errno, str(exc)) from None
            # A derived port that is taken must not stop the data: say it loudly.
            log.error("%s: publishing without a backlog (late subscribers cannot catch up)",
                      exc)

    def _drain_monitor(self) -> None:
        mon = self._monitor
        while mon is not None and mon.poll(0, zmq.POLLIN):
            try:
                ev = parse_monitor_message(mon.recv_multipart())
            except (ValueError, KeyError, zmq.ZMQError):
                continue
            if ev["event"] == zmq.EVENT_ACCEPTED:
                self._peers.add(int(ev["value"]))
            elif ev["event"] == zmq.EVENT_DISCONNECTED:
                self._peers.discard(int(ev["value"]))

    # Subscriptions arrive as messages on the XPUB socket: 0x01/0x00 + prefix.
    def _drain_subscriptions(self, timeout_ms: int = 0) -> None:
        # The monitor first: a peer's connection is then seen no later than its
        # subscriptions, so plain subscribers are never over-counted by that race.
        self._drain_monitor()
        while self._sock.poll(timeout_ms, zmq.POLLIN):
            timeout_ms = 0
            msg = self._sock.recv()
            if not msg:
                continue
            on, prefix = msg[0] == 1, msg[1:]
            if prefix.startswith(HELLO_PREFIX):
                marker, _, count = prefix[len(HELLO_PREFIX):].partition(b"/")
                if on:
                    # "<id>/<k>": it sent k topic subscriptions first (older markers: 0).
                    self._subscribers[marker] = int(count) if count.isdigit() else 0
                else:
                    self._subscribers.pop(marker, None)
            elif on:
                self._subscriptions[prefix] = self._subscriptions.get(prefix, 0) + 1
            elif self._subscriptions.get(prefix, 0) > 0:
                self._subscriptions[prefix] -= 1

    @property
    def subscribers(self) -> int:
        """Number of sixaxis Subscribers currently known to be ready."""
        self._drain_subscriptions()
        return len(self._subscribers)

    @property
    def peers(self) -> int:
        """Connected peers (any ZeroMQ client, ready or not, counted by a socket monitor)."""
        self._drain_subscriptions()
        return len(self._peers)

    @property
    def ready_subscribers(self) -> int:
        """sixaxis Subscribers plus plain SUB clients whose subscriptions have arrived.

        A plain client sends no marker, and XPUB does not say which peer a subscription
        came from: it counts as ready when there are more connected peers than marked
        subscribers and more subscriptions than the marked ones made (at least one
        per plain client). Exact for clients that subscribe once each (the usual case);
        several plain clients with several topics each may be counted before the last
        one's subscriptions arrived.
        """
        self._drain_subscriptions()
        marked = len(self._subscribers)
        plain_peers = len(self._peers) - marked
        plain_subs = sum(self._subscriptions.values()) - sum(self._subscribers.values())
        return marked + max(0, min(plain_peers, plain_subs))

    def subscriptions(self, topic: str) -> int:
        """Subscriptions seen whose prefix matches `topic` (includes foreign SUB sockets)."""
        self._drain_subscriptions()
        t = topic.encode()
        return sum(c for p, c in self._subscriptions.items() if t.startswith(p))

    def wait_for_subscribers(self, n: int = 1, timeout: float = 5.0,
                             topic: str | None = None, *, plain: bool = False) -> bool:
        """Wait until `n` Subscribers are ready (or, with `topic`, `n` subscriptions match it).

        Returns False on timeout. A Subscriber counts once its topic subscriptions
        are in place, so messages published afterwards reach it. `plain`: count plain
        ZeroMQ SUB clients too (`ready_subscribers`).
        """
        deadline = time.monotonic() + timeout
        while True:
            if topic is not None:
                count = self.subscriptions(topic)
            else:
                count = self.ready_subscribers if plain else self.subscribers
            if count >= n:
                return True
            left = deadline - time.monotonic()
            if left <= 0:
                return False
            self._drain_subscriptions(timeout_ms=max(1, min(50, int(left * 1000))))

    def publish(self, msg: Message) -> int:
        """Set msg.header.seq (per topic and header.source) and header.publish_mono_ns
        (now), encode, send.

        Returns bytes sent (0: dropped)."""
        topic = codec.topic_of(msg)
        key = (topic, msg.header.source)
        seq = self._seqs.get(key, 0)
        msg.header.seq = seq
        msg.header.publish_mono_ns = time.monotonic_ns()
        payload = codec.encode(msg)
        self._seqs[key] = seq + 1  # only after a successful encode: no hole on bad input
        return self._send(topic, payload)

    def send_raw(self, topic: str, payload: bytes, *, stamp: bool = True) -> int:
        """Send an already encoded payload (seq, source and fields as they are).

        `stamp`: set header.publish_mono_ns to now (re-encoding the map; a payload that
        is not a readable message is sent unchanged). Returns bytes sent (0: dropped)."""
        if stamp:
            payload = codec.restamp_publish(topic, payload, time.monotonic_ns())
        return self._send(topic, payload)

    def _send(self, topic: str, payload: bytes) -> int:
        # The backlog keeps the bytes as sent live: a client catching up reads the
        # original publish time, so (its receive time - publish_mono_ns) is how late
        # the catch-up delivered it, not a fresh-looking latency.
        self._drain_subscriptions()
        if self.backlog is not None:  # kept even if the send below drops it
            key = _backlog.peek_header(topic, payload)
            if key is not None:
                self.backlog.add(topic, key[0], key[1], payload)
        frames = [topic.encode(), payload]
        while True:
            try:
                self._sock.send_multipart(frames, flags=zmq.NOBLOCK)
                break
            except zmq.Again:
                # XPUB drops per subscriber at the HWM without raising (Again is a safety
                # net) unless lossless (XPUB_NODROP): then wait for the slowest to read.
                if not self.lossless or (self.abort is not None and self.abort.is_set()):
                    self.counters["dropped"] += 1
                    return 0
                self._drain_subscriptions()
                time.sleep(0.001)  # an XPUB always polls writable: no event to wait on
        self.counters["published"] += 1
        self.counters["bytes"] += len(payload)
        return len(payload)

    def next_seq(self, topic: str, source: str = "") -> int:
        """The seq the next published message of `topic` from `source` gets."""
        return self._seqs.get((topic, source), 0)

    def _teardown(self, linger_ms: int = 0) -> None:
        if self.backlog_server is not None:
            self.backlog_server.close()
            self.backlog_server = None
        if getattr(self, "_monitor", None) is not None and not self._sock.closed:
            self._sock.disable_monitor()
            assert self._monitor is not None
            self._monitor.close(linger=0)
            self._monitor = None
        if not self._sock.closed:
            self._sock.close(linger=linger_ms)
        if self._auth is not None:
            self._auth.stop()
            self._auth = None
        if self._own_context and not self._ctx.closed:
            self._ctx.term()

    def close(self, linger_ms: int = 100) -> None:
        """Close; queued messages get up to `linger_ms` to leave."""
        self._teardown(linger_ms)

    def __enter__(self) -> Publisher:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# --- subscriber ---------------------------------------------------------------


@dataclass
class Received:
    """One received message: `message` is None and `error` says why when it did not decode."""

    topic: str
    payload: bytes
    message: Message | None
    error: str | None = None
    missed: int = 0  # messages of this topic (same source) missed just before this one
    # Latest mode: older messages of this topic (same source) that arrived and were
    # superseded by this one without being delivered (not lost on the bus).
    skipped: int = 0
    # Peek mode (Subscriber.peek): the header and sample count, the arrays left unread;
    # `message` is then None for the block topics. None when it did not decode.
    head: codec.Head | None = None


@dataclass
class GapStats:
    """Sequence accounting of one topic."""

    missed: int = 0  # messages lost (sum of seq jumps)
    events: int = 0  # number of jumps
    resets: int = 0  # seq went backwards: a publisher restarted
    last_seq: int = -1
    superseded: int = 0  # latest mode: received, then replaced by a newer one undelivered
    _next: dict[str, int] = field(default_factory=dict, repr=False)  # per header.source


class Subscriber:
    """Connects to publishers and receives messages; decode errors are counted, never raised."""

    def __init__(
        self,
        endpoints: str | Iterable[str] = (DEFAULT_ENDPOINT,),
        topics: Iterable[str] | None = None,
        *,
        curve: CurveClient | None = None,
        curve_dir: str | os.PathLike[str] | None = None,
        client_name: str = "client",
        rcvhwm: int | None = None,
        context: zmq.Context[Any] | None = None,
        latest: bool = False,
        peek: bool = False,
    ) -> None:
        """`topics` are ZeroMQ prefixes (None: everything); `curve_dir` is shorthand
        for curve=client_keys(curve_dir, client_name).

        `latest`: for a client slower than the data (a display): each `recv` first reads
        everything already queued, without decoding it, and keeps only the newest message
        of each (topic, header.source); older ones are superseded (counted in `skipped`
        and `gaps[topic].superseded`, not as missed). The client then always sees data
        no older than its own cycle, instead of working through a queue of old messages.
        The receive queue is then small (`LATEST_RCVHWM`), which bounds the client's
        memory; `rcvhwm` overrides it (default otherwise `DEFAULT_RCVHWM`).

        `peek`: read each message only as far as its header (`codec.peek`: `head` is set,
        `message` is None for the block topics, whose arrays stay unread); for a client
        that passes the payload on as it is (the recorder). Also settable later.
        """
        if rcvhwm is None:
            rcvhwm = LATEST_RCVHWM if latest else DEFAULT_RCVHWM
        if curve_dir is not None:
            if curve is not None:
                raise ValueError("give curve or curve_dir, not both")
            curve = client_keys(curve_dir, client_name)
        eps = [endpoints] if isinstance(endpoints, str) else list(endpoints)
        self._own_context = context is None
        self._ctx: zmq.Context[Any] = context if context is not None else zmq.Context()
        self._sock: zmq.Socket[bytes] = self._ctx.socket(zmq.SUB)
        try:
            self._sock.setsockopt(zmq.LINGER, 0)
            self._sock.setsockopt(zmq.RCVHWM, rcvhwm)
            if curve is not None:
                if not zmq.has("curve"):
                    raise RuntimeError("libzmq was built without CURVE support")
                public, secret = load_secret(curve.secret_file)
                self._sock.curve_secretkey = secret
                self._sock.curve_publickey = public
                self._sock.curve_serverkey = load_public(curve.server_public_file)
            self.topics: list[str] | None = None if topics is None else list(topics)
            for t in self.topics if self.topics is not None else [""]:
                self._sock.setsockopt(zmq.SUBSCRIBE, t.encode())
            self.id: str = uuid.uuid4().hex
            # Last, and with the number of topic subscriptions sent before it, so that the
            # publisher can tell them from those of plain SUB clients (ready_subscribers).
            n_topics = len(self.topics) if self.topics is not None else 1
            self._sock.setsockopt(zmq.SUBSCRIBE,
                                  HELLO_PREFIX + f"{self.id}/{n_topics}".encode())
            for ep in eps:
                try:
                    self._sock.connect(ep)
                except zmq.ZMQError as exc:
                    raise zmq.ZMQError(exc.errno, f"cannot connect to {ep}: {exc.strerror}") \
                        from exc
        except BaseException:
            self._sock.close(linger=0)
            if self._own_context:
                self._ctx.term()
            raise
        self.endpoints = eps
        self.gaps: dict[str, GapStats] = {}
        self.counters: dict[str, int] = {
            "received": 0, "decoded": 0, "decode_errors": 0, "framing_errors": 0, "bytes": 0,
        }
        self.errors_by_topic: dict[str, int] = {}
        self.latest = latest
        self.peek = peek
        # Latest mode: the newest undelivered frames per (topic, source), oldest first.
        self._newest: dict[tuple[str, str], tuple[list[bytes], int]] = {}
        self._odd = 0  # keys for frames that cannot be keyed (kept, never superseded)

    @property
    def missed(self) -> int:
        """Messages missed over all topics (sum of gaps[topic].missed)."""
        return sum(g.missed for g in self.gaps.values())

    def recv(self, timeout: float | None = 1.0) -> Received | None:
        """Next message, or None after `timeout` seconds (None: wait forever; 0: poll).

        In latest mode: the oldest of the newest messages per (topic, source)."""
        ms = -1 if timeout is None else max(0, int(timeout * 1000))
        if self.latest:
            return self._recv_latest(ms)
        if not self._sock.poll(ms, zmq.POLLIN):
            return None
        return self._process(self._sock.recv_multipart())

    def _recv_latest(self, ms: int) -> Received | None:
        if not self._newest and not self._sock.poll(ms, zmq.POLLIN):
            return None
        # Bounded drain: a publisher faster than even the bare receive must not keep
        # this loop from ever returning.
        deadline = time.monotonic() + LATEST_DRAIN_S
        while self._sock.poll(0, zmq.POLLIN):
            frames = self._sock.recv_multipart()
            key = self._latest_key(frames)
            old = self._newest.pop(key, None)
            skipped = 0
            if old is not None:
                skipped = old[1] + 1
                self._supersede(key[0], old[0])
            self._newest[key] = (frames, skipped)  # re-inserted: ordered by arrival
            if time.monotonic() > deadline:
                break
        if not self._newest:
            return None
        key = next(iter(self._newest))
        frames, skipped = self._newest.pop(key)
        rx = self._process(frames)
        rx.skipped = skipped
        return rx

    def _latest_key(self, frames: list[bytes]) -> tuple[str, str]:
        if len(frames) == 2:
            try:
                topic = frames[0].decode("utf-8")
            except UnicodeDecodeError:
                topic = ""
            if topic:
                # The header only (arrays stay opaque): cheap beside a full decode.
                head = _backlog.peek_header(topic, frames[1])
                if head is not None:
                    return topic, head[0]
        self._odd += 1  # malformed or unkeyed: delivered as it is, never superseded
        return "", f"\x00{self._odd}"

    def _supersede(self, topic: str, frames: list[bytes]) -> None:
        """Account a message that is replaced undelivered: received, seq seen, not missed."""
        self.counters["received"] += 1
        self.counters["bytes"] += len(frames[1])
        head = _backlog.peek_header(topic, frames[1])
        if head is not None:
            self._account(topic, head[1], head[0])
        g = self.gaps.setdefault(topic, GapStats())
        g.superseded += 1

    def _process(self, frames: list[bytes]) -> Received:
        self.counters["received"] += 1
        if len(frames) != 2:
            self.counters["framing_errors"] += 1
            return Received("", b"".join(frames[1:]), None,
                            f"expected 2 frames [topic, payload], got {len(frames)}")
        raw_topic, payload = frames
        self.counters["bytes"] += len(payload)
        try:
            topic = raw_topic.decode("utf-8")
        except UnicodeDecodeError:
            self.counters["framing_errors"] += 1
            return Received(raw_topic.decode("utf-8", "replace"), payload, None,
                            "topic frame is not UTF-8")
        if self.peek:
            return self._process_peek(topic, payload)
        try:
            msg = codec.decode(topic, payload)
        except codec.DecodeError as exc:
            return self._rejected(topic, payload, exc)
        self.counters["decoded"] += 1
        return Received(topic, payload, msg, None,
                        self._account(topic, msg.header.seq, msg.header.source))

    def _process_peek(self, topic: str, payload: bytes) -> Received:
        try:
            head = codec.peek(topic, payload)
        except codec.DecodeError as exc:
            return self._rejected(topic, payload, exc)
        self.counters["decoded"] += 1
        return Received(topic, payload, head.message, None,
                        self._account(topic, head.header.seq, head.header.source), head=head)

    def _rejected(self, topic: str, payload: bytes, exc: codec.DecodeError) -> Received:
        self.counters["decode_errors"] += 1
        self.errors_by_topic[topic] = self.errors_by_topic.get(topic, 0) + 1
        # A rejected message was still sent: when its header can be read, account its
        # seq, so that it is counted once (rejected), not a second time as missed.
        peek = codec.peek_seq(payload)
        missed = self._account(topic, *peek) if peek is not None else 0
        return Received(topic, payload, None, str(exc), missed)

    def _account(self, topic: str, seq: int, src: str) -> int:
        g = self.gaps.get(topic)
        if g is None:
            g = self.gaps[topic] = GapStats()
        expected = g._next.get(src)
        missed = 0
        if expected is not None:
            if seq > expected:
                missed = seq - expected
                g.missed += missed
                g.events += 1
            elif seq < expected:
                g.resets += 1
        g._next[src] = seq + 1
        g.last_seq = seq
        return missed

    def close(self) -> None:
        self._sock.close(linger=0)
        if self._own_context and not self._ctx.closed:
            self._ctx.term()

    def __enter__(self) -> Subscriber:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
