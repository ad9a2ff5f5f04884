"""Cost of the Foxglove export (`sixaxis export --foxglove`), against reading the recording.

    .venv/bin/python bench/bench_foxglove.py RECORDING.mcap [--repeats 3]

Per variant, the median of `repeats` runs: input MB/s, seconds of CPU per second of
recorded data (what writing these channels live, in the recorder or the bridge, would
cost a core), the output/input size ratio. The baseline, measured in the same run, is
the plain read of the recording (CBOR decode of every message, no output).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

from recording import reader
from viz.export import export_foxglove


def _read(path: Path) -> float:
    t0 = time.process_time()
    for _ in reader.iter_messages(path):
        pass
    return time.process_time() - t0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("recording", type=Path)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    info = reader.info(args.recording)
    samples, rate = 0, 0.0  # recorded seconds: the decoded samples over their rate
    for msg in reader.iter_messages(args.recording, topics=["decoded"]):
        samples, rate = samples + msg.acc.shape[0], msg.header.rate_hz
    span_s = samples / rate
    size_mb = args.recording.stat().st_size / 1e6
    base = statistics.median(_read(args.recording) for _ in range(args.repeats))
    print(f"recording {args.recording.name}: {size_mb:.2f} MB, {span_s:.1f} s of samples at "
          f"{rate:g} Hz, messages {sum(info.message_counts.values())}")
    print("| variant | input MB/s | CPU s per recorded s | CPU / plain read | out MB | "
          "out / in | Foxglove messages |")
    print("|---|---:|---:|---:|---:|---:|---:|")
    print(f"| plain read (baseline) | {size_mb / base:.2f} | {base / span_s:.3f} | 1.0 | - | - "
          f"| - |")
    with tempfile.TemporaryDirectory() as tmp:
        for label, rate in (("every sample (1 kHz)", 0.0), ("--max-rate-hz 100", 100.0)):
            cpu: list[float] = []
            out_mb, n_out = 0.0, 0
            for _ in range(args.repeats):
                t0 = time.process_time()
                stats = export_foxglove(args.recording, Path(tmp) / "out.mcap",
                                        max_rate_hz=rate, overwrite=True)
                cpu.append(time.process_time() - t0)
                out_mb, n_out = stats.bytes_out / 1e6, sum(stats.messages_out.values())
            c = statistics.median(cpu)
            print(f"| {label} | {size_mb / c:.2f} | {c / span_s:.3f} | {c / base:.1f} | "
                  f"{out_mb:.2f} | {out_mb / size_mb:.2f} | {n_out} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
