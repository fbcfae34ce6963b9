"""Units as CNC servers declare them, converted to the controller's (rpm, mm/rev, mm/min).
An unknown unit is a refusal (the value is unknown), never a guess."""

from __future__ import annotations

import re


class UnitRefused(ValueError):
    """A unit the bridge does not know for that quantity."""


def _norm(unit: str) -> str:
    return re.sub(r"\s+", "", unit).replace("⁻¹", "-1").lower()


# spindle speed -> factor to rpm
SPEED = {"rpm": 1.0, "1/min": 1.0, "min-1": 1.0, "/min": 1.0, "r/min": 1.0,
         "revolution/minute": 1.0, "rev/min": 1.0, "1/s": 60.0, "revolution/second": 60.0,
         "rev/s": 60.0, "hz": 60.0}
# path feed rate -> factor to mm/min
FEED = {"mm/min": 1.0, "millimeter/minute": 1.0, "mm/s": 60.0, "millimeter/second": 60.0,
        "m/min": 1000.0, "meter/minute": 1000.0, "in/min": 25.4, "inch/minute": 25.4}
# feed per revolution -> factor to mm/rev
FEED_PER_REV = {"mm/rev": 1.0, "mm/r": 1.0, "mm/u": 1.0, "millimeter/revolution": 1.0,
                "in/rev": 25.4, "inch/revolution": 25.4}
# override -> factor to percent
PERCENT = {"%": 1.0, "percent": 1.0, "": 1.0}


def convert(value: float, unit: str, table: dict[str, float], quantity: str) -> float:
    factor = table.get(_norm(unit))
    if factor is None:
        raise UnitRefused(f"{quantity} in unit {unit[:40]!r}: not a unit guidelube knows "
                          f"(known: {', '.join(sorted(k for k in table if k))})")
    return float(value) * factor
