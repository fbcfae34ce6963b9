"""The default search's gate (issue 29.6) against the full search, on synthetic data.

`guidelube train` searches its fuzzy set-ups only when one of a few probes (select.py
GATE_PROBES: fuzzy set-ups at their initial premise, consequents solved) comes within
GATE_FACTOR of the best regression baseline. This script measures what the gate costs in
model quality: on N synthetic data sets shaped like the source's (its 48 rows, the 4 x 3 x 4
grid of speed, depth and feed), each target a random function of one of six kinds (linear,
linear with a bump, a sine, an exponential, linear with a small bump, a power with an
interaction) plus noise, it runs the full search and the gated one and counts:

- the data sets where the full search chose a fuzzy set-up (a "win": its ranking error
  under the best baseline's) and whether the gate opened for each (a closed gate there
  would lose that model: "missed");
- the gated search's choice equal to the full search's (same set-up and score);
- CPU seconds of each search.

Run: PYTHON benchmarks/train_gate.py [--sets 150] [--seed 11]
"""

from __future__ import annotations

import argparse
import math
import time
from pathlib import Path

import numpy as np
from guidelube_tools.anfis import select as S
from guidelube_tools.anfis.data import read_dataset

REPO = Path(__file__).resolve().parents[1]
DATA = REPO / "tools" / "guidelube_tools" / "sim" / "data" / "table_4_6_friction.csv"
NAMES = ["speed_rpm", "doc_mm", "feed_mm_rev"]


def target(u: np.ndarray, kind: int, rng: np.random.Generator) -> np.ndarray:
    a = rng.normal(size=3)
    col = u[:, rng.integers(3)]
    if kind == 0:
        f = u @ a
    elif kind == 1:
        f = u @ a + rng.uniform(0.3, 1.5) * np.exp(-(((col - rng.uniform(0.2, 0.8)) / 0.2) ** 2))
    elif kind == 2:
        f = np.sin(rng.uniform(1, 4) * u[:, 0] + a[1] * u[:, 1]) + u[:, 2] * a[2]
    elif kind == 3:
        f = np.exp(u @ a)
    elif kind == 4:
        f = u @ a + rng.uniform(0.05, 0.5) * np.exp(
            -(((col - rng.uniform(0.2, 0.8)) / rng.uniform(0.1, 0.4)) ** 2))
    else:
        f = np.abs(u @ a) ** rng.uniform(0.5, 2) + rng.uniform(0, 1) * (u[:, 0] - 0.5) * (u[:, 2] - 0.5)
    return 10 + f + rng.choice([0.01, 0.05, 0.2]) * rng.normal(size=len(f))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--sets", type=int, default=150)
    ap.add_argument("--seed", type=int, default=11)
    args = ap.parse_args()
    x = read_dataset(str(DATA), NAMES, "FKZ_N").x
    u = (x - x.min(0)) / (x.max(0) - x.min(0))
    rng = np.random.default_rng(args.seed)
    cands = S.default_candidates(x)
    wins = missed = opened = same = 0
    worst = 1.0
    cpu = {"full": 0.0, "gated": 0.0}
    biggest_win_probe = 0.0
    verdicts: list[tuple[float, float]] = []
    for k in range(args.sets):
        y = target(u, k % 6, rng)
        t0 = time.process_time()
        full = S.select(cands, x, y, folds=8, epochs=10, seed=0, names=NAMES, race=True)
        t1 = time.process_time()
        gated = S.select(cands, x, y, folds=8, epochs=10, seed=0, names=NAMES, race=True,
                         gate=True)
        t2 = time.process_time()
        cpu["full"] += t1 - t0
        cpu["gated"] += t2 - t1
        base = min(s.rmse for s in full.scores if s.candidate.is_baseline)
        win = full.best.rmse < base * (1 - 1e-9) and not full.best.candidate.is_baseline
        is_open = not gated.gated
        wins += win
        opened += is_open
        if win and not is_open:
            missed += 1
        # the gate's verdict: the probes' best over the best baseline (scored again here,
        # as the open gate discards them)
        probes = [s for c in S.gate_probes(cands) for s in S.cross_validate(
            c, x, y, *S.make_folds(x, NAMES, 8, 0), 1, 0,
            extrapolation=S.extrapolation_folds(x, NAMES, 0))]
        ratio = min(s.rmse for s in probes) / base
        # (probe ratio, what a closed gate would cost: the best baseline over the full
        # search's choice, 1 when a baseline won)
        verdicts.append((ratio, base / full.best.rmse if win else 1.0))
        if win:
            biggest_win_probe = max(biggest_win_probe, ratio)
        if gated.best.candidate == full.best.candidate and math.isclose(
                gated.best.rmse, full.best.rmse, rel_tol=1e-12):
            same += 1
        else:
            worst = max(worst, gated.best.rmse / full.best.rmse)
    print(f"data sets {args.sets} (seed {args.seed}), gate factor {S.GATE_FACTOR}")
    print(f"  full search chose a fuzzy set-up: {wins}; the gate opened for "
          f"{wins - missed} of them (missed {missed}); largest probe ratio of a win "
          f"{biggest_win_probe:.2f}")
    print(f"  gate opened: {opened} of {args.sets}; gated choice = full choice: {same}; "
          f"worst gated/full ranking error {worst:.3f}")
    print("  other gate factors (from the same probes): factor, wins missed, opened, worst "
          "loss of a missed win (best baseline / the full search's fuzzy choice)")
    for factor in (1.1, 1.2, 1.3, 1.4, 1.5, 2.0):
        lost = [gain for r, gain in verdicts if r > factor and gain > 1.0]
        print(f"    {factor:.1f}: missed {len(lost)}, opened "
              f"{sum(r <= factor for r, _ in verdicts)}, worst loss "
              f"{max(lost, default=1.0):.3f}x")
    print(f"  CPU s: full {cpu['full']:.2f}, gated {cpu['gated']:.2f} "
          f"({cpu['gated'] / cpu['full']:.2f}x)")


if __name__ == "__main__":
    main()
