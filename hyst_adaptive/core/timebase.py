"""The sample grid, one definition for every layer: t_k = k dt, stamps in integer nanoseconds."""
from __future__ import annotations

__all__ = ["step_time", "time_ns"]


def step_time(k: int, dt: float) -> float:
    """t_k = k dt, computed the same way everywhere (simulator, nodes, analysis)."""
    return k * dt


def time_ns(t: float) -> int:
    """A time in seconds as the integer nanoseconds of a ROS stamp (rounded, not truncated)."""
    return int(round(t * 1e9))
