"""`sixaxis run`: the whole daemon in one command, each service in its own process.

The supervisor plays systemd for its children: it hands them its own
NOTIFY_SOCKET, waits for READY=1 from each before starting the next, expects
WATCHDOG=1 pings, restarts a child that dies or hangs (with backoff), and stops
them upstream first (acquire, then decode, then record) so that every message in
flight reaches the recorder. Under systemd itself, the three services run as
separate units instead (systemd/), with the same code.

Restarts are rate-limited like systemd's StartLimitIntervalSec/StartLimitBurst: a
child gives up the run only after `burst` failures within `interval_s` (a sliding
window), so a child that dies once an hour is restarted for months. The backoff
grows with the failures inside the window only.
"""

from __future__ import annotations

import logging
import os
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from sixaxis import sdnotify

log = logging.getLogger("sixaxis.run")

WATCHDOG_S = 10.0  # children ping every half of this
# Defaults of the restart limit, the same as the units' StartLimitIntervalSec/StartLimitBurst
# (systemd/*.service), and of the stop timeout, their TimeoutStopSec.
RESTART_INTERVAL_S = 300.0
RESTART_BURST = 10
STOP_TIMEOUT_S = 15.0
SUPERVISOR_PID_ENV = "SIXAXIS_SUPERVISOR_PID"
_PR_SET_PDEATHSIG = 1


def follow_supervisor() -> None:
    """In a child of `sixaxis run`: get SIGTERM when the supervisor dies, even by SIGKILL,
    so that no service is left running on its own. Linux only; elsewhere a no-op."""
    pid = os.environ.get(SUPERVISOR_PID_ENV)
    if not pid or not sys.platform.startswith("linux"):
        return
    import ctypes

    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(_PR_SET_PDEATHSIG, int(signal.SIGTERM), 0, 0, 0)
    except (OSError, AttributeError):
        return
    if os.getppid() != int(pid):  # it died before prctl took effect
        os.kill(os.getpid(), signal.SIGTERM)


@dataclass
class Child:
    name: str
    argv: list[str]
    proc: subprocess.Popen[bytes] | None = None
    ready: bool = False
    last_ping: float = 0.0
    restarts: int = 0  # over the whole run (for the log); the limit counts `failures`
    failures: deque[float] = field(default_factory=deque)  # monotonic times, sliding window
    next_start: float = 0.0
    status: str = ""
    exit_codes: list[int] = field(default_factory=list)
    ends_run: bool = False  # a clean exit (code 0) ends the run: a finite source is done


# The decode service compiles its kernels before READY: 27 s on a new installation of an
# idle machine, over 60 s seen on a loaded one (cached afterwards: under 1 s).
READY_TIMEOUT_S = 180.0


class Supervisor:
    """Start, watch and stop the daemon's processes."""

    def __init__(
        self, children: list[Child], ready_timeout_s: float = READY_TIMEOUT_S,
        restart_burst: int = RESTART_BURST, restart_interval_s: float = RESTART_INTERVAL_S,
        stop_timeout_s: float = STOP_TIMEOUT_S, restart_delay_s: float = 1.0,
    ) -> None:
        self.children = children
        self.ready_timeout_s = ready_timeout_s
        self.restart_burst = restart_burst
        self.restart_interval_s = restart_interval_s
        self.stop_timeout_s = stop_timeout_s
        self.restart_delay_s = restart_delay_s  # doubled per failure in the window, <= 30 s
        self._dir = tempfile.TemporaryDirectory(prefix="sixaxis-run-")
        self.notify_path = str(Path(self._dir.name) / "notify.sock")
        self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self._sock.bind(self.notify_path)
        self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_PASSCRED, 1)
        self._sock.settimeout(0.1)
        self.failed: str | None = None
        self.finished: str | None = None  # why the run ended by itself

    # -- notifications from children -------------------------------------------------
    def _child_by_pid(self, pid: int) -> Child | None:
        for c in self.children:
            if c.proc is not None and c.proc.pid == pid:
                return c
        return None

    def poll_notify(self, timeout: float) -> None:
        """Read child notifications for up to `timeout` s."""
        end = time.monotonic() + timeout
        while True:
            remaining = end - time.monotonic()
            if remaining <= 0:
                return
            self._sock.settimeout(remaining)
            try:
                data, ancdata, _, _ = self._sock.recvmsg(4096, socket.CMSG_SPACE(12))
            except TimeoutError:
                return
            pid = -1
            for level, kind, payload in ancdata:
                if level == socket.SOL_SOCKET and kind == socket.SCM_CREDENTIALS:
                    pid = int.from_bytes(payload[:4], sys.byteorder)
            child = self._child_by_pid(pid)
            if child is None:
                continue
            for line in data.decode("utf-8", "replace").splitlines():
                key, _, value = line.partition("=")
                if key == "READY" and value == "1":
                    child.ready = True
                    child.last_ping = time.monotonic()
                elif key == "WATCHDOG" and value == "1":
                    child.last_ping = time.monotonic()
                elif key == "STATUS":
                    child.status = value

    # -- lifecycle ----------------------------------------------------------------------
    def _spawn(self, child: Child) -> None:
        env = dict(os.environ)
        env["NOTIFY_SOCKET"] = self.notify_path
        env["WATCHDOG_USEC"] = str(int(WATCHDOG_S * 1e6))
        env.pop("WATCHDOG_PID", None)
        env["PYTHONUNBUFFERED"] = "1"
        env[SUPERVISOR_PID_ENV] = str(os.getpid())
        child.ready = False
        child.last_ping = time.monotonic()
        child.proc = subprocess.Popen(child.argv, env=env)
        log.info("started %s (pid %d): %s", child.name, child.proc.pid, " ".join(child.argv))

    def start(self) -> bool:
        """Start the children in order, each after the previous one is ready."""
        for child in self.children:
            self._spawn(child)
            deadline = time.monotonic() + self.ready_timeout_s
            while not child.ready:
                self.poll_notify(0.1)
                assert child.proc is not None
                code = child.proc.poll()
                if code == 0 and child.ends_run:
                    # Done before its READY was read (the kernel reports a dead sender's
                    # pid as 0, so that READY cannot be told apart): a short replay.
                    self.finished = f"{child.name} finished"
                    break
                if code is not None:
                    self.failed = f"{child.name} exited with code {code} before it was ready"
                    return False
                if time.monotonic() > deadline:
                    self.failed = f"{child.name} not ready after {self.ready_timeout_s:.0f} s"
                    return False
        sdnotify.notify("READY=1")
        return True

    def check(self) -> None:
        """Restart a child that died or stopped pinging; give up after `restart_burst`
        failures within `restart_interval_s`."""
        now = time.monotonic()
        for child in self.children:
            assert child.proc is not None
            code = child.proc.poll()
            hung = child.ready and now - child.last_ping > WATCHDOG_S
            if code is None and not hung:
                continue
            if code is None:  # hung: kill it like systemd's watchdog would
                log.error("%s missed its watchdog (%.0f s): killing it", child.name, WATCHDOG_S)
                child.proc.send_signal(signal.SIGABRT)
                try:
                    child.proc.wait(5)
                except subprocess.TimeoutExpired:
                    child.proc.kill()
                    child.proc.wait()
                code = child.proc.returncode
            if code == 0 and child.ends_run:
                self.finished = f"{child.name} finished"
                return
            if child.next_start == 0.0:
                child.exit_codes.append(code)
                window = child.failures
                window.append(now)
                while window and now - window[0] > self.restart_interval_s:
                    window.popleft()
                if len(window) >= self.restart_burst:
                    self.failed = (
                        f"{child.name} failed {len(window)} times within "
                        f"{self.restart_interval_s:g} s (last code {code})"
                    )
                    return
                delay = min(30.0, self.restart_delay_s * 2 ** (len(window) - 1))
                log.error("%s exited with code %s: restarting in %.1f s (%d of %d failures "
                          "allowed within %g s)", child.name, code, delay, len(window),
                          self.restart_burst - 1, self.restart_interval_s)
                child.next_start = now + delay
            elif now >= child.next_start:
                child.restarts += 1
                child.next_start = 0.0
                self._spawn(child)

    def stop(self, timeout_s: float | None = None) -> dict[str, int | None]:
        """SIGTERM each child in reverse start order (upstream first) and wait for it.

        Children are started downstream first (record, decode, acquire) so that nothing
        published is missed, and stopped upstream first so that everything drains.
        Notifications are read all along: a child whose notification queue is full
        must not wait on us while we wait on it (sdnotify drops rather than blocks,
        but a reader keeps its STATUS= lines and watchdog pings flowing).
        """
        timeout_s = self.stop_timeout_s if timeout_s is None else timeout_s
        sdnotify.notify("STOPPING=1")
        codes: dict[str, int | None] = {}
        for child in reversed(self.children):
            if child.proc is None:
                codes[child.name] = None
                continue
            if child.proc.poll() is None:
                t0 = time.monotonic()
                child.proc.send_signal(signal.SIGTERM)
                while child.proc.poll() is None and time.monotonic() - t0 < timeout_s:
                    self.poll_notify(0.05)
                if child.proc.poll() is None:
                    log.error("%s did not stop in %.0f s: killing it", child.name, timeout_s)
                    child.proc.kill()
                    child.proc.wait()
                else:
                    log.info("%s stopped in %.1f s (code %s)", child.name,
                             time.monotonic() - t0, child.proc.returncode)
            codes[child.name] = child.proc.returncode
        self._sock.close()
        self._dir.cleanup()
        return codes

    def run(
        self,
        stop: threading.Event,
        duration_s: float | None,
        tick: Callable[[], None] | None = None,
        tick_period_s: float = 1.0,
    ) -> bool:
        """Supervise until `stop`, the duration, or a failure; True when no failure."""
        started = time.monotonic()
        next_tick = started + tick_period_s
        while not stop.is_set() and self.failed is None and self.finished is None:
            if duration_s is not None and time.monotonic() - started >= duration_s:
                break
            self.poll_notify(0.1)
            self.check()
            if time.monotonic() >= next_tick:
                next_tick += tick_period_s
                sdnotify.notify("WATCHDOG=1")
                if tick is not None:
                    tick()
        return self.failed is None
