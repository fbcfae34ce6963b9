"""The source's lathe (OKUMA LB15-II, BRIEF section 6) as plain constants, on the ground
floor: the config's defaults, the plausibility gate's levels, and what the trainer's level
counts use without importing the config models."""

from __future__ import annotations

# upper bounds of the friction levels, N, and the base pump ON time of each level, s
FRICTION_LEVELS_N: tuple[float, ...] = (515.0, 530.0, 545.0, 560.0)
BASE_PRI_S: tuple[float, ...] = (10.0, 15.0, 20.0, 25.0, 30.0)
