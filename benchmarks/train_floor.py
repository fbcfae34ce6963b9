"""The floor for the default `guidelube train` (issue 29.6): numpy least squares + CV.

What a competent engineer writes in 25 lines to get the same model from the 48 rows: the
four regression shapes the trainer's search also scores (linear, quadratic, power law,
power law with interactions), each scored by cross-validation, the best fitted on all rows
by np.linalg.lstsq and its coefficients written as JSON. The folds hold out each level of
each input in turn (11 folds on the 4 x 3 x 4 grid): issue 29's 8 random folds picked the
trainer's model when the trainer ranked by interior levels only; since the trainer also
ranks by held-out extremes (issue 25) random folds pick the quadratic for friction, and
level folds pick what the trainer picks (power law for friction, linear for current).
No fuzzy set-ups, no deeper folds, no report, no FIS file: a floor, not a peer.
`--check MODEL.json` compares the coefficients with the trainer's one-rule model.
Run: PYTHON benchmarks/train_floor.py CSV TARGET OUT.json [--check MODEL.json]
"""

import json
import sys

import numpy as np


def features(x, shape):
    z = np.log(x) if shape.startswith("power") else x
    cols = [np.ones(len(z))] + [z[:, i] for i in range(z.shape[1])]
    n = z.shape[1]
    if shape in ("quadratic", "power_pairs"):
        first = 0 if shape == "quadratic" else 1  # squares only in the quadratic
        cols += [z[:, i] * z[:, j] for i in range(n) for j in range(i + first, n)]
    return np.column_stack(cols)


def main(csv, target, out):
    head = open(csv).readline().strip().split(",")
    data = np.loadtxt(csv, delimiter=",", skiprows=1, usecols=range(1, len(head)))
    cols = [head.index(c) - 1 for c in ("speed_rpm", "doc_mm", "feed_mm_rev")]
    x, y = data[:, cols], data[:, head.index(target) - 1]
    folds = [x[:, i] == v for i in range(x.shape[1]) for v in np.unique(x[:, i])]
    scores = {}
    for shape in ("linear", "quadratic", "power", "power_pairs"):
        a, err = features(x, shape), []
        for te in folds:
            tr = ~te
            coef = np.linalg.lstsq(a[tr], y[tr], rcond=None)[0]
            err.append((a[te] @ coef - y[te]) ** 2)
        scores[shape] = float(np.sqrt(np.mean(np.concatenate(err))))
    best = min(scores, key=scores.get)
    coef = np.linalg.lstsq(features(x, best), y, rcond=None)[0]
    json.dump({"shape": best, "coef": coef.tolist(), "cv_rmse": scores}, open(out, "w"))
    return best, coef


if __name__ == "__main__":
    best, coef = main(*sys.argv[1:4])
    if len(sys.argv) > 5 and sys.argv[4] == "--check":  # against the trainer's model file
        model = json.load(open(sys.argv[5]))
        theirs = np.array(model["rules"]["consequents"][0])  # p_1..p_n, then the constant
        ours = np.append(coef[1:], coef[0])
        if len(ours) != len(theirs):
            sys.exit(f"the floor picked {best}, not the trainer's one-rule model")
        print(best, "max relative difference", float(np.max(np.abs(ours - theirs) / np.abs(theirs))))
