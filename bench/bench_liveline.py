"""Cost of the live line (sixaxis/liveline.py) per period, at 1 kHz and at 200 kHz.

    .venv/bin/python bench/bench_liveline.py [--repeats 21]

A `PeriodStats` holds 2 s of decoded blocks (100 ms each, random motion, no flags); the
time is `snapshot()` + `format_line()`, once per period in `sixaxis run`. Reported:
median, and the ratio to the baseline measured in the same run: numpy's own RMS and
peak of |a| and |e| over the same samples already in one array (the least any exact
statistic costs), so that the figure says what the line adds.
"""

from __future__ import annotations

import argparse
from functools import partial

import numpy as np
from bench_decode import median_time  # run as a script: bench/ is on sys.path

from sixaxis import liveline
from wire import messages as m


def _blocks(rate: int) -> list[m.DecodedBlock]:
    rng = np.random.default_rng(0)
    n = rate // 10
    out = []
    for k in range(20):
        h = m.Header(seq=k, first_sample=k * n, rate_hz=float(rate), utc_ns=0, mono_ns=0)
        out.append(m.DecodedBlock(h, rng.normal(size=(n, 3)), rng.normal(size=(n, 3)),
                                  np.tile([0.0, 0.0, 0.0, 1.0], (n, 1)), np.zeros((n, 3)),
                                  np.zeros((n, 6)), np.zeros(n, np.uint32)))
    return out


def _numpy_rms_peak(acc: np.ndarray, eps: np.ndarray) -> list[float]:
    out = []
    for x in (acc, eps):
        n2 = np.einsum("ij,ij->i", x, x)
        out += [float(np.sqrt(n2.mean())), float(np.sqrt(n2.max()))]
    return out


def _line(stats: liveline.PeriodStats) -> str:
    return liveline.format_line(stats.snapshot(1.0), 80)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=21)
    args = ap.parse_args()
    print("| rate | snapshot + line, median | baseline (numpy RMS/peak) | ratio |")
    print("|---|---|---|---|")
    for rate in (1000, 200_000):
        stats = liveline.PeriodStats(1.0)
        blocks = _blocks(rate)
        for b in blocks:
            stats.take(b)
        acc = np.concatenate([b.acc for b in blocks[-10:]])
        eps = np.concatenate([b.eps for b in blocks[-10:]])
        line = median_time(partial(_line, stats), args.repeats)
        base = median_time(partial(_numpy_rms_peak, acc, eps), args.repeats)
        print(f"| {rate} Hz | {line * 1e3:.2f} ms | {base * 1e3:.2f} ms | {line / base:.1f} |")


if __name__ == "__main__":
    main()
