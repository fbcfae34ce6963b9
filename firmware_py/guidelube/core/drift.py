"""Model drift at the box: a sustained run of cuts that the friction model does not cover.

Pure (values in, a verdict out; no clock, no I/O): the controller hands each completed
cut's conditions, its measured IM, the model's I_dry there and whether the conditions lie
inside the friction model's domain, and gets back whether a `model_drift` warning should
be raised, kept or cleared, with the conditions seen during the run. Two kinds of cut
count as drifting:

- outside the domain: the conditions are outside the friction model's training domain
  (its ranges or the distinct conditions it was trained on), so its F_dry is a guess;
- R pinned at 1: IM at or above I_dry, so the ratio is cut to 1 and the guideway runs as
  if dry; a long run of it says the current model no longer describes the machine (a
  hotter machine, another oil, worn ways) rather than one dry cycle.

One cut of either is not drift (a probe, a single heavy pass): a warning needs
`sustained_cuts` in a row, and it clears after `clear_cuts` ordinary cuts in a row. The
record of the run (how many cuts, of which kind, the span of each condition) is what the
process engineer retrains on (`guidelube export cuts` marks those windows).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Literal

DEFAULT_SUSTAINED_CUTS = 5
DEFAULT_CLEAR_CUTS = 3


@dataclass(frozen=True)
class DriftLimits:
    """How many drifting cuts in a row raise the warning, how many ordinary ones clear it."""

    sustained_cuts: int = DEFAULT_SUSTAINED_CUTS
    clear_cuts: int = DEFAULT_CLEAR_CUTS

    def __post_init__(self) -> None:
        if self.sustained_cuts < 1 or self.clear_cuts < 1:
            raise ValueError("sustained_cuts and clear_cuts must be >= 1")


@dataclass(frozen=True)
class CutSeen:
    """One completed cut as the drift detector needs it."""

    conditions: Mapping[str, float]
    im_a: float
    i_dry_a: float
    in_domain: bool
    started_at: float | None = None  # the window's wall stamp, carried into the verdict

    @property
    def ratio_pinned(self) -> bool:
        """IM at or above I_dry: R = 1 (running as if dry). An unknown value is not a pin
        (the controller already falls back on it), so NaN never counts."""
        return (math.isfinite(self.im_a) and math.isfinite(self.i_dry_a)
                and self.im_a >= self.i_dry_a)

    @property
    def drifting(self) -> bool:
        return not self.in_domain or self.ratio_pinned


@dataclass(frozen=True)
class DriftVerdict:
    """What the detector says after a cut: `action` raise (the run just became
    sustained), active (still drifting, already raised), clear (it just ended), or none.
    `marked` is true for a cut that belongs to a drifting run (what an export marks)."""

    action: Literal["raise", "active", "clear", "none"]
    marked: bool
    reason: str = ""
    cuts: int = 0
    outside_domain: int = 0
    ratio_pinned: int = 0
    conditions: dict[str, tuple[float, float]] = field(default_factory=dict)
    run_started_at: float | None = None  # the first drifting cut's started_at

    def details(self) -> dict[str, object]:
        """The alarm's details: what the process engineer retrains on."""
        return {"cuts": self.cuts, "outside_domain": self.outside_domain,
                "ratio_pinned": self.ratio_pinned, "run_started_at": self.run_started_at,
                "conditions": {n: [lo, hi] for n, (lo, hi) in self.conditions.items()}}


class DriftDetector:
    """Counts drifting cuts in a row; owns only that run's tally (no time, no store)."""

    def __init__(self, limits: DriftLimits | None = None) -> None:
        self.limits = limits or DriftLimits()
        self.active = False
        self._run: list[CutSeen] = []
        self._calm = 0

    def observe(self, cut: CutSeen) -> DriftVerdict:
        if cut.drifting:
            self._calm = 0
            self._run.append(cut)
            if self.active:
                return self._verdict("active", True)
            if len(self._run) >= self.limits.sustained_cuts:
                self.active = True
                return self._verdict("raise", True)
            return DriftVerdict("none", True, cuts=len(self._run))
        if self.active:
            self._calm += 1
            if self._calm >= self.limits.clear_cuts:
                verdict = self._verdict("clear", False)
                self.active, self._run, self._calm = False, [], 0
                return verdict
            return self._verdict("active", False)
        self._run = []
        return DriftVerdict("none", False)

    def _verdict(self, action: Literal["raise", "active", "clear"], marked: bool) -> DriftVerdict:
        run = self._run
        outside = sum(1 for c in run if not c.in_domain)
        pinned = sum(1 for c in run if c.ratio_pinned)
        spans: dict[str, tuple[float, float]] = {}
        for c in run:
            for name, v in c.conditions.items():
                lo, hi = spans.get(name, (v, v))
                spans[name] = (min(lo, v), max(hi, v))
        kinds = []
        if outside:
            kinds.append(f"{outside} outside the friction model's domain")
        if pinned:
            kinds.append(f"{pinned} with IM >= I_dry (R pinned at 1)")
        seen = ", ".join(f"{n} {lo:g}..{hi:g}" for n, (lo, hi) in spans.items())
        reason = (f"{len(run)} cuts in a row the model does not cover: {'; '.join(kinds)}"
                  + (f"; conditions seen: {seen}" if seen else ""))
        return DriftVerdict(action, marked, reason, len(run), outside, pinned, spans,
                            run[0].started_at if run else None)


__all__ = ["CutSeen", "DriftDetector", "DriftLimits", "DriftVerdict"]
