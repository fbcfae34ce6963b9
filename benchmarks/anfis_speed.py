"""Time to a fixed training error at scale: our default optimiser (Levenberg-Marquardt with
least squares inside, warm-started from subsamples) against the peer packages, each peer at
the fastest setting of a sweep run here, at 100,000 and 1,000,000 rows.

    .venv/bin/python benchmarks/anfis_speed.py [--peers-python benchmarks/.peers-venv/bin/python]
        [--jfpower benchmarks/.peers-venv/src/anfis-pytorch] [--rows 100000,1000000]
        [--out benchmarks/RESULTS-anfis-speed.md]

The peers live outside the project's dependencies: sanfis and xanfis (and torch 2.13.0 CPU)
in their own venv, jfpower/anfis-pytorch (not on PyPI) as a clone inside it, made with

    python3 -m venv benchmarks/.peers-venv     # git-ignored
    benchmarks/.peers-venv/bin/pip install torch==2.13.0 sanfis xanfis
    git clone https://github.com/jfpower/anfis-pytorch benchmarks/.peers-venv/src/anfis-pytorch

The method (issue 29): at each size ours trains first (10 iterations, the default); the
target is 1.01 x its final training RMSE. Every run then reports the training CPU seconds
(user + system of its own process, evaluation excluded) at which its RMSE on all rows first
reaches the target. Each peer runs a sweep of learning rates and batch sizes at 100,000
rows, each setting stopped at the target, at a CPU budget or at an epoch cap; at 1,000,000
rows its two fastest settings and the fastest one's learning rate at 4x the batch. The
headline ratio is the peer's fastest setting's time over ours. Beside it, the method of the
previous version of this file (named "best-error ratio"): at 100,000 rows the fastest
setting of each peer runs on to its epoch cap, and its time to its own best RMSE is divided
by ours to reach that RMSE; it rewards a peer's slow final creep. Also beside it: our
trainer before the warm start (warm_start=False), measured in the same run.

Every run is a child process (anfis_peers.py, task "curve"), single-threaded. Data: the
synthetic 3-input set of anfis_bench.py (noise sigma 1, so RMSE 1 is the floor), a 3x3x3
bell grid with first-order consequents for every grid package. Not part of the test suite.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from anfis_bench import machine, run_job, synthetic  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
BENCH = REPO / "benchmarks"
TARGET_FACTOR = 1.01
# CPU budget of one sweep setting, by rows; a setting still above the target when it is
# spent is at least budget / ours slower than ours, which the table states
BUDGET_S = {100_000: 15.0, 1_000_000: 60.0}
OLD_BUDGET_S = 40.0  # the best-error runs (100,000 rows, up to 20 epochs)
JFPOWER_NOTE = "at 060acad, not on PyPI"


def sweep_100k() -> list[tuple[str, dict[str, Any]]]:
    runs: list[tuple[str, dict[str, Any]]] = [
        ("jfpower", {"batch": 1024, "optimiser": "sgd"})]  # its own default
    runs += [("jfpower", {"batch": b, "optimiser": "adam", "lr": lr})
             for lr in (0.01, 0.03, 0.1) for b in (1024, 4096, 16384)]
    runs.append(("jfpower", {"batch": 4096, "optimiser": "adam", "lr": 0.003}))
    runs += [("sanfis", {"batch": b, "lr": lr}) for lr in (0.005, 0.02, 0.05)
             for b in (64, 512, 4096)]
    runs += [("xanfis", {"batch": b, "lr": lr, "scale": "minmax"}) for lr in (0.001, 0.01, 0.05)
             for b in (1024, 4096, 16384)]
    runs.append(("xanfis", {"batch": 4096, "lr": 0.01, "scale": "zscore"}))
    return runs


def label(impl: str, s: dict[str, Any]) -> str:
    if impl == "jfpower" and s.get("optimiser") == "sgd":
        return f"its default SGD lr 1e-4 momentum 0.99, batch {s['batch']}"
    extra = ""
    if impl == "xanfis":
        extra = ", inputs in [0, 1]" if s.get("scale") == "minmax" else ", inputs z-scored"
    return f"Adam lr {s['lr']:g}, batch {s['batch']}{extra}"


def reach(history: list[list[float]], target: float) -> tuple[float, float] | None:
    for epoch, rmse, cpu in history:
        if rmse <= target:
            return float(epoch), float(cpu)
    return None


def best_point(history: list[list[float]]) -> tuple[float, float, float] | None:
    finite = [h for h in history if h[1] == h[1] and h[1] != float("inf")]
    if not finite:
        return None
    epoch, rmse, cpu = min(finite, key=lambda h: h[1])
    return float(epoch), float(rmse), float(cpu)


def rank_key(run: dict[str, Any], target: float) -> tuple[int, float]:
    """Fastest to the target first; then the ones that did not reach it, lowest error first."""
    got = reach(run.get("history") or [], target)
    if got is not None:
        return 0, got[1]
    best = best_point(run.get("history") or [])
    return 1, best[1] if best else float("inf")


def uptime() -> str:
    try:
        return subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip()
    except OSError:
        return f"load {os.getloadavg()}"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--peers-python", default=str(BENCH / ".peers-venv" / "bin" / "python"))
    ap.add_argument("--jfpower", default=str(BENCH / ".peers-venv" / "src" / "anfis-pytorch"))
    ap.add_argument("--rows", default="100000,1000000")
    ap.add_argument("--out", default=str(BENCH / "RESULTS-anfis-speed.md"))
    ap.add_argument("--timeout", type=float, default=400.0)
    ap.add_argument("--budget-scale", type=float, default=1.0,
                    help="multiply every CPU budget (a quick check of the script: 0.05)")
    ap.add_argument("--render", metavar="JSON", help="only re-render the tables from a results file")
    ap.add_argument("--plan-from", metavar="JSON",
                    help="take the first size (its sweep and choices) from this results file "
                         "and run only the sizes in --rows after it")
    args = ap.parse_args()
    if args.render:
        Path(args.out).write_text(render(json.loads(Path(args.render).read_text())))
        return 0
    mfs = [3, 3, 3]
    results: dict[str, Any] = {"machine": machine(), "commit": git_head(), "sizes": [],
                               "uptime": [uptime()]}
    started = time.perf_counter()

    def job_run(py: str, impl: str, tmp: Path, n: int, tag: str, extra: dict[str, Any]) -> dict[str, Any]:
        job = {"impl": impl, "task": "curve", "label": tag, "x": str(tmp / f"x{n}.npy"),
               "y": str(tmp / f"y{n}.npy"), "mfs": mfs, "jfpower_path": args.jfpower, **extra}
        res = run_job(py, job, tmp, args.timeout)
        res["settings"] = extra
        hist = res.get("history") or []
        print(f"[{time.perf_counter() - started:5.0f}s] {n} {impl} {tag}: {res.get('status')} "
              f"{res.get('stopped', '')} {hist[-1] if hist else res.get('error')}", flush=True)
        return res

    with tempfile.TemporaryDirectory(prefix="anfis-speed-") as tmpdir:
        tmp = Path(tmpdir)
        chosen: dict[str, list[dict[str, Any]]] = {}
        if args.plan_from:
            earlier = json.loads(Path(args.plan_from).read_text())
            first = earlier["sizes"][0]
            results["sizes"].append(first)
            results["uptime"] = earlier["uptime"][:2] + results["uptime"]
            results["earlier"] = {"machine": earlier["machine"], "commit": earlier.get("commit")}
            for impl in ("jfpower", "sanfis", "xanfis"):
                mine = [r for r in first["runs"] if r["impl"] == impl and r.get("status") == "ok"]
                chosen[impl] = sorted(mine, key=lambda r: rank_key(r, first["target"]))
        for n in [int(r) for r in args.rows.split(",")]:
            x, y = synthetic(n, 0)
            np.save(tmp / f"x{n}.npy", x)
            np.save(tmp / f"y{n}.npy", y)
            del x, y
            size: dict[str, Any] = {"rows": n, "uptime_before": uptime(), "runs": []}
            ours = job_run(sys.executable, "ours-lm", tmp, n, "warm", {"epochs": 10})
            cold = job_run(sys.executable, "ours-lm", tmp, n, "cold",
                           {"epochs": 10, "warm_start": False})
            size["ours"], size["ours_cold"] = ours, cold
            if not chosen:  # MATLAB's step rule (ours, --optimiser matlab), first size only
                size["ours_matlab"] = job_run(sys.executable, "ours-matlab", tmp, n, "matlab",
                                              {"epochs": 20})
            final = (ours.get("history") or [[0, float("nan"), 0]])[-1][1]
            target = TARGET_FACTOR * final
            size["target"] = target
            budget = BUDGET_S.get(n, 60.0) * args.budget_scale
            if not chosen:  # the first size: the whole sweep
                plan = sweep_100k()
            else:  # later sizes: each peer's two fastest, and its fastest lr at 4x the batch
                plan = []
                for impl, ranked in chosen.items():
                    picks = [dict(r["settings"]) for r in ranked[:2]]
                    wide = dict(ranked[0]["settings"])
                    wide["batch"] = wide["batch"] * 4
                    if wide not in picks and wide.get("optimiser") != "sgd":
                        picks.append(wide)
                    plan += [(impl, {k: v for k, v in p.items()
                                     if k not in ("target", "budget_s", "epochs")}) for p in picks]
            for impl, s in plan:
                extra = {**s, "target": target, "budget_s": budget, "epochs": 30}
                res = job_run(args.peers_python, impl, tmp, n, label(impl, s).replace(" ", "_"), extra)
                res["impl"], res["label"] = impl, label(impl, s)
                size["runs"].append(res)
            if not chosen:
                for impl in ("jfpower", "sanfis", "xanfis"):
                    mine = [r for r in size["runs"] if r["impl"] == impl and r.get("status") == "ok"]
                    chosen[impl] = sorted(mine, key=lambda r: rank_key(r, target))
                # the previous method, beside: the fastest setting run on to its epoch cap
                size["old"] = []
                for impl, ranked in chosen.items():
                    if not ranked:
                        continue
                    s = {k: v for k, v in ranked[0]["settings"].items()
                         if k not in ("target", "budget_s", "epochs")}
                    res = job_run(args.peers_python, impl, tmp, n, "old_" + impl,
                                  {**s, "budget_s": OLD_BUDGET_S * args.budget_scale,
                                   "epochs": 20})
                    res["impl"], res["label"] = impl, label(impl, s)
                    size["old"].append(res)
            if len(results["sizes"]) >= 1 and chosen and n >= 1_000_000:
                size["ours_again"] = [job_run(sys.executable, "ours-lm", tmp, n, f"warm{k}",
                                              {"epochs": 10}) for k in (2, 3)]
            size["uptime_after"] = uptime()
            results["sizes"].append(size)
            results["uptime"].append(uptime())
    results["total_s"] = time.perf_counter() - started
    Path(args.out).with_suffix(".json").write_text(json.dumps(results, indent=1) + "\n")
    Path(args.out).write_text(render(results))
    print(f"wrote {args.out}")
    return 0


def git_head() -> str:
    try:
        return subprocess.run(["git", "-C", str(REPO), "rev-parse", "--short", "HEAD"],
                              capture_output=True, text=True).stdout.strip()
    except OSError:
        return "?"


def _f(v: float | None, fmt: str = ".3g") -> str:
    return "-" if v is None or v != v else format(v, fmt)


def headline(sizes: list[dict[str, Any]]) -> list[str]:
    lines: list[str] = []
    for size in sizes:
        t = size["target"]
        ours = reach(size["ours"].get("history") or [], t)
        again = [reach(x.get("history") or [], t) for x in size.get("ours_again", [])]
        ours_note = ""
        if ours and again and all(again):
            # ours measured before and after the peers (the load moves): the median
            all_t = sorted([ours, *again], key=lambda g: g[1])  # type: ignore[list-item]
            ours = all_t[len(all_t) // 2]
            ours_note = " median of " + ", ".join(f"{g[1]:.3g}" for g in all_t)  # type: ignore[index]
        cold = reach(size["ours_cold"].get("history") or [], t)
        for impl in ("jfpower", "sanfis", "xanfis"):
            mine = [x for x in size["runs"] if x["impl"] == impl and x.get("status") == "ok"]
            if not mine:
                lines.append(f"| {size['rows']:,} | {t:.4f} | | | {impl} | no run completed | - | - | - |")
                continue
            best = sorted(mine, key=lambda x: rank_key(x, t))[0]
            got = reach(best.get("history") or [], t)
            if got is None:
                spent = max(h[2] for h in best["history"]) if best.get("history") else None
                bp = best_point(best.get("history") or [])
                peer = f"not reached in {_f(spent)} s (best {_f(bp[1] if bp else None, '.4f')})"
                ratio = f"> {spent / ours[1]:.0f}x" if ours and spent else "-"
                ratio_c = f"> {spent / cold[1]:.0f}x" if cold and spent else "-"
            else:
                peer = f"{got[1]:.3g} ({got[0]:g})"
                ratio = f"**{got[1] / ours[1]:.1f}x**" if ours else "-"
                ratio_c = f"{got[1] / cold[1]:.1f}x" if cold else "-"
            lines.append(f"| {size['rows']:,} | {t:.4f} | "
                         f"{_f(ours[1] if ours else None)} ({_f(ours[0] if ours else None, 'g')}){ours_note} | "
                         f"{_f(cold[1] if cold else None)} ({_f(cold[0] if cold else None, 'g')}) | "
                         f"{impl} | {best['label']} | {peer} | {ratio} | {ratio_c} |")
    return lines


def render(r: dict[str, Any]) -> str:
    m = r["machine"]
    runs_note = ("All numbers from one run on one machine"
                 if not r.get("earlier") else
                 "Two runs on one machine: 100,000 rows (the sweep that chose every peer's "
                 "settings) from the first; 1,000,000 rows from the second "
                 "(`--plan-from`), which ran ours and the peers' chosen settings again, ours "
                 "three times (before and after the peers: the median is the headline); every "
                 "ratio is within one run")
    table_head = ["| rows | target RMSE | ours: CPU s (at iteration) | ours before the warm start | "
                  "peer | its fastest setting in the sweep | its CPU s (at epoch) | ratio | "
                  "ratio, ours before |",
                  "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    lines = ["# ANFIS training speed at a fixed error (benchmarks/anfis_speed.py)", "",
             runs_note + " (commit " + r.get("commit", "?") + "): "
             + ", ".join(f"{k} {v}" for k, v in m.items() if k != "load average at start")
             + f"; {r['total_s']:.0f} s for the last run. "
             "The machine is shared with other sessions' jobs: `uptime` at the start, "
             "between the sizes and at the end of each run: "
             + "; ".join(f"`{u}`" for u in r["uptime"]) + ".", "",
             "Synthetic data, 3 inputs, 3x3x3 bell MFs, first-order consequents (noise sigma "
             "1: RMSE 1 is the floor). **Target = 1.01 x our final training RMSE** (10 LM "
             "iterations, the default) at each size. CPU s = user + system of the run's own "
             "process, training only (peers' evaluation on all rows excluded), single-threaded. "
             "CPU seconds on this shared 2-core VM still grow with the load (the same sanfis "
             "setting took 11.9 and 14.7 CPU s in the two runs, an xanfis one 24.5 and 46.3).",
             "", "## Headline: CPU seconds to the target", "", *table_head]
    lines += headline(r["sizes"])
    if r.get("earlier_sizes"):
        lines += ["", "The first measurement at 1,000,000 rows, in the first run (the same "
                  "plan; ours ran once, at load 18, before the peers, which ran at load 4-11): "
                  "the one comparison under 10x.", "", *table_head,
                  *headline(r["earlier_sizes"])]
    lines += ["", "## Ours, iteration by iteration (RMSE @ CPU s)", ""]
    for size in r["sizes"]:
        for key, name in (("ours", "warm start (the trainer now)"),
                          ("ours_cold", "cold start (before)")):
            run = size[key]
            hist = run.get("history") or []
            lines.append(f"- {size['rows']:,} rows, {name}, peak RSS {_f(run.get('peak_rss_mb'), '.0f')} MB: "
                         + ", ".join(f"{int(h[0])}: {h[1]:.5f} @ {h[2]:.2f}" for h in hist))
        if size.get("ours_matlab"):
            run = size["ours_matlab"]
            hist = run.get("history") or []
            got = reach(hist, size["target"])
            ours = reach(size["ours"].get("history") or [], size["target"])
            lines.append(f"- {size['rows']:,} rows, MATLAB's step rule (ours, `--optimiser matlab`), "
                         f"20 epochs: target "
                         + ("not reached" if got is None else
                            f"at epoch {got[0]:g}, {got[1]:.3g} CPU s"
                            + (f" ({got[1] / ours[1]:.1f}x ours)" if ours else ""))
                         + ("; last " + f"{hist[-1][1]:.5f} @ {hist[-1][2]:.2f}" if hist else ""))
    for size in r["sizes"]:
        t = size["target"]
        lines += ["", f"## The sweep at {size['rows']:,} rows (target {t:.4f}; each setting "
                  "stopped at the target, its CPU budget or 30 epochs)", "",
                  f"`uptime` before: `{size['uptime_before']}`; after: `{size['uptime_after']}`.", "",
                  "| peer | setting | stopped | CPU s to target (epoch) | best RMSE (epoch, CPU s) | "
                  "peak RSS MB |", "| --- | --- | --- | --- | --- | --- |"]
        for run in size["runs"]:
            hist = run.get("history") or []
            got = reach(hist, t)
            bp = best_point(hist)
            lines.append(f"| {run['impl']} | {run['label']} | {run.get('stopped') or run.get('status')} "
                         f"{run.get('error', '')} | "
                         f"{'-' if got is None else f'{got[1]:.3g} ({got[0]:g})'} | "
                         f"{'-' if bp is None else f'{bp[1]:.4f} ({bp[0]:g}, {bp[2]:.3g})'} | "
                         f"{_f(run.get('peak_rss_mb'), '.0f')} |")
        if size.get("old"):
            ours_hist = size["ours"].get("history") or []
            lines += ["", f"### The previous method at {size['rows']:,} rows: best-error ratio", "",
                      "Each peer's fastest setting above, run on to 20 epochs or "
                      f"{OLD_BUDGET_S:g} CPU s: its CPU time to its own lowest RMSE over ours to "
                      "reach that RMSE. It flatters ours: a peer's slow creep towards its own "
                      "best adds to its time, which is why the headline is the fixed target.", "",
                      "| peer | setting | best RMSE (epoch) | its CPU s | ours reaches it at iteration "
                      "| ours CPU s | best-error ratio |", "| --- | --- | --- | --- | --- | --- | --- |"]
            for run in size["old"]:
                bp = best_point(run.get("history") or [])
                if bp is None:
                    lines.append(f"| {run['impl']} | {run['label']} | {run.get('status')} | - | - | - | - |")
                    continue
                got = reach(ours_hist, bp[1])
                tail = ("not reached | - | -" if got is None
                        else f"{got[0]:g} | {got[1]:.3g} | {bp[2] / got[1]:.1f}x")
                lines.append(f"| {run['impl']} | {run['label']} | {bp[1]:.4f} ({bp[0]:g}) | "
                             f"{bp[2]:.3g} | {tail} |")
    lines += ["", "How each runs (anfis_peers.py): " + "; ".join([
        "**ours**: genfis grid 3x3x3 gbellmf, first order, `lm.train_batch` as `guidelube "
        "train` runs its final fit (ridge 1e-9), its RMSE on all rows after every iteration",
        "**jfpower** (anfis-pytorch " + JFPOWER_NOTE + "): grid bell MFs crossing at 0.5, "
        "its hybrid epoch (mini-batch steps, then its least squares on all rows), sum loss, "
        "inputs z-scored, its removed `torch.gels` served by a normal-equations shim in "
        "double; evaluated after each epoch (its consequents are refitted only there)",
        "**sanfis**: the same grid, its own `fit` loop (validation on 2 rows), inputs and "
        "target standardised by its `scale='Std'`; evaluated 4 times an epoch, a NaN ends "
        "the run (diverged)",
        "**xanfis**: 27 rules (its rule-per-MF structure, no grid), GBell, its hybrid "
        "(least squares on each mini-batch, Adam on the premise), inputs scaled to [0, 1] "
        "unless marked z-scored; evaluated 4 times an epoch"]) + "."]
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    sys.exit(main())
