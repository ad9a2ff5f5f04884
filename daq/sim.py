"""Simulated force source: the virtual prototype behind a charge-amplifier model.

``sim://paper-table1?rate=1000&realtime=true&seed=1&noise=0.0002&tau=10&block_ms=100``

Motion from `decoder.simulate.MotionStream` (the scenario the sim IMU uses too),
branch forces from `decoder.forward_forces`, volts from `daq.charge_amp`. With
`ac=true` (the default, like real piezo chains) the voltages carry only the
changes of force since the start, decaying with `tau`: the decoder then sees
only the AC part (gravity and any constant force are gone). `ac=false` is an
ideal DC-coupled chain, what the daemon's self-check uses to compare decoded
and true motion (`truth`).
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from config.calibration import Calibration, default_calibration, resolve
from config.urls import Option, SourceURLError, parse
from daq.base import ForceEvent, ForceSource, default_block_ms
from daq.charge_amp import ChargeAmpChain
from wire.messages import F64, ForceBlock, Header

log = logging.getLogger(__name__)

SCHEME = "sim"
# Resuming after a restart integrates the motion over the samples skipped (exactly the
# same orientation as an uninterrupted stream); beyond this much stream time (cost
# ~10 us/sample) it jumps instead, keeping the orientation of the last sample read.
FAST_FORWARD_MAX_S = 600.0
USAGE = ("sim://SCENARIO?rate=HZ&realtime=true|false&seed=N&noise=V_RMS&ac=true|false"
         "&tau=S&block_ms=MS&dead=CH[,CH...]&model=PRESET&duration=S&rest_s=S&nominal=false"
         "&speed=X")
OPTIONS: dict[str, Option] = {
    "rate": Option(float, 1000.0, "sample rate, Hz"),
    "realtime": Option(bool, True, "pace blocks to the wall clock; false = as fast as read()"),
    "seed": Option(int, 1, "noise seed"),
    "noise": Option(float, 0.0002, "white noise at the amplifier output, V RMS"),
    "ac": Option(bool, True, "AC coupling (first-order high-pass); false = ideal DC"),
    "tau": Option(float, 10.0, "AC coupling time constant, s (inf = DC)"),
    "block_ms": Option(float, None, "block length, ms (default 100, 50 above 100 kHz)"),
    "dead": Option(str, "", "channels (0-11, comma separated) that read only noise"),
    "model": Option(str, "", "sensor model preset; empty = the daemon's preset or paper-sim"),
    "duration": Option(float, 0.0, "stop (EOFError) after this many seconds; 0 = endless"),
    "rest_s": Option(float, 0.0, "seconds at rest before the scenario starts (for a tare)"),
    # A wrong calibration file then mis-scales the recorded newtons (sixaxis calibrate's
    # tests); by default the simulated chain is exactly what the calibration says.
    "nominal": Option(bool, False, "the simulated amplifiers are the nominal chain "
                      "(0.5 V/N, no offset) whatever calibration the acquisition applies"),
    # Minutes of slow motion (a wave buoy) in seconds of a test. Sample times stay on the
    # stream's own axis (index / rate), as a replay at --speed X stamps them.
    "speed": Option(float, 1.0, "with realtime: stream seconds per wall-clock second"),
}


@dataclass
class SimTruth:
    """The true motion and forces behind the last block (for self-checks and tests)."""

    first_sample: int
    t: F64  # (N,) s since the start
    acc: F64  # (N, 3) m/s^2, ground frame
    eps: F64  # (N, 3) rad/s^2, ground frame
    quat: F64  # (N, 4) [x, y, z, w]
    body_rate: F64  # (N, 3) rad/s, pedestal frame
    forces: F64  # (N, 12) N, branch forces before the charge amplifiers


class SimForceSource(ForceSource):
    """12 simulated charge-amplifier voltages of a scenario."""

    def __init__(self, url: str, calibration: Calibration | str | None = None,
                 preset: str | None = None) -> None:
        from decoder.simulate import SCENARIOS

        su = parse(url, SCHEME, OPTIONS, USAGE)
        o = su.options
        errors: list[str] = []
        block_ms = o["block_ms"] if o["block_ms"] is not None else default_block_ms(o["rate"])
        if su.target not in SCENARIOS:
            errors.append(f"unknown scenario {su.target!r} (known: {', '.join(SCENARIOS)})")
        if not o["rate"] > 0:
            errors.append(f"rate={o['rate']}: expected > 0")
        if not o["tau"] > 0:
            errors.append(f"tau={o['tau']}: expected > 0 (inf for DC coupling)")
        if not 1 <= block_ms <= 10000:
            errors.append(f"block_ms={block_ms}: expected 1..10000")
        if not (o["rest_s"] >= 0 and math.isfinite(o["rest_s"])):
            errors.append(f"rest_s={o['rest_s']}: expected >= 0")
        if not (o["noise"] >= 0 and math.isfinite(o["noise"])):
            errors.append(f"noise={o['noise']}: expected >= 0")
        if not (o["speed"] > 0 and math.isfinite(o["speed"])):
            errors.append(f"speed={o['speed']}: expected a number > 0")
        dead: list[int] = []
        for part in filter(None, (p.strip() for p in o["dead"].split(","))):
            if not part.isdigit() or not 0 <= int(part) < 12:
                errors.append(f"dead={o['dead']!r}: expected channel numbers 0..11")
                break
            dead.append(int(part))
        model = o["model"] or preset or "paper-sim"
        from config import presets

        if model not in presets.names():
            errors.append(f"model={model!r}: unknown sensor preset (known: "
                          f"{', '.join(presets.names())})")
        if errors:
            raise SourceURLError(f"{url!r}: " + "; ".join(errors) + f" (form: {USAGE})")
        self.url = url
        self.scenario = SCENARIOS[su.target].delayed(o["rest_s"])
        self.rate_hz = float(o["rate"])
        self.realtime = bool(o["realtime"])
        self.speed = float(o["speed"])
        self.block = max(1, round(block_ms * 1e-3 * self.rate_hz))
        self.tau_s = float(o["tau"]) if o["ac"] else math.inf
        self.noise_v = float(o["noise"])
        self.seed = int(o["seed"])
        self.dead = dead
        self.model_name = model
        self.total = round(o["duration"] * self.rate_hz) if o["duration"] > 0 else 0
        self.calibration = resolve(calibration)
        # The chain the simulated hardware really is (see the `nominal` option).
        self.hardware = default_calibration() if o["nominal"] else self.calibration
        self.truth: SimTruth | None = None
        self._model: Any = None
        self._stream: Any = None
        self._chain: ChargeAmpChain | None = None
        self._next = 0
        self._t0: tuple[int, int] = (0, 0)  # (utc ns, mono ns) of sample 0
        self._closed = threading.Event()
        self._counters = {"blocks": 0, "samples": 0, "saturated": 0}

    def start(self) -> None:
        if self._stream is not None:
            return
        from config.presets import load_model
        from decoder.simulate import MotionStream

        self._model = load_model(self.model_name)
        self._stream = MotionStream(self.scenario, rate_hz=self.rate_hz)
        self._chain = ChargeAmpChain(self.rate_hz, self.hardware, tau_s=self.tau_s,
                                     noise_v=self.noise_v, dead=self.dead, seed=self.seed)
        self._t0 = (time.time_ns(), time.monotonic_ns())

    @property
    def epoch(self) -> tuple[int, int]:
        """(CLOCK_MONOTONIC ns, UTC ns) of sample 0: the scenario's time zero, so that a
        simulated IMU of the same scenario can share it (imu.sim.SimImuSource.set_epoch)."""
        if self._stream is None:
            raise RuntimeError(f"{self.url}: epoch before start()")
        return self._t0[1], self._t0[0]

    def produced_mono_ns(self) -> int:
        """CLOCK_MONOTONIC ns (the stream's time axis) of the next sample not yet read: a
        simulated IMU follows it (imu.sim.SimImuSource.follow), so that it cannot run
        ahead when this simulator falls behind its schedule (a loaded machine, speed > 1)."""
        return self._t0[1] + round(self._next * 1e9 / self.rate_hz)

    def read(self, timeout: float) -> ForceEvent | None:
        from decoder import forward_forces

        if self._stream is None or self._chain is None:
            raise RuntimeError(f"{self.url}: read() before start()")
        if self._closed.is_set():
            raise EOFError(f"{self.url}: closed")
        n = self.block
        if self.total:
            n = min(n, self.total - self._next)
            if n <= 0:
                raise EOFError(f"{self.url}: duration reached")
        first = self._next
        if self.realtime:
            # the block exists once its last sample has been "converted"
            due = self._t0[1] + round((first + n) * 1e9 / (self.rate_hz * self.speed))
            wait = (due - time.monotonic_ns()) / 1e9
            if wait > timeout:
                self._closed.wait(max(timeout, 0.0))
                return None
            if wait > 0:
                self._closed.wait(wait)
        m = self._stream.next(n)
        forces = np.asarray(forward_forces(self._model, m.acc, m.eps, m.quat), dtype=np.float64)
        volts = self._chain.process(forces)
        self._next += n
        self.truth = SimTruth(first, m.t, m.acc, m.eps, m.quat, m.body_rate, forces)
        sat = self.calibration.saturated(volts)
        dt_ns = round(first * 1e9 / self.rate_hz)  # exact times: the sim has no read jitter
        self._counters["blocks"] += 1
        self._counters["samples"] += n
        self._counters["saturated"] += int(sat.any(axis=1).sum())
        return ForceBlock(
            header=Header(seq=0, first_sample=first, rate_hz=self.rate_hz,
                          utc_ns=self._t0[0] + dt_ns, mono_ns=self._t0[1] + dt_ns,
                          source=self.url),
            volts=volts, scale_n_per_v=self.calibration.scale_n_per_v,
            offset_v=self.calibration.offset_v, saturated=sat)

    def resume(self, next_index: int, t0_utc_ns: int, t0_mono_ns: int,
               checkpoint: Mapping[str, Any]) -> bool:
        """Continue the scenario where the wall clock says it is (see ForceSource.resume)."""
        if self._stream is None or self._chain is None:
            raise RuntimeError(f"{self.url}: resume() before start()")
        wall = math.ceil((time.monotonic_ns() - t0_mono_ns) * self.rate_hz * self.speed / 1e9)
        first = max(int(next_index), wall)
        stream = self._stream
        base = int(checkpoint.get("index", 0))
        quat = checkpoint.get("quat")
        if (isinstance(quat, list) and len(quat) == 4 and 0 <= base <= first
                and all(isinstance(v, int | float) for v in quat)):
            # MotionStream keeps its orientation in _q (decoder/simulate.py): restore it
            stream.index, stream._q = base, [float(v) for v in quat]
        else:
            base = 0
        skip = first - base
        if skip > FAST_FORWARD_MAX_S * self.rate_hz:
            log.warning("%s: %.0f s since the last sample: the motion jumps ahead without "
                        "integrating the orientation over them", self.url, skip / self.rate_hz)
            stream.index = first
        else:
            chunk = 100_000  # bounded memory per step
            while stream.index < first:
                stream.next(min(chunk, first - stream.index))
        zi = checkpoint.get("zi")
        if isinstance(zi, list) and len(zi) == 12:
            # The amplifiers' high-pass state at the last sample read (AC coupling): the
            # hardware would have kept running; this is the nearest state we know.
            self._chain._zi = np.asarray(zi, dtype=np.float64)
        self._next = first
        self._t0 = (int(t0_utc_ns), int(t0_mono_ns))
        return True

    def checkpoint(self) -> dict[str, Any]:
        out: dict[str, Any] = {}
        if self._stream is not None:
            out["index"] = int(self._stream.index)
            out["quat"] = [float(v) for v in self._stream._q]
        if self._chain is not None and self._chain._zi is not None:
            out["zi"] = [float(v) for v in self._chain._zi]
        return out

    def counters(self) -> dict[str, int]:
        return dict(self._counters)

    def close(self) -> None:
        self._closed.set()
