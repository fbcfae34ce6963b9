"""The register table of the box's Modbus face, defined once: the server encodes from it,
docs/scada.md's table is generated from it (`python -m guidelube.scada.registers`), and the
tests decode with it.

Every value is an input register (function 4), mirrored as a holding register (function 3)
at the same address for clients that read only those. Addresses are 0-based on the wire
(the 3xxxx/4xxxx numbers in the table are the 1-based ones SCADA packages show). Integers
only, so no client has to guess a float's word order: a 32-bit value is two registers, high
word first (big-endian words of big-endian bytes, "ABCD"); scaled values are the value
times 10**decimals, rounded; a value the box does not have (no decision yet, a signal not
read) is the type's "not available" pattern: 0xFFFF (u16), 0xFFFFFFFF (u32), 0x8000 (s16),
0x80000000 (s32). Addresses never move between versions: new values are appended, and
register 0 holds the table's version."""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

TABLE_VERSION = 1

MODES = {"smart": 1, "ordinary": 2, "shadow": 3}
PHASES = {"idle": 1, "pumping": 2, "pausing": 3, "fault": 4}
# one bit per alarm code, in this order for ever (new codes are appended); bit 31 = another
ALARM_BITS: tuple[str, ...] = (
    "untrusted_inputs", "sensor_current", "sensor_temperature", "sensor_loop",
    "implausible_current", "low_level", "pressure_not_reached", "pressure_before_start",
    "relay_stuck", "relay_unconfirmed", "pump_relay_dropped", "max_on_cut",
    "over_temperature", "model_invalid", "model_drift", "io_watchdog_not_armed",
    "storage_error", "state_reset", "cycle_record_repaired", "hmi_unavailable",
    "rollout_unavailable", "scada_unavailable", "sparkplug_unavailable",
)
OTHER_ALARM_BIT = 31

NA = {"u16": 0xFFFF, "s16": 0x8000, "u32": 0xFFFFFFFF, "s32": 0x80000000}
WIDTH = {"u16": 1, "s16": 1, "u32": 2, "s32": 2}
RANGE = {"u16": (0, 0xFFFE), "s16": (-0x7FFF, 0x7FFF), "u32": (0, 0xFFFFFFFE),
         "s32": (-0x7FFFFFFF, 0x7FFFFFFF)}


@dataclass(frozen=True)
class Register:
    address: int
    name: str
    type: str
    decimals: int
    unit: str
    description: str
    value: Callable[[Mapping[str, Any]], Any]

    @property
    def width(self) -> int:
        return WIDTH[self.type]


def _get(key: str) -> Callable[[Mapping[str, Any]], Any]:
    return lambda d: d.get(key)


def _enum(key: str, table: Mapping[str, int]) -> Callable[[Mapping[str, Any]], Any]:
    return lambda d: table.get(str(d.get(key)), 0)


def alarm_bits(codes: Any) -> int:
    bits = 0
    for code in codes or ():
        i = ALARM_BITS.index(code) if code in ALARM_BITS else OTHER_ALARM_BIT
        bits |= 1 << i
    return bits


def _flag(key: str) -> Callable[[Mapping[str, Any]], Any]:
    return lambda d: None if d.get(key) is None else int(bool(d.get(key)))


_ROWS: tuple[tuple[str, str, int, str, str, Callable[[Mapping[str, Any]], Any]], ...] = (
    ("table_version", "u16", 0, "", "version of this table", lambda d: TABLE_VERSION),
    ("online", "u16", 0, "", "1 while the controller loop publishes (0: starting, or the "
     "loop has not ticked for 3 poll periods)", lambda d: d.get("online")),
    ("mode", "u16", 0, "", "set mode: 1 smart, 2 ordinary, 3 shadow", _enum("mode", MODES)),
    ("effective_mode", "u16", 0, "", "mode it lubricates in now (2 when it falls back)",
     _enum("effective_mode", MODES)),
    ("phase", "u16", 0, "", "pump cycle phase: 1 idle, 2 pumping, 3 pausing, 4 fault",
     _enum("phase", PHASES)),
    ("pump_on", "u16", 0, "", "pump relay ON (1) or OFF (0)", _flag("pump_on")),
    ("cutting", "u16", 0, "", "the machine cuts (1)", _flag("cutting")),
    ("alarm_count", "u16", 0, "", "number of active alarms", lambda d: len(d.get("alarms") or ())),
    ("alarms", "u32", 0, "", "active alarms, one bit each (table below; bit 31: another)",
     lambda d: alarm_bits(d.get("alarms"))),
    ("level", "u16", 0, "", "lubrication level of the last decision (1-5)", _get("level")),
    ("pri_s", "u16", 1, "s", "pump ON time of the last decision (PRI)", _get("pri_s")),
    ("f_dry_n", "s32", 1, "N", "predicted dry friction", _get("f_dry_n")),
    ("i_dry_a", "u32", 3, "A", "predicted dry Z current", _get("i_dry_a")),
    ("im_a", "u32", 3, "A", "IM: Z current while cutting", _get("im_a")),
    ("oil_today_ml", "u32", 1, "mL", "oil pumped today (local day)", _get("oil_today_ml")),
    ("oil_total_ml", "u32", 1, "mL", "oil pumped ever", _get("oil_total_ml")),
    ("cycles_total", "u32", 0, "", "pump cycles ever", _get("cycles_total")),
    ("reservoir_ml", "u32", 0, "mL", "estimated oil left in the reservoir",
     _get("reservoir_ml")),
    ("refill_days", "u16", 1, "d", "days until the low level at recent use",
     _get("refill_days")),
    ("ticks", "u32", 0, "", "control-loop ticks since start (a heartbeat)", _get("ticks")),
    ("shadow_saving_pct", "s16", 1, "%", "shadow mode: oil smart mode would have saved",
     _get("shadow_saving_pct")),
)


def _layout() -> tuple[Register, ...]:
    out, address = [], 0
    for name, typ, dec, unit, desc, fn in _ROWS:
        out.append(Register(address, name, typ, dec, unit, desc, fn))
        address += WIDTH[typ]
    return tuple(out)


REGISTERS: tuple[Register, ...] = _layout()
SIZE = REGISTERS[-1].address + REGISTERS[-1].width
BY_NAME = {r.name: r for r in REGISTERS}


def _word(reg: Register, value: Any) -> int:
    """The register's raw unsigned value (one or two words as one integer)."""
    if value is None or isinstance(value, str):
        return NA[reg.type]
    try:
        x = float(value)
    except (TypeError, ValueError):
        return NA[reg.type]
    if not math.isfinite(x):
        return NA[reg.type]
    n = round(x * 10**reg.decimals)
    lo, hi = RANGE[reg.type]
    n = min(max(n, lo), hi)  # saturate: a clamp, never a wrap
    bits = 16 * reg.width
    return n & ((1 << bits) - 1)


def encode(values: Mapping[str, Any]) -> list[int]:
    """The whole register image (SIZE words) from a values document."""
    words = [0] * SIZE
    for reg in REGISTERS:
        raw = _word(reg, reg.value(values))
        if reg.width == 1:
            words[reg.address] = raw
        else:
            words[reg.address] = raw >> 16
            words[reg.address + 1] = raw & 0xFFFF
    return words


def decode(words: list[int], start: int = 0) -> dict[str, Any]:
    """Values from a read of registers start..start+len(words) (tests, commissioning): the
    registers wholly inside the read, scaled back; None where "not available"."""
    out: dict[str, Any] = {}
    for reg in REGISTERS:
        i = reg.address - start
        if i < 0 or i + reg.width > len(words):
            continue
        raw = words[i] if reg.width == 1 else (words[i] << 16) | words[i + 1]
        if raw == NA[reg.type]:
            out[reg.name] = None
            continue
        if reg.type.startswith("s") and raw >= 1 << (16 * reg.width - 1):
            raw -= 1 << (16 * reg.width)
        out[reg.name] = raw / 10**reg.decimals if reg.decimals else raw
    return out


def markdown() -> str:
    """docs/scada.md's register table."""
    lines = ["| address (0-based) | 3xxxx / 4xxxx | name | type | scale | unit | meaning |",
             "| --- | --- | --- | --- | --- | --- | --- |"]
    for r in REGISTERS:
        addr = str(r.address) if r.width == 1 else f"{r.address}-{r.address + 1}"
        one = f"{30001 + r.address} / {40001 + r.address}"
        scale = "1" if not r.decimals else f"x{10**r.decimals}"
        lines.append(f"| {addr} | {one} | `{r.name}` | {r.type} | {scale} | {r.unit} | "
                     f"{r.description} |")
    lines += ["", "| bit | alarm code |", "| --- | --- |"]
    lines += [f"| {i} | `{code}` |" for i, code in enumerate(ALARM_BITS)]
    lines.append(f"| {OTHER_ALARM_BIT} | any other code |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    import sys

    sys.stdout.write(markdown())
