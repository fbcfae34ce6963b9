"""What the controller makes of each poll about the machine itself: the currents, whether
it moves, its cutting windows and the IM they measured, and the cutting conditions last
read complete.

`MachineObserver` owns the cutting tracker, each axis's IM (with the conditions it was
measured under) and the last complete conditions; it reads the tick's `SignalView` and
returns an `Observed` value for the controller to hand on (the idle rule, the records).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

from guidelube.cnc.link import CncView
from guidelube.config import Config
from guidelube.controller.cutting import CuttingTracker, CutWindow
from guidelube.controller.decider import (
    Conditions,
    condition_sources,
    conditions_key,
    cutting_conditions,
)
from guidelube.signals import SignalView


@dataclass(frozen=True)
class Observed:
    z_current_a: float | None
    x_current_a: float | None
    spindle_current_a: float | None
    # from the Z current; when it is unreadable, from the PLC's cutting bit if that reads
    # good (a trusted independent signal); else None: unknown, and unknown is never idle
    moving: bool | None
    window: CutWindow | None  # a cutting window that closed at this poll


class MachineObserver:
    def __init__(self, cfg: Config, config_dir: Path | None = None) -> None:
        self.cfg = cfg
        self.config_dir = config_dir or Path.cwd()
        self.cnc: CncView | None = None  # the CNC bridge's values, last read
        cut = cfg.cutting
        self.cutting = CuttingTracker(cut.detect_current_a, cut.detect_min_s, cut.spike_max_s)
        # per axis: (IM, the conditions it was measured under)
        self.im: dict[str, tuple[float, tuple[float, ...]]] = {}
        # the cutting conditions last read complete (the PLC's, while the spindle ran)
        self.last_conditions: Conditions | None = None

    def observe(self, view: SignalView, mono: float,
                conditions: Conditions | None = None) -> Observed:
        """`conditions`: this poll's; a window cut under other complete conditions ends
        when they change (CuttingTracker)."""
        sig = self.cfg.controller.signals
        z = view.value(sig.z_current)
        x = view.value(sig.x_current)
        spindle = view.value(sig.spindle_current)
        plc = view.flag(sig.plc_cutting) if sig.plc_cutting else None
        window = self.cutting.update(
            mono, z, plc_cutting=plc, x_current_a=x, spindle_current_a=spindle,
            conditions=conditions,
        )
        moving: bool | None
        if z is not None:
            moving = self.cutting.cutting or z >= self.cfg.cutting.motion_current_a
        else:
            moving = plc
        return Observed(z, x, spindle, moving, window)

    def conditions(self, view: SignalView, job: Mapping[str, float] | None,
                   now: float | None = None) -> Conditions:
        """This tick's cutting conditions (decider.cutting_conditions). With the CNC as
        the source, the bridge's link file is read and judged at wall time `now`."""
        if self.cfg.cutting.source == "cnc" and self.cfg.cnc is not None and now is not None:
            from guidelube.cnc import link

            self.cnc = link.read(link.path_for(self.cfg, self.config_dir), now,
                                 self.cfg.cnc.stale_after_s)
        return cutting_conditions(self.cfg, view, job, self.cnc)

    def sources(self, job: Mapping[str, float] | None) -> dict[str, str]:
        """Where each of this tick's conditions came from (decider.condition_sources)."""
        return condition_sources(self.cfg, job, self.cnc)

    def remember(self, cond: Conditions) -> None:
        """Keep the conditions when they are complete (for a spindle that stops)."""
        if all(v is not None for v in cond.values()):
            self.last_conditions = dict(cond)

    def on_cut(self, w: CutWindow, cond: Conditions) -> None:
        """The window's IM, per axis, under the conditions it was cut with."""
        key = conditions_key(cond)
        self.im["z"] = (w.im_a, key)
        if w.x_current_a is not None:
            self.im["x"] = (w.x_current_a, key)
