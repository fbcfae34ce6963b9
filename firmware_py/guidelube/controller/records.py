"""The records of the machine's history that the controller writes: a cycle's start and
end (with its `event/lube` payload and the oil baseline of the machine time it covers),
each cutting window, and the wall stamps they carry.

`CycleRecorder` owns the wall clock's watch (the offset between wall and monotonic time,
and its steps) and the start of the machine time the next lube event covers. Every
duration is monotonic; only the stamps are wall time (docs/controller.md, "Time").
"""

from __future__ import annotations

import logging
from collections.abc import Mapping
from typing import Any

from guidelube.clock import Clock
from guidelube.config.control import ControlConfig
from guidelube.controller import reporting
from guidelube.controller.cutting import CutWindow
from guidelube.controller.decider import DecisionRecord
from guidelube.core.cycle import Transition
from guidelube.state import CycleEnd, StateStore, local_day

log = logging.getLogger(__name__)

# a change of (wall - monotonic) larger than this between two polls is a step of the wall
# clock (NTP after a boot without real-time clock), not drift
WALL_STEP_S = 1.0


class CycleRecorder:
    def __init__(self, control: ControlConfig, clock: Clock, store: StateStore) -> None:
        self.control = control
        self.clock = clock
        self.store = store
        # machine time since the previous lube event (the maker's-timer baseline of it)
        self.run_since = clock.monotonic()
        self.wall_offset: float | None = None  # wall - monotonic at the last poll
        self.wall_steps: list[float] = []  # steps of the wall clock seen (seconds, signed)

    def check_wall_step(self, now: float, mono: float) -> None:
        """A step of the wall clock is logged (and kept in `wall_steps`); nothing waits for
        the wall clock, so it changes no duration, only the stamps of later records."""
        offset = now - mono
        previous, self.wall_offset = self.wall_offset, offset
        if previous is not None and abs(offset - previous) > WALL_STEP_S:
            step = offset - previous
            self.wall_steps.append(step)
            log.warning("wall clock stepped by %+.1f s (NTP, or a box without real-time "
                        "clock): pump and pause times run on the monotonic clock and are "
                        "not affected; records are stamped with the new time", step)

    def wall(self, mono_t: float) -> float:
        """The wall stamp of a monotonic instant: now's wall time less how long ago it was."""
        return self.clock.time() - (self.clock.monotonic() - mono_t)

    def begin(self, t: Transition, record: DecisionRecord, *, run_mode: str,
              cycle_state: dict[str, Any]) -> None:
        """The cycle's row, committed before the relay goes ON."""
        assert t.decision is not None
        self.store.begin_cycle(
            cycle_no=t.cycle_no, started_at=self.wall(t.at), decision=t.decision.to_dict(),
            run_mode=run_mode, shadow=record.shadow, inputs=record.inputs,
            reasons=record.reasons, cycle_state=cycle_state,
        )

    def end(self, t: Transition, *, run_mode: str, cycle_state: dict[str, Any]) -> None:
        """The cycle's end with the oil the relay delivered, and its event/lube."""
        d = t.decision
        mode = d.mode if d is not None else "ordinary"
        level = d.level if d is not None else None
        ended = self.wall(t.at)  # t.at and t.on_s are monotonic: the true ON time
        rec = self.store.cycle(t.cycle_no) or {}
        started = float(rec.get("started_at", ended - t.on_s))
        event = reporting.lube_event(t, rec, run_mode=run_mode, ended=ended)
        mono = self.clock.monotonic()
        run_s = max(0.0, mono - self.run_since)
        self.run_since = mono
        c = self.control
        event.update(reporting.baseline(run_s, ordinary_on_s=c.ordinary_on_s,
                                        ordinary_off_s=c.ordinary_off_s,
                                        pump_flow_ml_min=c.pump_flow_ml_min))
        self.store.end_cycle(
            CycleEnd(t.cycle_no, ended, "completed" if t.kind == "cycle_completed"
                     else "aborted", t.on_s, t.oil_ml, mode, level, local_day(started)),
            cycle_state, event,
        )

    def cut(self, w: CutWindow, cond: Mapping[str, float | None],
            temperatures: dict[str, float], *, mode: str,
            last_lube_at: float | None) -> None:
        """A cutting window: the window is monotonic, the record gets wall stamps."""
        self.store.record_cut({
            "started_at": self.wall(w.started_at), "ended_at": self.wall(w.ended_at),
            "speed_rpm": cond["speed_rpm"], "doc_mm": cond["doc_mm"],
            "feed_mm_rev": cond["feed_mm_rev"], "im_a": w.im_a,
            "x_current_a": w.x_current_a, "spindle_current_a": w.spindle_current_a,
            "temperatures": temperatures, "mode": mode,
            # a lube that ended after the window began (the pump ran while it cut): 0, the
            # guideway was just lubricated, never a negative time
            "since_lube_s": (max(0.0, w.started_at - last_lube_at)
                             if last_lube_at is not None else None),
        })
