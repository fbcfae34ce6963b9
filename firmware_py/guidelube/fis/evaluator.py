"""Evaluation of a Takagi-Sugeno model: clamp, fuzzify, fire the rules, weighted average.

Pure (the controller imports this; no scipy, no scikit-fuzzy). Two paths give the same
numbers:
- `evaluate_batch(X)` works on numpy arrays, in chunks so memory stays bounded for any N;
- `evaluate(values)` is the controller's once-per-cycle call. numpy's per-call overhead
  dominates at one sample, so it runs a precomputed plain-Python path (math module,
  tuples, one pass over the rules) that the benchmark shows is faster there. Building an
  Evaluator and calling `evaluate` import no numpy at all (the controller's memory and
  start-up budget): the batch tables are made, and numpy imported, on the first batch call.

Inputs outside an input's range are clamped to it, in the membership functions AND in
the linear consequents (the model is evaluated at the nearest point it was trained on),
and the result is flagged as extrapolated. An input with a transform ("log") is clamped
in its own units first and then transformed: the MFs and consequents see ln(x). A sample at which every rule fires zero has
no defined output: that is a FisEvaluationError, never a division by zero or a NaN.
"""

from __future__ import annotations

import itertools
import math
import operator
from collections.abc import Callable, Mapping, Sequence
from functools import cached_property
from typing import TYPE_CHECKING, Any, NamedTuple

from guidelube.fis.errors import FisEvaluationError
from guidelube.fis.membership import ARRAY_FUNCTIONS, SCALAR_FUNCTIONS
from guidelube.fis.model import FisModel, GridRules
from guidelube.lazy import lazy_import
from guidelube.limits import EVAL_CHUNK_CELLS

if TYPE_CHECKING:
    import numpy as np
    import numpy.typing as npt

    FloatArray = npt.NDArray[np.float64]
else:
    np = lazy_import("numpy", globals(), "np")

# Rows per chunk of a batch: the rule-by-input work array is CHUNK x rules x inputs floats,
# so a model of many rules gets fewer rows a chunk (EVAL_CHUNK_CELLS bounds the array).
_CHUNK_ROWS = 4096


def _membership_vector(
    mfs: tuple[tuple[str, tuple[float, ...]], ...],
) -> Callable[[float], list[float]]:
    """x -> the memberships of x in each MF of one input, math module only."""
    scalar = tuple((SCALAR_FUNCTIONS[t], p) for t, p in mfs)

    def generic(x: float) -> list[float]:
        return [f(x, *p) for f, p in scalar]

    if all(t == "gbellmf" for t, _ in mfs):
        # The ANFIS case: all bells, inlined (no call per MF); same arithmetic as gbellmf.
        a_b2_c = tuple((p[0], 2 * p[1], p[2]) for _, p in mfs)

        def bells(x: float) -> list[float]:
            try:
                return [1.0 / (1.0 + abs((x - c) / a) ** b2) for a, b2, c in a_b2_c]
            except (OverflowError, ZeroDivisionError):  # the rare edge: per MF, safely
                return generic(x)

        return bells
    if all(t == "gaussmf" for t, _ in mfs):
        # All Gaussians, inlined: exp(k (x - c)^2) with k = -1 / (2 sigma^2) precomputed.
        c_k = tuple((p[1], -1.0 / (2.0 * p[0] * p[0])) for _, p in mfs)
        if not all(math.isfinite(k) and k < 0.0 for _, k in c_k):
            return generic  # extreme widths: the guarded per-MF function decides
        exp = math.exp

        def gaussians(x: float) -> list[float]:
            try:
                return [exp(k * (x - c) * (x - c)) for c, k in c_k]
            except OverflowError:  # (x - c)^2 overflows: membership 0, as numpy gives
                return generic(x)

        return gaussians
    return generic


class FisResult(NamedTuple):
    """One evaluation: the output, whether any input was clamped, the clamped inputs
    (name -> the value the caller gave), and the total firing strength (how well the
    sample is covered by the rules; near 0 means the model barely knows this point).
    A named tuple: made once per call on the controller's path, so it must be cheap."""

    value: float
    extrapolated: bool
    clamped: dict[str, float]
    firing_total: float


class Evaluator:
    """Evaluates one FisModel; build once, call many times (all arrays are precomputed)."""

    def __init__(self, model: FisModel) -> None:
        self.model = model
        self.input_names: tuple[str, ...] = tuple(model.input_names)
        self.n_inputs = len(model.inputs)
        self._ranges = tuple((float(i.range[0]), float(i.range[1])) for i in model.inputs)
        # inputs the model sees as ln(x) (after clamping, which keeps x > 0)
        self._log_inputs = tuple(k for k, i in enumerate(model.inputs) if i.transform == "log")
        self._mfs = tuple(
            tuple((mf.type, tuple(float(p) for p in mf.params)) for mf in inp.mfs)
            for inp in model.inputs
        )

        self._mu_vectors = tuple(_membership_vector(mfs) for mfs in self._mfs)

        antecedent: list[list[int]]
        if isinstance(model.rules, GridRules):
            counts = [len(i.mfs) for i in model.inputs]
            # last input fastest, as the grid's rule order
            antecedent = [list(r) for r in itertools.product(*(range(1, c + 1) for c in counts))]
            consequents = [list(c) for c in model.rules.consequents]
            weights = [1.0] * len(consequents)
            is_or = [False] * len(consequents)
        else:
            antecedent = [list(r.antecedent) for r in model.rules]
            consequents = [list(r.consequent) for r in model.rules]
            weights = [r.weight for r in model.rules]
            is_or = [r.connection == "or" for r in model.rules]
        self.n_rules = len(consequents)
        self._rule_table = (antecedent, consequents, weights, is_or)  # for the batch tables
        self._order = model.order
        self._and_min = model.and_method == "min"
        self._or_probor = model.or_method == "probor"
        # A grid of product-AND rules with unit weights fires as an outer product of the
        # inputs' membership vectors: the fast paths below use that.
        self._pure_grid = isinstance(model.rules, GridRules) and not self._and_min

        # Scalar-path tables. All memberships of a sample go into one flat list
        # [mu of every MF of every input..., 1 - mu of the same..., 1.0, 0.0]; each rule is
        # an itemgetter over it, so firing a rule is one C-level call plus a reduction.
        offsets = [0]
        for mfs in self._mfs:
            offsets.append(offsets[-1] + len(mfs))
        n_flat = offsets[-1]
        self._n_flat = n_flat
        self._one_index, self._zero_index = 2 * n_flat, 2 * n_flat + 1
        getters = []
        for k, row in enumerate(antecedent):
            idx = [
                offsets[i] + abs(int(a)) - 1 + (n_flat if a < 0 else 0)
                for i, a in enumerate(row)
                if a != 0
            ]
            if len(idx) == 1:  # itemgetter of one index returns a bare value, not a tuple
                idx.append(self._zero_index if is_or[k] else self._one_index)
            getters.append(operator.itemgetter(*idx))
        self._rule_getters = tuple(getters)
        self._needs_complement = any(a < 0 for row in antecedent for a in row)
        columns = tuple(tuple(float(v) for v in col) for col in zip(*consequents, strict=True))
        self._linear_columns, self._constant_column = columns[:-1], columns[-1]
        self._single_rule: tuple[float, ...] | None = (
            tuple(float(v) for v in consequents[0])
            if self._pure_grid and self.n_rules == 1 else None  # grid rules have unit weights
        )
        self._scalar_weights = tuple(float(w) for w in weights)
        self._unit_weights = all(w == 1.0 for w in weights)
        self._scalar_or = tuple(is_or)
        self._fast = self._fast_path()

    # --- inputs ----------------------------------------------------------------------

    def _as_vector(self, values: Mapping[str, float] | Sequence[float]) -> list[float]:
        names = self.input_names
        if type(values) is not list and isinstance(values, Mapping):  # list: the common case
            if len(values) != self.n_inputs or not all(n in values for n in names):
                self._name_mismatch(values)
            raw: Sequence[Any] = [values[n] for n in names]
        else:
            raw = values
            if len(raw) != self.n_inputs:
                raise FisEvaluationError(
                    f"model {self.model.name!r}: expected {self.n_inputs} inputs "
                    f"({', '.join(names)}), got {len(raw)}"
                )
        try:
            out = [float(v) for v in raw]
        except (TypeError, ValueError):
            out = []
        if len(out) == self.n_inputs and all(map(math.isfinite, out)):
            return out
        for name, v in zip(names, raw, strict=True):  # the slow path names the culprit
            try:
                x = float(v)
            except (TypeError, ValueError):
                raise FisEvaluationError(f"input {name} = {v!r}: not a number") from None
            if not math.isfinite(x):
                raise FisEvaluationError(f"input {name} = {x}: must be finite")
        raise AssertionError("unreachable")  # pragma: no cover

    def _name_mismatch(self, values: Mapping[str, Any]) -> None:
        missing = [n for n in self.input_names if n not in values]
        if missing:
            raise FisEvaluationError(
                f"model {self.model.name!r}: missing input(s) {', '.join(missing)} "
                f"(needs {', '.join(self.input_names)})"
            )
        unknown = [k for k in values if k not in self.input_names]
        raise FisEvaluationError(
            f"model {self.model.name!r}: unknown input(s) {', '.join(map(str, unknown))} "
            f"(needs {', '.join(self.input_names)})"
        )

    # --- single sample ---------------------------------------------------------------

    def evaluate(self, values: Mapping[str, float] | Sequence[float]) -> FisResult:
        """Evaluate one sample, given by input name or in the model's input order."""
        return self._fast(values)

    def _fast_path(self) -> Callable[[Mapping[str, float] | Sequence[float]], FisResult]:
        """What `evaluate` runs: the controller's common case, a list or tuple of numbers
        inside the ranges, in one loop over the inputs (issue 29: the per-step checks cost
        up to 1.4x a plain loop); anything else (a mapping, a value out of range, not a
        number or not finite, an overflow, no rule firing) goes to `_evaluate_general`,
        which decides, clamps and words the errors as before. Same numbers either way: the
        same operations in the same order."""
        general, coords, n = self._evaluate_general, self._evaluate_model_coordinates, self.n_inputs
        log_inputs = set(self._log_inputs)
        rows = tuple((lo, hi, i in log_inputs) for i, (lo, hi) in enumerate(self._ranges))
        log, mul, make = math.log, operator.mul, tuple.__new__
        if self._single_rule is not None and all(t == "gbellmf" for (t, _), in self._mfs):
            # one rule of bells (a linear regression as a FIS, what the default set-up
            # ships): its firing strength is the product of one bell per input, in the loop
            bells = tuple((lo, hi, lg, p[0], 2 * p[1], p[2])
                          for (lo, hi, lg), ((_, p),) in zip(rows, self._mfs, strict=True))
            coef = self._single_rule
            const, linear = coef[-1], coef[:-1]
            first_order = self._order == 1

            def one_rule(values: Mapping[str, float] | Sequence[float]) -> FisResult:
                if (type(values) is list or type(values) is tuple) and len(values) == n:
                    u: list[float] = []
                    total = 1.0
                    try:
                        for v, (lo, hi, lg, a, b2, c) in zip(values, bells):  # noqa: B905
                            x = float(v)
                            if not lo <= x <= hi:  # also NaN: the general path decides
                                break
                            if lg:
                                x = log(x)
                            u.append(x)
                            total *= 1.0 / (1.0 + abs((x - c) / a) ** b2)
                        else:
                            if total > 0.0:
                                value = const + sum(map(mul, u, linear)) if first_order else const
                                return make(FisResult, (value, False, {}, total))
                    except (TypeError, ValueError, OverflowError, ZeroDivisionError):
                        pass
                return general(values)

            return one_rule

        def inside(values: Mapping[str, float] | Sequence[float]) -> FisResult:
            if (type(values) is list or type(values) is tuple) and len(values) == n:
                u: list[float] = []
                try:
                    for v, (lo, hi, lg) in zip(values, rows):  # noqa: B905 (length checked)
                        x = float(v)
                        if not lo <= x <= hi:  # also NaN: the general path decides
                            break
                        u.append(log(x) if lg else x)
                    else:
                        return coords(u, {}, u)
                except (TypeError, ValueError, FisEvaluationError):
                    pass  # no rule fires: the general path words it in the inputs' units
            return general(values)

        return inside

    def _evaluate_general(self, values: Mapping[str, float] | Sequence[float]) -> FisResult:
        """Any sample: checked (the message names the culprit), clamped, transformed."""
        xs = self._as_vector(values)
        clamped: dict[str, float] = {}
        for i, (lo, hi) in enumerate(self._ranges):
            x = xs[i]
            if not lo <= x <= hi:
                clamped[self.input_names[i]] = x
                xs[i] = lo if x < lo else hi
        if self._log_inputs:
            shown = list(xs)  # a message names the (clamped) values in the input's units
            for i in self._log_inputs:
                xs[i] = math.log(xs[i])
            return self._evaluate_model_coordinates(xs, clamped, shown)
        return self._evaluate_model_coordinates(xs, clamped, xs)

    def _evaluate_model_coordinates(self, xs: list[float], clamped: dict[str, float],
                                    shown: list[float]) -> FisResult:
        """The clamped (and transformed) sample through the rules."""
        if self._single_rule is not None:
            # one rule (a linear regression as a FIS): the weighted average is the rule's
            # own consequent wherever it fires; only its firing strength is left to compute
            total = 1.0
            for x, mu_of in zip(xs, self._mu_vectors):  # noqa: B905 (same length)
                total *= mu_of(x)[0]
            if not total > 0.0:
                raise FisEvaluationError(self._no_rule_message(shown))
            coef = self._single_rule
            value = coef[-1] + sum(map(operator.mul, xs, coef[:-1])) if self._order == 1 else coef[0]
            return FisResult(value, bool(clamped), clamped, total)
        if self._pure_grid:
            mus = [mu_of(x) for x, mu_of in zip(xs, self._mu_vectors)]  # noqa: B905 (same length)
            firing = mus[0]
            for mu in mus[1:]:  # outer product, last input fastest, as the grid's rule order
                firing = [w * m for w in firing for m in mu]
            # the sum over a full grid of products is the product of the inputs' sums
            total = math.prod(map(sum, mus))
        else:
            flat = [m for x, mu_of in zip(xs, self._mu_vectors, strict=True) for m in mu_of(x)]
            if self._needs_complement:
                flat += [1.0 - m for m in flat]
            else:
                flat += [0.0] * self._n_flat
            flat += [1.0, 0.0]
            firing = self._fire_all(flat)
            total = sum(firing)
        if not total > 0.0:
            raise FisEvaluationError(self._no_rule_message(shown))
        # sum_r w_r (p_r . x + r_r) = (sum_r w_r p_r) . x + sum_r w_r r_r: n+1 C-level dots
        mul = operator.mul
        num = sum(map(mul, firing, self._constant_column))
        for x, col in zip(xs, self._linear_columns, strict=False):
            num += x * sum(map(mul, firing, col))
        return FisResult(num / total, bool(clamped), clamped, total)

    def _fire_all(self, flat: list[float]) -> list[float]:
        prod, or_probor, and_min = math.prod, self._or_probor, self._and_min
        out = []
        for getter, is_or in zip(self._rule_getters, self._scalar_or, strict=True):
            terms = getter(flat)
            if is_or:
                if or_probor:
                    acc = 0.0
                    for t in terms:
                        acc = acc + t - acc * t
                    out.append(acc)
                else:
                    out.append(max(terms))
            elif and_min:
                out.append(min(terms))
            else:
                out.append(prod(terms))
        if not self._unit_weights:
            out = [w * f for w, f in zip(out, self._scalar_weights, strict=True)]
        return out

    def _no_rule_message(self, xs: Sequence[float]) -> str:
        at = ", ".join(f"{n}={x:g}" for n, x in zip(self.input_names, xs, strict=True))
        return (
            f"model {self.model.name!r}: no rule fires at {at} "
            "(every rule's firing strength is 0; the output is undefined there)"
        )

    # --- batch -----------------------------------------------------------------------

    @cached_property
    def _batch(self) -> dict[str, Any]:
        """numpy tables of the batch path, made (and numpy imported) on first use."""
        antecedent, consequents, weights, is_or = self._rule_table
        return {
            "lo": np.array([lo for lo, _ in self._ranges], dtype=np.float64),
            "hi": np.array([hi for _, hi in self._ranges], dtype=np.float64),
            # (R, n) 1-based, 0 unused, negative NOT
            "antecedent": np.array(antecedent, dtype=np.int64).reshape(self.n_rules, self.n_inputs),
            "consequents": np.array(consequents, dtype=np.float64),  # (R, n+1) or (R, 1)
            "weights": np.array(weights, dtype=np.float64),
            "is_or": np.array(is_or, dtype=bool),
        }

    def model_coordinates(self, X: FloatArray) -> FloatArray:
        """Clamped samples in the coordinates the MFs and consequents use (ln x for an
        input with transform "log"); X itself when no input has a transform."""
        if not self._log_inputs:
            return X
        out = np.array(X, dtype=np.float64, copy=True)
        idx = list(self._log_inputs)
        out[:, idx] = np.log(out[:, idx])
        return out

    def memberships(self, X: FloatArray) -> list[FloatArray]:
        """Per input, the (N, n_mfs) membership matrix of the (already clamped) samples."""
        out = []
        U = self.model_coordinates(X)
        for i, mfs in enumerate(self._mfs):
            col = U[:, i]
            out.append(np.stack([ARRAY_FUNCTIONS[t](col, *p) for t, p in mfs], axis=1))
        return out

    def firing_strengths(self, X: FloatArray) -> FloatArray:
        """(N, R) rule firing strengths (weights applied) of clamped samples."""
        mus = self.memberships(X)
        n = X.shape[0]
        if self._pure_grid:
            firing = np.ones((n, 1))
            for mu in mus:
                firing = (firing[:, :, None] * mu[:, None, :]).reshape(n, -1)
            return firing
        # Per rule and input: the membership it uses; unused inputs are the identity of
        # the rule's connective (1 for AND, 0 for OR), so one reduction covers both.
        tables = self._batch
        is_or_arr = tables["is_or"]
        terms = np.empty((n, self.n_rules, self.n_inputs))
        for i, mu in enumerate(mus):
            a = tables["antecedent"][:, i]
            padded = np.concatenate([np.ones((n, 1)), mu], axis=1)
            t = padded[:, np.abs(a)]
            t = np.where(a < 0, 1.0 - t, t)
            unused = a == 0
            t[:, unused & is_or_arr] = 0.0
            terms[:, :, i] = t
        if self._and_min:
            and_part = terms.min(axis=2)
        else:
            and_part = terms.prod(axis=2)
        if is_or_arr.any():
            if self._or_probor:
                or_part = 1.0 - np.prod(1.0 - terms, axis=2)
            else:
                or_part = terms.max(axis=2)
            strength = np.where(is_or_arr, or_part, and_part)
        else:
            strength = and_part
        return np.asarray(strength * tables["weights"], dtype=np.float64)

    def rule_outputs(self, X: FloatArray) -> FloatArray:
        """(N, R) each rule's consequent value at the (clamped) samples."""
        c = self._batch["consequents"]
        if self._order == 1:
            U = self.model_coordinates(X)
            return np.asarray(U @ c[:, :-1].T + c[:, -1], dtype=np.float64)
        return np.broadcast_to(c[:, 0], (X.shape[0], self.n_rules)).astype(np.float64)

    def chunk_rows(self) -> int:
        """Rows a batch evaluates at once: memory per chunk stays within EVAL_CHUNK_CELLS."""
        return max(1, min(_CHUNK_ROWS, EVAL_CHUNK_CELLS // (self.n_rules * self.n_inputs)))

    def evaluate_batch(self, X: npt.ArrayLike) -> tuple[FloatArray, npt.NDArray[np.bool_]]:
        """Evaluate N samples (N x n_inputs, model input order): (values, extrapolated)."""
        arr = np.asarray(X, dtype=np.float64)
        if arr.ndim != 2 or arr.shape[1] != self.n_inputs:
            raise FisEvaluationError(
                f"model {self.model.name!r}: expected an N x {self.n_inputs} array "
                f"({', '.join(self.input_names)}), got shape {arr.shape}"
            )
        values = np.empty(arr.shape[0], dtype=np.float64)
        extrapolated = np.empty(arr.shape[0], dtype=bool)
        rows = self.chunk_rows()
        for start in range(0, arr.shape[0], rows):
            part = arr[start : start + rows]
            bad = ~np.isfinite(part)  # per chunk: no temporary the size of the whole input
            if bad.any():
                row, col = (int(v) for v in np.argwhere(bad)[0])
                raise FisEvaluationError(
                    f"row {start + row}: input {self.input_names[col]} = "
                    f"{part[row, col]}: must be finite"
                )
            xc = np.clip(part, self._batch["lo"], self._batch["hi"])
            extrapolated[start : start + len(part)] = (xc != part).any(axis=1)
            firing = self.firing_strengths(xc)
            total = firing.sum(axis=1)
            dead = ~(total > 0.0)
            if dead.any():
                k = int(np.argmax(dead))
                raise FisEvaluationError(f"row {start + k}: " + self._no_rule_message(xc[k]))
            z = self.rule_outputs(xc)
            values[start : start + len(part)] = (firing * z).sum(axis=1) / total
        return values, extrapolated

    def evaluate_numpy(self, values: Mapping[str, float] | Sequence[float]) -> FisResult:
        """The batch path on one sample (for comparison with `evaluate`, and in tests)."""
        xs = self._as_vector(values)
        arr = np.array([xs], dtype=np.float64)
        xc = np.clip(arr, self._batch["lo"], self._batch["hi"])
        clamped = {
            self.input_names[i]: xs[i] for i in range(self.n_inputs) if xc[0, i] != arr[0, i]
        }
        firing = self.firing_strengths(xc)
        total = float(firing.sum())
        if not total > 0.0:
            raise FisEvaluationError(self._no_rule_message(xc[0]))
        value = float((firing * self.rule_outputs(xc)).sum() / total)
        return FisResult(value, bool(clamped), clamped, total)
