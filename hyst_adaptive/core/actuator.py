"""A hysteretic actuator that may fail: eq. (2) followed by the failure map of eq. (4)."""
from __future__ import annotations

import math

from hyst_adaptive.core.config import ActuatorConfig
from hyst_adaptive.core.failure import FailureState, Fault
from hyst_adaptive.core.hysteresis import BacklashHysteresis

__all__ = ["HystereticActuator"]


class HystereticActuator:
    """Command u_c -> hysteresis output v (eq. 2) -> actuator output u = rho v + u_k (eq. 4)."""

    def __init__(self, cfg: ActuatorConfig, index: int):
        self.index = index
        self.hysteresis = BacklashHysteresis(cfg.alpha, cfg.c, cfg.B1, cfg.uc0, cfg.v0)
        self.failure = FailureState()

    def fail(self, fault: Fault) -> None:
        self.failure.apply_fault(fault)

    def set_fault(self, fault: Fault | None) -> None:
        """The failure in force from now on; None is healthy again (a test-rig repair, outside
        the paper's model). The hysteresis state carries on."""
        self.failure = FailureState()
        if fault is not None:
            self.failure.apply_fault(fault)

    def step(self, uc: float) -> tuple[float, float]:
        """Apply the command of this period; returns (u, v)."""
        if not math.isfinite(uc):
            raise ValueError(f"actuator {self.index}: command u_c = {uc!r} is not finite")
        v = self.hysteresis.step(uc)
        return self.failure.output(v), v

    @property
    def output(self) -> tuple[float, float]:
        v = self.hysteresis.v
        return self.failure.output(v), v
