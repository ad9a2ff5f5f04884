"""Per-call timing of the decode process, for `bench_latency.py --trace DIR` (diagnostics).

Python imports `sitecustomize` at start-up from the first directory of sys.path that has
one: `--trace` puts this directory on the daemon's PYTHONPATH. In the `sixaxis decode`
process only (the others are left alone), and only with SIXAXIS_DECODE_TRACE set to a
directory, it wraps the decode service's steps once they are imported (receive, handle,
the stream's push, the view, the status, the checkpoint write, publish, encode, send)
and records for each call: start and end (CLOCK_MONOTONIC ns), the thread's CPU time,
the process's minor and major page faults and involuntary context switches over the
call (getrusage), and for a force block its first sample, length, mono_ns and rate;
the garbage collector's pauses too (gc.callbacks). At exit it writes
DIR/decode-PID.json, read by `bench/decode_trace_report.py`.

Kept out of the service: the wrappers cost a few µs a call, and the service has the
counters that matter in the field on its status topic (checkpoint.*, gc.*).
"""

from __future__ import annotations

import os
import sys
from typing import Any

_ARGV = getattr(sys, "orig_argv", sys.argv)
_DIR = os.environ.get("SIXAXIS_DECODE_TRACE", "")


def _start() -> None:
    # The CLI pins the BLAS pools before numpy loads; this runs before the CLI does.
    for var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, "1")
    import atexit
    import builtins
    import gc
    import json
    import resource
    import threading
    import time

    events: list[tuple[Any, ...]] = []
    mono, cpu = time.monotonic_ns, time.thread_time_ns
    main = threading.main_thread()
    gc_start = [0]

    def on_gc(phase: str, info: dict[str, int]) -> None:
        if phase == "start":
            gc_start[0] = mono()
        else:
            events.append(("gc", gc_start[0], mono(), 0, 0, 0, 0,
                           [info["generation"], info["collected"]]))

    gc.callbacks.append(on_gc)

    def usage() -> tuple[int, int, int]:
        r = resource.getrusage(resource.RUSAGE_SELF)
        return r.ru_minflt, r.ru_majflt, r.ru_nivcsw

    def wrap(owner: Any, name: str, tag: str, info: Any = None) -> None:
        fn = getattr(owner, name)

        def timed(*a: Any, **k: Any) -> Any:
            f0, j0, c0 = usage()
            t0, u0 = mono(), cpu()
            try:
                return fn(*a, **k)
            finally:
                t1, u1 = mono(), cpu()
                f1, j1, c1 = usage()
                # Another thread's calls (the checkpoint writer's) do not stop the loop.
                where = tag if threading.current_thread() is main else f"{tag}@thread"
                events.append((where, t0, t1, u1 - u0, f1 - f0, j1 - j0, c1 - c0,
                               info(*a) if info else 0))

        setattr(owner, name, timed)

    def install() -> None:
        from decoder import stream
        from sixaxis import decode
        from wire import bus, codec
        from wire.messages import ForceBlock

        def block(_svc: Any, msg: Any) -> Any:
            if isinstance(msg, ForceBlock):
                h = msg.header
                return [h.first_sample, len(msg.volts), h.mono_ns, h.rate_hz]
            return 0

        wrap(decode.DecodeService, "handle", "handle", block)
        wrap(decode.DecodeService, "status", "status")
        wrap(decode.DecodeService, "_views", "views")
        wrap(decode, "write_state", "checkpoint")  # in the writer's thread
        wrap(stream.StreamDecoder, "push", "push")
        wrap(bus.Publisher, "publish", "publish",
             lambda _p, m: [type(m).__name__, m.header.first_sample])
        wrap(bus.Publisher, "_send", "send", lambda _p, _t, payload: len(payload))
        wrap(bus.Subscriber, "recv", "recv")
        wrap(codec, "encode", "encode", lambda m: type(m).__name__)  # bus calls codec.encode

    def dump() -> None:
        with open(os.path.join(_DIR, f"decode-{os.getpid()}.json"), "w") as f:
            json.dump(events, f)

    atexit.register(dump)
    # Install once the decode command has imported the service (after the CLI's set-up).
    original = builtins.__import__
    state = {"done": False}

    def hook(name: str, *a: Any, **k: Any) -> Any:
        mod = original(name, *a, **k)
        if not state["done"] and all(m in sys.modules for m in
                                     ("sixaxis.decode", "wire.bus", "decoder.stream")) \
                and hasattr(sys.modules["sixaxis.decode"], "DecodeService"):
            state["done"] = True
            builtins.__import__ = original
            install()
        return mod

    builtins.__import__ = hook


if _DIR and "decode" in _ARGV:
    _start()
