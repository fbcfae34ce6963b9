"""Conservative levels under uncertainty: what `[control] friction_margin` costs in oil and
buys in levels too low, for margins from none to the largest held-out residual.

    .venv/bin/python benchmarks/margin_bench.py [--samples 20000] [--seed 0] [--json FILE]

Two scenarios, both on the source's friction levels (515/530/545/560 N, base PRI 10-30 s):

1. Grouped CV: the default friction training on the source's 48 experiments
   (`guidelube train` defaults), and the held-out predictions of its grouped
   cross-validation (whole interior levels of the inputs held out, and their combinations:
   the estimate of the error between grid points). Each held-out prediction picks a level
   with the margin; the measured FKZ gives the level it should have had.
2. Mixed simulated shift: conditions drawn from a mix (half uniform over the input ranges,
   i.e. between grid points, a quarter on the grid, a quarter near the five validation
   levels), the "true" dry friction the simulator's (trilinear between the measured grid),
   plus a shift per sample drawn from a mix that stands for a machine that has moved since
   its training (-5, 0, 0, +5 or +10 N, plus N(0, 2 N) noise). The default model predicts
   from the conditions alone.

Oil per cycle assumes R = 1 (the level's full base PRI x 1.8 ml/s), so it measures the level
choice only; "saved" is against the ordinary 54 ml per cycle. A level too low gives less oil
than the true friction calls for.
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import platform
import sys
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parent.parent
DATA = REPO / "tools" / "guidelube_tools" / "sim" / "data"
FIXED_MARGINS_N = (2.0, 5.0, 10.0)
QUANTILES = ("p50", "p90", "p95", "max")
SHIFTS_N = (-5.0, 0.0, 0.0, 5.0, 10.0)
SHIFT_NOISE_N = 2.0


def levels(values: np.ndarray, bounds: np.ndarray) -> np.ndarray:
    """The control law's half-open levels (lower bound excluded), vectorised."""
    return np.searchsorted(bounds, values, side="left") + 1


def score(predicted: np.ndarray, actual: np.ndarray, margin: float, control: Any) -> dict[str, Any]:
    bounds = np.asarray(control.friction_levels_n, dtype=float)
    base = np.asarray(control.base_pri_s, dtype=float)
    picked = levels(predicted + margin, bounds)
    true = levels(actual, bounds)
    flow_ml_s = control.pump_flow_ml_min / 60.0
    oil = base[picked - 1] * flow_ml_s
    needed = base[true - 1] * flow_ml_s
    ordinary = control.ordinary_on_s * flow_ml_s
    n = len(actual)
    return {
        "margin_n": round(float(margin), 3),
        "rows": n,
        "right_pct": 100.0 * float(np.mean(picked == true)),
        "too_low_pct": 100.0 * float(np.mean(picked < true)),
        "too_low_by_2_pct": 100.0 * float(np.mean(true - picked >= 2)),
        "too_high_pct": 100.0 * float(np.mean(picked > true)),
        "oil_ml_per_cycle": float(oil.mean()),
        "oil_saved_pct": 100.0 * (1.0 - float(oil.mean()) / ordinary),
        "oil_short_ml_per_cycle": float(np.maximum(needed - oil, 0).mean()),
    }


def residual_quantiles(predicted: np.ndarray, actual: np.ndarray) -> dict[str, float]:
    r = np.abs(predicted - actual)
    return {"p50": float(np.quantile(r, 0.5)), "p90": float(np.quantile(r, 0.9)),
            "p95": float(np.quantile(r, 0.95)), "max": float(r.max())}


def mixed_shift(model: Any, n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    from guidelube.fis import Evaluator
    from guidelube_tools.sim.tables import (
        DOCS_MM,
        FEEDS_MM_REV,
        SPEEDS_RPM,
        dry_friction_z,
        validation_levels,
    )

    rng = np.random.default_rng(seed)
    lo = np.array([SPEEDS_RPM[0], DOCS_MM[0], FEEDS_MM_REV[0]])
    hi = np.array([SPEEDS_RPM[-1], DOCS_MM[-1], FEEDS_MM_REV[-1]])
    n_between, n_grid = n // 2, n // 4
    n_levels = n - n_between - n_grid
    between = lo + rng.random((n_between, 3)) * (hi - lo)
    grid = np.array([(s, d, f) for s in SPEEDS_RPM for d in DOCS_MM for f in FEEDS_MM_REV])
    on_grid = grid[rng.integers(0, len(grid), n_grid)]
    lv = np.array([(v.speed_rpm, v.doc_mm, v.feed_mm_rev) for v in validation_levels()])
    near = lv[rng.integers(0, len(lv), n_levels)] + rng.normal(0, 0.03, (n_levels, 3)) * (hi - lo)
    x = np.clip(np.vstack([between, on_grid, near]), lo, hi)
    truth_table = dry_friction_z()
    truth = np.array([truth_table(*row) for row in x])
    shift = rng.choice(SHIFTS_N, n) + rng.normal(0, SHIFT_NOISE_N, n)
    predicted, _ = Evaluator(model).evaluate_batch(x)
    return np.asarray(predicted, dtype=float), truth + shift


def _same_as_shipped(fis: Any) -> str:
    from guidelube.fis import load_fis

    shipped = load_fis(REPO / "firmware_py" / "guidelube" / "models" / "friction_default.json")
    a, b = fis.content(), shipped.content()
    a["provenance"].pop("created", None)
    b["provenance"].pop("created", None)
    if a == b:
        return "the shipped friction_default.json, which differs only in its creation time"
    return f"not the shipped friction_default.json: identity {fis.identity[:23]}..."


def table(rows: list[dict[str, Any]], policy_names: list[str]) -> list[str]:
    out = [
        "| margin | N | levels right | too low | too low by >= 2 | too high | oil ml/cycle | "
        "oil saved vs ordinary | oil short of need, ml/cycle |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for name, r in zip(policy_names, rows, strict=True):
        out.append(
            f"| {name} | {r['margin_n']:g} | {r['right_pct']:.1f} % | {r['too_low_pct']:.1f} % | "
            f"{r['too_low_by_2_pct']:.1f} % | {r['too_high_pct']:.1f} % | "
            f"{r['oil_ml_per_cycle']:.1f} | {r['oil_saved_pct']:.1f} % | "
            f"{r['oil_short_ml_per_cycle']:.2f} |"
        )
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=20_000, help="mixed-shift samples")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", type=Path, help="also write the numbers here")
    args = ap.parse_args()

    from guidelube.config.control import ControlConfig
    from guidelube_tools.anfis.trainer import Progress, TrainOptions, run_training

    control = ControlConfig()
    outcome = run_training(
        TrainOptions(data=str(DATA / "table_4_6_friction.csv"),
                     inputs=["speed_rpm", "doc_mm", "feed_mm_rev"], target="FKZ_N"),
        Progress(),
    )
    grouped = outcome.cv.grouped if outcome.cv is not None else None
    if grouped is None:
        print("margin_bench: the training has no grouped CV estimate", file=sys.stderr)
        return 1
    g_pred = np.asarray(grouped.predicted, dtype=float)
    g_act = np.asarray(grouped.actual, dtype=float)
    q = residual_quantiles(g_pred, g_act)
    file_q = (outcome.fis.validation.residual_quantiles.model_dump()
              if outcome.fis.validation is not None else None)

    safe = (outcome.fis.validation.safe_margin
            if outcome.fis.validation is not None else None)
    names = ["none"] + [f"{m:g} N" for m in FIXED_MARGINS_N] + [f'"auto" {k}' for k in QUANTILES]
    margins = [0.0, *FIXED_MARGINS_N, *[q[k] for k in QUANTILES]]
    if safe is not None:  # the default "auto" (friction_margin_quantile = "safe")
        names.append('"auto" safe (default)')
        margins.append(float(safe.margin_n))
    extra = outcome.cv.extrapolation if outcome.cv is not None else None
    deepest = int(np.max(grouped.depth)) if len(grouped.depth) else 0
    between = np.asarray(grouped.depth) == deepest
    s_pred, s_act = mixed_shift(outcome.fis, args.samples, args.seed)
    results = {
        "grouped_cv": [score(g_pred, g_act, m, control) for m in margins],
        "grouped_cv_all_inputs_between": [
            score(g_pred[between], g_act[between], m, control) for m in margins],
        "mixed_shift": [score(s_pred, s_act, m, control) for m in margins],
    }
    if extra is not None:
        results["extrapolation_cv"] = [
            score(np.asarray(extra.predicted, dtype=float), np.asarray(extra.actual, dtype=float),
                  m, control) for m in margins]
    when = dt.datetime.now(dt.UTC).strftime("%Y-%m-%d %H:%M UTC")
    machine = (f"{platform.machine()}, {os.cpu_count()} CPUs, Linux {platform.release()}, "
               f"Python {platform.python_version()}, numpy {np.__version__}")
    lines = [
        "# Friction margin: oil saved against levels too low",
        "",
        f"Measured by `.venv/bin/python benchmarks/margin_bench.py --samples {args.samples} "
        f"--seed {args.seed}` ({when}). Machine: {machine}. Nothing here is timed: the "
        "numbers are counts.",
        "",
        f"Model: the default friction training on the source's 48 experiments "
        f"({outcome.metrics.get('setup', outcome.candidate.label())}; "
        f"{_same_as_shipped(outcome.fis)}). Grouped-CV held-out predictions: "
        f"{len(g_act)} (rows held out in several folds count once per fold); "
        f"absolute residual quantiles p50 {q['p50']:.2f}, p90 {q['p90']:.2f}, "
        f"p95 {q['p95']:.2f}, max {q['max']:.2f} N"
        + (f" (the file's validation says p90 {file_q['p90']:.2f} N)" if file_q else "")
        + ". \"auto\" margins use these; \"auto\" safe is the file's `validation.safe_margin` "
        + (f"({safe.margin_n:g} N: at most 1 in 20 held-out under-predictions of the interior "
           "and extrapolation folds exceed it)" if safe is not None else "(none)") + ".",
        "",
        "Oil per cycle at R = 1 (the level's base PRI x 1.8 ml/s), saved against the ordinary "
        "54 ml; \"oil short\" is the mean shortfall against the level the true friction calls "
        "for.",
        "",
        f"## Grouped CV (held-out predictions, every fold: {len(g_act)})",
        "",
        *table(results["grouped_cv"], names),
        "",
        f"## Grouped CV, the folds holding out every input at once (depth {deepest}: speed, "
        "depth of cut and feed all between training levels, like the source's 18 validation "
        f"experiments; {int(between.sum())} predictions)",
        "",
        *table(results["grouped_cv_all_inputs_between"], names),
        "",
        *([f"## Extrapolation CV (the lowest or highest level of an input, or of two, held "
           f"out: {len(extra.actual)} predictions)", "", *table(results["extrapolation_cv"], names),
           ""] if extra is not None else []),
        f"## Mixed simulated shift ({args.samples} conditions, seed {args.seed})",
        "",
        "Half uniform over the input ranges, a quarter on the grid, a quarter near the five "
        "validation levels; truth: the simulator's dry friction (trilinear between the "
        f"measured grid) plus a shift drawn from {list(SHIFTS_N)} N and N(0, "
        f"{SHIFT_NOISE_N:g} N) noise.",
        "",
        *table(results["mixed_shift"], names),
        "",
    ]
    text = "\n".join(lines)
    print(text)
    if args.json:
        args.json.write_text(json.dumps({"when": when, "machine": machine, "quantiles": q,
                                         "results": results}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
