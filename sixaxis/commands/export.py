"""`sixaxis export IN.mcap -o OUT.mcap --foxglove`: a recording rewritten for Foxglove."""

from __future__ import annotations

import argparse
import sys

NAME = "export"
HELP = "rewrite a recording for another tool (--foxglove: per-sample channels Foxglove reads)"


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("input", metavar="IN.mcap", help="a recording of the daemon")
    parser.add_argument("-o", "--output", required=True, metavar="OUT.mcap",
                        help="the file to write")
    parser.add_argument("--foxglove", action="store_true",
                        help="per-sample JSON (JSON Schema) and Foxglove protobuf channels, "
                             "for the Foxglove app (docs/foxglove.md); the only format so far")
    parser.add_argument("--max-rate-hz", type=float, default=0.0, metavar="HZ",
                        help="decimate per-sample channels above this rate (default 0: keep "
                             "every sample)")
    parser.add_argument("--force", action="store_true", help="replace OUT if it exists")
    parser.add_argument("--quiet", action="store_true", help="no progress, no summary")


def run(args: argparse.Namespace) -> int:
    if not args.foxglove:
        print("sixaxis export: choose the output format: --foxglove", file=sys.stderr)
        return 2
    if not (args.max_rate_hz >= 0):
        print(f"sixaxis export: --max-rate-hz: expected a number >= 0, got {args.max_rate_hz}",
              file=sys.stderr)
        return 2
    try:
        from viz.export import ExportError, export_foxglove
    except ImportError as exc:
        print(f"sixaxis export: --foxglove needs the foxglove-sdk package: "
              f"pip install 'sixaxis[foxglove]' ({exc})", file=sys.stderr)
        return 2
    from lab.progress import Progress

    progress = Progress("export", unit="messages", enabled=not args.quiet)
    try:
        stats = export_foxglove(args.input, args.output, max_rate_hz=args.max_rate_hz,
                                overwrite=args.force, progress=progress)
    except ExportError as exc:
        progress.enabled = False
        print(f"sixaxis export: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        progress.enabled = False
        print(f"sixaxis export: {args.output}: {exc.strerror or exc}", file=sys.stderr)
        return 1
    progress.close()
    if not args.quiet:
        counts = ", ".join(f"{t} {n}" for t, n in sorted(stats.messages_out.items()))
        print(f"wrote {stats.output} ({stats.bytes_out / 1e6:.2f} MB from "
              f"{stats.bytes_in / 1e6:.2f} MB, {stats.mb_per_s:.2f} MB/s): {counts}"
              + ("" if stats.reference else "; no /reference, /error: not a sim:// recording"))
    return 0
