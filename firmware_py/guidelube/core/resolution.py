"""Each reported value rounded to its resolution (telemetry, lube events): what a sensor or
an estimate can resolve, not the float noise of scaling (a feed read as a float32 is
0.10000000149011612). The resolutions are declared in the schemas' descriptions
(guidelube.mqtt.payloads.TelemetryPayload, LubeEvent); a test checks the two agree."""

from __future__ import annotations

import math
from typing import Any

# decimals each telemetry value is rounded to (its resolution)
TELEMETRY_DECIMALS = {"im_a": 3, "i_dry_a": 3, "f_dry_n": 1, "pri_s": 2}
CONDITION_DECIMALS = {"speed_rpm": 0, "doc_mm": 3, "feed_mm_rev": 3}
# decimals of each number of a lube event (event/lube) and of its would-be decision
LUBE_DECIMALS = {"pri_s": 2, "oil_ml": 2, "base_pri_s": 2, "ratio": 4, "on_s": 2,
                 "speed_rpm": 0, "doc_mm": 3, "feed_mm_rev": 3, "im_a": 3,
                 "dry_current_a": 3, "dry_friction_n": 1, "friction_margin_n": 1,
                 "run_s": 1, "baseline_ml": 1}
SHADOW_DECIMALS = {"pri_s": 2, "oil_ml": 2, "base_pri_s": 2, "ratio": 4, "pause_s": 1,
                   "friction_margin_n": 1}
UNIT_DECIMALS = {"A": 3, "mA": 3, "V": 3, "mV": 1, "°C": 1, "degC": 1, "C": 1, "K": 1,
                 "rpm": 0, "mm": 3, "mm/rev": 3, "N": 1, "bar": 2, "%": 1}


def _round(value: Any, decimals: int | None) -> Any:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        return value
    if decimals is None:
        return float(f"{value:.6g}")
    out = round(float(value), decimals)
    return out if out != 0 else 0.0  # no "-0.0"


def round_telemetry(body: dict[str, Any], signal_units: dict[str, str]) -> dict[str, Any]:
    """A copy of a telemetry body with every number rounded to its resolution: currents to
    the mA, forces to 0.1 N, signals by their unit (what a sensor can resolve, not the
    float noise of scaling)."""
    out = dict(body)
    for key, decimals in TELEMETRY_DECIMALS.items():
        if key in out:
            out[key] = _round(out[key], decimals)
    if isinstance(out.get("conditions"), dict):
        out["conditions"] = {k: _round(v, CONDITION_DECIMALS.get(k)) if k != "source" else v
                             for k, v in out["conditions"].items()}
    if isinstance(out.get("signals"), dict):
        out["signals"] = {name: _round(v, UNIT_DECIMALS.get(signal_units.get(name, ""), None))
                          for name, v in out["signals"].items()}
    return out


def _round_float(value: Any, decimals: int) -> Any:
    # an integer is exact already: it stays an integer (20, not 20.0)
    return value if isinstance(value, int) else _round(value, decimals)


def round_lube_event(body: dict[str, Any]) -> dict[str, Any]:
    """A copy of a lube event with every number rounded to the resolution its schema
    declares, the would-be decision of a shadow cycle included."""
    out = dict(body)
    for key, decimals in LUBE_DECIMALS.items():
        if key in out:
            out[key] = _round_float(out[key], decimals)
    if isinstance(out.get("shadow"), dict):
        out["shadow"] = {k: _round_float(v, SHADOW_DECIMALS[k]) if k in SHADOW_DECIMALS
                         else v for k, v in out["shadow"].items()}
    return out
