"""Commissioning commands: `guidelube io read|watch` and `guidelube pump test`.

They use the same adapter (guidelube.io.adapter.ModbusIO) as the controller, so what the
engineer sees at commissioning is what the controller will see.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
from pathlib import Path
from typing import Any


def register(sub: Any) -> None:
    p = sub.add_parser(
        "io",
        help="read the configured Modbus signals (commissioning)",
        description="Read the signals of a config's [io] section over Modbus.",
    )
    isub = p.add_subparsers(dest="io_command", metavar="SUBCOMMAND")
    isub.required = True

    r = isub.add_parser(
        "read",
        help="read every signal once",
        description="Read every configured signal once and print value, unit and quality.",
    )
    r.add_argument("--config", required=True, type=Path, metavar="FILE")
    r.add_argument("--json", action="store_true", help="an object keyed by signal name")
    r.add_argument(
        "--strict", action="store_true", help="exit 1 when any signal is not of good quality"
    )
    r.set_defaults(func=run_read)

    w = isub.add_parser(
        "watch",
        help="read the signals repeatedly, refreshing the table",
        description="Read every signal every --interval seconds until Ctrl-C (or --count).",
    )
    w.add_argument("--config", required=True, type=Path, metavar="FILE")
    w.add_argument("--interval", type=float, default=1.0, metavar="S")
    w.add_argument("--count", type=int, default=None, metavar="N", help="stop after N reads")
    w.add_argument("--json", action="store_true", help="one JSON object per line per read")
    w.set_defaults(func=run_watch)

    from guidelube.commands import io_verify

    io_verify.register(isub)

    pr = isub.add_parser(
        "profiles",
        help="list the device profiles a signal can name",
        description="List the packaged device profiles: id, module, channel groups, the "
        "manual each was taken from.",
    )
    pr.add_argument("--json", action="store_true")
    pr.add_argument("--config", type=Path, metavar="FILE",
                    help="also the site profiles of this config's [io] profile_dir")
    pr.set_defaults(func=run_profiles)

    pump = sub.add_parser(
        "pump",
        help="drive the pump by hand (commissioning)",
        description="Drive the lubrication pump relay by hand.",
    )
    psub = pump.add_subparsers(dest="pump_command", metavar="SUBCOMMAND")
    psub.required = True
    t = psub.add_parser(
        "test",
        help="run the pump for N seconds, then switch it off",
        description="Switch the pump relay ON for --seconds (at most [pump] max_on_s), then "
        "OFF, with read-back of both. The relay is switched OFF on every path, Ctrl-C too.",
    )
    t.add_argument("--config", required=True, type=Path, metavar="FILE")
    t.add_argument("--seconds", required=True, type=float, metavar="N")
    t.add_argument("--yes", action="store_true", help="do not ask for confirmation")
    t.add_argument("--signal", default="pump_relay", help="the relay signal (default pump_relay)")
    t.add_argument("--json", action="store_true", help="print the outcome as JSON")
    t.set_defaults(func=run_pump_test)


def _open(path: Path) -> Any:
    from guidelube.clock import RealClock
    from guidelube.config import load_config
    from guidelube.errors import ConfigError
    from guidelube.inputs import open_inputs

    cfg = load_config(path)
    if not cfg.io.signals:
        raise ConfigError(f"{path.name} [io]: no signals configured")
    return cfg, open_inputs(cfg.io, RealClock())


def _table(readings: dict[str, Any]) -> str:
    rows = [("signal", "value", "unit", "quality", "detail")]
    for name, r in readings.items():
        if r.value is None:
            shown = "-"
        elif isinstance(r.value, bool):
            shown = "ON" if r.value else "OFF"
        else:
            shown = f"{r.value:.4g}"
        rows.append((name, shown, r.unit, str(r.quality), r.detail))
    widths = [max(len(row[i]) for row in rows) for i in range(4)]
    lines = []
    for row in rows:
        cells = [row[i].ljust(widths[i]) for i in range(4)] + [row[4]]
        lines.append("  ".join(cells).rstrip())
    return "\n".join(lines)


def _as_json(readings: dict[str, Any]) -> dict[str, Any]:
    return {name: r.to_dict() for name, r in readings.items()}


def run_profiles(args: argparse.Namespace) -> int:
    from guidelube.io.profiles import available_profiles, load_profile, site_profile_ids

    site: Path | None = None
    if args.config is not None:
        from guidelube.config import load_config

        site = load_config(args.config).io.site_profile_dir
    site_ids = set(site_profile_ids(site)) if site is not None else set()
    profiles = [load_profile(p, site) for p in available_profiles(site)]
    if args.json:
        print(json.dumps(
            [{**p.model_dump(mode="json"), "site": p.id in site_ids} for p in profiles],
            indent=2))
        return 0
    for p in profiles:
        groups = ", ".join(
            f"{name} ({g.kind}, {g.count} ch"
            + (f", ranges {'/'.join(g.ranges)}" if g.ranges else "")
            + ")"
            for name, g in p.groups.items()
        )
        wd = "none" if p.watchdog is None else ("Modbus" if p.watchdog.settable else "vendor tool")
        where = f" (site profile, {site})" if p.id in site_ids else ""
        print(f"{p.id}: {p.vendor} {p.model}{where}")
        print(f"    groups: {groups}")
        print(f"    watchdog: {wd}; source: {p.source[:100]}{'...' if len(p.source) > 100 else ''}")
    return 0


def run_read(args: argparse.Namespace) -> int:
    _cfg, io = _open(args.config)
    try:
        io.open()
        readings = io.read_all(force=True)
    finally:
        io.close()
    if args.json:
        print(json.dumps(_as_json(readings), indent=2))
    else:
        print(_table(readings))
    if readings and not any(r.ok for r in readings.values()):
        # nothing read is a failed read, not a result: scripts and commissioning checks see it
        qualities = sorted({_quality_name(r) for r in readings.values()})
        print(f"guidelube: io read: no signal read good ({len(readings)} signals: "
              f"{', '.join(qualities)})", file=sys.stderr)
        return 1
    if args.strict and any(not r.ok for r in readings.values()):
        return 1
    return 0


def _quality_name(reading: Any) -> str:
    q = getattr(reading, "quality", "unknown")
    return str(getattr(q, "value", q))


def run_watch(args: argparse.Namespace) -> int:
    from guidelube.clock import RealClock
    from guidelube.errors import InputError

    if not args.interval > 0:
        raise InputError(f"--interval {args.interval}: must be > 0")
    if args.count is not None and args.count < 1:
        raise InputError(f"--count {args.count}: must be >= 1")
    _cfg, io = _open(args.config)
    clock = RealClock()
    refresh = sys.stdout.isatty() and not args.json
    n = 0
    try:
        io.open()
        while args.count is None or n < args.count:
            started = clock.monotonic()
            readings = io.read_all(force=True)
            n += 1
            if args.json:
                print(json.dumps({"read": n, "signals": _as_json(readings)}), flush=True)
            else:
                if refresh:
                    print("\x1b[H\x1b[2J", end="")  # home + clear: a table that refreshes
                print(f"read {n} (every {args.interval:g} s, Ctrl-C to stop)")
                print(_table(readings), flush=True)
            if args.count is not None and n >= args.count:
                break
            clock.sleep(args.interval - (clock.monotonic() - started))
    except KeyboardInterrupt:
        pass  # Ctrl-C is how watch is meant to end
    finally:
        io.close()
    return 0


def run_pump_test(args: argparse.Namespace) -> int:
    from guidelube.clock import RealClock
    from guidelube.errors import GuidelubeError, InputError

    cfg, io = _open(args.config)
    limit = cfg.pump.max_on_s
    if not 0 < args.seconds <= limit:
        raise InputError(
            f"--seconds {args.seconds:g}: must be > 0 and <= [pump] max_on_s = {limit:g} "
            f"of {args.config.name}"
        )
    if args.signal not in cfg.io.signals:
        raise InputError(f"no signal {args.signal!r} in [io.signals] of {args.config.name}")
    if not args.yes:
        if not sys.stdin.isatty():
            raise InputError("refusing to run the pump without confirmation: add --yes")
        answer = input(f"Switch {args.signal} ON for {args.seconds:g} s? [y/N] ")
        if answer.strip().lower() not in ("y", "yes"):
            print("not started")
            return 1
    clock = RealClock()
    pressure = "pressure_switch" if "pressure_switch" in cfg.io.signals else None
    outcome: dict[str, Any] = {"signal": args.signal, "seconds": args.seconds}

    # SIGTERM and Ctrl-C only ask the test to stop: the loop below looks between its steps
    # (every 0.2 s at most). An exception raised from the handler could land inside a Modbus
    # transaction or the bus lock and leave the bus held, so that the OFF below waited
    # forever with the relay ON (seen in CI). SIGINT is handled even when this process was
    # started with it ignored (a background job of a non-interactive shell inherits that),
    # as `guidelube run` installs its own handlers.
    stop: list[str] = []

    def _stop(signum: int, _frame: object) -> None:
        stop.append(signal.Signals(signum).name)

    previous = signal.signal(signal.SIGTERM, _stop)
    previous_int = signal.signal(signal.SIGINT, _stop)
    try:
        io.open()
        if not stop:
            on = io.write_coil(args.signal, True)
            outcome["on"] = on.to_dict()
            if not on.ok:
                raise GuidelubeError(f"{args.signal} ON not confirmed: {on.quality}: {on.detail}")
            if not args.json:
                print(f"{args.signal} ON (read back), running {args.seconds:g} s ...", flush=True)
        started = clock.monotonic()
        while not stop and (elapsed := clock.monotonic() - started) < args.seconds:
            if pressure is not None and "pressure_closed_after_s" not in outcome:
                r = io.read([pressure], force=True)[pressure]
                if r.ok and r.value:
                    outcome["pressure_closed_after_s"] = round(elapsed, 2)
                    if not args.json:
                        print(f"pressure switch closed after {elapsed:.1f} s", flush=True)
            clock.sleep(min(0.2, args.seconds - elapsed))
    finally:
        # OFF on every path: success, error, Ctrl-C, SIGTERM
        off = io.write_coil(args.signal, False)
        if not off.ok:
            # one more try: the OFF matters more than a prompt exit
            off = io.write_coil(args.signal, False)
        io.close()
        signal.signal(signal.SIGTERM, previous)
        signal.signal(signal.SIGINT, previous_int)
    interrupted = bool(stop)
    outcome["off"] = off.to_dict()
    outcome["interrupted"] = interrupted
    if args.json:
        print(json.dumps(outcome, indent=2))
    elif off.ok:
        state = "interrupted, " if interrupted else ""
        print(f"{state}{args.signal} OFF (read back)")
    if not off.ok:
        raise GuidelubeError(
            f"{args.signal} OFF NOT confirmed: {off.quality}: {off.detail}: switch the pump "
            "off at the cabinet"
        )
    return 130 if interrupted else 0
