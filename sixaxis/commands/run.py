"""`sixaxis run`: the whole daemon (record, decode, acquire) under one supervisor."""

from __future__ import annotations

import argparse
import logging
import sys
import time
from pathlib import Path

from sixaxis.commands._common import add_config_argument, load_config, stop_event_on_signals

NAME = "run"
HELP = "run the whole daemon: acquire, decode and record as supervised processes"
log = logging.getLogger("sixaxis.run")

# Exit codes (README "Commands", `sixaxis run --help`).
EXIT_OK = 0
EXIT_SERVICE_FAILED = 1  # a service failed (restart limit, not ready, bad exit code)
EXIT_CONFIG = 2  # the configuration was rejected (nothing started)
EXIT_SELF_CHECK = 3  # the services ran, but the self-check found a problem in the recording
EPILOG = """exit codes:
  0  ran and stopped cleanly; the self-check of the recording found nothing wrong
  1  a service failed: restart limit reached (service.restart_burst failures within
     service.restart_interval_s), not ready in time, or an error exit code at stop
  2  the configuration was rejected (see sixaxis check-config); nothing was started
  3  the services ran, but the self-check found a problem in the recording (samples
     missing, duplicated or out of order, a truncated file, no recording); it says which
When both 1 and 3 apply, the exit code is 1."""


def configure(parser: argparse.ArgumentParser) -> None:
    parser.epilog = EPILOG
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    add_config_argument(parser)
    parser.add_argument("--duration", type=float, default=None, metavar="S",
                        help="stop after S seconds (default: run until SIGTERM / Ctrl-C)")
    parser.add_argument("--no-record", action="store_true", help="do not start the recorder")
    parser.add_argument("--quiet", action="store_true", help="no live lines on stdout")


def run(args: argparse.Namespace) -> int:
    cfg = load_config(args)
    if cfg is None:
        return EXIT_CONFIG
    from sixaxis.live import LiveView
    from sixaxis.liveline import config_vertical
    from sixaxis.selfcheck import report_recording
    from sixaxis.supervisor import Child, Supervisor

    # -P: the working folder is not put on sys.path, so a coverage.py or a config/ there
    # cannot shadow a module of the daemon or of its dependencies (numba imports coverage).
    base = [sys.executable, "-P", "-m", "sixaxis.cli"]
    cfg_args = ["--config", args.config] if args.config else []
    children = []
    record_dir = Path(cfg.recorder.directory)
    started_ns = time.time_ns()
    if cfg.recorder.enabled and not args.no_record:
        children.append(Child("record", [*base, "record", *cfg_args]))
    children.append(Child("decode", [*base, "decode", *cfg_args]))
    if cfg.foxglove.enabled:  # [foxglove] enabled = true: the live bridge (docs/foxglove.md)
        import importlib.util

        if importlib.util.find_spec("foxglove") is None:
            print("sixaxis run: foxglove.enabled = true needs the foxglove-sdk package: "
                  "pip install 'sixaxis[foxglove]' (or set enabled = false)", file=sys.stderr)
            return EXIT_CONFIG
        children.append(Child("foxglove", [*base, "foxglove", *cfg_args]))
    # acquire waits for the subscribers started here (record, decode, the live view), so
    # that nothing it publishes is lost to ZeroMQ's slow joiner; it exits 0 only when a
    # finite source (a replay) is done, which ends the run.
    waits = len(children) + (0 if args.quiet else 1)
    children.append(Child("acquire", [*base, "acquire", *cfg_args,
                                      "--wait-subscribers", str(waits)], ends_run=True))

    stop = stop_event_on_signals()
    sup = Supervisor(children, restart_burst=cfg.service.restart_burst,
                     restart_interval_s=cfg.service.restart_interval_s,
                     stop_timeout_s=cfg.service.stop_timeout_s)
    endpoints = [cfg.acquire.endpoint, cfg.decoder.endpoint]
    if cfg.recorder.status_endpoint and children[0].name == "record":
        endpoints.append(cfg.recorder.status_endpoint)
    live = None if args.quiet else LiveView(endpoints, vertical=config_vertical(cfg))
    ok = sup.start()
    if ok:
        print(f"sixaxis: running ({', '.join(c.name for c in children)}); "
              f"raw on {cfg.acquire.endpoint}, decoded on {cfg.decoder.endpoint}"
              + (f", recording to {record_dir}/" if children[0].name == "record" else "")
              + (f", Foxglove on ws://{cfg.foxglove.host}:{cfg.foxglove.port}"
                 if cfg.foxglove.enabled else ""),
              flush=True)
        ok = sup.run(stop, args.duration, tick=live.tick if live else None)
    if live is not None:
        live.poll(0.0)
        if cfg.bus.lossless:  # it stops reading now: lossless publishers must not wait for it
            live.close()
            live = None
    codes = sup.stop()
    if live is not None:
        live.close()
    if sup.failed:
        print(f"sixaxis run: {sup.failed}", file=sys.stderr)
    if sup.finished:
        print(f"sixaxis: {sup.finished}: stopping", flush=True)
    bad = {name: code for name, code in codes.items() if code not in (0, None)}
    if bad:
        print(f"sixaxis run: exit codes {bad}", file=sys.stderr)
    problems: list[str] = []
    if children[0].name == "record":
        problems = report_recording(record_dir, since_ns=started_ns, cfg=cfg)
    if not ok or bad:
        return EXIT_SERVICE_FAILED
    if problems:
        print(f"sixaxis run: exit code {EXIT_SELF_CHECK}: the self-check found "
              f"{len(problems)} problem{'s' if len(problems) != 1 else ''}: "
              + "; ".join(problems), file=sys.stderr)
        return EXIT_SELF_CHECK
    return EXIT_OK
