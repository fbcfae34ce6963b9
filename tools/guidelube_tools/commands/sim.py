"""`guidelube sim`: the simulated lathe and pump unit serving Modbus TCP (and RTU on a pty).

Registration is argparse only; the simulator (pymodbus server, model) is imported by the
handler. Run-time control is a line protocol on stdin (documented in docs/simulator.md):
`fault SPEC`, `clear SPEC|all`, `state`, `refill [ML]`, `quit`.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading
from pathlib import Path
from typing import Any

from guidelube.errors import ConfigError, GuidelubeError


def register(sub: Any) -> None:
    p = sub.add_parser(
        "sim",
        help="simulated machine serving Modbus (tools)",
        description="A simulated OKUMA-type lathe and lubrication pump unit behind the "
        "registers of real I/O modules (the [io] wiring of a controller config; by default "
        "the one of deploy/examples/sim.toml). Prints 'serving Modbus TCP on HOST:PORT' "
        "when ready; SIGTERM or SIGINT stops it. Reads commands on stdin: fault SPEC, "
        "clear SPEC|all, state, refill [ML], quit.",
    )
    p.add_argument(
        "--host", help="address to serve on (default: the wiring's TCP bus host, 127.0.0.1)"
    )
    p.add_argument(
        "--port",
        type=int,
        help="TCP port (default: the wiring's TCP bus port, 5020 in the default wiring; "
        "0: any free port)",
    )
    p.add_argument("--no-tcp", action="store_true", help="serve RTU only (needs --rtu)")
    p.add_argument(
        "--rtu",
        type=Path,
        metavar="LINK",
        help="also serve Modbus RTU on a pseudo-terminal pair; LINK becomes a symlink to the "
        "end a client opens (e.g. /tmp/guidelube-rtu)",
    )
    p.add_argument("--rtu-baudrate", type=int, default=19_200, help="RTU baud rate (19200)")
    p.add_argument(
        "--config",
        type=Path,
        metavar="FILE",
        help="serve the [io] wiring of this controller config (default: the packaged "
        "simulator wiring, identical to deploy/examples/sim.toml)",
    )
    p.add_argument("--bus", help="serve only the devices of this [io.buses] entry")
    p.add_argument(
        "--profiles",
        metavar="ID,ID,...",
        help="instead of a config's wiring, serve these device profiles (device ids 1, 2, ... "
        "in order, plus the PLC as 10) with the controller's signals on their first free "
        "channels; see --write-config",
    )
    p.add_argument(
        "--write-config",
        type=Path,
        metavar="FILE",
        help="write the [io] section being served (with the port actually served) to FILE, "
        "for the controller or `guidelube io read --config FILE`",
    )
    p.add_argument("--speed", type=float, default=1.0, help="clock speed (1: real time)")
    p.add_argument(
        "--clock-origin",
        type=float,
        metavar="EPOCH",
        help="origin of the scaled clock, shared with the controller's --clock-origin",
    )
    p.add_argument(
        "--schedule",
        type=Path,
        metavar="FILE",
        help="job schedule, TOML or CSV (default: the source's five levels)",
    )
    p.add_argument(
        "--fault",
        action="append",
        default=[],
        metavar="SPEC",
        help="inject a fault from the start (repeatable); --list-faults names them",
    )
    p.add_argument("--list-faults", action="store_true", help="print the fault names and exit")
    p.add_argument(
        "--initial-film",
        type=float,
        metavar="F",
        help="lubricant film at start, 0..1 (default: the calibrated steady state)",
    )
    p.add_argument(
        "--noise-a",
        type=float,
        default=0.0,
        metavar="A",
        help="uniform noise of +-A amperes on the served currents (default 0: none)",
    )
    p.add_argument(
        "--json", action="store_true", help="print the ready line and command replies as JSON"
    )
    p.add_argument(
        "-v",
        "--verbose",
        action="store_true",
        help="log watchdog trips and pymodbus's own messages on stderr",
    )
    p.set_defaults(func=run_sim)


def _validate_io(section: dict[str, Any], source: str, config_dir: Path | None = None) -> Any:
    """The [io] section validated as the controller does, `profile_dir` resolved against
    the config file's directory (as `run` and `config check` resolve it)."""
    from guidelube.config import format_validation_error
    from guidelube.config.io import IoConfig
    from pydantic import ValidationError

    context = {"config_dir": str(config_dir)} if config_dir is not None else None
    try:
        return IoConfig.model_validate(section, context=context)
    except ValidationError as exc:
        # reuse the config's one-line format, with the section in front
        msg = format_validation_error(source, exc)
        msg = msg.replace(f"{source} [", f"{source} [io.").replace(
            f"{source}: ", f"{source} [io]: "
        )
        raise ConfigError(msg) from None


def _load_io(path: Path | None) -> tuple[dict[str, Any], Any]:
    import tomllib

    if path is None:
        from importlib import resources

        text = (resources.files("guidelube_tools.sim") / "sim_io.toml").read_text("utf-8")
        source = "sim_io.toml"
    else:
        try:
            text = path.read_text(encoding="utf-8")
        except (OSError, UnicodeDecodeError) as exc:
            raise ConfigError(f"{path}: cannot read config: {exc}") from None
        source = path.name
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{source}: not valid TOML: {exc}") from None
    section = data.get("io")
    if not isinstance(section, dict):
        raise ConfigError(f"{source}: no [io] section: the simulator serves its wiring")
    config_dir = path.resolve().parent if path is not None else None
    return section, _validate_io(section, source, config_dir)


def _where(io: Any, args: argparse.Namespace) -> tuple[str, int]:
    """Serve where the wiring says the controller will connect, unless told otherwise: a
    config that names port 5021 gets a simulator on 5021."""
    from guidelube.config.io import TcpBus

    buses = {
        name: bus
        for name, bus in io.buses.items()
        if isinstance(bus, TcpBus)
        and (args.bus is None or name == args.bus)
        and any(d.bus == name for d in io.devices.values())
    }
    places = {(b.host, b.port) for b in buses.values()}
    host, port = args.host, args.port
    if len(places) > 1 and not args.no_tcp and (host is None or port is None):
        raise ConfigError(
            f"the wiring has several TCP buses ({', '.join(sorted(buses))}): "
            "serve one with --bus, or give --host and --port"
        )
    if places:
        cfg_host, cfg_port = next(iter(places))
        host = cfg_host if host is None else host
        port = cfg_port if port is None else port
    return (host or "127.0.0.1"), (5020 if port is None else port)


def _write_config(
    path: Path, io_dict: dict[str, Any], io: Any, args: argparse.Namespace, port: int | None
) -> None:
    """The served wiring, pointed at where it is served, as a config's [io] section."""
    import copy

    from guidelube.config.io import TcpBus

    from guidelube_tools.sim.wiring import io_to_toml

    out = copy.deepcopy(io_dict)
    if io.site_profile_dir is not None:
        # the written file lives elsewhere: its profile_dir must name the same directory
        out["profile_dir"] = str(io.site_profile_dir)
    for name, bus in io.buses.items():
        if isinstance(bus, TcpBus) and (args.bus is None or name == args.bus) and port:
            out["buses"][name]["host"] = args.host
            out["buses"][name]["port"] = port
    header = (
        "# Written by `guidelube sim --write-config`: the [io] wiring the simulator serves.\n"
        "# Add the controller's own sections ([controller.signals], [cutting] ...) to run it."
    )
    try:
        path.write_text(io_to_toml(out, header), encoding="utf-8")
    except OSError as exc:
        raise ConfigError(f"--write-config {path}: {exc.strerror}") from None


def _clock(args: argparse.Namespace) -> Any:
    import math

    from guidelube.clock import RealClock, ScaledClock
    from guidelube.errors import InputError

    if not (math.isfinite(args.speed) and 0 < args.speed <= 10_000):
        raise InputError(f"--speed {args.speed}: must be within 0..10000")
    if args.speed == 1.0 and args.clock_origin is None:
        return RealClock()
    return ScaledClock(args.speed, args.clock_origin)


def run_sim(args: argparse.Namespace) -> int:
    try:
        from guidelube_tools.sim.faults import FAULT_NAMES
        from guidelube_tools.sim.lathe import LatheParams
        from guidelube_tools.sim.schedule import load_schedule
        from guidelube_tools.sim.server import SimServer
    except ModuleNotFoundError as exc:  # pragma: no cover - only without the tools extra
        from guidelube.errors import MissingExtraError

        raise MissingExtraError("sim", exc.name or "a tools dependency") from None
    from guidelube.errors import InputError

    if args.list_faults:
        from guidelube_tools.sim import faults as faults_mod

        print(faults_mod.__doc__.split("\n\n")[1] if faults_mod.__doc__ else FAULT_NAMES)
        return 0
    if args.no_tcp and args.rtu is None:
        raise InputError("--no-tcp needs --rtu LINK")
    if args.port is not None and not 0 <= args.port <= 65_535:
        raise InputError(f"--port {args.port}: must be within 0..65535")
    if args.initial_film is not None and not 0 <= args.initial_film <= 1:
        raise InputError(f"--initial-film {args.initial_film}: must be within 0..1")
    if not 0 <= args.noise_a <= 1:
        raise InputError(f"--noise-a {args.noise_a}: must be within 0..1")
    import logging

    # pymodbus logs every refused bind and bad frame itself; the CLI reports one line instead
    logging.basicConfig(
        level=logging.INFO if args.verbose else logging.CRITICAL,
        format="%(asctime)s %(name)s %(levelname)s %(message)s",
    )
    if args.profiles is not None:
        if args.config is not None:
            raise InputError("give --config or --profiles, not both")
        from guidelube_tools.sim.wiring import wiring_for_profiles

        ids = [p.strip() for p in args.profiles.split(",") if p.strip()]
        io_dict = wiring_for_profiles(ids)
        io = _validate_io(io_dict, "--profiles")
    else:
        io_dict, io = _load_io(args.config)
    args.host, args.port = _where(io, args)
    schedule = load_schedule(args.schedule) if args.schedule else None
    sim = SimServer(
        io,
        clock=_clock(args),
        schedule=schedule,
        faults=args.fault,
        host=args.host,
        port=args.port,
        rtu=args.rtu,
        rtu_baudrate=args.rtu_baudrate,
        bus=args.bus,
        tcp=not args.no_tcp,
        initial_film=args.initial_film,
        lathe_params=LatheParams(current_noise_a=args.noise_a),
    )
    stopping = threading.Event()

    def on_signal(signum: int, _frame: Any) -> None:
        stopping.set()

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGTERM, signal.SIGINT)}
    try:
        sim.start()
        if args.write_config is not None:
            _write_config(args.write_config, io_dict, io, args, sim.port)
        device_ids = {dm.name: dm.device_id for dm in sim.maps}
        ready: dict[str, Any] = {
            "tcp": None if args.no_tcp else f"{args.host}:{sim.port}",
            "rtu": str(args.rtu) if args.rtu else None,
            "devices": device_ids,
            "faults": [f.spec for f in sim.faults.active()],
            # the clock time at which the schedule's first job begins (the simulator's own
            # start, some wall time after a shared --clock-origin)
            "schedule_start": sim.machine.start_time,
        }
        if args.json:
            print(json.dumps({"ready": ready}), flush=True)
        else:
            if not args.no_tcp:
                print(f"serving Modbus TCP on {args.host}:{sim.port}", flush=True)
            if args.rtu:
                print(f"serving Modbus RTU on {args.rtu}", flush=True)
            devices = ", ".join(f"{n}={i}" for n, i in device_ids.items())
            print(f"devices (name=id): {devices}", flush=True)
        reader = threading.Thread(
            target=_command_loop, args=(sim, stopping, args.json), name="sim-stdin", daemon=True
        )
        reader.start()
        while not stopping.wait(0.2):
            pass
    finally:
        sim.stop()
        for s, h in old.items():
            signal.signal(s, h)
    print("stopped", file=sys.stderr, flush=True)
    return 0


def _command_loop(sim: Any, stopping: threading.Event, as_json: bool) -> None:
    """One command per stdin line; replies one line each. EOF ends reading, not serving."""
    for line in sys.stdin:
        words = line.split()
        if not words:
            continue
        cmd, rest = words[0].lower(), words[1:]
        try:
            if cmd == "quit":
                stopping.set()
                return
            if cmd == "state":
                print(json.dumps(sim.state(), default=str), flush=True)
                continue
            if cmd == "fault" and len(rest) == 1:
                f = sim.inject(rest[0])
                _reply(as_json, "ok", f"fault {f.spec}")
            elif cmd == "clear" and len(rest) == 1:
                if rest[0] == "all":
                    sim.clear()
                    _reply(as_json, "ok", "cleared all faults")
                elif sim.clear(rest[0]):
                    _reply(as_json, "ok", f"cleared {rest[0]}")
                else:
                    _reply(as_json, "error", f"fault {rest[0]} is not active")
            elif cmd == "refill" and len(rest) <= 1:
                ml = float(rest[0]) if rest else None
                sim.machine.refill(ml)
                _reply(as_json, "ok", f"reservoir {sim.machine.pump.reservoir:g} ml")
            else:
                _reply(
                    as_json,
                    "error",
                    f"unknown command {line.strip()!r} (fault SPEC, clear SPEC|all, "
                    "state, refill [ML], quit)",
                )
        except (GuidelubeError, ValueError) as exc:
            _reply(as_json, "error", str(exc))


def _reply(as_json: bool, status: str, message: str) -> None:
    if as_json:
        print(json.dumps({"status": status, "message": message}), flush=True)
    else:
        print(f"{status}: {message}", flush=True)
