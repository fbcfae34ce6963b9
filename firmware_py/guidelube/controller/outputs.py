"""The controller's outputs, each owning its state: the pump (`PumpDriver`: the relay
guard, the write with read-back, the relay's own alarms) and the alarm output
(`AlarmOutput`: the coil that is ON while any alarm is active).

The cycle decides whether the pump should run; these parts only carry that out on the
I/O module and say, through the alarm store, when the module does not do as asked.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Mapping
from typing import Any, Protocol

from guidelube.clock import Clock
from guidelube.controller.api import Link
from guidelube.controller.relay import RelayGuard, RelayReadOther
from guidelube.signals import Quality, Reading, SignalView, reads_as

log = logging.getLogger(__name__)


class MachineIO(Protocol):
    """What the loop needs of the Modbus adapter (guidelube.io.ModbusIO)."""

    def read_all(self, *, force: bool = False) -> Mapping[str, Reading]: ...
    def write_coil(self, name: str, on: bool) -> Reading: ...
    def close(self) -> None: ...


class Alarms(Protocol):
    """Where an output raises and clears its alarms (guidelube.state.StateStore)."""

    def raise_alarm(self, code: str, message: str, at: float,
                    details: dict[str, Any] | None = None) -> bool: ...
    def clear_alarm(self, code: str, at: float) -> bool: ...


class PumpDriver:
    """The pump relay: owns its `RelayGuard` (safe state OFF, max ON, min OFF) and the
    alarms of the relay itself (`relay_unconfirmed`, `pump_relay_dropped`)."""

    def __init__(self, io: MachineIO, signal: str, clock: Clock, *, max_on_s: float,
                 min_off_s: float, max_unseen_s: float | None = None) -> None:
        self.io = io
        self.signal = signal
        self.relay = RelayGuard(self.write, clock, max_on_s=max_on_s, min_off_s=min_off_s,
                                max_unseen_s=max_unseen_s)

    def write(self, on: bool) -> bool:
        """The guard's writer: True when the module reads back what was written."""
        r = self.io.write_coil(self.signal, on)
        if not reads_as(r, on):
            # the guard keeps this as the relay's problem (status, alarm text); a read-back
            # of the other state is evidence of it (the adapter keeps it as the coil's read)
            last = getattr(self.io, "last", None)
            seen = last([self.signal]).get(self.signal) if last is not None else r
            other = reads_as(r, not on) or reads_as(seen, not on)
            raise (RelayReadOther if other else OSError)(
                f"{r.quality.value}: {r.detail or 'no detail'}")
        return True

    def request(self, want: bool) -> tuple[bool, bool]:
        """Ask the guard for `want`: (the relay is ON, the guard cut a wanted ON at
        max_on_s)."""
        on = self.relay.request(want)
        return on, want and not on and self.relay.status.tripped

    def observe(self, view: SignalView) -> None:
        """A poll's read-back of the relay, taken after the current ON was written, to the
        guard's delivery ledger (RelayGuard.observed) before the cycle may end the phase:
        read OFF, or not readable (a module whose watchdog ran out while the loop stalled
        answers with an exception), the period ends at the last poll that read it ON."""
        st = self.relay.status
        seen = view.reading(self.signal)
        if seen is None or st.on_since is None:
            return
        if seen.mono is None or seen.mono <= st.on_since:
            return
        if seen.quality is Quality.good:
            self.relay.observed(bool(seen.value), seen.mono)
        else:
            self.relay.observed(None, seen.mono)

    def supervise(self, want: bool, on: bool, view: SignalView, alarms: Alarms,
                  now: float) -> None:
        """After a request: a relay dropped during a pump phase is written again, and a
        relay whose last write did not read back is alarmed."""
        if want and on:
            self._held(view, alarms, now)
        self._confirmed(alarms, now)

    def _held(self, view: SignalView, alarms: Alarms, now: float) -> None:
        """During a pump phase, a poll that reads the pump relay OFF after its ON read back
        means the module dropped it (its watchdog, a reset): the guideway would go dry
        while the record counts the oil. Written ON again, within the same max_on_s count,
        and alarmed until a poll reads it ON again."""
        st = self.relay.status
        seen = view.reading(self.signal)
        if seen is None or seen.quality is not Quality.good or st.on_since is None:
            return
        if seen.mono is None or seen.mono <= st.on_since:
            return  # read before this ON was written: says nothing of it
        # the delivery ledger ends a period the module dropped at the last ON read
        self.relay.observed(bool(seen.value), seen.mono)
        if bool(seen.value):
            alarms.clear_alarm("pump_relay_dropped", now)
            return
        if not st.confirmed:
            return  # the guard is writing it again anyway (relay_unconfirmed)
        ok = self.relay.reassert_on()
        alarms.raise_alarm(
            "pump_relay_dropped",
            "pump relay read OFF during a pump phase (module watchdog or reset?): "
            + ("written ON again" if ok else "ON written again, not read back"), now)

    def _confirmed(self, alarms: Alarms, now: float) -> None:
        """A relay whose last write did not read back is an alarm (unknown is never safe):
        an OFF not confirmed may leave the pump running, an ON not confirmed may leave the
        guideway dry."""
        st = self.relay.status
        # the last line holds: while an OFF does not read back the box is not in control
        # of the relay, and it stops feeding that module's watchdog so that the module
        # drops it (an adapter without module watchdogs has nothing to stop)
        hold = getattr(self.io, "hold_watchdog_feed", None)
        if hold is not None:
            hold(self.signal, st.off_unconfirmed_s is not None)
        if st.confirmed:
            alarms.clear_alarm("relay_unconfirmed", now)
            return
        if st.off_unconfirmed_s is not None:
            what = "pump relay OFF not read back (retried until it is; ON refused meanwhile)"
        else:
            what = "pump relay ON not read back"
        alarms.raise_alarm("relay_unconfirmed",
                           what + (f": {st.problem}" if st.problem else ""), now)


class AlarmOutput:
    """The alarm output coil: ON while any alarm is active. Owns what it last wrote and
    the last write's problem (logged once until it changes or clears)."""

    def __init__(self, io: MachineIO, signal: str, pump_relay: str) -> None:
        self.io = io
        self.signal = signal
        self.pump_relay = pump_relay
        self.written: bool | None = None  # what was last written and read back
        self.problem = ""

    def update(self, want: bool, view: SignalView) -> None:
        """Checked every poll and written unless this poll read it as wanted: the I/O
        module's watchdog resets its outputs when the bus goes quiet, and a cached wish
        would never put it back. It is never the pump relay (config check refuses that;
        this refuses it again at run time: only the relay guard switches the pump)."""
        name = self.signal
        if not name:
            return
        if name == self.pump_relay:
            if self.written is not False:
                log.error("alarm_output %r is the pump relay: not driven (the pump is "
                          "switched only by its guard)", name)
                self.written = False
            return
        if self.written == want and reads_as(view.reading(name), want):
            return  # read as wanted this poll: no write needed
        try:
            r = self.io.write_coil(name, want)
            ok = reads_as(r, want)
            detail = "" if ok else f"{r.quality.value} {r.detail}".strip()
        except Exception as exc:
            ok, detail = False, str(exc)
        if ok and self.problem:
            log.warning("alarm output %s: written and read back again", name)
        elif not ok and detail != self.problem:
            log.error("alarm output %s %s not written: %s", name, "ON" if want else "OFF",
                      detail)
        self.problem = "" if ok else detail
        self.written = want if ok else None


class Publisher:
    """The reports' way out to the link: owns the retained state last sent (sent again
    only when it changed) and when telemetry was last sent (once per period); the
    controller builds both (controller/reporting.py)."""

    def __init__(self, telemetry_period_s: float) -> None:
        self.telemetry_period_s = telemetry_period_s
        self.last_state_doc: dict[str, Any] | None = None
        self.last_telemetry = -math.inf  # monotonic

    def state(self, link: Link, doc: dict[str, Any]) -> None:
        """The retained state: sent when it changed (mode, alarms, models, oil counters,
        reservoir), checked after every cycle and every telemetry period."""
        if doc == self.last_state_doc:
            return
        self.last_state_doc = doc
        link.publish_state(doc)

    def telemetry_due(self, mono: float) -> bool:
        """A telemetry period has passed (and it counts as sent from now)."""
        if mono - self.last_telemetry < self.telemetry_period_s:
            return False
        self.last_telemetry = mono
        return True
