"""Property-based tests (hypothesis): random inputs never crash with an unexpected exception.

* the config parser: ``Scenario.from_dict`` on random mutations of a valid scenario (random
  values of random types at random paths, deleted and unknown fields) either accepts the
  scenario (and then reads its own ``to_dict`` back unchanged) or raises ``ConfigError`` /
  ``FaultError`` whose message names the field and the rule (``<field>: <rule>``);
* fault requests: ``Fault`` / ``FaultPlan.request`` with random actuator, time, rho, u_stuck,
  source: accepted, or ``FaultError`` naming the rule, and a refused request changes nothing;
* link fault requests (``LinkBook.request``): accepted, or ``LinkError`` with the reason.

These need no ROS: they run where rclpy is missing. The message-validation properties (which
need rclpy) are in test_properties_messages.py.

Bounded: at most 200 examples per test, no deadline (the machine is shared).
"""
from __future__ import annotations

import copy
import math

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from hyst_adaptive.core.config import ConfigError, Scenario, load_scenario
from hyst_adaptive.core.failure import Fault, FaultError
from hyst_adaptive.core.faultplan import FaultPlan
from stack_support import CONFIG

pytestmark = pytest.mark.timeout(120)

SETTINGS = settings(max_examples=200, deadline=None, derandomize=True,
                    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])

BASE = load_scenario(CONFIG).to_dict()

EXPR_LIKE = st.sampled_from([
    "x1", "sin(t)", "x1**", "1/0", "exp(1000*x1)", "x9", "t t", "", " ", "nan", "oo", "zoo",
    "inf", "__import__('os')", "lambda: 1", "[1, 2]", "1e999", "1" + "0" * 400, "9**9**9",
    "x1^2", "abs(x1)", "sqrt(-1)", "log(0)", "sin()", "sin(x1, x1)", "f(x1)", "x1.real",
    "'text'", "(" * 50 + "1" + ")" * 50, "-" * 200 + "1", "1 if x1 else 2", "x1 < 1",
    "0" * 400 + "1.5", "1e308*10", "True", "None", "pi", "e**x1",
])
NUMBERS = st.one_of(
    st.integers(min_value=-10, max_value=10),
    st.integers(),
    st.integers(min_value=-(2 ** 1100), max_value=2 ** 1100),     # beyond float range
    st.floats(allow_nan=True, allow_infinity=True),
    st.floats(min_value=-5, max_value=5),
)
SCALARS = st.one_of(st.none(), st.booleans(), NUMBERS, st.text(max_size=12), EXPR_LIKE)
VALUES = st.one_of(
    SCALARS,
    st.lists(SCALARS, max_size=4),
    st.lists(st.lists(NUMBERS, max_size=4), max_size=4),
    st.dictionaries(st.one_of(st.text(max_size=6), st.integers()), SCALARS, max_size=3),
)


def _paths(obj, prefix=()):
    """Every path (tuple of keys / indices) into a nested dict/list, the root excluded."""
    out = []
    if isinstance(obj, dict):
        items = obj.items()
    elif isinstance(obj, list):
        items = enumerate(obj)
    else:
        return out
    for k, v in items:
        out.append(prefix + (k,))
        out.extend(_paths(v, prefix + (k,)))
    return out


def _get(obj, path):
    for k in path:
        obj = obj[k]
    return obj


#: with a communication section whose link faults the mutations can reach
BASE_LINKS = load_scenario(CONFIG).replace(communication={
    "stale_after": 0.004, "hold_for": 0.05, "safe_command": [0.0, 0.5], "seed": 3,
    "faults": [{"link": "plant_to_controller", "time": 1.0, "duration": 0.5, "drop": 0.3},
               {"link": "controller_to_actuator_2", "time": 2.0, "delay": 0.005},
               {"link": "plant_to_controller", "time": 3.0, "duration": 0.2, "outage": True}]
}).to_dict()


@st.composite
def mutated_scenarios(draw, base=BASE):
    d = copy.deepcopy(base)
    for _ in range(draw(st.integers(min_value=1, max_value=3))):
        paths = _paths(d)
        if not paths:
            break
        path = draw(st.sampled_from(paths))
        parent = _get(d, path[:-1])
        key = path[-1]
        action = draw(st.sampled_from(["replace", "replace", "replace", "delete", "unknown",
                                       "append"]))
        if action == "replace":
            parent[key] = draw(VALUES)
        elif action == "delete":
            del parent[key]
        elif action == "unknown" and isinstance(parent, dict):
            parent[draw(st.one_of(st.text(max_size=8), st.integers()))] = draw(VALUES)
        elif isinstance(parent, list):
            parent.append(copy.deepcopy(parent[key]) if draw(st.booleans()) else draw(VALUES))
    return d


def _names_a_field(msg: str) -> bool:
    """ConfigError/FaultError messages are '<dotted field>: <rule>', both parts non-empty."""
    field, sep, rule = msg.partition(": ")
    return bool(sep and field.strip() and rule.strip())


def _parses_or_names_the_field(d) -> None:
    try:
        sc = Scenario.from_dict(d)
    except (ConfigError, FaultError) as exc:
        assert _names_a_field(str(exc)), f"rejection does not name its field/rule: {exc!r}"
        return
    again = sc.to_dict()
    assert Scenario.from_dict(again).to_dict() == again       # self-describing recordings


@SETTINGS
@given(mutated_scenarios())
def test_config_parser_never_crashes_on_mutated_scenarios(d):
    _parses_or_names_the_field(d)


@SETTINGS
@given(mutated_scenarios(BASE_LINKS))
def test_config_parser_never_crashes_on_mutated_link_faults(d):
    _parses_or_names_the_field(d)


LINKS = st.one_of(st.sampled_from(["plant_to_controller", "controller_to_actuator_1",
                                   "controller_to_actuator_2", "controller_to_actuator_3",
                                   "controller_to_actuator_0", ""]), st.text(max_size=8),
                  st.integers(), st.none())


@SETTINGS
@given(st.lists(st.fixed_dictionaries({
    "link": LINKS, "time": NUMBERS, "duration": st.one_of(
        st.none(), NUMBERS), "drop": st.one_of(NUMBERS, st.booleans()),
    "delay": st.one_of(NUMBERS, st.text(max_size=2))}), min_size=1, max_size=5),
    st.floats(min_value=0, max_value=10))
def test_link_requests_are_accepted_or_refused_with_the_reason(requests, now):
    from hyst_adaptive.core.links import LinkBook, LinkError, LinkFault
    book = LinkBook(2)
    for args in requests:
        before = list(book.faults)
        try:
            book.request(LinkFault(**args, source="service"), now)
        except LinkError as exc:
            assert str(exc).strip() and ":" in str(exc), repr(exc)
            assert book.faults == before                    # a refusal changes nothing
        else:
            f = book.faults[-1]
            assert f.time >= now and 0 <= f.drop <= 1 and f.delay >= 0


@SETTINGS
@given(st.one_of(st.none(), st.booleans(), st.integers(), st.floats(), st.text(max_size=5),
                 st.lists(st.integers(), max_size=2)))
def test_config_parser_rejects_non_mapping_sections(value):
    for section in ("plant", "controller", "actuators", "simulation", "faults",
                    "communication"):
        d = copy.deepcopy(BASE)
        d[section] = value
        try:
            Scenario.from_dict(d)
        except (ConfigError, FaultError) as exc:
            assert _names_a_field(str(exc)), repr(exc)


ACTUATORS = st.one_of(st.integers(min_value=-2, max_value=5), st.integers(), st.booleans(),
                      st.floats(), st.text(max_size=3), st.none())
FAULT_NUMBERS = st.one_of(NUMBERS, st.booleans(), st.text(max_size=3), st.none(),
                          st.sampled_from([0.0, 0.5, 1.0, 4.5, -0.0, 1e-300]))
SOURCES = st.one_of(st.sampled_from(["schedule", "service"]), st.text(max_size=8), st.none(),
                    st.integers())
RULE_WORDS = ("actuator", "time", "rho", "u_stuck", "source", "Remark 2", "Assumption 1",
              "eq. 4")


@st.composite
def fault_args(draw):
    return dict(actuator=draw(ACTUATORS), time=draw(FAULT_NUMBERS), rho=draw(FAULT_NUMBERS),
                u_stuck=draw(FAULT_NUMBERS), source=draw(SOURCES))


@SETTINGS
@given(st.integers(min_value=1, max_value=4), st.lists(fault_args(), min_size=1, max_size=5),
       st.one_of(st.none(), st.floats(allow_nan=True, allow_infinity=True)))
def test_fault_requests_are_accepted_or_refused_with_the_rule(m, requests, now):
    plan = FaultPlan(m, 0.001)
    for args in requests:
        try:
            fault = Fault(**args)
        except FaultError as exc:
            msg = str(exc)
            assert _names_a_field(msg) and any(w in msg for w in RULE_WORDS), repr(exc)
            continue
        before = list(plan.in_force)
        try:
            got = plan.request(fault, now=now).fault
        except FaultError as exc:
            msg = str(exc)
            assert _names_a_field(msg) and any(w in msg for w in RULE_WORDS), repr(exc)
            assert plan.in_force == before                      # a refusal changes nothing
            continue
        assert plan.in_force == before + [got]
        assert 1 <= got.actuator <= m and 0.0 <= got.rho < 1.0 and got.rho * got.u_stuck == 0
        assert math.isfinite(got.time) and got.time >= 0
    totals = sum(f.total for f in plan.in_force)
    assert totals <= m - 1                                       # Assumption 1 always holds
    assert len({f.actuator for f in plan.in_force}) == len(plan.in_force)   # Remark 2
