"""What `guidelube run` needs of a config beyond its syntax: the `[controller.signals]` roles
against `[io]`. `guidelube config check` and `guidelube run` both call `check_controller`, so
the check refuses exactly what the controller would refuse, with the key named (a file
without `[io.signals]` is not a controller's wiring: `config check` leaves its roles
unchecked, `run` refuses it).

- every role names a signal of `[io.signals]`;
- of the right kind: outputs (`pump_relay`, `alarm_output`) are coils the box can switch,
  switches (`pressure_switch`, `low_level`, `plc_cutting`) are bits, the others numbers;
- one coil, one role: the outputs are compared by where they land on the wire (the bus
  endpoint: TCP host and port or serial device; the unit id; the function; the address),
  not by name, so an alarm output that is the pump's relay coil reached another way (a
  second signal on its channel, a raw `function = "coil"` signal on its address, a second
  bus to the same host and port) is refused like the pump relay named twice; no other role
  reads an output's coil either (`alarm_output` on the pump relay would switch the pump
  outside the relay guard);
- a temperature is named once;
- a module holding an output whose communication watchdog the box arms has a
  `watchdog_timeout_s` of at least three poll periods (the loop's or the device's signals',
  the slower), or the watchdog would drop the pump in normal running.
"""

from __future__ import annotations

import os
from typing import Literal

from guidelube.config import Config
from guidelube.config.io import TcpBus
from guidelube.errors import ConfigError

Kind = Literal["output", "bit", "number"]
OUTPUT_ROLES = ("pump_relay", "alarm_output")
BIT_ROLES = ("pressure_switch", "low_level", "plc_cutting")
NUMBER_ROLES = ("z_current", "x_current", "spindle_current", "ambient_temperature",
                "plc_speed", "plc_doc", "plc_feed")
REQUIRED_ROLES = ("z_current", "pump_relay")
# the adapter's rule (guidelube.io.adapter STALE_PERIODS): a watchdog shorter than three
# polls trips on an ordinary late reply
WATCHDOG_POLLS = 3


def signal_kind(cfg: Config, name: str) -> Kind:
    """How the signal behaves on the wire: a switchable output, a bit, or a number."""
    sig = cfg.io.signals[name]
    if sig.channel is not None:
        dev = cfg.io.devices[sig.device]
        assert dev.profile is not None  # checked by IoConfig
        ch = cfg.io.profile(dev.profile).resolve(sig.group, sig.channel, sig.input_range)
        if ch.writable:
            return "output"
        if ch.data_type == "bool" or ch.function in ("coil", "discrete_input"):
            return "bit"
        return "number"
    if sig.function == "coil":
        return "output"
    return "bit" if sig.resolved_data_type == "bool" else "number"


# a TCP endpoint by another name for the same host
_LOOPBACK_NAMES = {"localhost": "127.0.0.1", "ip6-localhost": "::1", "0.0.0.0": "127.0.0.1"}
Landing = tuple[str, str, int, int, str, int]


def landing(cfg: Config, name: str) -> Landing:
    """Where a signal lands on the wire: (bus kind, endpoint, port, unit id, function,
    address). Two signals with the same landing are the same coil or register, whatever
    their names, their devices' names or their buses' names."""
    sig = cfg.io.signals[name]
    dev = cfg.io.devices[sig.device]
    bus = cfg.io.buses[dev.bus]
    if isinstance(bus, TcpBus):
        host = bus.host.strip().lower().rstrip(".")
        kind, endpoint, port = "tcp", _LOOPBACK_NAMES.get(host, host), bus.port
    else:
        kind, endpoint, port = "rtu", os.path.realpath(bus.port), 0
    if sig.channel is not None:
        assert dev.profile is not None  # checked by IoConfig
        ch = cfg.io.profile(dev.profile).resolve(sig.group, sig.channel, sig.input_range)
        function, address = str(ch.function), ch.address
    else:
        assert sig.function is not None and sig.address is not None  # checked by SignalConfig
        function, address = str(sig.function), sig.address
    return kind, endpoint, port, dev.device_id, function, address


def same_coil(cfg: Config, a: str, b: str) -> bool:
    """True when signals `a` and `b` land on the same coil or register (see `landing`)."""
    if a == b:
        return True
    if a not in cfg.io.signals or b not in cfg.io.signals:
        return False
    try:
        return landing(cfg, a) == landing(cfg, b)
    except Exception:  # noqa: BLE001 - a signal that cannot be resolved is refused elsewhere
        return False


def _where_it_lands(cfg: Config, name: str) -> str:
    kind, endpoint, port, unit, function, address = landing(cfg, name)
    at = f"{endpoint}:{port}" if kind == "tcp" else endpoint
    return f"{at} unit {unit} {function} {address}"


def controller_problems(cfg: Config) -> list[str]:
    """Each problem as `[section] key = value: reason`; empty when the controller can run."""
    roles = cfg.controller.signals
    signals = cfg.io.signals
    out: list[str] = []
    have = ", ".join(sorted(signals)) or "none"

    def where(role: str, value: str) -> str:
        return f'[controller.signals] {role} = "{value}"'

    named: list[tuple[str, str]] = [(r, getattr(roles, r)) for r in
                                    (*OUTPUT_ROLES, *BIT_ROLES, *NUMBER_ROLES)]
    named += [(f"temperatures[{i}]", n) for i, n in enumerate(roles.temperatures)]
    kinds: dict[str, Kind] = {}
    for role, name in named:
        if not name:
            if role in REQUIRED_ROLES:
                out.append(f"[controller.signals] {role}: required (the controller needs it)")
            continue
        if name not in signals:
            out.append(f"{where(role, name)}: no such signal in [io.signals] (have: {have})")
            continue
        kinds[name] = kind = signal_kind(cfg, name)
        want: Kind = "output" if role in OUTPUT_ROLES else "bit" if role in BIT_ROLES \
            else "number"
        if want == "output" and kind != "output":
            out.append(f"{where(role, name)}: must be a coil output the box can switch "
                       f"(signal {name} is {_a(kind)})")
        elif want == "bit" and kind not in ("bit", "output"):
            out.append(f"{where(role, name)}: must be a switch (a bit), not {_a(kind)}")
        elif want == "number" and kind != "number":
            out.append(f"{where(role, name)}: must be a measured number, not {_a(kind)}")
    outputs = {getattr(roles, r): r for r in OUTPUT_ROLES if getattr(roles, r)}
    resolved = [n for n in outputs if n in kinds]
    if roles.alarm_output and roles.alarm_output == roles.pump_relay:
        out.append(f"{where('alarm_output', roles.alarm_output)}: must not be the pump relay "
                   "(an alarm would switch the pump outside the relay guard)")
    elif roles.alarm_output in resolved and roles.pump_relay in resolved and \
            same_coil(cfg, roles.alarm_output, roles.pump_relay):
        out.append(f"{where('alarm_output', roles.alarm_output)}: lands on the pump relay's "
                   f"coil ({_where_it_lands(cfg, roles.pump_relay)}, signal "
                   f"{roles.pump_relay}): one coil, one role (an alarm would switch the pump "
                   "outside the relay guard)")
    for role, name in named:
        if role in OUTPUT_ROLES or name not in kinds:
            continue
        if name in outputs:
            out.append(f"{where(role, name)}: is the {outputs[name]} output; outputs are "
                       "written only by their own role")
            continue
        for output in resolved:
            if same_coil(cfg, name, output):
                out.append(f"{where(role, name)}: lands on the {outputs[output]} coil "
                           f"({_where_it_lands(cfg, output)}, signal {output}): one coil, "
                           "one role")
    seen: set[str] = set()
    for n in roles.temperatures:
        if n in seen:
            out.append(f'[controller.signals] temperatures: "{n}" is named twice')
        seen.add(n)
    out.extend(_watchdog_problems(cfg, [n for n in outputs if kinds.get(n) == "output"]))
    return out


def _watchdog_problems(cfg: Config, outputs: list[str]) -> list[str]:
    out = []
    loop_s = cfg.controller.poll_period_s
    for dev_name in sorted({cfg.io.signals[n].device for n in outputs}):
        dev = cfg.io.devices[dev_name]
        if dev.profile is None:
            continue
        wd = cfg.io.profile(dev.profile).watchdog
        if wd is None or not wd.settable:
            continue
        device_poll = min(s.poll_period_s for s in cfg.io.signals.values()
                          if s.device == dev_name)
        poll_s = max(loop_s, device_poll)
        if dev.watchdog_timeout_s < WATCHDOG_POLLS * poll_s:
            out.append(
                f"[io.devices.{dev_name}] watchdog_timeout_s = {dev.watchdog_timeout_s:g}: "
                f"must be >= {WATCHDOG_POLLS} poll periods ({WATCHDOG_POLLS * poll_s:g} s; "
                f"[controller] poll_period_s = {loop_s:g}, the device's signals every "
                f"{device_poll:g} s), or the module drops the pump in normal running")
    return out


def _a(kind: Kind) -> str:
    return {"output": "a coil output", "bit": "a bit", "number": "a number"}[kind]


def check_controller(cfg: Config, source: str, *, wiring_only: bool = False) -> None:
    """Raise ConfigError (every problem, one line each joined by '; ') unless the
    controller can run with this config. `wiring_only` (config check): a file without
    [io.signals] is not a controller's wiring (a `decide` config, a fragment) and is not
    checked; `run` refuses it."""
    if wiring_only and not cfg.io.signals:
        return
    problems = controller_problems(cfg)
    if problems:
        raise ConfigError("; ".join(f"{source} {p}" for p in problems))
