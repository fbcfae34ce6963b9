"""The training run behind `guidelube train` and scripts/build-models: data in, a FIS file
model, its metrics and its learning history out.

Set-ups: `faithful` is the source's ([4 3 4] bell MFs, first order, 50 epochs, no
selection); otherwise the set-up is chosen by k-fold CV over the default search space,
narrowed by whatever options the user fixed (--mfs, --mf-type, --order, --ridge, --init).
Either way the CV error of the set-up used is measured and reported, because the training
error alone says nothing about a model that can interpolate its grid.
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from guidelube import __version__
from guidelube.errors import GuidelubeError, InputError
from guidelube.fis import FisModel

from guidelube_tools.anfis.data import Dataset, distinct, read_dataset
from guidelube_tools.anfis.export import to_fis_model
from guidelube_tools.anfis.hybrid import TrainResult
from guidelube_tools.anfis.lm import DEFAULT_ITERATIONS
from guidelube_tools.anfis.network import Anfis
from guidelube_tools.anfis.select import (
    GATE_FACTOR,
    OPTIMISERS,
    RACE_AFTER,
    RACE_FACTOR,
    Candidate,
    CvScore,
    Estimate,
    baseline_candidates,
    cross_validate,
    default_candidates,
    extrapolation_folds,
    fit,
    make_folds,
    mape_pct,
    select,
)

TRAINER_NAME = "guidelube train"
FAITHFUL_MFS = (4, 3, 4)
FAITHFUL_EPOCHS = 50
# MATLAB's recursive LSE starts from a covariance of 1e6 I, i.e. a ridge of about 1e-6
# in its units; a tiny relative ridge here gives the same near-minimum-norm solution.
FAITHFUL_RIDGE = 1e-9

# What the source's tables call their targets, and what the controller calls the models.
KNOWN_TARGETS: dict[str, tuple[str, str, str]] = {
    # column: (role, output name, axis)
    "IZ_A": ("current", "dry_current_a", "z"),
    "IX_A": ("current", "dry_current_x_a", "x"),
    "FKZ_N": ("friction", "kinetic_friction_z_n", "z"),
    "FKX_N": ("friction", "kinetic_friction_x_n", "x"),
}


class Interrupted(GuidelubeError):
    """Ctrl-C before any model existed: nothing is written."""

    exit_code = 130


@dataclass
class TrainOptions:
    data: str
    inputs: list[str]
    target: str
    faithful: bool = False
    check: str | None = None
    epochs: int | None = None
    mfs: list[int] | None = None
    mf_type: str | None = None
    order: int | None = None
    ridge: float | None = None
    init: str | None = None  # "grid" or "fcm"
    clusters: int | None = None
    seed: int = 0
    folds: int = 8
    cv_epochs: int | None = None
    role: str | None = None
    output_name: str | None = None
    input_names: list[str] | None = None
    name: str | None = None
    optimiser: str | None = None  # "lm" (default) or "matlab" (the --faithful one)
    racing: bool = True  # the default search races (select.RACE_AFTER); --no-racing
    # the default search's fuzzy set-ups whatever the gate says (select.GATE_FACTOR;
    # --search full)
    full_search: bool = False

    def effective_optimiser(self) -> str:
        if self.optimiser is not None:
            return self.optimiser
        return "matlab" if self.faithful else "lm"

    def effective_epochs(self) -> int:
        if self.epochs is not None:
            return self.epochs
        return FAITHFUL_EPOCHS if self.effective_optimiser() == "matlab" else DEFAULT_ITERATIONS


@dataclass
class Progress:
    """Hooks the command uses to drive its progress bar; all optional."""

    stage: Callable[[str, int], None] = lambda name, total: None
    advance: Callable[[], None] = lambda: None


@dataclass
class TrainOutcome:
    fis: FisModel
    result: TrainResult
    initial: Anfis
    candidate: Candidate
    cv: CvScore | None
    scores: list[CvScore]
    metrics: dict[str, Any]
    options: dict[str, Any]
    dataset: Dataset
    check: Dataset | None = None
    interrupted: bool = False
    notes: list[str] = field(default_factory=list)


def validate_options(opt: TrainOptions) -> None:
    if not opt.inputs:
        raise InputError("--inputs: name at least one input column")
    if opt.epochs is not None and not 1 <= opt.epochs <= 100_000:
        raise InputError(f"--epochs {opt.epochs}: must be between 1 and 100000")
    if opt.mfs is not None:
        if len(opt.mfs) != len(opt.inputs):
            raise InputError(
                f"--mfs {','.join(map(str, opt.mfs))}: {len(opt.mfs)} counts for "
                f"{len(opt.inputs)} inputs"
            )
        if any(not 1 <= m <= 12 for m in opt.mfs):
            raise InputError("--mfs: each count must be between 1 and 12")
    if opt.mf_type is not None and opt.mf_type not in ("gbellmf", "gaussmf"):
        raise InputError(f"--mf-type {opt.mf_type}: the trainer tunes gbellmf or gaussmf")
    if opt.order is not None and opt.order not in (0, 1):
        raise InputError(f"--order {opt.order}: must be 0 (constant) or 1 (linear)")
    if opt.ridge is not None and not (opt.ridge >= 0 and math.isfinite(opt.ridge)):
        raise InputError(f"--ridge {opt.ridge}: must be a finite number >= 0")
    if opt.init is not None and opt.init not in ("grid", "fcm"):
        raise InputError(f"--init {opt.init}: must be grid or fcm")
    if opt.init == "fcm" and opt.mfs is not None:
        raise InputError("--mfs is for --init grid; fuzzy c-means takes --clusters")
    if opt.clusters is not None and opt.clusters < 2:
        raise InputError(f"--clusters {opt.clusters}: must be >= 2")
    if not 2 <= opt.folds <= 1000:
        raise InputError(f"--folds {opt.folds}: must be between 2 and 1000")
    if opt.input_names is not None and len(opt.input_names) != len(opt.inputs):
        raise InputError(
            f"--input-names: {len(opt.input_names)} names for {len(opt.inputs)} inputs"
        )
    if opt.faithful and len(opt.inputs) != 3:
        raise InputError(
            f"--faithful is the source's [4 3 4] set-up for three inputs, got {len(opt.inputs)}"
        )
    if opt.optimiser is not None and opt.optimiser not in OPTIMISERS:
        raise InputError(f"--optimiser {opt.optimiser}: must be lm or matlab")
    if opt.faithful and opt.optimiser not in (None, "matlab"):
        raise InputError("--faithful trains with MATLAB's step rule: leave out --optimiser")
    if opt.role is None and opt.target not in KNOWN_TARGETS:
        raise InputError(
            f"--role: cannot tell the model's role from the target {opt.target!r}; "
            "give --role current or --role friction"
        )


def candidates_for(opt: TrainOptions, x: np.ndarray) -> list[Candidate]:
    """The search space, narrowed by the options the user fixed."""
    if opt.faithful:
        return [Candidate(init="grid", mf_type="gbellmf", order=1, ridge=FAITHFUL_RIDGE,
                          mf_counts=FAITHFUL_MFS)]
    base = [c for c in default_candidates(x) if not c.is_baseline]
    if opt.init == "fcm" or opt.clusters is not None:
        clusters = [opt.clusters] if opt.clusters is not None else [4, 8]
        ridges = [opt.ridge] if opt.ridge is not None else sorted({c.ridge for c in base})
        orders = [opt.order] if opt.order is not None else [0, 1]
        return [Candidate(init="fcm", mf_type="gaussmf", order=o, ridge=r, clusters=k)
                for k in clusters for o in orders for r in ridges
                if k < x.shape[0]]
    if opt.mfs is not None:
        shapes = [tuple(opt.mfs)]
        base = [Candidate(init="grid", mf_type=t, order=o, ridge=r, mf_counts=shapes[0])
                for t in ("gbellmf", "gaussmf") for o in (0, 1)
                for r in sorted({c.ridge for c in base})]
    if opt.init == "grid":
        base = [c for c in base if c.init == "grid"]
    if opt.mf_type is not None:
        base = [c for c in base if c.mf_type == opt.mf_type]
    if opt.order is not None:
        base = [c for c in base if c.order == opt.order]
    if opt.ridge is not None:
        seen: dict[tuple[Any, ...], Candidate] = {}
        for c in base:
            c2 = Candidate(init=c.init, mf_type=c.mf_type, order=c.order, ridge=opt.ridge,
                           mf_counts=c.mf_counts, clusters=c.clusters)
            seen[(c2.init, c2.mf_type, c2.order, c2.mf_counts, c2.clusters)] = c2
        base = list(seen.values())
    if opt.epochs is not None and opt.effective_optimiser() == "lm":
        # a fixed --epochs (or --cv-epochs) fixes the LM iterations: no early-stopping search
        base = [c.with_iterations(opt.cv_epochs or opt.epochs) for c in base]
    if not narrowed(opt):
        base = baseline_candidates(x) + base
    return base


def narrowed(opt: TrainOptions) -> bool:
    """True when the user fixed part of the set-up: the baselines are then scored for the
    report but not chosen (the user asked for a fuzzy model of that kind)."""
    return opt.faithful or any(v is not None for v in (opt.mfs, opt.mf_type, opt.order,
                                                       opt.ridge, opt.init, opt.clusters))


def created_time() -> str:
    """Now, or SOURCE_DATE_EPOCH when set, so that a rebuild can be byte-identical."""
    epoch = os.environ.get("SOURCE_DATE_EPOCH")
    stamp = float(epoch) if epoch and epoch.strip().isdigit() else time.time()
    return time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(stamp))


def release_free_memory() -> None:
    """Give the heap's free pages back to the system (glibc's malloc_trim) between the
    stages of a training: numpy's freed arrays otherwise stay in the heap and the next
    stage's peak lands on top of them (a million rows: 60 MB held after the search).
    Without glibc, nothing."""
    try:
        import ctypes

        ctypes.CDLL("libc.so.6").malloc_trim(0)
    except (OSError, AttributeError):
        pass


def run_training(opt: TrainOptions, progress: Progress | None = None,
                 should_stop: Callable[[], bool] | None = None) -> TrainOutcome:
    validate_options(opt)
    prog = progress or Progress()
    data = read_dataset(opt.data, opt.inputs, opt.target)
    check = read_dataset(opt.check, opt.inputs, opt.target) if opt.check else None
    optimiser = opt.effective_optimiser()
    epochs = opt.effective_epochs()
    cv_epochs = opt.cv_epochs or epochs
    candidates = candidates_for(opt, data.x)
    if not candidates:
        raise InputError("the options leave no set-up to train (check --clusters against the rows)")
    search = candidates if not narrowed(opt) else baseline_candidates(data.x) + candidates
    notes: list[str] = []
    interrupted = False
    folds = min(opt.folds, data.x.shape[0])
    names = opt.input_names or list(opt.inputs)
    racing = opt.racing and not narrowed(opt)  # a search the user narrowed is not raced
    scores: list[CvScore] = []
    raced: list[Candidate] = []
    gated: list[Candidate] = []
    cv: CvScore | None = None
    if data.x.shape[0] >= 4:
        prog.stage("cross-validating set-ups" if len(candidates) > 1 else "cross-validating",
                   len(search))
        cv_x, cv_y = cv_sample(data.x, data.y, opt.seed)
        if cv_x.shape[0] < data.x.shape[0]:
            notes.append(f"cross-validated on a seeded sample of {cv_x.shape[0]:,} of the "
                         f"{data.x.shape[0]:,} rows; the chosen set-up is trained on all")
        selection = select(search, cv_x, cv_y, folds=folds, epochs=cv_epochs,
                           seed=opt.seed, names=names, optimiser=optimiser,
                           on_candidate=lambda k, s: prog.advance(), should_stop=should_stop,
                           race=racing, gate=racing and not opt.full_search)
        scores, raced, gated = selection.scores, selection.raced, selection.gated
        if gated:
            probes = [s for s in scores if not s.candidate.is_baseline]
            notes.append(f"{len(gated)} fuzzy set-ups not searched: the best of "
                         f"{len(probes)} probes (their initial premises, consequents solved) "
                         f"scored {selection.gate_ratio:.2f}x the best baseline's ranking error, "
                         f"over the gate's {GATE_FACTOR:g}x (--search full searches them)")
        if raced:
            notes.append(f"{len(raced)} of the {len(search) - len(baseline_candidates(data.x))} "
                         f"fuzzy set-ups stopped after {RACE_AFTER} LM iterations (racing): their "
                         f"ranking error ({scores[0].ranked_by}) was over {RACE_FACTOR:g}x the "
                         "best so far")
        allowed = [s for s in scores if s.candidate in candidates
                   or s.candidate.with_iterations(0) in candidates]
        if selection.interrupted:
            interrupted = True
            if not allowed:
                raise Interrupted("interrupted before any set-up was scored; nothing written")
            notes.append(f"interrupted: {len(scores)} of {len(search)} set-ups scored")
        allowed, held_back = extrapolation_guard(allowed, scores, narrowed(opt))
        if held_back:
            notes.append(f"{held_back} set-up(s) ranked above the one written extrapolate worse "
                         "than the best baseline (extrapolation-cv RMSE): not shipped")
        cv = allowed[0]
        chosen = cv.candidate
        if cv.grouped is None:
            notes.append("no input has an interior level: ranked by the random k-fold only "
                         "(no grouped estimate, no validation in the file)")
        best_baseline = next((s for s in scores if s.candidate.is_baseline), None)
        if best_baseline is not None and best_baseline.rmse < cv.rmse:
            notes.append(f"the {best_baseline.candidate.label()} baseline is better on the "
                         f"{cv.ranked_by} estimate (ranking error {best_baseline.rmse:.4g} "
                         f"against {cv.rmse:.4g}): the set-up was fixed by the options")
        if cv.extrapolation is not None:
            notes.append(extrapolation_note(cv, scores))
    else:
        chosen = candidates[0]
        notes.append("fewer than 4 rows: no cross-validation")
    release_free_memory()  # the search's arrays are gone: the fit starts from less
    prog.stage(f"training {chosen.label()}", epochs)
    check_xy = (check.x, check.y) if check is not None else None
    stop_now = should_stop if not interrupted else (lambda: False)
    final = chosen.with_iterations(epochs) if opt.epochs is not None and not chosen.is_baseline else chosen
    initial, result = fit(final, data.x, data.y, epochs, opt.seed, optimiser, check=check_xy,
                          on_epoch=lambda e, t, c: prog.advance(), should_stop=stop_now)
    if result.interrupted:
        interrupted = True
        if result.epochs_run == 0:
            raise Interrupted("interrupted before the first epoch; nothing written")
        notes.append(f"interrupted after {result.epochs_run} of {epochs} epochs")
    release_free_memory()
    model = result.model
    pred = model.predict(data.x)
    err = pred - data.y
    role, out_name, axis = KNOWN_TARGETS.get(opt.target, (opt.role or "", opt.target.lower(), "z"))
    role = opt.role or role
    rand = cv.random if cv else None
    grouped = cv.grouped if cv else None
    extra = cv.extrapolation if cv else None
    metrics: dict[str, Any] = {
        "setup": chosen.label(),
        "rules": model.n_rules,
        "consequent_params": model.n_consequent_params,
        "premise_params": 0 if chosen.is_baseline else int(sum(p.size for p in model.premise)),
        "train_rows": int(data.x.shape[0]),
        "train_rmse": float(np.sqrt(np.mean(err * err))),
        "train_mape_pct": mape_pct(data.y, pred),
        "train_max_ape_pct": float(np.max(np.abs(err[data.y != 0] / data.y[data.y != 0])) * 100)
        if np.any(data.y != 0) else math.nan,
        "selected_by": cv.ranked_by if cv else None,
        "ranking_error": cv.rmse if cv else None,
        "grouped_cv_rmse": grouped.rmse if grouped else None,
        "grouped_cv_mape_pct": grouped.mape_pct if grouped else None,
        "grouped_cv_max_ape_pct": grouped.max_ape_pct if grouped else None,
        "grouped_cv_folds": grouped.folds if grouped else None,
        "grouped_cv_rows": int(grouped.actual.size) if grouped else None,
        "extrapolation_cv_rmse": extra.rmse if extra else None,
        "extrapolation_cv_mape_pct": extra.mape_pct if extra else None,
        "extrapolation_cv_max_ape_pct": extra.max_ape_pct if extra else None,
        "extrapolation_cv_folds": extra.folds if extra else None,
        "extrapolation_cv_rows": int(extra.actual.size) if extra else None,
        "cv_rmse": rand.rmse if rand else None,
        "cv_mape_pct": rand.mape_pct if rand else None,
        "cv_folds": rand.folds if rand else None,
        "cv_epochs": cv_epochs,
        "setups_searched": len(scores),  # scores: a set-up at each LM iteration count
        "setups": len({sc.candidate.with_iterations(0) for sc in scores}),
        "setups_raced": len(raced),
        "setups_gated": len(gated),  # fuzzy set-ups the gate left out (select.GATE_FACTOR)
        "optimiser": optimiser,
        "epochs": epochs,
        "epochs_run": result.epochs_run,
        "best_epoch": result.best_epoch,
        "interrupted": interrupted,
    }
    margin: dict[str, Any] | None = None
    if role == "friction" and grouped is not None:
        metrics["grouped_cv_levels"] = level_counts(grouped)
        if extra is not None:
            metrics["extrapolation_cv_levels"] = level_counts(extra)
        if cv is not None:
            margin = safe_margin(cv.held_out())
            metrics["safe_margin"] = margin
    if check is not None:
        cpred = model.predict(check.x)
        cerr = cpred - check.y
        metrics["check_rows"] = int(check.x.shape[0])
        metrics["check_rmse"] = float(np.sqrt(np.mean(cerr * cerr)))
        metrics["check_mape_pct"] = mape_pct(check.y, cpred)
    out_name = opt.output_name or out_name
    input_names = names
    options: dict[str, Any] = {
        "data_file": Path(opt.data).name,
        "inputs": list(opt.inputs),
        "target": opt.target,
        "check_file": Path(opt.check).name if opt.check else None,
        "check_sha256": check.sha256 if check else None,
        "mode": "faithful" if opt.faithful else "cv-selected",
        "setup": chosen.as_dict(),
        "optimiser": optimiser,
        "epochs": epochs,
        "folds": folds,
        "seed": opt.seed,
        "input_normalisation": "training range to [0, 1] during training",
    }
    if not opt.faithful:  # the source's set-up has no search to race
        options["racing"] = racing
        options["search"] = "full" if opt.full_search else "auto"
    if optimiser == "matlab":
        options["initial_step"] = 0.01
    provenance = {
        "data_sha256": data.sha256,
        "trainer": TRAINER_NAME,
        "trainer_version": __version__,
        "options": options,
        "metrics": {k: v for k, v in metrics.items()
                    if k in ("setup", "train_rmse", "train_mape_pct", "train_max_ape_pct",
                             "selected_by", "grouped_cv_rmse", "grouped_cv_mape_pct",
                             "grouped_cv_folds", "extrapolation_cv_rmse",
                             "extrapolation_cv_mape_pct", "extrapolation_cv_folds",
                             "cv_rmse", "cv_mape_pct", "cv_folds",
                             "check_rmse", "check_mape_pct", "best_epoch", "epochs_run",
                             "interrupted") and v is not None},
        "created": created_time(),
    }
    name = opt.name or f"{role}_{'faithful' if opt.faithful else 'default'}"
    how = ("the source's set-up (interpolates its grid)" if opt.faithful
           else f"chosen by {cv.ranked_by if cv else 'no'} CV among {metrics['setups']} set-ups")
    description = f"{out_name} over {', '.join(input_names)}: {chosen.label()}, {how}"
    fis = to_fis_model(
        model, name=name, role=role, input_names=input_names, output_name=out_name,
        output_range=(float(data.y.min()), float(data.y.max())), description=description,
        provenance=provenance, axis=axis,
        validation=validation_of(grouped, extra, margin) if grouped is not None else None,
        training_domain=training_domain(data.x, input_names),
        input_ranges=[(float(lo), float(hi)) for lo, hi in
                      zip(data.x.min(axis=0), data.x.max(axis=0), strict=True)],
    )
    return TrainOutcome(fis=fis, result=result, initial=initial, candidate=chosen, cv=cv,
                        scores=scores, metrics=metrics, options=options, dataset=data,
                        check=check, interrupted=interrupted, notes=notes)


def _held_out_block(est: Estimate, method: str) -> dict[str, Any] | None:
    summary = est.summary()
    values = [summary["rmse"], summary["mape_pct"], summary["max_ape_pct"],
              *est.quantiles().values()]
    if not all(isinstance(v, float) and math.isfinite(v) for v in values):
        return None
    return {"method": method, "folds": est.folds, "rows": int(est.actual.size),
            "mape_pct": est.mape_pct, "max_ape_pct": est.max_ape_pct, "rmse": est.rmse,
            "residual_quantiles": est.quantiles()}


def validation_of(est: Estimate, extrapolation: Estimate | None = None,
                  margin: dict[str, Any] | None = None) -> dict[str, Any] | None:
    """The file's `validation` block: the grouped (interior) estimate of the set-up
    written, its extrapolation estimate, and the safe friction margin (friction models)."""
    out = _held_out_block(est, "grouped-cv")
    if out is None:
        return None
    if extrapolation is not None:
        block = _held_out_block(extrapolation, "extrapolation-cv")
        if block is not None:
            out["extrapolation"] = block
    if margin is not None:
        out["safe_margin"] = {k: margin[k] for k in SAFE_MARGIN_FIELDS}
    return out


def extrapolation_guard(allowed: list[CvScore], scores: list[CvScore],
                        narrowed_search: bool) -> tuple[list[CvScore], int]:
    """The default search never ships a set-up that extrapolates worse than the best
    baseline (lowest extrapolation-cv RMSE among them): such set-ups move behind every
    one that does not (kept, so an options-narrowed search still has its set-up). Returns
    the reordered list and how many were moved from above the new first."""
    if narrowed_search:
        return allowed, 0
    base = [s.extrapolation.rmse for s in scores
            if s.candidate.is_baseline and s.extrapolation is not None]
    if not base:
        return allowed, 0
    bound = min(base)
    ok = [s for s in allowed if s.extrapolation is None or s.candidate.is_baseline
          or s.extrapolation.rmse <= bound]
    if not ok:
        return allowed, 0
    moved = allowed.index(ok[0])
    return ok + [s for s in allowed if s not in ok], moved


def extrapolation_note(cv: CvScore, scores: list[CvScore]) -> str:
    """How the set-up written extrapolates, against the baselines."""
    assert cv.extrapolation is not None
    parts = [f"{s.candidate.label()} {s.extrapolation.rmse:.4g}" for s in scores
             if s.candidate.is_baseline and s.extrapolation is not None]
    return (f"extrapolation-cv ({cv.extrapolation.folds} folds, {cv.extrapolation.actual.size} "
            f"held-out rows): RMSE {cv.extrapolation.rmse:.4g}, MAPE "
            f"{cv.extrapolation.mape_pct:.3g} % (interior {cv.ranking.rmse:.4g}); baselines: "
            + ", ".join(parts))


# the safe margin keeps too-low levels at or below this share of the held-out predictions
SAFE_MARGIN_TOO_LOW = 0.05
SAFE_MARGIN_FIELDS = ("margin_n", "too_low_target", "under_margin_rate", "too_low_rate",
                      "too_low_rate_unmargined", "rows", "levels_n", "oil_vs_no_margin_pct",
                      "saving_vs_ordinary_pct", "saving_vs_ordinary_unmargined_pct")


def safe_margin(est: Estimate, levels_n: tuple[float, ...] | None = None,
                base_pri_s: tuple[float, ...] | None = None,
                target: float = SAFE_MARGIN_TOO_LOW) -> dict[str, Any]:
    """The friction margin (N) that keeps too-low levels at or below `target` of the
    held-out predictions wherever the level boundaries fall: a level too low needs the
    measured friction more than the margin above the prediction, so the margin is the
    smallest value (to 0.01 N, upwards) that at most `target` of the held-out
    under-predictions (measured - predicted) exceed. Read on the interior and the
    extrapolation folds pooled (CvScore.held_out). A count of too-low levels at the
    held-out conditions themselves (the control law's half-open levels: a prediction p
    gets the level of p + margin) depends on where the grid's frictions sit against the
    boundaries (on the source's grid it allowed a third of this margin); it is reported
    beside it, with and without the margin, and so is the cost: the base PRI summed over
    the same predictions (R = 1) against no margin and against the maker's timer (the
    highest base PRI)."""
    from bisect import bisect_left

    from guidelube import source  # the config's defaults, without the config models

    bounds = levels_n if levels_n is not None else source.FRICTION_LEVELS_N
    pri = base_pri_s if base_pri_s is not None else source.BASE_PRI_S
    actual = np.asarray(est.actual, dtype=np.float64)
    pred = np.asarray(est.predicted, dtype=np.float64)
    under = np.sort(actual - pred)[::-1]  # largest under-prediction first
    allowed = int(math.floor(target * actual.size + 1e-9))
    margin = 0.0
    if allowed < under.size and under[allowed] > 0:
        margin = math.ceil(float(under[allowed]) * 100.0 - 1e-9) / 100.0
        while np.sum(under > margin) > allowed:  # rounding never leaves more above it
            margin = round(margin + 0.01, 2)

    def levels(values: np.ndarray) -> np.ndarray:
        return np.array([bisect_left(bounds, float(v)) for v in values])

    lv_a, lv0, lvm = levels(actual), levels(pred), levels(pred + margin)
    oil0 = float(sum(pri[k] for k in lv0))
    oilm = float(sum(pri[k] for k in lvm))
    ordinary = float(max(pri)) * actual.size
    return {
        "margin_n": margin,
        "too_low_target": target,
        "under_margin_rate": float(np.mean(actual - pred > margin)),
        "too_low_rate": float(np.mean(lvm < lv_a)),
        "too_low_rate_unmargined": float(np.mean(lv0 < lv_a)),
        "rows": int(actual.size),
        "levels_n": [float(b) for b in bounds],
        "oil_vs_no_margin_pct": (oilm / oil0 - 1.0) * 100.0 if oil0 > 0 else 0.0,
        "saving_vs_ordinary_pct": (1.0 - oilm / ordinary) * 100.0,
        "saving_vs_ordinary_unmargined_pct": (1.0 - oil0 / ordinary) * 100.0,
    }


# The search cross-validates on at most this many rows (a seeded sample of larger data):
# its batched folds hold every fold's predictions on every row after each iteration, which
# at a million rows would be gigabytes; 2,000 rows estimate the error of a set-up with at
# most a few hundred parameters well. The chosen set-up is then trained on all the rows.
CV_MAX_ROWS = 2_000


def cv_sample(x: np.ndarray, y: np.ndarray, seed: int) -> tuple[np.ndarray, np.ndarray]:
    if x.shape[0] <= CV_MAX_ROWS:
        return x, y
    pick = np.sort(np.random.default_rng(seed).choice(x.shape[0], CV_MAX_ROWS, replace=False))
    return x[pick], y[pick]


# the file carries at most this many conditions (guidelube.fis.model.MAX_DOMAIN_POINTS)
DOMAIN_POINTS = 4096
# larger data are rounded to this fraction of each input's span before deduplication
DOMAIN_RESOLUTION = 1 / 64


def _unique_rows(x: np.ndarray) -> np.ndarray:
    """np.unique(x, axis=0) (sorted distinct rows) in a fraction of its memory: each row
    coded as one integer from its columns' distinct values when they are few (grid data),
    else one sort order and one sorted copy."""
    if x.shape[0] == 0:
        return x.copy()
    values, codes = [], np.zeros(x.shape[0], dtype=np.int64)
    total = 1
    for i in range(x.shape[1]):
        v, inverse = np.unique(x[:, i], return_inverse=True)
        total *= v.size
        if total > DOMAIN_POINTS * DOMAIN_POINTS or total >= 2**62:
            break  # too many combinations for a code (continuous data): sort the rows
        codes *= v.size
        codes += inverse.reshape(-1)
        values.append(v)
    else:
        keys = distinct(codes)
        out = np.empty((keys.size, x.shape[1]))
        for i in range(x.shape[1] - 1, -1, -1):
            out[:, i] = values[i][keys % values[i].size]
            keys //= values[i].size
        return out
    xs = x[np.lexsort(x.T[::-1])]
    keep = np.empty(xs.shape[0], dtype=bool)
    keep[0] = True
    np.any(xs[1:] != xs[:-1], axis=1, out=keep[1:])
    return xs[keep]


def _unique_rounded(x: np.ndarray, lo: np.ndarray, step: np.ndarray) -> np.ndarray:
    """The distinct rows of x rounded to lo + k * step, each row coded as one integer (k
    is 0..64 per input), so large data cost a few vectors, not copies of x."""
    base = int(round(1 / DOMAIN_RESOLUTION)) + 1
    if base ** x.shape[1] >= 2**62:  # too many inputs for one integer code
        return _unique_rows(lo + np.round((x - lo) / step) * step)
    code = np.zeros(x.shape[0], dtype=np.int64)
    for i in range(x.shape[1]):
        code *= base
        code += np.rint((x[:, i] - lo[i]) / step[i]).astype(np.int64)
    keys = distinct(code)
    digits = np.empty((keys.size, x.shape[1]), dtype=np.int64)
    for i in range(x.shape[1] - 1, -1, -1):
        digits[:, i] = keys % base
        keys //= base
    return lo + digits * step


def training_domain(x: np.ndarray, names: list[str]) -> dict[str, Any]:
    """The distinct input conditions trained on; for larger data a deduplicated subset
    rounded to 1/64 of each input's span (then a seeded sample if still too many)."""
    # an input with more distinct values than the file holds: the rows have more too
    many = any(distinct(x[:, i]).size > DOMAIN_POINTS for i in range(x.shape[1]))
    points = _unique_rows(x) if not many else None
    if points is None or points.shape[0] > DOMAIN_POINTS:
        lo = x.min(axis=0)
        step = np.where(x.max(axis=0) > lo, (x.max(axis=0) - lo) * DOMAIN_RESOLUTION, 1.0)
        points = _unique_rounded(x, lo, step)
        if points.shape[0] > DOMAIN_POINTS:
            pick = np.random.default_rng(0).choice(points.shape[0], DOMAIN_POINTS, replace=False)
            points = points[np.sort(pick)]
    return {"inputs": list(names), "points": [[float(v) for v in row] for row in points]}


def level_counts(est: Estimate, levels_n: tuple[float, ...] | None = None) -> dict[str, Any]:
    """Friction levels of the held-out predictions against those of the measured values
    (the control law's half-open levels, config default unless given): right, too low
    (less oil than the measurement calls for) and too high; overall and for the folds
    that hold out every input at once (the conditions between the grid in all inputs)."""
    from bisect import bisect_left

    from guidelube import source  # the config's default, without the config models

    bounds = levels_n if levels_n is not None else source.FRICTION_LEVELS_N

    def count(e: Estimate) -> dict[str, int]:
        lv_a = np.array([bisect_left(bounds, float(v)) for v in e.actual])
        lv_p = np.array([bisect_left(bounds, float(v)) if math.isfinite(v) else -1
                         for v in e.predicted])
        return {"rows": int(e.actual.size), "right": int(np.sum(lv_p == lv_a)),
                "too_low": int(np.sum(lv_p < lv_a)), "too_high": int(np.sum(lv_p > lv_a))}

    out: dict[str, Any] = {"levels_n": list(bounds), "all": count(est)}
    deepest = int(est.depth.max()) if est.depth.size else 0
    if deepest > 1:
        out["all_inputs_between"] = count(est.subset(est.depth == deepest))
    return out


def cv_of(candidate: Candidate, data: Dataset, folds: int, epochs: int, seed: int,
          optimiser: str = "lm") -> list[CvScore] | None:
    """Both CV estimates of one set-up on a data set, one score per LM iteration count
    (used by the tests); None if stopped."""
    random, grouped = make_folds(data.x, list(data.inputs), folds, seed)
    extra = extrapolation_folds(data.x, list(data.inputs), seed) if grouped and optimiser == "lm" else []
    return cross_validate(candidate, data.x, data.y, random, grouped, epochs, seed, optimiser,
                          extrapolation=extra)


__all__ = ["TrainOptions", "TrainOutcome", "Progress", "run_training", "asdict"]
