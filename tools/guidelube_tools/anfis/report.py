"""The training report folder: learning curves, membership functions before and after,
the two surfaces the source showed, predicted against actual, and the metrics summary.

Plots use matplotlib's Agg backend (no screen on a workstation's CI or over ssh). The
surfaces and the predictions are computed through the firmware's own evaluator on the
written model, so the report shows what the controller will compute, not what the
trainer believes.
"""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path
from typing import Any

import numpy as np
from guidelube.fis import Evaluator, FisModel

from guidelube_tools.anfis.export import raw_mf_params
from guidelube_tools.anfis.mfs import MF_EVAL
from guidelube_tools.anfis.network import Anfis
from guidelube_tools.anfis.trainer import TrainOutcome

# The source's two surfaces (BRIEF section 5 figures): over speed and feed at DOC = 1 mm,
# and over DOC and feed at 625 rpm.
SOURCE_SURFACES = (
    ("speed_rpm", "feed_mm_rev", "doc_mm", 1.0, "surface_speed_feed.png"),
    ("doc_mm", "feed_mm_rev", "speed_rpm", 625.0, "surface_doc_feed.png"),
)


def _plt() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def write_history(outcome: TrainOutcome, folder: Path) -> None:
    res = outcome.result
    with (folder / "rmse_per_epoch.csv").open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["epoch", "train_rmse", "check_rmse", "step_size"])
        for k, tr in enumerate(res.train_rmse):
            ch = res.check_rmse[k] if k < len(res.check_rmse) else ""
            w.writerow([k + 1, repr(float(tr)), repr(float(ch)) if ch != "" else "",
                        repr(float(res.step_sizes[k]))])
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6, 4))
    epochs = np.arange(1, len(res.train_rmse) + 1)
    ax.plot(epochs, res.train_rmse, label="training")
    if res.check_rmse:
        ax.plot(epochs, res.check_rmse, label="checking")
    if res.best_epoch:
        ax.axvline(res.best_epoch, color="grey", linestyle=":", label=f"kept: epoch {res.best_epoch}")
    ax.set_xlabel("epoch")
    ax.set_ylabel(f"RMSE [{outcome.fis.output.unit}]")
    ax.set_title(f"{outcome.fis.name}: RMSE per epoch")
    ax.legend()
    fig.tight_layout()
    fig.savefig(folder / "rmse_per_epoch.png", dpi=100)
    plt.close(fig)


def write_mfs(outcome: TrainOutcome, folder: Path) -> list[str]:
    plt = _plt()
    before: Anfis = outcome.initial
    after: Anfis = outcome.result.model
    files = []
    for i, inp in enumerate(outcome.fis.inputs):
        lo, hi = inp.range
        xs = np.linspace(lo, hi, 301)
        z = (xs - after.lo[i]) / after.span[i]
        fig, ax = plt.subplots(figsize=(6, 3.5))
        fn = MF_EVAL[after.mf_type]
        mu0 = fn(z, before.premise[i])
        mu1 = fn(z, after.premise[i])
        for j in range(mu1.shape[1]):
            line = ax.plot(xs, mu1[:, j], label=f"{inp.mfs[j].name} after")[0]
            ax.plot(xs, mu0[:, j], linestyle="--", color=line.get_color(), alpha=0.6)
        ax.set_xlabel(f"{inp.name} [{inp.unit}]")
        ax.set_ylabel("membership")
        ax.set_title(f"{inp.name}: before (dashed) and after training")
        ax.set_ylim(-0.02, 1.05)
        ax.legend(fontsize="small")
        fig.tight_layout()
        name = f"mfs_{inp.name}.png"
        fig.savefig(folder / name, dpi=100)
        plt.close(fig)
        files.append(name)
    # the parameters too, for a reader who wants numbers rather than pictures
    rows = []
    for i, inp in enumerate(outcome.fis.inputs):
        p0 = raw_mf_params(before.mf_type, before.premise[i], float(before.lo[i]), float(before.span[i]))
        for j, mf in enumerate(inp.mfs):
            rows.append([inp.name, mf.name, mf.type, json.dumps(p0[j]), json.dumps(mf.params)])
    with (folder / "mfs.csv").open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["input", "mf", "type", "params_before", "params_after"])
        w.writerows(rows)
    return files


def _surface_inputs(fis: FisModel, outcome: TrainOutcome) -> list[tuple[int, int, int | None, float, str]]:
    """(i_x, i_y, i_fixed, fixed value, file) per surface: the source's two when its
    inputs are there (by CSV column or model input name), else the first two inputs at the
    other inputs' mid-range."""
    names = [i.name for i in fis.inputs]
    cols = list(outcome.dataset.inputs)

    def find(n: str) -> int | None:
        if n in names:
            return names.index(n)
        if n in cols:
            return cols.index(n)
        return None

    out = []
    for xn, yn, fn, fv, file in SOURCE_SURFACES:
        ix, iy, ifx = find(xn), find(yn), find(fn)
        if ix is not None and iy is not None and ifx is not None and len(names) == 3:
            out.append((ix, iy, ifx, fv, file))
    if not out and len(names) >= 2:
        out.append((0, 1, None, math.nan, "surface.png"))
    return out


def write_surfaces(outcome: TrainOutcome, folder: Path) -> list[str]:
    plt = _plt()
    fis = outcome.fis
    ev = Evaluator(fis)
    files = []
    for ix, iy, ifx, fixed, file in _surface_inputs(fis, outcome):
        gx = np.linspace(*fis.inputs[ix].range, 41)
        gy = np.linspace(*fis.inputs[iy].range, 41)
        mx, my = np.meshgrid(gx, gy)
        pts = np.array([[(lo + hi) / 2 for lo, hi in (inp.range for inp in fis.inputs)]] * mx.size)
        pts[:, ix] = mx.ravel()
        pts[:, iy] = my.ravel()
        if ifx is not None:
            pts[:, ifx] = fixed
        values, _ = ev.evaluate_batch(pts)
        fig = plt.figure(figsize=(6.5, 5))
        ax = fig.add_subplot(projection="3d")
        ax.plot_surface(mx, my, values.reshape(mx.shape), cmap="viridis", linewidth=0)
        ax.set_xlabel(fis.inputs[ix].name)
        ax.set_ylabel(fis.inputs[iy].name)
        ax.set_zlabel(f"{fis.output.name} [{fis.output.unit}]")
        at = f" at {fis.inputs[ifx].name} = {fixed:g}" if ifx is not None else ""
        ax.set_title(f"{fis.name}{at}", fontsize="medium")
        fig.tight_layout()
        fig.savefig(folder / file, dpi=100)
        plt.close(fig)
        files.append(file)
    return files


def write_pred_vs_actual(outcome: TrainOutcome, folder: Path) -> None:
    plt = _plt()
    ev = Evaluator(outcome.fis)
    fig, ax = plt.subplots(figsize=(5, 5))
    sets = [("training", outcome.dataset)]
    if outcome.check is not None:
        sets.append(("checking", outcome.check))
    lo, hi = math.inf, -math.inf
    rows = []
    for label, ds in sets:
        pred, _ = ev.evaluate_batch(ds.x)
        ax.scatter(ds.y, pred, s=14, label=label)
        lo = min(lo, float(ds.y.min()), float(pred.min()))
        hi = max(hi, float(ds.y.max()), float(pred.max()))
        rows += [[label, *map(repr, x), repr(a), repr(p)]
                 for x, a, p in zip(ds.x.tolist(), ds.y.tolist(), pred.tolist(), strict=True)]
    ax.plot([lo, hi], [lo, hi], color="grey", linewidth=1)
    ax.set_xlabel(f"actual {outcome.dataset.target}")
    ax.set_ylabel(f"predicted {outcome.fis.output.name}")
    ax.set_title(f"{outcome.fis.name}: predicted vs actual")
    ax.legend()
    fig.tight_layout()
    fig.savefig(folder / "predicted_vs_actual.png", dpi=100)
    plt.close(fig)
    with (folder / "predictions.csv").open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["set", *outcome.dataset.inputs, "actual", "predicted"])
        w.writerows(rows)


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)


def _estimate_rows(label: str, est: Any) -> list[str]:
    if est is None:
        return [f"| {label} | - | - | - | - |"]
    return [f"| {label} | {est.folds} | {_fmt(est.rmse)} | {_fmt(est.mape_pct)} | "
            f"{_fmt(est.max_ape_pct)} |"]


def _levels_lines(levels: dict[str, Any], title: str = "grouped CV") -> list[str]:
    bounds = ", ".join(f"{v:g}" for v in levels["levels_n"])
    lines = ["", f"## Friction levels under {title} (level boundaries {bounds} N)", "",
             "Held-out predictions whose level (the control law's half-open levels, the "
             "config default) is the measured value's, lower (less oil than the "
             "measurement calls for) or higher.", "",
             "| held-out rows | predictions | right | too low | too high |",
             "| --- | --- | --- | --- | --- |"]
    names = {"all": f"all {title} folds", "all_inputs_between": "every input between levels"}
    for key, name in names.items():
        if key in levels:
            c = levels[key]
            lines.append(f"| {name} | {c['rows']} | {c['right']} | {c['too_low']} | "
                         f"{c['too_high']} |")
    return lines


def write_metrics(outcome: TrainOutcome, folder: Path) -> dict[str, Any]:
    summary = {
        "model": outcome.fis.name,
        "identity": outcome.fis.identity,
        "metrics": outcome.metrics,
        "options": outcome.options,
        "data_sha256": outcome.dataset.sha256,
        "notes": outcome.notes,
        "cv_ranking": [s.as_dict() for s in outcome.scores],
    }
    (folder / "metrics.json").write_text(json.dumps(summary, indent=2, allow_nan=True) + "\n")
    (folder / "metrics.md").write_text(metrics_markdown(outcome))
    return summary


def metrics_markdown(outcome: TrainOutcome) -> str:
    """The report's summary (docs/models/metrics-*.md are these, for the shipped models).
    Nothing in it depends on the machine or the time, so a rebuild gives the same text."""
    m = outcome.metrics
    cv = outcome.cv
    lines = [
        f"# Training report: {outcome.fis.name}",
        "",
        f"- data: `{outcome.options['data_file']}` (sha256 `{outcome.dataset.sha256[:16]}...`), "
        f"{m['train_rows']} rows, target `{outcome.dataset.target}`",
        f"- set-up: **{m['setup']}** ({outcome.options['mode']}"
        + (f", ranked by {m['selected_by']}" if m.get("selected_by") else "") + f"), "
        f"{m['rules']} rules, {m['consequent_params']} consequent + {m['premise_params']} "
        "premise parameters",
        f"- optimiser: {m['optimiser']}"
        + (" (MATLAB's step rule)" if m["optimiser"] == "matlab"
           else " (Levenberg-Marquardt, least squares inside)")
        + f", {m['epochs_run']} of {m['epochs']} epochs, parameters kept from epoch "
        f"{m['best_epoch']}",
        "",
        "| estimate | folds | RMSE | MAPE % | max APE % |",
        "| --- | --- | --- | --- | --- |",
        f"| training (no hold-out) | - | {_fmt(m['train_rmse'])} | {_fmt(m['train_mape_pct'])} | "
        f"{_fmt(m['train_max_ape_pct'])} |",
    ]
    lines += _estimate_rows("grouped CV (interior levels held out)", cv.grouped if cv else None)
    if cv is not None and cv.extrapolation is not None:
        lines += _estimate_rows("extrapolation CV (extreme levels held out)", cv.extrapolation)
    lines += _estimate_rows("random k-fold CV", cv.random if cv else None)
    if "check_rmse" in m:
        lines.append(f"| checking data | - | {_fmt(m['check_rmse'])} | {_fmt(m['check_mape_pct'])} | - |")
    if cv is not None and cv.grouped is not None:
        g = cv.grouped
        q = g.quantiles()
        lines += ["", "Grouped CV by how many inputs each fold holds out at once (a fold "
                  "holding out k inputs trains on the rows that share none of its levels):",
                  "", "| inputs held out | predictions | RMSE | MAPE % | max APE % |",
                  "| --- | --- | --- | --- | --- |"]
        for d in sorted(set(int(v) for v in g.depth)):
            part = g.subset(g.depth == d)
            lines.append(f"| {d} | {part.actual.size} | {_fmt(part.rmse)} | "
                         f"{_fmt(part.mape_pct)} | {_fmt(part.max_ape_pct)} |")
        unit = outcome.fis.output.unit
        lines += ["", f"Absolute held-out residuals (grouped, {unit}): p50 {_fmt(q['p50'])}, "
                  f"p90 {_fmt(q['p90'])}, p95 {_fmt(q['p95'])}, max {_fmt(q['max'])} "
                  "(the file's `validation`)."]
    if "grouped_cv_levels" in m:
        lines += _levels_lines(m["grouped_cv_levels"])
    if "extrapolation_cv_levels" in m:
        lines += _levels_lines(m["extrapolation_cv_levels"], "extrapolation CV")
    if "safe_margin" in m:
        sm = m["safe_margin"]
        lines += ["", "## Safe friction margin (interior and extrapolation folds pooled)", "",
                  f"- margin {_fmt(sm['margin_n'])} N: at most 1 in "
                  f"{round(1 / sm['too_low_target'])} held-out under-predictions exceed it "
                  f"({_fmt(100 * sm['under_margin_rate'])} % of {sm['rows']}), so at most that "
                  "share of levels can be too low wherever the level boundaries fall "
                  "(`validation.safe_margin`, what `friction_margin = \"auto\"` takes by default)",
                  f"- too low at the held-out conditions: {_fmt(100 * sm['too_low_rate'])} % with "
                  f"it, {_fmt(100 * sm['too_low_rate_unmargined'])} % without",
                  f"- oil (base PRI, R = 1, over the same predictions): "
                  f"{_fmt(sm['oil_vs_no_margin_pct'])} % more than without the margin; saving "
                  f"against the maker's timer {_fmt(sm['saving_vs_ordinary_pct'])} % "
                  f"({_fmt(sm['saving_vs_ordinary_unmargined_pct'])} % without the margin)"]
    baselines = [s for s in outcome.scores if s.candidate.is_baseline]

    def row(s: Any) -> str:
        gr, ex, ra = s.grouped, s.extrapolation, s.random
        return (f"| {s.candidate.label()} | {_fmt(s.rmse)} | {_fmt(gr.rmse) if gr else '-'} | "
                f"{_fmt(gr.mape_pct) if gr else '-'} | {_fmt(ex.rmse) if ex else '-'} | "
                f"{_fmt(ex.mape_pct) if ex else '-'} | {_fmt(ra.rmse) if ra else '-'} | "
                f"{_fmt(ra.mape_pct) if ra else '-'} |")

    head = ["| set-up | ranking error | grouped RMSE | grouped MAPE % | extrapolation RMSE | "
            "extrapolation MAPE % | random RMSE | random MAPE % |",
            "| --- | --- | --- | --- | --- | --- | --- | --- |"]
    if baselines:
        lines += ["", "## Baselines (same folds)", "", *head]
        lines += [row(s) for s in baselines]
    if outcome.notes:
        lines += ["", *[f"- note: {n}" for n in outcome.notes]]
    if len(outcome.scores) > 1:
        # one row per set-up, at its best LM iteration count: a set-up's later counts
        # repeat it (and their last digits move with the BLAS kernel, which a summary
        # compared across machines must not show)
        best: list[Any] = []
        seen: set[Any] = set()
        for s in outcome.scores:
            key = s.candidate.with_iterations(0)
            if key not in seen:
                seen.add(key)
                best.append(s)
        lines += ["", f"## Set-ups by {m.get('selected_by') or 'CV'} error (best first, each at "
                  f"its best LM iteration count, "
                  f"{'top 15 of ' if len(best) > 15 else 'all '}{len(best)} set-ups; "
                  f"{len(outcome.scores)} scores)", "", *head]
        lines += [row(s) for s in best[:15]]
    lines += ["", "Plots: rmse_per_epoch.png, mfs_*.png, surface_*.png, predicted_vs_actual.png", ""]
    return "\n".join(lines)


def write_report(outcome: TrainOutcome, folder: str | Path) -> Path:
    path = Path(folder)
    path.mkdir(parents=True, exist_ok=True)
    write_history(outcome, path)
    write_mfs(outcome, path)
    write_surfaces(outcome, path)
    write_pred_vs_actual(outcome, path)
    write_metrics(outcome, path)
    return path
