"""`sixaxis tap`: watch the bus from a terminal (live values, rates, gaps, once a second)."""

from __future__ import annotations

import argparse
import signal
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from types import FrameType
from typing import TYPE_CHECKING, TextIO

import numpy as np

from wire import bus, codec
from wire.messages import DecodedBlock, ForceBlock, Gap, ImuBlock, Message, Status, ViewSample

if TYPE_CHECKING:
    from sixaxis.liveline import PeriodStats

NAME = "tap"
HELP = "print live values, message/sample rates and gaps of the bus, about once a second"


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--endpoint", action="append", default=None, metavar="URL",
                        help=f"publisher to connect to (repeatable; default "
                             f"{bus.DEFAULT_ENDPOINT})")
    parser.add_argument("--topic", action="append", default=None, metavar="T",
                        help=f"topic to show (repeatable; default all: {', '.join(codec.TOPICS)})")
    parser.add_argument("--duration", type=float, default=None, metavar="S",
                        help="stop after S seconds (default: until Ctrl-C)")
    parser.add_argument("--interval", type=float, default=1.0, metavar="S",
                        help="seconds between reports (default 1)")
    parser.add_argument("--latest", action="store_true",
                        help="keep only the newest message per topic (a slow terminal sees "
                             "fresh data; older ones are counted as superseded, not missed)")
    parser.add_argument("--stats", type=float, nargs="?", const=1.0, default=None,
                        metavar="PERIOD",
                        help="instead of the per-topic report, one line every PERIOD seconds "
                             "(default 1) with the statistics of `sixaxis run`'s live line over "
                             "the last PERIOD s of samples: RMS and peak of |a| and |e|, "
                             "attitude, channels, IMU, recorder, lags; without --endpoint it "
                             "connects to the daemon's three publishers (of --config)")
    parser.add_argument("--config", metavar="FILE", default=None,
                        help="with --stats: the daemon configuration whose endpoints and "
                             "gravity to use (default: the built-in one)")
    parser.add_argument("--keys", type=Path, default=None, metavar="DIR",
                        help="CurveZMQ: key directory made by `sixaxis keygen`")
    parser.add_argument("--client", default="client", metavar="NAME",
                        help="CurveZMQ: client key pair name in DIR (default 'client')")


def _samples(msg: Message) -> int:
    if isinstance(msg, ForceBlock):
        return int(msg.volts.shape[0])
    if isinstance(msg, ImuBlock | DecodedBlock):
        return int(msg.acc.shape[0])
    return 1 if isinstance(msg, ViewSample) else 0


def _vec(v: np.ndarray | list[float]) -> str:
    return "[" + " ".join(f"{x:+.4g}" for x in v) + "]"


@dataclass
class TopicStats:
    messages: int = 0
    samples: int = 0
    errors: int = 0
    # Counts at the previous report, for the rates over the last interval.
    prev_messages: int = 0
    prev_samples: int = 0
    last: Message | None = None
    last_error: str = ""
    events: list[str] = field(default_factory=list)  # status/gap lines since the last report


class Tap:
    """The state behind the report: per-topic counts and the latest message of each."""

    def __init__(self, sub: bus.Subscriber, out: TextIO,
                 period_stats: PeriodStats | None = None) -> None:
        self.sub = sub
        self.out = out
        self.period_stats = period_stats  # --stats: the live line instead of the report
        self.stats: dict[str, TopicStats] = {}
        self.started = time.monotonic()
        self.last_report = self.started

    def take(self, item: bus.Received) -> None:
        st = self.stats.setdefault(item.topic, TopicStats())
        if item.message is None:
            st.errors += 1
            st.last_error = item.error or "?"
            return
        msg = item.message
        if self.period_stats is not None:
            self.period_stats.take(msg)
        st.messages += 1
        st.samples += _samples(msg)
        st.last = msg
        if isinstance(msg, Status) and msg.level != "info":
            st.events.append(f"[{msg.level}] {msg.component}: {msg.text}")
        elif isinstance(msg, Gap):
            st.events.append(f"{msg.stream}: {msg.lost} samples lost before "
                             f"{msg.header.first_sample} ({msg.reason})")

    def report(self) -> None:
        now = time.monotonic()
        dt = max(now - self.last_report, 1e-9)
        self.last_report = now
        if self.period_stats is not None:
            self._stats_line(now)
            return
        c = self.sub.counters
        lines = [f"--- {now - self.started:7.1f} s  received {c['received']}  "
                 f"decode errors {c['decode_errors'] + c['framing_errors']}"]
        if not self.stats:
            lines.append(f"  (no messages yet from {', '.join(self.sub.endpoints)})")
        for topic in sorted(self.stats):
            st = self.stats[topic]
            g = self.sub.gaps.get(topic, bus.GapStats())
            mrate = (st.messages - st.prev_messages) / dt
            srate = (st.samples - st.prev_samples) / dt
            st.prev_messages, st.prev_samples = st.messages, st.samples
            line = f"  {topic:<11} {mrate:7.1f} msg/s"
            if srate or st.samples:
                line += f" {srate:9.1f} samples/s"
            line += f"  gaps {g.events} ({g.missed} msgs missed)"
            if g.superseded:
                line += f"  superseded {g.superseded}"
            age = self._age_ms(st.last)
            if age is not None:
                line += f"  age {age:.0f} ms"
            if g.resets:
                line += f" restarts {g.resets}"
            if st.errors:
                line += f"  errors {st.errors} (last: {st.last_error[:60]})"
            lines.append(line)
            detail = self._detail(st.last)
            if detail:
                lines.append("      " + detail)
            lines.extend(f"      ! {e}" for e in st.events[-3:])
            st.events.clear()
        print("\n".join(lines), file=self.out, flush=True)

    def _stats_line(self, now: float) -> None:
        from sixaxis.liveline import format_line, terminal_width

        assert self.period_stats is not None
        fields = self.period_stats.snapshot(now - self.started, self.sub.missed)
        width = terminal_width(self.out)
        lines = [format_line(fields, width)]
        lines += [f"        ! {p}" for p in self.period_stats.problems[-3:]]
        self.period_stats.problems.clear()
        print("\n".join(x if width is None else x[:width] for x in lines), file=self.out,
              flush=True)

    @staticmethod
    def _age_ms(msg: Message | None) -> float | None:
        """How old the newest message shown was when published (same host clocks), ms."""
        if msg is None or msg.header.publish_mono_ns < 0:
            return None
        return (time.monotonic_ns() - msg.header.publish_mono_ns) / 1e6

    @staticmethod
    def _detail(msg: Message | None) -> str:
        if isinstance(msg, DecodedBlock) and msg.acc.shape[0]:
            return (f"acc {_vec(msg.acc[-1])} m/s^2  eps {_vec(msg.eps[-1])} rad/s^2  "
                    f"flags 0x{int(msg.flags[-1]):x}")
        if isinstance(msg, ForceBlock) and msg.volts.size:
            v = msg.volts
            with np.errstate(all="ignore"):
                return (f"volts min {np.nanmin(v):+.4g} mean {np.nanmean(v):+.4g} "
                        f"max {np.nanmax(v):+.4g} V  rms/ch "
                        + " ".join(f"{x:.3g}" for x in np.sqrt(np.nanmean(v * v, axis=0)))
                        + f"  saturated {int(msg.saturated.sum())}")
        if isinstance(msg, ImuBlock) and msg.acc.shape[0]:
            return f"acc {_vec(msg.acc[-1])} m/s^2  gyro {_vec(msg.gyro[-1])} rad/s"
        if isinstance(msg, ViewSample):
            return f"acc {_vec(msg.acc)} m/s^2  eps {_vec(msg.eps)} rad/s^2"
        if isinstance(msg, Status):
            return f"last: [{msg.level}] {msg.component}: {msg.text}"
        return ""


def run(args: argparse.Namespace) -> int:
    endpoints: list[str] = args.endpoint or [bus.DEFAULT_ENDPOINT]
    period_stats = None
    if args.stats is not None:
        if not args.stats > 0:
            print(f"sixaxis tap: --stats: expected a period in seconds > 0, got {args.stats}",
                  file=sys.stderr)
            return 2
        from sixaxis.commands._common import load_config
        from sixaxis.liveline import PeriodStats, config_endpoints, config_vertical

        cfg = load_config(args)
        if cfg is None:
            return 2
        endpoints = args.endpoint or config_endpoints(cfg)
        period_stats = PeriodStats(args.stats, config_vertical(cfg))
        args.interval = args.stats
    curve = None if args.keys is None else bus.client_keys(args.keys, args.client)
    try:
        sub = bus.Subscriber(endpoints, topics=args.topic, curve=curve, latest=args.latest)
    except (bus.KeyFileError, ValueError, RuntimeError) as exc:
        print(f"sixaxis tap: {exc}", file=sys.stderr)
        return 2

    stop = False

    def on_signal(signum: int, frame: FrameType | None) -> None:
        nonlocal stop
        stop = True

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    tap = Tap(sub, sys.stdout, period_stats)
    head = f"tap: {', '.join(endpoints)}  topics: {', '.join(args.topic or ['all'])}"
    if period_stats is not None:  # the live line's rule: never wrap
        from sixaxis.liveline import terminal_width

        head = head[:terminal_width(sys.stdout) or len(head)]
    print(head, flush=True)
    end = None if args.duration is None else tap.started + args.duration
    try:
        while not stop:
            now = time.monotonic()
            if end is not None and now >= end:
                break
            next_report = tap.last_report + args.interval
            if now >= next_report:
                tap.report()
                continue
            wait = min(next_report, end if end is not None else next_report) - now
            item = sub.recv(timeout=min(wait, 0.1))  # short: a signal is noticed quickly
            while item is not None:
                tap.take(item)
                if time.monotonic() >= next_report:
                    break
                item = sub.recv(timeout=0)
        tap.report()
    finally:
        sub.close()
    return 0
