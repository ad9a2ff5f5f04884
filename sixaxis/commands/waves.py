"""`sixaxis waves`: significant wave height from a buoy's recording (lab/waves.py)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

NAME = "waves"
HELP = "wave height (Hs = 4 sqrt(m0), H1/3) from the decoded vertical acceleration of a buoy"


def configure(parser: argparse.ArgumentParser) -> None:
    from lab.waves import WaveSettings

    d = WaveSettings()
    parser.add_argument("file", metavar="REC.mcap", help="a recording with the decoded topic")
    parser.add_argument("-o", "--output", metavar="DIR", default=None,
                        help="folder for waves.json and the plots; default REC-waves/ in the "
                             "current folder")
    parser.add_argument("--window", type=float, default=d.window_s, metavar="S",
                        help=f"analysis window, s (consecutive whole windows; default "
                             f"{d.window_s:g}, a wave buoy's 20-minute burst)")
    parser.add_argument("--band", type=float, nargs=2, default=list(d.band_hz),
                        metavar=("F1", "F2"),
                        help=f"wave band, Hz: below F1 is drift, above F2 noise (default "
                             f"{d.band_hz[0]:g} {d.band_hz[1]:g})")
    parser.add_argument("--segment", type=float, default=d.segment_s, metavar="S",
                        help=f"Welch segment, s (default {d.segment_s:g})")
    parser.add_argument("--json", action="store_true",
                        help="print the JSON summary instead of the table (it is written "
                             "to DIR/waves.json either way)")
    parser.add_argument("--no-plots", action="store_true", help="numbers only")
    parser.add_argument("-q", "--quiet", action="store_true", help="no progress lines")


def run(args: argparse.Namespace) -> int:
    from lab.inputs import LabInputError
    from lab.plots import PlotsUnavailable
    from lab.progress import Progress
    from lab.waves import WaveSettings, analyse, plot, summary, to_json

    settings = WaveSettings(window_s=args.window, band_hz=(args.band[0], args.band[1]),
                            segment_s=args.segment)
    progress = Progress("waves", unit="windows", enabled=not args.quiet)
    try:
        result = analyse(args.file, settings, progress=progress)
    except LabInputError as exc:
        if progress.done:  # end a bar already drawn; nothing to report otherwise
            progress.close()
        print(f"sixaxis waves: {exc}", file=sys.stderr)
        return 2  # bad input, as for every lab tool (1: a failure while writing)
    progress.close()
    out = Path(args.output) if args.output else Path(f"{Path(args.file).stem}-waves")
    try:
        out.mkdir(parents=True, exist_ok=True)
        doc = to_json(result)
        (out / "waves.json").write_text(json.dumps(doc, indent=1) + "\n")
    except OSError as exc:
        print(f"sixaxis waves: {out}: cannot write: {exc.strerror or exc}", file=sys.stderr)
        return 1
    written = [out / "waves.json"]
    plots_line = ""
    if not args.no_plots:
        try:
            written += plot(result, out)
        except PlotsUnavailable as exc:
            plots_line = str(exc)
    if args.json:
        print(json.dumps(doc, indent=1))
    else:
        print(summary(result))
        print("wrote " + ", ".join(str(p) for p in written))
    if plots_line:
        print(plots_line, file=sys.stderr)
    return 0
