"""Live lines for a person watching `sixaxis run`: what the daemon is doing, once a second.

The figures and the line are `sixaxis.liveline`'s (shared with `sixaxis tap --stats`);
this is the subscriber that feeds them and prints.
"""

from __future__ import annotations

import sys
import time
from typing import TextIO

from sixaxis.liveline import PeriodStats, format_line, terminal_width
from wire import bus


class LiveView:
    """Subscribes to the daemon's endpoints and prints one summary line per tick."""

    def __init__(self, endpoints: list[str], out: TextIO = sys.stdout, *,
                 period_s: float = 1.0, vertical: int = 0) -> None:
        self.sub = bus.Subscriber(endpoints, topics=["raw/forces", "raw/imu", "decoded",
                                                     "status", "gap"])
        self.out = out
        self.stats = PeriodStats(period_s, vertical)
        self.started = time.monotonic()

    def poll(self, timeout: float) -> None:
        """Take every message waiting (the first wait up to `timeout` s)."""
        wait = timeout
        for _ in range(100_000):
            item = self.sub.recv(timeout=wait)
            wait = 0.0
            if item is None:
                return
            if item.message is not None:
                self.stats.take(item.message)

    def tick(self) -> None:
        self.poll(0.0)
        now = time.monotonic()
        fields = self.stats.snapshot(now - self.started, self.sub.missed)
        width = terminal_width(self.out)
        print(format_line(fields, width), file=self.out, flush=True)
        for p in self.stats.problems[-3:]:
            line = f"        ! {p}"
            print(line if width is None else line[:width], file=self.out, flush=True)
        self.stats.problems.clear()

    def close(self) -> None:
        self.sub.close()
