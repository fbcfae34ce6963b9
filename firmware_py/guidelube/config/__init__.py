"""The controller's configuration: one TOML file, validated by pydantic.

Every section is a frozen model that forbids unknown keys. Section models live in their own
modules (control.py, io.py, controller.py, mqtt.py) and are composed here. A bad file gives
one line naming the file, the section, the key, the value and the bound, for example
"config.toml [pump] max_on_s = 900: must be <= 600"; nothing is repaired silently.
"""

from __future__ import annotations

import json
import math
import tomllib
from pathlib import Path
from typing import Any

from pydantic import Field, ValidationError, model_validator
from pydantic_core import PydanticCustomError

from guidelube.config.base import Section
from guidelube.config.cnc import CncConfig
from guidelube.config.control import ControlConfig, FrictionConfig
from guidelube.config.controller import (
    ControllerConfig,
    CuttingConfig,
    MachineConfig,
    ModelsConfig,
    PumpConfig,
    StateConfig,
    SupervisionConfig,
)
from guidelube.config.hmi import HmiConfig
from guidelube.config.io import IoConfig
from guidelube.config.mqtt import MqttConfig
from guidelube.config.scada import ScadaConfig
from guidelube.errors import ConfigError
from guidelube.limits import MAX_CONFIG_BYTES


class Config(Section):
    """guidelube's config file."""

    control: ControlConfig = Field(default_factory=ControlConfig)
    """The control law: friction levels, pump intervals, the maker's timer."""
    friction: FrictionConfig = Field(default_factory=FrictionConfig)
    """Statics of the guideways: friction from cutting forces."""
    machine: MachineConfig = Field(default_factory=MachineConfig)
    """Who this box is (site, machine, machine type)."""
    io: IoConfig = Field(default_factory=IoConfig)
    """Modbus buses, devices and named signals."""
    mqtt: MqttConfig | None = None
    """The MQTT broker; absent: the box runs with no broker."""
    hmi: HmiConfig | None = None
    """The local web page; absent: the box serves no web page."""
    scada: ScadaConfig | None = None
    """A read-only Modbus TCP server for SCADA; absent: none."""
    cnc: CncConfig | None = None
    """The CNC bridge (`guidelube cnc`): cutting conditions from the CNC."""
    # controller part: sections defined in config/controller.py
    pump: PumpConfig = Field(default_factory=PumpConfig)
    """The pump unit: relay limits, pressure alarm, reservoir."""
    supervision: SupervisionConfig = Field(default_factory=SupervisionConfig)
    """Thresholds of the supervisors."""
    models: ModelsConfig = Field(default_factory=ModelsConfig)
    """The fuzzy models."""
    state: StateConfig = Field(default_factory=StateConfig)
    """Durable state."""
    cutting: CuttingConfig = Field(default_factory=CuttingConfig)
    """Cutting conditions and cut detection."""
    controller: ControllerConfig = Field(default_factory=ControllerConfig)
    """Mode, poll and telemetry periods, signal roles."""

    @model_validator(mode="after")
    def _cnc_source_has_a_bridge(self) -> Config:
        if self.cutting.source == "cnc" and self.cnc is None:
            raise PydanticCustomError(
                "cnc_source", '[cutting] source = "cnc" needs a [cnc] section (the bridge)')
        return self

    @model_validator(mode="after")
    def _pump_limit_covers_pri(self) -> Config:
        # the relay guard cuts the pump at max_on_s: a PRI above it could never be delivered
        longest = self.control.max_pri_s
        if self.pump.max_on_s < longest:
            raise PydanticCustomError(
                "pump_limit",
                "[pump] max_on_s = {max_on}: must be >= the longest pump interval of "
                "[control] ({longest} s)",
                {"max_on": f"{self.pump.max_on_s:g}", "longest": f"{longest:g}"},
            )
        return self

    @model_validator(mode="after")
    def _min_off_below_every_pause(self) -> Config:
        # the relay guard refuses an ON sooner than min_off_s after the last OFF: a pause
        # at or below it would make every cycle's pump phase a refused one
        pauses = (("[control] pause_s", self.control.pause_s),
                  ("[control] ordinary_off_s", self.control.ordinary_off_s))
        for where, pause in pauses:
            if self.pump.min_off_s >= pause:
                raise PydanticCustomError(
                    "min_off_pause",
                    "[pump] min_off_s = {min_off}: must be below every pause ({where} = "
                    "{pause}), or the relay guard refuses the pump phase after it",
                    {"min_off": f"{self.pump.min_off_s:g}", "where": where,
                     "pause": f"{pause:g}"},
                )
        return self

    def pump_watchdog_s(self) -> float | None:
        """The communication watchdog timeout of the pump relay's module (None: no such
        signal or device in [io]): the longest the relay stays ON after the box's last feed."""
        pump = self.io.signals.get(self.controller.signals.pump_relay)
        dev = self.io.devices.get(pump.device) if pump is not None else None
        return dev.watchdog_timeout_s if dev is not None else None

    @model_validator(mode="after")
    def _module_watchdog_within_max_on(self) -> Config:
        # the module's watchdog is the last line when the box dies with the pump ON: a time
        # longer than max_on_s would let the pump run past the limit the relay guard keeps
        timeout = self.pump_watchdog_s()
        if timeout is not None and timeout > self.pump.max_on_s:
            pump = self.io.signals[self.controller.signals.pump_relay]
            raise PydanticCustomError(
                "watchdog_limit",
                "[io.devices.{device}] watchdog_timeout_s = {timeout}: must be <= [pump] "
                "max_on_s ({max_on} s): a box that dies with the pump ON would leave it ON "
                "longer than it may run",
                {"device": pump.device, "timeout": f"{timeout:g}",
                 "max_on": f"{self.pump.max_on_s:g}"},
            )
        return self


def format_validation_error(source: str, exc: ValidationError) -> str:
    """One line per problem: `file [section] key = value: reason`."""
    lines = []
    for err in exc.errors():
        loc = [str(p) for p in err.get("loc", ())]
        section = loc[0] if loc else ""
        key = ".".join(loc[1:]) if len(loc) > 1 else ""
        where = f"{source} [{section}]" if section else source
        if key:
            where += f" {key}"
        value = err.get("input")
        kind = err.get("type", "")
        msg = str(err.get("msg", "invalid"))
        if kind == "extra_forbidden":
            lines.append(f"{where}: unknown key")
            continue
        if kind == "missing":
            lines.append(f"{where}: required key is missing")
            continue
        msg = _bound_message(err) or msg
        if loc and _is_secret_key(loc[-1]):
            lines.append(f"{where} = **********: {msg}")  # a password is never echoed
        elif key and not isinstance(value, dict):
            lines.append(f"{where} = {_show(value)}: {msg}")
        else:
            lines.append(f"{where}: {msg}")
    return "; ".join(lines)


def _is_secret_key(key: str) -> bool:
    # password, and any future *_password / *_secret / *_token key
    return key in ("password", "secret", "token") or key.endswith(("_password", "_secret", "_token"))


def _bound_message(err: Any) -> str | None:
    ctx = err.get("ctx") or {}
    for name, op in (("gt", ">"), ("ge", ">="), ("lt", "<"), ("le", "<=")):
        if name in ctx:
            bound = ctx[name]
            if isinstance(bound, float) and bound.is_integer():
                bound = int(bound)
            return f"must be {op} {bound}"
    return None


def _show(value: Any) -> str:
    if isinstance(value, str):
        return f'"{value}"'
    if isinstance(value, bool):
        return "true" if value else "false"
    return repr(value)


def _non_finite(node: Any, loc: tuple[str, ...] = ()) -> tuple[tuple[str, ...], float] | None:
    """Where a NaN or infinity sits in the data (TOML has `nan` and `inf` literals), so it is
    named as such instead of failing a bound ("nan: must be <= 600" says nothing)."""
    if isinstance(node, float) and not math.isfinite(node):
        return loc, node
    if isinstance(node, dict):
        items: Any = node.items()
    elif isinstance(node, list):
        items = ((str(k), v) for k, v in enumerate(node))
    else:
        return None
    for key, value in items:
        found = _non_finite(value, (*loc, str(key)))
        if found is not None:
            return found
    return None


def parse_config(
    data: dict[str, Any], source: str = "config", config_dir: Path | None = None
) -> Config:
    """Validate strictly, as JSON types: a TOML string where a number belongs is an error,
    never quietly converted; arrays still fill tuples and integers still fill floats.
    NaN and infinity are refused wherever they appear: every number of a config is finite."""
    try:
        found = _non_finite(data)
    except RecursionError:
        raise ConfigError(f"{source}: tables nested too deeply") from None
    if found is not None:
        loc, value = found
        where = f"{source} [{loc[0]}]" if len(loc) > 1 else source
        key = ".".join(loc[1:]) if len(loc) > 1 else loc[0]
        raise ConfigError(f"{where} {key} = {value}: must be a finite number")
    try:
        text = json.dumps(data, default=str)
    except (ValueError, RecursionError) as exc:  # e.g. a circular structure, not from TOML
        raise ConfigError(f"{source}: not a config table: {type(exc).__name__}") from None
    try:
        context = {"config_dir": str(config_dir)} if config_dir is not None else None
        return Config.model_validate_json(text, strict=True, context=context)
    except ValidationError as exc:
        raise ConfigError(format_validation_error(source, exc)) from None


def load_config(path: str | Path) -> Config:
    """Read and validate a config file. A UTF-8 byte order mark at the start is accepted
    (Windows editors write one; TOML 1.0 does not forbid it and the file means the same
    without it). A file above MAX_CONFIG_BYTES is refused unread; nesting too deep for the
    TOML reader is a ConfigError like any other bad file."""
    p = Path(path)
    try:
        with p.open("rb") as fh:
            raw = fh.read(MAX_CONFIG_BYTES + 1)
    except OSError as exc:
        raise ConfigError(f"{p}: cannot read config: {exc.strerror}") from None
    if len(raw) > MAX_CONFIG_BYTES:
        raise ConfigError(f"{p}: larger than the limit of {MAX_CONFIG_BYTES} bytes for a config")
    try:
        data = tomllib.loads(raw.decode("utf-8-sig"))
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{p}: not UTF-8 text (byte {exc.start})") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{p}: not valid TOML: {exc}") from None
    except RecursionError:
        raise ConfigError(f"{p}: not valid TOML: arrays or tables nested too deeply") from None
    except ValueError as exc:  # tomllib's int(): an integer of more than 4300 digits
        raise ConfigError(f"{p}: not valid TOML: {str(exc)[:80]}") from None
    return parse_config(data, source=p.name, config_dir=p.resolve().parent)
