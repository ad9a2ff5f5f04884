"""`sixaxis recover`: salvage the complete chunks of a truncated recording."""

from __future__ import annotations

import argparse
import sys

NAME = "recover"
HELP = "salvage every complete chunk of a truncated MCAP recording into a valid file"


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("file", metavar="FILE", help="the truncated recording")
    parser.add_argument("-o", "--output", metavar="OUT",
                        help="output file; default FILE with suffix .recovered.mcap")
    parser.add_argument("-q", "--quiet", action="store_true", help="no progress line")


def run(args: argparse.Namespace) -> int:
    from lab.progress import Progress
    from recording.reader import RecordingError
    from recording.recover import recover

    progress = Progress("recover", unit="MB", scale=1e6, enabled=not args.quiet)
    try:
        result = recover(args.file, args.output, progress=progress)
    except (OSError, RecordingError) as exc:
        progress.close()
        print(f"sixaxis recover: {exc}", file=sys.stderr)
        return 1
    progress.close()
    print(result.summary())
    return 0
