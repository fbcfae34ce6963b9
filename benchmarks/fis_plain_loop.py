"""The floor for `Evaluator.evaluate`: a straightforward plain-Python loop, same contract.

Why it is fair (issue 29): it does everything `evaluate` promises the controller and
nothing more, the way a competent engineer writes it in an afternoon, with no tricks a
reader would have to be shown:
- the inputs in the model's order (the controller's call; `evaluate` also takes a mapping
  and pays a type check for it), each converted with float(), refused if not finite with a
  message naming the input, clamped to its range with the given value reported, and taken
  as ln(x) where the input's transform is "log" (issue 25's power-law model);
- the memberships once per input, the bell written inline (the textbook formula, no call
  per MF), a Gaussian the same way;
- one pass over the grid's rules (itertools.product of the membership lists, in the grid's
  rule order), each rule's firing the product of its memberships (math.prod), its
  consequent p . u + r (zero order: r), accumulated into numerator and firing total;
- a total that is not > 0 refused (no rule fires), else (value, extrapolated, clamped,
  total) returned as a plain tuple: cheaper to build than `evaluate`'s named tuple, so the
  floor is, if anything, favoured.
What it leaves out is what the shipped models do not use (rule lists, NOT, OR, weights,
the other MF types): it refuses a model that has them, so it is never compared on one.

Three straightforward shapes, all reported; the cheapest of them, per model, is the floor:
- `plain_loop_factory`: itertools.product over the membership lists and math.prod;
- `nested_loop_factory`: index loops, rule by rule and input by input;
- `lean_loop_factory`: the loops written out with no helper call and no comprehension
  (each costs a function call in CPython 3.11): what issue 29's reviewer measured, and the
  cheapest of the three on every shipped model.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable, Sequence

from guidelube.fis import FisEvaluationError, FisModel

PlainResult = tuple[float, bool, dict[str, float], float]
PlainFn = Callable[[Sequence[float]], PlainResult]


def _parts(model: FisModel) -> tuple[list[str], list[tuple[float, float, bool]],
                                      list[tuple[str, list[tuple[float, ...]]]],
                                      list[tuple[tuple[float, ...], float]]]:
    rules = model.rules
    if not getattr(rules, "grid", False):
        raise ValueError(f"{model.name}: the plain loop covers grid models only")
    names = [i.name for i in model.inputs]
    inputs = [(float(i.range[0]), float(i.range[1]), i.transform == "log") for i in model.inputs]
    mfs: list[tuple[str, list[tuple[float, ...]]]] = []
    for inp in model.inputs:
        kinds = {mf.type for mf in inp.mfs}
        if kinds == {"gbellmf"}:  # (a, 2b, c)
            mfs.append(("bell", [(float(m.params[0]), 2.0 * float(m.params[1]),
                                  float(m.params[2])) for m in inp.mfs]))
        elif kinds == {"gaussmf"}:  # (sigma, c)
            mfs.append(("gauss", [(float(m.params[0]), float(m.params[1])) for m in inp.mfs]))
        else:
            raise ValueError(f"{model.name}: the plain loop has no {sorted(kinds)}")
    consequents = [(tuple(float(v) for v in c[:-1]) if model.order == 1 else (), float(c[-1]))
                   for c in rules.consequents]  # type: ignore[union-attr]
    return names, inputs, mfs, consequents


def _bell_guarded(x: float, a: float, b2: float, c: float) -> float:
    try:
        return 1.0 / (1.0 + abs((x - c) / a) ** b2)
    except OverflowError:
        return 0.0


def _memberships(kind: str, params: list[tuple[float, ...]], x: float) -> list[float]:
    if kind == "bell":
        try:
            return [1.0 / (1.0 + abs((x - c) / a) ** b2) for a, b2, c in params]
        except OverflowError:  # |t|^2b past the float range: that MF is 0 (not on shipped models)
            return [_bell_guarded(x, a, b2, c) for a, b2, c in params]
    return [math.exp(-((x - c) ** 2) / (2.0 * s * s)) for s, c in params]


def plain_loop_factory(model: FisModel) -> PlainFn:
    """The floor: inputs checked, clamped and transformed, memberships once per input, one
    pass over the rules with itertools.product and math.prod."""
    names, inputs, mfs, consequents = _parts(model)
    n = len(names)

    def evaluate(values: Sequence[float]) -> PlainResult:
        if len(values) != n:
            raise FisEvaluationError(f"expected {n} inputs, got {len(values)}")
        u = []
        clamped = {}
        for name, v, (lo, hi, log) in zip(names, values, inputs, strict=True):
            x = float(v)
            if not math.isfinite(x):
                raise FisEvaluationError(f"input {name} = {x}: must be finite")
            if x < lo:
                clamped[name] = x
                x = lo
            elif x > hi:
                clamped[name] = x
                x = hi
            u.append(math.log(x) if log else x)
        mus = [_memberships(kind, params, x) for (kind, params), x in zip(mfs, u, strict=True)]
        num = den = 0.0
        for ws, (coefs, const) in zip(itertools.product(*mus), consequents, strict=True):
            w = math.prod(ws)
            z = const
            for c, x in zip(coefs, u):  # noqa: B905 (zero order: no coefficients)
                z += c * x
            num += w * z
            den += w
        if not den > 0.0:
            raise FisEvaluationError("no rule fires")
        return num / den, bool(clamped), clamped, den

    return evaluate


def nested_loop_factory(model: FisModel) -> PlainFn:
    """The second shape: index loops, rule by rule and input by input."""
    names, inputs, mfs, consequents = _parts(model)
    n = len(names)
    grid = list(itertools.product(*(range(len(p)) for _, p in mfs)))

    def evaluate(values: Sequence[float]) -> PlainResult:
        if len(values) != n:
            raise FisEvaluationError(f"expected {n} inputs, got {len(values)}")
        u = [0.0] * n
        clamped = {}
        for i in range(n):
            x = float(values[i])
            if not math.isfinite(x):
                raise FisEvaluationError(f"input {names[i]} = {x}: must be finite")
            lo, hi, log = inputs[i]
            if x < lo or x > hi:
                clamped[names[i]] = x
                x = min(max(x, lo), hi)
            u[i] = math.log(x) if log else x
        mus = [_memberships(mfs[i][0], mfs[i][1], u[i]) for i in range(n)]
        num = den = 0.0
        for r in range(len(grid)):
            w = 1.0
            for i in range(n):
                w *= mus[i][grid[r][i]]
            coefs, z = consequents[r]
            for i in range(len(coefs)):
                z += coefs[i] * u[i]
            num += w * z
            den += w
        if not den > 0.0:
            raise FisEvaluationError("no rule fires")
        return num / den, bool(clamped), clamped, den

    return evaluate


def lean_loop_factory(model: FisModel) -> PlainFn:
    """The third shape: every loop written out in the one function, nothing called per
    input or per rule but the math module."""
    names, inputs, mfs, consequents = _parts(model)
    n = len(names)
    grid = list(itertools.product(*(range(len(p)) for _, p in mfs)))
    rules = [(idx, coefs, const) for idx, (coefs, const) in zip(grid, consequents, strict=True)]
    isfinite, log, exp = math.isfinite, math.log, math.exp

    def evaluate(values: Sequence[float]) -> PlainResult:
        if len(values) != n:
            raise FisEvaluationError(f"expected {n} inputs, got {len(values)}")
        u = []
        clamped = {}
        for i in range(n):
            x = float(values[i])
            if not isfinite(x):
                raise FisEvaluationError(f"input {names[i]} = {x}: must be finite")
            lo, hi, is_log = inputs[i]
            if x < lo:
                clamped[names[i]] = x
                x = lo
            elif x > hi:
                clamped[names[i]] = x
                x = hi
            u.append(log(x) if is_log else x)
        mus = []
        for i in range(n):
            x = u[i]
            kind, params = mfs[i]
            row = []
            if kind == "bell":
                for a, b2, c in params:
                    try:
                        row.append(1.0 / (1.0 + abs((x - c) / a) ** b2))
                    except OverflowError:
                        row.append(0.0)
            else:
                for s, c in params:
                    row.append(exp(-((x - c) ** 2) / (2.0 * s * s)))
            mus.append(row)
        num = den = 0.0
        for idx, coefs, const in rules:
            w = 1.0
            for i in range(n):
                w *= mus[i][idx[i]]
            z = const
            for i in range(len(coefs)):
                z += coefs[i] * u[i]
            num += w * z
            den += w
        if not den > 0.0:
            raise FisEvaluationError("no rule fires")
        return num / den, bool(clamped), clamped, den

    return evaluate
