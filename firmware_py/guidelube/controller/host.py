"""Parts of the Controller's own surface, kept beside it so that the facade stays small
(loop.py): the safety checks each tick runs (controller/safety.py's rules applied to the
tick's signals), the host API the supervisors call (supervisors.SupervisorHost), and the
reporting to the MQTT link (state and telemetry, built by controller/reporting.py).

Each is a mixin of `Controller` and reads the controller's own parts (store, io, clock,
cycle, relay, link); none holds state of its own."""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import replace
from typing import TYPE_CHECKING, Any

from guidelube import __version__
from guidelube.controller import reporting
from guidelube.controller.safety import (
    SENSOR_CURRENT,
    WATCHDOG_ALARM,
    PhaseLedger,
    judge_currents,
    judge_delivery,
    judge_watchdogs,
    unjudged_restored,
)
from guidelube.core.control_law import oil_ml
from guidelube.core.cycle import CycleState, Phase, Transition
from guidelube.signals import SignalView
from guidelube.state import local_day, reservoir_forecast

if TYPE_CHECKING:
    Base = Any
else:
    Base = object

log = logging.getLogger("guidelube.controller.loop")


class SafetyChecks(Base):
    """The safety rules each tick applies (docs/controller.md, Safety rules)."""

    _restored_alarms: set[str]  # the controller's: alarms active before the restart
    _ledger_at: PhaseLedger | None  # the controller's: the pump phase's delivery ledger
    # a phase over whose OFF has not read back: recorded when it does (its transition, the
    # state between two cycles of one tick); None: none
    _ending: tuple[Transition, CycleState | None] | None = None

    # -- oil is what the relay did -------------------------------------------------------
    def phase_delivered_s(self, cycle: CycleState) -> float | None:
        """The relay's confirmed ON seconds so far in `cycle`'s pump phase (None: not
        pumping, or not a phase this process keeps the ledger of)."""
        led = self._ledger_at
        if led is None or led.cycle_no != cycle.cycle_no:
            return None
        if cycle.phase is not Phase.PUMPING and self._ending is None:
            return None
        return led.delivered(self.relay.delivered_s())

    def _stored_delivery(self) -> tuple[int, float] | None:
        """The pump phase whose ON time is stored with the state: the one pumping, or the
        one whose OFF does not read back (its record waits for it: a restart must record
        what the relay did, not close it with no oil)."""
        led = self._ledger_at
        if led is None:
            return None
        if self.cycle.pump_on and led.cycle_no == self.cycle.state.cycle_no:
            return led.cycle_no, led.delivered(self.relay.delivered_s())
        if self._ending is not None and self._ending[0].cycle_no == led.cycle_no:
            return led.cycle_no, led.delivered(self.relay.delivered_s())
        return None

    def _save_delivery(self) -> None:
        """At every poll of a pump phase in which the relay's confirmed ON time grew, it is
        stored with the cycle state (one commit), so that a restart in the phase records
        what the relay did before it (up to its last poll), not the plan. Not while storage
        fails (the kept writes would grow by one a poll)."""
        led = self._ledger_at
        if (led is None or self._stored_delivery() is None or self.store.write_error is not None
                or not led.save_due(self.relay.delivered_s())):
            return
        led.saved_s = led.delivered(self.relay.delivered_s())
        self.save_state()

    def phase_deadline(self) -> float | None:
        """The soonest supervisor deadline in this pump phase (monotonic), or None."""
        if not self.cycle.pump_on:
            return None
        due = [d for rule in self.supervisors.rules if (d := rule.deadline()) is not None]
        return min(due) if due else None

    def _end_or_wait(self, t: Transition, now: float, between: CycleState | None) -> None:
        """Oil is what the relay did, also after the phase: a phase whose OFF does not read
        back (a welded relay, a module that acknowledges OFF and does not apply it) is
        recorded once it does, with its ON time until then, not at its OFF request."""
        if self.relay.is_on and not self.cycle.pump_on:
            self._flush_ending(now, force=True)  # one at a time
            self._ending = (t, between)
            return
        self._end_cycle(self._delivered(t, now), now, between)

    def _flush_ending(self, now: float, *, force: bool = False) -> None:
        """Record the phase that waited for its OFF: once the OFF reads back, or `force`
        (the next phase starts, the box stops) with what the relay did so far."""
        if self._ending is None or (self.relay.is_on and not force):
            return
        (t, between), self._ending = self._ending, None
        t = replace(t, at=max(t.at, self.clock.monotonic()))
        self._end_cycle(self._delivered(t, now), now, between)

    def _stop_phase(self) -> None:
        """The shutdown path's step after the relay is OFF: a pump phase the stop cut (a
        signal, a crash) ends now, aborted with the relay's confirmed ON time against its
        plan (judge_delivery: the pause after it shortened), its record and event/lube
        stored before the box exits; a phase waiting for its OFF is recorded as it is."""
        now, mono = self.clock.time(), self.clock.monotonic()
        why = f"stopped ({self.shutdown.reason or 'exit'}) in the pump phase"
        cut = [replace(t, kind="cycle_aborted", on_s=t.decision.pri_s)
               for t in self.cycle.stop_pumping(mono, why) if t.decision is not None]
        if cut:
            self._apply(cut, now)
        self._flush_ending(now, force=True)

    def _delivered(self, t: Transition, now: float) -> Transition:
        """Oil is what the relay did (controller/safety.py): the phase's ON time and oil
        are the relay guard's confirmed ON time in it (also what an earlier process stored
        of a phase a restart cut in two), never the cycle's count or the plan; less than
        the plan by more than a poll is recorded `aborted` with the true figure, alarmed,
        and the pause after it shortened. A phase without a ledger (resumed from a state
        that did not store its delivery) keeps the cycle's count."""
        led = self._ledger_at
        if led is None or led.cycle_no != t.cycle_no or t.decision is None:
            return t
        delivered = led.delivered(self.relay.delivered_s())
        v = judge_delivery(t.on_s, delivered, pause_s=t.decision.pause_s,
                           min_off_s=self.cfg.pump.min_off_s,
                           tolerance_s=led.tolerance_s(self.cfg.controller.poll_period_s))
        out = replace(t, on_s=v.on_s, oil_ml=oil_ml(v.on_s, self.cfg.control.pump_flow_ml_min))
        if v.alarm is None:
            return out
        self.store.raise_alarm(v.alarm, v.message, now)
        self.cycle.shorten_pause(v.pause_s)
        return replace(out, kind="cycle_aborted", detail=t.detail or v.message)

    def _evidence_of_work(self, view: SignalView, now: float) -> SignalView:
        """Evidence of work beats evidence of rest (controller/safety.py): a feed-axis
        current at zero while the spindle or the other axis works is a dead clamp, alarmed
        as `sensor_current` at this poll; its value is then unknown for every part that
        reads it (motion unknown: the timer; the decision falls back)."""
        sig, sup = self.sig, self.cfg.supervision
        roles = {"z_current": sig.z_current, "x_current": sig.x_current,
                 "spindle_current": sig.spindle_current}
        verdict = judge_currents(
            {role: view.value(name) for role, name in roles.items() if name},
            dead_a=sup.dead_current_a, feed_work_a=self.cfg.cutting.motion_current_a,
            spindle_work_a=sup.spindle_work_a)
        if not verdict.dead:
            self.store.clear_alarm(SENSOR_CURRENT, now)
            return view
        self.store.raise_alarm(SENSOR_CURRENT, verdict.message, now)
        values, problems = dict(view.values), dict(view.problems)
        for role, why in verdict.dead.items():
            values[roles[role]] = None
            problems[roles[role]] = why
        return replace(view, values=values, problems=problems)

    def _judge_restored(self, now: float) -> None:
        if not self._restored_alarms or self.ticks < self._judge_restored_after:
            return
        for code in sorted(unjudged_restored(self._restored_alarms, self.store.asserted)):
            if self.store.clear_alarm(code, now):
                log.info("alarm %s (active before the restart) cleared: its cause is gone",
                         code)
        self._restored_alarms = set()

    def _check_watchdogs(self, now: float) -> None:
        """The last line holds: every poll, each module watchdog the box arms is judged
        from the adapter's check of it (the adapter re-arms one a module restart
        stopped); alarmed while any is not armed."""
        statuses = getattr(self.io, "watchdog_status", None)
        if statuses is None:
            return
        problem = judge_watchdogs(statuses())
        if problem is None:
            self.store.clear_alarm(WATCHDOG_ALARM, now)
        else:
            self.store.raise_alarm(WATCHDOG_ALARM, problem, now)


class SupervisorHost(Base):
    """What supervisors may do (supervisors.SupervisorHost)."""

    _fault_causes: set[str]  # the controller's: the supervisors whose faults hold the cycle

    def alarm(self, code: str, message: str, details: dict[str, Any] | None = None) -> bool:
        return self.store.raise_alarm(code, message, self.clock.time(), details)

    def clear(self, code: str) -> bool:
        return self.store.clear_alarm(code, self.clock.time())

    def fault(self, cause: str, reason: str) -> None:
        self._fault(self.clock.time(), cause, reason)

    def release(self, cause: str) -> None:
        """`cause`'s fault is over: the cycle leaves its fault when no other rule's holds
        it (a low level refilled does not release a stuck relay's latch)."""
        if cause in self._fault_causes:
            self._fault_causes.discard(cause)
            if not self._fault_causes:
                self._apply(self.cycle.clear_fault(self.clock.monotonic()), self.clock.time())

    def force_relay_off(self, why: str) -> None:
        self.relay.force_off(why)

    def reservoir_refilled(self) -> None:
        self.store.reservoir_refilled(self.clock.time())

    def defer(self, action: Callable[[], None]) -> None:
        if self._applying:
            self._deferred.append(action)
        else:
            action()


class Reporting(Base):
    """The retained state and the telemetry, handed to the MQTT link."""

    def publish_state(self) -> None:
        self._publish_state("online")

    def _publish_state(self, online: str) -> None:
        if self.link is not None:
            self.publisher.state(self.link, self.state_doc())

    def state_doc(self) -> dict[str, Any]:
        """What `state` says besides online/offline (guidelube.mqtt.payloads.StatePayload)."""
        today = local_day(self.clock.time())
        counters = self.store.counters(day_keys=[today])
        models = reporting.model_versions(
            self.models.versions(),
            self.model_rollout.rollout.versions() if self.model_rollout is not None else {})
        return reporting.state_doc(
            software=__version__, mode=self.mode, fallback=bool(self.trust.fallback_reason),
            models=models, alarms=sorted(self.store.active_codes()),
            today=counters.get("day", {}).get(today, {}),
            total=counters.get("total", {}).get("all", {}),
            forecast=reservoir_forecast(self.store, self.clock.time(),
                                        self.cfg.pump.reservoir_low_ml),
            reservoir_low=bool(self.low_level.low),
            shadow=self.store.shadow_summary(self.clock.time()))

    def _telemetry(self, now: float) -> None:
        if self.link is None or not self.publisher.telemetry_due(self.clock.monotonic()):
            return
        try:
            self.link.publish_telemetry(reporting.telemetry(
                now=now, signals={name: self.signals.value(name) for name in self.readings},
                mode=self.mode, fallback=bool(self.trust.fallback_reason),
                phase=self.cycle.state.phase.value, cutting=self.cutting.cutting,
                view=self.view,
                units={name: sig.unit for name, sig in self.cfg.io.signals.items()}))
            self._publish_state("online")  # whatever changed since (alarms, models)
        except Exception as exc:  # telemetry may be lost; control must not stop for it
            log.warning("telemetry not published: %s", exc)
