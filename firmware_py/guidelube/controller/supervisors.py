"""The supervisors: each rule a small component of its own (STYLE.md, after Klipper's
verify_heater). Each one owns its alarm codes, its latching, the state it persists across a
restart and its action on the pump; the controller holds a list of them and calls the same
few hooks on every one (`Supervisor` below). The rule itself stays pure: values and times
in, a `Verdict` out (`on_tick`, `on_poll`, ...), so it can be tested without a controller;
the hooks (`poll`, `pump_started`, ...) turn verdicts into alarms and actions through the
`SupervisorHost` the controller passes in.

Adding a rule: write a `Supervisor` subclass, give it its `name` and `codes`, add it to
`build_supervisors`. Nothing else in the controller changes.

- SignalSupervisor: a needed signal not `good` or stale is an alarm at once, per signal.
- PressureSupervisor: the pump unit's pressure switch must close within the alarm time after
  the pump starts ("EEPP" on the VERSA's own controller); closed before start is an alarm;
  failures are retried as configured, then the pump stays off until acknowledged.
- LowLevelSupervisor: the low-level switch, debounced over consecutive polls; the count
  restarts at each cycle (a reservoir that sloshes while the pump runs never adds up).
- OverTemperatureSupervisor: any guideway above Tcr (absolute, or ambient + rise) ->
  highest level until all are below Tcr - hysteresis.
- StuckRelaySupervisor: the pressure switch (or pump current) says the pump runs although
  the relay has been OFF for a while.
Decision-time components (asked once per cycle by the decision, not per poll):
- PlausibilitySupervisor: R = IM / I_dry outside [ratio_min, ratio_max] is a sensor or
  conditions problem: alarmed, and the decision falls back instead of dosing less.
- TrustSupervisor: untrusted inputs -> ordinary-mode fallback at once, back to smart only
  after N healthy decisions in a row (hysteresis, so a flickering sensor does not toggle).
- IdleSupervisor: skip cycles when the machine has not moved for a while, but never let a
  moving machine go longer than max_gap_s without oil, and lubricate once when it moves
  again after a long idle.
"""

from __future__ import annotations

from collections.abc import Callable, Collection, Mapping
from dataclasses import dataclass, field
from enum import StrEnum
from typing import Any, ClassVar, Protocol

from guidelube.config import Config


class Verdict(StrEnum):
    OK = "ok"
    ALARM = "alarm"
    FAIL = "fail"  # pump off now


# -- the interface ----------------------------------------------------------------------
@dataclass(frozen=True)
class Poll:
    """What one poll saw, as the supervisors need it.

    `values[name]` is a good, fresh reading's value, or None (never a stale value as
    current); `problems[name]` says why a signal has no value ("z_current timeout (no
    reply)", "z_current stale"), None when it is fine. `pumping` is the relay as the guard has it
    ON; `relay_off_since` the monotonic time the relay went OFF (None while ON).
    """

    now: float
    mono: float
    values: Mapping[str, float | None]
    problems: Mapping[str, str | None]
    pumping: bool
    relay_off_since: float | None
    relay_read_on: bool = False  # an OFF pending whose read-back read the relay ON

    def value(self, name: str) -> float | None:
        return self.values.get(name) if name else None

    def flag(self, name: str) -> bool | None:
        v = self.value(name)
        return None if v is None else bool(v)


class SupervisorHost(Protocol):
    """What a supervisor may do to the controller (Controller implements it)."""

    def alarm(self, code: str, message: str, details: dict[str, Any] | None = None) -> bool:
        """Raise an alarm (stored, an `event/alarm`); True when newly raised."""
        ...

    def clear(self, code: str) -> bool: ...
    def fault(self, cause: str, reason: str) -> None:
        """Pump OFF now and stay in fault until `release(cause)`."""
        ...

    def release(self, cause: str) -> None:
        """Leave the fault if `cause` put the pump there."""
        ...

    def force_relay_off(self, why: str) -> None: ...
    def reservoir_refilled(self) -> None: ...
    def defer(self, action: Callable[[], None]) -> None:
        """Run `action` once every transition of this tick is recorded (a fault while a
        cycle's end is being written would abort a cycle whose start is not written)."""
        ...


class Supervisor:
    """One supervision rule. Every hook has a default that does nothing."""

    name: ClassVar[str]
    codes: ClassVar[tuple[str, ...]] = ()  # the alarm codes this rule raises and clears

    def poll(self, p: Poll, host: SupervisorHost) -> None:
        """Every poll, before commands and the cycle's tick."""

    def pump_started(self, p: Poll, host: SupervisorHost) -> None:
        """A cycle's pump phase has just started (its record is written)."""

    def pump_ended(self, p: Poll, host: SupervisorHost, on_s: float, completed: bool) -> None:
        """A cycle's pump phase has ended (completed by itself, or aborted)."""

    def cycle_decided(self) -> None:
        """A cycle is about to start (its decision is taken)."""

    def acknowledged(self, code: str | None, host: SupervisorHost) -> None:
        """`alarm-ack` (code None: every alarm)."""

    def refilled(self, host: SupervisorHost) -> None:
        """`reservoir-refilled`."""

    def saved(self) -> dict[str, Any] | None:
        """The state kept across a restart (stored with the cycle state), or None."""
        return None

    def deadline(self) -> float | None:
        """During a pump phase: the monotonic time this rule must judge at, when a poll may
        come later (the loop ticks then, with fresh readings); None: the next poll will do."""
        return None

    def restore(self, saved: Mapping[str, Any] | None, fault_causes: Collection[str]) -> None:
        """At start-up, from what `saved` returned before the restart; `fault_causes`: the
        rules whose faults held the cycle then (each releases only its own)."""

    def held_faults(self) -> frozenset[str]:
        """The fault causes this rule holds and will release (after `restore`): a stored
        cause no rule holds (its signal gone from the config, a damaged file) would keep
        the pump in fault for ever, with no alarm."""
        return frozenset()


# -- signals ----------------------------------------------------------------------------
@dataclass
class SignalSupervisor(Supervisor):
    """A needed signal that is not good or is stale: an alarm at once, per signal (the
    decision falls back to ordinary through the trust rule; this says which signal)."""

    name: ClassVar[str] = "signals"
    codes: ClassVar[tuple[str, ...]] = ("sensor_z_current", "sensor_x_current",
                                        "sensor_temperature", "sensor_loop")
    # alarm code -> (role, signal name)
    watched: dict[str, tuple[str, str]] = field(default_factory=dict)
    # every guideway and ambient thermocouple: one alarm, `sensor_temperature`, naming
    # each channel that is open, out of range, stale or not read (the over-temperature
    # rule then judges only the channels that read)
    temperatures: tuple[str, ...] = ()
    # every other 4-20 mA input (NAMUR NE 43): one alarm, `sensor_loop`, naming each loop
    # in fault (broken, shorted, failed transmitter), as an open thermocouple is one
    loops: tuple[str, ...] = ()
    _temperature_message: str = ""
    _loop_message: str = ""

    def poll(self, p: Poll, host: SupervisorHost) -> None:
        for code, (role, signal) in self.watched.items():
            problem = p.problems.get(signal)
            if problem:
                host.alarm(code, f"{role} {problem}")
            else:
                host.clear(code)
        bad = [problem for n in self.temperatures if (problem := p.problems.get(n))]
        self._temperature_message = _judge(
            host, "sensor_temperature", "temperature " + "; ".join(bad) if bad else "",
            self._temperature_message)
        faults = [problem for n in self.loops
                  if (problem := p.problems.get(n)) and f"{n} loop_fault" in problem]
        self._loop_message = _judge(
            host, "sensor_loop", "4-20 mA loop " + "; ".join(faults) if faults else "",
            self._loop_message)


def _judge(host: SupervisorHost, code: str, message: str, last: str) -> str:
    """An alarm is a judgement, not a memory: judged again at every poll from this poll's
    signals. No problem: cleared (also one restored from before a restart, which this
    process never raised); a new problem set: cleared and raised again with the new
    message; the same one: raised (a no-op while it is active). Returns the message."""
    if not message:
        host.clear(code)
    elif message != last:
        host.clear(code)
        host.alarm(code, message)
    else:
        host.alarm(code, message)
    return message


# -- untrusted inputs -------------------------------------------------------------------
@dataclass
class TrustSupervisor(Supervisor):
    name: ClassVar[str] = "trust"
    codes: ClassVar[tuple[str, ...]] = ("untrusted_inputs",)
    healthy_to_return: int = 2
    fallback_reason: str | None = None
    _healthy_run: int = 0

    def judge(self, problems: list[str]) -> TrustVerdict:
        """The verdict on a decision's problems, without changing this rule's state (the
        controller commits it when the decision is taken)."""
        if problems:
            reason = "; ".join(problems)
            return TrustVerdict(reason, reason, 0)
        if self.fallback_reason is None:
            return TrustVerdict(None, None, self._healthy_run)
        run = self._healthy_run + 1
        if run >= self.healthy_to_return:
            return TrustVerdict(None, None, 0)
        return TrustVerdict(f"recovering ({run}/{self.healthy_to_return} healthy)",
                            self.fallback_reason, run)

    def commit(self, verdict: TrustVerdict) -> None:
        self.fallback_reason = verdict.fallback_reason
        self._healthy_run = verdict.healthy_run

    def on_decision(self, problems: list[str]) -> str | None:
        """At the start of a cycle: the fallback reason for this cycle, or None for smart."""
        verdict = self.judge(problems)
        self.commit(verdict)
        return verdict.result


@dataclass(frozen=True)
class TrustVerdict:
    """The trust rule's answer to one decision: `result` the fallback reason for this
    cycle (None: smart), and the rule's state after it."""

    result: str | None
    fallback_reason: str | None
    healthy_run: int


# -- plausibility ---------------------------------------------------------------------
@dataclass
class PlausibilitySupervisor(Supervisor):
    """IM against I_dry at the decision: R far below 1 would shorten the dose on a clamp that
    reads low; IM far above I_dry says the conditions (a job command, the PLC) are not what
    the machine cuts. Either is alarmed and the decision falls back to the timer."""

    name: ClassVar[str] = "plausibility"
    codes: ClassVar[tuple[str, ...]] = ("implausible_current",)
    ratio_min: float = 0.5
    ratio_max: float = 1.5

    def judge(self, axis: str, im_a: float, i_dry_a: float, conditions_from: str) -> str | None:
        """Why IM and I_dry cannot both be right, or None. `conditions_from`: where the
        cutting conditions came from ("job command", "PLC", "config")."""
        if not (i_dry_a > 0):
            return None  # decide() refuses it with its own reason
        r = im_a / i_dry_a
        if r < self.ratio_min:
            return (f"{axis}: IM {im_a:.2f} A is {r:.2f} of I_dry {i_dry_a:.2f} A (below "
                    f"{self.ratio_min:g}): a current clamp reading low, or {conditions_from} "
                    "conditions that are not the machine's")
        if r > self.ratio_max:
            return (f"{axis}: IM {im_a:.2f} A is {r:.2f} of I_dry {i_dry_a:.2f} A (above "
                    f"{self.ratio_max:g}): the {conditions_from} conditions disagree with "
                    "what the machine draws, or a clamp reads high")
        return None


# -- pump pressure ----------------------------------------------------------------------
@dataclass
class PressureSupervisor(Supervisor):
    name: ClassVar[str] = "pressure"
    codes: ClassVar[tuple[str, ...]] = ("pressure_not_reached", "pressure_before_start")
    alarm_s: float
    retries: int
    retry_delay_s: float
    signal: str = ""  # the pressure switch; empty: no switch wired, nothing to supervise
    failures: int = 0  # consecutive cycles that did not reach pressure
    _started_at: float | None = None
    _reached: bool = False
    _seen: bool = False  # the switch was read at least once during this pump phase
    retry_at: float | None = None  # monotonic
    latched: bool = False  # out of retries: stays off until acknowledged
    _mono: float = 0.0  # the last poll's monotonic time (for saving the retry as remaining)
    _retry_in_s: float | None = None  # restored, placed on the timeline at the first poll

    # the rule
    def on_pump_start(self, now: float, pressure_closed: bool | None) -> Verdict:
        self._started_at = now
        self._reached = False
        self._seen = False
        # closed before the motor runs: switch stuck or line blocked under pressure
        return Verdict.ALARM if pressure_closed else Verdict.OK

    def on_tick(self, now: float, pumping: bool, pressure_closed: bool | None) -> Verdict:
        if not pumping or self._started_at is None:
            return Verdict.OK
        if pressure_closed is None:
            # switch unreadable: that is a sensor fault (its own alarm), not a dead pump
            return Verdict.OK
        self._seen = True
        if pressure_closed:
            self._reached = True
            return Verdict.OK
        if not self._reached and now - self._started_at >= self.alarm_s:
            return self._failed(now)
        return Verdict.OK

    def deadline(self) -> float | None:
        """While the pump runs without pressure: when `alarm_s` runs out (a poll slower
        than it would run a dry pump past it)."""
        if not self.signal or self._started_at is None or self._reached:
            return None
        return self._started_at + self.alarm_s

    def on_pump_end(self, now: float, on_s: float) -> Verdict:
        """A pump phase ended by itself: shorter than the alarm time and still no pressure
        is a failure as well (a short PRI must not hide a dead pump)."""
        started = self._started_at
        self._started_at = None
        if started is None or not self._seen:
            return Verdict.OK
        if self._reached:
            self.failures = 0
            return Verdict.OK
        return self._failed(now)

    def _failed(self, now: float) -> Verdict:
        self._started_at = None
        self.failures += 1
        if self.failures > self.retries:
            self.latched = True
            self.retry_at = None
        else:
            self.retry_at = now + self.retry_delay_s
        return Verdict.FAIL

    def retry_due(self, now: float) -> bool:
        if self.retry_at is not None and now >= self.retry_at and not self.latched:
            self.retry_at = None
            return True
        return False

    def acknowledge(self) -> None:
        self.failures = 0
        self.latched = False
        self.retry_at = None

    # the hooks
    # durations (alarm_s, retry_delay_s) run on the monotonic clock (p.mono), never the wall
    def poll(self, p: Poll, host: SupervisorHost) -> None:
        self._mono = p.mono
        if self._retry_in_s is not None:
            self.retry_at, self._retry_in_s = p.mono + self._retry_in_s, None
        if not self.signal:
            return
        if self.on_tick(p.mono, p.pumping, p.flag(self.signal)) is Verdict.FAIL:
            self._act_failed(p.mono, host)
        elif self.retry_due(p.mono):
            host.release("pressure")

    def pump_started(self, p: Poll, host: SupervisorHost) -> None:
        if not self.signal:
            return
        if self.on_pump_start(p.mono, p.flag(self.signal)) is Verdict.ALARM:
            host.alarm("pressure_before_start",
                       "pressure switch already closed before the pump started")
        else:
            host.clear("pressure_before_start")

    def pump_ended(self, p: Poll, host: SupervisorHost, on_s: float, completed: bool) -> None:
        if not completed or not self.signal:
            return
        if self.on_pump_end(p.mono, on_s) is Verdict.FAIL:
            host.defer(lambda: self._act_failed(p.mono, host))
        else:
            host.clear("pressure_not_reached")

    def _act_failed(self, now: float, host: SupervisorHost) -> None:
        total = self.retries + 1
        what = (f"pressure switch not closed within {self.alarm_s:g} s of "
                f"pump start (attempt {self.failures} of {total})")
        if self.latched:
            what += ": pump stopped until the alarm is acknowledged"
        else:
            what += f": retry in {self.retry_delay_s:g} s"
        host.fault("pressure", what)
        # a new message per attempt: clear and raise so the event says which attempt
        host.clear("pressure_not_reached")
        host.alarm("pressure_not_reached", what, {"attempt": self.failures})

    def acknowledged(self, code: str | None, host: SupervisorHost) -> None:
        if self.latched and code in (None, "pressure_not_reached"):
            self.acknowledge()
            host.clear("pressure_not_reached")
            host.release("pressure")

    def saved(self) -> dict[str, Any] | None:
        # the retry delay as what is left of it, never as a deadline (docs: Time)
        left = None if self.retry_at is None else max(0.0, self.retry_at - self._mono)
        return {"failures": self.failures, "latched": self.latched, "retry_in_s": left}

    def restore(self, saved: Mapping[str, Any] | None, fault_causes: Collection[str]) -> None:
        p = saved or {}
        self.failures = int(p.get("failures", 0))
        self.latched = bool(p.get("latched", False))
        left = p.get("retry_in_s")
        # what was left of the delay runs again from the restart (a state of the old
        # format with a wall deadline retries at once); never longer than the delay
        self._retry_in_s = (min(max(0.0, float(left)), self.retry_delay_s)
                            if isinstance(left, int | float) else
                            0.0 if p.get("retry_at") is not None else None)

    def held_faults(self) -> frozenset[str]:
        # released by its retry or by alarm-ack (latched); neither without its switch
        pending = self.retry_at is not None or self._retry_in_s is not None
        return frozenset({"pressure"}) if self.signal and (self.latched or pending) \
            else frozenset()


# -- low oil level ----------------------------------------------------------------------
@dataclass
class LowLevelSupervisor(Supervisor):
    name: ClassVar[str] = "low_level"
    codes: ClassVar[tuple[str, ...]] = ("low_level",)
    debounce: int
    signal: str = ""
    action: str = "alarm"  # or "stop": the pump stops until the switch opens or a refill
    # the switch open this long after a confirmed low is a refill; a shorter opening (oil
    # sloshing, a bouncing float) clears the alarm but keeps the reservoir estimate
    refill_detect_s: float = 300.0
    count: int = 0
    low: bool = False  # confirmed low
    _ok_count: int = 0
    _refill_pending: bool = False
    _open_since: float | None = None

    def on_cycle_start(self) -> None:
        self.count = 0

    def on_poll(self, level_low: bool | None) -> Verdict:
        """ALARM once when low is confirmed; OK otherwise (and when it clears)."""
        if level_low is None:
            return Verdict.OK
        if level_low:
            self._ok_count = 0
            self.count += 1
            if not self.low and self.count >= self.debounce:
                self.low = True
                return Verdict.ALARM
            return Verdict.OK
        self.count = 0
        if self.low:
            self._ok_count += 1
            if self._ok_count >= self.debounce:
                self.low = False
                self._ok_count = 0
        return Verdict.OK

    def poll(self, p: Poll, host: SupervisorHost) -> None:
        was_low = self.low
        flag = p.flag(self.signal)
        stop = self.action == "stop"
        confirmed = self.on_poll(flag) is Verdict.ALARM
        if confirmed or (self.low and flag):
            # raised when confirmed, and held (judged again) at every poll that reads it
            # low: a low restored from before a restart is this process's judgement too
            host.alarm("low_level", f"reservoir low-level switch closed for {self.debounce} "
                       "polls" + (": pump stopped until refilled" if stop else ""))
            if stop and confirmed:
                host.fault("low_level", "low oil level")
        elif was_low and not self.low:
            host.clear("low_level")
            host.release("low_level")
        if self.low:
            self._refill_pending = True
        if flag is not False:
            self._open_since = None  # closed again (or unread): not a refill yet
        elif self._refill_pending:
            if self._open_since is None:
                self._open_since = p.mono
            elif p.mono - self._open_since >= self.refill_detect_s:
                self._refill_pending, self._open_since = False, None
                host.reservoir_refilled()  # open for good after a low: refilled

    def cycle_decided(self) -> None:
        self.on_cycle_start()

    def refilled(self, host: SupervisorHost) -> None:
        self._refill_pending, self._open_since = False, None
        if not self.low:
            host.release("low_level")

    def restore(self, saved: Mapping[str, Any] | None, fault_causes: Collection[str]) -> None:
        if "low_level" in fault_causes:
            # stopped for low oil before the restart: released when the switch reads OK
            # for the debounce count again, as if it had never restarted
            self.low = True

    def held_faults(self) -> frozenset[str]:
        # released when its switch reads OK again: none without a switch or a stop action
        return (frozenset({"low_level"}) if self.low and self.signal and self.action == "stop"
                else frozenset())


# -- over-temperature -------------------------------------------------------------------
@dataclass
class OverTemperatureSupervisor(Supervisor):
    name: ClassVar[str] = "over_temperature"
    codes: ClassVar[tuple[str, ...]] = ("over_temperature",)
    limit_c: float | None
    rise_c: float | None
    hysteresis_c: float
    signals: tuple[str, ...] = ()
    ambient_signal: str = ""
    active: bool = False
    reason: str = ""

    def tcr_c(self, ambient_c: float | None) -> float | None:
        limits = []
        if self.limit_c is not None:
            limits.append(self.limit_c)
        if self.rise_c is not None and ambient_c is not None:
            limits.append(ambient_c + self.rise_c)
        return min(limits) if limits else None

    def on_poll(self, temperatures_c: dict[str, float], ambient_c: float | None) -> bool:
        tcr = self.tcr_c(ambient_c)
        if tcr is None or not temperatures_c:
            return self.active
        hottest = max(temperatures_c, key=lambda k: temperatures_c[k])
        t = temperatures_c[hottest]
        if not self.active and t > tcr:
            self.active = True
            self.reason = f"{hottest} = {t:.1f} C above Tcr {tcr:.1f} C"
        elif self.active and t < tcr - self.hysteresis_c:
            self.active = False
            self.reason = ""
        return self.active

    def poll(self, p: Poll, host: SupervisorHost) -> None:
        temps = {n: v for n in self.signals if (v := p.value(n)) is not None}
        was_hot = self.active
        if self.on_poll(temps, p.value(self.ambient_signal)) and not was_hot:
            host.alarm("over_temperature", self.reason)
        elif was_hot and not self.active:
            host.clear("over_temperature")


# -- stuck relay ------------------------------------------------------------------------
@dataclass
class StuckRelaySupervisor(Supervisor):
    """The relay did not go OFF: its OFF read back ON (welded, or a module that
    acknowledges OFF and does not apply it), or the pump runs (its pressure switch closed)
    `detect_s` after the relay read back OFF (a welded contact, a pump wired past it).
    Latched: the pump is in fault (not switched ON again, no cycle, no `lube-now`) until
    `alarm-ack`, which releases it only when the last poll had the relay read back OFF and
    the switch (if there is one) read open; an ack before that leaves the alarm and the
    fault. Kept across a restart."""

    name: ClassVar[str] = "relay_stuck"
    codes: ClassVar[tuple[str, ...]] = ("relay_stuck",)
    detect_s: float
    signal: str = ""  # the pressure switch: closed means the pump runs
    stuck: bool = False  # latched until acknowledged with the switch open
    running: bool | None = None  # the switch at the last poll (None: unread)
    relay_off: bool = False  # the relay read back OFF at the last poll
    off_for_s: float | None = None  # how long the relay had been OFF at the last poll
    _running_since: float | None = None

    def on_poll(self, now: float, relay_off_since: float | None, running: bool | None) -> Verdict:
        """relay_off_since: when the relay was last switched OFF (None while ON)."""
        self.running = running
        if relay_off_since is None or not running:
            self._running_since = None
            return Verdict.OK
        if self._running_since is None:
            self._running_since = now
        if (
            not self.stuck
            and now - relay_off_since >= self.detect_s
            and now - self._running_since >= self.detect_s
        ):
            self.stuck = True
            return Verdict.ALARM
        return Verdict.OK

    def pump_may_run(self) -> str | None:
        """Why the pump may still be running though its relay reads back OFF (the box's last
        word on it, for a stop), or None. relay_stuck latched, unless the last poll showed
        the pump stopped as `alarm-ack` wants it (relay read back OFF, the switch read
        open); or the switch closed at the last poll `detect_s` or more after the relay went
        OFF (sooner is the pressure falling)."""
        rest_seen = self.relay_off and (not self.signal or self.running is False)
        if self.stuck and not rest_seen:
            switch = "closed" if self.running else "unread"
            return "relay_stuck active" + (f", the pressure switch {switch}" if self.signal
                                           else "")
        if (self.signal and self.relay_off and self.running and self.off_for_s is not None
                and self.off_for_s >= self.detect_s):
            return (f"the pressure switch closed {self.off_for_s:.0f} s after the relay read "
                    "back OFF")
        return None

    def poll(self, p: Poll, host: SupervisorHost) -> None:
        self.relay_off = p.relay_off_since is not None
        self.off_for_s = None if p.relay_off_since is None else p.mono - p.relay_off_since
        if p.relay_read_on and not self.stuck:
            self.stuck = True
            what = ("pump relay read back ON after its OFF: relay stuck (welded?); pump "
                    "stopped until the alarm is acknowledged with the relay read back OFF")
            host.alarm("relay_stuck", what)
            host.fault("relay_stuck", what)  # the guard retries the OFF meanwhile
            return
        if self.on_poll(p.mono, p.relay_off_since, p.flag(self.signal)) is Verdict.ALARM:
            what = (f"pressure switch closed {self.detect_s:g} s after the pump relay went "
                    "OFF: relay stuck or pump wired past it; pump stopped until the alarm is "
                    "acknowledged with the switch open")
            host.alarm("relay_stuck", what)
            host.force_relay_off("stuck")
            host.fault("relay_stuck", what)
        elif not self.stuck:
            host.clear("relay_stuck")

    def acknowledged(self, code: str | None, host: SupervisorHost) -> None:
        if (not self.stuck or code not in (None, "relay_stuck") or not self.relay_off
                or (self.signal and self.running is not False)):
            return  # the relay or the pump may still be ON (or unread): stays latched
        self.stuck = False
        host.clear("relay_stuck")
        host.release("relay_stuck")

    def restore(self, saved: Mapping[str, Any] | None, fault_causes: Collection[str]) -> None:
        if "relay_stuck" in fault_causes:
            self.stuck = True  # stopped for a stuck relay before the restart: still latched

    def held_faults(self) -> frozenset[str]:
        return frozenset({"relay_stuck"}) if self.stuck else frozenset()  # alarm-ack


# -- idle machine -----------------------------------------------------------------------
@dataclass
class IdleSupervisor(Supervisor):
    name: ClassVar[str] = "idle"
    idle_after_s: float
    max_gap_s: float
    resume_after_s: float
    last_motion_at: float | None = None
    last_lube_at: float | None = None
    moved_since_lube: bool = False
    force_next: str = ""  # lubricate at the next due cycle whatever the motion (power-on)

    moving_since: float | None = None  # when the current spell of motion began
    motion_unknown: bool = False  # the last poll could not tell motion from standstill

    def on_poll(self, now: float, moving: bool | None) -> None:
        """`moving` None: unknown (the Z current unreadable and no trusted independent
        signal): counted as motion, so cycles run on the timer. Unknown is never idle."""
        self.motion_unknown = moving is None
        if moving is None or moving:
            if self.moving_since is None or self.idle(now):
                self.moving_since = now
            self.last_motion_at = now
            self.moved_since_lube = True

    def on_lube(self, now: float) -> None:
        self.last_lube_at = now
        self.moved_since_lube = False
        self.force_next = ""

    def idle(self, now: float) -> bool:
        return self.last_motion_at is None or now - self.last_motion_at >= self.idle_after_s

    def should_lubricate(self, now: float) -> tuple[bool, str]:
        """Asked when a cycle is due: (lubricate now?, why)."""
        gap = None if self.last_lube_at is None else now - self.last_lube_at
        if self.force_next:
            return True, self.force_next
        if self.motion_unknown:
            return True, "motion unknown: lubricating on the timer"
        if not self.idle(now):
            if gap is not None and gap >= self.resume_after_s:
                return True, f"motion resumed after {gap:.0f} s without oil"
            return True, ""
        if self.moved_since_lube and gap is not None and gap >= self.max_gap_s:
            return True, f"max gap {self.max_gap_s:.0f} s reached"
        return False, "machine idle"


# -- the list ---------------------------------------------------------------------------
@dataclass
class Supervisors:
    """The controller's supervisors: the per-poll rules in `rules` (run in this order),
    and the decision-time ones by name."""

    rules: list[Supervisor]
    trust: TrustSupervisor
    idle: IdleSupervisor
    plausibility: PlausibilitySupervisor

    def get(self, kind: type[Any]) -> Any:
        for r in self.rules:
            if isinstance(r, kind):
                return r
        raise KeyError(kind.__name__)

    @property
    def codes(self) -> tuple[str, ...]:
        return tuple(c for r in [*self.rules, self.trust, self.plausibility] for c in r.codes)

    def held_faults(self) -> frozenset[str]:
        """Every fault cause some rule holds and will release (Supervisor.held_faults)."""
        return frozenset().union(*(r.held_faults() for r in self.rules))


def build_supervisors(cfg: Config, *, x_axis: bool) -> Supervisors:
    """The rules for this config. `x_axis`: the X axis is decided (its current matters)."""
    sup, pump, sig = cfg.supervision, cfg.pump, cfg.controller.signals
    watched = {"sensor_z_current": ("z_current", sig.z_current)}
    if x_axis and sig.x_current:
        watched["sensor_x_current"] = ("x_current", sig.x_current)
    temperatures = tuple(n for n in (*sig.temperatures, sig.ambient_temperature) if n)
    seen = {v[1] for v in watched.values()} | set(temperatures)
    loops = tuple(n for n in cfg.io.current_loop_signals() if n not in seen)
    rules: list[Supervisor] = [
        SignalSupervisor({k: v for k, v in watched.items() if v[1]}, temperatures=temperatures,
                         loops=loops),
        OverTemperatureSupervisor(
            sup.over_temperature_c, sup.over_temperature_rise_c,
            sup.over_temperature_hysteresis_c,
            signals=tuple(sig.temperatures), ambient_signal=sig.ambient_temperature),
        PressureSupervisor(pump.pressure_alarm_s, pump.retries, pump.retry_delay_s,
                           signal=sig.pressure_switch),
        LowLevelSupervisor(pump.low_level_debounce, signal=sig.low_level,
                           action=pump.low_level_action, refill_detect_s=pump.refill_detect_s),
        StuckRelaySupervisor(sup.stuck_detect_s, signal=sig.pressure_switch),
    ]
    return Supervisors(
        rules=rules,
        trust=TrustSupervisor(sup.healthy_cycles_to_return),
        idle=IdleSupervisor(sup.idle_after_s, sup.max_gap_s, sup.lube_on_resume_after_s),
        plausibility=PlausibilitySupervisor(sup.plausible_ratio_min, sup.plausible_ratio_max),
    )
