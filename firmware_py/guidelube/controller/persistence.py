"""What survives a restart of the controller: the cycle state, each supervisor's own part,
the fault's cause, the job and the mode, stored with the state database's cycle state.

`CyclePersistence` owns the stored format (STATE_FORMAT) and its reading back: durations
as seconds remaining or elapsed with the boot identity and the monotonic reading they were
taken at, never wall-clock deadlines (docs/controller.md, "Time"). It restores the
supervisors through their own `restore` and hands the rest back as a `Restored` value.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Collection, Mapping
from dataclasses import dataclass, replace
from typing import Any

from guidelube.clock import Clock
from guidelube.config import Config
from guidelube.controller.models import ModelSet
from guidelube.controller.supervisors import Supervisors
from guidelube.core.control_law import oil_ml
from guidelube.core.cycle import CycleState, Phase, upgrade_wall_deadlines
from guidelube.state import CycleEnd, StateStore, local_day, unwritten

log = logging.getLogger(__name__)

# 2: durations as remaining/elapsed seconds with the boot identity (1: wall deadlines)
STATE_FORMAT = 2


@dataclass(frozen=True)
class Restored:
    """What the stored state gives back to the controller (the supervisors are restored
    in place). `cycle` None: nothing usable was stored, a new cycle starts."""

    cycle: CycleState | None = None
    fault_causes: tuple[str, ...] = ()  # the rules whose faults held the cycle
    job: dict[str, float] | None = None
    # the relay's confirmed ON seconds in the pump phase being resumed, as stored by the
    # process before (None: not stored, a state from a guidelube that did not store it)
    delivered_s: float | None = None
    # the stored (cycle_no, confirmed ON seconds) of a phase whatever the state's phase (a
    # phase whose OFF did not read back before the stop: its record is still open)
    stored_delivery: tuple[int, float] | None = None


class CyclePersistence:
    """Saves and restores the controller's state across a restart."""

    def __init__(self, cfg: Config, clock: Clock, store: StateStore,
                 supervisors: Supervisors) -> None:
        self.cfg = cfg
        self.clock = clock
        self.store = store
        self.supervisors = supervisors

    def state_dict(self, cycle: CycleState, *, fault_causes: Collection[str],
                   job: dict[str, float] | None, mode: str,
                   delivery: tuple[int, float] | None = None) -> dict[str, Any]:
        """What survives a restart, as of now: `cycle` is the cycle state to store (a
        cycle the machine has started but not yet recorded is not stored); `delivered_s`
        the relay's confirmed ON seconds so far in its pump phase (oil is what the relay
        did: a restart in the phase records them, not the plan)."""
        mono = self.clock.monotonic()
        idle = self.supervisors.idle
        last = idle.last_lube_at
        state: dict[str, Any] = {
            "format": STATE_FORMAT, "boot_id": self.clock.boot_id(), "monotonic": mono,
            "cycle": cycle.to_dict(mono),
            "idle": {"last_lube_ago_s": None if last is None else max(0.0, mono - last),
                     "moved_since_lube": idle.moved_since_lube},
        }
        for rule in self.supervisors.rules:  # each rule's own part, under its name
            saved = rule.saved()
            if saved is not None:
                state[rule.name] = saved
        causes = sorted(fault_causes)
        # every rule whose fault holds the cycle (one releasing its own leaves the others'),
        # and the first as `fault_cause`, the field a state before this one was read from
        state.update(fault_cause=causes[0] if causes else None, fault_causes=causes, job=job,
                     mode=mode)
        if delivery is not None:
            state["phase_delivered"] = {"cycle_no": delivery[0],
                                        "delivered_s": max(0.0, float(delivery[1]))}
        return state

    @staticmethod
    def _delivered(data: Mapping[str, Any], state: CycleState) -> float | None:
        """The stored confirmed ON seconds of the pump phase `state` resumes, clamped to
        the phase's length (a damaged file cannot add oil); None when not stored."""
        got = data.get("phase_delivered")
        if state.phase is not Phase.PUMPING or not isinstance(got, dict) \
                or got.get("cycle_no") != state.cycle_no or state.decision is None:
            return None
        v = got.get("delivered_s")
        if isinstance(v, bool) or not isinstance(v, int | float) or not v >= 0:
            return None
        return min(float(v), state.decision.pri_s)

    def _stored(self, data: Mapping[str, Any]) -> tuple[int, float] | None:
        """The stored phase delivery as (cycle_no, seconds), whatever the state's phase,
        at most the pump's max_on_s plus its module's watchdog (a damaged file cannot add
        more oil than a relay can give); None when not stored or not usable."""
        got = data.get("phase_delivered")
        if not isinstance(got, dict):
            return None
        no, v = got.get("cycle_no"), got.get("delivered_s")
        if (isinstance(no, bool) or not isinstance(no, int) or isinstance(v, bool)
                or not isinstance(v, int | float) or not v >= 0):
            return None
        cap = self.cfg.pump.max_on_s + (self.cfg.pump_watchdog_s() or 0.0)
        return no, min(float(v), cap)

    def _elapsed_since_save(self, data: Mapping[str, Any], mono: float) -> float | None:
        """Monotonic seconds since the state was saved: known on the same boot only (the
        monotonic clock goes on across a restart of the process, not of the box)."""
        boot, saved = data.get("boot_id"), data.get("monotonic")
        if (not boot or boot != self.clock.boot_id() or isinstance(saved, bool)
                or not isinstance(saved, int | float) or not mono >= saved):
            return None
        return mono - float(saved)

    def _last_lube_mono(self, now: float, mono: float) -> float | None:
        """The last lubrication as a monotonic reading, from its wall stamp (a state saved
        before the idle supervisor kept its own): never in the future."""
        end = self.store.last_lube_end()
        return None if end is None else mono - max(0.0, now - end)

    def restore(self, now: float) -> Restored:
        mono = self.clock.monotonic()
        idle = self.supervisors.idle
        data = self.store.load_cycle_state()
        if not data:
            idle.last_lube_at = self._last_lube_mono(now, mono)
            if self.cfg.supervision.lube_at_power_on:
                idle.force_next = "power-on lubrication"
            return Restored()
        elapsed: float | None
        try:
            fmt = data.get("format")
            if fmt == 1:  # wall deadlines, read once through the wall clock, clamped
                cycle, elapsed = upgrade_wall_deadlines(data["cycle"], now), 0.0
            elif fmt == STATE_FORMAT:
                cycle, elapsed = data["cycle"], self._elapsed_since_save(data, mono)
            else:
                raise ValueError(f"state format {fmt!r}")
            state = CycleState.from_dict(cycle, mono, elapsed)
        except (KeyError, ValueError, TypeError) as exc:
            self.store.raise_alarm("state_reset", f"stored cycle state unusable ({exc}); "
                                   "starting a new cycle", now)
            return Restored()
        if elapsed is None:
            log.info("stored state from another boot (%s): how long the box was down is "
                     "unknown; a pump phase gets what was left, a pause is over",
                     data.get("boot_id") or "unknown")
        listed = data.get("fault_causes")
        one = data.get("fault_cause")
        causes = (tuple(str(c) for c in listed if isinstance(c, str))
                  if isinstance(listed, list) else (one,) if isinstance(one, str) else ())
        for rule in self.supervisors.rules:
            saved = data.get(rule.name)
            rule.restore(saved if isinstance(saved, dict) else None, causes)
        # a stored cause no rule holds now (its signal gone from the config, a damaged
        # file) would keep the pump in fault for ever with no alarm: dropped, and a fault
        # that no cause holds any more is over (as clear_fault: the next tick lubricates)
        held = self.supervisors.held_faults()
        if set(causes) - held:
            log.warning("stored fault cause(s) %s held by no rule now: dropped",
                        ", ".join(sorted(set(causes) - held)))
        causes = tuple(c for c in causes if c in held)
        if state.phase is Phase.FAULT and not causes:
            log.warning("stored pump fault (%s) held by no rule now: cleared",
                        state.fault_reason or "no reason")
            state = replace(state, phase=Phase.IDLE, since=mono, until=None, fault_reason=None)
        job = data.get("job")
        if state.phase is Phase.PUMPING and self.store.open_cycle() is None:
            # the cycle row was closed but the state not (cannot happen: same transaction);
            # treat the pump phase as over rather than pump it twice
            state = replace(state, phase=Phase.PAUSING, since=state.until)
        if self.cfg.supervision.lube_at_power_on and state.phase is Phase.PAUSING:
            state = replace(state, phase=Phase.IDLE, since=mono, until=None)
            idle.force_next = "power-on lubrication"
        saved_idle = data.get("idle") if isinstance(data.get("idle"), dict) else None
        if saved_idle is not None and fmt == STATE_FORMAT:
            ago = saved_idle.get("last_lube_ago_s")
            idle.last_lube_at = (
                mono - elapsed - max(0.0, float(ago))
                if elapsed is not None and isinstance(ago, int | float) else None)
            idle.moved_since_lube = bool(saved_idle.get("moved_since_lube", False))
        else:
            idle.last_lube_at = self._last_lube_mono(now, mono)
        return Restored(state, causes, dict(job) if isinstance(job, dict) else None,
                        self._delivered(data, state), self._stored(data))

    def repair_open_cycles(self, now: float, state: CycleState,
                           snapshot: Callable[[], dict[str, Any]],
                           stored: tuple[int, float] | None = None) -> None:
        """A cycle row left 'pumping' that the stored state does not continue cannot be
        resumed: close it, and say so. With the relay's ON time stored for it (the box
        stopped while the phase's OFF did not read back: a welded relay), with that and
        its event/lube; else with no oil (a bug or a damaged file, never normal).
        `snapshot`: the state to commit with each repair (the controller's, as of now)."""
        keep = state.cycle_no if state.phase is Phase.PUMPING else None
        for c in self.store.open_cycles():  # an index look-up, not the last 1000 records
            if c["cycle_no"] == keep:
                continue
            on_s = stored[1] if stored is not None and stored[0] == c["cycle_no"] else 0.0
            oil = oil_ml(on_s, self.cfg.control.pump_flow_ml_min)
            event = None
            if on_s > 0:
                event = {"time": now, "cycle_no": c["cycle_no"], "mode": c["mode"],
                         "run_mode": c.get("run_mode"), "level": c["level"],
                         "pri_s": c.get("pri_s"), "on_s": on_s, "oil_ml": oil,
                         "status": "aborted",
                         "reasons": ["recorded at the next start with the relay's stored ON "
                                     "time: the box stopped before the phase's OFF read back"]}
            self.store.end_cycle(
                CycleEnd(c["cycle_no"], now, "aborted", on_s, oil, c["mode"], c["level"],
                         local_day(c["started_at"])), snapshot(), event)
            what = (f"closed with the relay's stored ON time, {on_s:.1f} s" if on_s > 0
                    else "closed with no oil")
            self.store.raise_alarm("cycle_record_repaired",
                                   f"cycle {c['cycle_no']} left open: {what}", now)

    def started(self, now: float, models: ModelSet) -> None:
        """At start, after the restore: old records pruned, the models in use recorded,
        and each model that failed to load alarmed."""
        # retention counts back from the newest record when the wall clock is ahead of it: a
        # box that boots with a clock years ahead must not delete every record it has
        newest = self.store.last_lube_end()
        self.store.prune(min(now, newest if newest is not None else now)
                         - self.cfg.state.keep_cycles_days * 86_400.0)
        for slot, v in models.versions().items():
            if "identity" in v:
                self.store.set_model(slot, v["source"], v["identity"], v.get("name"), now)
        for slot, err in models.errors.items():
            self.store.raise_alarm("model_invalid", f"{slot}: {err}", now)
        self.records_lost(now)

    def records_lost(self, now: float) -> None:
        """The last stop could not write what it kept (its marker, state/unwritten.py):
        `records_lost`, and the marker blanked once the alarm is in the file."""
        store = self.store
        lost = unwritten.read_marker(store.path)
        if lost is None:
            return
        cycles = lost.get("cycles") or []
        which = f" (cycles {', '.join(map(str, cycles))})" if cycles else ""
        store.raise_alarm("records_lost", (
            f"the last stop could not write {lost.get('changes') or 'some'} state changes"
            f"{which}: their records and event/lube are not in this file or the counters, "
            "only in that stop's journal (one JSON line each, priority err)"), now, lost)
        if store.start_problem is None and store.write_error is None \
                and not store.pending_writes:
            unwritten.clear_marker(store.path)

    def check_storage(self, now: float) -> None:
        """A state database that cannot be written (a full disk) never stops the loop: the
        store keeps the changes in memory and writes them when it works again (the oil of a
        cycle that pumped is recorded then); meanwhile `storage_error` is raised (it drives
        the alarm output) and the cycles run on the maker's timer. So is a state file deleted
        or replaced while running (what the run records reaches no file a restart reads),
        and a file the start's deferred quick check finds damaged: the check starts at the
        end of the first poll (it reads every page: seconds on a year's file, which held up
        READY and the first poll) and runs beside the loop."""
        store = self.store
        store.check_integrity_later()
        store.integrity_problem()  # damaged: the write error for the rest of the run
        store.check_file()  # a file deleted or replaced under the store is storage failing
        if store.write_error is None and not store.pending_writes:
            return
        if store.flush():
            store.clear_alarm("storage_error", now)
            return
        store.raise_alarm("storage_error", f"state database writes failing ({store.write_error})"
                          f": {store.pending_writes} changes kept in memory until it works "
                          "again; lubricating on the maker's timer", now)
