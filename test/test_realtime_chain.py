"""The realtime chain's semantics, deterministically (issue 12): outputs applied from their
arrival, the twin's timing, the predictor, deadline accounting; and one short realtime run in
process that checks what is carried end to end (stamps, the reference at the state's time).
"""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from hyst_adaptive.core.config import Scenario, load_scenario
from hyst_adaptive.core.delay import LoopDelay, StatePredictor, layer_factor
from hyst_adaptive.core.plant import StrictFeedbackPlant
from hyst_adaptive.core.simulator import simulate
from hyst_adaptive.core.timing import LoopTiming
from stack_support import CONFIG, ctx  # noqa: F401  (the private-Context fixture)


@pytest.fixture(scope="module")
def scenario():
    return load_scenario(CONFIG)


# ----------------------------------------------------------------------------- the plant
def test_outputs_are_applied_from_their_arrival(scenario):
    """advance() integrates each segment between arrivals with the outputs then in force:
    against scipy with the same piecewise input (rtol 1e-10: RK4 with 50 us steps is ~1e-13)."""
    plant = StrictFeedbackPlant(scenario.plant)
    u0 = [0.5, -0.2]
    changes = [(0.0013, 0, 1.5), (0.0021, 1, 2.0), (0.0021, 0, -1.0), (0.0047, 1, 0.0)]

    def u_at(t):
        u = list(u0)
        for tc, i, v in changes:
            if t >= tc:
                u[i] = v
        return u
    # scipy from breakpoint to breakpoint (the input is discontinuous there)
    edges = [0.0, 0.0013, 0.0021, 0.0047, 0.006]
    x = [0.4]
    for a, b in zip(edges[:-1], edges[1:]):
        u = u_at(a)
        sol = solve_ivp(lambda t, y: plant.f(t, y, u), (a, b), x, rtol=1e-12, atol=1e-14)
        x = sol.y[:, -1]
    got, u_end = plant.advance(0.0, 0.006, [0.4], u0, changes, max_step=5e-5)
    np.testing.assert_allclose(got, x, rtol=1e-10, atol=1e-13)
    assert u_end == [-1.0, 0.0]
    # no change: exactly the held-input step of the lockstep discretization
    assert plant.advance(0.0, 0.001, [0.4], u0)[0] == plant.step(0.0, [0.4], u0, 0.001, 1)


# ----------------------------------------------------------------------------- the twin
def test_zero_loop_delay_is_the_lockstep_discretization(scenario):
    sc = scenario.replace(duration=1.0)
    a, b = simulate(sc), simulate(sc, timing=LoopTiming.constant(0.0))
    np.testing.assert_array_equal(a.z, b.z)
    np.testing.assert_array_equal(a.uc, b.uc)


def test_recorded_timing_replays_like_the_constant_one(scenario):
    """The same ticks and delays given as a 'recording' give the same run as the constant
    timing they describe (the twin reads no more than the timing)."""
    sc = scenario.replace(duration=1.0)
    dt, d = sc.simulation.dt, 0.0004
    n = sc.simulation.steps + 1
    ticks = np.arange(n) * dt
    rec = simulate(sc, timing=LoopTiming.recorded(ticks, np.full((n, sc.m), d)))
    const = simulate(sc, timing=LoopTiming.constant(d))
    np.testing.assert_allclose(rec.z, const.z, rtol=0, atol=1e-12)
    np.testing.assert_allclose(rec.uc, const.uc, rtol=0, atol=1e-12)


def test_a_lost_output_is_never_applied(scenario):
    """NaN delay: the plant keeps the output it had; the run differs from the full one only
    from that sample on."""
    sc = scenario.replace(duration=0.2)
    n = sc.simulation.steps + 1
    ticks = np.arange(n) * sc.simulation.dt
    delays = np.full((n, sc.m), 0.0003)
    full = simulate(sc, timing=LoopTiming.recorded(ticks, delays))
    delays[100, 0] = np.nan
    lost = simulate(sc, timing=LoopTiming.recorded(ticks, delays))
    np.testing.assert_array_equal(lost.x[:101], full.x[:101])    # x_100 is sampled before it
    assert not np.array_equal(lost.x[101], full.x[101])


@pytest.mark.parametrize("bad, match", [
    (dict(delay=-1e-3), "loop delay"),
    (dict(ticks=[0.0, 0.0, 0.1], delays=[[0.0]] * 3), "increasing"),
    (dict(ticks=[0.0, 0.1], delays=[[0.0]] * 3), "delays must be"),
    (dict(ticks=[0.0, 0.1], delays=[[-1.0], [0.0]]), "negative"),
])
def test_loop_timing_refuses_what_cannot_be(bad, match):
    with pytest.raises(ValueError, match=match):
        LoopTiming(**bad)


def test_twin_refuses_a_degraded_state_link(scenario, tmp_path):
    from hyst_adaptive.cli import main
    d = scenario.to_dict()
    d["communication"]["faults"] = [{"link": "plant_to_controller", "time": 1.0, "drop": 0.5}]
    with pytest.raises(ValueError, match="communication.faults"):
        simulate(Scenario.from_dict(d), timing=LoopTiming.constant(0.001))
    assert main(["simulate", str(CONFIG), "--loop-delay", "-1", "--quiet"]) == 2


# ----------------------------------------------------------------------------- the predictor
def _linear_scenario(theta: float) -> Scenario:
    """x' = theta x + b beta u: the predictor's model is exact when theta_hat = theta and the
    input term is alpha (sum b_i beta_i u_i = alpha, eq. 31)."""
    d = load_scenario(CONFIG).to_dict()
    d["plant"].update(phi=[["x1"]], theta=[theta], phi0="0")
    return Scenario.from_dict(d)


def test_predictor_is_exact_on_a_linear_plant():
    theta, dt = -3.0, 0.001
    sc = _linear_scenario(theta)
    p = StatePredictor(sc)
    # alpha of the samples at 0, 1, 2 ms and a 1.5 ms delay: over [2 ms, 3.5 ms] the input in
    # force is alpha(0) until the 1 ms sample's output lands at 2.5 ms, then alpha(1 ms) (the
    # 2 ms sample's lands only at 3.5 ms)
    for t, a in ((0.0, 4.0), (0.001, -2.0), (0.002, 7.0)):
        p.record(t, a)
    x0, t0, d = 0.3, 0.002, 0.0015

    def flow(x, a, h):               # x' = theta x + a, exactly
        return math.exp(theta * h) * x + a * (math.exp(theta * h) - 1) / theta
    want = flow(flow(x0, 4.0, 0.0005), -2.0, 0.001)
    got = p.predict([x0], t0, d, [theta])
    np.testing.assert_allclose(got, [want], rtol=1e-9)   # RK4, 4 steps a period: ~1e-13
    assert p.predict([x0], t0, 0.0, [theta]) == [x0]      # no delay, no prediction


def test_loop_delay_estimate_and_layer():
    est = LoopDelay(2)
    for k in range(200):
        est.observe(0, k * 1e-3, k * 1e-3 + 0.0004)     # actuator 1: 0.4 ms
        est.observe(1, k * 1e-3, k * 1e-3 + 0.0009)     # actuator 2: 0.9 ms
        est.observe(1, k * 1e-3, k * 1e-3 + 0.5)       # the same sample again: ignored
    np.testing.assert_allclose(est.per_actuator, [0.0004, 0.0009], rtol=1e-4)
    assert est.delay == est.per_actuator[1]
    # epsilon = max(eps0, d / 0.07 s) without the predictor, d / 0.15 s with it
    assert layer_factor(0.0014, 0.02) == 1.0
    assert layer_factor(0.0028, 0.02) == pytest.approx(2.0)
    assert layer_factor(0.006, 0.02, predictor=True) == pytest.approx(2.0)
    assert layer_factor(0.0028, 0.04) == 1.0           # a wider layer covers more delay


@pytest.mark.parametrize("delays, factors", [
    # the layer follows a growing delay in proportion (steps of at least 10 %)
    ([0.0014, 0.0028, 0.0029, 0.0042], [1, 2, 2, 3]),
    # a delay that wanders back a little does not move it (less than a quarter)
    ([0.0042, 0.0035, 0.0040, 0.0033], [3, 3, 3, 3]),
    # it narrows once the delay asks for a quarter less, to what a third more would ask
    ([0.0042, 0.0028, 0.0021, 0.0007], [3, 3, 2, 1]),
])
def test_the_boundary_layer_does_not_flip_with_a_wandering_delay(scenario, delays, factors):
    from hyst_adaptive.core.delay import DelayCompensation
    assert not scenario.controller.delay.predictor        # the default
    seen = []
    comp = DelayCompensation(scenario, _Layered(), None,
                             on_layer=lambda eps, d: seen.append(eps))
    got = []
    for d in delays:
        comp._layer(d)
        got.append(comp.factor)
    np.testing.assert_allclose(got, factors, rtol=1e-12)
    # the controller is told only on a change, with the scenario's epsilon times the factor
    changes = [f for i, f in enumerate(got) if f != ([1.0] + got)[i]]
    np.testing.assert_allclose(seen, [0.02 * f for f in changes], rtol=1e-12)


class _Layered:
    """The controller's side of the boundary layer (set_epsilon), nothing else."""

    def set_epsilon(self, eps):
        self.epsilon = eps


def test_the_layer_is_sized_for_the_jitter_not_the_mean():
    """LoopDelay.upper = mean + 4 mean deviations: a constant delay is itself; a delay that
    alternates 0.5 / 1.5 ms (mean 1 ms, deviation 0.5 ms) asks for 3 ms."""
    steady, jittery = LoopDelay(1), LoopDelay(1)
    for k in range(5000):
        steady.observe(0, k * 1e-3, k * 1e-3 + 0.001)
        jittery.observe(0, k * 1e-3, k * 1e-3 + (0.0005 if k % 2 else 0.0015))
    np.testing.assert_allclose(steady.upper, 0.001, rtol=1e-9)
    np.testing.assert_allclose(jittery.delay, 0.001, rtol=0.05)
    np.testing.assert_allclose(jittery.upper, 0.003, rtol=0.05)


def test_late_outputs_are_seen_per_tick():
    est = LoopDelay(2)
    # tick at t: both outputs of the previous tick's state arrived -> on time
    assert est.tick(0.000) is False                       # the first tick has no previous one
    est.observe(0, 0.000, 0.0004)
    est.observe(1, 0.000, 0.0009)
    assert est.tick(0.001) is False
    est.observe(0, 0.001, 0.0014)                        # actuator 2's output of 1 ms is late
    assert est.tick(0.002) is True
    est.observe(1, 0.001, 0.0021)                        # it comes, but 2 ms's output too
    est.observe(0, 0.002, 0.0024)
    est.observe(1, 0.002, 0.0026)
    assert est.tick(0.003) is False
    assert est.late_ticks == 1
    est.observe(0, -1.0, -1.0)                           # an old report changes nothing
    assert est.in_force == [0.002, 0.002]


@pytest.mark.parametrize("freeze", [False, True])
def test_freeze_when_late_stops_adaptation_only(scenario, freeze):
    # every output arrives 1.5 samples after its state: always late for the next tick
    ctrl = scenario.controller.to_dict()
    ctrl["delay"] = {"predictor": False, "widen_layer": False, "freeze_when_late": freeze}
    sc = scenario.replace(duration=0.3, controller=ctrl)
    res = simulate(sc, timing=LoopTiming.constant(1.5 * sc.simulation.dt))
    est = res.estimates
    moved = np.abs(est[-1] - est[1]).max()
    if freeze:
        # the first sample adapts (no tick before it to be late for); none after it
        np.testing.assert_array_equal(est[1:], np.repeat(est[1:2], len(est) - 1, axis=0))
    else:
        assert moved > 1e-6
    assert np.all(np.isfinite(res.uc))                   # the law acts either way


# ----------------------------------------------------------------------------- deadlines
def _scripted_recording(path, scenario, ticks, outputs):
    """A recording with /plant/state at ``ticks`` and /plant/inputs as the plant reports:
    ``outputs[i]`` = [(sample t, arrival t)] of actuator i."""
    from hyst_adaptive.core.timebase import time_ns
    from hyst_adaptive.record import (JOINT_STATE, TOPIC_PLANT_INPUTS, TOPIC_STATE,
                                      JointStateEncoder, RecordingWriter, plant_input_names,
                                      read_recording)
    w = RecordingWriter(path, scenario.to_dict(), "test", extra={"mode": "realtime"})
    enc_x = JointStateEncoder(["x1"])
    enc_in = JointStateEncoder(plant_input_names(scenario.m))
    in_force = [-1.0] * (2 * scenario.m)
    for t in ticks:
        for i, outs in enumerate(outputs):
            for s, a in outs:
                if a <= t:
                    in_force[2 * i:2 * i + 2] = (s, a)
        ns = time_ns(t)
        w.write_raw(TOPIC_STATE, JOINT_STATE, enc_x.encode(ns, [0.0]), ns)
        w.write_raw(TOPIC_PLANT_INPUTS, JOINT_STATE, enc_in.encode(ns, in_force), ns)
    w.close({"complete": "true"})
    return read_recording(path)


def test_deadlines_are_classified_per_tick(scenario, tmp_path):
    from hyst_adaptive.analysis.deadlines import deadline_report, loop_timing
    ticks = [0.0, 0.001, 0.002, 0.003, 0.004, 0.005]
    outputs = [
        # actuator 1: in time, in time, late (after the next tick), never, in time
        [(0.0, 0.0004), (0.001, 0.0015), (0.002, 0.0032), (0.004, 0.0042)],
        # actuator 2: every output 0.2 ms after its sample
        [(t, t + 0.0002) for t in ticks[:-1]],
    ]
    rec = _scripted_recording(tmp_path / "deadlines.mcap", scenario, ticks, outputs)
    r = deadline_report(rec)
    a1, a2 = r["actuators"]["actuator_1"], r["actuators"]["actuator_2"]
    assert (a1["late"], a1["never"]) == (1, 1)              # sample 0.002 late, 0.003 never
    np.testing.assert_allclose([a1["in_time_share"], a1["late_share"], a1["never_share"]],
                               [0.6, 0.2, 0.2])
    np.testing.assert_allclose(a1["lateness_s"]["max"], 0.0002, atol=1e-12)   # 3.2 - 3.0 ms
    np.testing.assert_allclose(a1["loop_delay_s"]["max"], 0.0012, atol=1e-12)
    assert a2["in_time_share"] == 1.0 and a2["never"] == 0
    np.testing.assert_allclose(a2["loop_delay_s"]["p50"], 0.0002, atol=1e-12)
    timing = loop_timing(rec)
    np.testing.assert_allclose(timing.delays[:5, 0], [0.0004, 0.0005, 0.0012, np.nan, 0.0002],
                               atol=1e-12)
    assert np.isnan(timing.delays[5, 0])                    # the last tick: never answered


# ----------------------------------------------------------------------------- one real run
@pytest.mark.timeout(120)
def test_realtime_run_carries_the_state_stamp_end_to_end(ctx, tmp_path):
    """A short realtime run in process (the stack composed on a private Context): every
    command, estimate, reference and output is stamped with a state's sampling time, the
    reference is y_r at that time, and /plant/inputs says which sample each applied output
    answered and when it came."""
    pytest.importorskip("rclpy")
    from hyst_adaptive.analysis.deadlines import deadline_report
    from hyst_adaptive.core.reference import Reference
    from hyst_adaptive.record import read_recording
    from hyst_adaptive.stack.launcher import build_composed
    from stack_support import spin_composed, tolerant_realtime_config
    cfg = tolerant_realtime_config(tmp_path)
    sc = load_scenario(cfg).replace(duration=0.6, dt=0.005)
    out = tmp_path / "rt.mcap"
    common = {"scenario": str(cfg), "mode": "realtime", "executor": "events",
              "dt": 0.005, "duration": 0.6, "startup_timeout": 20.0, "stamps": "ros"}
    nodes = build_composed(sc, cfg, out, common, {}, ctx)
    assert spin_composed(ctx, nodes, timeout=60.0)
    rec = read_recording(out)
    assert rec.time_origin_ns > 1_000_000_000 * 1_000_000_000     # ROS time: a real date
    states = set(rec["/plant/state"].stamp_ns)
    for topic in ("/controller/command", "/controller/estimates", "/reference",
                  "/controller/tracking_error", "/actuator_1/output", "/actuator_2/output"):
        stamps = set(rec[topic].stamp_ns)
        assert stamps <= states, topic                       # a state's stamp, never a tick's
        assert len(stamps) > 0.3 * len(states), topic
    ref = Reference(sc.reference_expr, sc.n)
    r = rec["/reference"]
    want = np.array([ref(t) for t in r.t])
    np.testing.assert_allclose(r.values, want, rtol=0, atol=1e-12)   # y_r at the state's t
    inputs = rec["/plant/inputs"]
    outs = {i: set(np.round(rec[f"/actuator_{i}/output"].t, 9)) for i in (1, 2)}
    for i in (1, 2):
        sample = inputs.column(f"sample_{i}")
        arrival = inputs.column(f"arrival_{i}")
        seen = sample >= 0
        assert seen.sum() > 0.5 * sample.size
        assert set(np.round(sample[seen], 9)) <= outs[i]     # an output that was published
        assert np.all(arrival[seen] >= sample[seen])           # after its state was sampled
        assert np.all(arrival[seen] <= inputs.t[seen] + 1e-9)  # and before the tick reporting it
    dl = deadline_report(rec)
    assert dl["available"] and dl["loop_delay_s"]["p50"] > 0


def test_the_launcher_prints_what_the_realtime_controller_derived():
    """One scenario file for both modes: the realtime summary says what the controller derived
    from its measured loop delay (its last /diagnostics report)."""
    from hyst_adaptive.core.config import load_scenario
    from hyst_adaptive.stack.launcher import realtime_law_line
    sc = load_scenario(Path(__file__).resolve().parents[1] / "config" / "paper_stuck.yaml")
    line = realtime_law_line(sc, {"epsilon": "0.04", "loop_delay_ms": "2.500", "late_ticks": 7})
    assert line.startswith("measured loop delay 2.5 ms; boundary layer epsilon 0.04 (the "
                           "scenario's 0.02, widened for the loop delay")
    assert "predictor off; late ticks 7" in line           # the default
    assert "(the scenario's)" in realtime_law_line(sc, {"epsilon": "0.02", "loop_delay_ms": "0.4"})
    assert realtime_law_line(sc, None) == realtime_law_line(sc, {"state": "running"}) == ""
