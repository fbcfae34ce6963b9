"""Model selection by cross-validation on the training data only: grouped folds that hold
out whole interior levels (interpolation) and extrapolation folds that hold out the lowest
and the highest level of each input and of pairs of inputs (folds.py), beside a seeded
random k-fold, and the regression baselines in the same search.

The source's set-up ([4 3 4] MFs, first order: 192 consequent parameters for 48 points)
interpolates the grid and generalises badly; even a random k-fold flatters every set-up on
a grid, because each held-out row keeps its neighbours on every side. Candidates are
therefore ranked by the grouped estimate (the error between training conditions) when the
data have interior levels, else by the random one; where the data also have extreme
levels to hold out, the ranking error weighs both: the root of the mean of the interior
and the extrapolation mean squared errors. The baselines (linear and quadratic
regression, the power laws: baselines.py) are scored first and on the same folds, so the
chosen set-up is never worse than the best of them on the estimate that ranks, even when
the search is interrupted. An extrapolation fold scores each model's own continuation
past its training range (the shape it carries there), not the edge value the evaluator
clamps to.

Every candidate's folds are fitted at once (lm.train_batch: one batch, one row weight per
fold), with the same folds for every candidate.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable
from dataclasses import asdict, dataclass, field

import numpy as np

from guidelube_tools.anfis import lm
from guidelube_tools.anfis.baselines import (
    BASELINE_LABELS,
    BASELINES,
    LOG_BASELINES,
    MAX_QUADRATIC_INPUTS,
    continuations,
)
from guidelube_tools.anfis.data import distinct, quantiles
from guidelube_tools.anfis.folds import (
    Fold,
    extrapolation_folds,
    fold_ids,
    grouped_folds,
    random_folds,
)
from guidelube_tools.anfis.hybrid import TrainResult, train
from guidelube_tools.anfis.init import genfis_fcm, genfis_fcm_batch, genfis_grid
from guidelube_tools.anfis.mfs import FloatArray
from guidelube_tools.anfis.network import Anfis

# A grid with more rules than this is not searched: its CV cost grows with the rules and
# it has more consequents than any data set here has rows.
MAX_GRID_RULES = 256
OPTIMISERS = ("lm", "matlab")
# LM trains a flexible set-up to its training data in a few iterations, which on 48 grid
# rows is overfitting; how far to go is chosen by CV like the rest of the set-up. One LM
# run per fold gives every count: its predictions are traced after each iteration.
ITERATION_CHOICES = (1, 2, 3, 5, 10)
# Racing (the default search): a set-up whose ranking error after RACE_AFTER LM iterations
# (the best of its first counts) is over RACE_FACTOR times the best score so far is not
# iterated further; its later counts are not scored. On the source's data no set-up's later
# counts improved on its first three by more than 12.1 % (friction and current, all 30 LM
# set-ups), and a set-up is only chosen by beating the best: twice is far from that. It
# takes a third of the default search's time (the [4 3 4] grids never come within 2x).
RACE_AFTER = 3
RACE_FACTOR = 2.0
# The gate (the default search): after the baselines, the fuzzy set-ups cheapest to score
# (gate_probes: the zero-order Gaussian grids of 2 and 3 MFs per input and the first-order
# [2 2 2] one, each at its initial premise with the consequents solved, one LM iteration:
# a least squares per fold) are scored, and the rest of the fuzzy search runs only when the
# best of them comes within GATE_FACTOR of the best baseline's ranking error. On the
# source's 48 rows they are 1.42-1.57x the regressions and no fuzzy set-up wins (the search
# was nine tenths of a default train: issue 29); on 300 synthetic 48-row data sets
# (benchmarks/train_gate.py) every one where a fuzzy set-up won had a probe within 1.29x.
GATE_FACTOR = 1.3
GATE_RIDGE = 1e-4


@dataclass(frozen=True)
class Candidate:
    """One set-up: how to initialise the model and how to fit it. `init` "linear",
    "quadratic", "power" and "power_pairs" are the regression baselines (no premise, no
    optimiser). `transform` "log": the fuzzy model is trained on ln x (every input)."""

    init: str  # "grid", "fcm", or a baseline: "linear", "quadratic", "power", "power_pairs"
    mf_type: str
    order: int
    ridge: float
    mf_counts: tuple[int, ...] = ()
    clusters: int = 0
    # LM iterations (1: the initial premise, consequents solved; 0: the run's --epochs)
    iterations: int = 0
    transform: str = ""  # "" (x itself) or "log" (ln x; the power baselines imply it)

    def with_iterations(self, k: int) -> Candidate:
        return Candidate(self.init, self.mf_type, self.order, self.ridge, self.mf_counts,
                         self.clusters, k, self.transform)

    @property
    def is_baseline(self) -> bool:
        return self.init in BASELINES

    @property
    def log_inputs(self) -> bool:
        return self.transform == "log" or self.init in LOG_BASELINES

    def label(self) -> str:
        if self.is_baseline:
            return BASELINE_LABELS[self.init]
        if self.init == "grid":
            shape = "[" + " ".join(str(m) for m in self.mf_counts) + "]"
        else:
            shape = f"fcm{self.clusters}"
        text = f"{shape} {self.mf_type} order {self.order} ridge {self.ridge:g}"
        if self.transform:
            text = f"{self.transform}-input {text}"
        if self.iterations:
            text += f", {self.iterations} LM iteration{'s' if self.iterations > 1 else ''}"
        return text

    def as_dict(self) -> dict[str, object]:
        d = asdict(self)
        d["mf_counts"] = list(self.mf_counts)
        if not self.transform:  # files written before transforms keep their identity
            del d["transform"]
        return d

    def initial(self, x: FloatArray, seed: int) -> Anfis:
        if self.init == "grid":
            return genfis_grid(x, list(self.mf_counts), self.mf_type, self.order)
        if self.init == "fcm":
            return genfis_fcm(x, self.clusters, self.order, seed)
        raise ValueError(f"{self.label()} has no initial premise")


def all_positive(x: FloatArray) -> bool:
    """Every input above 0 on every row: the log transforms are defined."""
    return bool(x.size) and bool(np.all(x > 0))


def baseline_candidates(x: FloatArray) -> list[Candidate]:
    """Linear and quadratic regression; the power laws when every input is above 0."""
    n_inputs = x.shape[1]
    out = [Candidate(init="linear", mf_type="gbellmf", order=1, ridge=0.0)]
    if n_inputs <= MAX_QUADRATIC_INPUTS:
        out.append(Candidate(init="quadratic", mf_type="trimf", order=1, ridge=0.0))
    if all_positive(x):
        out.append(Candidate(init="power", mf_type="gbellmf", order=1, ridge=0.0))
        if n_inputs > 1 and n_inputs <= MAX_QUADRATIC_INPUTS:
            out.append(Candidate(init="power_pairs", mf_type="trimf", order=1, ridge=0.0))
    return out


@dataclass(eq=False)
class Estimate:
    """Held-out predictions of one CV scheme: every (fold, test row) pair, pooled."""

    method: str  # "grouped-cv", "extrapolation-cv" or "random-cv"
    folds: int
    row: np.ndarray  # (M,) row index into the data
    depth: np.ndarray  # (M,) inputs held out by the fold (0 for random folds)
    actual: FloatArray
    predicted: FloatArray

    @property
    def residual(self) -> FloatArray:
        return self.predicted - self.actual

    @functools.cached_property
    def rmse(self) -> float:
        # cached: the search ranks and races on it over and over (the arrays never change)
        e = self.residual
        return float(np.sqrt(np.mean(e * e))) if np.all(np.isfinite(e)) else math.inf

    @property
    def mape_pct(self) -> float:
        return mape_pct(self.actual, self.predicted)

    @property
    def max_ape_pct(self) -> float:
        nz = self.actual != 0
        if not nz.any():
            return math.nan
        ape = np.abs(self.residual[nz] / self.actual[nz]) * 100.0
        return float(np.max(ape)) if np.all(np.isfinite(ape)) else math.inf

    def quantiles(self) -> dict[str, float]:
        a = np.abs(self.residual)
        if not np.all(np.isfinite(a)):
            return {"p50": math.inf, "p90": math.inf, "p95": math.inf, "max": math.inf}
        q = quantiles(a, [0.5, 0.9, 0.95])
        return {"p50": float(q[0]), "p90": float(q[1]), "p95": float(q[2]), "max": float(a.max())}

    def subset(self, mask: np.ndarray) -> Estimate:
        return Estimate(self.method, self.folds, self.row[mask], self.depth[mask],
                        self.actual[mask], self.predicted[mask])

    def summary(self) -> dict[str, object]:
        return {"method": self.method, "folds": self.folds, "rows": int(self.actual.size),
                "rmse": self.rmse, "mape_pct": self.mape_pct, "max_ape_pct": self.max_ape_pct,
                "residual_quantiles": self.quantiles()}


def ranking_error(interior: float, extrapolation: float | None) -> float:
    """What a search ranks by: the root of the mean of the interior and the extrapolation
    mean squared errors (each weighs half), or the interior RMSE alone."""
    if extrapolation is None:
        return interior
    return math.sqrt((interior * interior + extrapolation * extrapolation) / 2.0)


@dataclass(eq=False)
class CvScore:
    candidate: Candidate
    random: Estimate | None
    grouped: Estimate | None
    extra: dict[str, float] = field(default_factory=dict)
    extrapolation: Estimate | None = None

    @property
    def ranking(self) -> Estimate:
        """The interpolation estimate: grouped where the data have interior levels."""
        est = self.grouped if self.grouped is not None else self.random
        assert est is not None
        return est

    @functools.cached_property
    def rmse(self) -> float:
        """The ranking error: interior and extrapolation RMSE weighed (ranking_error)."""
        ext = self.extrapolation.rmse if self.extrapolation is not None else None
        return ranking_error(self.ranking.rmse, ext)

    @property
    def ranked_by(self) -> str:
        if self.extrapolation is None:
            return self.ranking.method
        return f"{self.ranking.method} + extrapolation-cv"

    def held_out(self) -> Estimate:
        """Interior and extrapolation predictions pooled (what the safe margin reads)."""
        if self.extrapolation is None:
            return self.ranking
        a, b = self.ranking, self.extrapolation
        return Estimate("grouped+extrapolation-cv", a.folds + b.folds,
                        np.concatenate([a.row, b.row]), np.concatenate([a.depth, b.depth]),
                        np.concatenate([a.actual, b.actual]),
                        np.concatenate([a.predicted, b.predicted]))

    @property
    def mape_pct(self) -> float:
        return self.ranking.mape_pct

    @property
    def folds(self) -> int:
        return self.ranking.folds

    def as_dict(self) -> dict[str, object]:
        d: dict[str, object] = {"setup": self.candidate.label(), **self.candidate.as_dict()}
        d["ranking_error"] = self.rmse
        for name, est in (("grouped", self.grouped), ("extrapolation", self.extrapolation),
                          ("random", self.random)):
            if est is not None:
                d[f"{name}_cv_rmse"] = est.rmse
                d[f"{name}_cv_mape_pct"] = est.mape_pct
                d[f"{name}_cv_max_ape_pct"] = est.max_ape_pct
                d[f"{name}_cv_folds"] = est.folds
        return d


def mape_pct(y: FloatArray, pred: FloatArray) -> float:
    """Mean absolute percentage error over the targets that are not zero."""
    nz = y != 0
    if not nz.any():
        return math.nan
    return float(np.mean(np.abs((pred[nz] - y[nz]) / y[nz])) * 100.0)


def consequent_count(rules: int, n_inputs: int, order: int) -> int:
    return rules * (n_inputs + 1 if order == 1 else 1)


def default_candidates(x: FloatArray) -> list[Candidate]:
    """The search space: the baselines; uniform grids of 2 and 3 MFs and the data's own
    grid (up to 4 MFs per input: the source's [4 3 4] here), both bell and Gaussian MFs,
    zero and first order, three ridges; and FCM rule bases of 4 and 8 clusters.

    A set-up with more consequent parameters than the data have rows is left out (the
    source's [4 3 4] first order: 192 for 48 rows; [3 3 3] first order: 108): its least
    squares is underdetermined, it interpolates every training row whatever the premise,
    and only the ridge picks among the solutions. On the source's data every such set-up
    lost to the linear regression on the grouped estimate (and swung far on the random
    one), and they were a third of the search's time. `--mf` asks for one all the same."""
    n_rows, n_in = x.shape
    own = tuple(int(min(4, max(2, distinct(x[:, i]).size))) for i in range(n_in))
    shapes: list[tuple[int, ...]] = []
    for shape in ((2,) * n_in, (3,) * n_in, own):
        if shape not in shapes and math.prod(shape) <= MAX_GRID_RULES:
            shapes.append(shape)
    ridges = (1e-9, 1e-4, 1e-1)
    out = baseline_candidates(x)
    out += [
        Candidate(init="grid", mf_type=t, order=o, ridge=r, mf_counts=s)
        for s in shapes for t in ("gbellmf", "gaussmf") for o in (0, 1) for r in ridges
        if consequent_count(math.prod(s), n_in, o) <= n_rows
    ]
    for clusters in (4, 8):
        if clusters < n_rows and consequent_count(clusters, n_in, 1) <= n_rows:
            out += [Candidate(init="fcm", mf_type="gaussmf", order=1, ridge=r,
                              clusters=clusters) for r in ridges]
    if all_positive(x):
        # first-order Sugeno models on the logs of the inputs (a power law's coordinates):
        # the smallest grid and the smaller rule base, the shapes that can carry a trend
        two = (2,) * n_in
        if consequent_count(math.prod(two), n_in, 1) <= n_rows and math.prod(two) <= MAX_GRID_RULES:
            out += [Candidate(init="grid", mf_type=t, order=1, ridge=r, mf_counts=two,
                              transform="log")
                    for t in ("gbellmf", "gaussmf") for r in ridges]
        if 4 < n_rows and consequent_count(4, n_in, 1) <= n_rows:
            out += [Candidate(init="fcm", mf_type="gaussmf", order=1, ridge=r, clusters=4,
                              transform="log") for r in ridges]
    return out


def renormalised(model: Anfis, lo: FloatArray, span: FloatArray) -> Anfis:
    """The same initial MFs expressed in another normalisation (the one all folds share);
    consequents are not carried (they are solved anyway)."""
    premise = []
    for i, p in enumerate(model.premise):
        q = p.copy()
        scale = model.span[i] / span[i]
        q[:, 0] *= scale  # width a or sigma
        q[:, -1] = (model.lo[i] + p[:, -1] * model.span[i] - lo[i]) / span[i]  # centre
        premise.append(q)
    return Anfis(mf_type=model.mf_type, premise=premise, rules=model.rules.copy(),
                 order=model.order, lo=lo.copy(), span=span.copy())


# bytes of one LM batch's per-model arrays (normal equations, Jacobian products, chunked
# design): the batch of a group's folds x ridges is split to stay under it
BATCH_BYTES = 24 * 2**20


def _model_bytes(model: Anfis, rows: int) -> int:
    p = model.n_consequent_params
    q = int(sum(t.size for t in model.premise))
    dual = min(p, rows)  # more consequents than rows: the kernel is rows x rows
    return 8 * (6 * dual * dual + 4 * q * q + 3 * p * q + 4 * rows)


def fold_predictions(group: list[Candidate], x: FloatArray, y: FloatArray, folds: list[Fold],
                     epochs: int, seed: int, optimiser: str,
                     should_stop: Callable[[], bool] | None = None,
                     race: tuple[Callable[[FloatArray], float], float] | None = None,
                     ) -> list[dict[int, FloatArray]] | None:
    """For each candidate of a group that differs only in the ridge: predictions (F, N) of
    every fold's model (trained on the fold's training rows) on every row, by the number
    of LM iterations (0: the one count run, or not LM); None if stopped. With LM the whole
    group trains as one batch of folds x ridges, the initial premise built once per fold.

    `race` (the ranking RMSE of a candidate's (F, N) predictions, the best score so far):
    a candidate over RACE_FACTOR times that after RACE_AFTER iterations stops there, and
    its dict holds only the counts up to RACE_AFTER."""
    first = group[0]
    if first.is_baseline:
        # the closed form: outside a fold's range (extrapolation folds) the continuation
        with np.errstate(all="ignore"):
            pred = continuations(first.init, x, y, np.stack([f.train for f in folds]))
            return [{0: pred} for _ in group]
    if first.log_inputs:
        x = np.log(x)  # the model's coordinates: every fold trains and predicts on ln x
    if optimiser == "lm":
        lo = x.min(axis=0).astype(np.float64)
        span = (x.max(axis=0) - lo).astype(np.float64)
        if first.init == "fcm":
            raw = genfis_fcm_batch([x[f.train] for f in folds], first.clusters, first.order, seed)
            inits = [renormalised(m, lo, span) for m in raw]
        else:
            # a grid's initial premise depends only on the training range, which most
            # folds share (the random and interior ones: the whole range): built once per
            # range (the batch never changes the models it is given)
            by_range: dict[bytes, Anfis] = {}
            inits = []
            for f in folds:
                xt = x[f.train]
                key = xt.min(axis=0).tobytes() + xt.max(axis=0).tobytes()
                if key not in by_range:
                    by_range[key] = renormalised(first.initial(xt, seed), lo, span)
                inits.append(by_range[key])
        weights = np.stack([f.train.astype(np.float64) for f in folds])
        g = len(group)
        ridges = np.repeat([c.ridge for c in group], len(folds))
        models, all_weights = inits * g, np.tile(weights, (g, 1))
        # the batch in parts of a bounded size (each fold trains alone anyway): on large
        # data or big grids one batch's normal equations alone were hundreds of MB
        step = max(1, BATCH_BYTES // _model_bytes(inits[0], x.shape[0]))
        # the iteration counts scored (a group shares its count): the candidate's own (at
        # most epochs), else every choice up to epochs; only those are traced
        counts = [k for k in ITERATION_CHOICES if k < epochs] + [epochs]
        wanted = [min(first.iterations, epochs)] if first.iterations else counts
        nf = len(folds)
        racing = (race is not None and not first.iterations and RACE_AFTER in wanted
                  and RACE_AFTER < epochs and step >= nf)
        if racing:
            step -= step % nf  # a part holds whole candidates: each races on all its folds
        raced: set[int] = set()

        def pruner(start: int, size: int) -> Callable[[int, dict[int, FloatArray]], np.ndarray | None]:
            def prune(it: int, tr: dict[int, FloatArray]) -> np.ndarray | None:
                if it != RACE_AFTER or race is None:
                    return None
                rank, best = race
                stop = np.zeros(size, dtype=bool)
                for j in range(start // nf, (start + size) // nf):
                    rows = slice(j * nf - start, (j + 1) * nf - start)
                    if min(rank(tr[k][rows]) for k in tr if k <= RACE_AFTER) > RACE_FACTOR * best:
                        stop[rows] = True
                        raced.add(j)
                return stop
            return prune

        parts: list[dict[int, FloatArray]] = []
        for s in range(0, len(models), step):
            part_trace: dict[int, FloatArray] = {}
            part = models[s:s + step]
            results = lm.train_batch(part, x, y, all_weights[s:s + step],
                                     max(wanted), ridge=ridges[s:s + step], trace=part_trace,
                                     trace_at=wanted, should_stop=should_stop, keep_models=False,
                                     prune=pruner(s, len(part)) if racing else None)
            if results is None or any(r.interrupted for r in results):
                return None
            parts.append(part_trace)

        def at(k: int) -> FloatArray:
            # a part whose folds all stopped early has no later iterations: a stopped
            # fold's predictions no longer change, as in one batch
            return np.concatenate([p[max(i for i in p if i <= k)] for p in parts])

        trace = {k: at(k) for k in wanted}
        out = []
        for j, cand in enumerate(group):
            rows = slice(j * nf, (j + 1) * nf)
            if cand.iterations:
                out.append({0: trace[wanted[0]][rows]})
            else:
                out.append({k: trace[k][rows] for k in counts if j not in raced or k <= RACE_AFTER})
        return out
    out = []
    for cand in group:
        preds = []
        for f in folds:
            if should_stop is not None and should_stop():
                return None
            res = train(cand.initial(x[f.train], seed), x[f.train], y[f.train], epochs,
                        ridge=cand.ridge, should_stop=should_stop)
            if res.interrupted:
                return None
            with np.errstate(all="ignore"):
                preds.append(res.model.predict(x))
        out.append({0: np.stack(preds)})
    return out


def cross_validate(
    candidate: Candidate | list[Candidate], x: FloatArray, y: FloatArray, random: list[Fold],
    grouped: list[Fold], epochs: int, seed: int, optimiser: str = "lm",
    should_stop: Callable[[], bool] | None = None, race_against: float | None = None,
    extrapolation: list[Fold] | None = None,
) -> list[CvScore] | None:
    """The estimates of a candidate (or of a group differing only in the ridge), all
    folds fitted in one batch; with LM one score per iteration count (ITERATION_CHOICES up
    to `epochs`). `race_against`: the best ranking error so far, to race against (see
    RACE_AFTER; a raced candidate has no scores past it). `extrapolation`: folds that hold
    out extreme levels (scored apart, weighed into the ranking). None if stopped."""
    group = candidate if isinstance(candidate, list) else [candidate]
    extra = list(extrapolation or ())
    folds = [*random, *grouped, *extra]
    race = None
    if race_against is not None and math.isfinite(race_against):
        n_interp = len(random) + len(grouped)
        ranking = range(len(random), n_interp) if grouped else range(len(random))
        parts = [ranking] + ([range(n_interp, len(folds))] if extra else [])
        tests = [[(k, np.flatnonzero(folds[k].test)) for k in part] for part in parts]
        held = [np.concatenate([idx for _, idx in t]) for t in tests]

        def rank(pred: FloatArray) -> float:
            """The ranking error (as CvScore.rmse) of (F, N) predictions."""
            rmses = []
            for t, h in zip(tests, held, strict=True):
                e = np.concatenate([pred[k, idx] for k, idx in t]) - y[h]
                if not np.all(np.isfinite(e)):
                    return math.inf
                rmses.append(float(np.sqrt(np.mean(e * e))))
            return ranking_error(rmses[0], rmses[1] if len(rmses) > 1 else None)

        race = (rank, race_against)
    found = fold_predictions(group, x, y, folds, epochs, seed, optimiser, should_stop, race)
    if found is None:
        return None
    return [s for cand, by_count in zip(group, found, strict=True)
            for s in _scores(cand, by_count, folds, len(random), y, len(extra))]


def _scores(candidate: Candidate, by_count: dict[int, FloatArray], folds: list[Fold],
            n_random: int, y: FloatArray, n_extrapolation: int = 0) -> list[CvScore]:

    def estimate(method: str, part: range, pred: FloatArray) -> Estimate | None:
        if not part:
            return None
        rows = [np.flatnonzero(folds[k].test) for k in part]
        r = np.concatenate(rows)
        depth = np.concatenate([np.full(idx.size, folds[k].depth) for k, idx in zip(part, rows, strict=True)])
        p = np.concatenate([pred[k, idx] for k, idx in zip(part, rows, strict=True)])
        return Estimate(method, len(part), r, depth, y[r], p)

    out = []
    n_interp = len(folds) - n_extrapolation
    for k, pred in by_count.items():
        cand = candidate.with_iterations(k) if k else candidate
        out.append(CvScore(cand, estimate("random-cv", range(n_random), pred),
                           estimate("grouped-cv", range(n_random, n_interp), pred),
                           extrapolation=estimate("extrapolation-cv",
                                                  range(n_interp, len(folds)), pred)))
    return out


@dataclass
class Selection:
    scores: list[CvScore]  # evaluated candidates, best first
    interrupted: bool
    raced: list[Candidate] = field(default_factory=list)  # stopped after RACE_AFTER iterations
    # the gate closed: the fuzzy set-ups not searched, and the best probe's ranking error
    # over the best baseline's
    gated: list[Candidate] = field(default_factory=list)
    gate_ratio: float | None = None

    @property
    def best(self) -> CvScore:
        return self.scores[0]


def make_folds(x: FloatArray, names: list[str], folds: int, seed: int) -> tuple[list[Fold], list[Fold]]:
    return random_folds(x.shape[0], folds, seed), grouped_folds(x, names, seed)


def gate_probes(candidates: list[Candidate]) -> list[Candidate]:
    """The gate's probes among the candidates: their Gaussian grids of 2 and 3 MFs per
    input of zero order and of 2 MFs of first order, at GATE_RIDGE, on x itself, each at
    one LM iteration (the initial premise, consequents solved). The data's own grid is
    not one (on the source's, [4 3 4]: 48 rules, the dearest probe, and never the best on
    the synthetic sets)."""
    return [c.with_iterations(1) for c in candidates
            if c.init == "grid" and c.mf_type == "gaussmf" and c.ridge == GATE_RIDGE
            and not c.transform and not c.iterations and set(c.mf_counts) <= {2, 3}
            and (c.order == 0 or set(c.mf_counts) == {2})]


def select(
    candidates: list[Candidate], x: FloatArray, y: FloatArray, *, folds: int, epochs: int,
    seed: int, names: list[str] | None = None, optimiser: str = "lm",
    on_candidate: Callable[[int, CvScore], None] | None = None,
    should_stop: Callable[[], bool] | None = None, race: bool = False, gate: bool = False,
) -> Selection:
    """Score every candidate on the same folds; best (lowest ranking RMSE) first, the
    baselines scored before the rest. Stopping keeps the candidates scored so far. With
    `race` (LM), a set-up far behind the best so far stops early (RACE_AFTER). With `gate`
    (LM), the fuzzy set-ups are searched only when a probe comes near the best baseline
    (GATE_FACTOR); when it does not, the probes' scores stand for them."""
    labels = names or [f"x{i + 1}" for i in range(x.shape[1])]
    random, grouped = make_folds(x, labels, folds, seed)
    # extreme levels held out only beside interior ones (a grid to interpolate on), and
    # with LM, whose batch takes the extra folds at a fraction of their count; MATLAB's
    # step rule (--faithful, --optimiser matlab) trains fold by fold, where they would
    # double the search: it ranks by the interior folds alone
    extrapolation = extrapolation_folds(x, labels, seed) if grouped and optimiser == "lm" else []
    ordered = sorted(candidates, key=lambda c: not c.is_baseline)
    # set-ups that differ only in the ridge train as one batch (LM), baselines one by one
    groups: dict[tuple[object, ...], list[Candidate]] = {}
    for c in ordered:
        key = (c.init, c.mf_type, c.order, c.mf_counts, c.clusters, c.iterations, c.transform)
        groups.setdefault(key if not c.is_baseline and optimiser == "lm" else (id(c),), []).append(c)
    scores: list[CvScore] = []
    interrupted = False
    k = 0
    raced: list[Candidate] = []
    probed = False
    gated: list[Candidate] = []
    gate_ratio: float | None = None
    for group in groups.values():
        if gate and optimiser == "lm" and not probed and not group[0].is_baseline:
            probed = True  # the baselines are scored: probe once, before the first fuzzy group
            verdict = _gate(candidates, scores, x, y, random, grouped, extrapolation, epochs,
                            seed, should_stop)
            if verdict is None:
                interrupted = True
                break
            if verdict[0]:  # closed: the probes' scores stand for the fuzzy set-ups
                found, gate_ratio = verdict
                gated = [c for c in ordered if not c.is_baseline]
                scores += found
                for _ in gated:
                    if on_candidate is not None:
                        on_candidate(k, min(found, key=lambda s: s.rmse))
                    k += 1
                break
        best = min((sc.rmse for sc in scores), default=None) if race else None
        found = cross_validate(group, x, y, random, grouped, epochs, seed, optimiser,
                               should_stop, race_against=best, extrapolation=extrapolation)
        if found is None:
            interrupted = True
            break
        if best is not None and optimiser == "lm" and not group[0].is_baseline and not group[0].iterations:
            # a raced candidate has no score at the run's epochs (its counts end at RACE_AFTER)
            scored = {sc.candidate for sc in found}
            raced += [c for c in group if c.with_iterations(epochs) not in scored]
        scores += found
        for _ in group:
            if on_candidate is not None:
                on_candidate(k, min(found, key=lambda s: s.rmse))
            k += 1
    # ties (common for the ridges that do not bind) go to the simpler model
    scores.sort(key=lambda s: (s.rmse, complexity(s.candidate)))
    return Selection(scores=scores, interrupted=interrupted, raced=raced, gated=gated,
                     gate_ratio=gate_ratio)


def _gate(candidates: list[Candidate], scores: list[CvScore], x: FloatArray, y: FloatArray,
          random: list[Fold], grouped: list[Fold], extrapolation: list[Fold], epochs: int,
          seed: int, should_stop: Callable[[], bool] | None,
          ) -> tuple[list[CvScore], float] | None:
    """The gate: (the probes' scores, the best over the best baseline's) when it is closed
    (no probe within GATE_FACTOR), ([], ratio) when the fuzzy search is to run; None if
    stopped. Open when there is no baseline or no probe to judge by."""
    best = min((sc.rmse for sc in scores if sc.candidate.is_baseline), default=math.inf)
    probes = gate_probes(candidates)
    if not probes or not math.isfinite(best) or best <= 0:
        return [], math.nan
    found: list[CvScore] = []
    for probe in probes:
        got = cross_validate(probe, x, y, random, grouped, min(1, epochs), seed,
                             should_stop=should_stop, extrapolation=extrapolation)
        if got is None:
            return None
        found += got
    ratio = min(sc.rmse for sc in found) / best
    return (found if ratio > GATE_FACTOR else []), ratio


def complexity(c: Candidate) -> int:
    """Parameters, roughly: what a tie between two set-ups is broken by."""
    if c.init in ("linear", "power"):
        return len(c.mf_counts) + 1 if c.mf_counts else 1
    if c.init in ("quadratic", "power_pairs"):
        return 2
    rules = math.prod(c.mf_counts) if c.init == "grid" else c.clusters
    size = rules * (len(c.mf_counts) + 1 if c.order == 1 else 1) if c.mf_counts else rules
    return size * 100 + c.iterations  # fewer iterations: closer to the initial premise


def fit(candidate: Candidate, x: FloatArray, y: FloatArray, epochs: int, seed: int,
        optimiser: str = "lm", check: tuple[FloatArray, FloatArray] | None = None,
        on_epoch: Callable[[int, float, float | None], None] | None = None,
        should_stop: Callable[[], bool] | None = None) -> tuple[Anfis, TrainResult]:
    """Train the candidate on all of x, y (raw units); returns the initial model and the
    result (a log-input model trains on ln x and predicts from raw x)."""
    if candidate.log_inputs and not candidate.is_baseline:
        logged = (np.log(check[0]), check[1]) if check is not None else None
        initial, result = fit(Candidate(candidate.init, candidate.mf_type, candidate.order,
                                        candidate.ridge, candidate.mf_counts,
                                        candidate.clusters, candidate.iterations),
                              np.log(x), y, epochs, seed, optimiser, logged, on_epoch,
                              should_stop)
        initial.log_inputs = True
        result.model.log_inputs = True
        return initial, result
    if candidate.is_baseline:
        model = BASELINES[candidate.init](x, y)
        err = model.predict(x) - y
        rmse = float(np.sqrt(np.mean(err * err)))
        result = TrainResult(model=model, train_rmse=[rmse], step_sizes=[0.0], best_epoch=1,
                             epochs_run=1)
        if check is not None:
            ce = model.predict(check[0]) - check[1]
            result.check_rmse = [float(np.sqrt(np.mean(ce * ce)))]
        if on_epoch is not None:
            on_epoch(1, rmse, result.check_rmse[0] if result.check_rmse else None)
        return model.copy(), result
    initial = candidate.initial(x, seed)
    if optimiser == "lm":
        epochs = candidate.iterations or epochs
        results = lm.train_batch([initial.copy()], x, y, None, epochs, ridge=candidate.ridge,
                                 check=check, on_iteration=on_epoch, should_stop=should_stop)
        if results is None:
            return initial, TrainResult(model=initial.copy(), interrupted=True)
        return initial, results[0]
    result = train(initial.copy(), x, y, epochs, ridge=candidate.ridge, check=check,
                   on_epoch=on_epoch, should_stop=should_stop)
    return initial, result


__all__ = ["OPTIMISERS", "Candidate", "CvScore", "Estimate", "Selection", "cross_validate",
           "all_positive", "baseline_candidates", "extrapolation_folds", "ranking_error",
           "GATE_FACTOR", "RACE_AFTER", "RACE_FACTOR", "default_candidates", "gate_probes", "fit", "fold_predictions", "fold_ids",
           "make_folds", "mape_pct",
           "select"]
