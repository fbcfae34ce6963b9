"""Issue 21's safety rules as pure judgements (values in, a verdict out), so each can be
tested as a rule without a loop, a bus or a clock; the controller calls them every poll or
at every phase end (docs/controller.md, "Safety rules").

- `judge_currents`: evidence of work beats evidence of rest. A feed-axis current below
  `dead_current_a` while the spindle or the other feed axis shows work is a dead clamp or
  transducer (`sensor_current`), and that axis is then unknown, never idle.
- `judge_delivery`: oil is what the relay did. A pump phase's ON time and oil are the
  relay's confirmed ON time (the guard's ledger), never the plan; a phase that delivered
  less than planned is `aborted` with the true figure and an alarm, and the pause after it
  shrinks with the oil that never came (no full pause after a refused phase).
- `judge_watchdogs`: the last line holds. A module watchdog the box arms that is not armed
  at this poll's check is an alarm until it is again.
- `RESTORED_LATCHING`: the alarms that keep waiting for an acknowledgement after a restart;
  every other alarm restored at start is judged again by its rule at the first polls and
  cleared when its cause is gone (an alarm is a judgement, not a memory):
  `unjudged_restored` names those no rule of this process raised again.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

# alarms an operator must acknowledge, whatever the signals say after a restart: a pump
# that did not build pressure, a stuck relay, a cut at max_on_s, a record repaired, a state
# reset (events that happened, not conditions that hold)
RESTORED_LATCHING = frozenset({
    "pressure_not_reached", "pressure_before_start", "relay_stuck", "max_on_cut",
    "cycle_record_repaired", "state_reset", "records_lost",
})
# the latching alarms that report a past event, which no rule judges again: `alarm-ack`
# clears them (acknowledged and kept active, they lit the alarm output for good)
ACK_CLEARS = frozenset({"cycle_record_repaired", "state_reset", "records_lost"})

# alarms judged at each cycle's decision (raised or cleared there), not at every poll:
# a restored one waits for the next decision
DECISION_JUDGED = frozenset({"untrusted_inputs", "implausible_current"})

SENSOR_CURRENT = "sensor_current"
PUMP_REFUSED = "pump_refused"
PUMP_SHORTENED = "pump_shortened"
WATCHDOG_ALARM = "io_watchdog_not_armed"


@dataclass(frozen=True)
class CurrentVerdict:
    dead: dict[str, str]  # signal role -> why its reading is not believed

    @property
    def message(self) -> str:
        return "; ".join(self.dead[k] for k in sorted(self.dead))


def judge_currents(
    currents: Mapping[str, float | None], *, dead_a: float, feed_work_a: float,
    spindle_work_a: float,
) -> CurrentVerdict:
    """`currents`: role -> a good, fresh reading (None: not read or not configured) of
    `z_current`, `x_current`, `spindle_current`. A feed axis below `dead_a` while another
    signal shows work (a feed axis at or above `feed_work_a`, the spindle at or above
    `spindle_work_a`) is dead: evidence of work beats evidence of rest."""
    work = {}
    for role, v in currents.items():
        if v is None:
            continue
        limit = spindle_work_a if role == "spindle_current" else feed_work_a
        if v >= limit:
            work[role] = v
    dead: dict[str, str] = {}
    for role in ("z_current", "x_current"):
        v = currents.get(role)
        if v is None or v >= dead_a:
            continue
        others = {r: w for r, w in work.items() if r != role}
        if others:
            shown = ", ".join(f"{r} {w:.2f} A" for r, w in sorted(others.items()))
            dead[role] = (f"{role} reads {v:.2f} A while {shown} shows work: a dead clamp "
                          "or transducer, not an idle axis")
    return CurrentVerdict(dead)


@dataclass(frozen=True)
class DeliveryVerdict:
    status: str  # completed or aborted
    on_s: float  # the relay's confirmed ON time in the phase
    alarm: str | None  # PUMP_REFUSED, PUMP_SHORTENED or None
    message: str
    pause_s: float  # the pause after it (shrunk with the oil that never came)


@dataclass
class PhaseLedger:
    """Where the guard's ledger stood when a pump phase started in this process: the
    phase's delivery is the ledger's growth since, plus `before_s`, the relay's confirmed
    ON time in this phase that an earlier process stored before it stopped (a phase a
    restart cut in two). `asked_mono` is when the loop first asked the relay ON for it; the
    box's own work between the phase's start and that request (its record written with
    fsync, which a scaled clock under load stretches past a poll) is the box's latency, not
    the relay's shortfall, and is added to the tolerance. `saved_s`: the figure last
    stored."""

    cycle_no: int
    delivered_s: float
    started_mono: float
    asked_mono: float | None = None
    before_s: float = 0.0
    saved_s: float = 0.0

    def ask(self, mono: float) -> None:
        if self.asked_mono is None:
            self.asked_mono = mono

    def delivered(self, ledger_s: float) -> float:
        """The phase's confirmed ON seconds, given the guard's ledger now."""
        return max(0.0, ledger_s - self.delivered_s) + self.before_s

    def save_due(self, ledger_s: float) -> bool:
        """Whether the phase's figure should be stored now: it grew since the last save."""
        return self.delivered(ledger_s) > self.saved_s

    def tolerance_s(self, poll_period_s: float) -> float:
        lag = 0.0 if self.asked_mono is None else max(0.0, self.asked_mono - self.started_mono)
        return poll_period_s + lag


def judge_delivery(planned_s: float, delivered_s: float, *, pause_s: float,
                   min_off_s: float, tolerance_s: float, why: str = "") -> DeliveryVerdict:
    """A pump phase planned for `planned_s` in which the relay was confirmed ON for
    `delivered_s`. Within `tolerance_s` (a poll: the relay is switched at polls) of the
    plan it is completed as delivered; less is aborted with the true figure and an alarm,
    and the pause after it is the planned pause times the delivered fraction, at least
    `min_off_s` (the guard would refuse sooner): no full pause after oil that never came."""
    delivered = max(0.0, delivered_s)
    if delivered >= planned_s - tolerance_s:
        return DeliveryVerdict("completed", delivered, None, "", pause_s)
    fraction = delivered / planned_s if planned_s > 0 else 0.0
    pause = max(min_off_s, pause_s * fraction)
    reason = f" ({why})" if why else ""
    if delivered < min(0.5, tolerance_s):
        return DeliveryVerdict(
            "aborted", delivered, PUMP_REFUSED,
            f"pump phase of {planned_s:g} s not delivered: the relay was not confirmed ON"
            f"{reason}; recorded as 0 s, next attempt in {pause:g} s", pause)
    return DeliveryVerdict(
        "aborted", delivered, PUMP_SHORTENED,
        f"pump phase of {planned_s:g} s delivered {delivered:.1f} s{reason}; recorded as "
        f"delivered, the pause after it {pause:g} s", pause)


def judge_watchdogs(statuses: Mapping[str, Any]) -> str | None:
    """The alarm message while any module watchdog the box arms over Modbus is not armed
    (`statuses`: device -> io.watchdog.WatchdogStatus); None when all are. A watchdog set
    with the vendor's tool (`vendor_set`) cannot be read: not this rule's to judge."""
    bad = [f"{dev}: {st.state} ({st.detail})" for dev, st in sorted(statuses.items())
           if getattr(st, "state", "armed") not in ("armed", "vendor_set")]
    return "module watchdog not armed: " + "; ".join(bad) if bad else None


def unjudged_restored(restored: set[str] | frozenset[str], asserted: set[str]) -> set[str]:
    """Of the alarms active at start (`restored`), those to clear after the first polls:
    not raised again by any rule of this process (`asserted`), not latching (they wait for
    an acknowledgement), not judged only at a decision (the next one judges them)."""
    return set(restored) - set(asserted) - RESTORED_LATCHING - DECISION_JUDGED
