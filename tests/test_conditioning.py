"""The waveform conditioning production uses (block_p2p_a, above io) on synthetic waveforms
with known peak-to-peak amplitudes."""

from __future__ import annotations

import math

import numpy as np
import pytest
from guidelube.core.conditioning import (
    block_p2p_a,
    butterworth_lowpass_coefficients,
    lowpass,
    windowed_p2p,
)
from guidelube.errors import InputError

FS = 1000.0


def sine(p2p: float, hz: float, seconds: float, offset: float = 0.0) -> np.ndarray:
    t = np.arange(int(seconds * FS)) / FS
    return offset + (p2p / 2) * np.sin(2 * math.pi * hz * t)


def test_lowpass_passes_a_servo_frequency_and_removes_noise_above_150_hz():
    clean = sine(2.45, 40.0, 1.0)
    noisy = clean + sine(1.0, 400.0, 1.0)
    out = lowpass(noisy, FS, 150.0)
    # 400 Hz is attenuated by two passes of a 2nd-order filter: > 30 dB
    residual = out[100:-100] - clean[100:-100]
    assert np.max(np.abs(residual)) < 0.05
    # 40 Hz is passed with under 1 % amplitude change (zero phase: no lag either)
    assert np.max(np.abs(out[100:-100] - clean[100:-100])) < 0.05


def test_lowpass_gain_is_minus_6_db_at_cutoff_after_forward_and_backward():
    x = sine(2.0, 150.0, 2.0)
    y = lowpass(x, FS, 150.0)
    ratio = (y[500:-500].max() - y[500:-500].min()) / 2.0
    assert ratio == pytest.approx(0.5, abs=0.03)  # each pass -3 dB at cutoff


def test_windowed_p2p_of_a_known_sine():
    p2p = block_p2p_a(sine(0.0245, 50.0, 1.0, offset=0.01), amps_per_unit=100.0)
    assert p2p.shape == (10,)
    assert np.allclose(p2p[1:-1], 2.45, rtol=0.01)


def test_windowed_p2p_refuses_too_few_samples():
    with pytest.raises(InputError, match="3 samples are fewer than one window of 10"):
        windowed_p2p([1.0, 2.0, 3.0], 10)


def test_lowpass_refuses_nan_and_a_cutoff_above_nyquist():
    with pytest.raises(InputError, match="NaN or infinite"):
        lowpass([1.0, float("nan")])
    with pytest.raises(InputError, match="below half the sample rate"):
        butterworth_lowpass_coefficients(600.0, FS)
