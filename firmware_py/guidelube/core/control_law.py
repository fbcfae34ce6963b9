"""The control law of BRIEF section 6: friction level -> base PRI, current ratio R, PRI, oil.

Arithmetic that the source states in decimal (R cut to two decimals, PRI rounded half to
even) is done in `decimal`, so 25 x 0.98 is exactly 24.5 and rounds to 24, not to whatever
the nearest binary float happens to do.
"""

from __future__ import annotations

import math
from bisect import bisect_left
from dataclasses import asdict, dataclass
from decimal import ROUND_DOWN, ROUND_HALF_EVEN, Decimal
from typing import Any, Literal

from guidelube.config.control import ControlConfig
from guidelube.errors import InputError

Mode = Literal["smart", "ordinary"]
_DEFAULT = ControlConfig()


@dataclass(frozen=True)
class Decision:
    """What to do in one lubrication cycle, and why."""

    level: int | None  # friction level 1..n; None in ordinary mode
    base_pri_s: float
    ratio: float
    pri_s: float  # pump ON time
    oil_ml: float
    mode: Mode
    pause_s: float
    # The level of the predicted friction alone, and the margin that may have raised it
    # (records written before the margin existed load with these defaults).
    unmargined_level: int | None = None
    friction_margin_n: float = 0.0

    @property
    def margin_raised(self) -> bool:
        """True when the friction margin gave a higher level than the prediction alone."""
        return (
            self.level is not None
            and self.unmargined_level is not None
            and self.level != self.unmargined_level
        )

    def to_dict(self) -> dict[str, Any]:
        return {**asdict(self), "margin_raised": self.margin_raised}

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> Decision:
        return cls(**{k: v for k, v in data.items() if k != "margin_raised"})


def _check(name: str, value: float, *, positive: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise InputError(f"{name} = {value!r}: must be a number")
    if not math.isfinite(value):
        raise InputError(f"{name} = {value}: must be a finite number")
    if positive and value <= 0:
        raise InputError(f"{name} = {value}: must be > 0")
    if value < 0:
        raise InputError(f"{name} = {value}: must be >= 0")
    return float(value)


def _dec(value: float) -> Decimal:
    # repr is the shortest string that round-trips: 0.98 stays 0.98, not 0.97999...
    return Decimal(repr(float(value)))


def friction_level(friction_n: float, control: ControlConfig = _DEFAULT) -> int:
    """Level 1..n of a dry friction force. Intervals are half-open, lower bound excluded:
    F <= 515 -> 1, 515 < F <= 530 -> 2, ..., F > 560 -> 5 (closing the source's gaps)."""
    f = _check("friction_n", friction_n)
    return bisect_left(control.friction_levels_n, f) + 1


def base_pri_s(level: int, control: ControlConfig = _DEFAULT) -> float:
    if not 1 <= level <= len(control.base_pri_s):
        raise InputError(f"level = {level}: must be 1..{len(control.base_pri_s)}")
    return control.base_pri_s[level - 1]


def current_ratio(current_a: float, dry_current_a: float, decimals: int = 2) -> float:
    """R = IM / I_dry when IM < I_dry (oil still present), else 1 (running dry).

    Cut, not rounded, to `decimals` (2.58 / 2.62 -> 0.98). Kept at least one step above 0,
    so that a tiny measured current cannot turn the pump off altogether.
    """
    im = _check("current_a", current_a, positive=True)
    idry = _check("dry_current_a", dry_current_a, positive=True)
    if im >= idry:
        return 1.0
    step = Decimal(1).scaleb(-decimals)
    r = (_dec(im) / _dec(idry)).quantize(step, rounding=ROUND_DOWN)
    return float(max(r, step))


def round_to_resolution(seconds: float, resolution_s: float) -> float:
    """Round half to even to the pump's time resolution (1 s by default)."""
    res = _dec(resolution_s)
    steps = (_dec(seconds) / res).quantize(Decimal(1), rounding=ROUND_HALF_EVEN)
    return float(steps * res)


def oil_ml(on_s: float, flow_ml_min: float) -> float:
    """Oil delivered by `on_s` seconds of pump ON time (108 ml/min -> 1.8 ml/s)."""
    on = _check("on_s", on_s)
    flow = _check("flow_ml_min", flow_ml_min, positive=True)
    return float(_dec(on) * _dec(flow) / Decimal(60))


def resolve_friction_margin(
    control: ControlConfig, residual_quantiles: dict[str, float] | None
) -> tuple[float, str]:
    """The friction margin in newtons, and where it came from. `residual_quantiles` are the
    friction model's absolute held-out residuals (its file's validation), or None."""
    if control.friction_margin != "auto":
        return float(control.friction_margin), "configured"
    q = control.friction_margin_quantile
    if residual_quantiles is None:
        return 0.0, "auto: the friction model carries no validation residuals: no margin"
    if q == "safe":
        if "safe" in residual_quantiles:
            return float(residual_quantiles["safe"]), (
                "auto: the model's safe margin (at most 1 in 20 held-out under-predictions "
                "exceed it)")
        return float(residual_quantiles["p95"]), (
            "auto: p95 of the model's held-out residuals (the file has no safe margin)")
    return float(residual_quantiles[q]), f"auto: {q} of the model's held-out residuals"


def decide(
    friction_n: float,
    current_a: float,
    dry_current_a: float,
    control: ControlConfig = _DEFAULT,
    friction_margin_n: float | None = None,
) -> Decision:
    """Smart-mode decision for one cycle from F_dry, IM and I_dry.

    The friction margin (`friction_margin_n`, else the config's number) stands for the
    model's error: the true friction may be up to F_dry + margin, so that is what picks the
    level. It only ever raises a level. An "auto" margin must be resolved by the caller,
    from the model (resolve_friction_margin)."""
    if friction_margin_n is None:
        if control.friction_margin == "auto":
            raise InputError(
                'friction_margin = "auto" needs the friction model\'s validation residuals '
                "(resolve it from the model, or give the margin in newtons)"
            )
        friction_margin_n = float(control.friction_margin)
    margin = _check("friction_margin_n", friction_margin_n)
    unmargined = friction_level(friction_n, control)
    level = friction_level(friction_n + margin, control) if margin else unmargined
    base = base_pri_s(level, control)
    ratio = current_ratio(current_a, dry_current_a, control.ratio_decimals)
    pri = round_to_resolution(float(_dec(base) * _dec(ratio)), control.time_resolution_s)
    # A cycle always pumps at least one resolution step and never more than its base.
    pri = min(max(pri, control.time_resolution_s), base)
    return Decision(
        level=level,
        base_pri_s=base,
        ratio=ratio,
        pri_s=pri,
        oil_ml=oil_ml(pri, control.pump_flow_ml_min),
        mode="smart",
        pause_s=control.pause_s,
        unmargined_level=unmargined,
        friction_margin_n=margin,
    )


def highest_level_decision(control: ControlConfig = _DEFAULT) -> Decision:
    """The most oil the law gives (over-temperature, or a machine we cannot read)."""
    level = len(control.base_pri_s)
    base = control.base_pri_s[-1]
    return Decision(
        level=level,
        base_pri_s=base,
        ratio=1.0,
        pri_s=base,
        oil_ml=oil_ml(base, control.pump_flow_ml_min),
        mode="smart",
        pause_s=control.pause_s,
    )


def ordinary_decision(control: ControlConfig = _DEFAULT) -> Decision:
    """The machine maker's timer (30 s ON, 300 s OFF): the comparison and the safe fallback."""
    on = control.ordinary_on_s
    return Decision(
        level=None,
        base_pri_s=on,
        ratio=1.0,
        pri_s=on,
        oil_ml=oil_ml(on, control.pump_flow_ml_min),
        mode="ordinary",
        pause_s=control.ordinary_off_s,
    )
