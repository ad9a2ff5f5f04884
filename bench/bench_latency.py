"""Latency and CPU of the whole daemon (`sixaxis run`) on the replay source.

For each rate: a recording of the simulated sensor is made once (as fast as the
simulator goes, not paced; blocks of `--block-ms`, by default the source's own default
for the rate: 100 ms up to 100 kHz, 50 ms above), then `sixaxis run` plays it with
`acquire.daq = replay://FILE?speed=1&loop=true` (paced as acquired, so the simulator's
physics is not what is measured), decodes and records for `--warmup + --seconds`. Afterwards the
daemon's own recording is read back; every message carries `header.publish_mono_ns`
(docs/messages.md 3.1), and the recorder stamps its receive time as the MCAP log_time:

- raw publish:      raw/forces publish_mono_ns - time of the block's last sample
- decoded publish:  decoded publish_mono_ns - time of its last sample (acquisition to
                    decoded publish; includes the one sample of look-ahead)
- decoded - raw:    decoded publish_mono_ns - publish_mono_ns of the raw block that
                    completed it (what the decoder adds to the raw block's own latency)
- recorder:         MCAP log_time (UTC at the recorder) - UTC of the last sample, for
                    raw/forces and decoded

Blocks acquired during the warm-up (counted from the acquisition's start) are left out,
and so is the decoder's final block: it holds the stream's last sample, which no raw
block follows (look-ahead), and is published by the decoder's finish() at the stop,
0.8-1.4 s later (the "one block ~0.8 s late" of earlier runs); the four latest decoded
blocks, warm-up and final one included, are listed under the table. The decoder is the
daemon's default (fused) unless `--attitude`. CPU: user+system time of every process
of the daemon (supervisor, acquire, decode, record) over the measured window, from /proc,
summed (100 % = one core).

    .venv/bin/python bench/bench_latency.py --rates 1000 20000 200000 --seconds 60

`--trace DIR`: the decode process also times its steps (bench/decode_trace); then
`bench/decode_trace_report.py DIR/200000/decode-PID.json` says where its time went.
"""

from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np

from wire.messages import ForceBlock, Status

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_soak import _children, _free_ports, _sample


def _block_ms(rate: float, block_ms: float | None) -> float:
    """`block_ms`, or the sources' default for the rate (imported only then: this
    script also runs against older checkouts, PYTHONPATH=..., with an explicit one)."""
    if block_ms is not None:
        return block_ms
    from daq.base import default_block_ms

    return default_block_ms(rate)


def _sim_blocks(rate: float, seconds: float, block_ms: float | None) -> Iterator[ForceBlock]:
    """The force blocks of `seconds` of the simulated sensor (DC, not paced); no
    block_ms: the source's default for the rate (daq.base.default_block_ms)."""
    from daq.sim import SimForceSource

    blocks = "" if block_ms is None else f"&block_ms={block_ms:g}"
    src = SimForceSource(f"sim://paper-table1?rate={rate:g}&realtime=false&ac=false"
                         f"{blocks}&duration={seconds:g}")
    src.start()
    try:
        while True:
            try:
                ev = src.read(1.0)
            except EOFError:
                return
            if isinstance(ev, ForceBlock):
                yield ev
    finally:
        src.close()


def make_recording(rate: float, seconds: float, block_ms: float | None, out: Path) -> Path:
    """`seconds` of the simulated sensor's raw/forces, recorded as the daemon would.

    Reused when `out` already holds one (the simulator takes about a minute for 10 s at
    200 kHz on a loaded machine; `--cache` keeps them between runs)."""
    done = sorted(out.glob("sixaxis-*.mcap")) if out.is_dir() else []
    if done:
        return done[0]
    from recording.writer import Recorder
    from wire import codec

    rec = Recorder(out, compression="lz4")
    try:
        for seq, ev in enumerate(_sim_blocks(rate, seconds, block_ms)):
            ev.header.seq = seq
            rec.write(ev.TOPIC, codec.encode(ev), ev.header.utc_ns, ev.header.utc_ns, seq)
    finally:
        rec.close()
    return rec.files[0]


def _pcts(x: np.ndarray) -> str:
    if not len(x):
        return "n/a"
    p50, p99 = np.percentile(x, [50, 99])
    return f"{p50:.1f} / {p99:.1f} / {x.max():.1f}"


def analyse(rec_dir: Path, skip_s: float) -> dict[str, np.ndarray]:
    from recording.reader import iter_raw
    from wire import codec

    raw_pub: dict[int, tuple[int, int]] = {}  # last sample index -> (publish, last mono)
    dec: list[tuple[int, int, int, float]] = []  # (last index, publish, last mono, rec ms)
    rec_raw: list[float] = []
    every: list[tuple[float, float, int]] = []  # (s of data, decoded publish ms, samples)
    raw_end = -1  # the last raw sample index, warm-up included
    rate = 0.0
    statuses: list[tuple[int, dict[str, int]]] = []  # the decoder's: (utc_ns, counters)
    measured_utc = None  # UTC of the first sample after the warm-up
    for path in sorted(rec_dir.glob("sixaxis-*.mcap")):
        for raw in iter_raw(path, ["raw/forces", "decoded", "status"], allow_truncated=True):
            msg = codec.decode(raw.topic, raw.payload)
            h = msg.header
            if isinstance(msg, Status):
                if msg.component == "decoder" and msg.text == "running":
                    statuses.append((h.utc_ns, msg.counters))
                continue
            n = len(msg.volts) if raw.topic == "raw/forces" else len(msg.acc)  # type: ignore[union-attr]
            if n == 0 or h.rate_hz <= 0:
                continue
            rate = h.rate_hz
            last_dt = round((n - 1) * 1e9 / h.rate_hz)
            last = h.first_sample + n - 1
            if raw.topic == "raw/forces":
                raw_end = max(raw_end, last)
            elif h.publish_mono_ns > 0:
                every.append(((last + 1) / rate,
                              (h.publish_mono_ns - h.mono_ns - last_dt) / 1e6, n))
            if h.first_sample < skip_s * rate:
                continue
            if measured_utc is None or h.utc_ns < measured_utc:
                measured_utc = h.utc_ns
            rec_ms = (raw.log_time_ns - (h.utc_ns + last_dt)) / 1e6
            if raw.topic == "raw/forces":
                raw_pub[last] = (h.publish_mono_ns, h.mono_ns + last_dt)
                rec_raw.append(rec_ms)
            else:
                dec.append((last, h.publish_mono_ns, h.mono_ns + last_dt, rec_ms))
    # A decoded block needs the sample after its last one (look-ahead): the decoder's
    # final block, whose last sample no raw block follows, is published by its finish()
    # at the stop, up to seconds after the acquisition ended. Not live latency: left out.
    at_stop = [d for d in dec if d[0] >= raw_end]
    dec = [d for d in dec if d[0] < raw_end]
    out: dict[str, np.ndarray] = {
        "raw publish": np.array([(p - t) / 1e6 for p, t in raw_pub.values() if p > 0]),
        "decoded publish": np.array([(p - t) / 1e6 for _, p, t, _ in dec if p > 0]),
        "raw to recorder": np.array(rec_raw),
        "decoded to recorder": np.array([r for *_, r in dec]),
    }
    # The raw block that completed a decoded block holds its last sample + 1 (look-ahead).
    ends = np.array(sorted(raw_pub))
    extra = []
    for last, p, _, _ in dec:
        i = np.searchsorted(ends, last + 1)
        if i < len(ends) and p > 0:
            extra.append((p - raw_pub[int(ends[i])][0]) / 1e6)
    out["decoded - raw"] = np.array(extra)
    # The latest decoded blocks, to tell a one-time stall from a steady tail: (seconds of
    # data since the acquisition started, decoded publish latency ms, samples), warm-up
    # and the final block included.
    out["_worst"] = np.array(sorted(every, key=lambda x: -x[1])[:4])
    out["_at_stop"] = np.array([(p - t) / 1e6 for _, p, t, _ in at_stop])
    out["_rate"] = np.array([rate])
    # The decoder's own stalls over the measured window, from its status counters (where
    # the decoder has them): longest checkpoint write (its own thread), longest GC
    # pause, and the full collections made in the window.
    window = [c for t, c in statuses if measured_utc is not None and t >= measured_utc]
    for key in ("checkpoint.write_max_us", "gc.pause_max_us"):
        vals = [c[key] for c in window if key in c]
        if vals:
            out[f"_{key}"] = np.array([max(vals)])
    full = [c["gc.full_collections"] for c in window if "gc.full_collections" in c]
    if full:
        out["_gc.full_collections"] = np.array([full[-1] - full[0]])
    return out


def _wait_for_children(proc: subprocess.Popen[str], names: set[str],
                       timeout: float) -> dict[int, str]:
    """The children of `sixaxis run` once all of `names` are running (or at the timeout).

    `run` starts acquire only after decode is READY, which on a new installation
    includes compiling the decoder's kernels (up to minutes on a loaded machine): the
    warm-up is counted from here, not from the start of `run`."""
    deadline = time.monotonic() + timeout
    kids: dict[int, str] = {}
    while time.monotonic() < deadline and proc.poll() is None:
        kids = _children(proc.pid)
        if names <= set(kids.values()):
            break
        time.sleep(0.5)
    return kids


def run_one(rate: float, seconds: float, warmup: float, block_ms: float | None, loop_s: float,
            compression: str, tmp: Path, cache: Path, attitude: str | None,
            chunk_mb: float | None, trace: Path | None = None
            ) -> tuple[dict[str, np.ndarray], dict[str, float], int]:
    ms = _block_ms(rate, block_ms)
    src_dir = cache / f"src-{rate:g}Hz-{loop_s:g}s-{ms:g}ms"
    t0 = time.monotonic()
    recording = make_recording(rate, loop_s, block_ms, src_dir)
    print(f"  recording of {loop_s:g} s at {rate:g} Hz ready in {time.monotonic() - t0:.1f} s",
          file=sys.stderr)
    p1, p2, p3 = _free_ports(3)
    rec_dir = tmp / f"rec-{rate:g}"
    cfg = tmp / f"daemon-{rate:g}.toml"
    cfg.write_text(
        f'[acquire]\ndaq = "replay://{recording}?speed=1&loop=true"\nimu = ""\n'
        f'endpoint = "tcp://127.0.0.1:{p1}"\n'
        f'[decoder]\nendpoint = "tcp://127.0.0.1:{p2}"\n'
        + (f'attitude = "{attitude}"\n' if attitude else "")
        + f'[recorder]\ndirectory = "{rec_dir}"\nstatus_endpoint = "tcp://127.0.0.1:{p3}"\n'
        f'compression = "{compression}"\n'
        + (f"chunk_mb = {chunk_mb:g}\n" if chunk_mb else "")
        + f'[service]\nstate_dir = "{tmp / "state"}"\n')
    env = dict(os.environ)
    if trace is not None:  # the decode process times its steps (bench/decode_trace)
        trace.mkdir(parents=True, exist_ok=True)
        env["SIXAXIS_DECODE_TRACE"] = str(trace.resolve())
        env["PYTHONPATH"] = os.pathsep.join(
            [str(Path(__file__).resolve().parent / "decode_trace"),
             *filter(None, [env.get("PYTHONPATH")])])
    proc = subprocess.Popen([sys.executable, "-m", "sixaxis.cli", "run", "--config", str(cfg),
                             "--quiet"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                            cwd=tmp, env=env)
    cpu: dict[str, float] = {}
    skip_s = 0.0
    try:
        t_run = time.monotonic()
        kids = _wait_for_children(proc, {"record", "decode", "acquire"}, 600.0)
        t_acq = time.monotonic()
        # Replay time zero is the acquisition's start: skip its first `warmup` s of data.
        skip_s = warmup
        time.sleep(warmup)
        pids = {proc.pid: "run", **kids}
        a = {p: _sample(p)[1] for p in pids}
        ta = time.monotonic()
        time.sleep(seconds)
        b = {p: _sample(p)[1] for p in pids}
        dt = time.monotonic() - ta
        for p, name in pids.items():
            cpu[name] = cpu.get(name, 0.0) + 100 * (b[p] - a[p]) / dt
        print(f"  acquire started {t_acq - t_run:.1f} s after run", file=sys.stderr)
        # Stop the services (SIGTERM: each drains and the recorder closes its file), then
        # skip `run`'s self-check, which would read gigabytes at 200 kHz.
        proc.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and any(Path(f"/proc/{k}").exists() for k in kids):
            time.sleep(0.2)
        proc.kill()
        proc.communicate()
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.communicate(timeout=60)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.communicate()
    stats = analyse(rec_dir, skip_s=skip_s)
    return stats, cpu, proc.returncode


class _Timed:
    """A compiled call with its process time summed (the part of a block in numba)."""

    def __init__(self, fn: Callable[..., Any]) -> None:
        self.fn, self.seconds = fn, 0.0

    def __call__(self, *a: Any) -> Any:
        t0 = time.process_time()
        try:
            return self.fn(*a)
        finally:
            self.seconds += time.process_time() - t0


def block_cpu(rate: float, block_ms: float | None, blocks: int, reps: int) -> None:
    """CPU (process time) per block of `DecodeService.handle` plus encoding what it
    returns (as the service's publisher does), fused and integrate interleaved block by
    block, and the part of it in the compiled kernels; medians over the blocks after
    the first 3. `blocks` blocks of the simulated sensor (DC, no IMU, as the latency
    runs) are decoded `reps` times over (the headers go on counting)."""
    from config import daemon
    from sixaxis.decode import DecodeService
    from wire import codec
    from wire.messages import Header

    ms = _block_ms(rate, block_ms)
    raw = list(_sim_blocks(rate, blocks * ms / 1e3, ms))
    n = len(raw[0].volts)
    services = {}
    for att in ("fused", "integrate"):
        cfg = daemon.load(None)
        cfg.acquire.imu = ""
        cfg.decoder.attitude = att
        services[att] = DecodeService(cfg)
        services[att].warm_up(rate)
    cpu: dict[str, list[float]] = {a: [] for a in services}
    kern: dict[str, list[float]] = {a: [] for a in services}
    timers: dict[str, list[_Timed]] = {a: [] for a in services}
    k = 0
    for _ in range(reps):
        for b in raw:
            h = b.header
            blk = ForceBlock(header=Header(seq=k, first_sample=k * n, rate_hz=h.rate_hz,
                                           utc_ns=h.utc_ns + round(k * ms * 1e6),
                                           mono_ns=h.mono_ns + round(k * ms * 1e6),
                                           source=h.source),
                             volts=b.volts, scale_n_per_v=b.scale_n_per_v,
                             offset_v=b.offset_v, saturated=b.saturated)
            for att, svc in services.items():
                spent = sum(t.seconds for t in timers[att])
                t0 = time.process_time()
                for m in svc.handle(blk):
                    codec.encode(m)
                cpu[att].append(time.process_time() - t0)
                if svc.stream is not None and not timers[att]:  # after the first block
                    st: Any = svc.stream
                    integ: Any = st.integrator
                    name = "_fused" if getattr(integ, "_fused", None) is not None else "_block"
                    setattr(integ, name, _Timed(getattr(integ, name)))
                    timers[att].append(getattr(integ, name))
                    if st._rotate_pairs is not None:
                        st._rotate_pairs = _Timed(st._rotate_pairs)
                        timers[att].append(st._rotate_pairs)
                    spent = 0.0
                kern[att].append(sum(t.seconds for t in timers[att]) - spent)
            k += 1
    med = {a: 1e3 * float(np.median(v[3:])) for a, v in cpu.items()}
    kmed = {a: 1e3 * float(np.median(v[3:])) for a, v in kern.items()}
    print(f"CPU per block of {n} samples ({ms:g} ms at {rate / 1000:g} kHz), median of "
          f"{len(cpu['fused']) - 3} blocks: fused {med['fused']:.2f} ms (kernels "
          f"{kmed['fused']:.2f}, the rest {med['fused'] - kmed['fused']:.2f}), integrate "
          f"{med['integrate']:.2f} ms (kernels {kmed['integrate']:.2f}, the rest "
          f"{med['integrate'] - kmed['integrate']:.2f}); fused / integrate "
          f"{med['fused'] / med['integrate']:.2f}", flush=True)


def _stalls(stats: dict[str, np.ndarray]) -> str:
    """The decoder's longest checkpoint write and GC pause in the window (status)."""
    parts = []
    if "_checkpoint.write_max_us" in stats:
        parts.append(f"longest checkpoint write {stats['_checkpoint.write_max_us'][0] / 1e3:.1f}"
                     " ms (its own thread)")
    if "_gc.pause_max_us" in stats:
        parts.append(f"longest GC pause {stats['_gc.pause_max_us'][0] / 1e3:.1f} ms")
    if "_gc.full_collections" in stats:
        parts.append(f"{stats['_gc.full_collections'][0]:.0f} full collections")
    return ("; decoder: " + ", ".join(parts)) if parts else ""


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--rates", type=float, nargs="+", default=[1000.0, 20000.0, 200000.0])
    ap.add_argument("--seconds", type=float, default=60.0, help="measured time per rate")
    ap.add_argument("--warmup", type=float, default=12.0,
                    help="seconds after the acquisition started before measuring")
    ap.add_argument("--block-ms", type=float, default=None,
                    help="block length of the simulated DAQ, ms (default: the source's "
                    "default for the rate, 100 ms up to 100 kHz and 50 ms above)")
    ap.add_argument("--loop-s", type=float, default=10.0,
                    help="length of the recording that is replayed in a loop")
    ap.add_argument("--compression", default="zstd", help="recorder.compression")
    ap.add_argument("--chunk-mb", type=float, default=None, help="recorder.chunk_mb")
    ap.add_argument("--attitude", default=None,
                    help="decoder.attitude (default: the daemon's, fused)")
    ap.add_argument("--cache", type=Path, default=None,
                    help="keep the replayed recordings here between runs")
    ap.add_argument("--trace", type=Path, default=None,
                    help="time the decode process's steps (bench/decode_trace): writes "
                    "DIR/RATE/decode-PID.json; read it with bench/decode_trace_report.py")
    ap.add_argument("--block-cpu", action="store_true",
                    help="instead: CPU per block of the decode service, in this process "
                    "(fused and integrate, the kernels apart), --blocks blocks --reps times")
    ap.add_argument("--blocks", type=int, default=20)
    ap.add_argument("--reps", type=int, default=3)
    args = ap.parse_args()
    if args.block_cpu:
        for rate in args.rates:
            block_cpu(rate, args.block_ms, args.blocks, args.reps)
        return 0
    env_note = os.environ.get("OPENBLAS_NUM_THREADS", "unset (the CLI pins 1)")
    blocks = ("the source's default (100 ms, 50 ms above 100 kHz)" if args.block_ms is None
              else f"{args.block_ms:g} ms")
    print(f"latency: replay source paced at speed 1, blocks of {blocks}, "
          f"{args.seconds:g} s measured after {args.warmup:g} s, recorder "
          f"{args.compression}, attitude {args.attitude or 'default (fused)'}, "
          f"OPENBLAS_NUM_THREADS {env_note}; ms as p50 / p99 / max")
    print("| rate | raw publish | decoded publish | decoded - raw | raw to recorder "
          "| decoded to recorder | blocks | CPU (run+acquire+decode+record) |")
    print("|---:|---|---|---|---|---|---:|---|")
    notes = []
    with tempfile.TemporaryDirectory(prefix="sixaxis-latency-") as d:
        cache = args.cache or Path(d)
        cache.mkdir(parents=True, exist_ok=True)
        for rate in args.rates:
            tmp = Path(d) / f"{rate:g}"
            tmp.mkdir()
            stats, cpu, _ = run_one(rate, args.seconds, args.warmup, args.block_ms,
                                     args.loop_s, args.compression, tmp, cache,
                                     args.attitude, args.chunk_mb,
                                     args.trace / f"{rate:g}" if args.trace else None)
            total = sum(cpu.values())
            parts = "+".join(f"{cpu.get(k, 0):.0f}" for k in ("run", "acquire", "decode",
                                                                 "record"))
            print(f"| {rate / 1000:g} kHz | {_pcts(stats['raw publish'])} "
                  f"| {_pcts(stats['decoded publish'])} | {_pcts(stats['decoded - raw'])} "
                  f"| {_pcts(stats['raw to recorder'])} | {_pcts(stats['decoded to recorder'])} "
                  f"| {len(stats['decoded publish'])} | {total:.0f} % ({parts}) |",
                  flush=True)
            worst = ", ".join(f"{ms:.0f} ms at {t:.1f} s ({k:.0f} samples)"
                              for t, ms, k in stats["_worst"])
            notes.append(f"{rate / 1000:g} kHz: latest decoded blocks, warm-up and the final "
                         f"one included (at s of data since the acquisition started): {worst}; "
                         f"final block(s) published at the stop, left out: "
                         + (", ".join(f"{x:.0f} ms" for x in stats["_at_stop"]) or "none")
                         + _stalls(stats))
    for line in notes:
        print(line)
    return 0


if __name__ == "__main__":
    sys.exit(main())
