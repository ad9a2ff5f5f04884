"""`sixaxis report REC.mcap [-o DIR]`: the paper's figures of merit for a recording."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

NAME = "report"
HELP = ("accuracy report of a recording: eq. 39 errors against the reference IMU (and the "
        "truth, simulated), branch-force error, decoding time, IMU offset, plots")


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("file", metavar="REC.mcap", help="a recording with raw/forces, "
                        "raw/imu and decoded topics")
    parser.add_argument("-o", "--output", metavar="DIR",
                        help="folder for summary.txt, report.json and the PNGs; "
                        "default REC.report/ beside the recording")
    parser.add_argument("--preset", metavar="NAME",
                        help="sensor preset instead of the one stored in the recording")
    parser.add_argument("--no-plots", action="store_true", help="numbers only, no PNGs")
    parser.add_argument("-q", "--quiet", action="store_true", help="no progress")


def run(args: argparse.Namespace) -> int:
    from lab.report import run_report

    return run_report(Path(args.file), Path(args.output) if args.output else None,
                      preset=args.preset, plots=not args.no_plots, quiet=args.quiet,
                      out=sys.stdout, err=sys.stderr)
