"""Test helper: a `sixaxis run` in the background, its stdout and stderr collected by
threads, and waits on what it prints (conditions polled against generous deadlines,
never fixed sleeps: a loaded 2-core machine may be several times slower than a quiet one).
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

# The counters at the end of a live line (docs/live-line.md): samples received so far.
COUNTS = re.compile(r"\braw\s+(\d+) dec\s+(\d+) imu\s+(\d+)  gaps (\d+)$")


@dataclass
class Run:
    proc: subprocess.Popen[str]
    err: list[str] = field(default_factory=list)
    outs: list[str] = field(default_factory=list)
    pumps: list[threading.Thread] = field(default_factory=list)
    out: str = ""

    def log_tail(self) -> str:
        return "".join(self.err[-30:]) + "".join(self.outs[-5:])

    def wait_until(self, what: str, done: Callable[[], bool], timeout: float = 180.0) -> None:
        deadline = time.monotonic() + timeout
        while not done():
            ended = self.proc.poll() is not None
            if ended or time.monotonic() > deadline:
                for t in self.pumps if ended else ():
                    t.join(10)  # the last lines it printed
                if done():
                    return
                raise AssertionError(f"{what}: not within {timeout:g} s "
                                     f"(exit code {self.proc.poll()}):\n{self.log_tail()}")
            time.sleep(0.05)

    def count(self, pattern: str) -> int:
        """Lines of stderr (the services' logs) matching `pattern`."""
        return sum(bool(re.search(pattern, line)) for line in list(self.err))

    def wait_for(self, pattern: str, times: int = 1, timeout: float = 180.0) -> None:
        """Until `pattern` is in `times` lines of stderr."""
        self.wait_until(f"{times} x {pattern!r} in the log",
                        lambda: self.count(pattern) >= times, timeout)

    def pid_of(self, name: str, after: int = 0, timeout: float = 180.0) -> int:
        """The pid of the `after`-th start of child `name` (0: the first)."""
        def pids() -> list[int]:
            return [int(m.group(1)) for line in list(self.err)
                    if (m := re.search(rf"started {name} \(pid (\d+)\)", line))]
        self.wait_until(f"start {after + 1} of {name}", lambda: len(pids()) > after, timeout)
        return pids()[after]

    def counts(self) -> tuple[int, int, int, int]:
        """(raw, dec, imu, gaps) of the newest live line; zeros before the first."""
        for line in reversed(list(self.outs)):
            if m := COUNTS.search(line.rstrip("\n")):
                raw, dec, imu, gaps = (int(g) for g in m.groups())
                return raw, dec, imu, gaps
        return 0, 0, 0, 0

    def wait_samples(self, stream: str, at_least: int, timeout: float = 180.0) -> None:
        """Until the live line's count of `stream` ("raw", "dec", "imu") reaches it."""
        k = ("raw", "dec", "imu").index(stream)
        self.wait_until(f"{at_least} {stream} samples on the live line",
                        lambda: self.counts()[k] >= at_least, timeout)

    def finish(self, timeout: float = 180.0) -> int:
        code = self.proc.wait(timeout)
        for t in self.pumps:
            t.join(10)
        self.out = "".join(self.outs)
        return code

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()  # its children follow it (PDEATHSIG)
            self.proc.wait()


def start_run(cfg: Path, *args: str, cwd: Path | None = None) -> Run:
    """`sixaxis run --config cfg *args`; without --quiet it prints every field of the
    live line (its output is a pipe; COLUMNS left out of the environment)."""
    env = {k: v for k, v in os.environ.items() if k != "COLUMNS"}
    env["PYTHONUNBUFFERED"] = "1"
    proc = subprocess.Popen([sys.executable, "-m", "sixaxis.cli", "run", "--config", str(cfg),
                             *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, env=env, cwd=cwd)
    run = Run(proc)

    def pump(stream: object, into: list[str]) -> None:
        for line in stream:  # type: ignore[attr-defined]
            into.append(line)

    for stream, into in ((proc.stderr, run.err), (proc.stdout, run.outs)):
        t = threading.Thread(target=pump, args=(stream, into), daemon=True)
        t.start()
        run.pumps.append(t)
    return run
