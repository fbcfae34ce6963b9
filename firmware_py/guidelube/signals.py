"""The values that cross layers: what a read returns (`Reading`, `Quality`) and what one
tick of the controller makes of them (`SignalView`).

This module is the ground floor beside `errors.py`: the Modbus adapter (io) produces
readings, the pure core and the controller's parts consume them, and none of them has to
import another to agree on the type.

A read returns a value with a quality and a timestamp, never a bare None. A failed read
is a typed result (timeout, exception, short reply, ...), and a value that has never been
read is `unknown`, never a cached one shown as current. `value` is None whenever the
reading carries no trustworthy number; it is kept (with its own, old timestamp) for
`stale` (the last good value, too old to use) and `out_of_range` (what the module said,
outside the configured valid range), so that a commissioning engineer can see what came
in. Only `good` may be used for control.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass, replace
from enum import StrEnum
from typing import Any


class Quality(StrEnum):
    good = "good"
    stale = "stale"  # last good value older than ~3 poll periods (device not asked since)
    timeout = "timeout"  # no reply within the device's timeout (after its retries)
    exception = "exception"  # a Modbus exception response (code in detail)
    short_reply = "short_reply"  # a reply with fewer registers or bits than asked
    out_of_range = "out_of_range"  # outside valid_min/valid_max, or a module's over-range code
    open_circuit = "open_circuit"  # a thermocouple burn-out code or flag
    # a 4-20 mA loop outside NAMUR NE 43's measuring band (below 3.6 mA: broken loop or
    # failed transmitter; above 21 mA: short or failed transmitter), or the module's own
    # burn-out / wire-break flag of a current input: a fault, not a value
    loop_fault = "loop_fault"
    not_connected = "not_connected"  # the bus could not be opened or was lost
    unknown = "unknown"  # never read


@dataclass(frozen=True)
class Reading:
    name: str
    value: float | bool | None
    unit: str
    quality: Quality
    timestamp: float  # epoch seconds of the read this came from (0.0 when never read)
    detail: str = ""
    # what the module sent, before scaling (decoded register value or bit), for the
    # commissioning view; None when nothing was decoded (a failed read, a waveform block)
    raw: float | None = None
    # the monotonic clock's reading at the read: ages (staleness) are measured on it, so a
    # step of the wall clock neither makes an old value look fresh nor a fresh one stale;
    # None when not known (then the wall timestamp is all there is)
    mono: float | None = None
    # the value in the module's own unit (the loop current in mA of a current input), before
    # the signal's scale and offset: what NAMUR NE 43 is judged on, above io
    module_value: float | None = None
    # a waveform block's samples (scaled), whose peak-to-peak becomes the value above io
    # (guidelube.inputs): io decodes, it does not condition
    samples: tuple[float, ...] | None = None

    def __post_init__(self) -> None:
        if self.quality is Quality.good and self.value is None and self.samples is None:
            raise ValueError(f"{self.name}: a good reading needs a value")
        if self.quality not in (Quality.good, Quality.stale, Quality.out_of_range):
            if self.value is not None:
                raise ValueError(f"{self.name}: a {self.quality} reading carries no value")

    @property
    def ok(self) -> bool:
        return self.quality is Quality.good

    def requalified(self, quality: Quality, detail: str) -> Reading:
        return replace(self, quality=quality, detail=detail)

    def to_dict(self) -> dict[str, Any]:
        return {
            "value": self.value,
            "unit": self.unit,
            "quality": str(self.quality),
            "timestamp": self.timestamp,
            "detail": self.detail,
        }


def unknown(name: str, unit: str) -> Reading:
    return Reading(name, None, unit, Quality.unknown, 0.0, "never read")


def reads_as(reading: Reading | None, want: bool) -> bool:
    """The reading is good and its value, as a bit, is `want` (a coil read back)."""
    return (reading is not None and reading.quality is Quality.good
            and bool(reading.value) == want)


@dataclass(frozen=True)
class SignalView:
    """One tick's signals, judged once: for every reading its value when it is good and
    fresh (None otherwise: never a stale value shown as current) and, when it has none,
    why ("z_current timeout (no reply)", "z_current stale").

    Built by `judge` from the readings of one poll, the tick's wall time and its monotonic
    time (ages are measured on the monotonic clock when the reading says when it was
    taken on it, so a step of the wall clock changes no age)."""

    readings: Mapping[str, Reading]
    values: Mapping[str, float | None]
    problems: Mapping[str, str | None]
    now: float  # the tick's wall time
    mono: float  # the tick's monotonic time (the readings' ages are judged at it)

    @classmethod
    def judge(cls, readings: Mapping[str, Reading], *, now: float, mono: float,
              stale_after_s: float) -> SignalView:
        values: dict[str, float | None] = {}
        problems: dict[str, str | None] = {}
        for name, r in readings.items():
            if r.quality is not Quality.good:
                values[name] = None
                problems[name] = (f"{name} {r.quality.value}"
                                  + (f" ({r.detail})" if r.detail else ""))
                continue
            age = (mono - float(r.mono) if r.mono is not None
                   else now - float(r.timestamp))
            if age > stale_after_s:
                values[name], problems[name] = None, f"{name} stale"
            else:
                values[name] = None if r.value is None else float(r.value)
                problems[name] = None
        return cls(readings, values, problems, now, mono)

    @classmethod
    def empty(cls, now: float = 0.0, mono: float = 0.0) -> SignalView:
        return cls({}, {}, {}, now, mono)

    def __iter__(self) -> Iterator[str]:
        return iter(self.readings)

    def reading(self, name: str) -> Reading | None:
        return self.readings.get(name) if name else None

    def value(self, name: str) -> float | None:
        """A good, fresh reading's value; None otherwise (and for an empty name)."""
        return self.values.get(name) if name else None

    def flag(self, name: str) -> bool | None:
        v = self.value(name)
        return None if v is None else bool(v)

    def problem(self, name: str) -> str | None:
        """Why a signal has no value, None when it is good and fresh."""
        if name not in self.readings:
            return f"signal {name!r} not read"
        return self.problems[name]

    def judged(self, names: Iterable[str]) -> tuple[dict[str, float | None],
                                                     dict[str, str | None]]:
        """The values and problems of `names` (the supervisors' Poll)."""
        return ({n: self.value(n) for n in names}, {n: self.problem(n) for n in names})
