"""Signal conditioning, pure (numpy, no I/O): a buffered waveform block's peak-to-peak.

What the source did (BRIEF section 2): clamp-on transducers on the U phase of each servo
lead, sampled at 1 kHz, low-pass filtered at 150 Hz, then the peak-to-peak amplitude
measured. A waveform block (samples read in one request) is conditioned the same way here:
a 2nd-order Butterworth low-pass (bilinear transform, default 150 Hz at 1 kHz), run forward
and backward so the filter adds no phase lag and no ringing offset at the block start, then
peak-to-peak (max - min) over consecutive windows (default 100 ms = several periods of the
phase current).

Production calls `block_p2p_a` from the conditioning layer above io (guidelube.inputs),
on the samples the adapter decoded; cutting windows and IM are the controller's
(controller/cutting.py), NAMUR NE 43 is core/ne43.py.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

from guidelube.errors import InputError


def butterworth_lowpass_coefficients(
    cutoff_hz: float, sample_rate_hz: float
) -> tuple[tuple[float, float, float], tuple[float, float]]:
    """(b0, b1, b2), (a1, a2) of a 2nd-order Butterworth low-pass by the bilinear transform."""
    if not 0 < cutoff_hz < sample_rate_hz / 2:
        raise InputError(
            f"cutoff_hz = {cutoff_hz}: must be > 0 and below half the sample rate "
            f"({sample_rate_hz / 2:g} Hz)"
        )
    k = math.tan(math.pi * cutoff_hz / sample_rate_hz)
    q = 1 / math.sqrt(2)
    norm = 1 / (1 + k / q + k * k)
    b0 = k * k * norm
    return (b0, 2 * b0, b0), (2 * (k * k - 1) * norm, (1 - k / q + k * k) * norm)


def _biquad(
    x: NDArray[np.float64], b: tuple[float, float, float], a: tuple[float, float]
) -> NDArray[np.float64]:
    y = np.empty_like(x)
    b0, b1, b2 = b
    a1, a2 = a
    # start in the steady state of the first sample, so a DC offset does not ring
    x1 = x2 = float(x[0])
    y1 = y2 = float(x[0])
    for i, xi in enumerate(x.tolist()):
        yi = b0 * xi + b1 * x1 + b2 * x2 - a1 * y1 - a2 * y2
        y[i] = yi
        x2, x1 = x1, xi
        y2, y1 = y1, yi
    return y


def lowpass(
    samples: Sequence[float] | NDArray[np.float64],
    sample_rate_hz: float = 1000.0,
    cutoff_hz: float = 150.0,
) -> NDArray[np.float64]:
    """Zero-phase 2nd-order Butterworth low-pass (forward and backward)."""
    x = np.asarray(samples, dtype=np.float64)
    if x.ndim != 1 or x.size == 0:
        raise InputError("samples must be a non-empty 1-D sequence")
    if not np.all(np.isfinite(x)):
        raise InputError("samples contain NaN or infinite values")
    b, a = butterworth_lowpass_coefficients(cutoff_hz, sample_rate_hz)
    forward = _biquad(x, b, a)
    return _biquad(forward[::-1].copy(), b, a)[::-1].copy()


def windowed_p2p(
    samples: Sequence[float] | NDArray[np.float64], window_n: int
) -> NDArray[np.float64]:
    """max - min over consecutive windows of `window_n` samples (a short tail is dropped)."""
    x = np.asarray(samples, dtype=np.float64)
    if window_n < 2:
        raise InputError(f"window_n = {window_n}: must be >= 2")
    n = x.size // window_n
    if n == 0:
        raise InputError(f"{x.size} samples are fewer than one window of {window_n}")
    w = x[: n * window_n].reshape(n, window_n)
    return np.asarray(w.max(axis=1) - w.min(axis=1), dtype=np.float64)


def block_p2p_a(
    samples: Sequence[float] | NDArray[np.float64],
    *,
    sample_rate_hz: float = 1000.0,
    cutoff_hz: float = 150.0,
    window_s: float = 0.1,
    amps_per_unit: float = 1.0,
) -> NDArray[np.float64]:
    """Filtered peak-to-peak amps per window of a buffered waveform block.

    `amps_per_unit` converts the samples first (x100 for a 0.01 V/A clamp read in volts)."""
    window_n = int(round(window_s * sample_rate_hz))
    filtered = lowpass(
        np.asarray(samples, dtype=np.float64) * amps_per_unit, sample_rate_hz, cutoff_hz
    )
    return windowed_p2p(filtered, window_n)
