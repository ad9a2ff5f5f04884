"""`sixaxis calibrate REC.mcap [-o calibration.toml]`: fit a calibration file from a run
with the reference IMU (lab/calibrate.py does the work; docs/calibrate.md)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

NAME = "calibrate"
HELP = ("fit per-channel sensitivity and offset and the IMU mounting from a run with the "
        "reference IMU; write a calibration file")


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("recording", metavar="REC.mcap", help="a recording with raw/forces "
                        "and raw/imu (a DC-coupled chain, the IMU fixed to the pedestal)")
    parser.add_argument("-o", "--output", metavar="FILE", default="calibration.toml",
                        help="calibration file to write (default calibration.toml)")
    parser.add_argument("--force", action="store_true", help="overwrite FILE if it exists")
    parser.add_argument("--holdout", type=float, default=0.3, metavar="FRACTION",
                        help="the last FRACTION of the run checks the fit (default 0.3)")
    parser.add_argument("--bandwidth", type=float, default=None, metavar="HZ",
                        help="the IMU's low-pass, applied to the volts too (default: the "
                        "recording's decoder.imu_bandwidth_hz)")
    parser.add_argument("--imu-offset-ms", type=float, default=None, metavar="MS",
                        help="IMU time offset (default: estimated from the data)")
    parser.add_argument("--keep-mount", action="store_true",
                        help="do not fit the IMU mounting; keep the recording's")
    parser.add_argument("--decoupling", action="store_true",
                        help="also fit a 6x12 decoupling matrix (stored; not applied by the "
                        "decoder yet)")
    parser.add_argument("--preset", metavar="NAME", help="sensor preset in place of the "
                        "recording's sensor.preset")
    parser.add_argument("--json", metavar="FILE", help="also write the summary as JSON")
    parser.add_argument("--plot", metavar="PNG", help="draw gains and residuals (needs "
                        "sixaxis[plots])")
    parser.add_argument("-q", "--quiet", action="store_true", help="no progress line")


def run(args: argparse.Namespace) -> int:
    from lab import calibrate as cal
    from lab.inputs import LabInputError
    from lab.plots import PlotsUnavailable
    from lab.progress import Progress

    out = Path(args.output)
    if out.exists() and not args.force:
        print(f"sixaxis calibrate: {out} exists; give --force to overwrite it or -o another "
              "file", file=sys.stderr)
        return 2
    progress = Progress("calibrate", unit="steps", enabled=not args.quiet)
    try:
        result = cal.calibrate(
            args.recording, holdout=args.holdout, bandwidth_hz=args.bandwidth,
            time_offset_s=None if args.imu_offset_ms is None else args.imu_offset_ms / 1e3,
            fit_mount=not args.keep_mount, decoupling=args.decoupling, preset=args.preset,
            progress=progress)
    except (LabInputError, ValueError) as exc:
        progress.close()
        print(f"sixaxis calibrate: {str(exc).splitlines()[0]}", file=sys.stderr)
        return 2
    progress.close()
    print("\n".join(result.summary()))
    try:
        cal.write(result, out)
        print(f"wrote {out}")
        if args.json:
            Path(args.json).write_text(json.dumps(result.as_dict(), indent=2) + "\n")
            print(f"wrote {args.json}")
    except OSError as exc:
        print(f"sixaxis calibrate: cannot write: {exc}", file=sys.stderr)
        return 1
    if args.plot:
        try:
            print(f"wrote {cal.plot(result, args.plot)}")
        except PlotsUnavailable as exc:
            print(f"sixaxis calibrate: {exc}", file=sys.stderr)
    return 0
