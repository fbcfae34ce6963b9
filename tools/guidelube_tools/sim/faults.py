"""Faults the simulator can inject, by name, from the command line, at run time, or from Python.

    pressure-never-builds          the pump motor runs but no pressure (and no oil) comes
    pressure-stuck-closed          the pressure switch reads closed whatever the pump does
    low-level                      the low-level switch reads closed (reservoir low)
    thermocouple-open[:SIGNAL]     that thermocouple channel (default temp_tc) reports the
                                   module's open-circuit code, or sets its burn-out flag
    loop-current:SIGNAL[:MA]       that 4-20 mA loop carries MA milliamperes (default 0: a
                                   broken loop) whatever the machine does: the module shows
                                   it as it would (NE 43 levels: 3.0 a failed transmitter,
                                   22 a short)
    device-offline:DEVICE          that Modbus device (a name of [io.devices]) does not reply
    slow-replies:DEVICE[:SECONDS]  that device replies after SECONDS (default 2.0, longer
                                   than the usual 1 s timeout)
    garbage-values:DEVICE          that device's registers hold pseudo-random words
    signal-value:SIGNAL:VALUE      that signal reads VALUE (engineering units; 0/1 for a
                                   switch) with good quality whatever the machine does: a
                                   clamp fallen off (0 A), a transducer without supply, a
                                   switch stuck (issue 21: a fault nobody named)
    module-restart:DEVICE          that Modbus module restarts (power dip, firmware reset):
                                   its outputs go to 0 and its watchdog comes back stopped
                                   and cleared, as after power-up; an event, not a state
    relay-welded[:SECONDS]         the pump relay welds SECONDS (default 0) into each ON
                                   period: the module acknowledges an OFF write and the relay
                                   stays ON (its read-back shows ON); the module's watchdog
                                   and a restart still drop it; cleared, the next OFF applies
    relay-contact-welded[:SECONDS] the pump relay's contact welds SECONDS (default 0) into
                                   each ON period: the module switches its output OFF and
                                   reads it back OFF, the pump runs on (its pressure switch
                                   says so); the watchdog and a restart do not drop it;
                                   cleared, the contact lets go

A spec is NAME or NAME:ARG[:ARG]. Unknown names or bad arguments are one-line errors.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Iterable
from dataclasses import dataclass

from guidelube.errors import InputError

FAULT_NAMES = (
    "pressure-never-builds",
    "pressure-stuck-closed",
    "low-level",
    "thermocouple-open",
    "loop-current",
    "device-offline",
    "slow-replies",
    "garbage-values",
    "signal-value",
    "module-restart",
    "relay-welded",
    "relay-contact-welded",
)
_NEEDS_DEVICE = ("device-offline", "slow-replies", "garbage-values", "module-restart")
# faults that happen once when injected and are not kept active
EVENT_FAULTS = ("module-restart",)
DEFAULT_SLOW_S = 2.0
DEFAULT_OPEN_TC = "temp_tc"


@dataclass(frozen=True)
class Fault:
    name: str
    target: str | None = None  # a device name or a signal name
    # slow-replies: seconds; loop-current: milliamperes; signal-value: the value read
    seconds: float | None = None

    @property
    def spec(self) -> str:
        parts = [self.name]
        if self.target is not None:
            parts.append(self.target)
        if self.seconds is not None:
            parts.append(f"{self.seconds:g}")
        return ":".join(parts)


def parse_fault(spec: str) -> Fault:
    parts = spec.strip().split(":")
    name = parts[0].strip().lower()
    if name not in FAULT_NAMES:
        raise InputError(f"fault {spec!r}: unknown (know: {', '.join(FAULT_NAMES)})")
    args = [p.strip() for p in parts[1:]]
    if name in ("pressure-never-builds", "pressure-stuck-closed", "low-level"):
        if args:
            raise InputError(f"fault {spec!r}: {name} takes no argument")
        return Fault(name)
    if name == "thermocouple-open":
        if len(args) > 1:
            raise InputError(f"fault {spec!r}: give thermocouple-open[:SIGNAL]")
        return Fault(name, args[0] if args and args[0] else DEFAULT_OPEN_TC)
    if name == "loop-current":
        if not args or not args[0] or len(args) > 2:
            raise InputError(f"fault {spec!r}: give loop-current:SIGNAL[:MA]")
        ma = 0.0
        if len(args) == 2:
            try:
                ma = float(args[1])
            except ValueError:
                raise InputError(f"fault {spec!r}: MA must be a number") from None
            if not 0 <= ma <= 30:
                raise InputError(f"fault {spec!r}: MA must be within 0..30")
        return Fault(name, args[0], ma)
    if name in ("relay-welded", "relay-contact-welded"):
        if len(args) > 1:
            raise InputError(f"fault {spec!r}: give {name}[:SECONDS]")
        after = 0.0
        if args and args[0]:
            try:
                after = float(args[0])
            except ValueError:
                raise InputError(f"fault {spec!r}: SECONDS must be a number") from None
            if not 0 <= after <= 86_400:
                raise InputError(f"fault {spec!r}: SECONDS must be within 0..86400")
        return Fault(name, None, after)
    if name == "signal-value":
        if len(args) != 2 or not args[0] or not args[1]:
            raise InputError(f"fault {spec!r}: give signal-value:SIGNAL:VALUE")
        try:
            value = float(args[1])
        except ValueError:
            raise InputError(f"fault {spec!r}: VALUE must be a number") from None
        if not math.isfinite(value):
            raise InputError(f"fault {spec!r}: VALUE must be a finite number")
        return Fault(name, args[0], value)
    if not args or not args[0]:
        raise InputError(f"fault {spec!r}: give {name}:DEVICE")
    if name == "slow-replies":
        if len(args) > 2:
            raise InputError(f"fault {spec!r}: give slow-replies:DEVICE[:SECONDS]")
        seconds = DEFAULT_SLOW_S
        if len(args) == 2:
            try:
                seconds = float(args[1])
            except ValueError:
                raise InputError(f"fault {spec!r}: SECONDS must be a number") from None
            if not 0 < seconds <= 60:
                raise InputError(f"fault {spec!r}: SECONDS must be within 0..60")
        return Fault(name, args[0], seconds)
    if len(args) > 1:
        raise InputError(f"fault {spec!r}: give {name}:DEVICE")
    return Fault(name, args[0])


class FaultSet:
    """The active faults; thread-safe (the server's loop reads, a command thread writes)."""

    def __init__(self, faults: Iterable[str | Fault] = ()) -> None:
        self._lock = threading.Lock()
        self._faults: dict[tuple[str, str | None], Fault] = {}
        for f in faults:
            self.add(f)

    def add(self, fault: str | Fault) -> Fault:
        f = parse_fault(fault) if isinstance(fault, str) else fault
        with self._lock:
            self._faults[(f.name, f.target)] = f
        return f

    def remove(self, fault: str | Fault) -> bool:
        """Clear one fault (a spec without SECONDS matches any duration); False if absent."""
        f = parse_fault(fault) if isinstance(fault, str) else fault
        with self._lock:
            return self._faults.pop((f.name, f.target), None) is not None

    def clear(self) -> None:
        with self._lock:
            self._faults.clear()

    def active(self) -> list[Fault]:
        with self._lock:
            return list(self._faults.values())

    def has(self, name: str, target: str | None = None) -> bool:
        with self._lock:
            return (name, target) in self._faults

    def get(self, name: str, target: str | None = None) -> Fault | None:
        with self._lock:
            return self._faults.get((name, target))

    def forced_values(self) -> dict[str, float]:
        """signal -> the value a signal-value fault makes it read."""
        with self._lock:
            return {t: f.seconds for (n, t), f in self._faults.items()
                    if n == "signal-value" and t is not None and f.seconds is not None}

    def targets(self, name: str) -> set[str]:
        with self._lock:
            return {t for (n, t) in self._faults if n == name and t is not None}


def devices_needed(faults: Iterable[Fault]) -> set[str]:
    return {f.target for f in faults if f.name in _NEEDS_DEVICE and f.target is not None}
