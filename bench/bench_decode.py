"""Decoder throughput and FDE timing on one core (a script, not a test).

    .venv/bin/python bench/bench_decode.py [--repeats 7] [--out docs/bench-decoder.md]

Measures, on the paper's model with the sustained-rotation scenario at 1 kHz:
decode throughput (samples/s) of the default ("magnus4", with its default compiled
kernel and with the numpy reference, `kernel="numpy"`) and "paper" methods, in
blocks of 1000 through `StreamDecoder` and in one call (`decode`), as the median of
several repeats; the numba kernel's first-call compile time (in a fresh process,
without numba's on-disk cache); a baseline measured in the same run (the linear part alone: the
forces times a 12x6 matrix, in the same blocks); the paper's own figure (60 s at
500 Hz decoded in 1.03 s); and the FDE for 3 s at 1 kHz (paper: 0.09 s).

    .venv/bin/python bench/bench_decode.py --fused [--rate 1000] [--block 1000]

instead measures the fused attitude estimator (issue 7: >= 1 M samples/s per core in
blocks of 1000): StreamDecoder in blocks of --block on --seconds of the paper motion
with the sim:// DAQ's 0.2 mV noise, for each tuning preset (default AttitudeConfig()
without and with the simulated Table-3 IMU, AttitudeConfig.wt901() with the WT901 IMU,
table3_dph() with its IMU; each preset at its default update interval), interleaved
with "integrate" on the same forces, process CPU time, medians over --repeats rounds.
"""

from __future__ import annotations

import argparse
import itertools
import os
import platform
import statistics
import subprocess
import sys
import time
from collections.abc import Callable
from functools import partial
from pathlib import Path

# One core: keep BLAS single-threaded and pin the process (before numpy loads).
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")
if hasattr(os, "sched_setaffinity"):
    try:
        os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[-1]})
    except OSError:
        pass

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

from config.presets import load_model  # noqa: E402
from decoder import StreamDecoder, decode, error_percent, forward_forces  # noqa: E402
from decoder.hifi import hifi_forces  # noqa: E402
from decoder.simulate import SCENARIOS, simulate  # noqa: E402

PAPER_SAMPLES_PER_S = 60 * 500 / 1.03  # Table 4, 500 Hz row: 60 s decoded in 1.03 s
PAPER_FDE_S = 0.09  # section 4: FDE for 3 s at 1 kHz
BLOCK = 1000


def median_time(fn: Callable[[], object], repeats: int) -> float:
    """Median wall time of fn() over `repeats` runs (after one warm-up), s."""
    fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--seconds", type=float, default=60.0, help="decoded duration, s")
    parser.add_argument("--out", type=Path, help="also write the markdown report here")
    parser.add_argument("--fused", action="store_true",
                        help="the fused attitude presets against integrate instead")
    parser.add_argument("--rate", type=float, default=1000.0, help="--fused: sample rate, Hz")
    parser.add_argument("--block", type=int, default=BLOCK, help="--fused: samples per push")
    parser.add_argument("--presets", default=",".join(FUSED_PRESETS),
                        help="--fused: comma-separated presets to run")
    args = parser.parse_args(argv)
    if args.fused:
        return fused_main(args)

    model = load_model("paper-sim")
    rate = 1000.0
    motion = simulate(SCENARIOS["sustained-rotation"], rate, args.seconds)
    forces = forward_forces(model, motion.acc, motion.eps, motion.quat)
    n = forces.shape[0]
    blocks = [forces[i:i + BLOCK] for i in range(0, n, BLOCK)]
    matrix = np.ascontiguousarray(model.equilibrium.T)  # (12, 6)

    def streamed(method: str, kernel: str = "numba") -> Callable[[], object]:
        def run() -> None:
            dec = StreamDecoder(model, rate, method=method, kernel=kernel)
            for b in blocks:
                dec.push(b)
            dec.flush()
        return run

    def baseline_blocks() -> None:
        for b in blocks:
            b @ matrix

    rows: list[tuple[str, float]] = []
    base_blk = median_time(baseline_blocks, args.repeats)
    base_one = median_time(lambda: forces @ matrix, args.repeats)
    for method, kernel, reps in (("magnus4", "numba", args.repeats),
                                 ("magnus4", "numpy", args.repeats),
                                 ("paper", "numba", max(3, args.repeats // 2))):
        name = f"{method} (numpy reference)" if kernel == "numpy" else method
        rows.append((f"{name}, blocks of {BLOCK}", median_time(streamed(method, kernel),
                                                                reps)))
        rows.append((f"{name}, one call", median_time(
            partial(decode, model, forces, rate, method=method, kernel=kernel), reps)))
    compile_s = _compile_time()

    res = decode(model, forces, rate)
    da, de = error_percent(res.acc, motion.acc), error_percent(res.eps, motion.eps)
    short = simulate(SCENARIOS["paper-table1"], rate, 3.0)
    fde = median_time(lambda: forward_forces(model, short.acc, short.eps, short.quat),
                      args.repeats * 3)
    sim = median_time(lambda: simulate(SCENARIOS["paper-table1"], rate, 3.0), 3)
    hifi = median_time(lambda: hifi_forces(model, short.acc, short.eps, short.quat,
                                           short.body_rate), 3)

    env = [
        f"python {platform.python_version()}, numpy {np.__version__}, "
        f"{platform.machine()}, {os.cpu_count()} logical CPUs, "
        f"load average {os.getloadavg()[0]:.2f} at start" if hasattr(os, "getloadavg") else "",
        f"OPENBLAS_CORETYPE={os.environ['OPENBLAS_CORETYPE']}"
        if "OPENBLAS_CORETYPE" in os.environ else "OPENBLAS_CORETYPE not set",
    ]
    lines = [
        f"Decoded: {n} samples ({args.seconds:g} s of sustained rotation at {rate:g} Hz), "
        f"median of {args.repeats} repeats (paper method: {max(3, args.repeats // 2)}), "
        "one core (BLAS 1 thread, process pinned).",
        "",
        "| decode | time (s) | samples/s | x paper (29,126/s) | time / baseline |",
        "|---|---:|---:|---:|---:|",
    ]
    for name, t in rows:
        base = base_blk if "blocks" in name else base_one
        lines.append(f"| {name} | {t:.4f} | {n / t:,.0f} | {n / t / PAPER_SAMPLES_PER_S:,.0f} "
                     f"| {t / base:.0f} |")
    lines += [
        f"| baseline: forces @ 12x6 matrix, blocks of {BLOCK} | {base_blk:.4f} | "
        f"{n / base_blk:,.0f} | {n / base_blk / PAPER_SAMPLES_PER_S:,.0f} | 1 |",
        f"| baseline: forces @ 12x6 matrix, one call | {base_one:.4f} | {n / base_one:,.0f} | "
        f"{n / base_one / PAPER_SAMPLES_PER_S:,.0f} | 1 |",
        "",
        f"Accuracy of this decode (default): da = {da:.2e} %, de = {de:.2e} %.",
        "",
        f"Numba kernel (decoder.kernel), first use without numba's on-disk cache: "
        f"compile {compile_s:.2f} s (numba already imported; with the cache: a load).",
        "",
        "| forward model, 3 s at 1 kHz (paper-table1) | time (s) | paper |",
        "|---|---:|---:|",
        f"| FDE (forward_forces) | {fde:.2e} | {PAPER_FDE_S} s (MATLAB) |",
        f"| exact-geometry model (hifi_forces) | {hifi:.2e} | 24.17 s (ADAMS) |",
        f"| motion simulation (simulate) | {sim:.2e} | - |",
        "",
        *[e for e in env if e],
    ]
    text = "\n".join(lines)
    print(text)
    if args.out:
        args.out.write_text(_document(text))
    return 0


# label -> (AttitudeConfig preset, simulated IMU error model or None)
FUSED_PRESETS: dict[str, tuple[str, str | None]] = {
    "default-noimu": ("table3", None),
    "default-table3": ("table3", "table3"),
    "wt901": ("wt901", "wt901"),
    "table3-dph": ("table3-dph", "table3-dph"),
}


def fused_main(args: argparse.Namespace) -> int:
    """Fused throughput per preset against integrate, in the same run (interleaved)."""
    from daq.charge_amp import ChargeAmpParams
    from decoder import AttitudeConfig, ImuInput
    from imu.sim import ImuErrorModel, ImuSimulator

    names = [k for k in args.presets.split(",") if k]
    for k in names:
        if k not in FUSED_PRESETS:
            raise SystemExit(f"--presets: unknown {k!r} (known: {', '.join(FUSED_PRESETS)})")
    model = load_model("paper-sim")
    rate, block = float(args.rate), int(args.block)
    motion = simulate(SCENARIOS["paper-table1"], rate, args.seconds)
    forces = forward_forces(model, motion.acc, motion.eps, motion.quat)
    noise_n = 0.0002 / ChargeAmpParams().v_per_n  # as sim:// (0.2 mV at the amplifier)
    forces += np.random.default_rng(1).normal(0.0, noise_n, forces.shape)
    n = forces.shape[0]
    imu_motion = simulate(SCENARIOS["paper-table1"], 200.0, args.seconds)
    imus: dict[str, tuple[np.ndarray, ...]] = {}
    for _label, (_preset, kind) in FUSED_PRESETS.items():
        if kind is not None and kind not in imus:
            o = ImuSimulator(200.0, ImuErrorModel.preset(kind), seed=1).apply(imu_motion)
            imus[kind] = (o.t, o.gyro, o.acc, o.mag)

    def job(label: str) -> Callable[[], None]:
        preset, kind = FUSED_PRESETS.get(label, ("", None))
        att = "integrate" if label == "integrate" else "fused"
        cfg = AttitudeConfig.for_imu(preset) if att == "fused" else None
        # the IMU samples of each block, cut beforehand (as the decode service gets them)
        parts: list[ImuInput | None] = [None] * ((n + block - 1) // block)
        if kind is not None:
            t, gyro, acc, mag = imus[kind]
            edges = np.searchsorted(t * rate, np.arange(0, n + block, block) - 0.5)
            parts = [ImuInput(t[a:b], gyro[a:b], acc[a:b], mag[a:b])
                     for a, b in itertools.pairwise(edges.tolist())][:len(parts)]

        def run() -> None:
            dec = StreamDecoder(model, rate, attitude=att, attitude_config=cfg)
            for c, i in enumerate(range(0, n, block)):
                dec.push(forces[i:i + block], imu=parts[c])
            dec.flush()
        return run

    labels = ["integrate", *names]
    jobs = {k: job(k) for k in labels}
    for fn in jobs.values():
        fn()  # compile / warm caches
    cpu: dict[str, list[float]] = {k: [] for k in labels}
    for _ in range(args.repeats):  # interleaved: every estimator sees the same load
        for k in labels:
            c0 = time.process_time()
            jobs[k]()
            cpu[k].append(time.process_time() - c0)
    med = {k: statistics.median(v) for k, v in cpu.items()}
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"`.venv/bin/python bench/bench_decode.py --fused --rate {rate:g} --block {block} "
          f"--seconds {args.seconds:g} --repeats {args.repeats}`: {n:,} samples of paper-table1 "
          f"at {rate:g} Hz, 0.2 mV noise, blocks of {block}, process CPU, median of "
          f"{args.repeats} interleaved rounds (min-max in brackets), one core, load average "
          f"{load:.2f} at the end")
    print()
    print("| attitude | samples / update | CPU (s) | M samples/s | CPU per s of data | "
          "/ integrate |")
    print("|---|---:|---:|---:|---:|---:|")
    for k in labels:
        preset = FUSED_PRESETS[k][0] if k in FUSED_PRESETS else ""
        every = AttitudeConfig.for_imu(preset).samples_per_update(rate) \
            if preset and hasattr(AttitudeConfig, "samples_per_update") else (
                AttitudeConfig.for_imu(preset).update_every if preset else "-")
        t = med[k]
        print(f"| {k} | {every} | {t:.3f} [{min(cpu[k]):.3f}-{max(cpu[k]):.3f}] | "
              f"{n / t / 1e6:.2f} | {t / (n / rate) * 1e3:.1f} ms | "
              f"{t / med['integrate']:.2f} |")
    return 0


def _compile_time() -> float:
    """Seconds to import and compile decoder.kernel in a fresh process, bypassing
    numba's on-disk cache (the first call where the package directory is read-only)."""
    code = ("import time, numba.core.dispatcher as d; "
            "d.Dispatcher.enable_caching = lambda self: None; "
            "t = time.perf_counter(); import decoder.kernel; "
            "print(time.perf_counter() - t)")
    root = Path(__file__).resolve().parents[1]
    out = subprocess.run([sys.executable, "-c", code], cwd=root, check=True,
                         capture_output=True, text=True)
    return float(out.stdout.split()[-1])


def _document(results: str) -> str:
    return f"""# Decoder benchmarks

Command (from the repository root):

    .venv/bin/python bench/bench_decode.py --out docs/bench-decoder.md

{results}

Notes: "time / baseline" is the decoder's time over the baseline's (the bare
linear part, same blocks, same run). "One call" pushes 1024-sample chunks
internally and copies each result into the whole-recording outputs (writing
those fresh 9 MB, and the one-off allocations, cost the difference). The
machine is shared with other jobs, so figures vary by tens of percent between
runs; the medians damp that.

Where the default's time goes in a block of 1000 (measured separately, in a stream
of fresh blocks, ~65-75 us per block on a quiet machine, ~100 us under load): the
numba kernel of the attitude integrator ~12 us (the 4-tap filter and the
Magnus/exponential-map passes vectorised, the body-rate sum and the running product
sequential) plus ~10 us of bookkeeping in `push` (the carried tail of alpha, the
outputs), the rotation of a and e (one compiled loop) ~7 us, the pass over the input
(max |force| per channel for the health monitor, which also detects NaN/inf) ~18 us,
the health monitor ~8 us, the 12x12 product and the per-call overhead the rest.
The numpy reference (`kernel="numpy"`, ~180-220 us per block) spends ~60 % in the
integrator (the body rates ~40 us; the exponential map by power series ~20 us; the
running product in SU(2), the band gather ~20 us and LAPACK's complex banded solve
~20 us) and ~15 % in the rotation; it is numpy-call bound (~90 array operations per
block, most of them on cache-resident (3, 1000) arrays at ~1 ns per element).
"""


if __name__ == "__main__":
    sys.exit(main())
