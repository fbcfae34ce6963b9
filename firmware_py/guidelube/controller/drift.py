"""The controller's model-drift watch: each completed cut is judged against the Z models
(the friction model's domain, and IM against I_dry at the cut's conditions) by the pure
detector (guidelube.core.drift), and a sustained run raises the `model_drift` warning with
the conditions seen in its details; ordinary cuts clear it. It only warns: the decision
of each cycle is the decider's (a cut far outside the range is already an ordinary
fallback there), so nothing here changes how much oil is pumped.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

from guidelube.controller.cutting import CutWindow
from guidelube.controller.models import ModelSet
from guidelube.core.drift import CutSeen, DriftDetector, DriftLimits, DriftVerdict
from guidelube.state import StateStore

ALARM = "model_drift"


class DriftWatch:
    """Owns the detector's run; reads the models it is handed, writes only its alarm."""

    def __init__(self, store: StateStore, extrapolation_margin: float, cuts: int) -> None:
        self.store = store
        self.margin = extrapolation_margin
        self.enabled = cuts > 0  # [supervision] model_drift_cuts = 0: not watched
        self.detector = DriftDetector(DriftLimits(max(cuts, 1), min(max(cuts, 1), 3)))

    def on_cut(self, now: float, window: CutWindow, cond: Mapping[str, float | None],
               models: ModelSet, started_at_wall: float) -> DriftVerdict | None:
        """Judge one cut; None when it cannot be judged (conditions unknown, a Z model
        missing or unable to predict there): such a cut neither extends nor breaks a run."""
        if not self.enabled:
            return None
        friction = models.predictors.get("friction_z")
        current = models.predictors.get("current_z")
        if friction is None or current is None or any(v is None for v in cond.values()):
            return None
        known = {k: float(v) for k, v in cond.items() if v is not None}
        i_dry = current.predict(dict(cond), self.margin)
        f_dry = friction.predict(dict(cond), self.margin)
        if not math.isfinite(i_dry.value) or not math.isfinite(window.im_a):
            return None
        # far outside the range (a problem) or clamped / away from the trained conditions
        in_domain = not f_dry.problems and not f_dry.extrapolated
        verdict = self.detector.observe(
            CutSeen(known, window.im_a, i_dry.value, in_domain, started_at_wall))
        if verdict.action == "raise":
            self.store.raise_alarm(ALARM, verdict.reason, now, details=verdict.details())
        elif verdict.action == "clear":
            self.store.clear_alarm(ALARM, now)
        return verdict


__all__ = ["ALARM", "DriftWatch"]
