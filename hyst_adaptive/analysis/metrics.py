"""Control metrics on sampled signals (plain numpy; shared by simulate and the analysis)."""
from __future__ import annotations

import math

import numpy as np

__all__ = ["rms", "iae", "ise", "max_abs", "total_variation_per_s", "last_fraction",
           "recovery_time", "fault_windows", "effort", "percentiles", "growth_check",
           "GROWTH_FACTOR", "GROWTH_FLOOR"]

#: the growth part of the "bounded" verdict (simulate's summary and analyze use the same rule)
GROWTH_FACTOR = 2.0
GROWTH_FLOOR = 1e-3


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


def effort(y, t) -> float:
    """Control effort: integral of y^2 dt (trapezoid), e.g. for a command u_ci."""
    return ise(y, t)


def percentiles(y, qs=(50, 99)) -> dict:
    """{'p50': .., 'p99': .., 'max': ..} of the finite samples of ``y`` (None when empty)."""
    y = np.asarray(y, dtype=float)
    y = y[np.isfinite(y)]
    if y.size == 0:
        return {**{f"p{q:g}": None for q in qs}, "max": None}
    vals = np.percentile(y, qs)
    return {**{f"p{q:g}": float(v) for q, v in zip(qs, vals)}, "max": float(y.max())}


def growth_check(t, signals: dict, t_start: float, factor: float = GROWTH_FACTOR,
                 floor: float = GROWTH_FLOOR) -> dict:
    """Unbounded-growth test on the part of the run from ``t_start`` (the last fault) on.

    A signal grows if its max |.| over the last quarter of that part exceeds ``factor`` x its max
    |.| over the first three quarters + ``floor``. Non-finite signals are left to the caller.
    Returns {"checked", "growing": {name: ratio}, "ratios": {name: ratio}}; with fewer than 20
    samples on either side nothing is checked."""
    t = np.asarray(t, dtype=float)
    seg = t >= t_start
    if not seg.any():
        return {"checked": False, "growing": {}, "ratios": {}}
    t0 = max(float(t_start), float(t[0]))
    last = seg & (t >= t[-1] - 0.25 * (t[-1] - t0))
    early = seg & ~last
    checked = bool(early.sum() >= 20 and last.sum() >= 20)
    ratios, growing = {}, {}
    if checked:
        for name, sig in signals.items():
            a = np.abs(np.asarray(sig, dtype=float))
            if not np.all(np.isfinite(a)):
                continue
            hi_last, hi_early = float(a[last].max()), float(a[early].max())
            ratios[name] = hi_last / max(hi_early, floor)
            if hi_last > factor * hi_early + floor:
                growing[name] = ratios[name]
    return {"checked": checked, "growing": growing, "ratios": ratios}


def json_float(x):
    """A float for JSON, or None (NaN and inf are not JSON numbers)."""
    if x is None:
        return None
    x = float(x)
    return x if math.isfinite(x) else None


def distribution(a: np.ndarray) -> dict:
    """p1, p50, p99, max, min and mean of ``a`` for JSON (all None when it is empty)."""
    if a.size == 0:
        return {"p1": None, "p50": None, "p99": None, "max": None, "min": None, "mean": None}
    p1, p50, p99 = np.percentile(a, [1, 50, 99])
    return {"p1": json_float(p1), "p50": json_float(p50), "p99": json_float(p99),
            "max": json_float(a.max()),
            "min": json_float(a.min()), "mean": json_float(a.mean())}


def total_variation_rate(y, t, dt: float, gap_factor: float = 1.5) -> float:
    """Total variation per second over the consecutive samples only: a step across a gap
    (dropped samples) neither counts its jump nor its time, so drops do not lower the rate."""
    t = np.asarray(t, dtype=float)
    steps = (np.nonzero(np.diff(t) > gap_factor * dt)[0] if t.size > 1 and dt > 0
             else np.zeros(0, dtype=np.int64))
    if steps.size == 0:
        return total_variation_per_s(y, t)
    ok = np.ones(t.size - 1, dtype=bool)
    ok[steps] = False
    span = float(np.sum(np.diff(t)[ok]))
    return float(np.sum(np.abs(np.diff(y))[ok]) / span) if span > 0 else 0.0
