"""`guidelube cnc`: the CNC bridge, the box's second service (deploy/guidelube-cnc.service).

Reads [cnc] of the box's config, samples the CNC (OPC UA or MTConnect) every sample_s and
writes the link file the controller reads ([cutting] source = "cnc"). `--check` connects
once, lists what it found (spindles, channels or data items, with their units), reads each
value once and exits non-zero naming what is missing."""

from __future__ import annotations

import argparse
import json
import logging
import math
import signal
import sys
import threading
from pathlib import Path
from typing import Any

from guidelube.errors import ConfigError, GuidelubeError, InputError


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("cnc", help="the CNC bridge: cutting conditions from OPC UA or MTConnect",
                       description="Read the spindle speed, the feed, the channel state and "
                       "the active program from the CNC ([cnc] of the config) for the "
                       "controller ([cutting] source = \"cnc\").")
    p.add_argument("--config", required=True, metavar="FILE", help="the box's TOML config")
    p.add_argument("--check", action="store_true",
                   help="connect, list what was found, read once, exit (commissioning)")
    p.add_argument("--json", action="store_true", help="--check: machine-readable output")
    p.add_argument("--speed", type=float, default=None, metavar="N",
                   help="a clock N times faster than the wall (tests; shared with run/sim)")
    p.add_argument("--clock-origin", type=float, default=None, metavar="T",
                   help="epoch seconds where the scaled clock starts")
    p.add_argument("--duration", type=float, default=None, metavar="S",
                   help="stop after S seconds (tests)")
    p.add_argument("--log-level", default="info", choices=("debug", "info", "warning", "error"))
    p.set_defaults(func=cnc_handler)


def make_source(cfg: Any) -> Any:
    if cfg.protocol == "opcua":
        from guidelube.cnc.opcua import OpcUaSource

        return OpcUaSource(cfg)
    from guidelube.cnc.mtconnect import MtConnectSource

    return MtConnectSource(cfg)


def link_path(cfg: Any, config_path: Path) -> Path:
    from guidelube.cnc import link

    return link.path_for(cfg, config_path.resolve().parent)


def cnc_handler(args: argparse.Namespace) -> int:
    from guidelube.clock import RealClock, ScaledClock
    from guidelube.cnc.bridge import Bridge, SourceError
    from guidelube.config import load_config
    from guidelube.logsetup import configure_logging

    configure_logging(getattr(logging, args.log_level.upper()), stream=sys.stderr)
    # asyncua logs every request at info: the bridge says what matters itself
    logging.getLogger("asyncua").setLevel(logging.ERROR)
    config_path = Path(args.config)
    cfg = load_config(config_path)
    if cfg.cnc is None:
        raise ConfigError(f"{config_path.name}: no [cnc] section: nothing to bridge")
    if args.speed is not None:
        if not (args.speed > 0 and math.isfinite(args.speed)):
            raise InputError(f"--speed = {args.speed}: must be a number > 0")
        clock: Any = ScaledClock(args.speed, args.clock_origin)
    else:
        clock = RealClock()
    try:
        source = make_source(cfg.cnc)
    except SourceError as exc:
        raise GuidelubeError(str(exc)) from None
    if args.check:
        return _check(source, cfg, clock, args.json)
    out = link_path(cfg, config_path)
    stop = threading.Event()
    factor = args.speed or 1.0

    def sleep(seconds: float) -> bool:
        return stop.wait(seconds / factor)

    def on_signal(signum: int, frame: Any) -> None:
        stop.set()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    bridge = Bridge(cfg.cnc, source, out, clock.time, sleep)
    bridge.stop = stop
    log = logging.getLogger("guidelube.cnc")
    log.info("CNC bridge: %s %s -> %s every %g s", cfg.cnc.protocol,
             cfg.cnc.endpoint or cfg.cnc.url, out, cfg.cnc.sample_s)
    bridge.run(for_s=args.duration)
    # what the controller sees once the bridge stops: unknown at once, not stale later
    try:
        from guidelube.cnc import link

        link.write(out, {"time": clock.time(), "ok": False, "problem": "CNC bridge stopped"})
    except OSError:
        pass
    log.info("CNC bridge stopped after %d samples", bridge.samples)
    return 0


def _check(source: Any, cfg: Any, clock: Any, as_json: bool) -> int:
    from guidelube.cnc.bridge import SourceError, document

    try:
        inventory = source.connect()
        sample = source.read()
    except SourceError as exc:
        if as_json:
            print(json.dumps({"ok": False, "problem": str(exc)}))
        raise GuidelubeError(f"cnc --check: {exc}") from None
    finally:
        source.close()
    doc = document(sample, dict(cfg.cnc.programs), clock.time())
    if as_json:
        print(json.dumps({"ok": doc["ok"] and not doc["problem"], "found": inventory.found,
                          "values": doc}, indent=2))
    else:
        for line in inventory.found:
            print(line)
        for key in ("speed_rpm", "feed_mm_min", "feed_mm_rev", "feed_from", "override_pct",
                    "cutting", "program", "doc_mm"):
            print(f"{key}: {doc[key]}")
    if doc["problem"]:
        raise GuidelubeError(f"cnc --check: {doc['problem']}")
    return 0
