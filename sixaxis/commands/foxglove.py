"""`sixaxis foxglove`: the live bridge to the Foxglove app (WebSocket, docs/foxglove.md)."""

from __future__ import annotations

import argparse
import logging
import os
import sys
import threading

from sixaxis.commands._common import add_config_argument, load_config, stop_event_on_signals

NAME = "foxglove"
HELP = "serve the bus live to the Foxglove app (WebSocket on 127.0.0.1:8765 by default)"
log = logging.getLogger("sixaxis.foxglove")
INSTALL_HINT = "needs the foxglove-sdk package: pip install 'sixaxis[foxglove]'"


def configure(parser: argparse.ArgumentParser) -> None:
    add_config_argument(parser)
    parser.add_argument("--host", default=None,
                        help="address to serve on, overrides foxglove.host (127.0.0.1); "
                             "another than loopback needs --allow-remote")
    parser.add_argument("--port", type=int, default=None,
                        help="port, overrides foxglove.port (8765; 0 = any free port)")
    parser.add_argument("--allow-remote", action="store_true", default=None,
                        help="serve a non-loopback address: the protocol has no "
                             "authentication, anyone who reaches the port sees the data")
    parser.add_argument("--max-rate-hz", type=float, default=None, metavar="HZ",
                        help="per-sample channels above this rate are decimated, overrides "
                             "foxglove.max_rate_hz (1000)")
    parser.add_argument("--endpoint", action="append", metavar="ENDPOINT",
                        help="subscribe here (repeatable); default: acquire.endpoint, "
                             "decoder.endpoint and recorder.status_endpoint")
    parser.add_argument("--duration", type=float, default=None, metavar="S",
                        help="stop after S seconds")


def run(args: argparse.Namespace) -> int:
    cfg = load_config(args)
    if cfg is None:
        return 2
    from config.daemon import check_foxglove

    fx = cfg.foxglove
    for key in ("host", "port", "allow_remote", "max_rate_hz"):
        if getattr(args, key) is not None:
            setattr(fx, key, getattr(args, key))
    errors: list[str] = []
    check_foxglove(fx, errors)
    if errors:
        for e in errors:
            print(f"sixaxis foxglove: {e}", file=sys.stderr)
        return 2
    try:
        from viz.bridge import LIVE_REFERENCE_SPAN_S, Bridge, BridgeError, BridgeSettings
    except ImportError as exc:
        print(f"sixaxis foxglove: {INSTALL_HINT} ({exc})", file=sys.stderr)
        return 2
    from config.presets import load_model
    from lab.inputs import sim_scenario
    from sixaxis import sdnotify
    from viz.channels import Reference

    endpoints = args.endpoint or [cfg.acquire.endpoint, cfg.decoder.endpoint]
    if not args.endpoint and cfg.recorder.enabled and cfg.recorder.status_endpoint:
        endpoints.append(cfg.recorder.status_endpoint)
    gravity = cfg.sensor.gravity or list(load_model(cfg.sensor.preset).g)
    scenario = sim_scenario(cfg)
    settings = BridgeSettings(
        endpoints=endpoints, host=fx.host, port=fx.port, max_rate_hz=fx.max_rate_hz,
        gravity=tuple(gravity), curve_dir=cfg.bus.curve_dir or None,
        reference=None if scenario is None else Reference(scenario, LIVE_REFERENCE_SPAN_S))
    stop = stop_event_on_signals()
    if args.duration is not None:
        timer = threading.Timer(args.duration, stop.set)
        timer.daemon = True
        timer.start()
    period = cfg.service.status_period_s
    watchdog = sdnotify.watchdog_period_s()
    if watchdog is not None:
        period = min(period, watchdog)
    try:
        bridge = Bridge(settings)
        print(f"sixaxis foxglove: serving {bridge.url} (open it in the Foxglove app: "
              f"Open connection > Foxglove WebSocket)", file=sys.stderr, flush=True)
        bridge.run(stop, notify=sdnotify.notify, status_period_s=period)
    except BridgeError as exc:
        print(f"sixaxis foxglove: {exc}", file=sys.stderr)
        return 1
    finally:
        stop.set()
    sdnotify.notify("STOPPING=1")
    log.info("stopped: %s", bridge.status_line())
    if not bridge.stopped_cleanly:  # the SDK's exit hook would wait for that client too
        logging.shutdown()
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(0)
    return 0
