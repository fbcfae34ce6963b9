"""A module's communication watchdog: armed as its manual says, fed only by the box, checked.

One `ModuleWatchdog` per device that drives an output and whose profile describes a
watchdog. For a watchdog set over Modbus (WAGO 750-352 / 750-341, registers 0x1000-0x1008):

- `arm()` writes the time (0x1000) and the function-code mask (0x1001) while it is stopped,
  then starts it with a non-zero write to the trigger register (0x1003) that differs from the
  value it holds (750-341 manual 6.5.1.1: "Finally, the Watchdog-Trigger register (0x1003)
  must be changed to a non-zero value to start the timer"), and confirms 0x1006 reads 1;
- the mask names only function 6 (write single register): the box's own trigger writes
  retrigger it, another master's reads (functions 1-4) do not, so a SCADA still polling
  the coupler does not keep the pump ON after the box dies;
- `feed()` writes the next trigger value, once each poll of the device;
- `check(now)` reads the status each poll: running is armed; run out (2) is restarted
  (0x1007 = 1; the coupler answers every other request with exception 4 until then); off
  (0) after having been armed means the coupler restarted: armed again.

A watchdog the vendor's tool sets (ADAM-6000: host idle time in ADAM.NET; ioLogik E1200: web
console) cannot be read over Modbus: `check` says `vendor_set`, never `armed`, and only
`io verify`'s silence test proves it.
"""

from __future__ import annotations

import logging
import math
import random
from dataclasses import dataclass
from typing import TYPE_CHECKING, Literal

from guidelube.io.bus import BusFailure, ModbusBus, OnceLog, Target
from guidelube.profiles import WatchdogSpec

if TYPE_CHECKING:
    from guidelube.config.io import IoConfig

log = logging.getLogger("guidelube.io")

# WD_FCM_1_16 with only bit 5 set: function 6 (write single register), the box's trigger
# writes, retriggers; reads by any master (functions 1-4) and coil writes (5) do not
FEED_MASK = 1 << (6 - 1)

_RNG = random.SystemRandom()

WatchdogState = Literal["armed", "expired", "not_armed", "vendor_set", "unknown"]


@dataclass(frozen=True)
class WatchdogStatus:
    """What a check of one module's watchdog found (the controller's safety rules read it:
    alarm while `armed` is false)."""

    device: str
    profile: str
    state: WatchdogState
    detail: str
    checked_at: float  # monotonic seconds of the check

    @property
    def armed(self) -> bool:
        return self.state == "armed"

    def to_dict(self) -> dict[str, object]:
        return {"device": self.device, "profile": self.profile, "state": self.state,
                "armed": self.armed, "detail": self.detail}


@dataclass(frozen=True)
class WatchdogReport:
    device: str
    profile: str
    status: str  # "armed", "manual" (not settable over Modbus), "failed"
    detail: str

    def to_dict(self) -> dict[str, str]:
        return {
            "device": self.device,
            "profile": self.profile,
            "status": self.status,
            "detail": self.detail,
        }


class ModuleWatchdog:
    """The watchdog of one device (see the module docstring). Every method takes the bus's
    lock itself; none may be called with it held."""

    def __init__(self, device: str, profile: str, spec: WatchdogSpec | None, bus: ModbusBus,
                 target: Target, timeout_s: float, log_once: OnceLog) -> None:
        self.device = device
        self.profile = profile
        self.spec = spec
        self.bus = bus
        self.target = target
        self.timeout_s = timeout_s
        self._log = log_once
        self.trigger_value = 0  # the last value written to the trigger register
        self.was_armed = False
        self.found_expired = False  # arm() found it run out (a previous run's stop)
        self.foreign_trigger = ""  # why another master feeds it (see _foreign_trigger)
        self._unconfirmed: int | None = None  # a failed feed's value (see _foreign_trigger)
        self.status: WatchdogStatus | None = None

    @property
    def settable(self) -> bool:
        return self.spec is not None and self.spec.settable

    @property
    def vendor_note(self) -> str:
        if self.spec is None:
            return "this module has no communication watchdog"
        return self.spec.note

    # ---------------------------------------------------------------- arming
    def arm(self, timeout_s: float | None = None) -> WatchdogReport:
        """Set, start and confirm the watchdog (see the module docstring)."""
        spec = self.spec
        if spec is None or not spec.settable:
            return WatchdogReport(self.device, self.profile, "manual", self.vendor_note)
        assert spec.timeout_address is not None and spec.timeout_unit_s is not None
        if timeout_s is not None:
            self.timeout_s = timeout_s
        # rounded down: the module never waits longer than watchdog_timeout_s (which config
        # check keeps <= max_on_s); one unit at the least
        units = min(max(1, math.floor(self.timeout_s / spec.timeout_unit_s + 1e-9)),
                    spec.timeout_max)
        self.foreign_trigger = ""
        with self.bus.lock:
            if not self.bus.connect(force=True):
                problem, already = f"bus {self.bus.name} not connected", False
            else:
                problem, already = self._arm_locked(spec, units)
        if problem:
            self._log.report(f"watchdog {self.device}", problem)
            self.was_armed = False
            return WatchdogReport(self.device, self.profile, "failed", problem)
        self._log.report(f"watchdog {self.device}", None)
        self.was_armed = True
        if already:
            detail = f"already running with timeout {units * spec.timeout_unit_s:g} s (read back)"
        else:
            detail = (f"timeout {units * spec.timeout_unit_s:g} s set and read back, started by "
                      f"the trigger register {spec.trigger_address}")
        if self.found_expired:
            detail = ("had run out after the last stop (expected), cleared, "
                      + detail)
            self.found_expired = False
        return WatchdogReport(self.device, self.profile, "armed", f"{detail}; {spec.note}")

    def _arm_locked(self, spec: WatchdogSpec, units: int) -> tuple[str, bool]:
        assert spec.timeout_address is not None
        status = self._read(spec.status_address)
        if isinstance(status, str):
            return status, False
        masks = [w for w in spec.after if w.address != spec.trigger_address]
        if status == spec.status_active_value and self._holds(spec.timeout_address, units) and all(
            self._holds(w.address, w.value) for w in masks
        ):
            # running with our time and mask (the box restarted within the time-out): a
            # running watchdog refuses a new time or mask; a new trigger value keeps it
            problem = self._trigger_locked(spec)
            return problem, True
        if status == spec.status_expired_value and spec.status_expired_value is not None:
            # run out since the box last fed it: what a stop leaves behind, not a fault
            self.found_expired = True
        if status not in (None, 0) and spec.clear is not None:
            c = spec.clear
            problem = self._write(c.address, c.value, verify=False)
            if problem:
                return f"{_label(c.what)}: {problem}", False
            after = self._read(spec.status_address)
            if isinstance(after, str):
                return after, False
            if after not in (None, 0):
                return (f"watchdog status register {spec.status_address} reads {after} after "
                        f"{_label(c.what)} (expected 0: stopped)"), False
        steps = [(w.address, w.value, w.verify, w.what) for w in spec.before]
        steps.append((spec.timeout_address, units, True, "watchdog time"))
        steps += [(w.address, w.value, w.verify, w.what) for w in spec.after]
        for address, value, verify, what in steps:
            problem = self._write(address, value, verify)
            if problem:
                return f"{_label(what)}: {problem}", False
        if spec.trigger_address is not None:
            problem = self._trigger_locked(spec)
            if problem:
                return problem, False
        order = ", then ".join(f"register {a}" for a, *_ in steps)
        if spec.trigger_address is not None:
            order += f", then the trigger register {spec.trigger_address}"
        got = self._read(spec.status_address)
        if isinstance(got, str):
            return got, False
        if got is not None and spec.status_active_value is not None and (
            got != spec.status_active_value
        ):
            return (f"watchdog status register {spec.status_address} reads {got}, expected "
                    f"{spec.status_active_value} (running) after writing {order}"), False
        return "", False

    def _trigger_locked(self, spec: WatchdogSpec) -> str:
        """Write a trigger value that is non-zero and differs from the register's."""
        address = spec.trigger_address
        if address is None:
            return ""
        held = self._read(address)
        if isinstance(held, str):
            return held
        if self.trigger_value == 0:
            # this process's first trigger: a random start, so that a second box on the
            # same module (which must not be) writes another sequence and each one sees
            # the other's values in the register
            value = _next_trigger(_RNG.randrange(0xFFFF))
        else:
            value = _next_trigger(max(self.trigger_value, held or 0))
        if value == held:
            value = _next_trigger(value)
        problem = self._write(address, value, verify=False)
        if problem:
            return f"trigger register {address}: {problem}"
        self.trigger_value = value
        self._unconfirmed = None
        return ""

    # ---------------------------------------------------------------- running
    def feed(self) -> str:
        """The box's own retrigger: the next trigger value (each poll). '' when taken."""
        spec = self.spec
        if spec is None or not spec.settable or spec.trigger_address is None or not self.was_armed:
            return ""
        value = _next_trigger(self.trigger_value)
        with self.bus.lock:
            if not self.bus.connect():
                return f"bus {self.bus.name} not connected"
            problem = self._write(spec.trigger_address, value, verify=False)
        if not problem:
            self.trigger_value = value
        self._unconfirmed = value if problem else None
        return problem

    def check(self, now: float) -> WatchdogStatus:
        """The watchdog's state now, put right where the manual allows: a run-out one is
        restarted, one found stopped after having been armed (the coupler restarted) is
        armed again. `now`: monotonic seconds, stamped on the status."""
        spec = self.spec
        if spec is None or not spec.settable:
            return self._set(now, "vendor_set",
                             f"set with the vendor's tool, not readable over Modbus: "
                             f"{self.vendor_note}")
        if not self.was_armed:
            return self._set(now, "not_armed", "arming failed or not tried")
        if spec.status_address is None:
            return self._set(now, "armed", "armed at start; the module has no status register")
        with self.bus.lock:
            if not self.bus.connect():
                return self._set(now, "unknown", f"bus {self.bus.name} not connected")
            got = self._read(spec.status_address)
        if isinstance(got, str):
            return self._set(now, "unknown", got)
        if got == spec.status_active_value:
            foreign = self._foreign_trigger(spec)
            if foreign:
                return self._set(now, "not_armed", foreign)
            return self._set(now, "armed", f"status register {spec.status_address} reads {got}")
        if spec.status_expired_value is not None and got == spec.status_expired_value:
            problem = self.recover()
            if not problem:
                return self._set(now, "armed", "had run out (the box was silent past its "
                                 "time); restarted")
            return self._set(now, "expired", f"run out and not restarted: {problem}")
        if got == 0:
            report = self.arm()
            if report.status == "armed":
                log.warning("device %s: its watchdog was found stopped (module restart?); "
                            "armed again", self.device)
                return self._set(now, "armed", "found stopped (module restart?); armed again")
            return self._set(now, "not_armed", f"found stopped; arming again: {report.detail}")
        return self._set(now, "unknown", f"status register {spec.status_address} reads {got}")

    def _foreign_trigger(self, spec: WatchdogSpec) -> str:
        """Why the running watchdog is not the box's alone, or ''. Between two feeds the
        trigger register holds the box's last value (or the one of a feed that failed:
        its reply may have been lost after the coupler took it); anything else (a second
        box, whose sequence starts elsewhere) was written by another master, whose writes
        would keep the watchdog alive after the box dies. Once seen it stays so until arm() runs again."""
        if self.foreign_trigger or spec.trigger_address is None:
            return self.foreign_trigger
        with self.bus.lock:
            held = self._read(spec.trigger_address)
        if isinstance(held, str) or held is None:
            return ""
        if self._unconfirmed is not None and held == self._unconfirmed:
            self.trigger_value = held  # a feed the coupler took whose reply was lost
        elif held != self.trigger_value:
            self.foreign_trigger = (
                f"another Modbus master writes the trigger register {spec.trigger_address} "
                f"(it reads {held}, the box wrote {self.trigger_value}): its writes keep the "
                "watchdog alive after the box dies; no other master may write to this module")
            log.error("device %s: %s", self.device, self.foreign_trigger)
        return self.foreign_trigger

    def recover(self) -> str:
        """Restart a watchdog that has run out (0x1007 = 1, then a new trigger value): the
        coupler then takes output writes again. '' when it reads back running."""
        spec = self.spec
        if spec is None or not spec.settable or spec.status_address is None:
            return "no watchdog that can be restarted over Modbus"
        with self.bus.lock:
            if not self.bus.connect(force=True):
                return f"bus {self.bus.name} not connected"
            got = self._read(spec.status_address)
            if isinstance(got, str):
                return got
            if got != spec.status_expired_value:
                return "" if got == spec.status_active_value else f"status reads {got}"
            if not self.was_armed and spec.clear is not None:
                # run out before this process armed it: the previous run's stop left it so
                # (expected). Stopped and cleared, so that the start's OFF goes through;
                # arm() then sets it afresh and says what it found.
                c = spec.clear
                problem = self._write(c.address, c.value, verify=False)
                after = self._read(spec.status_address)
                if problem or after not in (0, None):
                    return problem or f"status register {spec.status_address} reads {after}"
                self.found_expired = True
                log.debug("device %s: its watchdog had run out before this start; cleared",
                          self.device)
                return ""
            if spec.restart is not None:
                r = spec.restart
                self._write(r.address, r.value, verify=False)
            problem = self._trigger_locked(spec)
            after = self._read(spec.status_address)
        if isinstance(after, str):
            return after
        if after != spec.status_active_value:
            return problem or f"status register {spec.status_address} reads {after} after restart"
        log.warning("device %s: its watchdog had run out; restarted it", self.device)
        return ""

    def state(self) -> str:
        """'off', 'running', 'expired' or 'unknown: why', from the status register."""
        spec = self.spec
        if spec is None or spec.status_address is None:
            return "unknown: the profile has no watchdog status register"
        with self.bus.lock:
            if not self.bus.connect(force=True):
                return f"unknown: bus {self.bus.name} not connected"
            got = self._read(spec.status_address)
        if isinstance(got, str):
            return f"unknown: {got}"
        if got == spec.status_active_value:
            return "running"
        if spec.status_expired_value is not None and got == spec.status_expired_value:
            return "expired"
        if got == 0:
            return "off"
        return f"unknown: status register {spec.status_address} reads {got}"

    def stop(self) -> str:
        """Stop it and clear a run-out fault (WAGO 0x1008 = 0xAA55), as a commissioning
        check leaves it; '' when done, else why not."""
        spec = self.spec
        if spec is None or spec.clear is None:
            return f"profile {self.profile} says no way to stop its watchdog"
        with self.bus.lock:
            if not self.bus.connect(force=True):
                return f"bus {self.bus.name} not connected"
            c = spec.clear
            problem = self._write(c.address, c.value, c.verify)
        if not problem:
            self.was_armed = False
        return problem

    # ---------------------------------------------------------------- helpers
    def _set(self, now: float, state: WatchdogState, detail: str) -> WatchdogStatus:
        self.status = WatchdogStatus(self.device, self.profile, state, detail, now)
        return self.status

    def _read(self, address: int | None) -> int | None | str:
        """One holding register, None when there is no such register, or the problem."""
        if address is None:
            return None
        try:
            return self.bus.read(self.target, "holding_register", address, 1,
                                 yield_first=False)[0]
        except BusFailure as failure:
            return f"register {address}: {failure.detail}"

    def _holds(self, address: int, value: int) -> bool:
        return self._read(address) == value

    def _write(self, address: int, value: int, verify: bool) -> str:
        try:
            self.bus.write_register(self.target, address, value)
        except BusFailure as failure:
            return failure.detail
        if not verify:
            return ""
        got = self._read(address)
        if isinstance(got, str):
            return f"read-back of {got}"
        if got != value:
            return f"register {address} reads {got} after writing {value}"
        return ""


def vendor_setting(vendor: str) -> str:
    """What the user sets on a module whose watchdog only the vendor's tool sets."""
    if vendor == "Advantech":
        return ("in ADAM.NET: enable the host idle (communication WDT) timeout with a time <= "
                "[io.devices] watchdog_timeout_s, and set the channel's fail-safe value to OFF")
    if vendor == "Moxa":
        return ("in the ioLogik web console: enable the host connection watchdog with a "
                "timeout <= [io.devices] watchdog_timeout_s, and set the channel's safe mode "
                "to OFF")
    return "the module's communication watchdog, with its outputs' safe value OFF"


def watchdog_notes(io_config: IoConfig) -> list[str]:
    """For `config check`: each module that drives an output and whose watchdog the box
    cannot set, with what to set on it, and the rule about other masters."""
    notes = []
    for name, dev in io_config.devices.items():
        if dev.profile is None:
            continue
        outputs = [s for s, sig in io_config.signals.items()
                   if sig.device == name and _drives(io_config, sig)]
        if not outputs:
            continue
        profile = io_config.profile(dev.profile)
        wd = profile.watchdog
        if wd is not None and wd.settable:
            continue
        notes.append(
            f"[io.devices.{name}] ({profile.id}) drives {', '.join(outputs)}: its "
            f"communication watchdog is set with the vendor's tool, not over Modbus: set it "
            f"{vendor_setting(profile.vendor)} (watchdog_timeout_s = "
            f"{dev.watchdog_timeout_s:g}); `guidelube io verify` proves it by silence; no "
            "other Modbus master may poll this module (its traffic would keep the watchdog "
            "alive)"
        )
    return notes


def _drives(io_config: IoConfig, sig: object) -> bool:
    channel = getattr(sig, "channel", None)
    if channel is None:
        return getattr(sig, "function", None) == "coil"
    dev = io_config.devices[sig.device]  # type: ignore[attr-defined]
    assert dev.profile is not None
    group = sig.group  # type: ignore[attr-defined]
    return io_config.profile(dev.profile).resolve(group, channel, None).writable


def _next_trigger(value: int) -> int:
    """The next trigger value: non-zero, different from `value`, 16-bit."""
    return value % 0xFFFF + 1


def _label(what: str) -> str:
    return what.split(":")[0]
