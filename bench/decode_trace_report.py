"""Where the decode process's time went, from a `bench_latency.py --trace DIR` run.

    .venv/bin/python bench/decode_trace_report.py DIR/decode-PID.json [--skip-s 12]

Prints per traced step (bench/decode_trace/sitecustomize.py) the calls' wall time
(p50 / p99 / max, ms), their summed wall and thread-CPU time, page faults and
involuntary context switches; the GC pauses per generation; and for the force blocks
after the warm-up (`--skip-s` seconds of data): the time from a block's last sample to
the decoded publish that follows its handling, and, for the blocks at or above its p50,
p90 and p99, what the decode loop was doing between the block's last sample and the
moment it took the block (the block's wait: a checkpoint write, the work on the blocks
before it, a status, a GC pause, or waiting in receive).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import numpy as np

TOP = ("handle", "publish", "status", "checkpoint", "recv", "gc")  # the loop's own steps


def _ms(ns: float) -> float:
    return ns / 1e6


def report(events: list[list[Any]], skip_s: float) -> None:
    events.sort(key=lambda e: e[1])
    tags: dict[str, list[list[Any]]] = {}
    for e in events:
        tags.setdefault(e[0], []).append(e)
    print("step         calls   wall p50 / p99 / max ms   wall s   cpu s   minflt   ivcsw")
    for tag, ev in tags.items():
        d = np.array([_ms(e[2] - e[1]) for e in ev])
        p50, p99 = np.percentile(d, [50, 99])
        print(f"{tag:10s} {len(ev):7d}   {p50:7.2f} / {p99:7.2f} / {d.max():7.2f}"
              f"   {d.sum() / 1e3:6.2f}  {sum(e[3] for e in ev) / 1e9:6.2f}"
              f"  {sum(e[4] for e in ev):7d}  {sum(e[6] for e in ev):6d}")
    for gen in range(3):
        d = np.array([_ms(e[2] - e[1]) for e in tags.get("gc", []) if e[7][0] == gen])
        if len(d):
            print(f"gc generation {gen}: {len(d)} pauses, p50 {np.median(d):.2f} ms, "
                  f"max {d.max():.2f} ms")
    # The force blocks and the decoded publish right after each one's handling.
    pubs = [e for e in tags.get("publish", []) if e[7][0] == "DecodedBlock"]
    pub_t = np.array([e[1] for e in pubs])
    rows = []
    for e in tags.get("handle", []):
        if not e[7]:
            continue
        first, n, mono0, rate = e[7]
        last = mono0 + (n - 1) * 1e9 / rate
        i = int(np.searchsorted(pub_t, e[2]))
        if first < skip_s * rate or i >= len(pubs):
            continue
        rows.append((last, e[1], pub_t[i]))
    if not rows:
        print("no force blocks after the warm-up")
        return
    lat = np.array([_ms(p - last) for last, _, p in rows])
    print(f"{len(rows)} blocks: last sample to decoded publish p50 / p99 / max "
          f"{np.percentile(lat, 50):.1f} / {np.percentile(lat, 99):.1f} / {lat.max():.1f} ms")
    top = [e for e in events if e[0] in TOP]
    starts = np.array([e[1] for e in top])
    for q in (50, 90, 99):
        sel = [r for r, x in zip(rows, lat, strict=True) if x >= np.percentile(lat, q)]
        spent: dict[str, float] = {}
        for last, took, _ in sel:
            i = max(0, int(np.searchsorted(starts, last - 1e9)))
            while i < len(top) and top[i][1] < took:
                ov = min(top[i][2], took) - max(top[i][1], last)
                if ov > 0:
                    spent[top[i][0]] = spent.get(top[i][0], 0.0) + _ms(ov) / len(sel)
                i += 1
        wait = np.mean([_ms(took - last) for last, took, _ in sel])
        parts = ", ".join(f"{k} {v:.1f}" for k, v in sorted(spent.items(), key=lambda x: -x[1]))
        print(f"blocks >= p{q} ({len(sel)}): waited {wait:.1f} ms from the last sample to "
              f"being taken, of which (ms) {parts}")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("trace", type=Path, help="decode-PID.json of a --trace run")
    ap.add_argument("--skip-s", type=float, default=12.0,
                    help="seconds of data left out at the start (bench_latency's --warmup)")
    args = ap.parse_args()
    report(json.loads(args.trace.read_text()), args.skip_s)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
