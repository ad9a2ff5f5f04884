"""Offline re-decoding throughput: seconds of data re-decoded per second (a script, not a test).

    .venv/bin/python bench/bench_redecode.py [--duration 20] [--copies 4] [--repeats 3]
                                             [--input REC.mcap]

Makes one recording with the daemon itself (`sixaxis run --duration D` on the simulated
sensor with its reference IMU; or takes `--input`), copies it `--copies` times, and
measures, as the median of `--repeats` runs in this one process:

- the baseline: the time to just read the files (every message, log-time order, CRCs
  validated: the read `sixaxis redecode` does), in seconds of data per second;
- re-decoding on one core in this process (`lab.redecode.run_local(jobs=1)`, the
  decoder's kernels already loaded: the steady rate), with the recording's own options
  (fused attitude) and with `--attitude integrate`;
- the command as a user runs it, `sixaxis redecode IN -o OUT --force` with `-j 1` and
  with `-j 2` (two worker processes), each run's process start, imports and
  kernel load included (they are paid once per run, by every worker);
- what the machine gives two processes at the time: two `-j 1` commands at once, on
  half the files each (on a shared machine the second core may be someone else's).
"""

from __future__ import annotations

import argparse
import os
import platform
import shutil
import statistics
import subprocess
import sys
import tempfile
import timeit
from collections.abc import Callable
from pathlib import Path

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))

from mcap.reader import make_reader  # noqa: E402

from lab import redecode as rd  # noqa: E402


def median_time(fn: Callable[[], object], repeats: int) -> float:
    return statistics.median(timeit.repeat(fn, number=1, repeat=repeats))


def make_recording(folder: Path, duration_s: float) -> Path:
    from recordings import RecordingFactory  # tests/recordings.py: `sixaxis run` on the sim

    return RecordingFactory(folder).get(duration_s=duration_s)


def read_all(paths: list[Path]) -> int:
    n = 0
    for p in paths:
        with open(p, "rb") as f:
            for _s, _c, m in make_reader(f, validate_crcs=True).iter_messages(
                    log_time_order=True):
                n += len(m.data)
    return n


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=20.0, help="seconds of the recording")
    ap.add_argument("--copies", type=int, default=8, help="files per run")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--input", type=Path, help="a recording to use instead of making one")
    args = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="bench-redecode-"))
    try:
        src = args.input or make_recording(tmp / "rec", args.duration)
        folder = tmp / "in"
        folder.mkdir()
        files = []
        for i in range(args.copies):
            files.append(folder / f"copy{i}.mcap")
            shutil.copy(src, files[-1])
        out = tmp / "out"
        size_mb = sum(p.stat().st_size for p in files) / 1e6

        def redecode(jobs: int, attitude: str = "") -> Callable[[], None]:
            opts = rd.check_options(rd.Options(attitude=attitude))

            def run() -> None:
                res = rd.run_local(files, out, opts, jobs=jobs, force=True)
                bad = [r for r in res if r["status"] != "done"]
                if bad:
                    raise SystemExit(f"redecode failed: {bad[0]['error']}")
                seconds.append(sum(r["seconds"] for r in res))
            return run

        seconds: list[float] = []
        redecode(1)()  # warm-up: the decoder's kernels load (or compile) once per process
        data_s = seconds[-1]
        t_read = median_time(lambda: read_all(files), args.repeats)
        t_fused = median_time(redecode(1), args.repeats)
        t_integrate = median_time(redecode(1, "integrate"), args.repeats)

        def command(jobs: int) -> Callable[[], object]:
            cmd = [sys.executable, "-m", "sixaxis.cli", "redecode", str(folder), "-o",
                   str(out), "--force", "-q", "-j", str(jobs)]
            return lambda: subprocess.run(cmd, cwd=ROOT, check=True, capture_output=True)

        def pair() -> None:
            """Two independent `-j 1` commands at once, half the files each: what the
            machine gives two processes right now (other jobs share it)."""
            half = len(files) // 2
            procs = [subprocess.Popen([sys.executable, "-m", "sixaxis.cli", "redecode",
                                       *map(str, part), "-o", str(out), "--force", "-q",
                                       "-j", "1"], cwd=ROOT, stdout=subprocess.DEVNULL)
                     for part in (files[:half], files[half:])]
            if any(p.wait() for p in procs):
                raise SystemExit("sixaxis redecode failed")

        t_cli1 = median_time(command(1), args.repeats)
        t_cli2 = median_time(command(2), args.repeats)
        t_pair = median_time(pair, args.repeats)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)

    cpu = platform.processor() or platform.machine()
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    rows = [
        ("read only (baseline: every message, CRCs validated)", t_read),
        ("re-decode on one core, as recorded (fused), in process", t_fused),
        ("re-decode on one core, `--attitude integrate`, in process", t_integrate),
        ("`sixaxis redecode -j 1` (fused), process start included", t_cli1),
        ("`sixaxis redecode -j 2` (fused), process and worker start included", t_cli2),
        ("two `sixaxis redecode -j 1` at once, half the files each", t_pair),
    ]
    print(f"{args.copies} files x {data_s / args.copies:.1f} s of 1 kHz data "
          f"({size_mb:.1f} MB), median of {args.repeats}; {os.cpu_count()} cores ({cpu}), "
          f"load average {load:.1f} at the end")
    print()
    print("| run | wall s | s of data per s | x baseline time |")
    print("|---|---|---|---|")
    for name, t in rows:
        print(f"| {name} | {t:.2f} | {data_s / t:.0f} | {t / t_read:.1f} |")
    print()
    print(f"the command on both cores against one: {t_cli1 / t_cli2:.2f}x (two independent "
          f"commands: {t_cli1 / t_pair:.2f}x); its start (process, imports, kernels): "
          f"~{t_cli1 - t_fused:.1f} s")
    rev = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT,
                         capture_output=True, text=True).stdout.strip()
    print(f"(commit {rev})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
