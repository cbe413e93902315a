"""Control metrics on sampled signals (plain numpy; shared by simulate and the analysis)."""
from __future__ import annotations

import numpy as np

__all__ = ["rms", "iae", "ise", "max_abs", "total_variation_per_s", "last_fraction",
           "recovery_time", "fault_windows"]


def _trapz(y, t):
    return float(np.trapezoid(y, t)) if len(t) > 1 else 0.0


def rms(y, t=None) -> float:
    """Root mean square; time-weighted (trapezoid) when ``t`` is given."""
    y = np.asarray(y, dtype=float)
    if y.size == 0:
        return float("nan")
    if t is None or len(t) < 2:
        return float(np.sqrt(np.mean(y * y)))
    t = np.asarray(t, dtype=float)
    return float(np.sqrt(_trapz(y * y, t) / (t[-1] - t[0])))


def iae(y, t) -> float:
    """Integral of |y| dt."""
    return _trapz(np.abs(np.asarray(y, dtype=float)), np.asarray(t, dtype=float))


def ise(y, t) -> float:
    """Integral of y^2 dt."""
    y = np.asarray(y, dtype=float)
    return _trapz(y * y, np.asarray(t, dtype=float))


def max_abs(y) -> float:
    y = np.asarray(y, dtype=float)
    return float(np.max(np.abs(y))) if y.size else float("nan")


def total_variation_per_s(y, t) -> float:
    """sum |y_{k+1} - y_k| divided by the time span: the chattering measure."""
    y = np.asarray(y, dtype=float)
    t = np.asarray(t, dtype=float)
    if len(t) < 2 or t[-1] <= t[0]:
        return 0.0
    return float(np.sum(np.abs(np.diff(y))) / (t[-1] - t[0]))


def last_fraction(t, fraction: float = 0.25) -> np.ndarray:
    """Boolean mask of the samples in the last ``fraction`` of the time span."""
    t = np.asarray(t, dtype=float)
    if t.size == 0:
        return np.zeros(0, dtype=bool)
    return t >= t[-1] - fraction * (t[-1] - t[0])


def recovery_time(t, y, t0: float, band: float, t_end: float | None = None):
    """Time after ``t0`` until |y| enters the band and stays inside it up to ``t_end``.

    Returns None if |y| is outside the band at the end of the window (never recovered).
    Returns 0.0 if |y| never leaves the band after t0."""
    t = np.asarray(t, dtype=float)
    y = np.asarray(y, dtype=float)
    sel = (t >= t0) & (t <= (t[-1] if t_end is None else t_end))
    tt, yy = t[sel], np.abs(y[sel])
    if tt.size == 0:
        return None
    outside = np.nonzero(yy > band)[0]
    if outside.size == 0:
        return 0.0
    last_out = outside[-1]
    if last_out == tt.size - 1:
        return None
    return float(tt[last_out + 1] - t0)


def fault_windows(t_end: float, fault_times, window: float | None = None):
    """(start, end) after each fault: until the next fault or the end (or ``window`` seconds)."""
    times = sorted(fault_times)
    out = []
    for k, tf in enumerate(times):
        end = times[k + 1] if k + 1 < len(times) else t_end
        if window is not None:
            end = min(end, tf + window)
        out.append((tf, end))
    return out
