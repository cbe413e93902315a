"""The timing of the loop, for ``simulate`` to stand in for the realtime node stack (the twin).

In the sensor-driven realtime chain the plant samples its state at its ticks t_k; the
controller and each actuator compute as soon as their input arrives, so actuator i's output for
sample k reaches the plant a loop delay d_{k,i} after t_k (transport and compute, no timer
phase), and the plant applies it from that moment on, part-way through a period when d < dt.
``LoopTiming`` says when the ticks are and what the delays are:

* ``LoopTiming.constant(d)``: ticks on the grid t_k = k dt, every output d late (d = 0 is the
  lockstep discretization; ``simulate`` then takes its exact lockstep path);
* ``LoopTiming.recorded(t, delays)``: the ticks and per-sample delays of a realtime recording
  (analysis: ``loop_timing_from_recording``); a NaN delay is an output that never reached the
  plant (lost, or overtaken by a newer one).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["LoopTiming"]


@dataclass(frozen=True)
class LoopTiming:
    #: constant loop delay [s] of every output (used when ``delays`` is None)
    delay: float = 0.0
    #: the plant's tick times [s], k = 0..N (None: the grid k dt)
    ticks: np.ndarray | None = None
    #: (N+1, m) delay [s] of each actuator's output for each tick; NaN = never applied
    delays: np.ndarray | None = None
    #: where the timing came from (printed by simulate)
    source: str = "constant"

    def __post_init__(self):
        if not (isinstance(self.delay, (int, float)) and math.isfinite(self.delay)
                and self.delay >= 0):
            raise ValueError(f"loop delay: must be a finite number >= 0 s, got {self.delay!r}")
        if (self.ticks is None) != (self.delays is None):
            raise ValueError("loop timing: recorded ticks and delays go together")
        if self.ticks is not None:
            t = np.asarray(self.ticks, dtype=float)
            if t.ndim != 1 or t.size < 2 or not np.all(np.isfinite(t)) or np.any(np.diff(t) <= 0):
                raise ValueError("loop timing: ticks must be at least two increasing finite "
                                 "times")
            d = np.asarray(self.delays, dtype=float)
            if d.ndim != 2 or d.shape[0] != t.size:
                raise ValueError(f"loop timing: delays must be (ticks, actuators), got "
                                 f"{d.shape} for {t.size} ticks")
            if np.any(d[np.isfinite(d)] < 0):
                raise ValueError("loop timing: a delay is negative (an output applied before "
                                 "its state was sampled)")

    @classmethod
    def constant(cls, delay: float) -> "LoopTiming":
        return cls(delay=float(delay), source=f"constant loop delay {delay * 1e3:g} ms")

    @classmethod
    def recorded(cls, ticks, delays, source: str = "recording") -> "LoopTiming":
        return cls(ticks=np.asarray(ticks, dtype=float), delays=np.asarray(delays, dtype=float),
                   source=source)

    @property
    def is_lockstep(self) -> bool:
        return self.ticks is None and self.delay == 0.0

    def samples(self, steps: int, dt: float) -> int:
        """How many samples the run has: N + 1 on the grid, or the recorded ticks."""
        return steps + 1 if self.ticks is None else int(len(self.ticks))

    def tick(self, k: int, dt: float) -> float:
        return k * dt if self.ticks is None else float(self.ticks[k])

    def delay_of(self, k: int, i: int) -> float:
        """Loop delay of actuator i's (0-based) output for tick k; NaN = never applied."""
        if self.delays is None:
            return self.delay
        d = self.delays
        return float(d[k, i]) if i < d.shape[1] else math.nan
