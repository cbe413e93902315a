"""Backlash-like hysteresis (eq. 2) advanced exactly over one control period.

    dv/dt = alpha |du_c/dt| (c u_c - v) + B1 du_c/dt                                  (2)

The model is rate independent: dividing by du_c/dt gives, on any stretch where u_c moves
monotonically with direction s = sign(du_c/dt), a linear ODE in u_c for w = v - c u_c,

    dw/du_c = -alpha s w + (B1 - c),

whose solution is w(u1) = w_inf + (w(u0) - w_inf) exp(-alpha |u1 - u0|), w_inf = s (B1 - c) / alpha.
A sampled command that moves linearly between samples is monotone over each period, so one
step of this closed form is exact for it (this is eq. 3 with v(0) in its first term).
"""
from __future__ import annotations

import math

__all__ = ["BacklashHysteresis", "hysteresis_step"]


def hysteresis_step(v: float, uc_old: float, uc_new: float, alpha: float, c: float,
                    B1: float) -> float:
    """v after u_c moves monotonically from uc_old to uc_new (exact solution of eq. 2)."""
    du = uc_new - uc_old
    if du == 0.0:
        return v
    s = 1.0 if du > 0 else -1.0
    w_inf = s * (B1 - c) / alpha
    w0 = v - c * uc_old
    return c * uc_new + w_inf + (w0 - w_inf) * math.exp(-alpha * abs(du))


class BacklashHysteresis:
    """State (u_c, v) of one backlash-like hysteretic element with parameters alpha, c, B1."""

    __slots__ = ("alpha", "c", "B1", "uc", "v")

    def __init__(self, alpha: float, c: float, B1: float, uc0: float = 0.0,
                 v0: float | None = None):
        if not alpha > 0 or not c > 0 or not c > B1:
            raise ValueError(f"hysteresis needs alpha > 0, c > 0 and c > B1 (eq. 2); got "
                             f"alpha={alpha}, c={c}, B1={B1}")
        self.alpha, self.c, self.B1 = float(alpha), float(c), float(B1)
        self.uc = float(uc0)
        self.v = self.c * self.uc if v0 is None else float(v0)

    def step(self, uc_new: float) -> float:
        """Move the input to ``uc_new`` (linearly from the previous one) and return v."""
        self.v = hysteresis_step(self.v, self.uc, float(uc_new), self.alpha, self.c, self.B1)
        self.uc = float(uc_new)
        return self.v

    @property
    def d1(self) -> float:
        """d̄_1 = v - c u_c (eq. 3), the bounded part of the hysteresis output."""
        return self.v - self.c * self.uc

    def bound(self) -> float:
        """Asymptotic bound (c - B1)/alpha of |v - c u_c| (reached from any start)."""
        return (self.c - self.B1) / self.alpha
