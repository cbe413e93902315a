"""The safe expression parser (hyst_adaptive.core.expressions).

Scenario files carry the plant's functions as text; the parser must accept exactly numbers,
whitelisted symbols/functions and arithmetic, and reject everything else with a message that
names the scenario field.
"""
import math

import numpy as np
import pytest
import sympy as sp

from hyst_adaptive.core.expressions import (FUNCTIONS, T, ExpressionError, compile_scalar,
                                       parse_expression, state_symbols)

X = state_symbols(3)
x1, x2, x3 = X
FIELD = "plant.beta[0]"


def parse(text, allowed=X, smooth=False):
    return parse_expression(text, allowed, FIELD, smooth=smooth)


# ----------------------------------------------------------------------------- accepted
@pytest.mark.parametrize("text, expected", [
    ("3", sp.Integer(3)),
    ("2.5", sp.Float(2.5)),
    ("1e-3", sp.Float(1e-3)),
    (4, sp.Integer(4)),
    (0.25, sp.Float(0.25)),
    ("-x1", -x1),
    ("+x1", x1),
    ("x1 + 2*x2 - x3/4", x1 + 2 * x2 - x3 / 4),
    ("x1**2", x1 ** 2),
    ("x1^2", x1 ** 2),                 # '^' is power, not xor
    ("2^3", sp.Integer(8)),
    ("10**308", sp.Integer(10) ** 308),             # the largest power still finite as a float
    ("0.5**2000", sp.Float(0.5) ** 2000),           # underflow is harmless
    ("x1^x2^2", x1 ** (x2 ** 2)),      # right-associative like **
    # '^' has the precedence of '**' (Python's xor binds looser than + and *)
    ("x1^2 + 1", x1 ** 2 + 1),
    ("1 + x1^2/2", 1 + x1 ** 2 / 2),
    ("2*x1^2", 2 * x1 ** 2),
    ("x1^2*x2", x1 ** 2 * x2),
    ("-x1^2", -x1 ** 2),
    ("x1^-2", x1 ** -2),
    ("pi", sp.pi),
    ("e", sp.E),
    ("E", sp.E),
    ("1.9 + 0.1*sin(x1)", sp.Float(1.9) + sp.Float(0.1) * sp.sin(x1)),
    ("(1 - exp(-x1)) / (1 + exp(-x1))", (1 - sp.exp(-x1)) / (1 + sp.exp(-x1))),
    ("atan2(x1, x2)", sp.atan2(x1, x2)),
    ("sqrt(x1**2 + 1)", sp.sqrt(x1 ** 2 + 1)),
    ("abs(x1)", sp.Abs(x1)),
    ("Abs(x1)", sp.Abs(x1)),
    ("sign(x2)", sp.sign(x2)),
    ("min(x1, x2)", sp.Min(x1, x2)),
    ("max(x1, 1)", sp.Max(x1, 1)),
    ("tanh(x3) + cosh(x1) - sinh(x2)", sp.tanh(x3) + sp.cosh(x1) - sp.sinh(x2)),
    ("log(x1**2 + 1) + tan(x1) + acos(x1/9) + asin(x1/9) + atan(x1) + cos(x1)",
     sp.log(x1 ** 2 + 1) + sp.tan(x1) + sp.acos(x1 / 9) + sp.asin(x1 / 9) + sp.atan(x1)
     + sp.cos(x1)),
])
def test_accepted_expressions(text, expected):
    got = parse(text)
    assert sp.simplify(got - expected) == 0, (text, got, expected)


@pytest.mark.parametrize("caret, stars", [
    ("x1^2 + x2^3*x1 - 1/(1 + x1^2)", "x1**2 + x2**3*x1 - 1/(1 + x1**2)"),
    ("0.1*x1^2/(1+x1^2)", "0.1*x1**2/(1+x1**2)"),
    ("-x2*(1 + x1^2)/2", "-x2*(1 + x1**2)/2"),
])
def test_caret_is_the_same_as_double_star(caret, stars):
    assert sp.simplify(parse(caret) - parse(stars)) == 0
    f, g = compile_scalar(parse(caret), X), compile_scalar(parse(stars), X)
    for x in ((0.3, -1.2, 2.0), (1.7, 0.4, -0.5)):
        np.testing.assert_allclose(f(*x), g(*x), rtol=1e-14, atol=0)


def test_every_whitelisted_function_parses():
    for name in FUNCTIONS:
        arity = 2 if name in ("atan2", "min", "max") else 1
        args = ", ".join(["x1 + 2"] * arity)
        expr = parse(f"{name}({args})")
        assert x1 in expr.free_symbols or expr.is_number


def test_time_symbol_and_state_symbols_are_shared_objects():
    assert state_symbols(2) == state_symbols(2)[:2]
    assert parse("sin(t)", allowed=[T]).free_symbols == {T}
    assert parse("x1*x2", allowed=X).free_symbols == {x1, x2}


def test_compile_scalar_matches_sympy():
    expr = parse("1.9 + 0.1*sin(x1) + x2^2 * exp(-x3)")
    f = compile_scalar(expr, X)
    rng = np.random.default_rng(0)
    for x in rng.normal(size=(20, 3)):
        want = float(expr.subs(dict(zip(X, x))))
        np.testing.assert_allclose(f(*x), want, rtol=1e-13, atol=0)


# ----------------------------------------------------------------------------- rejected
@pytest.mark.parametrize("text, message", [
    ("y + 1", r"unknown symbol 'y'"),
    ("x4", r"unknown symbol 'x4'"),             # only x1..x3 allowed here
    ("t", r"unknown symbol 't'"),               # time not allowed where only x is
    ("nan", r"unknown symbol 'nan'"),           # no NaN constant
    ("inf", r"unknown symbol 'inf'"),
    ("foo(x1)", r"function 'foo' is not allowed"),
    ("__import__('os')", r"function '__import__' is not allowed"),
    ("eval('1')", r"function 'eval' is not allowed"),
    ("sp.sin(x1)", r"is not allowed"),          # attribute call
    ("x1.real", r"Attribute is not allowed"),
    ("x1.__class__", r"Attribute is not allowed"),
    ("lambda: 1", r"Lambda is not allowed"),
    ("'abc'", r"constant 'abc' is not a number"),
    ("True", r"constant True is not a number"),
    ("1e999", r"constant inf is not finite"),   # float overflow to inf
    ("1/0", r"infinite or undefined"),
    ("sqrt(-1)", r"is not real"),
    ("(-8)**(1/3)", r"is not real"),
    ("0/0", r"infinite or undefined"),
    ("log(0)", r"infinite or undefined"),
    ("x1 > 0", r"Compare is not allowed"),
    ("x1[0]", r"Subscript is not allowed"),
    ("x1 if x2 else 0", r"IfExp is not allowed"),
    ("[x1]", r"List is not allowed"),
    ("x1 % 2", r"BinOp is not allowed"),
    ("not x1", r"UnaryOp is not allowed"),
    ("sin(x1, x2)", r"invalid expression"),
    ("sin(x=1)", r"keyword arguments are not allowed"),
    ("1 +", r"cannot parse"),
    ("x1 = 2", r"cannot parse"),
    ("", r"expected an expression or a number"),
    ("   ", r"expected an expression or a number"),
    (None, r"expected an expression or a number"),
    (True, r"expected an expression or a number"),
    ([1, 2], r"expected an expression or a number"),
    (float("nan"), r"not finite"),
    ("9**9**9", r"is too large \(not finite as a float\)"),   # would hang sympy (exact integer)
    ("2^2^2^2^2", r"is too large"),
    ("10**309 * x1", r"is too large"),
    ("0.5**-2000", r"is too large"),
    (float("inf"), r"not finite"),
    (-math.inf, r"not finite"),
])
def test_rejected_expressions_name_the_field(text, message):
    with pytest.raises(ExpressionError, match=r"^plant\.beta\[0\]: .*" + message):
        parse(text)


def test_expression_error_is_a_value_error():
    with pytest.raises(ValueError, match="plant.beta"):
        parse("y")


def test_field_name_is_the_one_given():
    with pytest.raises(ExpressionError, match=r"^controller\.h_n: unknown symbol 'q'"):
        parse_expression("q", X, "controller.h_n")


def test_unknown_symbol_message_lists_the_allowed_ones():
    with pytest.raises(ExpressionError, match=r"allowed symbols: x1, x2"):
        parse_expression("x3", X[:2], "plant.phi[1][0]")


@pytest.mark.parametrize("text, fn", [
    ("abs(x1)", "abs"), ("Abs(x1) + 1", "Abs"), ("sign(x1)", "sign"),
    ("min(x1, 2)", "min"), ("1 + max(x1, x2)", "max"), ("sin(abs(x1))", "abs"),
])
def test_smooth_refuses_nonsmooth_functions(text, fn):
    # accepted where smoothness is not needed (e.g. the hidden eta, delta) ...
    parse(text, smooth=False)
    # ... refused where the expression is differentiated by the backstepping design
    with pytest.raises(ExpressionError, match=rf"^plant\.beta\[0\]: {fn}\(\) is not smooth"):
        parse(text, smooth=True)


def test_smooth_accepts_smooth_functions():
    expr = parse("sqrt(x1^2 + 1) * tanh(x2) + exp(-x3)", smooth=True)
    assert expr.free_symbols == {x1, x2, x3}
