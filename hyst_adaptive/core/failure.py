"""Actuator failures (eq. 4/5) and the rules a set of failures must obey.

A failure of actuator i at time t_f replaces its output by ``u_i = rho_i * v_i + u_ki`` with
``rho_i * u_ki = 0`` (eq. 4): ``0 < rho < 1`` is a partial loss of effectiveness, ``rho = 0`` a total
loss where the actuator is stuck at ``u_ki``. Remark 2: an actuator fails at most once and never
returns to normal. Assumption 1: at most m - 1 actuators fail totally.
These rules are checked here for the scenario schedule and for runtime requests alike; when a
failure takes effect, and the plan of a whole run, is ``faultplan``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

__all__ = ["FaultError", "Fault", "FailureState", "check_faults"]

SOURCES = ("schedule", "service")


class FaultError(ValueError):
    """A fault, or a set of faults, breaks the paper's failure model."""


@dataclass(frozen=True)
class Fault:
    """One failure: from ``time`` on, actuator ``actuator`` (1-based) outputs rho*v + u_stuck."""

    actuator: int
    time: float
    rho: float = 0.0
    u_stuck: float = 0.0
    source: str = "schedule"

    def __post_init__(self):
        where = f"fault on actuator {self.actuator!r}"
        if isinstance(self.actuator, bool) or not isinstance(self.actuator, int) or self.actuator < 1:
            raise FaultError(f"{where}: actuator must be an integer index starting at 1")
        for name in ("time", "rho", "u_stuck"):
            val = getattr(self, name)
            if isinstance(val, bool) or not isinstance(val, (int, float)):
                raise FaultError(f"{where}: {name} must be a number, got {val!r}")
            try:
                finite = math.isfinite(val)
            except OverflowError:                 # an int beyond the float range
                finite = False
            if not finite:
                raise FaultError(f"{where}: {name} = {val!r} is not finite")
        if self.time < 0:
            raise FaultError(f"{where}: time = {self.time} must be >= 0")
        if not 0.0 <= self.rho <= 1.0:
            raise FaultError(f"{where}: rho = {self.rho} is outside [0, 1] (eq. 4)")
        if self.rho == 1.0:
            raise FaultError(
                f"{where}: rho = 1 is the normal actuator; a failure needs 0 <= rho < 1 "
                f"(an actuator never returns to normal, Remark 2)")
        if self.rho != 0.0 and self.u_stuck != 0.0:
            raise FaultError(f"{where}: rho * u_stuck must be 0 (eq. 4): a partial loss cannot "
                             f"also be stuck")
        if self.source not in SOURCES:
            raise FaultError(f"{where}: source must be one of {SOURCES}, got {self.source!r}")

    @property
    def total(self) -> bool:
        """Total loss of effectiveness (rho = 0): the actuator is stuck at u_stuck."""
        return self.rho == 0.0

    @property
    def kind(self) -> str:
        return "stuck" if self.total else "loss"

    @property
    def value(self) -> float:
        """The stuck value for a total failure, rho for a partial loss."""
        return self.u_stuck if self.total else self.rho

    @classmethod
    def stuck(cls, actuator: int, time: float, value: float, source: str = "schedule") -> "Fault":
        return cls(actuator=actuator, time=float(time), rho=0.0, u_stuck=float(value), source=source)

    @classmethod
    def loss(cls, actuator: int, time: float, rho: float, source: str = "schedule") -> "Fault":
        return cls(actuator=actuator, time=float(time), rho=float(rho), u_stuck=0.0, source=source)

    def describe(self) -> str:
        what = f"stuck at {self.u_stuck:g}" if self.total else f"partial loss rho={self.rho:g}"
        return f"actuator {self.actuator} {what} at t={self.time:g} s ({self.source})"


def check_faults(faults: Sequence[Fault], m: int, field: str = "faults") -> None:
    """Raise FaultError unless the faults obey Remark 2 and Assumption 1 for m actuators."""
    seen: dict[int, int] = {}
    total = 0
    for k, f in enumerate(faults):
        if f.actuator > m:
            raise FaultError(f"{field}[{k}]: actuator {f.actuator} does not exist "
                             f"(there are {m} actuators, numbered 1..{m})")
        if f.actuator in seen:
            raise FaultError(
                f"{field}[{k}]: actuator {f.actuator} already fails in {field}[{seen[f.actuator]}]; "
                f"an actuator fails only once and never returns to normal (Remark 2)")
        seen[f.actuator] = k
        total += f.total
    if total > m - 1:
        raise FaultError(
            f"{field}: {total} of {m} actuators fail totally; at most m - 1 = {m - 1} may "
            f"(Assumption 1: the remaining actuators must keep the loop controllable)")


class FailureState:
    """The failure map of one actuator (eq. 4): identity until its fault takes effect."""

    __slots__ = ("rho", "u_stuck", "fault")

    def __init__(self):
        self.rho = 1.0
        self.u_stuck = 0.0
        self.fault: Fault | None = None

    def apply_fault(self, fault: Fault) -> None:
        if self.fault is not None:
            raise FaultError(f"actuator {fault.actuator} has already failed "
                             f"({self.fault.describe()}); it fails only once (Remark 2)")
        self.fault = fault
        self.rho = fault.rho
        self.u_stuck = fault.u_stuck

    def output(self, v: float) -> float:
        return self.rho * v + self.u_stuck  # eq. (4)

    @property
    def health(self) -> str:
        return "normal" if self.fault is None else self.fault.kind
