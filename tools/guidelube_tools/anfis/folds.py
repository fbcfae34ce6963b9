"""Cross-validation folds: a seeded random k-fold, and grouped folds that hold out whole
interior levels of the inputs.

Why grouped: the source's 48 rows are a full factorial grid, and a random fold always
leaves a neighbour on every side of each held-out row, so it estimates the error ON the
grid, not between its points, where a plant's conditions fall. A grouped fold removes a
whole interior level of one input (speed 500 rpm, say) from training and predicts it;
deeper folds remove interior levels of several inputs at once and predict the rows where
all of them meet, which is the case of the source's 18 validation experiments (speed, depth
of cut and feed all between training levels at once).

Extrapolation folds, kept apart: the lowest and the highest level of each input, and each
pair of extreme levels of two inputs (a corner of the grid), held out and predicted from
the rest. They measure how a model's shape carries past its data: a plant also cuts
outside the grid, and a campaign that ran hotter than the training shifts what every
model is asked to predict, which no interior hold-out sees. An input needs 3 levels (or
bins) for its extremes to be held out: 2 would leave one level to fit a trend on.

An input with more than MAX_LEVELS distinct values is not a grid: its values are grouped
into CONTINUOUS_BINS equal-count bins and the interior bins are held out instead.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np

from guidelube_tools.anfis.data import distinct, quantiles
from guidelube_tools.anfis.mfs import FloatArray

MAX_LEVELS = 12
CONTINUOUS_BINS = 4
# More combinations than this (a fine grid of many inputs) are sampled, seeded: the
# single-input folds are always kept, the deeper ones thinned.
MAX_GROUPED_FOLDS = 32
# A fold needs enough training rows to fit anything at all.
MIN_TRAIN_ROWS = 4


@dataclass(frozen=True)
class Fold:
    """Rows to train on and rows to predict; `depth` is how many inputs it holds out."""

    train: np.ndarray  # (N,) bool
    test: np.ndarray  # (N,) bool
    label: str
    depth: int


def random_folds(n_rows: int, folds: int, seed: int) -> list[Fold]:
    """k folds of a seeded permutation dealt round-robin (sizes differ by at most 1)."""
    ids = fold_ids(n_rows, folds, seed)
    out = []
    for k in range(int(ids.max()) + 1 if n_rows else 0):
        test = ids == k
        out.append(Fold(train=~test, test=test, label=f"random {k + 1}", depth=0))
    return out


def fold_ids(n_rows: int, folds: int, seed: int) -> np.ndarray:
    """Fold number per row: a seeded permutation dealt round-robin."""
    k = min(folds, n_rows)
    perm = np.random.default_rng(seed).permutation(n_rows)
    ids = np.empty(n_rows, dtype=np.int64)
    ids[perm] = np.arange(n_rows) % k
    return ids


def level_groups(column: FloatArray) -> tuple[np.ndarray, list[str]]:
    """Group id per row (0 = lowest level or bin) and a label per group."""
    values = distinct(column)
    if values.size <= MAX_LEVELS:
        ids = np.searchsorted(values, column)
        return ids, [f"{v:g}" for v in values]
    edges = quantiles(column, np.linspace(0, 1, CONTINUOUS_BINS + 1)[1:-1])
    ids = np.searchsorted(edges, column, side="right")
    bounds = [float(column.min()), *map(float, edges), float(column.max())]
    labels = [f"{bounds[k]:g}..{bounds[k + 1]:g}" for k in range(CONTINUOUS_BINS)]
    return ids, labels


def grouped_folds(x: FloatArray, names: list[str], seed: int = 0,
                  max_folds: int = MAX_GROUPED_FOLDS) -> list[Fold]:
    """Every interior level of each input, and every combination of interior levels of
    several inputs: train on the rows that share none of the held-out levels, predict the
    rows that have all of them. Empty when no input has an interior level."""
    groups = []
    for i in range(x.shape[1]):
        ids, labels = level_groups(x[:, i])
        interior = [g for g in range(1, len(labels) - 1) if np.any(ids == g)]
        groups.append((ids, labels, interior))
    with_interior = [i for i, g in enumerate(groups) if g[2]]
    by_depth: list[list[Fold]] = []
    for depth in range(1, len(with_interior) + 1):
        folds: list[Fold] = []
        for subset in itertools.combinations(with_interior, depth):
            for levels in itertools.product(*(groups[i][2] for i in subset)):
                test = np.ones(x.shape[0], dtype=bool)
                train = np.ones(x.shape[0], dtype=bool)
                for i, g in zip(subset, levels, strict=True):
                    test &= groups[i][0] == g
                    train &= groups[i][0] != g
                if test.any() and train.sum() >= MIN_TRAIN_ROWS:
                    label = " & ".join(f"{names[i]}={groups[i][1][g]}"
                                       for i, g in zip(subset, levels, strict=True))
                    folds.append(Fold(train=train, test=test, label=label, depth=depth))
        by_depth.append(folds)
    return _thinned(by_depth, seed, max_folds)


def _thinned(by_depth: list[list[Fold]], seed: int, max_folds: int) -> list[Fold]:
    """The single-input folds, then the deeper ones, sampled (seeded) beyond max_folds."""
    out = list(by_depth[0]) if by_depth else []
    deeper = [f for d in by_depth[1:] for f in d]
    room = max(0, max_folds - len(out))
    if len(deeper) > room:
        pick = np.sort(np.random.default_rng(seed).choice(len(deeper), room, replace=False))
        deeper = [deeper[k] for k in pick]
    return out + deeper


# extrapolation folds hold out one input's extreme or a pair's corner, not deeper
EXTRAPOLATION_DEPTH = 2


def extrapolation_folds(x: FloatArray, names: list[str], seed: int = 0,
                        max_folds: int = MAX_GROUPED_FOLDS) -> list[Fold]:
    """The lowest and the highest level (or bin) of each input with at least 3, and every
    pair of such extremes of two inputs: train on the rows that share none of the
    held-out levels, predict the rows that have all of them. Empty when no input has 3."""
    groups = []
    for i in range(x.shape[1]):
        ids, labels = level_groups(x[:, i])
        present = [g for g in range(len(labels)) if np.any(ids == g)]
        extremes = [present[0], present[-1]] if len(present) >= 3 else []
        groups.append((ids, labels, extremes))
    usable = [i for i, g in enumerate(groups) if g[2]]
    by_depth: list[list[Fold]] = []
    for depth in range(1, min(EXTRAPOLATION_DEPTH, len(usable)) + 1):
        folds: list[Fold] = []
        for subset in itertools.combinations(usable, depth):
            for levels in itertools.product(*(groups[i][2] for i in subset)):
                test = np.ones(x.shape[0], dtype=bool)
                train = np.ones(x.shape[0], dtype=bool)
                for i, g in zip(subset, levels, strict=True):
                    test &= groups[i][0] == g
                    train &= groups[i][0] != g
                if test.any() and train.sum() >= MIN_TRAIN_ROWS:
                    label = " & ".join(f"{names[i]}={groups[i][1][g]}"
                                       for i, g in zip(subset, levels, strict=True))
                    folds.append(Fold(train=train, test=test, label=f"extreme {label}",
                                      depth=depth))
        by_depth.append(folds)
    return _thinned(by_depth, seed, max_folds)
