"""`guidelube run` (the controller, the box's systemd service), `guidelube status` and
`guidelube export cuts`.

Registration imports argparse only; the controller's modules are imported in the handlers,
so `guidelube --help` stays fast.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import sys
import time
from datetime import datetime
from pathlib import Path
from typing import Any

from guidelube.errors import ConfigError, GuidelubeError, InputError
from guidelube.limits import printable_line


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("run", help="run the controller (the box's service)",
                       description="Run the lubrication controller until SIGTERM/SIGINT.")
    p.add_argument("--config", required=True, metavar="FILE", help="the TOML config")
    p.add_argument("--mode", choices=("smart", "ordinary", "shadow"),
                   help="override the configured (and last commanded) mode")
    p.add_argument("--speed", type=float, default=None, metavar="N",
                   help="run on a clock N times faster than the wall (simulator, demo)")
    p.add_argument("--clock-origin", type=float, default=None, metavar="T",
                   help="epoch seconds where the scaled clock starts (shared with `sim`)")
    p.add_argument("--duration", type=float, default=None, metavar="S",
                   help="stop after S seconds of the controller's monotonic clock (tests, "
                   "demo)")
    p.add_argument("--until", type=float, default=None, metavar="T",
                   help="stop when the controller clock reaches epoch seconds T (demo)")
    p.add_argument("--clock-step", action="append", default=[], metavar="AFTER:DELTA",
                   help="step the scaled wall clock by DELTA seconds AFTER seconds after "
                   "start-up (controller time), as NTP does to a box that booted with a stale "
                   "clock (tests; needs --speed; repeatable)")
    p.add_argument("--log-level", default="info",
                   choices=("debug", "info", "warning", "error"))
    p.set_defaults(func=run_handler)

    s = sub.add_parser("status", help="counters, last cycles, alarms, mode and models",
                       description="Read the state database and print the controller status.")
    _db_args(s)
    s.add_argument("--cycles", type=int, default=5, metavar="N", help="last N cycles")
    s.add_argument("--json", action="store_true", help="machine-readable output")
    s.add_argument("--shadow-report", metavar="FILE.md", default=None,
                   help="write the shadow-mode switch-over report (days, cycles, oil pumped "
                   "against what smart would have pumped, level mix by job, undecided "
                   "cycles, alarms) to FILE.md, with its cumulative-oil chart as FILE.svg")
    s.set_defaults(func=status_handler)

    e = sub.add_parser("export", help="export recorded data")
    esub = e.add_subparsers(dest="what", metavar="WHAT")
    esub.required = True
    c = esub.add_parser(
        "cuts", help="one CSV row per detected cutting window (the trainer's input form)",
        description="Write the cutting windows the controller recorded as CSV: time, "
        "conditions, IM (IZ_lubricated_A: measured with lubrication, not the dry current), "
        "X (IX_lubricated_A) and spindle current, temperatures, mode, time since the last "
        "lubrication, and model_drift (1 for a window inside a model_drift warning's run: "
        "conditions the models do not cover, to retrain on). Windows without cutting "
        "conditions are skipped and counted.")
    _db_args(c)
    c.add_argument("--since", default=None, metavar="WHEN",
                   help="ISO date/time (local) or epoch seconds; default: everything")
    c.add_argument("--dry", action="store_true",
                   help="the windows were cut on dry guideways (a dry-running campaign, "
                   "docs/trainer.md): label the currents IZ_A / IX_A, the dry current the "
                   "trainer's current model takes")
    c.add_argument("file", metavar="FILE.csv", help="output file ('-' for stdout)")
    c.set_defaults(func=export_cuts_handler)


def _db_args(p: argparse.ArgumentParser) -> None:
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument("--config", metavar="FILE", help="the controller's config (its db_path)")
    g.add_argument("--db", metavar="PATH", help="the state database itself")


def _db_path(args: argparse.Namespace) -> Path:
    if args.db:
        return Path(args.db)
    from guidelube.config import load_config

    cfg = load_config(args.config)
    p = Path(cfg.state.db_path)
    return p if p.is_absolute() else Path(args.config).resolve().parent / p


# -- run ----------------------------------------------------------------------------------
def run_handler(args: argparse.Namespace) -> int:
    from guidelube.logsetup import configure_logging

    # journald priorities when stderr is the journal; a repeated line once, then summarised
    configure_logging(getattr(logging, args.log_level.upper()), stream=sys.stderr).start_flusher()
    from guidelube.clock import Clock, RealClock, ScaledClock
    from guidelube.config import load_config
    from guidelube.config.roles import check_controller
    from guidelube.controller.api import CommandQueue
    from guidelube.controller.loop import Controller
    from guidelube.controller.models import ModelSet
    from guidelube.controller.sdnotify import SdNotifier
    from guidelube.inputs import open_inputs
    from guidelube.state import StateStore, open_for_controller

    config_path = Path(args.config)
    cfg = load_config(config_path)
    check_controller(cfg, config_path.name)  # the same refusals as `config check`
    config_dir = config_path.resolve().parent
    clock: Clock
    steps = [_clock_step(text) for text in args.clock_step]
    if args.speed is not None:
        if not (args.speed > 0 and math.isfinite(args.speed)):
            raise InputError(f"--speed = {args.speed}: must be a number > 0")
        clock = ScaledClock(args.speed, args.clock_origin)
    elif args.clock_origin is not None:
        raise InputError("--clock-origin needs --speed")
    elif steps:
        raise InputError("--clock-step needs --speed")
    else:
        clock = RealClock()
    db = Path(cfg.state.db_path)
    if not db.is_absolute():
        db = config_dir / db
    log = logging.getLogger("guidelube.run")
    from guidelube import instance

    # one controller per state directory, checked before any module is touched (the kernel
    # frees the lock when this process ends, however it ends)
    lock = instance.acquire(db)
    io = open_inputs(cfg.io, clock)
    io.open()
    # the relay goes OFF before anything that could fail (an unreadable state file, a bad
    # model): a controller that cannot start must not leave the pump running
    first = io.write_coil(cfg.controller.signals.pump_relay, False)
    if not first.ok:
        log.error("pump relay OFF at start not confirmed: %s %s", first.quality, first.detail)
    commands = CommandQueue()
    ctl: Controller | None = None
    store: StateStore | None = None
    try:
        # never fatal: a state file that cannot be used gives an in-memory store, the
        # maker's timer and storage_error (a damaged file is moved aside, kept)
        # its quick check of every page comes after the first poll (seconds on a year's
        # file: READY and the first poll do not wait for it)
        store = open_for_controller(db, reservoir_ml=cfg.pump.reservoir_ml,
                                    machine=cfg.machine.machine_id, at=clock.time(),
                                    defer_check=True)
        if store.start_problem is not None:
            store.raise_alarm(STORAGE_ALARM, printable_line(
                f"{store.start_problem}; lubricating on the maker's timer"), clock.time())
        else:  # judged again at start: one from before a restart ends with its cause
            store.clear_alarm(STORAGE_ALARM, clock.time())
        arm_watchdogs(io, store, clock.time())
        check_module_ranges(io)
        rollout = start_rollout(cfg, clock, config_dir, store)
        overrides = {}
        if rollout is not None:
            for slot in ("friction_z", "current_z", "friction_x", "current_x"):
                f = rollout.active_file(slot)
                if f is not None:
                    overrides[slot] = f
        models = ModelSet.load(cfg.models, config_dir, overrides,
                               friction_levels_n=cfg.control.friction_levels_n)
        ctl = Controller(cfg, io, clock, store, models, mode=args.mode, commands=commands,
                         notifier=SdNotifier(), config_dir=config_dir, rollout=rollout)
        link = _make_link(cfg, store.shared_path, commands, ctl, clock, config_dir)
        ctl.link = link
        ctl.shutdown.install_signal_handlers()
        hmi = None
        if cfg.hmi is not None:  # serving before READY; the page says "starting" until a poll
            hmi = _start_hmi(cfg, ctl, commands, db, config_dir, clock)
        if cfg.scada is not None and cfg.scada.modbus_listen:
            _start_scada(cfg, ctl, db, clock, hmi)
        if cfg.mqtt is not None and cfg.mqtt.sparkplug:
            _start_sparkplug(cfg, ctl, commands, db, clock, hmi, config_dir)
        ctl.start()
        if link is not None:
            link.start()
        if steps and isinstance(clock, ScaledClock):  # counted from the end of start-up
            start = clock.time()
            clock.wall_steps = sorted((start + after, delta) for after, delta in steps)
        # --duration runs on the monotonic clock (a step of the wall clock does not change
        # it); --until is a wall time (the demo's shared timeline)
        ctl.run(until=args.until, for_s=args.duration)
    finally:
        if ctl is not None:
            ctl.close()  # idempotent: relay OFF first, then everything else
        else:
            io.close()
            if store is not None:
                store.close()
        lock.release()
    return _stop_exit_code(ctl, store, log)


def _stop_exit_code(ctl: Any, store: Any, log: logging.Logger) -> int:
    """1 with one err line per reason when the stop was not clean, else 0: under Restart=
    the next start tries again at once, and a supervisor sees the service failed."""
    unclean = []
    if ctl is not None and ctl.relay.is_on:
        # the stop could not confirm the relay OFF (welded, or the module gone); the next
        # start tries the OFF again at once
        unclean.append("stopped with the pump relay's OFF not read back: exit 1")
    elif ctl is not None:
        from guidelube.controller.supervisors import StuckRelaySupervisor

        # the relay reads back OFF but the pump runs on (a welded contact, a pump wired
        # past it): nothing the box switches stops it
        why = ctl.supervisors.get(StuckRelaySupervisor).pump_may_run()
        if why is not None:
            unclean.append(f"stopped while the pump may still be running ({why}; its relay "
                           "reads back OFF): exit 1")
    if store is not None and store.lost:
        # the state disk still failing at the stop: what it kept in memory is in the journal
        # only (state/unwritten.py); the next start says so
        unclean.append(f"stopped with {store.lost} state changes not written: exit 1")
    for line in unclean:
        log.error("%s", line)
    return 1 if unclean else 0


def _clock_step(text: str) -> tuple[float, float]:
    after, sep, delta = text.partition(":")
    try:
        if not sep:
            raise ValueError
        a, d = float(after), float(delta)
        if not (math.isfinite(a) and math.isfinite(d) and a >= 0):
            raise ValueError
    except ValueError:
        raise InputError(f"--clock-step {text!r}: must be AFTER:DELTA in seconds "
                         "(AFTER >= 0), e.g. 600:-3600") from None
    return a, d


WATCHDOG_ALARM = "io_watchdog_not_armed"
STORAGE_ALARM = "storage_error"


def check_module_ranges(io: Any) -> list[Any]:
    """Each channel's range as its module reports it (ADAM type code, E1240 AI mode) against
    the config: a channel set to another range reads out_of_range, not a value."""
    log = logging.getLogger("guidelube.run")
    reports = io.check_ranges()
    for r in reports:
        if r.status == "wrong":
            log.error("I/O range of %s (device %s): %s", r.signal, r.device, r.detail)
        elif r.status == "unreadable":
            log.info("I/O range of %s (device %s) not confirmed: %s", r.signal, r.device,
                     r.detail)
    return list(reports)


def arm_watchdogs(io: Any, store: Any, now: float) -> list[Any]:
    """Arm the I/O modules' communication watchdogs (the last line when the box dies with
    the pump ON). A module whose arming failed is an alarm, not an info line: it drives the
    alarm output like every alarm, and clears at a start that arms every module."""
    log = logging.getLogger("guidelube.run")
    reports = io.arm_watchdog()
    failed = [r for r in reports if r.status == "failed"]
    for r in reports:
        # one readable line: the manual's note (r.detail after "; ") is for `io verify`
        what = r.detail if r.status == "failed" else r.detail.split("; ", 1)[0]
        (log.error if r.status == "failed" else log.info)(
            "I/O watchdog %s (%s): %s, %s", r.device, r.profile, r.status, what)
    if failed:
        store.raise_alarm(WATCHDOG_ALARM, "; ".join(f"{r.device}: {r.detail}" for r in failed),
                          now, {"devices": [r.device for r in failed]})
    else:
        store.clear_alarm(WATCHDOG_ALARM, now)
    return list(reports)


ROLLOUT_ALARM = "rollout_unavailable"


def start_rollout(cfg: Any, clock: Any, config_dir: Path, store: Any) -> Any | None:
    """The roll-out, or None with an alarm when its state or trust store cannot be used (a
    damaged rollout.json, a missing key): the box then runs on the config's models and
    refuses fis-update, rather than exit and restart without ever lubricating."""
    try:
        rollout = _make_rollout(cfg, clock, config_dir)
    except GuidelubeError as exc:
        logging.getLogger("guidelube.run").error("model roll-out unavailable: %s", exc)
        store.raise_alarm(ROLLOUT_ALARM, printable_line(
            f"model roll-out unavailable ({exc}); running on the config's models, "
            "fis-update refused"), clock.time())
        return None
    store.clear_alarm(ROLLOUT_ALARM, clock.time())
    return rollout


def _make_rollout(cfg: Any, clock: Any, config_dir: Path) -> Any | None:
    """Signed model roll-out (fis-update/fis-rollback) when a trust store is configured."""
    if cfg.mqtt is None or not cfg.mqtt.trust_store_dir:
        return None
    from guidelube.rollout import Rollout
    from guidelube.signing import TrustStore

    def _path(p: str) -> Path:
        q = Path(p)
        return q if q.is_absolute() else config_dir / q

    trust = TrustStore.from_dir(_path(cfg.mqtt.trust_store_dir))
    from functools import partial

    from guidelube.rollout import check_fis_model

    # a rolled-out friction model must span this box's configured levels
    check = partial(check_fis_model, friction_levels_n=cfg.control.friction_levels_n)
    return Rollout(_path(cfg.mqtt.rollout_dir), trust, machine_type=cfg.machine.machine_type,
                   model_check=check,
                   trial_cycles=cfg.mqtt.trial_cycles, time=clock.time)


def _start_hmi(cfg: Any, ctl: Any, commands: Any, db: Path, config_dir: Path,
               clock: Any) -> Any | None:
    """The local web page ([hmi]) on its own threads. Whatever goes wrong with it (the port
    taken, a certificate that does not load, no password) is logged and raised as the
    hmi_unavailable alarm; the controller runs on without it."""
    from guidelube.hmi.server import make_hmi

    log = logging.getLogger("guidelube.hmi")
    problems: list[str] = []
    served = None
    hmi = make_hmi(cfg, commands, db_path=db, config_dir=config_dir,
                   on_problem=problems.append)
    try:
        hmi.start()
    except (OSError, ValueError) as exc:  # ssl.SSLError is an OSError
        problems.append(f"web page not served on {cfg.hmi.listen}: {exc}")
    else:
        served = hmi
        ctl.tick_observers.append(hmi.ctx.box.publish)
        ctl.shutdown.add("hmi", hmi.close)
        from guidelube.config.hmi import is_loopback

        if cfg.hmi.tls is None and not is_loopback(cfg.hmi.host):
            log.warning("web page on %s without [hmi.tls]: the operator password and the "
                        "session cookie cross the network in clear text (docs/hmi.md)",
                        cfg.hmi.listen)
        addr = hmi.address
        scheme = "https" if cfg.hmi.tls is not None else "http"
        log.info("web page on %s://%s:%s/%s", scheme, *(addr or ("?", "?")),
                 "" if hmi.ctx.auth.enabled else " (read-only: no operator password)")
    now = clock.time()
    if problems:
        for p in problems:
            log.error("%s", p)
        ctl.store.raise_alarm("hmi_unavailable", "; ".join(problems), now)
    else:
        ctl.store.clear_alarm("hmi_unavailable", now)
    return served


def _start_scada(cfg: Any, ctl: Any, db: str | Path, clock: Any, hmi: Any | None) -> Any | None:
    """The read-only Modbus face ([scada]) on its own threads, from the web page's snapshot
    (its own when there is no web page). A port it cannot bind is logged and alarmed as
    scada_unavailable; the controller runs on without it."""
    from guidelube.scada.server import ScadaServer

    log = logging.getLogger("guidelube.scada")
    box = _snapshots(ctl, hmi)
    server = ScadaServer(cfg.scada, box.latest, Path(db), low_ml=cfg.pump.reservoir_low_ml,
                         wall=clock.time)
    now = clock.time()
    try:
        host, port = server.start()
    except OSError as exc:
        log.error("Modbus face not served on %s: %s", cfg.scada.modbus_listen, exc)
        ctl.store.raise_alarm("scada_unavailable",
                              f"Modbus face not served on {cfg.scada.modbus_listen}: {exc}", now)
        return None
    ctl.shutdown.add("scada", server.close)
    ctl.store.clear_alarm("scada_unavailable", now)
    log.info("Modbus face (read-only) on %s:%s, unit %d", host, port, cfg.scada.unit_id)
    return server


def _snapshots(ctl: Any, hmi: Any | None) -> Any:
    """The web page's snapshot box, or one of the controller's own for the Modbus face and
    the Sparkplug node when there is no web page (one per controller)."""
    if hmi is not None:
        return hmi.ctx.box
    box = getattr(ctl, "_shared_snapshots", None)
    if box is None:
        from guidelube.hmi.snapshot import SnapshotBox

        box = SnapshotBox()
        ctl.tick_observers.append(box.publish)
        ctl._shared_snapshots = box
    return box


def _start_sparkplug(cfg: Any, ctl: Any, commands: Any, db: str | Path, clock: Any,
                     hmi: Any | None, config_dir: Path) -> Any | None:
    """The Sparkplug B edge node on its own connection and thread. Without the
    `sparkplug` extra (protobuf) it is an alarm, not a stop: the JSON topics go on."""
    log = logging.getLogger("guidelube.sparkplug")
    try:
        from guidelube.sparkplug.node import SparkplugNode
    except ImportError as exc:
        log.error("Sparkplug B not started: %s (install the extra: pip install "
                  "'guidelube[sparkplug]')", exc)
        ctl.store.raise_alarm("sparkplug_unavailable",
                              f"Sparkplug B needs protobuf: {exc}", clock.time())
        return None
    ctl.store.clear_alarm("sparkplug_unavailable", clock.time())
    node = SparkplugNode(cfg.mqtt, site=cfg.machine.site, machine=cfg.machine.machine_id,
                         signals=cfg.controller.signals, snapshot=_snapshots(ctl, hmi).latest,
                         db=Path(db), commands=commands,
                         period_s=cfg.controller.telemetry_period_s,
                         low_ml=cfg.pump.reservoir_low_ml, config_dir=config_dir,
                         wall=clock.time)
    node.start()
    ctl.shutdown.add("sparkplug", node.close)
    log.info("Sparkplug B edge node %s/%s", node.group, node.node)
    return node


def _make_link(cfg: Any, db: str | Path, commands: Any, handler: Any, clock: Any,
               config_dir: Path) -> Any | None:
    if cfg.mqtt is None or not getattr(cfg.mqtt, "host", None):
        return None
    from guidelube.mqtt.discovery import announcements_for
    from guidelube.mqtt.link import MqttLink

    announcements = announcements_for(cfg)  # Home Assistant discovery, when enabled
    return MqttLink(cfg.mqtt, site=cfg.machine.site, machine=cfg.machine.machine_id,
                    outbox_path=db, commands=commands, handler=handler, clock=clock,
                    config_dir=config_dir, announcements=announcements)


# -- status -------------------------------------------------------------------------------
def status_handler(args: argparse.Namespace) -> int:
    import time

    from guidelube.state import open_readonly, reservoir_forecast
    from guidelube.state.store import reading

    low_ml = None
    path = _db_path(args)
    machine = str(path)
    if args.config:
        from guidelube.config import load_config

        cfg = load_config(args.config)
        low_ml, machine = cfg.pump.reservoir_low_ml, cfg.machine.machine_id
    store = open_readonly(path)
    now = time.time()
    try:
        with reading(path):  # a corrupt page found by a query: one line naming the file
            state = store.load_cycle_state() or {}
            stored_mode = store.meta("mode")
            stored_cycle = state.get("cycle")
            cycle: dict[str, Any] = stored_cycle if isinstance(stored_cycle, dict) else {}
            doc: dict[str, Any] = {
                "mode": state.get("mode") or stored_mode,
                "phase": cycle.get("phase"),
                # as of the last save: durations are stored as time left, not deadlines
                "remaining_s": cycle.get("remaining_s"),
                "counters": store.counters(),
                "reservoir": store.reservoir(),
                "refill": reservoir_forecast(store, now, low_ml),
                "active_alarms": store.active_alarms(),
                "models": store.models(),
                "last_cycles": store.cycles(limit=max(0, args.cycles)),
                "shadow": store.shadow(now, recent=max(0, args.cycles)),
            }
            if args.shadow_report:
                from guidelube.commands.shadow_report import write_report

                written = write_report(store, Path(args.shadow_report), now, machine)
    finally:
        store.close()
    doc = _finite(doc)  # JSON has no inf/NaN (a reservoir of capacity inf is storable)
    if args.shadow_report:
        print(f"shadow report written to {', '.join(str(p) for p in written)}",
              file=sys.stderr)
    if args.json:
        print(json.dumps(doc, indent=2, default=str, allow_nan=False))
        return 0
    for line in status_lines(doc):
        print(line)
    return 0


def _finite(value: Any) -> Any:
    """`value` with every non-finite float replaced by None (shown as unknown)."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: _finite(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_finite(v) for v in value]
    return value


def _ml(v: Any, digits: int = 1) -> str:
    return f"{v:.{digits}f} ml" if isinstance(v, int | float) else "unknown"


def shadow_line(sh: dict[str, Any]) -> str:
    """`shadow: N cycles, pumped X ml, smart would have pumped Y ml (Z % less)`."""
    pct = sh.get("saving_pct")
    less = ("" if pct is None else
            f" ({pct:.1f} % less)" if pct >= 0 else f" ({-pct:.1f} % more)")
    return (f"shadow: {sh.get('cycles', 0)} cycles, pumped {_ml(sh.get('pumped_ml'))}, "
            f"smart would have pumped {_ml(sh.get('smart_ml'))}{less}")


def status_lines(doc: dict[str, Any]) -> list[str]:
    """The text status, from the same document `--json` prints (so the two agree)."""
    out = []
    total = doc["counters"].get("total", {}).get("all", {"oil_ml": 0, "cycles": 0})
    res = doc["reservoir"]
    out.append(f"mode: {doc['mode'] or 'unknown'}   phase: {doc['phase'] or 'unknown'}")
    remaining = (f"{res['remaining_ml']:.0f}" if res.get("remaining_ml") is not None
                 else "unknown")
    capacity = (f"{res['capacity_ml']:.0f}" if res.get("capacity_ml") is not None
                else "unknown")
    out.append(f"oil: {_ml(total.get('oil_ml'))} in {total.get('cycles', 0)} cycles   "
               f"reservoir: {remaining} of {capacity} ml")
    out.append(refill_line(doc["refill"]))
    for scope in ("mode", "level", "day"):
        for key, v in sorted(doc["counters"].get(scope, {}).items()):
            out.append(f"  {scope} {key}: {_ml(v.get('oil_ml'))}, {v.get('cycles')} cycles")
    sh = doc.get("shadow") or {}
    if sh.get("cycles") or sh.get("undecided") or doc["mode"] == "shadow":
        out.append(shadow_line(sh))
        per = sh.get("periods") or {}
        out.append("  " + "; ".join(
            f"{label}: {p['cycles']} cycles, {_ml(p['pumped_ml'])} / {_ml(p['smart_ml'])}"
            for key, label in (("today", "today"), ("this_week", "this week"),
                               ("last_7_days", "last 7 days"))
            if (p := per.get(key)) is not None))
        if sh.get("levels"):
            out.append("  would-be levels: " + ", ".join(
                f"{lvl}: {v['cycles']}" for lvl, v in sh["levels"].items()))
        if sh.get("undecided"):
            why = ", ".join(f"{k.replace('_', ' ')} {n}"
                            for k, n in sh.get("undecided_reasons", {}).items() if n)
            out.append(f"  undecided (smart would have used the timer): {sh['undecided']} "
                       f"cycles ({why})")
    if doc["active_alarms"]:
        out.append("active alarms:")
        for a in doc["active_alarms"]:
            out.append(f"  {a['code']}: {a['message']} (since {_when(a['raised_at'])})")
    else:
        out.append("active alarms: none")
    for role, m in sorted(doc["models"].items()):
        out.append(f"model {role}: {m['version'] or ''} {m['identity'][:16]} ({m['source']})")
    would = {c["cycle_no"]: c for c in sh.get("last_cycles") or []}
    if doc["last_cycles"]:
        out.append("last cycles:")
        for c in doc["last_cycles"]:
            lvl = c["level"] if c["level"] is not None else "-"
            oil = _ml(c["oil_ml"]) if c["oil_ml"] is not None else "running"
            pri = f"{c['pri_s']:g}" if c.get("pri_s") is not None else "-"
            line = (f"  #{c['cycle_no']} {_when(c['started_at'])} {c['mode']} level {lvl} "
                    f"PRI {pri} s {oil} {c['status']}")
            w = would.get(c["cycle_no"])
            if w is not None and w["smart_level"] is not None:
                line += (f"; smart would have: level {w['smart_level']} PRI "
                         f"{w['smart_pri_s']:g} s {_ml(w['smart_oil_ml'])}")
            elif w is not None:
                line += f"; smart undecided ({w['undecided'].replace('_', ' ')})"
            out.append(line)
    return out


def refill_line(refill: dict[str, Any]) -> str:
    """The refill forecast in words: every combination the forecast can hold (at or below
    the low level before a day of use is recorded included)."""
    days, daily, low = (refill.get("refill_days"), refill.get("daily_use_ml"),
                        refill.get("reservoir_low_ml"))
    use = f" at {daily:.1f} ml/day" if daily is not None else ""
    low_text = f" ({low:.0f} ml)" if low is not None else ""
    if days is None:
        return ("refill: no daily use recorded yet" if daily is None else
                f"refill: unknown{use}")
    if days <= 0:
        return f"refill: now: the estimate is at or below the low level{low_text}{use}"
    return f"refill: {days:.1f} days to the low level{low_text}{use}"


def _when(epoch: float | None) -> str:
    if epoch is None:
        return "-"
    return time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(epoch))


# -- export cuts --------------------------------------------------------------------------
def _parse_since(text: str | None) -> float:
    if text is None:
        return 0.0
    try:
        return float(text)
    except ValueError:
        pass
    try:
        return datetime.fromisoformat(text).timestamp()
    except ValueError:
        raise InputError(
            f"--since {text!r}: must be an ISO date/time (2027-01-15 or 2027-01-15T08:00) "
            "or epoch seconds") from None


# The feed currents are measured on lubricated guideways: labelled so, because the current
# model predicts the dry current and `guidelube train` must not mistake one for the other.
CUT_COLUMNS = ["time", "started_at", "ended_at", "duration_s", "speed_rpm", "doc_mm",
               "feed_mm_rev", "IZ_lubricated_A", "IX_lubricated_A", "spindle_A", "mode",
               "since_lube_s", "model_drift"]
CONDITION_KEYS = ("speed_rpm", "doc_mm", "feed_mm_rev")
# `export cuts --dry`: the engineer states the windows were cut dry (the box cannot know)
DRY_LABELS = {"IZ_lubricated_A": "IZ_A", "IX_lubricated_A": "IX_A"}


def export_cuts_handler(args: argparse.Namespace) -> int:
    import csv  # here, not at the top: the controller (`run`) never writes CSV

    from guidelube.state import open_readonly
    from guidelube.state.store import reading

    since = _parse_since(args.since)
    path = _db_path(args)
    store = open_readonly(path)
    try:
        with reading(path):
            cuts = store.cuts(since)
            drift = drift_periods(store.conn)
    finally:
        store.close()
    temp_names = sorted({k for c in cuts for k in c["temperatures"]})
    columns = [DRY_LABELS.get(c, c) for c in CUT_COLUMNS] if args.dry else CUT_COLUMNS
    header = columns + [f"T_{n}_C" for n in temp_names]
    rows = []
    skipped = 0
    for c in cuts:
        if any(c[k] is None for k in CONDITION_KEYS):
            skipped += 1  # a window nobody said the conditions of cannot train a model
            continue
        rows.append([
            # ISO 8601 with the zone's offset: a reader elsewhere (or after a DST change)
            # gets the same instant
            datetime.fromtimestamp(c["started_at"]).astimezone().isoformat(timespec="seconds"),
            c["started_at"], c["ended_at"], round(c["ended_at"] - c["started_at"], 3),
            _num(c["speed_rpm"]), _num(c["doc_mm"]), _num(c["feed_mm_rev"]), _num(c["im_a"]),
            _num(c["x_current_a"]), _num(c["spindle_current_a"]), c["mode"],
            _num(c["since_lube_s"]),
            int(any(lo <= c["started_at"] <= hi for lo, hi in drift)),
        ] + [_num(c["temperatures"].get(n)) for n in temp_names])
    note = f"; {skipped} skipped (no cutting conditions)" if skipped else ""
    if args.file == "-":
        w = csv.writer(sys.stdout)
        w.writerow(header)
        w.writerows(rows)
        if skipped:
            print(f"{len(rows)} cutting windows written{note}", file=sys.stderr)
        return 0
    out = Path(args.file)
    try:
        tmp = out.with_name(f".{out.name}.tmp")
        with tmp.open("w", newline="") as f:
            w = csv.writer(f)
            w.writerow(header)
            w.writerows(rows)
        tmp.replace(out)
    except OSError as exc:
        raise ConfigError(f"{out}: cannot write: {exc.strerror}") from None
    print(f"{len(rows)} cutting windows written to {out}{note}", file=sys.stderr)
    return 0


def drift_periods(conn: Any) -> list[tuple[float, float]]:
    """The model_drift warnings' runs, [first drifting cut, cleared] (still active: open
    ended), from the alarm history; a run's start is in its details (`run_started_at`),
    else the alarm's raising."""
    import json
    import math

    out = []
    for raised, cleared, details in conn.execute(
        "SELECT raised_at, cleared_at, details FROM alarms WHERE code = 'model_drift'"
    ):
        try:
            start = json.loads(details).get("run_started_at")
        except (ValueError, AttributeError):
            start = None
        lo = float(start) if isinstance(start, int | float) else float(raised)
        out.append((min(lo, float(raised)), float(cleared) if cleared is not None else math.inf))
    return out


def _num(v: Any) -> str:
    return "" if v is None else f"{v:g}" if isinstance(v, float) else str(v)
