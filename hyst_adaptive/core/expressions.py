"""Safe parsing of scenario expressions into sympy, and compilation to fast callables.

Scenario files carry the plant's known functions, the true (hidden) disturbances and the
reference as text such as ``"1.9 + 0.1*sin(x1)"``. The text is parsed with Python's ``ast``
module and walked node by node into sympy objects: only numbers, whitelisted symbols,
arithmetic operators and whitelisted functions are accepted, and nothing is ever evaluated
as Python code.
"""
from __future__ import annotations

import ast
import math
from typing import Callable, Iterable, Sequence

import sympy as sp

__all__ = [
    "ExpressionError",
    "FUNCTIONS",
    "parse_expression",
    "state_symbols",
    "T",
    "compile_scalar",
]


class ExpressionError(ValueError):
    """An expression in a scenario is malformed or uses something not allowed."""


#: The only functions an expression may call (name in the file -> sympy function).
FUNCTIONS: dict[str, Callable] = {
    "sin": sp.sin, "cos": sp.cos, "tan": sp.tan,
    "asin": sp.asin, "acos": sp.acos, "atan": sp.atan, "atan2": sp.atan2,
    "sinh": sp.sinh, "cosh": sp.cosh, "tanh": sp.tanh,
    "exp": sp.exp, "log": sp.log, "sqrt": sp.sqrt,
    "abs": sp.Abs, "Abs": sp.Abs, "sign": sp.sign,
    "min": sp.Min, "max": sp.Max,
}
#: Named constants.
CONSTANTS = {"pi": sp.pi, "e": sp.E, "E": sp.E}
#: Functions that are not smooth; refused where the paper needs smooth functions.
NONSMOOTH = {"abs", "Abs", "sign", "min", "max"}

#: The time symbol.
T = sp.Symbol("t", real=True)


def state_symbols(n: int) -> list[sp.Symbol]:
    """x1..xn as real sympy symbols (the same objects every time)."""
    return [sp.Symbol(f"x{i}", real=True) for i in range(1, n + 1)]


_BINOPS = {
    ast.Add: lambda a, b: a + b,
    ast.Sub: lambda a, b: a - b,
    ast.Mult: lambda a, b: a * b,
    ast.Div: lambda a, b: a / b,
    ast.Pow: lambda a, b: a ** b,
}


def parse_expression(text, allowed: Iterable[sp.Symbol], field: str,
                     smooth: bool = False) -> sp.Expr:
    """Parse ``text`` (a string or a number) into a sympy expression.

    ``allowed`` lists the symbols the expression may use; ``field`` names the scenario field in
    every error message. With ``smooth=True`` non-differentiable functions are refused.
    """
    if isinstance(text, bool):
        raise ExpressionError(f"{field}: expected an expression or a number, got {text!r}")
    if isinstance(text, (int, float)):
        try:
            as_float = float(text)
        except OverflowError:                     # an int beyond the float range
            raise ExpressionError(f"{field}: value {text!r} is not finite (too large)") from None
        if not math.isfinite(as_float):
            raise ExpressionError(f"{field}: value {text!r} is not finite")
        return sp.Float(text) if isinstance(text, float) else sp.Integer(text)
    if not isinstance(text, str) or not text.strip():
        raise ExpressionError(f"{field}: expected an expression or a number, got {text!r}")
    names = {s.name: s for s in allowed}
    try:
        # "^" is power (the common "x^2" notation). It is rewritten to "**" before parsing so that
        # it gets the precedence and right-associativity of a power: parsed as Python's xor,
        # "x1^2 + 1" would mean x1**3. (Strings are refused, so every "^" is an operator.)
        tree = ast.parse(text.strip().replace("^", "**"), mode="eval")
    except SyntaxError as exc:
        raise ExpressionError(f"{field}: cannot parse {text!r}: {exc.msg}") from None

    def walk(node):
        if isinstance(node, ast.Expression):
            return walk(node.body)
        if isinstance(node, ast.Constant):
            if isinstance(node.value, bool) or not isinstance(node.value, (int, float)):
                raise ExpressionError(f"{field}: constant {node.value!r} is not a number")
            if not math.isfinite(float(node.value)):
                raise ExpressionError(f"{field}: constant {node.value!r} is not finite")
            return sp.Integer(node.value) if isinstance(node.value, int) else sp.Float(node.value)
        if isinstance(node, ast.Name):
            if node.id in names:
                return names[node.id]
            if node.id in CONSTANTS:
                return CONSTANTS[node.id]
            allowed_txt = ", ".join(sorted(names)) or "none"
            raise ExpressionError(
                f"{field}: unknown symbol {node.id!r} in {text!r} (allowed symbols: {allowed_txt}; "
                f"constants: pi, e)")
        if isinstance(node, ast.BinOp) and type(node.op) in _BINOPS:
            left, right = walk(node.left), walk(node.right)
            if (isinstance(node.op, ast.Pow) and left.is_number and right.is_number
                    and left != 0 and float(right) * math.log10(abs(float(left))) > 308):
                # sympy would compute e.g. 9**9**9 exactly (hundreds of millions of digits)
                raise ExpressionError(f"{field}: {text!r} is too large (not finite as a float)")
            return _BINOPS[type(node.op)](left, right)
        if isinstance(node, ast.UnaryOp) and isinstance(node.op, (ast.USub, ast.UAdd)):
            val = walk(node.operand)
            return -val if isinstance(node.op, ast.USub) else val
        if isinstance(node, ast.Call):
            if not isinstance(node.func, ast.Name) or node.func.id not in FUNCTIONS:
                fname = getattr(node.func, "id", ast.dump(node.func))
                raise ExpressionError(
                    f"{field}: function {fname!r} is not allowed in {text!r} "
                    f"(allowed: {', '.join(sorted(FUNCTIONS))})")
            if smooth and node.func.id in NONSMOOTH:
                raise ExpressionError(
                    f"{field}: {node.func.id}() is not smooth; this function must be "
                    f"differentiable (it enters the backstepping derivatives)")
            if node.keywords:
                raise ExpressionError(f"{field}: keyword arguments are not allowed in {text!r}")
            return FUNCTIONS[node.func.id](*[walk(a) for a in node.args])
        raise ExpressionError(
            f"{field}: {type(node).__name__} is not allowed in {text!r} "
            f"(only numbers, symbols, + - * / ** and function calls)")

    try:
        expr = walk(tree)
    except ExpressionError:
        raise
    except (TypeError, ValueError, OverflowError, RecursionError) as exc:
        # e.g. wrong number of arguments to a function; a literal beyond the float range
        raise ExpressionError(f"{field}: invalid expression {text!r}: {exc}") from None
    expr = sp.sympify(expr)
    if expr.has(sp.zoo, sp.oo, -sp.oo, sp.nan):
        raise ExpressionError(f"{field}: {text!r} evaluates to an infinite or undefined value")
    if expr.has(sp.I) or (expr.is_number and not expr.is_real):
        raise ExpressionError(f"{field}: {text!r} is not real (complex values are not allowed)")
    return expr


def compile_scalar(expr: sp.Expr, args: Sequence[sp.Symbol]) -> Callable[..., float]:
    """Compile ``expr`` into a function of ``args`` (floats in, float out), using ``math``."""
    return sp.lambdify(list(args), expr, modules="math")
