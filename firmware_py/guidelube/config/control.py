"""Config of the control law ([control]) and of the friction estimator ([friction]).

Defaults are the source's (BRIEF sections 4 and 6): the OKUMA LB15-II lathe's friction
levels, base pump response intervals, pause, pump flow, and its guideway statics.
"""

from __future__ import annotations

import math
from typing import Any, Literal

from pydantic import Field, field_validator, model_validator
from pydantic_core import PydanticCustomError

from guidelube import source
from guidelube.config.base import Section

# Far beyond any sensible margin (the source's levels are 15 N wide); a typo, not a choice.
MAX_FRICTION_MARGIN_N = 1000.0


class ControlConfig(Section):
    friction_levels_n: tuple[float, ...] = source.FRICTION_LEVELS_N
    """Upper bounds of the friction levels, N, strictly increasing. Level k (1-based)
    covers (bound[k-2], bound[k-1]]; the last level is everything above the last bound."""
    base_pri_s: tuple[float, ...] = source.BASE_PRI_S
    """Base pump response interval (pump ON time) of each friction level, s: one more
    value than friction_levels_n, never decreasing."""
    pause_s: float = Field(300.0, gt=0, le=86_400)
    """Pause between two pump cycles in smart mode, s."""
    pump_flow_ml_min: float = Field(108.0, gt=0, le=10_000)
    """Oil the pump delivers while ON, ml/min (turns pump time into oil volume)."""
    time_resolution_s: float = Field(1.0, gt=0, le=60)
    """Resolution of the PRI, s: the PRI is rounded to it (half to even)."""
    ratio_decimals: int = Field(2, ge=0, le=6)
    """Decimals the ratio R = IM / I_dry is cut to before it scales the base PRI."""
    ordinary_on_s: float = Field(30.0, gt=0, le=3_600)
    """Pump ON time of the maker's timer (ordinary mode and every fallback), s."""
    ordinary_off_s: float = Field(300.0, gt=0, le=86_400)
    """Pause of the maker's timer (ordinary mode and every fallback), s."""
    friction_margin: float | Literal["auto"] = 0.0
    """Friction margin, N, or "auto": a predicted F_dry within this margin below a level
    boundary gets the level of F_dry + margin (more oil). "auto" takes it from the
    friction model's held-out residuals (its `validation`, quantile friction_margin_quantile);
    a model without them gets no margin, and the decision says so."""
    friction_margin_quantile: Literal["safe", "p50", "p90", "p95", "max"] = "safe"
    """Which margin "auto" takes from the model's validation: "safe" (the default) the
    margin the trainer chose so that at most 1 in 20 held-out under-predictions exceed it
    (interior and extrapolation folds; its `validation.safe_margin`, p95 for a file
    without one), or a quantile of the absolute held-out residuals."""

    @field_validator("friction_margin", mode="before")
    @classmethod
    def _margin(cls, value: Any) -> Any:
        if isinstance(value, str) and value == "auto":
            return value
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise PydanticCustomError("margin", 'must be a number of newtons or "auto"')
        if not math.isfinite(value):
            raise PydanticCustomError("finite", "must be a finite number")
        if value < 0:
            raise PydanticCustomError("margin_ge", "must be >= 0")
        if value > MAX_FRICTION_MARGIN_N:
            raise PydanticCustomError("margin_le", f"must be <= {MAX_FRICTION_MARGIN_N:g}")
        return float(value)

    @field_validator("friction_levels_n", "base_pri_s")
    @classmethod
    def _finite(cls, values: tuple[float, ...]) -> tuple[float, ...]:
        for v in values:
            if not math.isfinite(v):
                raise ValueError(f"{v} is not a finite number")
        return values

    @model_validator(mode="after")
    def _levels_consistent(self) -> ControlConfig:
        bounds = self.friction_levels_n
        if any(a >= b for a, b in zip(bounds, bounds[1:], strict=False)):
            raise ValueError(f"friction_levels_n = {list(bounds)}: must be strictly increasing")
        if len(self.base_pri_s) != len(bounds) + 1:
            raise ValueError(
                f"base_pri_s has {len(self.base_pri_s)} values: must have one more than "
                f"friction_levels_n ({len(bounds) + 1})"
            )
        pris = self.base_pri_s
        if any(p < self.time_resolution_s for p in pris):
            raise ValueError(
                f"base_pri_s = {list(pris)}: every value must be >= time_resolution_s "
                f"({self.time_resolution_s})"
            )
        # more friction never gets less oil
        if any(a > b for a, b in zip(pris, pris[1:], strict=False)):
            raise ValueError(f"base_pri_s = {list(pris)}: must not decrease from level to level")
        return self

    @property
    def max_pri_s(self) -> float:
        return max(max(self.base_pri_s), self.ordinary_on_s)


class FrictionConfig(Section):
    """Statics of the moving table on its inclined slideways (BRIEF section 4).

    F = mu * (cw * W + c_ft * Ft + c_fl * FL + c_fr * Fr), for X with W1 and Z with W2.
    The geometric coefficients belong to one machine; another needs its own.
    """

    w1_n: float = Field(3825.6, gt=0, description="weight of the turret assembly (X axis), N")
    w2_n: float = Field(4738.1, gt=0, description="weight of the whole carriage (Z axis), N")
    static_coefficient: float = Field(0.095, gt=0, le=2)
    """Static friction coefficient mu_s of the slideways."""
    kinetic_coefficient: float = Field(0.075, gt=0, le=2)
    """Kinetic friction coefficient mu_k of the slideways."""
    x_coefficients: tuple[float, float, float, float] = (1.14, 3.25, 0.32, -1.62)
    """Geometric coefficients (cw, c_ft, c_fl, c_fr) of the X axis statics."""
    z_coefficients: tuple[float, float, float, float] = (1.46, 2.58, -2.27, -0.87)
    """Geometric coefficients (cw, c_ft, c_fl, c_fr) of the Z axis statics."""
