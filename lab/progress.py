"""Progress of long work: a bar with rate and ETA on a terminal, plain lines otherwise.

On a terminal the bar is redrawn in place at most 5 times a second; into a pipe or a
journal (not a TTY) it prints a plain line every `plain_every_s` seconds and at the
end, so a log shows progress without a flood of carriage returns.
"""

from __future__ import annotations

import sys
import time
from typing import TextIO

BAR_WIDTH = 24


class Progress:
    """`Progress("redecode", total=n, unit="files")`; call `update(done)`, then `close()`.

    `total` 0 means unknown (no bar, no ETA). `enabled=False` prints nothing (--quiet).
    It is also the `(done, total)` callable that `recording.reader` progress takes.
    """

    def __init__(self, label: str, total: float = 0.0, unit: str = "", *,
                 stream: TextIO | None = None, enabled: bool = True,
                 plain_every_s: float = 5.0, scale: float = 1.0) -> None:
        self.label = label
        self.total = float(total)
        self.unit = unit
        self.scale = scale  # shown value = done / scale (e.g. 1e6 for MB)
        self.stream = stream if stream is not None else sys.stderr
        self.enabled = enabled
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self.plain_every_s = plain_every_s
        self.t0 = time.monotonic()
        self.done = 0.0
        self._last = -1e9
        self._shown = -1.0  # the `done` last drawn

    def __call__(self, done: float, total: float | None = None) -> None:
        self.update(done, total)

    def advance(self, n: float = 1.0) -> None:
        self.update(self.done + n)

    def update(self, done: float, total: float | None = None) -> None:
        if total is not None:
            self.total = float(total)
        self.done = float(done)
        now = time.monotonic()
        period = 0.2 if self.tty else self.plain_every_s
        finished = self.total > 0 and self.done >= self.total
        if not self.enabled or self.done == self._shown:
            return
        if now - self._last < period and not finished:
            return
        self._emit(now)

    def line(self, now: float | None = None) -> str:
        """The progress text (no bar): done of total, percent, rate and ETA."""
        now = time.monotonic() if now is None else now
        elapsed = max(now - self.t0, 1e-9)
        rate = self.done / elapsed
        unit = f" {self.unit}" if self.unit else ""
        shown = self.done / self.scale
        if self.total > 0:
            pct = 100.0 * self.done / self.total
            eta = (self.total - self.done) / rate if rate > 0 else float("inf")
            eta_s = _clock(eta) if eta != float("inf") else "?"
            return (f"{shown:.4g} of {self.total / self.scale:.4g}{unit} ({pct:5.1f} %), "
                    f"{rate / self.scale:.3g}{unit}/s, ETA {eta_s}")
        return f"{shown:.4g}{unit}, {rate / self.scale:.3g}{unit}/s, {_clock(elapsed)} elapsed"

    def _emit(self, now: float) -> None:
        self._last, self._shown = now, self.done
        text = self.line(now)
        if self.tty:
            bar = ""
            if self.total > 0:
                filled = int(BAR_WIDTH * min(self.done / self.total, 1.0))
                bar = "[" + "#" * filled + "-" * (BAR_WIDTH - filled) + "] "
            print(f"\r{self.label}: {bar}{text}\x1b[K", end="", file=self.stream, flush=True)
        else:
            print(f"{self.label}: {text}", file=self.stream, flush=True)

    def close(self) -> None:
        """Draw the final state (once) and end the terminal line."""
        if not self.enabled:
            return
        if self.done != self._shown:
            self._emit(time.monotonic())
        if self.tty:
            print(file=self.stream, flush=True)
        self.enabled = False


def _clock(seconds: float) -> str:
    s = round(seconds)
    h, rem = divmod(s, 3600)
    m, s = divmod(rem, 60)
    return f"{h}:{m:02d}:{s:02d}" if h else f"{m}:{s:02d}"
