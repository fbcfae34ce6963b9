"""A model is plausible or it is not used: the check every model passes before the box
doses oil by it, at load (the controller's [models] slots), on roll-out (`fis-update`,
`fis sign`, `fis verify`) and in `fis check`.

- It has a target span: the file's `output.range` (the trainer writes the training
  targets' min and max there), or, for a file without one, the span of its own predictions
  at the conditions of its `training_domain`. A file with neither cannot be checked, and is
  refused: "no range given" must not mean "anything goes".
- The span has a width: a model that predicts one value everywhere (a friction model that
  says 1 N for the lightest and the heaviest cut) tells no cut from another.
- Over its domain (a grid over its input ranges and its training conditions) the output
  stays within half that span of the span (as the validation gate's span check,
  guidelube.fis.gate).
- A friction model's predictions over its domain reach at least two of the configured
  friction levels: one that puts every cut in one level doses the heaviest cut like the
  lightest (or the lightest like the heaviest) and is no model of friction at all.

Plain Python with a bounded number of evaluations (`PLAUSIBLE_CELLS`): the controller's
process does not import numpy, and a hostile file cannot make the check run for long.
"""

from __future__ import annotations

import bisect
import itertools
import math
from collections.abc import Iterator, Sequence
from typing import Any

from guidelube.fis.model import FisModel
from guidelube.source import FRICTION_LEVELS_N

# points x rules x inputs of one plausibility check (scalar evaluations, ~0.1 s worst case)
PLAUSIBLE_CELLS = 2**19
# grid points per input where the budget allows (7**3 = 343 for a three-input model)
PLAUSIBLE_POINTS_PER_INPUT = 7
# how far the output may leave its span, as a fraction of the span (the gate's tolerance)
SPAN_TOLERANCE = 0.5
# the smallest span width, relative to the span's magnitude, that is not a constant
MIN_RELATIVE_WIDTH = 1e-6


def _grid(model: FisModel, per_input: int) -> Iterator[tuple[float, ...]]:
    axes = []
    for inp in model.inputs:
        lo, hi = float(inp.range[0]), float(inp.range[1])
        axes.append([lo + (hi - lo) * k / (per_input - 1) for k in range(per_input)])
    return itertools.product(*axes)


def domain_points(model: FisModel, n_rules: int
                  ) -> tuple[list[tuple[float, ...]], list[tuple[float, ...]]]:
    """The conditions the check evaluates: a grid over the input ranges (corners included)
    and the training conditions (evenly thinned), together at most
    PLAUSIBLE_CELLS / (rules x inputs) points."""
    n = len(model.inputs)
    budget = max(2, PLAUSIBLE_CELLS // max(1, n_rules * n))
    per_input = PLAUSIBLE_POINTS_PER_INPUT
    while per_input > 2 and per_input**n > budget // 2:
        per_input -= 1
    grid = list(itertools.islice(_grid(model, per_input), max(1, budget // 2)))
    trained: list[tuple[float, ...]] = []
    if model.training_domain is not None:
        points = model.training_domain.points
        step = max(1, math.ceil(len(points) / max(1, budget - len(grid))))
        trained = [tuple(float(v) for v in p) for p in points[::step]]
    return grid, trained


def _evaluate(evaluator: Any, points: Sequence[tuple[float, ...]]) -> list[float]:
    out = []
    for p in points:
        v = float(evaluator.evaluate(list(p)).value)
        if not math.isfinite(v):
            raise ValueError(f"output {v} is not finite at {list(p)}")
        out.append(v)
    return out


def _at(model: FisModel, point: tuple[float, ...]) -> str:
    return ", ".join(f"{i.name}={x:.6g}" for i, x in zip(model.inputs, point, strict=True))


def plausibility_problem(
    model: FisModel,
    friction_levels_n: Sequence[float] | None = None,
    evaluator: Any | None = None,
    *,
    excursion: bool = True,
) -> str | None:
    """None when the model may be used; otherwise one line saying why not (the caller
    names the file or slot). `friction_levels_n`: the configured level bounds (the
    source's when not given). `excursion=False` leaves out the half-span excursion (the
    validation gate's rule, applied on roll-out and by `fis check`; the controller's load
    applies the rest, so the shipped faithful model, which swings between grid points but
    replays the source, still loads)."""
    from guidelube.fis.evaluator import Evaluator

    ev = evaluator if evaluator is not None else Evaluator(model)
    grid, trained = domain_points(model, int(getattr(ev, "n_rules", 1)))
    points = grid + trained
    try:
        values = _evaluate(ev, points)
    except Exception as exc:  # noqa: BLE001 - any failure is a refusal, never a crash
        return f"its output cannot be evaluated over its domain ({exc})"
    if model.output.range is not None:
        lo, hi = float(model.output.range[0]), float(model.output.range[1])
        span_from = "output.range"
    elif model.training_domain is not None:
        at_trained = values[len(grid):]
        lo, hi = min(at_trained), max(at_trained)
        span_from = "its predictions at its training_domain (no output.range)"
    else:
        return ("no output.range (the training targets' span) and no training_domain to "
                "derive it from: its predictions cannot be checked for plausibility")
    if not (hi - lo) > MIN_RELATIVE_WIDTH * max(1.0, abs(hi), abs(lo)):
        return (f"the span of {span_from} is {lo:.6g}..{hi:.6g}: no width, a model that "
                "predicts one value everywhere tells no cut from another")
    allowed_lo = lo - SPAN_TOLERANCE * (hi - lo)
    allowed_hi = hi + SPAN_TOLERANCE * (hi - lo)
    kmin = min(range(len(values)), key=values.__getitem__)
    kmax = max(range(len(values)), key=values.__getitem__)
    for k, v in ((kmin, values[kmin]), (kmax, values[kmax])):
        if excursion and not allowed_lo <= v <= allowed_hi:
            return (f"output {v:.6g} at {_at(model, points[k])} leaves the span of "
                    f"{span_from} {lo:.6g}..{hi:.6g} by more than half that span "
                    f"(allowed {allowed_lo:.6g}..{allowed_hi:.6g})")
    if model.role == "friction":
        bounds = list(friction_levels_n if friction_levels_n is not None
                      else FRICTION_LEVELS_N)
        levels = {bisect.bisect_left(bounds, v) + 1 for v in values}
        if len(levels) < 2:
            level = next(iter(levels))
            return (f"its friction predictions over its domain ({values[kmin]:.6g}.."
                    f"{values[kmax]:.6g} N) all fall in level {level} of the configured "
                    f"levels (bounds {', '.join(f'{b:g}' for b in bounds)} N): a model "
                    "that cannot tell a light cut from a heavy one doses every cut alike")
    return None
