"""`Evaluator.evaluate` as it was before issue 29's rewrite (commit d875886), its scalar path
only, kept so the rewrite can be checked against it on random inputs (tests only; the
batch path is unchanged and lives in guidelube.fis.evaluator).

Copied verbatim apart from the class name, this docstring and the batch methods left out.
"""

from __future__ import annotations

import itertools
import math
import operator
from collections.abc import Callable, Mapping, Sequence
from typing import Any, NamedTuple

from guidelube.fis.errors import FisEvaluationError
from guidelube.fis.membership import SCALAR_FUNCTIONS
from guidelube.fis.model import FisModel, GridRules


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


class EvaluatorBefore:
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
