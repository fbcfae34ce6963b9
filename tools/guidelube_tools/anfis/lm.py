"""The default premise optimiser: Levenberg-Marquardt on the premise parameters with the
consequents solved by least squares inside (variable projection, Kaufman's Jacobian).

For premise parameters theta the consequents are always the least-squares (ridge)
solution c*(theta), so the error is a function of theta alone. Its gradient is exactly
J^T r with J = d(A c)/d(theta) at fixed c (the envelope theorem); the Gauss-Newton matrix
is that of the projected Jacobian P J, P = I - A (A^T A + lambda I)^-1 A^T, which is
accumulated chunk by chunk as J^T J - (A^T J)^T (A^T A + lambda I)^-1 (A^T J), so memory
does not grow with the rows. A trial step costs one pass (firing, A^T A, A^T y; its error
follows from those without a second pass); an accepted one a second pass for the Jacobian,
which reuses the firing strengths of the first when the data fit one chunk. Where MATLAB's
step rule needs tens of epochs, this converges in a few.

Several models of the same structure train at once (the cross-validation folds): every
array carries a leading fold axis and each fold has its own row weights (1 to train on a
row, 0 to leave it out) and its own damping, so 25 folds on 48 rows cost about what one
fit costs in numpy calls.

Coordinates are normalised as in the hybrid trainer (network.py); the target is centred
(the weighted average can always carry a constant), which keeps the error formula
y^T y - 2 c^T b + c^T G c free of cancellation.
"""

from __future__ import annotations

import copy
from collections.abc import Callable, Collection
from dataclasses import dataclass, field

import numpy as np

from guidelube_tools.anfis.hybrid import TrainResult
from guidelube_tools.anfis.mfs import MIN_BELL_SLOPE, MIN_WIDTH, FloatArray, keep_live
from guidelube_tools.anfis.network import COVERED_FIRING, MIN_MEMBERSHIP, MIN_TOTAL_FIRING, Anfis

DEFAULT_ITERATIONS = 10
INITIAL_DAMPING = 1e-1
DAMPING_UP = 10.0
DAMPING_DOWN = 0.3
MAX_DAMPING = 1e8
# a fold stops when an accepted step improves its error by less than this fraction
REL_TOL = 1e-7
# the bell's slope b is kept below this: a steeper bell is a step function, whose
# derivative vanishes almost everywhere (and Octave refuses non-integer b anyway)
MAX_BELL_SLOPE = 20.0
# centres stay within this margin of the normalised range [0, 1]
CENTRE_MARGIN = 0.5
# bytes of the largest per-chunk array (folds x rows x consequent parameters)
CHUNK_BYTES = 8 * 2**20
# a plain fit of data in several chunks: the firing strengths of an evaluation are kept for
# the Jacobian of the same premise (the next pass when the step is accepted) up to this;
# two evaluations are alive at once (the current and the trial). 100,000 rows of a 27-rule
# grid fit (30 MB: 15 % less CPU, peak memory 65 -> 144 MB); a million rows do not.
FIRING_CACHE_BYTES = 32 * 2**20
# a plain fit of at least WARM_START_MIN_ROWS rows starts from a premise fitted on seeded
# nested subsamples of WARM_START_ROWS, 8x as many, ... (up to an eighth of the rows): LM
# from the grid's initial premise needs 4-10 passes over the data to come near its error,
# each pass costs the rows, and 4,096 rows place 81 premise parameters to within a few
# tenths of a percent of the full fit's error (benchmarks/RESULTS-anfis-speed.md), so the
# full-data iterations start where they would have ended. The grid data the models are
# built from (48 rows) never reach it.
WARM_START_ROWS = 4096
WARM_START_MIN_ROWS = 8 * WARM_START_ROWS
WARM_START_GROWTH = 8
# a later, larger subsample starts near its answer: a few iterations refine it
WARM_STAGE_ITERATIONS = 3
WARM_START_SEED = 20261224


def mf_eval(mf_type: str, z: FloatArray, params: FloatArray) -> FloatArray:
    """(F, N, m) memberships for z (N,) and params (F, m, p)."""
    if mf_type == "gbellmf":
        a, b, c = params[:, None, :, 0], params[:, None, :, 1], params[:, None, :, 2]
        t = np.abs((z[None, :, None] - c) / a)
        with np.errstate(over="ignore", divide="ignore"):
            return 1.0 / (1.0 + t ** (2.0 * b))
    sigma, c = params[:, None, :, 0], params[:, None, :, 1]
    d = z[None, :, None] - c
    with np.errstate(over="ignore"):
        return np.exp(-(d * d) / (2.0 * sigma * sigma))


def mf_grad(mf_type: str, z: FloatArray, params: FloatArray, mu: FloatArray) -> FloatArray:
    """(F, N, m, p) d mu / d params, written with mu so saturated MFs give 0, not inf*0."""
    if mf_type == "gbellmf":
        a, b, c = params[:, None, :, 0], params[:, None, :, 1], params[:, None, :, 2]
        t = (z[None, :, None] - c) / a
        s = mu * (1.0 - mu)
        zero = t == 0.0
        safe_t = np.where(zero, 1.0, t)
        d_a = 2.0 * b / a * s
        d_b = np.where(zero, 0.0, -2.0 * np.log(np.abs(safe_t)) * s)
        d_c = np.where(zero, 0.0, 2.0 * b * s / (a * safe_t))
        return np.stack([d_a, d_b, d_c], axis=-1)
    sigma, c = params[:, None, :, 0], params[:, None, :, 1]
    d = z[None, :, None] - c
    s2 = sigma * sigma
    return np.stack([mu * d * d / (s2 * sigma), mu * d / s2], axis=-1)


def clamp(mf_type: str, params: FloatArray) -> None:
    """Keep (F, m, p) parameters where the MF is a proper bump inside reach of the range."""
    np.maximum(params[..., 0], MIN_WIDTH, out=params[..., 0])
    if mf_type == "gbellmf":
        np.clip(params[..., 1], MIN_BELL_SLOPE, MAX_BELL_SLOPE, out=params[..., 1])
    np.clip(params[..., -1], -CENTRE_MARGIN, 1.0 + CENTRE_MARGIN, out=params[..., -1])
    keep_live(mf_type, params)  # and never so far off the range that it cannot fire


@dataclass
class _Structure:
    mf_type: str
    rules: np.ndarray
    order: int
    is_grid: bool
    counts: list[int]
    p: int  # params per MF
    onehot: list[FloatArray] = field(default_factory=list)

    @property
    def n_rules(self) -> int:
        return int(self.rules.shape[0])

    @property
    def k(self) -> int:
        return len(self.counts) + 1 if self.order == 1 else 1


class _Levels:
    """One input's distinct values in a chunk and where each row's is: on grid data (48
    rows, 3-4 levels an input) the memberships and their derivatives are computed once a
    level and gathered to the rows, the same numbers for a tenth of the exp and pow."""

    def __init__(self, column: FloatArray) -> None:
        self.values, self.first, self.inverse = np.unique(column, return_index=True,
                                                          return_inverse=True)

    @staticmethod
    def of(z: FloatArray) -> list[_Levels] | None:
        """Per input, when every input has at most half as many distinct values as rows."""
        out = [_Levels(z[:, i]) for i in range(z.shape[1])]
        return out if all(2 * lv.values.size <= z.shape[0] for lv in out) else None

    def rows(self, per_level: FloatArray) -> FloatArray:
        """(F, N, ...) from (F, U, ...)."""
        return np.take(per_level, self.inverse, axis=1)


def _memberships(st: _Structure, z: FloatArray, premise: list[FloatArray],
                 levels: list[_Levels] | None) -> list[FloatArray]:
    if levels is None:
        return [mf_eval(st.mf_type, z[:, i], premise[i]) for i in range(len(premise))]
    return [lv.rows(mf_eval(st.mf_type, lv.values, premise[i])) for i, lv in enumerate(levels)]


def _firing(st: _Structure, z: FloatArray, premise: list[FloatArray],
            levels: list[_Levels] | None = None) -> tuple[FloatArray, FloatArray, list[FloatArray]]:
    f_count = premise[0].shape[0]
    mus = _memberships(st, z, premise, levels)
    n = z.shape[0]
    if st.is_grid:
        w = mus[0]
        for m in mus[1:]:
            w = (w[..., :, None] * m[..., None, :]).reshape(f_count, n, -1)
    else:
        w = mus[0][:, :, st.rules[:, 0]]
        for i in range(1, len(mus)):
            w = w * mus[i][:, :, st.rules[:, i]]
    return w, w.sum(axis=-1), mus


def _regressors(st: _Structure, z: FloatArray) -> FloatArray:
    ones = np.ones((z.shape[0], 1))
    return np.hstack([z, ones]) if st.order == 1 else ones


def _design(w: FloatArray, total: FloatArray, reg: FloatArray,
            sw: FloatArray | None = None) -> tuple[FloatArray, FloatArray]:
    """The design A (F, n, R k) and the normalised firing wbar (F, n, R); with row weights
    sw (F, n), the rows of A scaled by them, sqrt(W) A (scaled before the regressors
    multiply in: k times fewer products)."""
    wbar = w / np.maximum(total, MIN_TOTAL_FIRING)[..., None]
    src = wbar if sw is None else wbar * sw[..., None]
    if reg.shape[1] == 1:  # zero order: the regressor is the constant 1, A is wbar itself
        return src, wbar
    f_count, n, r = wbar.shape
    k = reg.shape[1]
    a = np.empty((f_count, n, r, k))
    for j in range(k):  # a column of the regressors at a time: several times a broadcast's speed
        np.multiply(src, reg[None, :, j, None], out=a[..., j])
    return a.reshape(f_count, n, r * k), wbar


Fired = tuple[FloatArray, FloatArray, list[FloatArray]]  # w, total, memberships of a chunk


@dataclass
class _Eval:
    """The consequents and error of every fold at one premise, and what made them."""

    theta: list[FloatArray]
    c: FloatArray  # (F, P)
    sse: FloatArray  # (F,)
    gram: FloatArray  # (F, P, P) with the ridge; dual: the kernel (F, N, N) with the ridge
    fired: list[Fired] | None  # per chunk, when kept (one chunk, or within FIRING_CACHE_BYTES)
    # one chunk: sqrt(W) A and wbar (the dual form: W A and wbar)
    design: list[tuple[FloatArray, FloatArray]] | None = None

    def take(self, idx: np.ndarray) -> _Eval:
        """The folds idx only."""
        fired = None
        if self.fired is not None:
            fired = [(w[idx], total[idx], [m[idx] for m in mus]) for w, total, mus in self.fired]
        design = None if self.design is None else [(a[idx], wb[idx]) for a, wb in self.design]
        return _Eval(theta=[t[idx] for t in self.theta], c=self.c[idx], sse=self.sse[idx],
                     gram=self.gram[idx], fired=fired, design=design)

    def update(self, sel: np.ndarray, other: _Eval) -> None:
        """Take the folds sel (a mask) from other, in place."""
        for t, o in zip(self.theta, other.theta, strict=True):
            t[sel] = o[sel]
        self.c[sel] = other.c[sel]
        self.sse[sel] = other.sse[sel]
        self.gram[sel] = other.gram[sel]
        if self.fired is not None and other.fired is not None:
            for ours, new in zip(self.fired, other.fired, strict=True):
                for mine, theirs in zip([*ours[:2], *ours[2]], [*new[:2], *new[2]], strict=True):
                    mine[sel] = theirs[sel]
        else:
            self.fired = None
        if self.design is not None and other.design is not None:
            for ours_d, new_d in zip(self.design, other.design, strict=True):
                for mine, theirs in zip(ours_d, new_d, strict=True):
                    mine[sel] = theirs[sel]
        else:
            self.design = None


class _Normalised:
    """The inputs in normalised coordinates, made chunk by chunk from the raw ones: a
    chunked fit does not hold a normalised copy of its data (24 MB at a million rows)."""

    def __init__(self, x: FloatArray, model: Anfis) -> None:
        self.x, self.model = x, model
        self.shape = x.shape

    def __getitem__(self, rows: slice) -> FloatArray:
        return self.model.normalise(self.x[rows])


class _Problem:
    def __init__(self, st: _Structure, z: FloatArray | _Normalised, y: FloatArray,
                 weights: FloatArray, ridge: float | FloatArray,
                 should_stop: Callable[[], bool]) -> None:
        self.st, self.y, self.wt = st, y, weights
        self.z: FloatArray | _Normalised = z
        self.stop = should_stop
        self.n_train = weights.sum(axis=1)
        self.lam = np.maximum(ridge, 1e-12) * np.maximum(self.n_train, 1.0)
        self._reg: FloatArray | None = None  # the regressors: held for one chunk only
        p = st.n_rules * st.k
        per_row = weights.shape[0] * max(p, 1) * 8 * 3
        self.rows = int(max(64, CHUNK_BYTES // per_row))
        self.single = z.shape[0] <= self.rows
        if self.single and isinstance(z, _Normalised):
            self.z = z[0:z.shape[0]]  # one chunk: normalised once
        self.levels: list[_Levels] | None = None  # one chunk of grid data: see _Levels
        if self.single:
            self._reg = _regressors(st, self.z[0:z.shape[0]])
            self.levels = _Levels.of(self.z[0:z.shape[0]])
        # more consequents than rows (the source's [4 3 4] first-order grid: 192 for 48):
        # solve in row space, K = A A^T (N x N), instead of P x P normal equations
        self.dual = self.single and p > z.shape[0]
        self.yy = np.einsum("fn,fn,fn->f", weights, y, y)  # y is (F, N): centred per fold
        # A^T W A as (sqrt(W) A)^T (sqrt(W) A): one operand twice, which BLAS does in half
        # the time of two (the row weights are 0 and 1 in the CV, all 1 in a plain fit)
        self.unit = bool(np.all(weights == 1.0))  # a plain fit: no weighting to apply
        self.sw = weights if self.unit else np.sqrt(weights)
        self.swy = y if self.unit else self.sw * y
        per_fire = weights.shape[0] * (st.n_rules + 1 + sum(st.counts)) * 8
        # a batch of folds keeps its firing only when one chunk holds it: the CV's memory
        # stays that of its chunks, while a plain fit may keep up to FIRING_CACHE_BYTES
        self.keep_firing = self.single or (
            weights.shape[0] == 1 and z.shape[0] * per_fire <= FIRING_CACHE_BYTES)

    def take(self, idx: np.ndarray) -> _Problem:
        """The same problem for the folds idx only (the data, chunks and regressors shared)."""
        out = copy.copy(self)
        out.y, out.wt, out.n_train = self.y[idx], self.wt[idx], self.n_train[idx]
        out.lam, out.yy, out.sw, out.swy = self.lam[idx], self.yy[idx], self.sw[idx], self.swy[idx]
        return out

    def reg(self, s: int, e: int) -> FloatArray:
        """The regressors [z, 1] (first order) or [1] of rows s:e."""
        return self._reg[s:e] if self._reg is not None else _regressors(self.st, self.z[s:e])

    def chunks(self) -> list[tuple[int, int]]:
        n = self.z.shape[0]
        return [(s, min(s + self.rows, n)) for s in range(0, n, self.rows)]

    def evaluate(self, theta: list[FloatArray]) -> _Eval | None:
        if self.dual:
            return self._evaluate_dual(theta)
        f_count = theta[0].shape[0]
        p = self.st.n_rules * self.st.k
        gram = np.zeros((f_count, p, p))
        rhs = np.zeros((f_count, p))
        fired: list[Fired] | None = [] if self.keep_firing else None
        design: list[tuple[FloatArray, FloatArray]] | None = [] if self.single else None
        for s, e in self.chunks():
            if self.stop():
                return None
            w, total, mus = _firing(self.st, self.z[s:e], theta, self.levels)
            aw, wbar = _design(w, total, self.reg(s, e), None if self.unit else self.sw[:, s:e])
            gram += np.matmul(aw.transpose(0, 2, 1), aw)
            rhs += np.einsum("fnp,fn->fp", aw, self.swy[:, s:e])
            if fired is not None:
                fired.append((w, total, mus))
            if design is not None:
                design.append((aw, wbar))
        sse_gram = gram.copy()
        idx = np.arange(p)
        gram[:, idx, idx] += self.lam[:, None]
        c = _solve(gram, rhs)
        sse = self.yy - 2.0 * np.einsum("fp,fp->f", c, rhs) + np.einsum(
            "fp,fpq,fq->f", c, sse_gram, c)
        sse = np.maximum(sse, 0.0)
        return _Eval(theta=theta, c=c, sse=sse, gram=gram, fired=fired, design=design)

    def _evaluate_dual(self, theta: list[FloatArray]) -> _Eval | None:
        """The same solution from the push-through identity (A^T W A + lambda I)^-1 A^T W
        = A^T W (W A A^T W + lambda I)^-1 on the training rows; a held-out row gets an
        identity row in the kernel, so it decouples and contributes nothing."""
        if self.stop():
            return None
        w, total, mus = _firing(self.st, self.z, theta, self.levels)
        a, wbar = _design(w, total, self.reg(0, self.z.shape[0]))
        aw = a * self.wt[:, :, None]
        n = self.z.shape[0]
        kern = np.matmul(aw, aw.transpose(0, 2, 1))
        idx = np.arange(n)
        kern[:, idx, idx] += (1.0 - self.wt) + self.lam[:, None]
        alpha = _solve(kern, self.wt * self.y)
        c = np.einsum("fnp,fn->fp", aw, alpha)
        r = self.wt * (self.y - np.einsum("fnp,fp->fn", a, c))
        sse = (r * r).sum(axis=1)
        return _Eval(theta=theta, c=c, sse=sse, gram=kern, fired=[(w, total, mus)],
                     design=[(aw, wbar)])

    def predict_all(self, ev: _Eval) -> FloatArray:
        """(F, N) outputs of every fold on every row (centred)."""
        st = self.st
        f_count = ev.c.shape[0]
        cons = ev.c.reshape(f_count, st.n_rules, st.k)
        out = np.empty((f_count, self.z.shape[0]))
        for i, (s, e) in enumerate(self.chunks()):
            if ev.design is not None:
                wbar = ev.design[i][1]
            else:
                w, total, _ = ev.fired[i] if ev.fired is not None else _firing(st, self.z[s:e], ev.theta, self.levels)
                wbar = w / np.maximum(total, MIN_TOTAL_FIRING)[..., None]
            rule_out = np.matmul(self.reg(s, e)[None], cons.transpose(0, 2, 1))  # (F, n, R)
            out[:, s:e] = (wbar * rule_out).sum(axis=-1)
        return out

    def jacobian(self, ev: _Eval, idx: np.ndarray | None = None,
                 ) -> tuple[FloatArray, FloatArray] | None:
        """(H, g): the projected Gauss-Newton matrix and J^T r per fold (of the folds idx
        only, when given: the others' parameters did not move)."""
        if idx is not None:
            ev = ev.take(idx)
            wt, sw, y, lam = self.wt[idx], self.sw[idx], self.y[idx], self.lam[idx]
        else:
            wt, sw, y, lam = self.wt, self.sw, self.y, self.lam
        st = self.st
        f_count = ev.c.shape[0]
        q = sum(t.shape[1] * t.shape[2] for t in ev.theta)
        p = ev.c.shape[1]
        jtj = np.zeros((f_count, q, q))
        jtr = np.zeros((f_count, q))
        atj = np.zeros((f_count, p, q))
        cons = ev.c.reshape(f_count, st.n_rules, st.k)
        for i, (s, e) in enumerate(self.chunks()):
            if self.stop():
                return None
            z = self.z[s:e]
            w, total, mus = ev.fired[i] if ev.fired is not None else _firing(st, z, ev.theta, self.levels)
            reg = self.reg(s, e)
            aw, wbar = (ev.design[i] if ev.design is not None
                        else _design(w, total, reg, None if self.unit else sw[:, s:e]))
            f = np.matmul(reg[None], cons.transpose(0, 2, 1))  # (F, n, R): each rule's output
            out = (wbar * f).sum(axis=-1)
            r = y[:, s:e] - out
            safe_total = np.maximum(total, MIN_TOTAL_FIRING)
            d_w = (f - out[..., None]) / safe_total[..., None]
            d_w[total < COVERED_FIRING] = 0.0
            g = d_w * w
            cols = []
            for i in range(len(ev.theta)):
                mu = mus[i]
                d_mu = np.divide(g @ st.onehot[i], mu, out=np.zeros_like(mu),
                                 where=mu > MIN_MEMBERSHIP)
                if self.levels is None:
                    dmu = mf_grad(st.mf_type, z[:, i], ev.theta[i], mu)
                else:  # once a level, gathered to the rows (the chunk is all rows)
                    lv = self.levels[i]
                    dmu = lv.rows(mf_grad(st.mf_type, lv.values, ev.theta[i], mu[:, lv.first]))
                cols.append((d_mu[..., None] * dmu).reshape(f_count, e - s, -1))
            jac = np.concatenate(cols, axis=-1)  # (F, n, Q): d out / d theta
            if self.dual:
                jw = jac * wt[:, s:e, None]
                jtj += np.matmul(jw.transpose(0, 2, 1), jac)
                jtr += np.einsum("fnq,fn->fq", jw, r)
                # (A^T W J)^T G^-1 (A^T W J) = (WJ)^T K (K + lambda)^-1 (WJ), K = WAA^TW
                kj = np.matmul(ev.gram, jw) - lam[:, None, None] * jw
                proj = np.matmul(kj.transpose(0, 2, 1), _solve(ev.gram, jw))
                return jtj - proj, jtr
            # J^T W J, J^T W r and A^T W J, each through sqrt(W) (see _Problem)
            if self.unit:
                js = jac
                jtr += np.einsum("fnq,fn->fq", js, r)
            else:  # aw is sqrt(W) A already
                js = jac * sw[:, s:e, None]
                jtr += np.einsum("fnq,fn->fq", js, r * sw[:, s:e])
            jtj += np.matmul(js.transpose(0, 2, 1), js)
            atj += np.matmul(aw.transpose(0, 2, 1), js)
        proj = np.matmul(atj.transpose(0, 2, 1), _solve(ev.gram, atj))
        return jtj - proj, jtr


def _solve(a: FloatArray, b: FloatArray) -> FloatArray:
    """Batched solve of a x = b (b (F, P) or (F, P, Q)); a singular fold falls back to
    least squares rather than failing every fold."""
    try:
        if b.ndim == 2:
            return np.linalg.solve(a, b[..., None])[..., 0]
        return np.linalg.solve(a, b)
    except np.linalg.LinAlgError:
        out = np.empty_like(b)
        for k in range(a.shape[0]):
            out[k] = np.linalg.lstsq(a[k], b[k], rcond=None)[0]
        return out


def train_batch(
    models: list[Anfis],
    x: FloatArray,
    y: FloatArray,
    weights: FloatArray | None,
    iterations: int = DEFAULT_ITERATIONS,
    *,
    ridge: float | FloatArray = 1e-9,
    tune_premise: bool = True,
    check: tuple[FloatArray, FloatArray] | None = None,
    trace: dict[int, FloatArray] | None = None,
    trace_at: Collection[int] | None = None,
    should_stop: Callable[[], bool] | None = None,
    on_iteration: Callable[[int, float, float | None], None] | None = None,
    keep_models: bool = True,
    prune: Callable[[int, dict[int, FloatArray]], np.ndarray | None] | None = None,
    warm_start: bool = True,
) -> list[TrainResult] | None:
    """Train F models of one structure (same MF type, rules, order and normalisation) on
    raw x (N, n), y (N,), fold f on the rows where weights[f] is 1. Returns one result per
    model with its training RMSE per iteration (`ridge` may differ per model: an array) (the error only falls, so the last
    parameters are the best on the training data; with `check`, one model only, those of
    minimum checking error are kept). `trace`, when given, receives every fold's
    predictions on every row (F, N) by iteration (1: the initial premise) after each
    iteration in `trace_at` (all when None) and after the last one run (the CV's early
    stopping: a count past the last is the last's). `prune`, when given, is called with
    the iteration and `trace` after each traced iteration and may return a mask (F,) of
    models to stop there (the CV's racing). Stopped: the results so far, marked
    interrupted; None if stopped before the first evaluation. keep_models=False: the
    results carry the models given, untrained (a caller that wants only `trace` saves a
    model per fold).

    A model that stops (converged, at the damping limit or pruned) leaves the batch once a
    quarter of the batch has stopped: its parameters no longer change, so the others'
    arithmetic no longer carries it (its trace and history keep its last values).

    One model on all its rows (no weights), with many rows: the premise first comes from
    subsamples (see WARM_START_ROWS; warm_start=False: from the model given); `iterations`
    and the history count the iterations on all rows."""
    stop = should_stop or (lambda: False)
    if (warm_start and weights is None and len(models) == 1 and tune_premise
            and iterations > 1 and x.shape[0] >= WARM_START_MIN_ROWS):
        warm = _warm_start(models[0], x, y, iterations, ridge, stop)
        if warm is None:
            return None
        models = [warm]
    base = models[0]
    f_count = len(models)
    # no weights: a read-only view of ones, not a copy (8 MB at a million rows)
    w = (np.broadcast_to(1.0, (f_count, x.shape[0])) if weights is None
         else np.asarray(weights, dtype=np.float64))
    z = _Normalised(np.asarray(x, dtype=np.float64), base)
    y = np.asarray(y, dtype=np.float64)
    y_mean = (w * y[None, :]).sum(axis=1) / np.maximum(w.sum(axis=1), 1.0)
    # each fold's target centred on its own training mean (added back to the constants)
    centre = y_mean
    yc = y[None, :] - centre[:, None]
    counts = [p.shape[0] for p in base.premise]
    st = _Structure(mf_type=base.mf_type, rules=base.rules, order=base.order,
                    is_grid=base.is_grid, counts=counts, p=base.premise[0].shape[1],
                    onehot=[base.rule_onehot(i) for i in range(len(counts))])
    prob = _Problem(st, z, yc, w, ridge, stop)
    theta = [np.stack([m.premise[i] for m in models]).astype(np.float64) for i in range(len(counts))]
    for t in theta:
        clamp(st.mf_type, t)
    current = prob.evaluate(theta)
    if current is None:
        return None
    n_train = np.maximum(prob.n_train, 1.0)
    history = [np.sqrt(current.sse / n_train)]  # (F,) per iteration, every model given
    damping = np.full(f_count, INITIAL_DAMPING)
    active = np.ones(f_count, dtype=bool)
    interrupted = False
    snapshot = _Snapshot(check, centre, st, models[0])
    snapshot.offer(1, theta, current.c)

    # the batch shrinks as models stop: `live` maps its rows to the models given; a model
    # that left keeps its last parameters, consequents, error and predictions here
    live = np.arange(f_count)
    theta_all = [t.copy() for t in theta] if keep_models else None
    c_all = np.zeros_like(current.c) if keep_models else None
    frozen: FloatArray | None = None  # predictions (F, N) of the models that left

    def traced(it: int) -> None:
        if trace is None or it in trace:
            return
        now = prob.predict_all(current) + centre[live, None]
        if frozen is None:
            trace[it] = now
        else:
            full = frozen.copy()
            full[live] = now
            trace[it] = full
        if prune is not None:
            stop_mask = prune(it, trace)
            if stop_mask is not None:
                active[:] &= ~np.asarray(stop_mask, dtype=bool)[live]

    if trace_at is None or 1 in trace_at:
        traced(1)
    if on_iteration is not None:
        on_iteration(1, float(history[0][0]), snapshot.last)
    # the folds whose parameters moved since their Jacobian was made (all, at first)
    moved: np.ndarray | None = None
    hg: tuple[FloatArray, FloatArray] | None = None
    for it in range(2, iterations + 1 if tune_premise else 1):
        if hg is None:
            hg = prob.jacobian(current)
        elif moved is not None and moved.any():
            part = prob.jacobian(current, np.flatnonzero(moved))
            if part is not None:
                hg[0][moved], hg[1][moved] = part
            else:
                hg = None
        if hg is None:
            interrupted = True
            break
        moved = None
        h, g = hg
        q = h.shape[1]
        diag = np.maximum(np.einsum("fqq->fq", h), 0.0)
        floor = 1e-12 * np.maximum(diag.max(axis=1, keepdims=True), 1e-300)
        lhs = h.copy()
        idx = np.arange(q)
        lhs[:, idx, idx] += damping[:, None] * (diag + floor) + floor
        step = _solve(lhs, g)
        step[~active] = 0.0
        step[~np.isfinite(step).all(axis=1)] = 0.0
        trial = []
        offset = 0
        for t in theta:
            size = t.shape[1] * t.shape[2]
            new = t + step[:, offset:offset + size].reshape(t.shape)
            clamp(st.mf_type, new)
            trial.append(new)
            offset += size
        candidate = prob.evaluate(trial)
        if candidate is None:
            interrupted = True
            break
        better = active & np.isfinite(candidate.sse) & (candidate.sse < current.sse)
        gain = np.where(better, (current.sse - candidate.sse) / np.maximum(current.sse, 1e-300), 0.0)
        if better.all():
            current = candidate
            moved = better
        elif better.any():
            current.update(better, candidate)  # current's arrays are this loop's own
            moved = better
        theta = current.theta
        damping = np.where(better, damping * DAMPING_DOWN, np.where(active, damping * DAMPING_UP, damping))
        active &= ~(better & (gain < REL_TOL))
        active &= damping < MAX_DAMPING
        active &= current.sse > 0.0
        rmse = history[-1].copy()
        rmse[live] = np.sqrt(current.sse / n_train)
        history.append(rmse)
        snapshot.offer(it, theta, current.c)
        if trace_at is None or it in trace_at:
            traced(it)
        if on_iteration is not None:
            on_iteration(it, float(history[-1][0]), snapshot.last)
        if not active.any():
            break
        if check is None and 4 * int((~active).sum()) >= active.size:
            # a quarter of the batch has stopped: it leaves (see the docstring)
            drop, keep = np.flatnonzero(~active), np.flatnonzero(active)
            gone = live[drop]
            if trace is not None:
                if frozen is None:
                    frozen = np.zeros((f_count, prob.y.shape[1]))
                sub = prob.take(drop)
                frozen[gone] = sub.predict_all(current.take(drop)) + centre[gone, None]
            if theta_all is not None and c_all is not None:
                for t_all, t in zip(theta_all, theta, strict=True):
                    t_all[gone] = t[drop]
                c_all[gone] = current.c[drop]
            live, prob, n_train = live[keep], prob.take(keep), n_train[keep]
            current = current.take(keep)
            theta = current.theta
            damping, active = damping[keep], active[keep]
            if moved is not None:
                moved = moved[keep]
            hg = (hg[0][keep], hg[1][keep])
    traced(len(history))  # the last iteration run (the loop's `it` is unset without one)
    if theta_all is not None and c_all is not None:
        for t_all, t in zip(theta_all, theta, strict=True):
            t_all[live] = t
        c_all[live] = current.c
    results = []
    for f, m in enumerate(models):
        out = _model_of(m, theta_all, c_all, f, centre, st) if theta_all is not None and c_all is not None else m
        hist = [float(h[f]) for h in history]
        res = TrainResult(model=out, train_rmse=hist, step_sizes=[0.0] * len(hist),
                          best_epoch=len(hist), epochs_run=len(hist), interrupted=interrupted)
        if snapshot.best is not None:
            res.model, res.best_epoch = snapshot.best, snapshot.best_epoch
            res.check_rmse = snapshot.history
        results.append(res)
    return results


def warm_start_sizes(rows: int) -> list[int]:
    """The nested subsample sizes a plain fit of `rows` rows starts from (none: too few)."""
    sizes: list[int] = []
    if rows < WARM_START_MIN_ROWS:
        return sizes
    m = WARM_START_ROWS
    while m * WARM_START_GROWTH <= rows:
        sizes.append(m)
        m *= WARM_START_GROWTH
    return sizes


def _warm_start(model: Anfis, x: FloatArray, y: FloatArray, iterations: int,
                ridge: float | FloatArray, stop: Callable[[], bool]) -> Anfis | None:
    """The model with its premise fitted on growing seeded subsamples of the rows, each
    stage starting from the last (None: stopped)."""
    sizes = warm_start_sizes(x.shape[0])
    # nested: each stage's rows include the last's; sorted, so rows are read in order
    sample = np.random.default_rng(WARM_START_SEED).choice(x.shape[0], sizes[-1], replace=False)
    current, its = model, iterations
    for m in sizes:
        rows = np.sort(sample[:m])
        res = train_batch([current], x[rows], y[rows], None, its, ridge=ridge,
                          should_stop=stop, warm_start=False)
        if res is None or res[0].interrupted:
            return None
        current, its = res[0].model, min(iterations, WARM_STAGE_ITERATIONS)
    return current


def _model_of(template: Anfis, theta: list[FloatArray], c: FloatArray, f: int,
              centre: FloatArray, st: _Structure) -> Anfis:
    out = template.copy()
    out.premise = [t[f].copy() for t in theta]
    cf = c[f].reshape(st.n_rules, st.k).copy()
    cf[:, -1] += centre[f]
    out.consequent = cf
    return out


class _Snapshot:
    """With a checking set: its RMSE after every iteration and the model of the minimum
    (MATLAB's second output FIS); without, nothing."""

    def __init__(self, check: tuple[FloatArray, FloatArray] | None, centre: FloatArray,
                 st: _Structure, template: Anfis) -> None:
        self.check, self.centre, self.st, self.template = check, centre, st, template
        self.best: Anfis | None = None
        self.best_epoch = 0
        self.best_error = np.inf
        self.history: list[float] = []
        self.last: float | None = None

    def offer(self, epoch: int, theta: list[FloatArray], c: FloatArray) -> None:
        if self.check is None:
            return
        model = _model_of(self.template, theta, c, 0, self.centre, self.st)
        err = model.predict(self.check[0]) - self.check[1]
        self.last = float(np.sqrt(np.mean(err * err)))
        self.history.append(self.last)
        if self.last < self.best_error:
            self.best, self.best_epoch, self.best_error = model, epoch, self.last
