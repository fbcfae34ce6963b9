"""The ANFIS network (Takagi-Sugeno, product AND, weighted average) in training form.

Owns the parameter container and the chunked forward pass. Inputs are normalised to [0, 1]
over the training range (`lo`, `span`), both for the membership functions and for the
linear consequents, because the gradient step of MATLAB's hybrid rule is a fixed length in
parameter space: in raw units (rpm next to mm/rev) a step of 0.01 would move nothing but
the smallest inputs. Export converts everything back to engineering units exactly.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from guidelube_tools.anfis.mfs import MF_EVAL, MF_GRAD, FloatArray

IntArray = NDArray[np.int64]
# (w, total, mus, rule_mus) of a chunk, see Anfis.firing
Firing = tuple[FloatArray, FloatArray, list[FloatArray], list[FloatArray]]

# Firing strengths whose sum falls below this are treated as "no rule fires": the sample
# gets a zero weight row instead of a division by zero.
MIN_TOTAL_FIRING = 1e-300
# below this total firing a sample counts as uncovered in the backward pass
COVERED_FIRING = 1e-200
# memberships below this are treated as 0 in the backward pass (see premise_gradient_chunk)
MIN_MEMBERSHIP = 1e-250


@dataclass
class Anfis:
    """Parameters of one model. `premise[i]` is (m_i, p) in MATLAB order, normalised
    coordinates; `rules` is (R, n) MF indices; `consequent` is (R, n + 1) as
    [p_1 .. p_n, q] for first order, (R, 1) as [q] for zero order."""

    mf_type: str
    premise: list[FloatArray]
    rules: IntArray
    order: int
    lo: FloatArray
    span: FloatArray
    consequent: FloatArray = field(default_factory=lambda: np.zeros((0, 0)))
    # True: the model works on ln x (lo, span and the premise are in ln units); predict
    # takes raw x and logs it, export marks every input "transform": "log"
    log_inputs: bool = False

    def __post_init__(self) -> None:
        if self.consequent.size == 0:
            self.consequent = np.zeros((self.n_rules, self.n_regressors))
        # the rule structure never changes during training: derived once
        counts = [p.shape[0] for p in self.premise]
        expected = grid_rules(counts)
        self._is_grid = expected.shape == self.rules.shape and bool(np.all(expected == self.rules))
        self._onehot: list[FloatArray] = []
        for i, m_i in enumerate(counts):
            onehot = np.zeros((self.n_rules, m_i))
            onehot[np.arange(self.n_rules), self.rules[:, i]] = 1.0
            self._onehot.append(onehot)

    @property
    def n_inputs(self) -> int:
        return len(self.premise)

    @property
    def n_rules(self) -> int:
        return int(self.rules.shape[0])

    @property
    def n_regressors(self) -> int:
        return self.n_inputs + 1 if self.order == 1 else 1

    @property
    def n_consequent_params(self) -> int:
        return self.n_rules * self.n_regressors

    @property
    def is_grid(self) -> bool:
        """True when the rules are the full grid in grid order (first input slowest)."""
        return self._is_grid

    def rule_onehot(self, i: int) -> FloatArray:
        """(R, m_i) matrix: 1 where rule r uses MF j of input i."""
        return self._onehot[i]

    def copy(self) -> Anfis:
        return Anfis(
            mf_type=self.mf_type,
            premise=[p.copy() for p in self.premise],
            rules=self.rules.copy(),
            order=self.order,
            lo=self.lo.copy(),
            span=self.span.copy(),
            consequent=self.consequent.copy(),
            log_inputs=self.log_inputs,
        )

    def normalise(self, x_raw: FloatArray) -> FloatArray:
        z = x_raw - self.lo[None, :]
        z /= self.span[None, :]  # in place: one copy of the data, not two
        return z

    def regressors(self, z: FloatArray) -> FloatArray:
        """[z_1 .. z_n, 1] (first order) or [1] (zero order) per row."""
        ones = np.ones((z.shape[0], 1))
        return np.hstack([z, ones]) if self.order == 1 else ones

    def memberships(self, z: FloatArray) -> list[FloatArray]:
        fn = MF_EVAL[self.mf_type]
        return [fn(z[:, i], self.premise[i]) for i in range(self.n_inputs)]

    def rule_memberships(self, mus: list[FloatArray]) -> list[FloatArray]:
        """M_i[n, r] = membership of input i in rule r's MF."""
        return [mus[i][:, self.rules[:, i]] for i in range(self.n_inputs)]

    def firing(self, z: FloatArray) -> Firing:
        """(w, total, mus, M): rule strengths (N, R), their sum (N,), the MF values per
        input, and for explicit rule lists the rule-indexed MF values (empty for a grid)."""
        mus = self.memberships(z)
        if self.is_grid:
            # the full grid is an outer product, built input by input (last fastest, the
            # grid order) without gathering an N x R array per input
            w = mus[0]
            for m in mus[1:]:
                w = (w[:, :, None] * m[:, None, :]).reshape(z.shape[0], -1)
            rule_mus: list[FloatArray] = []
        else:
            rule_mus = self.rule_memberships(mus)
            w = rule_mus[0].copy()
            for m in rule_mus[1:]:
                w *= m
        total = w.sum(axis=1)
        return w, total, mus, rule_mus

    def design(self, z: FloatArray, w: FloatArray, total: FloatArray) -> FloatArray:
        """The least-squares design matrix A (N, R * k): wbar_r * regressor_j."""
        wbar = w / np.maximum(total, MIN_TOTAL_FIRING)[:, None]
        reg = self.regressors(z)
        n = z.shape[0]
        return (wbar[:, :, None] * reg[:, None, :]).reshape(n, -1)

    def predict_normalised(self, z: FloatArray) -> FloatArray:
        w, total, _, _ = self.firing(z)
        return self.design(z, w, total) @ self.consequent.reshape(-1)

    def predict(self, x_raw: FloatArray, chunk_rows: int | None = None) -> FloatArray:
        """Outputs for raw inputs (N, n), computed chunk by chunk."""
        x_raw = np.asarray(x_raw, dtype=np.float64)
        if self.log_inputs:
            with np.errstate(divide="ignore", invalid="ignore"):
                x_raw = np.log(x_raw)
        rows = chunk_rows or default_chunk_rows(self)
        out = np.empty(x_raw.shape[0])
        for start in range(0, x_raw.shape[0], rows):
            stop = min(start + rows, x_raw.shape[0])
            out[start:stop] = self.predict_normalised(self.normalise(x_raw[start:stop]))
        return out

    def premise_gradient_chunk(
        self, z: FloatArray, y: FloatArray, fired: Firing | None = None
    ) -> tuple[float, list[FloatArray]]:
        """Squared error of a chunk and dE/d(premise params) for E = sum (y - o)^2.
        `fired` is this chunk's `firing(z)` when the caller still has it."""
        w, total, mus, rule_mus = fired if fired is not None else self.firing(z)
        safe_total = np.maximum(total, MIN_TOTAL_FIRING)
        reg = self.regressors(z)
        f = reg @ self.consequent.T  # rule outputs (N, R)
        out = (w * f).sum(axis=1) / safe_total
        err = y - out
        sse = float(err @ err)
        with np.errstate(over="ignore", invalid="ignore"):
            d_w = (-2.0 * err / safe_total)[:, None] * (f - out[:, None])
        if (total < COVERED_FIRING).any():
            # a sample no rule covers has no gradient to give (its output is 0 whatever
            # the premise does locally); without this its inf * 0 would poison the step
            d_w[total < COVERED_FIRING] = 0.0
        # dE/dmu_ij = sum over the rules r using MF j of dE/dw_r * w_r / mu_ij: one N x R
        # product and one small matrix product per input. Where mu_ij underflows to 0,
        # dmu/dparams is 0 as well (both MF types' derivatives carry a factor mu), so the
        # term is 0 and the division is skipped.
        g = d_w * w
        grads: list[FloatArray] = []
        grad_fn = MF_GRAD[self.mf_type]
        for i in range(self.n_inputs):
            mu = mus[i]
            d_mu = np.divide(g @ self.rule_onehot(i), mu, out=np.zeros_like(mu),
                             where=mu > MIN_MEMBERSHIP)
            dmu_dp = grad_fn(z[:, i], self.premise[i], mu)
            grads.append(np.einsum("nm,nmp->mp", d_mu, dmu_dp))
        return sse, grads


def default_chunk_rows(model: Anfis) -> int:
    """Rows per chunk so that the design matrix of one chunk stays about 8 MB."""
    width = max(1, model.n_consequent_params)
    return int(max(256, min(65536, (8 * 2**20) // (8 * width))))


def grid_rules(mf_counts: list[int]) -> IntArray:
    """All combinations of MF indices, first input slowest (MATLAB genfis1's rule order)."""
    return _grid_rules(tuple(int(m) for m in mf_counts)).copy()


@functools.lru_cache(maxsize=64)
def _grid_rules(mf_counts: tuple[int, ...]) -> IntArray:
    # every copy of a model checks its rules against the grid: built once per shape
    grids = np.meshgrid(*[np.arange(m) for m in mf_counts], indexing="ij")
    return np.stack([g.reshape(-1) for g in grids], axis=1).astype(np.int64)
