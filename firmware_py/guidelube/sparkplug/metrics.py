"""The box's Sparkplug B metrics and their payloads.

One table: each metric's name (folders with "/", as Ignition shows them), its alias (fixed
for ever: new metrics are appended), its Sparkplug datatype, its unit (the `engUnit`
property of the birth, as Ignition and most historians read it), its deadband for
report-by-exception, and where its value comes from: the values document the Modbus face
also serves (guidelube.scada.server.values_document) plus the snapshot's signals.

Payload codec: `birth(...)` and `data(...)` build Payload messages from values; `decode`
reads one back (the tests' host does the same with the .proto, independently of this
table)."""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

from guidelube.sparkplug import sparkplug_b_pb2 as _pb

pb: Any = _pb  # protoc's module: its classes are made at import

# Sparkplug 3.0 datatypes (section 6.4.16)
INT32, INT64, UINT64, DOUBLE, BOOLEAN, STRING = 3, 4, 8, 10, 11, 12
PROPERTY_STRING = 12

REBIRTH = "Node Control/Rebirth"
BDSEQ = "bdSeq"
# writable metrics -> the box's command (the one command table: controller.commands)
COMMAND_METRICS = {"Commands/mode": "mode", "Commands/lube-now": "lube-now",
                   "Commands/alarm-ack": "alarm-ack"}


@dataclass(frozen=True)
class Metric:
    name: str
    alias: int
    datatype: int
    unit: str
    deadband: float
    value: Callable[[Mapping[str, Any]], Any]
    writable: bool = False


def _v(key: str) -> Callable[[Mapping[str, Any]], Any]:
    return lambda d: d.get(key)


def _signal(role: str) -> Callable[[Mapping[str, Any]], Any]:
    return lambda d: (d.get("signals") or {}).get(role)


def _alarms(d: Mapping[str, Any]) -> str:
    return ",".join(sorted(d.get("alarms") or ()))


def _models(d: Mapping[str, Any]) -> str:
    models = d.get("models") or {}
    return ",".join(f"{slot}={(v or {}).get('identity') or '-'}"
                    for slot, v in sorted(models.items()))


_ROWS: tuple[tuple[str, int, str, float, Callable[[Mapping[str, Any]], Any]], ...] = (
    ("Currents/Z", DOUBLE, "A", 0.01, _signal("z_current")),
    ("Currents/X", DOUBLE, "A", 0.01, _signal("x_current")),
    ("Currents/Spindle", DOUBLE, "A", 0.05, _signal("spindle_current")),
    ("Currents/IM", DOUBLE, "A", 0.005, _v("im_a")),
    ("Model/F_dry", DOUBLE, "N", 0.5, _v("f_dry_n")),
    ("Model/I_dry", DOUBLE, "A", 0.005, _v("i_dry_a")),
    ("Model/R", DOUBLE, "", 0.005, _v("ratio")),
    ("Decision/Level", INT32, "", 0, _v("level")),
    ("Decision/PRI", DOUBLE, "s", 0.05, _v("pri_s")),
    ("Pump/On", BOOLEAN, "", 0, _v("pump_on")),
    ("Pump/Phase", STRING, "", 0, _v("phase")),
    ("Cutting", BOOLEAN, "", 0, _v("cutting")),
    ("Oil/Today", DOUBLE, "mL", 0.05, _v("oil_today_ml")),
    ("Oil/Total", DOUBLE, "mL", 0.05, _v("oil_total_ml")),
    ("Oil/Cycles", INT64, "", 0, _v("cycles_total")),
    ("Reservoir/Remaining", DOUBLE, "mL", 1.0, _v("reservoir_ml")),
    ("Reservoir/Refill days", DOUBLE, "d", 0.05, _v("refill_days")),
    ("Mode/Set", STRING, "", 0, _v("mode")),
    ("Mode/Effective", STRING, "", 0, _v("effective_mode")),
    ("Shadow/Saving", DOUBLE, "%", 0.05, _v("shadow_saving_pct")),
    ("Alarms/Active", STRING, "", 0, _alarms),
    ("Alarms/Count", INT32, "", 0, lambda d: len(d.get("alarms") or ())),
    ("Models/Versions", STRING, "", 0, _models),
    ("Properties/Software", STRING, "", 0, _v("software")),
)


def _table() -> tuple[Metric, ...]:
    # aliases 0 and 1: rebirth and bdSeq; the commands after the values
    out = [Metric(REBIRTH, 0, BOOLEAN, "", 0, lambda d: False, writable=True),
           Metric(BDSEQ, 1, UINT64, "", 0, lambda d: d.get("bdseq"))]
    for i, (name, dtype, unit, deadband, fn) in enumerate(_ROWS, start=2):
        out.append(Metric(name, i, dtype, unit, deadband, fn))
    n = len(out)
    for j, (name, _command) in enumerate(COMMAND_METRICS.items()):
        dtype = DOUBLE if name.endswith("lube-now") else STRING
        out.append(Metric(name, n + j, dtype, "s" if dtype == DOUBLE else "", 0,
                          lambda d: None, writable=True))
    return tuple(out)


METRICS: tuple[Metric, ...] = _table()
# the guideway and ambient temperatures of the config: aliases from 100, in the order of
# [controller.signals] temperatures (ambient 99)
TEMPERATURE_ALIAS = 100


def _temperature(name: str) -> Callable[[Mapping[str, Any]], Any]:
    return lambda d: (d.get("temperatures") or {}).get(name)


def with_temperatures(temperatures: Any, ambient: str = "") -> tuple[Metric, ...]:
    """The node's metrics: the fixed table and one per configured temperature signal."""
    extra = [Metric(f"Temperatures/{name}", TEMPERATURE_ALIAS + i, DOUBLE, "°C", 0.2,
                    _temperature(name)) for i, name in enumerate(temperatures or ())]
    if ambient:
        extra.append(Metric("Temperatures/Ambient", TEMPERATURE_ALIAS - 1, DOUBLE, "°C", 0.2,
                            _temperature(ambient)))
    return METRICS + tuple(extra)


BY_NAME = {m.name: m for m in METRICS}
BY_ALIAS = {m.alias: m for m in METRICS}


def reported(table: tuple[Metric, ...]) -> tuple[Metric, ...]:
    """What a data message reports: never bdSeq (births and deaths carry it), nor the
    writable ones (a host sets them)."""
    return tuple(m for m in table if not m.writable and m.name != BDSEQ)


def _clean(m: Metric, value: Any) -> Any:
    """The metric's value in its own type, or None (sent as is_null)."""
    if value is None:
        return None
    try:
        if m.datatype == BOOLEAN:
            return bool(value)
        if m.datatype == STRING:
            return str(value)
        if m.datatype in (INT32, INT64, UINT64):
            f = float(value)
            return int(round(f)) if math.isfinite(f) else None
        f = float(value)
        return f if math.isfinite(f) else None
    except (TypeError, ValueError):
        return None


def current_values(values: Mapping[str, Any],
                   table: tuple[Metric, ...] = METRICS) -> dict[str, Any]:
    """metric name -> cleaned value, for every metric a birth or a data message reports."""
    return {m.name: _clean(m, m.value(values)) for m in table}


def changed(old: Mapping[str, Any], new: Mapping[str, Any],
            *, period_due: bool, table: tuple[Metric, ...] = METRICS) -> list[str]:
    """Report-by-exception: the metrics to send now. A number moved by no more than its
    deadband waits for the telemetry period (`period_due`); a change of null, a flag, a
    string or an integer is sent at once."""
    out = []
    for m in reported(table):
        a, b = old.get(m.name), new.get(m.name)
        if a == b:
            continue
        if (m.datatype == DOUBLE and a is not None and b is not None and not period_due
                and abs(b - a) <= m.deadband):
            continue
        out.append(m.name)
    return out


def _set(target: Any, m: Metric, value: Any) -> None:
    if value is None:
        target.is_null = True
    elif m.datatype == BOOLEAN:
        target.boolean_value = bool(value)
    elif m.datatype == STRING:
        target.string_value = str(value)
    elif m.datatype == INT32:
        target.int_value = int(value) & 0xFFFFFFFF  # two's complement, as the spec says
    elif m.datatype in (INT64, UINT64):
        target.long_value = int(value) & 0xFFFFFFFFFFFFFFFF
    else:
        target.double_value = float(value)


def birth(values: Mapping[str, Any], *, seq: int, bdseq: int, timestamp_ms: int,
          table: tuple[Metric, ...] = METRICS) -> bytes:
    """NBIRTH: every metric with name, alias, datatype, unit property and value."""
    p = pb.Payload(timestamp=timestamp_ms, seq=seq)
    cur = current_values(values, table)
    cur[BDSEQ] = bdseq
    for m in table:
        metric = p.metrics.add(name=m.name, alias=m.alias, datatype=m.datatype,
                               timestamp=timestamp_ms)
        if m.unit:
            metric.properties.keys.append("engUnit")
            metric.properties.values.add(type=PROPERTY_STRING, string_value=m.unit)
        if m.writable:
            metric.properties.keys.append("writable")
            metric.properties.values.add(type=BOOLEAN, boolean_value=True)
        _set(metric, m, cur[m.name])
    return p.SerializeToString()


def data(values: Mapping[str, Any], names: list[str], *, seq: int,
         timestamp_ms: int, table: tuple[Metric, ...] = METRICS) -> bytes:
    """NDATA: the named metrics by alias only (no names), with their values."""
    p = pb.Payload(timestamp=timestamp_ms, seq=seq)
    cur = current_values(values, table)
    by_name = {m.name: m for m in table}
    for name in names:
        m = by_name[name]
        metric = p.metrics.add(alias=m.alias, datatype=m.datatype, timestamp=timestamp_ms)
        _set(metric, m, cur[name])
    return p.SerializeToString()


def death(*, bdseq: int, timestamp_ms: int) -> bytes:
    """NDEATH: the bdSeq of the birth it ends, and no seq (the spec's rule)."""
    p = pb.Payload(timestamp=timestamp_ms)
    p.metrics.add(name=BDSEQ, datatype=UINT64, long_value=bdseq)
    return p.SerializeToString()


def decode(raw: bytes) -> Any:
    """A Payload message; ValueError for bytes that are not one."""
    p = pb.Payload()
    try:
        p.ParseFromString(raw)
    except Exception as exc:  # google.protobuf.message.DecodeError
        raise ValueError(f"not a Sparkplug B payload: {exc}") from None
    return p


def metric_value(metric: Any) -> Any:
    """The value a decoded metric carries (None when is_null or unset)."""
    if metric.is_null:
        return None
    kind = metric.WhichOneof("value")
    return getattr(metric, kind) if kind else None
