"""`sixaxis redecode IN... -o OUT`: re-run the decoder on recordings (lab.redecode)."""

from __future__ import annotations

import argparse
import sys

NAME = "redecode"
HELP = "re-decode recordings with another method, attitude, calibration or sensor model"

EPILOG = """\
Each IN (a recording, or a folder of them) gives OUT/<its name>; files run in parallel.
Written as OUT/<name>.mcap.partial and renamed when complete: an interrupted run leaves
no half file under the final name, and a rerun skips the outputs made from the same
source with the same options.
Raw topics are copied byte for byte, the decoded topics replaced (docs/redecode.md).
exit codes: 0 every file re-decoded or up to date; 1 some file failed (one line each);
2 bad options (nothing done); 130 interrupted (Ctrl-C)."""


def configure(parser: argparse.ArgumentParser) -> None:
    import decoder

    parser.epilog = EPILOG
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.add_argument("inputs", nargs="+", metavar="IN", help="recordings or folders of them")
    parser.add_argument("-o", "--output", required=True, metavar="OUT", help="output folder")
    parser.add_argument("--method", default="", metavar="M",
                        help=f"decoding method: {', '.join(decoder.METHODS)} "
                             "(default: the recording's)")
    parser.add_argument("--attitude", default="", metavar="A",
                        help=f"attitude mode: {', '.join(decoder.ATTITUDES)} "
                             "(default: the recording's; 'integrate' with --method paper)")
    parser.add_argument("--calibration", default="", metavar="FILE",
                        help="calibration TOML applied to the recorded volts "
                             "(default: the scale and offset recorded in each block)")
    parser.add_argument("--preset", default="", metavar="NAME",
                        help="sensor model preset (sixaxis presets; default: the recording's)")
    parser.add_argument("-j", "--jobs", type=int, default=0, metavar="N",
                        help="files decoded at once (default: one per core)")
    parser.add_argument("--dask", default="", metavar="ADDR",
                        help="run the per-file tasks on a dask.distributed scheduler, e.g. "
                             "tcp://scheduler:8786, instead of -j processes here "
                             "(pip install 'sixaxis[dask]')")
    parser.add_argument("--force", action="store_true",
                        help="redo outputs that are up to date")
    parser.add_argument("-q", "--quiet", action="store_true", help="no progress")


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from lab import redecode as rd
    from lab.progress import Progress

    try:
        opts = rd.check_options(rd.Options(args.method, args.attitude, args.calibration,
                                           args.preset))
        if args.jobs < 0:
            raise rd.RedecodeError(f"-j {args.jobs}: expected a number of jobs >= 1 "
                                   "(0: one per core)")
        out = Path(args.output)
        sources = rd.plan(args.inputs, out)
        progress = Progress("redecode", unit="MB", scale=1e6, enabled=not args.quiet)
        if args.dask:
            results = rd.run_dask(sources, out, opts, args.dask, force=args.force,
                                  progress=progress)
        else:
            results = rd.run_local(sources, out, opts, jobs=args.jobs, force=args.force,
                                   progress=progress)
        progress.close()
    except rd.RedecodeError as exc:
        print(f"sixaxis redecode: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("sixaxis redecode: interrupted: finished files are complete; rerun to do the "
              "rest", file=sys.stderr)
        return 130
    failed = 0
    for res in sorted(results, key=lambda r: r["source"]):
        bad = res["status"] == "error"
        failed += bad
        print(f"sixaxis redecode: {rd.summary_line(res)}" if bad else rd.summary_line(res),
              file=sys.stderr if bad else sys.stdout)
    done = sum(r["status"] == "done" for r in results)
    skipped = sum(r["status"] == "skipped" for r in results)
    print(f"redecode: {done} re-decoded, {skipped} up to date, {failed} failed -> {out}")
    return 1 if failed else 0
