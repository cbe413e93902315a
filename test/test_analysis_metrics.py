"""Metric functions on synthetic signals with known answers."""
import math

import numpy as np
import pytest

from hyst_adaptive.analysis import metrics as M


def test_sine_rms_is_amplitude_over_sqrt2():
    t = np.linspace(0.0, 10.0, 100_001)          # 10 full periods of sin(2 pi t)
    y = 3.0 * np.sin(2 * np.pi * t)
    assert M.rms(y, t) == pytest.approx(3.0 / math.sqrt(2), rel=1e-6)
    assert M.rms(y) == pytest.approx(3.0 / math.sqrt(2), rel=1e-4)   # untimed
    assert M.max_abs(y) == pytest.approx(3.0, rel=1e-6)


def test_iae_ise_effort_of_sine():
    t = np.linspace(0.0, 1.0, 20_001)
    y = np.sin(2 * np.pi * t)
    assert M.iae(y, t) == pytest.approx(2 / math.pi, rel=1e-6)        # int |sin| over a period
    assert M.ise(y, t) == pytest.approx(0.5, rel=1e-6)
    assert M.effort(2 * y, t) == pytest.approx(2.0, rel=1e-6)


def test_step_recovery_time():
    t = np.arange(0, 10001) * 1e-3                # 0..10 s
    y = np.where(t < 2.0, 0.0, np.exp(-(t - 2.0) / 0.5))   # jumps to 1 at t=2, decays tau 0.5
    # |y| <= 0.1 from t = 2 + 0.5 ln 10 on
    expected = 0.5 * math.log(10)
    rt = M.recovery_time(t, y, 2.0, 0.1)
    assert rt == pytest.approx(expected, abs=1.5e-3)
    assert M.recovery_time(t, y, 2.0, 2.0) == 0.0             # never leaves a wide band
    assert M.recovery_time(t, np.ones_like(t), 2.0, 0.1) is None   # never recovers
    # window end before recovery: not recovered within the window
    assert M.recovery_time(t, y, 2.0, 0.1, t_end=2.5) is None


def test_sawtooth_total_variation():
    # sawtooth of amplitude 1 rising over 0.1 s then dropping: variation 2 per tooth, 10 teeth/s
    k = np.arange(0, 2001)
    t = k * 1e-3                                  # 2 s
    y = (k % 100) / 100.0                         # ramps 0 -> 0.99, then resets to 0
    tv = M.total_variation_per_s(y, t)
    # per tooth: rise 0.99 (100 samples of 0.01) + drop 0.99
    assert tv == pytest.approx(2 * 0.99 * 10, rel=2e-3)
    assert M.total_variation_per_s(np.full_like(t, 4.0), t) == 0.0


def test_last_fraction_and_fault_windows():
    t = np.linspace(0, 20, 2001)
    mask = M.last_fraction(t)
    assert t[mask][0] == pytest.approx(15.0) and mask.sum() == 501
    assert M.fault_windows(20.0, [5.0, 2.0]) == [(2.0, 5.0), (5.0, 20.0)]
    assert M.fault_windows(20.0, [2.0, 5.0], window=1.0) == [(2.0, 3.0), (5.0, 6.0)]


def test_percentiles():
    p = M.percentiles(np.arange(101.0))
    assert p == {"p50": 50.0, "p99": 99.0, "max": 100.0}
    assert M.percentiles([])["max"] is None
