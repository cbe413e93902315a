"""The reference y_r(t) and its exact derivatives up to order n (Assumption 3)."""
from __future__ import annotations

import sympy as sp

from hyst_adaptive.core.expressions import T

__all__ = ["Reference"]


class Reference:
    def __init__(self, expr: sp.Expr, order: int):
        self.expr = expr
        self.order = order
        derivs = [expr]
        for _ in range(order):
            derivs.append(sp.diff(derivs[-1], T))
        self.derivative_exprs = derivs
        self._f = sp.lambdify([T], derivs, modules="math", cse=True)

    def __call__(self, t: float) -> list[float]:
        """[y_r(t), y_r'(t), ..., y_r^(n)(t)]."""
        return [float(v) for v in self._f(t)]
