"""The control loop: poll, supervise, decide at the start of each cycle, drive the pump
through its guard, record everything.

`Controller` is a facade over parts that each own their state (docs/controller.md, "The
controller's parts"): it orders one tick and hands the work out. The signals of a poll
are judged once into a `SignalView` (guidelube.signals); the supervision rules are a list
of components (controller/supervisors.py) called through one interface; the decision is
a pure `Decider` (controller/decider.py) that returns a `DecisionRecord`; restart
persistence is `CyclePersistence` (controller/persistence.py); the outputs are the
`PumpDriver` and the `AlarmOutput` (controller/outputs.py); the payloads are built by
controller/reporting.py; the signed model roll-out is controller/model_rollout.py.

Single-threaded: it owns every decision. The relay guard's watchdog thread is the only other
actor on the pump, and it can only switch it OFF. Commands from other threads (MQTT, web)
arrive on a CommandQueue and run between ticks through the one command path
(controller/commands.py; the handlers are controller/command_table.py). Every record of a
cycle is committed before the pump acts on it (a cycle row exists before the relay goes
ON), so a crash at any moment leaves the database describing no more and no less than
what happened: a restart resumes the remaining pump time or pause from the stored cycle
state, never pumps a cycle twice, and counts its oil once.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable, Mapping
from dataclasses import replace
from pathlib import Path
from typing import Any

from guidelube.clock import Clock
from guidelube.config import Config
from guidelube.config.controller import MODE_NAMES
from guidelube.controller.api import CommandQueue, Link
from guidelube.controller.command_table import COMMANDS
from guidelube.controller.commands import run_command
from guidelube.controller.decider import (
    Decider,
    DecisionContext,
    DecisionRecord,
)
from guidelube.controller.drift import DriftWatch
from guidelube.controller.host import Reporting, SafetyChecks, SupervisorHost
from guidelube.controller.model_rollout import ModelRollout
from guidelube.controller.models import ModelSet
from guidelube.controller.observation import MachineObserver
from guidelube.controller.outputs import AlarmOutput, MachineIO, Publisher, PumpDriver
from guidelube.controller.persistence import CyclePersistence
from guidelube.controller.records import CycleRecorder
from guidelube.controller.safety import PhaseLedger
from guidelube.controller.sdnotify import SdNotifier
from guidelube.controller.shutdown import Shutdown
from guidelube.controller.supervisors import (
    LowLevelSupervisor,
    OverTemperatureSupervisor,
    Poll,
    PressureSupervisor,
    build_supervisors,
)
from guidelube.core.control_law import ordinary_decision
from guidelube.core.cycle import CycleState, LubricationCycle, Phase, Transition
from guidelube.errors import InputError
from guidelube.signals import Reading, SignalView
from guidelube.state import StateStore

log = logging.getLogger(__name__)



class Controller(SafetyChecks, SupervisorHost, Reporting):
    """The tick's orchestration, the supervisors' host (supervisors.SupervisorHost) and
    the commands' target; the work is the parts'."""

    def __init__(
        self,
        config: Config,
        io: MachineIO,
        clock: Clock,
        store: StateStore,
        models: ModelSet,
        *,
        mode: str | None = None,
        link: Link | None = None,
        commands: CommandQueue | None = None,
        notifier: SdNotifier | None = None,
        rollout: Any | None = None,
        config_dir: Path | None = None,
    ) -> None:
        self.cfg = config
        self.io = io
        self.clock = clock
        self.store = store
        self.models = models
        self.drift = DriftWatch(store, config.supervision.extrapolation_margin,
                                config.supervision.model_drift_cuts)
        self.link = link
        self.commands = commands or CommandQueue()
        self.notifier = notifier or SdNotifier({})
        self.config_dir = config_dir
        self.model_rollout = (ModelRollout(rollout, store, clock, config.models, config_dir,
                                           config.control.friction_levels_n)
                              if rollout is not None else None)
        self.sig = sig = config.controller.signals
        pump = config.pump
        stored_mode = store.meta("mode")
        self.mode: str = (mode or (stored_mode if stored_mode in MODE_NAMES else None)
                          or config.controller.mode)
        self.pump = PumpDriver(io, sig.pump_relay, clock, max_on_s=pump.max_on_s,
                               min_off_s=pump.min_off_s, max_unseen_s=config.pump_watchdog_s())
        self.relay = self.pump.relay
        self.alarm_output = AlarmOutput(io, sig.alarm_output, sig.pump_relay)
        # the supervision rules: each owns its alarm codes, latching, persisted state and
        # action (supervisors.py); the loop calls the same hooks on every one
        self.supervisors = build_supervisors(config, x_axis="friction_x" in models.specs)
        self.trust = self.supervisors.trust
        self.idle = self.supervisors.idle
        self.overtemp: OverTemperatureSupervisor = self.supervisors.get(
            OverTemperatureSupervisor)
        self.pressure: PressureSupervisor = self.supervisors.get(PressureSupervisor)
        self.low_level: LowLevelSupervisor = self.supervisors.get(LowLevelSupervisor)
        self.decider = Decider(config, self.trust, self.supervisors.plausibility)
        self.persistence = CyclePersistence(config, clock, store, self.supervisors)
        self.observer = MachineObserver(config, config_dir)
        self.cutting = self.observer.cutting
        self.im = self.observer.im  # per axis: (IM, the conditions it was measured under)
        self.cycle = LubricationCycle(config.control)
        self.shutdown = Shutdown()
        self.job: dict[str, float] | None = None
        self.job_label: dict[str, str] = {}
        self.readings: Mapping[str, Reading] = {}
        self.signals = SignalView.empty()  # this tick's readings, judged once
        self.view: dict[str, Any] = {}  # the latest values, for telemetry and the demo
        self._fault_causes: set[str] = set()  # the rules whose faults hold the cycle
        self._skip_reason = ""
        self._deferred: list[Callable[[], None]] = []
        self._trips_seen = 0  # relay guard cuts at max_on_s already alarmed
        # the guard's ledger when the current cycle's pump phase started here
        self._ledger_at: PhaseLedger | None = None
        self._restored_alarms: set[str] = set()  # active at start, not yet judged again
        # polls before a restored alarm no rule raised again is cleared: the slowest
        # per-poll rule (the low-level switch's debounce) has judged by then
        self._judge_restored_after = max(3, config.pump.low_level_debounce + 1)
        self._applying = 0  # supervisor actions after this tick's transitions
        self._started = False
        self.publisher = Publisher(config.controller.telemetry_period_s)
        self.recorder = CycleRecorder(config.control, clock, store)
        self.wall_steps = self.recorder.wall_steps  # steps of the wall clock seen (s, signed)
        self.ticks = 0
        # called at the end of every tick with the controller (the web page's snapshot);
        # each must return at once and never raise: the loop does not wait for readers
        self.tick_observers: list[Callable[[Controller], None]] = []

    # -- start and stop -----------------------------------------------------------------
    def start(self) -> None:
        """Relay OFF first, then everything else; restore the stored cycle state."""
        self.shutdown.add("relay", self.relay.close, output=True)
        self.shutdown.add("io", self.io.close)
        self.shutdown.add("store", self.store.close)
        if self.link is not None:
            self.shutdown.add("mqtt", self.link.close)
        self.shutdown.add("state", self.save_state)
        self.shutdown.add("notify", self.notifier.stopping)
        self.shutdown.add("phase", self._stop_phase)
        if not self.relay.start():
            log.error("pump relay OFF not confirmed at start; the watchdog keeps trying")
        now = self.clock.time()
        self.recorder.wall_offset = now - self.clock.monotonic()
        # an alarm is a judgement, not a memory: what is active now is judged again at the
        # first polls, and what no rule raises again is cleared (controller/safety.py)
        self._restored_alarms = set(self.store.active_codes())
        restored = self.persistence.restore(now)
        if restored.cycle is not None:
            self._fault_causes, self.job = set(restored.fault_causes), restored.job
            self.cycle = LubricationCycle(self.cfg.control, restored.cycle)
            if restored.delivered_s is not None:  # a pump phase a restart cut in two
                mono = self.clock.monotonic()
                self._ledger_at = PhaseLedger(restored.cycle.cycle_no, self.relay.delivered_s(),
                                              mono, mono, before_s=restored.delivered_s)
            # a pump phase resumed after a restart runs for what is left of it; the
            # pressure supervisor does not judge that fragment (shorter than the build-up)
            self.persistence.repair_open_cycles(now, restored.cycle, self._state_dict,
                                                restored.stored_delivery)
        self.persistence.started(now, self.models)
        self._started = True
        self._publish_state("online")
        self.notifier.ready(self.status_text())

    def close(self) -> list[str]:
        """The one shutdown path; safe to call twice. (The MQTT link publishes the offline
        state itself when it is closed, after the relay is OFF.)"""
        return self.shutdown.run("close")

    def _state_dict(self, cycle: CycleState | None = None) -> dict[str, Any]:
        cycle = cycle or self.cycle.state
        return self.persistence.state_dict(cycle, fault_causes=self._fault_causes, job=self.job,
                                           mode=self.mode, delivery=self._stored_delivery())

    def save_state(self) -> None:
        self.store.save_cycle_state(self._state_dict(), self.clock.time())

    # -- the loop -----------------------------------------------------------------------
    def run(self, *, until: float | None = None, for_s: float | None = None,
            max_ticks: int | None = None) -> None:
        """Tick every poll period until stopped (signal, `until` on the wall clock, `for_s`
        seconds of the monotonic clock, max_ticks).

        A planned end (`until`, `for_s`) that falls in a pump phase lets that phase finish
        (at most `max_on_s` more), so a run's records hold whole cycles and its counters
        every cycle it pumped; a signal stops at once."""
        if not self._started:
            self.start()
        end_mono = self.clock.monotonic() + for_s if for_s is not None else None
        finishing_since: float | None = None
        try:
            while not self.shutdown.stop_requested.is_set():
                t0 = self.clock.monotonic()
                self.step()
                if max_ticks is not None and self.ticks >= max_ticks:
                    break
                planned_end = ((until is not None and self.clock.time() >= until)
                               or (end_mono is not None and self.clock.monotonic() >= end_mono))
                if planned_end:
                    if finishing_since is None:
                        finishing_since = self.clock.monotonic()
                    if (not self.cycle.pump_on or self.clock.monotonic() - finishing_since
                            > self.cfg.pump.max_on_s):
                        break
                self._wait(self.next_tick_s(t0))
        finally:
            self.close()

    def next_tick_s(self, tick_started: float) -> float:
        """Seconds until the next tick: the rest of the poll period since `tick_started`
        (monotonic), or the pump phase's planned end when that comes first, so the relay
        goes OFF at the end of its phase, not up to a poll after it (oil is what the relay
        did: that poll was recorded oil)."""
        mono = self.clock.monotonic()
        wait = self.cfg.controller.poll_period_s - (mono - tick_started)
        until = self.cycle.state.until
        if self.cycle.pump_on and until is not None:
            wait = min(wait, until - mono)
        if (due := self.phase_deadline()) is not None:  # a supervisor's (pressure_alarm_s)
            wait = min(wait, due - mono)
        return max(0.0, wait)

    def _wait(self, seconds: float) -> None:
        """Sleep for the poll period, but wake at once for SIGTERM: with a long poll period
        the stop would otherwise wait a whole period, past systemd's TimeoutStopSec and its
        SIGKILL, which skips the shutdown path (relay OFF first)."""
        speed = getattr(self.clock, "speed", math.inf)
        if 0 < speed < math.inf:
            self.shutdown.stop_requested.wait(seconds / speed)
        else:
            self.clock.sleep(seconds)  # simulated time: advances at once

    def step(self) -> None:
        # the watchdog's timer thread feeds systemd only while no tick runs too long
        self.notifier.tick_started()
        try:
            self._step()
        finally:
            self.notifier.tick_done()
        self.notifier.status(self.status_text())
        last = self.publisher.last_state_doc
        if last is not None and last.get("alarms") != sorted(self.store.active_codes()):
            self._publish_state("online")  # an alarm raised or cleared: say so at once

    def status_text(self) -> str:
        """systemd's STATUS=: the mode (and the effective one when it differs) and the
        active alarms. Not the pump phase: it changes twice a cycle, and the notify socket
        is a short datagram queue (10 on Linux) shared with READY and the heartbeat."""
        effective = "ordinary" if self.trust.fallback_reason else self.mode
        text = self.mode if effective == self.mode else f"{self.mode} (lubricating {effective})"
        codes = sorted(self.store.active_codes())
        return text + (f"; alarms: {', '.join(codes)}" if codes else "; no alarms")

    def _step(self) -> None:
        now = self.clock.time()
        # the tick's time on the monotonic clock: the ages of the readings are judged at it,
        # so a value this poll read is fresh however long the poll of the modules took
        tick_mono = self.clock.monotonic()
        self.recorder.check_wall_step(now, self.clock.monotonic())
        self.ticks += 1
        # at a supervisor's deadline every signal is read afresh (a poll's may be older)
        due = self.phase_deadline()
        self.readings = (self.io.read_all(force=True) if due is not None and tick_mono >= due
                         else self.io.read_all())
        self.signals = self._evidence_of_work(SignalView.judge(
            self.readings, now=now, mono=tick_mono,
            stale_after_s=self.cfg.supervision.stale_after_s), now)
        self._check_watchdogs(now)
        # this poll's read-back of the relay reaches the delivery ledger before the cycle
        # can end a phase: a relay the module dropped while the loop stalled is not oil
        self.pump.observe(self.signals)
        self._observe(now)
        for cmd in self.commands.drain():
            run_command(self, cmd)  # never raises: a failing command is an error reply
        self._cycle_tick(now)
        self._drive_pump(now)
        self._flush_ending(now)
        self._save_delivery()
        self.persistence.check_storage(now)
        self._judge_restored(now)
        self.alarm_output.update(bool(self.store.active_codes()), self.signals)
        self._telemetry(now)
        for observe in self.tick_observers:
            try:
                observe(self)
            except Exception:  # an observer's bug never stops lubrication
                log.exception("tick observer failed")

    # -- signals ------------------------------------------------------------------------
    def conditions(self, now: float | None = None) -> dict[str, float | None]:
        """This tick's cutting conditions (decider.cutting_conditions)."""
        return self.observer.conditions(self.signals, self.job,
                                        self.clock.time() if now is None else now)

    def _make_poll(self, now: float) -> Poll:
        sig = self.sig
        names = set(self.readings) | {n for n in (
            sig.z_current, sig.x_current, sig.pressure_switch,
            sig.low_level, sig.ambient_temperature, *sig.temperatures) if n}
        values, problems = self.signals.judged(names)
        return Poll(now=now, mono=self.clock.monotonic(), values=values, problems=problems,
                    pumping=self.cycle.pump_on and self.relay.is_on,
                    relay_off_since=self.relay.off_since, relay_read_on=self.relay.read_on)

    def _observe(self, now: float) -> None:
        sig = self.sig
        mono = self.clock.monotonic()
        # the CNC's speed and feed are measured values that move within a cut (constant
        # surface speed): its windows do not end at a change of them
        seen = self.observer.observe(self.signals, mono, None if self.cfg.cutting.source
                                     == "cnc" else self.conditions(now))
        self.idle.on_poll(mono, seen.moving)
        if seen.window is not None:
            # the conditions the window was cut under (a job change ends a window)
            cond = seen.window.conditions or self.conditions()
            self.observer.on_cut(seen.window, cond)
            self.view["im_a"] = seen.window.im_a
            temps = {n: v for n in sig.temperatures
                     if (v := self.signals.value(n)) is not None}
            self.recorder.cut(seen.window, cond, temps, mode=self.mode,
                              last_lube_at=self.idle.last_lube_at)
            self.drift.on_cut(now, seen.window, cond, self.models,
                              self.recorder.wall(seen.window.started_at))
        poll = self._make_poll(now)
        for rule in self.supervisors.rules:
            rule.poll(poll, self)
        temps = {n: v for n in sig.temperatures if (v := poll.value(n)) is not None}
        cond = self.conditions()
        self.observer.remember(cond)
        self.view.update(
            time=now, z_current_a=seen.z_current_a, x_current_a=seen.x_current_a,
            spindle_current_a=seen.spindle_current_a, temperatures_c=temps,
            ambient_c=poll.value(sig.ambient_temperature), conditions=cond,
            cutting=self.cutting.cutting, pressure=poll.flag(sig.pressure_switch),
            low_level=poll.flag(sig.low_level), mode=self.mode,
            phase=self.cycle.state.phase.value,
        )

    # -- decisions ----------------------------------------------------------------------
    def _cycle_tick(self, now: float) -> None:
        """Time passes for the cycle; when one is due, the decider decides and the cycle
        starts with its decision (its record written before the pump goes ON)."""
        mono = self.clock.monotonic()
        transitions = self.cycle.advance(mono)
        record: DecisionRecord | None = None
        started = None
        # a pump phase the relay guard would refuse (min_off_s after the last OFF, an OFF
        # not read back) is not started: it would pump nothing (oil is what the relay did)
        if self.relay.ready_in() <= 0.0:
            if self.cycle.wants_decision:
                record = self._decide(now)
            started = self.cycle.start(mono, record.decision if record is not None else None)
        if started is not None:
            transitions.append(started)
        self._apply(transitions, now, record)

    def _decide(self, now: float) -> DecisionRecord:
        """Ask the decider, then carry out what it says (alarms, the trust rule's state);
        storage that fails while those alarms are written makes it the maker's timer."""
        mono = self.clock.monotonic()
        lube, why = self.idle.should_lubricate(mono)
        ctx = DecisionContext(
            mode=self.mode, mono=mono, lubricate=lube, lubricate_why=why,
            motion_unknown=self.idle.motion_unknown, moving_since=self.idle.moving_since,
            conditions=self.conditions(now), last_conditions=self.observer.last_conditions,
            im=self.im,
            over_temperature=self.overtemp.reason if self.overtemp.active else None,
            storage_error=self.store.write_error,
            condition_sources=self.observer.sources(self.job), cnc=self.observer.cnc)
        record = self.decider.decide(self.signals, self.models, ctx)
        for code, message in record.alarms:
            if message is None:
                self.store.clear_alarm(code, now)
            else:
                self.store.raise_alarm(code, message, now)
        if ctx.storage_error is None and self.store.write_error is not None:
            record = self.decider.decide(self.signals, self.models,
                                         replace(ctx, storage_error=self.store.write_error))
        self._skip_reason = record.skip_reason
        if record.trust is not None:
            self.trust.commit(record.trust)
        if record.decision is not None:
            self.supervisors_cycle_decided()
            self.view.update(record.view)
        return record

    def supervisors_cycle_decided(self) -> None:
        for rule in self.supervisors.rules:
            rule.cycle_decided()

    # -- transitions --------------------------------------------------------------------
    def _apply(self, transitions: list[Transition], now: float,
               record: DecisionRecord | None = None) -> None:
        """Record each transition; `record`: the decision of the cycle that starts."""
        self._applying += 1
        try:
            self._apply_each(transitions, now, record)
        finally:
            self._applying -= 1
        if self._applying == 0:
            # supervisor actions held back until every transition of this tick is recorded
            while self._deferred:
                self._deferred.pop(0)()

    def _apply_each(self, transitions: list[Transition], now: float,
                    record: DecisionRecord | None) -> None:
        # one tick may end cycle N and start N+1 (a late tick: the pump phase and the pause
        # both over). The cycle object is already at N+1 pumping, but N+1 has no record
        # until its begin_cycle: what N's end commits is the state between the two (N's
        # pause over, idle), so a crash in between resumes at N+1, not after it
        start = next((t for t in transitions if t.kind == "cycle_started"), None)
        for t in transitions:
            if start is not None and t is not start and start.cycle_no > t.cycle_no:
                between = replace(self.cycle.state, phase=Phase.IDLE, since=start.at,
                                  until=None, cycle_no=t.cycle_no, decision=t.decision)
            else:
                between = None
            if t.kind == "cycle_started" and t.decision is not None:
                self._flush_ending(now, force=True)
                self._ledger_at = PhaseLedger(t.cycle_no, self.relay.delivered_s(),
                                              self.clock.monotonic())
                self.recorder.begin(t, record or DecisionRecord(t.decision),
                                    run_mode=self.mode, cycle_state=self._state_dict())
                poll = self._make_poll(now)
                for rule in self.supervisors.rules:
                    rule.pump_started(poll, self)
            elif t.kind in ("cycle_completed", "cycle_aborted"):
                if not self.cycle.pump_on:
                    self.relay.request(False)  # OFF first: the record is what it delivered
                self._end_or_wait(t, now, between)
            elif t.kind != "skipped":
                self.save_state()

    def _end_cycle(self, t: Transition, now: float, between: CycleState | None = None) -> None:
        self.recorder.end(t, run_mode=self.mode, cycle_state=self._state_dict(between))
        completed = t.kind == "cycle_completed"
        if self.link is not None:
            self.link.wake()
        self.idle.on_lube(t.at)
        poll = self._make_poll(now)
        for rule in self.supervisors.rules:
            rule.pump_ended(poll, self, t.on_s, completed)
        if completed and self.model_rollout is not None:
            models = self.model_rollout.after_cycle(healthy=not self.trust.fallback_reason)
            if models is not None:
                self.models = models
        self._publish_state("online")  # oil counters, reservoir, maybe the models changed

    # -- faults, and what supervisors may do (supervisors.SupervisorHost) -------------
    def _fault(self, now: float, cause: str, reason: str) -> None:
        self._fault_causes.add(cause)
        self._apply(self.cycle.fault(self.clock.monotonic(), reason), now)
        self.relay.request(False)

    def _drive_pump(self, now: float) -> None:
        want = self.cycle.pump_on
        if want and self._ledger_at is not None:
            self._ledger_at.ask(self.clock.monotonic())
        on, cut = self.pump.request(want)
        if cut:
            # the guard cut the pump at max_on_s: end the phase so records match the pump
            self._apply(self.cycle.stop_pumping(self.clock.monotonic(), "max_on_s reached"),
                        now)
        if self.relay.trips > self._trips_seen:
            # every cut is an alarm, also one whose phase had ended meanwhile (a loop
            # stalled with the relay ON: its guard thread cut it, the log is not enough)
            self._trips_seen = self.relay.trips
            self.store.raise_alarm("max_on_cut", "pump cut by the relay guard at max_on_s "
                                   f"({self.cfg.pump.max_on_s:g} s)", now)
        self.view["pump_on"] = on
        self.pump.supervise(want, on, self.signals, self.store, now)

    # -- commands (the table: command_table.COMMANDS; the path: commands.run_command) ---
    def handle_command(self, name: str, args: dict[str, Any]) -> dict[str, Any]:
        """Run one command by name; its result, or GuidelubeError with the reason."""
        handler = COMMANDS.get(name)
        if handler is None:
            raise InputError(f"unknown command {name!r}")
        return handler(self, dict(args))

    def manual_cycle(self, seconds: float) -> None:
        """End the pause now; the next decision is one bounded manual cycle (lube-now)."""
        now, mono = self.clock.time(), self.clock.monotonic()
        self.cycle = LubricationCycle(self.cfg.control, replace(
            self.cycle.state, phase=Phase.IDLE, since=mono, until=None))
        base = ordinary_decision(self.cfg.control)
        record = DecisionRecord.manual(replace(base, pri_s=seconds, base_pri_s=seconds,
                                               oil_ml=base.oil_ml * seconds / base.pri_s))
        transitions = self.cycle.advance(mono)
        started = self.cycle.start(mono, record.decision, manual=True)
        self._apply(transitions + ([started] if started is not None else []), now, record)
        self._drive_pump(now)

    # -- outside world ------------------------------------------------------------------
