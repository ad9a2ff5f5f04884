"""Soak: the whole daemon (`sixaxis run`) for a long stretch of data; memory, fds, loss.

A service that runs for months must not grow. Two modes:

- `--mode replay` (default): `--hours` of data at `--rate` (1 kHz by default; a
  recording of the simulated sensor at that rate, `--loop-s` long, played in a loop with
  indices continuing) go through the whole chain (acquire with the replay source,
  decode, record) at `--speed` times real time, with files rotating (`--rotate-mb`) and
  retention pruning (`--keep-gb`) as configured. Samples in = what the acquisition
  published (its status counters); samples out = raw/forces and decoded samples found in
  the recordings, each file scanned as soon as it is closed (before retention deletes
  it), with holes counted. If the chain cannot take `--speed`, the losses show (the bus
  drops, never blocks). `--speed 0`: as fast as the chain goes, lossless: the replay
  source publishes as fast as possible and `bus.lossless = true` makes the acquisition's
  and the decoder's publishers wait for the slowest subscriber (back-pressure) instead
  of dropping; the run ends when `--hours` of data have been recorded (or at
  `--max-wall`).
  At 200 kHz (`--rate 200000`: 1.9 MB raw/forces messages of 100 ms) the defaults
  scale: a 10 s loop (`--loop-s`, 2 M samples), 256 MB files and 4 GB kept; the run
  refuses to start if those (plus the loop) do not fit in a quarter of the free disk.
  Niced on a shared machine, use `--speed 1 --lossless` there, not `--speed 0`: flat
  out, every process is busy all the time and every queue full (ZeroMQ's 1000 messages
  of 1-2 MB per pipe: GBs of RSS), and whenever other work took the cores the niced
  decoder went 10 s without a watchdog ping and `sixaxis run` killed it (BENCHMARKS.md,
  "Soak at 200 kHz"). Paced, the queues stay near empty and a stall only fills them.
- `--mode sim`: the daemon's default sources (the simulated sensor at `--rate`, 1 kHz
  by default, and the simulated IMU at 200 Hz), the default fused decoder and the
  recorder, paced in real time for `--seconds`, files rotated every `--rotate-minutes`
  (10; the daemon's default is 60; above 10 kHz also by `--rotate-mb`, with retention
  at `--keep-gb`). Samples in and out as above, IMU samples too. The simulator may not
  keep up with 200 kHz on a loaded machine: the report's samples/s says what it made.

Resident memory, CPU and open file descriptors of each process are sampled from /proc
every `--every` seconds (and /proc/PID/smaps_rollup, saved with `--json`); the figures
start after `--warmup`. Growth is given three ways, because a sample falls at a random
phase of the recorder's chunk work (buffers of up to `chunk_mb` alive or not): the
least-squares line, the Theil-Sen slope of all samples, and the Theil-Sen slope of the
floors (the minimum of each `--window` seconds: what stays resident between those
buffers), each as slope x duration / median RSS. `--analyse FILE.json` prints the
table again from a saved series.

The daemon's log (stderr) goes to a file in the run's folder; the report quotes the
recorder's heap switch (recording.heap.pin_thresholds, logged once at the first message
above 256 KB: `Recorder.adaptive_heap`) and when it came, or says it did not happen,
and counts the WARNING/ERROR lines. `--nice N` lowers the priority of the bench and the
daemon (inherited by every child): a memory soak on a shared machine, next to timing
benchmarks; its wall speed then says little (the report gives samples/s anyway).

    .venv/bin/python bench/bench_soak.py --hours 24 --speed 0 --max-wall 1380 --every 5
    .venv/bin/python bench/bench_soak.py --speed 0 --backlog-s 0 --keep-gb 2 --json soak.json
    .venv/bin/python bench/bench_soak.py --hours 24 --speed 100
    nice -n 19 .venv/bin/python bench/bench_soak.py --rate 200000 --speed 1 --lossless \
        --max-wall 3420 --every 5 --warmup 300 --keep-gb 3 --json soak200.json
    .venv/bin/python bench/bench_soak.py --mode sim --seconds 5400 --warmup 120 --json rt.json
"""

from __future__ import annotations

import argparse
import datetime
import itertools
import json
import os
import re
import shutil
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Iterator
from pathlib import Path

PAGE = os.sysconf("SC_PAGE_SIZE")
TICK = os.sysconf("SC_CLK_TCK")


def _free_ports(n: int) -> list[int]:
    socks = [socket.socket() for _ in range(n)]
    for s in socks:
        s.bind(("127.0.0.1", 0))
    ports = [s.getsockname()[1] for s in socks]
    for s in socks:
        s.close()
    return ports


def theil_sen(t: list[float], y: list[float]) -> float:
    """Median of the pairwise slopes: a trend that a few outliers (a chunk buffer held
    at one sample, a burst of allocations) cannot move, unlike a least-squares line."""
    slopes = [(y[j] - y[i]) / (t[j] - t[i])
              for i in range(len(t)) for j in range(i + 1, len(t)) if t[j] > t[i]]
    return statistics.median(slopes) if slopes else 0.0


Row = tuple[float, float, float, int]  # (s since start, RSS MB, CPU s, open fds)


def memory_figures(rows: list[Row], warmup: float, window: float) -> dict[str, float] | None:
    """Growth figures of one process's series, warm-up excluded; None if too short.

    Three ways, reported side by side because RSS moves by a few chunk buffers between
    samples: the least-squares line; the Theil-Sen slope of every sample; and the
    Theil-Sen slope of the floors (the minimum of each `window` seconds), i.e. what is
    resident at the same phase, between the transient buffers. Each slope is shown as
    growth over the run: slope x duration / median RSS.
    """
    base = [r for r in rows if r[0] >= warmup and r[1] > 0]  # 0: an exited process
    if len(base) < 3:
        return None
    t = [r[0] for r in base]
    rss = [r[1] for r in base]
    span = t[-1] - t[0]
    med = statistics.median(rss)
    fit = statistics.linear_regression(t, rss)
    floors: dict[int, tuple[float, float]] = {}
    for ti, ri in zip(t, rss, strict=True):
        k = int((ti - t[0]) // window)
        if k not in floors or ri < floors[k][1]:
            floors[k] = (ti, ri)
    ft = [v[0] for v in floors.values()]
    fr = [v[1] for v in floors.values()]
    cpu = [100 * (b[2] - a[2]) / (b[0] - a[0]) for a, b in itertools.pairwise(base)]
    return {
        "start_s": t[0], "end_s": t[-1], "rss_start": rss[0], "rss_end": rss[-1],
        "floor_start": fr[0], "floor_end": fr[-1], "windows": len(fr),
        "lsq_growth": fit.slope * span / med, "lsq_mb_h": fit.slope * 3600,
        "ts_growth": theil_sen(t, rss) * span / med,
        "ts_floor_growth": theil_sen(ft, fr) * span / med if len(fr) >= 3 else float("nan"),
        "min": min(rss), "max": max(rss), "median": med,
        "fds_start": base[0][3], "fds_end": base[-1][3],
        "cpu_median": statistics.median(cpu),
    }


def print_memory_table(series: dict[str, list[Row]], warmup: float, window: float) -> None:
    print(f"| process | RSS start / end MB (samples) | floor start / end MB (min of "
          f"{window:g} s windows) | least-squares growth | Theil-Sen growth, all samples "
          f"| Theil-Sen growth, floors | RSS min / max MB | fds start / end | median CPU % |")
    print("|---|---|---|---|---|---|---|---|---|")
    for name, rows in series.items():
        m = memory_figures(rows, warmup, window)
        if m is None:
            print(f"| {name} | (too few samples) | | | | | | | |")
            continue
        print(f"| {name} | {m['rss_start']:.1f} / {m['rss_end']:.1f} "
              f"| {m['floor_start']:.1f} / {m['floor_end']:.1f} ({m['windows']:.0f}) "
              f"| {100 * m['lsq_growth']:+.2f} % | {100 * m['ts_growth']:+.2f} % "
              f"| {100 * m['ts_floor_growth']:+.2f} % | {m['min']:.1f} / {m['max']:.1f} "
              f"| {m['fds_start']:.0f} / {m['fds_end']:.0f} | {m['cpu_median']:.0f} |")
    print(f"(from {warmup:g} s, the end of the warm-up, to the last sample; growth = slope x "
          f"that duration / median RSS)")


def _children(pid: int) -> dict[int, str]:
    """pid -> subcommand of the direct children of `pid`."""
    out = {}
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / "stat").read_text()
            cmd = (entry / "cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        ppid = int(stat.rsplit(")", 1)[1].split()[1])
        if ppid == pid and b"sixaxis.cli" in cmd:
            out[int(entry.name)] = cmd[cmd.index(b"sixaxis.cli") + 1].decode()
    return out


def _sample(pid: int) -> tuple[float, float]:
    """(RSS MB, CPU seconds user+system) of `pid`; OSError once it has exited."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    if fields[0] in ("Z", "X"):  # exited, not reaped yet: no memory to speak of
        raise ProcessLookupError(pid)
    cpu = (int(fields[11]) + int(fields[12])) / TICK
    rss = int(Path(f"/proc/{pid}/statm").read_text().split()[1]) * PAGE / 1e6
    return rss, cpu


def _alive(pid: int) -> bool:
    try:
        _sample(pid)
    except OSError:
        return False
    return True


def _smaps(pid: int) -> dict[str, int]:
    """kB fields of /proc/PID/smaps_rollup (Rss, Anonymous, ...): where the RSS is."""
    out = {}
    try:
        for line in Path(f"/proc/{pid}/smaps_rollup").read_text().splitlines()[1:]:
            key, _, rest = line.partition(":")
            parts = rest.split()
            if parts and parts[0].isdigit():
                out[key] = int(parts[0])
    except OSError:
        pass
    return out


def _fds(pid: int) -> int:
    try:
        return len(os.listdir(f"/proc/{pid}/fd"))
    except OSError:
        return -1


HEAP_SWITCH = "now come from the heap"  # recording.writer's INFO line at the switch
_LOG_TIME = re.compile(r"^(\d{4}-\d\d-\d\d \d\d:\d\d:\d\d,\d{3}) (\w+) ")


def read_log(path: Path, t0_wall: float) -> dict[str, object]:
    """What the daemon's log says about the soak: the recorder's heap switch (its INFO
    line, and when it came, in s after the sampling started: logging's asctime is local
    time to the ms), and how many WARNING / ERROR lines there were (the first few kept)."""
    out: dict[str, object] = {"heap_switch": None, "heap_switch_s": None,
                              "warnings": 0, "errors": 0, "problems": []}
    try:
        lines = path.read_text(errors="replace").splitlines()
    except OSError:
        return out
    problems: list[str] = []
    for line in lines:
        m = _LOG_TIME.match(line)
        if m is None:
            continue
        level = m.group(2)
        if HEAP_SWITCH in line and out["heap_switch"] is None:
            out["heap_switch"] = line
            at = datetime.datetime.strptime(m.group(1), "%Y-%m-%d %H:%M:%S,%f")
            out["heap_switch_s"] = at.timestamp() - t0_wall  # naive = local, as logged
        if level in ("WARNING", "ERROR", "CRITICAL"):
            out["warnings" if level == "WARNING" else "errors"] += 1  # type: ignore[operator]
            if len(problems) < 5:
                problems.append(line)
    out["problems"] = problems
    return out


class FileScanner:
    """Samples of raw/forces and decoded in closed recordings, with continuity."""

    def __init__(self, directory: Path) -> None:
        self.directory = directory
        self.done: set[Path] = set()
        self.samples = {"raw/forces": 0, "raw/imu": 0, "decoded": 0}
        self.next: dict[str, int] = {}
        self.holes = {"raw/forces": 0, "raw/imu": 0, "decoded": 0}  # missing inside a stream
        self.files = 0
        self.status: dict[str, dict[str, int]] = {}  # newest counters per component

    def _messages(self, path: Path) -> Iterator[tuple[str, bytes]]:
        """(topic, payload) of the counted topics, in file order. A file left without its
        summary (a recorder killed at the stop) gives the messages of its whole chunks."""
        from mcap.reader import make_reader

        from recording import reader

        topics = [*self.samples, "status"]
        if not reader.is_complete(path):
            for raw in reader.iter_raw(path, topics, allow_truncated=True):
                yield raw.topic, raw.payload
            return
        with path.open("rb") as f:
            for _, channel, message in make_reader(f).iter_messages(
                    topics=topics, log_time_order=False):
                yield channel.topic, message.data

    def scan(self, final: bool = False) -> None:
        import cbor2
        from mcap.exceptions import McapError

        from wire import codec

        files = sorted(self.directory.glob("sixaxis-*.mcap"))
        ready = files if final else files[:-1]  # the newest one is still being written
        for path in ready:
            if path in self.done:
                continue
            self.done.add(path)
            self.files += 1
            try:
                for t, data in self._messages(path):
                    if t == "status":
                        doc = cbor2.loads(data)
                        self.status[doc["component"]] = dict(doc["counters"])
                        continue
                    # the header only: a full decode of 2 MB blocks (200 kHz) made the
                    # scan as slow as the chain, and retention would outrun it
                    head = codec.peek(t, data)
                    n, first = head.samples, head.header.first_sample
                    expected = self.next.get(t)
                    if expected is not None and first > expected:
                        self.holes[t] += first - expected
                    self.next[t] = max(expected or 0, first + n)
                    self.samples[t] += n
            except (OSError, ValueError, McapError) as exc:  # pruned under us, or damaged
                print(f"  scan {path.name}: {exc}", file=sys.stderr)

    def run(self, stop: threading.Event, period: float) -> None:
        """Scan every `period` s until `stop` (a thread of its own: at 200 kHz a scan
        takes seconds, and the memory must still be sampled every `--every`)."""
        while not stop.wait(period):
            self.scan()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--mode", choices=("replay", "sim"), default="replay")
    ap.add_argument("--hours", type=float, default=24.0, help="replay: hours of data")
    ap.add_argument("--speed", type=float, default=100.0,
                    help="replay: x real time; 0 = as fast as the chain goes, lossless")
    ap.add_argument("--lossless", action="store_true",
                    help="replay at --speed > 0: bus.lossless = true too (always at 0)")
    ap.add_argument("--loop-s", type=float, default=None,
                    help="replay: recording length, s (default: 60, at most 2 M samples)")
    ap.add_argument("--rotate-mb", type=float, default=None,
                    help="recorder.rotate_mb (default: 50; 256 above 10 kHz; sim: above it only)")
    ap.add_argument("--keep-gb", type=float, default=None,
                    help="recorder.keep_gb (default: 0.5; 4 above 10 kHz; sim: above it only)")
    ap.add_argument("--backlog-s", type=float, default=None,
                    help="bus.backlog_s for the run (default: the daemon's, 30 s)")
    ap.add_argument("--max-wall", type=float, default=900.0,
                    help="replay: stop after this many seconds of wall time anyway")
    ap.add_argument("--seconds", type=float, default=300.0, help="sim: duration")
    ap.add_argument("--rate", type=float, default=1000.0,
                    help="DAQ sample rate, Hz (the daemon's default: 1000); replay: of the "
                         "loop recording, and --hours count hours of data at it")
    ap.add_argument("--nice", type=int, default=0,
                    help="add this to the bench's and the daemon's niceness (19: lowest)")
    ap.add_argument("--rotate-minutes", type=float, default=10.0,
                    help="sim: recorder.rotate_minutes (the daemon's default: 60)")
    ap.add_argument("--every", type=float, default=10.0, help="sampling period, s")
    ap.add_argument("--warmup", type=float, default=30.0, help="seconds before the baseline")
    ap.add_argument("--window", type=float, default=60.0,
                    help="seconds per window for the RSS floors (the minimum of each)")
    ap.add_argument("--analyse", type=Path, default=None, metavar="JSON",
                    help="only print the memory table of a series saved with --json")
    ap.add_argument("--json", type=Path, default=None, help="write the series here")
    ap.add_argument("--keep", action="store_true", help="keep the recordings (default: delete)")
    args = ap.parse_args()
    if args.analyse is not None:
        saved = json.loads(args.analyse.read_text())["series"]
        print_memory_table({k: [tuple(r) for r in v] for k, v in saved.items()},
                           args.warmup, args.window)
        return 0
    if args.rate <= 0:
        ap.error(f"--rate {args.rate:g}: must be > 0 Hz")
    fast = args.rate > 10000  # 200 kHz class: MB messages, tens of MB/s to disk
    if args.loop_s is None:
        args.loop_s = min(60.0, 2e6 / args.rate)  # 10 s at 200 kHz: 2 M samples
    if args.rotate_mb is None:
        args.rotate_mb = 256.0 if fast else 50.0
    if args.keep_gb is None:
        args.keep_gb = 4.0 if fast else 0.5  # the scan's slack
    if args.nice:
        os.nice(args.nice)  # inherited by `sixaxis run` and its children

    tmp = Path(tempfile.mkdtemp(prefix="sixaxis-soak-"))
    # sim at 1 kHz: rotation by time only, as the daemon (a few GB a day); else retention
    bounded = args.mode == "replay" or fast
    if bounded:
        # The loop (lz4: about the raw size, 12 x 8 B per sample) plus what retention
        # keeps plus the open file: the disk stays bounded, well under what is free.
        loop_bytes = args.loop_s * args.rate * 96 if args.mode == "replay" else 0.0
        need = loop_bytes + args.keep_gb * 1e9 + 2 * args.rotate_mb * 1e6
        free = shutil.disk_usage(tmp).free
        if need > free / 4:
            shutil.rmtree(tmp, ignore_errors=True)
            ap.error(f"--loop-s {args.loop_s:g} at --rate {args.rate:g} with --keep-gb "
                     f"{args.keep_gb:g} needs up to {need / 1e9:.1f} GB in {tmp.parent}: "
                     f"more than a quarter of the {free / 1e9:.1f} GB free")
    p1, p2, p3 = _free_ports(3)
    rec = tmp / "rec"
    if args.mode == "replay":
        sys.path.insert(0, str(Path(__file__).resolve().parent))
        from bench_latency import make_recording

        src = make_recording(args.rate, args.loop_s, 100.0, tmp / "src")
        wall = (min(args.hours * 3600 / args.speed, args.max_wall) if args.speed > 0
                else args.max_wall)
        daq = f"replay://{src}?speed={args.speed:g}&loop=true"
        imu = ""
        extra = f"rotate_mb = {args.rotate_mb:g}\nkeep_gb = {args.keep_gb:g}\n"
    else:
        # The daemon's default sources (config.daemon.AcquireSection) at --rate.
        wall = args.seconds
        daq = f"sim://paper-table1?rate={args.rate:g}&ac=false"
        imu = "sim://paper-table1?rate=200"
        extra = f"rotate_minutes = {args.rotate_minutes:g}\n"
        if fast:  # ~60 MB/s of files at 200 kHz: rotation by size and retention too
            extra += f"rotate_mb = {args.rotate_mb:g}\nkeep_gb = {args.keep_gb:g}\n"
    cfg = tmp / "daemon.toml"
    cfg.write_text(
        f'[acquire]\ndaq = "{daq}"\nimu = "{imu}"\nendpoint = "tcp://127.0.0.1:{p1}"\n'
        f'[decoder]\nendpoint = "tcp://127.0.0.1:{p2}"\n'
        f'[recorder]\ndirectory = "{rec}"\nstatus_endpoint = "tcp://127.0.0.1:{p3}"\n'
        f'{extra}[service]\nstate_dir = "{tmp / "state"}"\n'
        + "[bus]\n"
        + (f"backlog_s = {args.backlog_s:g}\n" if args.backlog_s is not None else "")
        + ("lossless = true\n" if args.mode == "replay" and (args.speed == 0 or args.lossless)
           else ""))
    log_path = tmp / "daemon.log"  # every child's stderr (the supervisor passes it on)
    log_file = log_path.open("w")
    run = subprocess.Popen([sys.executable, "-m", "sixaxis.cli", "run", "--config", str(cfg),
                            "--quiet"], stdout=subprocess.PIPE, stderr=log_file,
                           text=True, cwd=tmp)
    log_file.close()  # the child has its own copy
    scanner = FileScanner(rec)
    scan_stop = threading.Event()
    scan_thread = threading.Thread(target=scanner.run, args=(scan_stop, min(args.every, 2.0)),
                                   name="soak-scan", daemon=True)
    series: dict[str, list[tuple[float, float, float, int]]] = {}
    smaps: dict[str, list[tuple[float, dict[str, int]]]] = {}
    counters: dict[str, dict[str, int]] = {}
    target = args.hours * 3600 * args.rate  # samples of data at --rate
    restarts: list[tuple[float, str]] = []  # (s, process) of children that went away
    t0_wall = time.time()
    try:
        deadline = time.monotonic() + 600  # decode compiles its kernels before acquire starts
        kids: dict[int, str] = {}
        while time.monotonic() < deadline and run.poll() is None:
            kids = _children(run.pid)
            if {"record", "decode", "acquire"} <= set(kids.values()):
                break
            time.sleep(0.5)
        kids = {run.pid: "run", **kids}
        series = {name: [] for name in kids.values()}
        smaps = {name: [] for name in kids.values()}
        t0 = time.monotonic()
        t0_wall = time.time()
        scan_thread.start()
        last_dump = t0
        while time.monotonic() - t0 < wall and run.poll() is None:
            if (args.mode == "replay"
                    and scanner.status.get("acquire", {}).get("force_samples", 0) >= target):
                break
            now = time.monotonic() - t0
            # A child restarted by `sixaxis run` (its watchdog, a crash) comes back after
            # a back-off: the new process is a series of its own ("decode#2"), as its
            # memory starts afresh.
            for pid in [pid for pid in kids if pid != run.pid and not _alive(pid)]:
                restarts.append((now, kids.pop(pid)))
            if restarts:  # (cheap: /proc has ~100 entries; only once one went away)
                for pid, sub in _children(run.pid).items():
                    if pid not in kids:
                        n = sum(1 for name in series if name.split("#")[0] == sub)
                        name = f"{sub}#{n + 1}" if n else sub
                        kids[pid] = name
                        series.setdefault(name, [])
                        smaps.setdefault(name, [])
            for pid, name in list(kids.items()):
                try:
                    rss, cpu = _sample(pid)
                except OSError:
                    continue
                series[name].append((now, rss, cpu, _fds(pid)))
                smaps[name].append((now, _smaps(pid)))
            if args.json is not None and time.monotonic() - last_dump > 60:
                last_dump = time.monotonic()  # a partial series survives a killed run
                args.json.write_text(json.dumps({"series": series, "smaps": smaps}))
                print(f"  {now:.0f} s: " + ", ".join(
                    f"{n} {r[-1][1]:.1f} MB" for n, r in series.items() if r), flush=True)
            time.sleep(args.every)
        elapsed = time.monotonic() - t0
    finally:
        run.send_signal(signal.SIGTERM)
        try:
            out, _ = run.communicate(timeout=180)
        except subprocess.TimeoutExpired:
            run.kill()
            out, _ = run.communicate()
    scan_stop.set()
    if scan_thread.is_alive():
        scan_thread.join()
    scanner.scan(final=True)
    # The final status of each service (written into the recording at the stop).
    counters = scanner.status
    logged = read_log(log_path, t0_wall)
    niced = f", niced {os.nice(0)}" if os.nice(0) else ""
    rate_k = f"{args.rate / 1000:g} kHz"

    if args.mode == "replay":
        data_h = counters.get("acquire", {}).get("force_samples", 0) / args.rate / 3600.0
        print(f"soak (replay): {elapsed:.0f} s of wall time at {args.speed:g} x real time "
              f"= {data_h:.2f} h of {rate_k} data (target {args.hours:g} h; a "
              f"{args.loop_s:g} s loop), files of {args.rotate_mb:g} MB, keep "
              f"{args.keep_gb:g} GB; sampled every {args.every:g} s, baseline after "
              f"{args.warmup:g} s{niced}")
    else:
        print(f"soak (sim): {elapsed:.0f} s at {args.rate:g} Hz x 12 channels (+ IMU 200 Hz), "
              f"sampled every {args.every:g} s, baseline after {args.warmup:g} s{niced}")
    print_memory_table(series, args.warmup, args.window)
    acq = counters.get("acquire", {})
    r = counters.get("recorder", {})
    print(f"samples in (the acquisition's final status): "
          f"{acq.get('force_samples', '?')} force samples in "
          f"{acq.get('force_blocks', '?')} blocks, {acq.get('imu_samples', '?')} IMU samples"
          + (f", {acq.get('daq.loops', '?')} passes of the recording"
             if args.mode == "replay" else ""))
    print(f"samples out (recordings, {scanner.files} files scanned, the oldest deleted by "
          f"retention only after their scan): raw/forces {scanner.samples['raw/forces']} "
          f"(holes {scanner.holes['raw/forces']}), decoded {scanner.samples['decoded']} "
          f"(holes {scanner.holes['decoded']}), raw/imu {scanner.samples['raw/imu']} "
          f"(holes {scanner.holes['raw/imu']})")
    print(f"recorder: received {r.get('received', '?')}, dropped {r.get('dropped', '?')}, "
          f"missed upstream {r.get('missed_upstream', '?')}, files {r.get('files', '?')}, "
          f"deleted by retention {r.get('deleted', '?')}")
    written = r.get("files")
    if isinstance(written, int) and written > scanner.files:
        # retention outran the scan (a fast replay, small keep_gb): those files' samples
        # show as holes above although the recorder wrote them; rerun with a larger
        # --keep-gb to see every file
        print(f"WARNING: {written - scanner.files} of {written} files were deleted by "
              f"retention before the scan reached them: the holes above include their "
              f"samples (use a larger --keep-gb)")
    dec = counters.get("decoder", {})
    lost = {k: v for k, v in dec.items() if "lost" in k or "missed" in k}
    print(f"decoder (final status): {lost}")
    fs = int(acq.get("force_samples", 0))
    lost_raw = fs - scanner.samples["raw/forces"]
    lost_dec = fs - scanner.samples["decoded"]
    print(f"lost (samples in - samples out): raw/forces {lost_raw}, decoded {lost_dec}; "
          f"recorder dropped {r.get('dropped', '?')}, missed upstream "
          f"{r.get('missed_upstream', '?')}")
    if logged["heap_switch"] is not None:
        print(f"recorder heap switch: yes, {logged['heap_switch_s']:.1f} s after the "
              f"sampling started (negative: before it): {logged['heap_switch']}")
    else:
        print("recorder heap switch: no (no message above 256 KB, or not glibc)")
    print(f"children restarted by `sixaxis run`: {len(restarts)}"
          + "".join(f"; {name} gone at {t:.0f} s" for t, name in restarts[:10]))
    print(f"daemon log: {logged['warnings']} WARNING, {logged['errors']} ERROR lines"
          + "".join(f"\n  {line}" for line in logged["problems"]))  # type: ignore[attr-defined]
    print(f"data: {fs / args.rate / 3600:.2f} h of {rate_k} data in {elapsed:.0f} s of wall "
          f"time = {fs / max(elapsed, 1e-9):,.0f} samples/s = "
          f"{fs / args.rate / max(elapsed, 1e-9):.2f} x real time{niced}")
    report = {
        "mode": args.mode, "rate_hz": args.rate,
        "speed": args.speed if args.mode == "replay" else None, "nice": os.nice(0),
        "elapsed_s": elapsed, "samples_in": fs, "samples_out": dict(scanner.samples),
        "holes": dict(scanner.holes), "lost": {"raw/forces": lost_raw, "decoded": lost_dec},
        "recorder": r, "decoder_lost": lost, "files_scanned": scanner.files,
        "samples_per_s": fs / max(elapsed, 1e-9), "restarts": restarts, **logged,
        "memory": {name: memory_figures(rows, args.warmup, args.window)
                   for name, rows in series.items()},
    }
    for line in out.splitlines():
        if line.startswith("self-check"):
            print(line)
    if not args.keep:
        shutil.rmtree(tmp, ignore_errors=True)
    if args.json is not None:
        args.json.write_text(json.dumps({"series": series, "smaps": smaps,
                                         "counters": counters,
                                         "samples": scanner.samples,
                                         "holes": scanner.holes, "report": report}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
