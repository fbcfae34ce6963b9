"""The regression baselines every search compares against, written as FIS models too.

- Linear regression is a one-rule first-order Takagi-Sugeno model: one MF per input that
  is positive over the whole range (a wide bell), so the rule always has the full weight
  and the output is its linear consequent.
- Quadratic regression (1, x_i, x_i x_j for i <= j: 10 terms for three inputs) is not a
  one-rule model, and the file cannot hold polynomial terms. It is held exactly, inside
  the input ranges, by a [2 2 ... 2] grid of first-order rules over triangular MFs that
  are linear across the range (low = (hi - x) / span, high = (x - lo) / span: they sum to
  1, so each rule's weight is a product of such terms). With z_i = high_i:
      constant c0, linear b_j z_j:  every rule gets q = c0, p_j = b_j;
      a_ij z_i z_j (i <= j):        z_i = sum of the weights of the rules with high_i,
                                    so those rules get p_j += a_ij.
  The evaluator clamps inputs to the declared ranges, so outside them the file gives the
  value at the nearest edge (flagged extrapolated), not the polynomial's continuation.

- The power laws (the Kienzle form of cutting-force models) are the same two shapes on
  the logs of the inputs: `power` is linear in ln S, ln DOC, ln f (a one-rule model whose
  inputs carry `"transform": "log"` in the file, which the edge evaluator applies),
  `power_pairs` adds the products ln x_i ln x_j (i < j, no squares: the interactions),
  held like the quadratic by a [2 2 2] grid over the logs.

All are fitted by least squares on the normalised inputs (centred target, the same tiny
relative ridge as the faithful set-up) and are never premise-tuned. `continuation` gives a
baseline's own closed form anywhere, which is what the extrapolation folds score: the
grid forms hold the polynomial exactly only inside the range (their triangles end there).
"""

from __future__ import annotations

import numpy as np

from guidelube_tools.anfis.init import training_range
from guidelube_tools.anfis.mfs import FloatArray, grid_params
from guidelube_tools.anfis.network import Anfis, grid_rules

BASELINE_RIDGE = 1e-9
# 2^n rules hold the quadratic: beyond this many inputs it is not offered
MAX_QUADRATIC_INPUTS = 8


def _lstsq(features: FloatArray, y: FloatArray, ridge: float) -> FloatArray:
    mean = float(np.mean(y))
    gram = features.T @ features
    gram[np.diag_indices_from(gram)] += max(ridge, 1e-12) * features.shape[0]
    coef = np.linalg.lstsq(gram, features.T @ (y - mean), rcond=None)[0]
    coef[0] += mean  # the first feature is the constant
    return coef


def _pairs(n: int) -> list[tuple[int, int]]:
    return [(i, j) for i in range(n) for j in range(i, n)]


def _cross_pairs(n: int) -> list[tuple[int, int]]:
    return [(i, j) for i in range(n) for j in range(i + 1, n)]


def quadratic_features(z: FloatArray, squares: bool = True) -> FloatArray:
    n = z.shape[1]
    pairs = _pairs(n) if squares else _cross_pairs(n)
    cols = [np.ones(z.shape[0]), *(z[:, i] for i in range(n)),
            *(z[:, i] * z[:, j] for i, j in pairs)]
    return np.column_stack(cols)


def fit_linear(x: FloatArray, y: FloatArray, ridge: float = BASELINE_RIDGE) -> Anfis:
    lo, span = training_range(x)
    z = (x - lo) / span
    coef = _lstsq(np.column_stack([np.ones(z.shape[0]), z]), y, ridge)
    n = x.shape[1]
    model = Anfis(mf_type="gbellmf", premise=[grid_params("gbellmf", 1) for _ in range(n)],
                  rules=grid_rules([1] * n), order=1, lo=lo, span=span)
    model.consequent = np.array([[*coef[1:], coef[0]]])
    return model


def fit_quadratic(x: FloatArray, y: FloatArray, ridge: float = BASELINE_RIDGE,
                  squares: bool = True) -> Anfis:
    lo, span = training_range(x)
    z = (x - lo) / span
    n = x.shape[1]
    coef = _lstsq(quadratic_features(z, squares), y, ridge)
    c0, b, a = coef[0], coef[1:1 + n], coef[1 + n:]
    rules = grid_rules([2] * n)
    cons = np.zeros((rules.shape[0], n + 1))
    cons[:, :n] = b[None, :]
    cons[:, n] = c0
    for (i, j), a_ij in zip(_pairs(n) if squares else _cross_pairs(n), a, strict=True):
        cons[rules[:, i] == 1, j] += a_ij
    tri = np.array([[-1.0, 0.0, 1.0], [0.0, 1.0, 2.0]])  # low, high in normalised units
    model = Anfis(mf_type="trimf", premise=[tri.copy() for _ in range(n)], rules=rules,
                  order=1, lo=lo, span=span)
    model.consequent = cons
    return model


def fit_power(x: FloatArray, y: FloatArray, ridge: float = BASELINE_RIDGE) -> Anfis:
    """y linear in ln x (the model's inputs are marked log: predict takes raw x)."""
    model = fit_linear(np.log(x), y, ridge)
    model.log_inputs = True
    return model


def fit_power_pairs(x: FloatArray, y: FloatArray, ridge: float = BASELINE_RIDGE) -> Anfis:
    """y linear in ln x_i and ln x_i ln x_j (i < j)."""
    model = fit_quadratic(np.log(x), y, ridge, squares=False)
    model.log_inputs = True
    return model


BASELINES = {"linear": fit_linear, "quadratic": fit_quadratic, "power": fit_power,
             "power_pairs": fit_power_pairs}
# the baselines on the logs of the inputs: offered only when every input is above 0
LOG_BASELINES = frozenset({"power", "power_pairs"})
BASELINE_LABELS = {"linear": "linear regression", "quadratic": "quadratic regression",
                   "power": "power law (linear in the logs)",
                   "power_pairs": "power law with interactions (logs and their products)"}


def _features(z: FloatArray, terms: str) -> FloatArray:
    if terms == "linear":
        return np.column_stack([np.ones(z.shape[0]), z])
    return quadratic_features(z, squares=terms == "quadratic")


def _poly_value(x: FloatArray, y: FloatArray, at: FloatArray, terms: str) -> FloatArray:
    lo, span = training_range(x)
    coef = _lstsq(_features((x - lo) / span, terms), y, BASELINE_RIDGE)
    return _features((at - lo) / span, terms) @ coef


def quadratic_value(x: FloatArray, y: FloatArray, at: FloatArray,
                    squares: bool = True) -> FloatArray:
    """The plain polynomial fit evaluated at `at` (its continuation outside the range;
    the tests' check of the FIS form)."""
    return _poly_value(x, y, at, "quadratic" if squares else "pairs")


# baseline -> (inputs in logs, the polynomial's terms): the same least squares as its fit
_CLOSED_FORMS = {"linear": (False, "linear"), "quadratic": (False, "quadratic"),
                 "power": (True, "linear"), "power_pairs": (True, "pairs")}


def continuations(name: str, x: FloatArray, y: FloatArray, trains: FloatArray) -> FloatArray:
    """Baseline `name` fitted on each fold's training rows (`trains`: (F, N) bool) and
    evaluated by its closed form on every row: (F, N), as `continuation` fold by fold, in
    one batched solve (the search scores every baseline on 40-odd folds). A fold whose
    system numpy cannot solve in the batch (an input with one level in it: no span) is
    fitted alone, as `continuation` does, and is NaN where that fails too."""
    if name not in _CLOSED_FORMS:
        raise ValueError(f"no baseline {name!r}")
    logs, terms = _CLOSED_FORMS[name]
    z = np.log(x) if logs else x
    w = trains.astype(np.float64)
    inside = trains[:, :, None]
    lo = np.where(inside, z[None], np.inf).min(axis=1)
    span = np.where(inside, z[None], -np.inf).max(axis=1) - lo
    zn = (z[None] - lo[:, None, :]) / span[:, None, :]  # (F, N, n)
    n = z.shape[1]
    pairs = _pairs(n) if terms == "quadratic" else _cross_pairs(n) if terms == "pairs" else []
    cols = [np.ones(zn.shape[:2]), *(zn[:, :, i] for i in range(n)),
            *(zn[:, :, i] * zn[:, :, j] for i, j in pairs)]
    a = np.stack(cols, axis=-1)  # (F, N, P)
    rows = w.sum(axis=1)
    mean = (w * y).sum(axis=1) / rows
    aw = a * w[:, :, None]
    gram = np.matmul(aw.transpose(0, 2, 1), a)
    gram[:, np.arange(a.shape[2]), np.arange(a.shape[2])] += (
        max(BASELINE_RIDGE, 1e-12) * rows)[:, None]
    rhs = np.matmul(aw.transpose(0, 2, 1), (y[None] - mean[:, None])[:, :, None])
    try:
        coef = np.linalg.solve(gram, rhs)[:, :, 0]
    except np.linalg.LinAlgError:
        coef = None
    if coef is None or not np.all(np.isfinite(coef)):
        return np.stack([_alone(name, x[t], y[t], x) for t in trains])
    coef[:, 0] += mean
    return np.matmul(a, coef[:, :, None])[:, :, 0]


def _alone(name: str, x: FloatArray, y: FloatArray, at: FloatArray) -> FloatArray:
    """One fold's continuation; NaN where numpy cannot solve it (the fold then scores inf,
    so the baseline loses it instead of stopping the search)."""
    try:
        return continuation(name, x, y, at)
    except np.linalg.LinAlgError:
        return np.full(at.shape[0], np.nan)


def continuation(name: str, x: FloatArray, y: FloatArray, at: FloatArray) -> FloatArray:
    """Baseline `name` fitted on x, y, evaluated by its own closed form at `at` (inside
    the range the same values as its FIS form; outside it, the polynomial's continuation,
    which the grid form's triangles do not give). The same least squares as the fit, on
    plain arrays: the search calls it once per fold."""
    if name not in _CLOSED_FORMS:
        raise ValueError(f"no baseline {name!r}")
    logs, terms = _CLOSED_FORMS[name]
    if logs:
        return _poly_value(np.log(x), y, np.log(at), terms)
    return _poly_value(x, y, at, terms)


__all__ = ["BASELINES", "BASELINE_LABELS", "LOG_BASELINES", "continuation", "continuations",
           "fit_linear",
           "fit_power", "fit_power_pairs", "fit_quadratic", "quadratic_value"]
