"""The WAGO 750-352 / 750-341 coupler's Modbus watchdog, emulated from its manual's table.

The addresses and behaviour come from `manuals.WAGO_750_352` (the manual's words), never
from the device profile the box reads, so a profile that arms the watchdog another way than
the manual says fails here as it would on the coupler:

- the time (0x1000, 100 ms per digit) and the function code mask (0x1001; bit n-1 =
  function code n; 0xFFFF at power-up) are not writable while it runs or has run out;
- it starts only when the trigger register (0x1003) is changed to a non-zero value, with a
  non-zero time; each later value must differ from the one before to retrigger it, and
  such a write also resets a run-out fault ("writing process data is possible again");
- every request of a function code in the mask retriggers a running watchdog;
- when the time passes without a trigger it has run out: the outputs go to 0, and every
  request but those to the watchdog registers (0x1000-0x1008) is answered with exception
  0x0004 (slave device failure), until it is restarted (0x1007 = 1, which restarts only
  one that has run out), retriggered by a new trigger value, or stopped (0x1008 = 0xAA55 or
  0x55AA, or 0xAAAA then 0x5555 to 0x1005), which also resets the fault;
- WD_RUNNING (0x1006) reads 0 not active, 1 active, 2 exhausted.
"""

from __future__ import annotations

from guidelube_tools.sim.manuals import (
    WAGO_RUNNING,
    WAGO_STOP_SIMPLE_VALUES,
    WAGO_TIME_UNIT_S,
    wago_register,
)

WD_TIME = wago_register("WD_TIME")
WD_FCM_1_16 = wago_register("WD_FCM_1_16")
WD_FCM_17_32 = wago_register("WD_FCM_17_32")
WD_TRIGGER = wago_register("WD_TRIGGER")
WD_AC_TRG_TIME = wago_register("WD_AC_TRG_TIME")
WD_AC_STOP_MASK = wago_register("WD_AC_STOP_MASK")
WD_RUNNING = wago_register("WD_RUNNING")
WD_RESTART = wago_register("WD_RESTART")
WD_AC_STOP_SIMPLE = wago_register("WD_AC_STOP_SIMPLE")
REGISTERS = range(WD_TIME, WD_AC_STOP_SIMPLE + 1)


class WagoWatchdog:
    """One coupler's watchdog (see the module docstring). Times are the simulator clock's."""

    OFF, RUNNING, EXPIRED = (WAGO_RUNNING["not active"], WAGO_RUNNING["active"],
                             WAGO_RUNNING["exhausted"])

    def __init__(self) -> None:
        self.units = 0
        self.mask = 0xFFFF
        self.mask_17_32 = 0xFFFF
        self.trigger = 0
        self.state = self.OFF
        self.deadline: float | None = None
        self.trips = 0
        self.starts = 0
        self._stop_mask_armed = False

    @property
    def timeout_s(self) -> float:
        return self.units * WAGO_TIME_UNIT_S

    @property
    def armed(self) -> bool:
        return self.state == self.RUNNING

    @property
    def expired(self) -> bool:
        return self.state == self.EXPIRED

    def _start(self, now: float) -> None:
        if self.state != self.RUNNING:
            self.starts += 1
        self.state = self.RUNNING
        self.deadline = now + self.timeout_s

    def _stop(self) -> None:
        self.state = self.OFF
        self.deadline = None

    def tick(self, now: float) -> bool:
        """Run out if the time has passed; True when it ran out just now."""
        if self.state == self.RUNNING and self.deadline is not None and now > self.deadline:
            self.state = self.EXPIRED
            self.deadline = None
            self.trips += 1
            return True
        return False

    @staticmethod
    def is_watchdog_register(address: int, count: int = 1) -> bool:
        return address in REGISTERS and address + count - 1 in REGISTERS

    def refuses(self, table: str, address: int, count: int) -> bool:
        """A run-out coupler answers exception 4 to everything but its watchdog registers
        (holding registers 0x1000-0x1008)."""
        if self.state != self.EXPIRED:
            return False
        return not (table == "h" and self.is_watchdog_register(address, count))

    def on_request(self, func_code: int, now: float) -> None:
        """A request of a function code in the mask retriggers a running watchdog."""
        if self.state == self.RUNNING and 1 <= func_code <= 16 and self.mask >> (func_code - 1) & 1:
            self.deadline = now + self.timeout_s

    def on_write(self, address: int, value: int, now: float) -> bool:
        """A write to a watchdog register; False when the coupler refuses it."""
        if address in (WD_TIME, WD_FCM_1_16, WD_FCM_17_32):
            if self.state != self.OFF:
                return False  # not writable while it runs or has run out
            if address == WD_TIME:
                self.units = value
            elif address == WD_FCM_1_16:
                self.mask = value
            else:
                self.mask_17_32 = value
            return True
        if address == WD_TRIGGER:
            changed = value != 0 and value != self.trigger
            self.trigger = value
            if changed and self.units > 0:
                self._start(now)  # starts, retriggers, or resets a run-out fault
            return True
        if address == WD_RESTART:
            if value == 1 and self.state != self.OFF and self.units > 0:
                self._start(now)
            return True
        if address == WD_AC_STOP_SIMPLE:
            if value in WAGO_STOP_SIMPLE_VALUES:
                self._stop()
            return True
        if address == WD_AC_STOP_MASK:
            if value == 0xAAAA:
                self._stop_mask_armed = True
            elif value == 0x5555 and self._stop_mask_armed:
                self._stop()
                self._stop_mask_armed = False
            else:
                self._stop_mask_armed = False
            return True
        return address in REGISTERS

    def registers(self) -> dict[int, int]:
        """The watchdog's registers as a read shows them."""
        return {
            WD_TIME: self.units,
            WD_FCM_1_16: self.mask,
            WD_FCM_17_32: self.mask_17_32,
            WD_TRIGGER: self.trigger,
            WD_AC_TRG_TIME: 0xFFFF,
            WD_AC_STOP_MASK: 0,
            WD_RUNNING: self.state,
            WD_RESTART: 0,
            WD_AC_STOP_SIMPLE: 0,
        }
