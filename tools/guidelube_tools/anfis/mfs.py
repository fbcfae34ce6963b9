"""Membership functions the trainer can tune, with their parameter gradients.

The trainer works in normalised input coordinates (each input's training range mapped to
[0, 1]); the parameters here are in those coordinates and are converted to engineering
units only when a model is exported. Parameter orders are MATLAB's: gbellmf [a, b, c],
gaussmf [sigma, c].
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]

# Lower bounds that keep a tuned MF a proper bump: a width that shrinks to zero would make
# the MF a spike that fires for no sample, and a bell slope b <= 0 is no longer a bell.
MIN_WIDTH = 1e-3
MIN_BELL_SLOPE = 0.05

MF_PARAM_COUNT = {"gbellmf": 3, "gaussmf": 2}


def gbell(x: FloatArray, params: FloatArray) -> FloatArray:
    """mu[n, j] = 1 / (1 + |(x[n] - c_j) / a_j| ** (2 b_j)) for params rows [a, b, c]."""
    a, b, c = params[:, 0], params[:, 1], params[:, 2]
    t = np.abs((x[:, None] - c[None, :]) / a[None, :])
    with np.errstate(over="ignore"):
        u = t ** (2.0 * b[None, :])
    return 1.0 / (1.0 + u)


def gbell_grad(x: FloatArray, params: FloatArray, mu: FloatArray) -> FloatArray:
    """d mu / d [a, b, c], shape (N, m, 3); written with mu (1 - mu) = mu^2 u so that
    saturated MFs (u -> inf) give 0 instead of inf * 0."""
    a, b, c = params[:, 0], params[:, 1], params[:, 2]
    t = (x[:, None] - c[None, :]) / a[None, :]
    s = mu * (1.0 - mu)
    zero = t == 0.0
    safe_t = np.where(zero, 1.0, t)
    d_a = 2.0 * b[None, :] / a[None, :] * s
    d_b = np.where(zero, 0.0, -2.0 * np.log(np.abs(safe_t)) * s)
    d_c = np.where(zero, 0.0, 2.0 * b[None, :] * s / (a[None, :] * safe_t))
    return np.stack([d_a, d_b, d_c], axis=-1)


def gauss(x: FloatArray, params: FloatArray) -> FloatArray:
    """mu[n, j] = exp(-(x[n] - c_j)^2 / (2 sigma_j^2)) for params rows [sigma, c]."""
    sigma, c = params[:, 0], params[:, 1]
    d = x[:, None] - c[None, :]
    return np.exp(-(d * d) / (2.0 * sigma[None, :] ** 2))


def gauss_grad(x: FloatArray, params: FloatArray, mu: FloatArray) -> FloatArray:
    sigma, c = params[:, 0], params[:, 1]
    d = x[:, None] - c[None, :]
    s2 = sigma[None, :] ** 2
    d_sigma = mu * d * d / (s2 * sigma[None, :])
    d_c = mu * d / s2
    return np.stack([d_sigma, d_c], axis=-1)


def tri(x: FloatArray, params: FloatArray) -> FloatArray:
    """mu[n, j] for triangles with rows [a, b, c] (feet a, c, peak b; a < b < c). Only
    the regression baselines use them (baselines.py), never tuned: no gradient."""
    a, b, c = params[:, 0][None, :], params[:, 1][None, :], params[:, 2][None, :]
    xx = x[:, None]
    up = (xx - a) / (b - a)
    down = (c - xx) / (c - b)
    return np.clip(np.minimum(up, down), 0.0, 1.0)


MF_EVAL: dict[str, Callable[[FloatArray, FloatArray], FloatArray]] = {
    "gbellmf": gbell,
    "gaussmf": gauss,
    "trimf": tri,
}
MF_GRAD: dict[str, Callable[[FloatArray, FloatArray, FloatArray], FloatArray]] = {
    "gbellmf": gbell_grad,
    "gaussmf": gauss_grad,
}


# A tuned MF keeps at least this membership somewhere on its input's range: the FIS file
# refuses one below guidelube.fis.model.LIVE_MEMBERSHIP (1e-6) as dead. Gradient steps on
# large data pushed a narrow bell's centre off the range (peak 1e-24 at a million rows).
LIVE_PEAK = 1e-3


def keep_live(mf_type: str, params: FloatArray) -> None:
    """Move each MF's centre (last parameter; widths already clamped) no further from the
    normalised range [0, 1] than where its membership at the range's edge is LIVE_PEAK,
    in place; params (..., m, p)."""
    if mf_type == "gbellmf":
        reach = params[..., 0] * (1.0 / LIVE_PEAK - 1.0) ** (1.0 / (2.0 * params[..., 1]))
    else:
        reach = params[..., 0] * math.sqrt(2.0 * math.log(1.0 / LIVE_PEAK))
    np.clip(params[..., -1], -reach, 1.0 + reach, out=params[..., -1])


def clamp_params(mf_type: str, params: FloatArray) -> None:
    """Keep tuned parameters inside the region where the MF is a proper bump (in place).
    MATLAB's rule (the faithful replay) keeps no more than that: see keep_live for LM."""
    if mf_type == "gbellmf":
        np.maximum(params[:, 0], MIN_WIDTH, out=params[:, 0])
        np.maximum(params[:, 1], MIN_BELL_SLOPE, out=params[:, 1])
    else:
        np.maximum(params[:, 0], MIN_WIDTH, out=params[:, 0])


def grid_params(mf_type: str, count: int) -> FloatArray:
    """MATLAB genfis1's grid partition on [0, 1]: centres spread evenly, neighbours
    crossing at 0.5 (gbell a = half the spacing, b = 2)."""
    if count < 1:
        raise ValueError("an input needs at least one membership function")
    if count == 1:
        centres = np.array([0.5])
        half = 1.0
    else:
        centres = np.linspace(0.0, 1.0, count)
        half = 0.5 / (count - 1)
    if mf_type == "gbellmf":
        return np.column_stack([np.full(count, half), np.full(count, 2.0), centres])
    if mf_type == "gaussmf":
        sigma = half / math.sqrt(2.0 * math.log(2.0))
        return np.column_stack([np.full(count, sigma), centres])
    raise ValueError(f"unknown membership function type {mf_type!r}")
