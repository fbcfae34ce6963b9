"""The lubrication cycle as a pure, time-driven state machine.

    idle --tick--> pumping --(PRI elapsed)--> pausing --(pause elapsed)--> idle -> ...
      any --fault(reason)--> fault --clear_fault--> idle

The decision is taken once, at the start of each cycle. In ordinary-mode fallback (an
explicit part of the state, with its reason) the cycle uses the maker's timer instead of
asking for a decision.

Time is passed in, and it is *monotonic* time (the injected clock's `monotonic()`): every
duration here (the pump phase, the pause) is measured on it, never on the wall clock, which a
box without a real-time clock has stepped by NTP at any moment (docs/controller.md, "Time").
`since`, `until` and a transition's `at` are monotonic readings; the controller turns them
into wall stamps for its records. The state serialises as time *remaining* (and elapsed), not
as deadlines: `to_dict(now)` and `from_dict(data, now, elapsed_since_save)`, where the caller
says how much monotonic time passed since the save (known on the same boot; None when it is
not, after a reboot). A restart resumes the remaining pump time or pause: it never starts a
cycle over and never pumps twice.

A pump phase never lasts longer than the largest interval the configuration allows: a
decision asking for more is clamped here, and the relay guard enforces the same bound again
independently of this code.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from enum import StrEnum
from typing import Any, Literal

from guidelube.config.control import ControlConfig
from guidelube.core.control_law import Decision, oil_ml, ordinary_decision


class Phase(StrEnum):
    IDLE = "idle"
    PUMPING = "pumping"
    PAUSING = "pausing"
    FAULT = "fault"


TransitionKind = Literal[
    "cycle_started", "cycle_completed", "cycle_aborted", "fault", "fault_cleared"
]


@dataclass(frozen=True)
class CycleState:
    phase: Phase = Phase.IDLE
    since: float | None = None  # monotonic: when the phase began
    until: float | None = None  # monotonic: when the pumping or pausing phase ends
    cycle_no: int = 0  # cycles started so far
    decision: Decision | None = None  # the current (or last) cycle's decision
    fallback_reason: str | None = None  # ordinary-mode fallback while set
    fault_reason: str | None = None

    def to_dict(self, now: float) -> dict[str, Any]:
        """The state as of monotonic `now`: elapsed and remaining seconds, no deadlines."""
        return {
            "phase": self.phase.value,
            "elapsed_s": None if self.since is None else max(0.0, now - self.since),
            "remaining_s": None if self.until is None else max(0.0, self.until - now),
            "cycle_no": self.cycle_no,
            "decision": self.decision.to_dict() if self.decision else None,
            "fallback_reason": self.fallback_reason,
            "fault_reason": self.fault_reason,
        }

    @classmethod
    def from_dict(
        cls, data: dict[str, Any], now: float, elapsed_since_save: float | None
    ) -> CycleState:
        """A state saved by `to_dict`, placed on the monotonic timeline at `now`.

        `elapsed_since_save`: monotonic seconds since the save, or None when unknown (another
        boot: the monotonic clock restarted and the wall clock cannot be trusted). Then a
        pump phase resumes for what was left of it (the guideway gets at least its dose; the
        record already counts it) and a pause is over (lubricate now rather than risk a dry
        guideway for an unknown time). The remaining time is clamped to the phase's own
        length, so a damaged file cannot stretch a phase."""
        decision_data = data.get("decision")
        decision = Decision.from_dict(decision_data) if decision_data else None
        phase = Phase(data["phase"])
        gone = max(0.0, elapsed_since_save) if elapsed_since_save is not None else None
        remaining = _seconds(data.get("remaining_s"))
        elapsed = _seconds(data.get("elapsed_s")) or 0.0
        since: float | None = now - elapsed - (gone or 0.0)
        until: float | None = None
        if phase in (Phase.PUMPING, Phase.PAUSING):
            if decision is None:
                raise ValueError(f"{phase.value} without a decision")
            length = decision.pri_s if phase is Phase.PUMPING else decision.pause_s
            left = min(length, remaining if remaining is not None else length)
            if gone is None and phase is Phase.PAUSING:
                left = 0.0  # how long the box was down is unknown: the pause is over
            until = now + left - (gone or 0.0)
            since = until - length
        return cls(
            phase=phase,
            since=since,
            until=until,
            cycle_no=int(data.get("cycle_no", 0)),
            decision=decision,
            fallback_reason=data.get("fallback_reason"),
            fault_reason=data.get("fault_reason"),
        )


def _seconds(v: Any) -> float | None:
    if v is None:
        return None
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
        raise ValueError(f"stored duration {v!r} is not a number of seconds")
    return max(0.0, float(v))


def upgrade_wall_deadlines(data: dict[str, Any], wall_now: float) -> dict[str, Any]:
    """A state saved by a guidelube that stored wall-clock deadlines (`since`/`until` as
    epoch seconds, state format 1) as elapsed/remaining seconds, read once at the upgrade.
    The wall clock is all that version left; from_dict clamps the result to the phase."""
    out = {k: v for k, v in data.items() if k not in ("since", "until")}
    since, until = data.get("since"), data.get("until")
    out["elapsed_s"] = max(0.0, wall_now - since) if isinstance(since, int | float) else None
    out["remaining_s"] = max(0.0, until - wall_now) if isinstance(until, int | float) else None
    return out


@dataclass(frozen=True)
class Transition:
    kind: TransitionKind
    at: float  # monotonic
    cycle_no: int
    decision: Decision | None = None
    on_s: float = 0.0  # pump ON time of a completed or aborted cycle
    oil_ml: float = 0.0
    detail: str = ""


class LubricationCycle:
    def __init__(self, control: ControlConfig, state: CycleState | None = None) -> None:
        self.control = control
        self._state = state or CycleState()

    @property
    def state(self) -> CycleState:
        return self._state

    @property
    def pump_on(self) -> bool:
        return self._state.phase is Phase.PUMPING

    @property
    def due(self) -> bool:
        """A cycle may start now (idle): `start` it with a decision, or ask again later."""
        return self._state.phase is Phase.IDLE

    @property
    def wants_decision(self) -> bool:
        """Due, and not in ordinary-mode fallback (which runs the maker's timer without
        asking for a decision)."""
        return self.due and not self._state.fallback_reason

    def next_event_at(self) -> float | None:
        """When the state will next change by itself (for a simulated clock to jump to)."""
        return self._state.until if self._state.phase in (Phase.PUMPING, Phase.PAUSING) else None

    # -- time ---------------------------------------------------------------------------
    def advance(self, now: float) -> list[Transition]:
        """Let time pass: a pump phase whose time is up completes, a pause whose time is up
        ends (the cycle is then `due`)."""
        out: list[Transition] = []
        s = self._state
        if s.phase is Phase.PUMPING and s.until is not None and now >= s.until:
            assert s.decision is not None and s.since is not None
            on_s = s.until - s.since
            out.append(self._ended("cycle_completed", s.until, on_s))
            # the pause runs from the planned end, so a late tick does not stretch the cycle
            s = self._state = replace(
                s, phase=Phase.PAUSING, since=s.until, until=s.until + s.decision.pause_s
            )
        if s.phase is Phase.PAUSING and s.until is not None and now >= s.until:
            self._state = replace(s, phase=Phase.IDLE, since=s.until, until=None)
        return out

    def start(self, now: float, decision: Decision | None, *,
              manual: bool = False) -> Transition | None:
        """Start the next cycle with `decision` when one is due; None when none starts
        (not due, or no decision: an idle machine, asked again at the next tick).

        In ordinary-mode fallback the maker's timer is used whatever `decision` says,
        unless `manual`: an operator's bounded manual cycle (lube-now), taken even in
        fallback and bounded by the caller (the pump's max_on_s), not the PRI."""
        s = self._state
        if s.phase is not Phase.IDLE:
            return None
        if s.fallback_reason and not manual:
            decision = ordinary_decision(self.control)
        if decision is None:
            return None
        if not manual:
            decision = self._bounded(decision)
        self._state = replace(
            s,
            phase=Phase.PUMPING,
            since=now,
            until=now + decision.pri_s,
            cycle_no=s.cycle_no + 1,
            decision=decision,
        )
        return Transition("cycle_started", now, s.cycle_no + 1, decision)

    def _bounded(self, decision: Decision) -> Decision:
        limit = self.control.max_pri_s
        if decision.pri_s <= limit:
            return decision
        return replace(
            decision, pri_s=limit, oil_ml=oil_ml(limit, self.control.pump_flow_ml_min)
        )

    def _ended(self, kind: TransitionKind, at: float, on_s: float, detail: str = "") -> Transition:
        s = self._state
        on_s = max(0.0, on_s)
        return Transition(
            kind,
            at,
            s.cycle_no,
            s.decision,
            on_s=on_s,
            oil_ml=oil_ml(on_s, self.control.pump_flow_ml_min),
            detail=detail,
        )

    # -- faults and fallback ------------------------------------------------------------
    def fault(self, now: float, reason: str) -> list[Transition]:
        """Pump off at once; a cycle in progress ends with the oil actually delivered."""
        out: list[Transition] = []
        s = self._state
        if s.phase is Phase.FAULT:
            return out
        if s.phase is Phase.PUMPING and s.since is not None:
            out.append(self._ended("cycle_aborted", now, min(now, s.until or now) - s.since,
                                   reason))
        self._state = replace(s, phase=Phase.FAULT, since=now, until=None, fault_reason=reason)
        out.append(Transition("fault", now, s.cycle_no, detail=reason))
        return out

    def clear_fault(self, now: float) -> list[Transition]:
        """Back to idle: the next tick starts a cycle (the guideway may have gone without)."""
        s = self._state
        if s.phase is not Phase.FAULT:
            return []
        self._state = replace(s, phase=Phase.IDLE, since=now, until=None, fault_reason=None)
        return [Transition("fault_cleared", now, s.cycle_no, detail=s.fault_reason or "")]

    def set_fallback(self, reason: str | None) -> None:
        """Enter (reason) or leave (None) ordinary-mode fallback; takes effect at the next
        cycle start, a cycle in progress runs to its end."""
        self._state = replace(self._state, fallback_reason=reason)

    def stop_pumping(self, now: float, reason: str) -> list[Transition]:
        """End the pump phase early (manual stop, pressure reached and held): the pause
        begins now."""
        s = self._state
        if s.phase is not Phase.PUMPING or s.since is None or s.decision is None:
            return []
        t = self._ended("cycle_completed", now, min(now, s.until or now) - s.since, reason)
        self._state = replace(
            s, phase=Phase.PAUSING, since=now, until=now + s.decision.pause_s
        )
        return [t]

    def shorten_pause(self, pause_s: float) -> None:
        """The pause now running lasts at most `pause_s` from its start: after a pump
        phase that delivered less than planned (refused or cut by the relay guard, the
        module dropped the relay), the next one comes sooner (controller/safety.py)."""
        s = self._state
        if s.phase is not Phase.PAUSING or s.since is None or s.until is None:
            return
        self._state = replace(s, until=min(s.until, s.since + max(0.0, pause_s)))
