"""Closed-loop simulation, the MCAP recording it writes, and the ``simulate`` CLI."""
import json
from pathlib import Path

import numpy as np
import pytest
import yaml

from hyst_adaptive.cli import app as cli
from hyst_adaptive.core.config import Scenario, load_scenario
from hyst_adaptive.core.hysteresis import BacklashHysteresis
from hyst_adaptive.record import (TOPIC_CLOCK, TOPIC_COMMAND, TOPIC_ESTIMATES,
                                     TOPIC_FAULT_EVENTS, TOPIC_REFERENCE, TOPIC_STATE,
                                     TOPIC_TRACKING_ERROR, actuator_topic, read_recording,
                                     signal_names, write_simulation)
from hyst_adaptive.core.simulator import DIVERGENCE_LIMIT, ClosedLoop, simulate
from hyst_adaptive.core.timebase import step_time
from hyst_adaptive.analysis.run import RunData
from hyst_adaptive.analysis.summary import summarize

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "config" / "paper_stuck.yaml"
DURATION = 3.0


@pytest.fixture(scope="module")
def paper_run():
    sc = load_scenario(PAPER).replace(duration=DURATION)
    return sc, simulate(sc)


@pytest.fixture(scope="module")
def recording(paper_run, tmp_path_factory):
    sc, res = paper_run
    path = tmp_path_factory.mktemp("rec") / "paper_stuck.mcap"
    write_simulation(res, path)
    return path, read_recording(path)


# ----------------------------------------------------------------------------- the paper run
def test_paper_stuck_is_bounded_and_tracks(paper_run):
    sc, res = paper_run
    N = sc.simulation.steps
    assert res.diverged_at is None
    assert res.samples == N + 1
    np.testing.assert_allclose(res.t, [step_time(k, sc.simulation.dt) for k in range(N + 1)],
                               rtol=0, atol=0)
    for arr in (res.x, res.z, res.uc, res.u, res.v, res.estimates, res.alpha):
        assert np.all(np.isfinite(arr))
    assert res.x[0, 0] == 0.5 and abs(res.z[0, 0] - 0.5) < 1e-15    # z(0) = 0.5 (Section IV)
    np.testing.assert_allclose(res.z[:, 0], res.x[:, 0] - np.sin(res.t), rtol=0, atol=1e-12)
    assert np.max(np.abs(res.z)) <= 0.5 + 1e-12                     # never worse than z(0)
    # tracks before the failure at 2 s, and again 0.5 s after it (Figs. 1 and 4)
    before = (res.t >= 0.5) & (res.t < 2.0)
    after = res.t >= 2.5
    assert np.max(np.abs(res.z[before])) < 0.05
    assert np.max(np.abs(res.z[after])) < 0.05
    assert np.max(np.abs(res.z[res.t >= 2.0])) > np.max(np.abs(res.z[before]))   # a visible kick
    assert np.max(np.abs(res.uc)) < 100
    lo, hi = sc.controller.b_bounds
    assert np.all((res.estimates[:, -1] >= lo) & (res.estimates[:, -1] <= hi))


def test_stuck_actuator_outputs_exactly_the_stuck_value(paper_run):
    sc, res = paper_run
    fault = sc.faults[0]
    assert (fault.actuator, fault.u_stuck) == (2, 4.5)
    assert len(res.events) == 1
    ev = res.events[0]
    k = ev["step"]
    assert ev["t"] == res.t[k] and k == round(fault.time / sc.simulation.dt)
    assert (ev["actuator"], ev["kind"], ev["u_stuck"], ev["rho"]) == (2, "stuck", 4.5, 0.0)
    i = fault.actuator - 1
    assert np.all(res.u[k:, i] == 4.5)                          # exactly, from the fault step on
    np.testing.assert_array_equal(res.u[:k, i], res.v[:k, i])   # normal before
    np.testing.assert_array_equal(res.u[:, 0], res.v[:, 0])     # actuator 1 never fails
    # the hysteresis of the stuck actuator keeps following its command (eq. 2, from its start)
    for j, a in enumerate(sc.actuators):
        h = BacklashHysteresis(a.alpha, a.c, a.B1, a.uc0, a.v0)
        v = np.array([h.step(uc) for uc in res.uc[:, j]])
        np.testing.assert_allclose(res.v[:, j], v, rtol=1e-15, atol=0)
    assert np.ptp(res.v[k:, i]) > 0.1                           # ... and moves


def test_simulation_is_deterministic(paper_run):
    sc, res = paper_run
    again = simulate(sc.replace(duration=1.0))
    n = again.samples
    for name in ("x", "z", "uc", "u", "v", "estimates", "alpha"):
        np.testing.assert_array_equal(getattr(again, name), getattr(res, name)[:n])


# ----------------------------------------------------------------------------- the recording
def test_recording_decodes_to_the_same_arrays(paper_run, recording):
    sc, res = paper_run
    _, rec = recording
    names = signal_names(sc.n, sc.m, sc.p)
    expect = {TOPIC_REFERENCE: res.r, TOPIC_STATE: res.x, TOPIC_TRACKING_ERROR: res.z,
              TOPIC_COMMAND: res.uc, TOPIC_ESTIMATES: res.estimates}
    for i in range(sc.m):
        expect[actuator_topic(i + 1)] = np.stack([res.u[:, i], res.v[:, i]], axis=1)
    for topic, arr in expect.items():
        td = rec[topic]
        assert td.names == names[topic]
        np.testing.assert_allclose(td.values, arr, rtol=0, atol=0)
        np.testing.assert_allclose(td.t, res.t, rtol=0, atol=1e-9)      # ns stamps
        np.testing.assert_array_equal(td.log_ns, np.round(res.t * 1e9).astype(np.int64))
    np.testing.assert_allclose(rec[TOPIC_CLOCK].t, res.t, rtol=0, atol=1e-9)
    assert rec.end["complete"] == "true"
    assert [(e["actuator"], e["kind"], e["u_stuck"], e["step"]) for e in rec.events] == \
        [(2, "stuck", 4.5, res.events[0]["step"])]


def test_recording_metadata_holds_the_resolved_scenario(paper_run, recording):
    sc, _ = paper_run
    _, rec = recording
    assert rec.metadata["format_version"] == "2"
    assert rec.metadata["source"] == "simulate"
    d = json.loads(rec.metadata["scenario"])
    assert d == rec.scenario_dict == json.loads(json.dumps(sc.to_dict()))
    again = Scenario.from_dict(d)
    assert again.to_dict() == sc.to_dict()
    assert float(rec.metadata["dt"]) == sc.simulation.dt


def test_recording_opens_with_an_independent_reader(paper_run, recording):
    from mcap_ros2.reader import read_ros2_messages
    sc, res = paper_run
    path, _ = recording
    counts, state, events, act2 = {}, {}, [], {}
    for msg in read_ros2_messages(str(path)):
        topic = msg.channel.topic
        counts[topic] = counts.get(topic, 0) + 1
        if topic == TOPIC_STATE:
            st = msg.ros_msg.header.stamp
            state[st.sec * 10 ** 9 + st.nanosec] = (list(msg.ros_msg.name),
                                                   list(msg.ros_msg.position))
            assert msg.log_time_ns == st.sec * 10 ** 9 + st.nanosec
        elif topic == TOPIC_FAULT_EVENTS:
            events.append(msg.ros_msg)
        elif topic == actuator_topic(2):
            st = msg.ros_msg.header.stamp
            act2[st.sec * 10 ** 9 + st.nanosec] = list(msg.ros_msg.position)
    N = res.samples
    want = {TOPIC_CLOCK: N, TOPIC_REFERENCE: N, TOPIC_STATE: N, TOPIC_TRACKING_ERROR: N,
            TOPIC_COMMAND: N, TOPIC_ESTIMATES: N, TOPIC_FAULT_EVENTS: 1,
            "/controller/adaptation": N}
    want.update({actuator_topic(i + 1): N for i in range(sc.m)})
    assert counts == want
    for k in (0, 1, N // 2, N - 1):
        ns = int(round(res.t[k] * 1e9))
        names, pos = state[ns]
        assert names == ["x1"]
        np.testing.assert_allclose(pos, res.x[k], rtol=0, atol=0)
    k_f = res.events[0]["step"]
    assert act2[int(round(res.t[k_f] * 1e9))][0] == 4.5
    assert act2[int(round(res.t[k_f - 1] * 1e9))][0] != 4.5
    (ev,) = events
    st = ev.status[0]
    kv = {x.key: x.value for x in st.values}
    assert st.name == "actuator_2" and st.level == 2
    assert float(kv["u_stuck"]) == 4.5 and kv["kind"] == "stuck" and int(kv["actuator"]) == 2


# ----------------------------------------------------------------------------- CLI
SUMMARY_KEYS = {"t_end", "samples", "complete", "bounded", "diverged_at", "rms_z1", "max_abs_z1",
                "rms_z1_last25", "max_abs_z1_last25", "tv_uc_per_s", "tv_uc_per_s_last25",
                "faults", "final_estimates", "wall_time_s", "steps_per_s"}


def test_cli_simulate_writes_recording_plots_and_json(tmp_path, capsys):
    out, plots, js = tmp_path / "run.mcap", tmp_path / "plots", tmp_path / "summary.json"
    rc = cli.main(["simulate", str(PAPER), "--duration", "2.5", "--out", str(out),
                   "--plots", str(plots), "--json", str(js), "--quiet"])
    captured = capsys.readouterr()
    assert rc == 0, captured.err
    assert "bounded        : yes" in captured.out
    summ = json.loads(js.read_text())
    assert SUMMARY_KEYS <= set(summ)
    assert summ["bounded"] is True and summ["complete"] is True and summ["diverged_at"] is None
    assert summ["t_end"] == pytest.approx(2.5)
    assert [(f["actuator"], f["kind"], f["value"]) for f in summ["faults"]] == [(2, "stuck", 4.5)]
    assert len(summ["tv_uc_per_s"]) == 2
    assert set(summ["final_estimates"]) == {"theta_hat_1", "kappa_hat_1", "kappa_hat_2_1",
                                            "kappa_hat_2_2", "D_hat", "b_hat"}
    for name in ("tracking_error.png", "commands.png", "outputs.png", "estimates.png"):
        f = plots / name
        assert f.stat().st_size > 1000 and f.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    rec = read_recording(out)
    assert rec[TOPIC_STATE].values.shape == (summ["samples"], 1)
    np.testing.assert_allclose(np.max(np.abs(rec[TOPIC_TRACKING_ERROR].values[:, 0])),
                               summ["max_abs_z1"], rtol=0, atol=0)


def test_cli_simulate_refuses_an_unwritable_out(tmp_path, capsys):
    rc = cli.main(["simulate", str(PAPER), "--duration", "0.1", "--quiet",
                   "--out", str(tmp_path / "no" / "such" / "dir" / "x.mcap")])
    assert rc == 2
    assert "hyst-adaptive: error: --out: directory" in capsys.readouterr().err


# ----------------------------------------------------------------------------- divergence
def _paper_dict(**controller):
    d = yaml.safe_load(PAPER.read_text())
    d["controller"].update(controller)
    return d


@pytest.mark.parametrize("changes, dt", [
    (dict(K=[1e4], sign={"mode": "sign", "epsilon": 0.02}), 0.01),      # huge gain
    (dict(K=[1.0], sign={"mode": "sign", "epsilon": 0.02},
          robust={"dead_zone": 0.0, "sigma": 0.0, "kappa_max": None}), 0.05),   # sign, large dt
    (dict(K=[200.0], sign={"mode": "tanh", "epsilon": 0.02}), 0.02),
])
def test_divergence_is_reported_not_raised(changes, dt):
    d = _paper_dict(**changes)
    d["simulation"] = {"dt": dt, "duration": 5.0}
    sc = Scenario.from_dict(d)
    res = simulate(sc)
    assert res.diverged_at is not None and 0.0 <= res.diverged_at < 5.0
    assert res.samples < sc.simulation.steps + 1
    assert res.t[-1] == pytest.approx(res.diverged_at)       # the run stops at that sample
    # every sample before it was bounded; the last one either is not, or the plant blew up
    # integrating from it (math range error), which also counts as divergence
    for arr in (res.x[:-1], res.uc[:-1], res.estimates[:-1]):
        assert np.all(np.abs(arr) < DIVERGENCE_LIMIT)
    assert np.max(np.abs(res.x)) > 10 * np.max(np.abs(res.x[0])) or \
        np.max(np.abs(res.uc)) > 1e3                          # it really was running away
    summ = summarize(RunData.from_simulation(res))
    assert summ["bounded"] is False and summ["complete"] is False
    assert summ["diverged_at"] == res.diverged_at


def test_divergence_inside_the_control_law_is_reported(tmp_path):
    """A state where the law itself overflows (exp(-x1) squared in dalpha_1/dx1 at x1 = -400,
    finite for the plant) must stop the run with diverged_at, not raise."""
    act = {"alpha": 1.0, "c": 3.1635, "B1": 0.345}
    sc = Scenario.from_dict({
        "plant": {"n": 2, "phi": [["(1 - exp(-x1)) / (1 + exp(-x1))"], ["0"]],
                  "beta": ["1", "1"], "theta": [1.0], "b": [1.0, 1.0], "x0": [-400.0, 0.0]},
        "actuators": [act, act],
        "controller": {"K": [1.0, 1.0], "b_min": [0.5, 0.5], "b_max": [1.5, 1.5]},
        "simulation": {"dt": 0.001, "duration": 0.01}})
    res = simulate(sc)
    assert res.diverged_at == 0.0
    assert res.samples == 1 and res.x[0, 0] == -400.0
    assert np.all(np.isnan(res.uc[-1]))                     # no command could be computed
    summ = summarize(RunData.from_simulation(res))
    assert summ["bounded"] is False and summ["diverged_at"] == 0.0
    path = tmp_path / "overflow.mcap"
    write_simulation(res, path)
    assert read_recording(path).end["complete"] == "diverged"


def test_cli_reports_divergence_with_exit_code_3(tmp_path, capsys):
    d = _paper_dict(K=[1e4], sign={"mode": "sign", "epsilon": 0.02})
    d["simulation"] = {"dt": 0.01, "duration": 2.0}
    p = tmp_path / "div.yaml"
    p.write_text(yaml.safe_dump(d))
    js = tmp_path / "s.json"
    out = tmp_path / "div.mcap"
    rc = cli.main(["simulate", str(p), "--quiet", "--json", str(js), "--out", str(out)])
    captured = capsys.readouterr()
    assert rc == 3
    assert "DIVERGED at t =" in captured.out
    summ = json.loads(js.read_text())
    assert summ["bounded"] is False and summ["diverged_at"] is not None
    rec = read_recording(out)
    assert rec.end["complete"] == "diverged"
    assert float(rec.end["diverged_at"]) == summ["diverged_at"]


# ----------------------------------------------------------------------------- bookkeeping
def test_progress_is_called_every_1024_samples_and_at_the_end(paper_run):
    """With progress_every = 0 every 1024th sample is reported, then (last, N); the run itself is
    the same as without progress reports."""
    sc, res = paper_run
    calls = []
    again = simulate(sc, progress=lambda k, n: calls.append((k, n)), progress_every=0.0)
    N = sc.simulation.steps
    assert calls == [(0, N), (1024, N), (2048, N), (N, N)]
    np.testing.assert_array_equal(again.x, res.x)
    np.testing.assert_array_equal(again.estimates, res.estimates)
    # reports at most every progress_every seconds: with 1e9 s only the final one
    calls.clear()
    simulate(sc.replace(duration=2.1), progress=lambda k, n: calls.append((k, n)),
             progress_every=1e9)
    assert calls == [(2100, 2100)]


def test_wall_time_is_the_time_of_the_loop():
    import time
    sc = load_scenario(PAPER).replace(duration=0.2)
    t0 = time.perf_counter()
    res = simulate(sc)
    assert 0.0 < res.wall_time <= time.perf_counter() - t0


def test_closed_loop_parts():
    sc = load_scenario(PAPER).replace(duration=0.2, substeps=3)
    loop = ClosedLoop(sc)
    assert (loop.dt, loop.substeps) == (0.001, 3)
    assert loop.x.dtype == np.float64 and list(loop.x) == [0.5]
    assert [a.index for a in loop.actuators] == [1, 2]
    assert loop.faults.in_force == list(sc.faults) and loop.controller.scenario is sc


class _Estimates:
    def __init__(self, est):
        self._est = est

    def estimates(self):
        return self._est


@pytest.mark.parametrize("x, uc, est, bounded", [
    ([0.5], [1.0, -2.0], [0.0, 1.0], True),
    ([DIVERGENCE_LIMIT * 0.999], [1.0, -2.0], [0.0, 1.0], True),
    ([2e6], [1.0, -2.0], [0.0, 1.0], False),                     # the state alone
    ([0.5], [1.0, -2e6], [0.0, 1.0], False),                     # a command alone
    ([0.5], [1.0, -2.0], [0.0, 2e6], False),                     # an estimate alone
    ([-DIVERGENCE_LIMIT], [1.0, -2.0], [0.0, 1.0], False),       # the limit itself is out
    ([0.5], [DIVERGENCE_LIMIT, -2.0], [0.0, 1.0], False),
    ([0.5], [1.0, -2.0], [0.0, -DIVERGENCE_LIMIT], False),
    ([float("nan")], [1.0, -2.0], [0.0, 1.0], False),
    ([0.5], [1.0, float("inf")], [0.0, 1.0], False),
])
def test_the_divergence_rule(x, uc, est, bounded):
    """simulate stops when any of x, u_c or the estimates is non-finite or reaches
    DIVERGENCE_LIMIT in magnitude (each part on its own)."""
    from hyst_adaptive.core.simulator import _bounded
    assert _bounded(x, uc, _Estimates(est)) is bounded


def test_projection_flag_is_recorded_per_sample():
    """b_max = 0.78 (b_hat's interval [0.25, 0.6084]): b_hat reaches the bound; the flag of sample
    k is the controller's in that sample's update, which shows in the estimates of sample k + 1
    (they hold the values the law uses at each sample): set exactly where it was clipped."""
    d = _paper_dict(b_max=[0.78, 0.78])
    d["simulation"] = {"dt": 0.002, "duration": 2.0}
    res = simulate(Scenario.from_dict(d))
    b_hat = res.estimates[:, res.estimate_names.index("b_hat")]
    hi = 0.78 ** 2
    assert res.projection.dtype == bool and res.projection.sum() >= 10
    assert np.all(b_hat[1:][res.projection[:-1]] == hi)
    inside = (np.diff(b_hat) > 0) & (b_hat[1:] < hi)   # moved and stayed below the bound
    assert inside.sum() >= 10 and not np.any(res.projection[:-1][inside])


# ----------------------------------------------------------------------------- the timed twin
def _twin_scenario(duration=0.06, faults=({"actuator": 2, "time": 0.0325, "stuck": 4.5},)):
    """The paper plant with no dead zone and a fixed boundary layer (widen_layer off), so the
    law and the update laws have closed forms at n = 1."""
    d = _paper_dict(robust={"dead_zone": 0.0, "kappa_bounds": None, "theta_bounds": None,
                            "D_max": None},
                    delay={"predictor": False, "widen_layer": False, "freeze_when_late": False})
    d["faults"] = list(faults)
    d["simulation"] = {"dt": 0.001, "duration": duration}
    return Scenario.from_dict(d)


def _twin_timing(sc):
    """Jittered ticks with one 15 dt gap (the update's h is capped at 10 dt), per-actuator delays
    below and above dt (an output overtaken by the next one), and one lost output."""
    from hyst_adaptive.core.timing import LoopTiming
    dt = sc.simulation.dt
    K = sc.simulation.steps + 1
    ticks = np.arange(K) * dt + 1e-4 * np.sin(np.arange(K))
    ticks[40:] += 15 * dt
    delays = np.empty((K, sc.m))
    delays[:, 0] = 3e-4 + 2e-4 * np.cos(np.arange(K))
    delays[:, 1] = 6e-4
    delays[7, 1] = 2.5e-3          # arrives after the outputs of samples 8 and 9
    delays[20, 0] = np.nan         # never applied
    return ticks, delays, LoopTiming.recorded(ticks, delays)


def test_the_timed_twin_against_independent_references():
    """_simulate_timed (loop timing given): the plant sees each actuator output from its arrival
    t_k + d_ki (integrated here by scipy between every tick and arrival, rtol 1e-10, from the
    resting outputs v0 = 0); z, r at the tick; the law (23)/(27) at n = 1 written out; theta_hat,
    D_hat advanced by h = t_k - t_{k-1} (dt at k = 0, at most 10 dt) by forward Euler of (28);
    the stuck fault from the first tick >= t_f; one event for it, stamped with that tick."""
    from scipy.integrate import solve_ivp
    from hyst_adaptive.core.plant import StrictFeedbackPlant
    sc = _twin_scenario()
    ticks, delays, timing = _twin_timing(sc)
    res = simulate(sc, timing=timing)
    K = len(ticks)
    assert res.diverged_at is None and res.samples == K
    np.testing.assert_array_equal(res.t, ticks)
    # reference and tracking error at the tick (y_r = sin t, n = 1: z_1 = x_1 - y_r)
    np.testing.assert_allclose(res.r, np.c_[np.sin(ticks), np.cos(ticks)], rtol=0, atol=1e-15)
    np.testing.assert_allclose(res.z[:, 0], res.x[:, 0] - np.sin(ticks), rtol=0, atol=1e-15)
    # the law at each tick with the estimates before its update
    names = res.estimate_names
    th, k1, k21, k22, D, b = (res.estimates[:, names.index(nm)] for nm in
                              ("theta_hat_1", "kappa_hat_1", "kappa_hat_2_1", "kappa_hat_2_2",
                               "D_hat", "b_hat"))
    x = res.x[:, 0]
    z = res.z[:, 0]
    phi = np.tanh(x / 2)                             # (1 - e^-x) / (1 + e^-x)
    b1, b2 = 1.9 + 0.1 * np.sin(x), 2.0 + 0 * x
    beta = (b1 ** 2 + b2 ** 2) / 2
    alpha = (-z - th * phi + np.cos(ticks)
             - np.tanh(z / 0.02) * (D + b * beta + 8 + 0.38 * np.sin(x)))
    np.testing.assert_allclose(res.alpha, alpha, rtol=1e-12, atol=1e-12)
    ko = k1 * alpha + k21 * b1 + k22 * b2
    np.testing.assert_allclose(res.uc, np.c_[ko / b1, ko / b2], rtol=1e-12, atol=1e-12)
    # forward Euler of theta_hat' = Gamma phi z_1 and D_hat' = eta_d |z_1| over h
    h = np.minimum(np.diff(ticks, prepend=ticks[0] - 0.001), 0.01)
    assert h[40] == 0.01 and h[0] == 0.001
    np.testing.assert_allclose(np.diff(th), (h * 0.1 * phi * z)[:-1], rtol=1e-10, atol=1e-15)
    np.testing.assert_allclose(np.diff(D), (h * 0.1 * np.abs(z))[:-1], rtol=1e-10, atol=1e-15)
    # the fault: from the first tick >= 0.0325 on, actuator 2 outputs 4.5 (t_f is off the grid,
    # and no tick lies between it and the grid time 0.033 of its activation step)
    kf = int(np.argmax(ticks >= 0.0325))
    assert ticks[kf - 1] < 0.0325 and 0.033 <= ticks[kf]
    assert np.all(res.u[kf:, 1] == 4.5) and not np.any(res.u[:kf, 1] == 4.5)
    assert [(e["actuator"], e["kind"], e["t"], e["step"]) for e in res.events] == \
        [(2, "stuck", ticks[kf], kf)]
    np.testing.assert_allclose(x, _twin_plant_reference(sc, res, ticks, delays), rtol=1e-10,
                               atol=1e-12)


def _twin_plant_reference(sc, res, ticks, delays):
    """x at each tick from scipy (rtol 1e-12): each output u_k from t_k + d_k on (a lost one
    never; of two arriving at once the newer holds), the resting outputs 0 before the first."""
    from scipy.integrate import solve_ivp
    from hyst_adaptive.core.plant import StrictFeedbackPlant
    K = len(ticks)
    arrivals = sorted((ticks[k] + delays[k, i], k, i) for k in range(K) for i in range(sc.m)
                      if np.isfinite(delays[k, i]))
    plant = StrictFeedbackPlant(sc.plant)
    u = [0.0] * sc.m
    xs = list(sc.plant.x0)
    t = float(ticks[0])
    got = [xs[0]]
    j = 0
    for k in range(1, K):
        while True:
            nxt = arrivals[j][0] if j < len(arrivals) else np.inf
            end = min(nxt, ticks[k])
            if end > t:
                uu = list(u)
                xs = solve_ivp(lambda tt, y: plant.f(tt, y, uu), (t, end), xs, rtol=1e-12,
                               atol=1e-14).y[:, -1]
                t = end
            if nxt <= ticks[k]:
                _, ka, i = arrivals[j]
                u[i] = res.u[ka, i]
                j += 1
            else:
                break
        got.append(xs[0])
    return np.array(got)


def test_the_timed_twin_freezes_when_late_and_keeps_the_newest_output():
    """freeze_when_late: no adaptation at a tick where an actuator's output for the previous
    tick's state has not reached the plant (delay > t_k - t_{k-1}, or lost); an output arriving
    exactly at the tick is on time. Ticks and delays are binary fractions, so arrivals coincide
    exactly: of two outputs of one actuator arriving at once the newer holds. Faults accepted out
    of time order take effect in time order, at the first tick >= t_f, stamped with that tick."""
    sc = _twin_scenario(faults=({"actuator": 1, "time": 0.040, "rho": 0.5},
                                {"actuator": 2, "time": 0.025, "stuck": 4.5}))
    d = sc.to_dict()
    d["controller"]["delay"]["freeze_when_late"] = True
    sc = Scenario.from_dict(d)
    q = 2.0 ** -10
    K = 61
    ticks = np.arange(K) * q
    delays = np.empty((K, 2))
    delays[:, 0], delays[:, 1] = q / 4, q / 2
    delays[0, 0] = 2 * q            # sample 0 late at tick 1
    delays[5, 0] = q                # exactly at tick 6: on time
    delays[10, 1] = 1.5 * q         # late at tick 11
    delays[20, 0] = np.nan          # lost: late at tick 21
    for k in (30, 44, 52):          # sample k + 2 arrives with sample k, at t_{k+3}
        delays[k, 0], delays[k + 2, 0] = 3 * q, q
    from hyst_adaptive.core.timing import LoopTiming
    res = simulate(sc, timing=LoopTiming.recorded(ticks, delays))
    assert res.samples == K and res.diverged_at is None
    late = np.zeros(K, dtype=bool)
    late[1:] = ~np.all(delays[:-1] <= q, axis=1)         # NaN compares False: late
    assert list(np.nonzero(late)[0]) == [1, 11, 21, 31, 45, 53]
    assert res.adaptation["stale"].dtype == bool and res.projection.dtype == bool
    np.testing.assert_array_equal(res.adaptation["stale"], late)
    np.testing.assert_array_equal(res.adaptation["D_frozen"], late)
    moved = np.diff(res.estimates, axis=0).any(axis=1)
    np.testing.assert_array_equal(moved, ~late[:-1])
    assert [(e["actuator"], e["t"], e["step"]) for e in res.events] == \
        [(2, 26 * q, 26), (1, 41 * q, 41)]
    assert np.all(res.u[26:, 1] == 4.5) and not np.any(res.u[:26, 1] == 4.5)
    np.testing.assert_array_equal(res.u[41:, 0], 0.5 * res.v[41:, 0])
    np.testing.assert_array_equal(res.u[:41, 0], res.v[:41, 0])
    np.testing.assert_allclose(res.x[:, 0], _twin_plant_reference(sc, res, ticks, delays),
                               rtol=1e-10, atol=1e-12)


def test_the_timed_twin_reports_progress_and_divergence():
    """With a loop timing too: progress every 1024 samples and (last, K - 1); a run-away law
    stops at the sample where it left the bounds, reported in diverged_at."""
    from hyst_adaptive.core.timing import LoopTiming
    sc = _twin_scenario(duration=2.1, faults=())
    calls = []
    res = simulate(sc, timing=LoopTiming.constant(2e-4),
                   progress=lambda k, n: calls.append((k, n)), progress_every=0.0)
    assert calls == [(0, 2100), (1024, 2100), (2048, 2100), (2100, 2100)]
    assert res.diverged_at is None and res.samples == 2101
    calls.clear()
    simulate(sc.replace(duration=0.2), timing=LoopTiming.constant(2e-4),
             progress=lambda k, n: calls.append((k, n)), progress_every=1e9)
    assert calls == [(200, 200)]
    d = _paper_dict(K=[1e4], sign={"mode": "sign", "epsilon": 0.02})
    d["simulation"] = {"dt": 0.01, "duration": 5.0}
    bad = simulate(Scenario.from_dict(d), timing=LoopTiming.constant(1e-3))
    assert bad.diverged_at is not None and bad.samples < 501
    assert bad.t[-1] == bad.diverged_at
    for arr in (bad.x[:-1], bad.uc[:-1], bad.estimates[:-1]):
        assert np.all(np.abs(arr) < DIVERGENCE_LIMIT)
    assert not (np.all(np.abs(bad.x[-1]) < DIVERGENCE_LIMIT)
                and np.all(np.abs(bad.uc[-1]) < DIVERGENCE_LIMIT)
                and np.all(np.abs(bad.estimates[-1]) < DIVERGENCE_LIMIT))


@pytest.mark.parametrize("path", [PAPER, ROOT / "config" / "third_order.yaml"])
def test_result_bytes_is_what_simulate_allocates(path):
    """result_bytes(scenario) = the bytes of the result arrays of a complete run (t, x, r, z,
    u_c, u, v, the estimates, alpha as float64; the projection flag as bool)."""
    from hyst_adaptive.core.simulator import result_bytes
    sc = load_scenario(path).replace(duration=0.05)
    res = simulate(sc)
    assert res.samples == sc.simulation.steps + 1 and res.diverged_at is None
    arrays = (res.t, res.x, res.r, res.z, res.uc, res.u, res.v, res.estimates, res.alpha,
              res.projection)
    assert result_bytes(sc) == sum(a.nbytes for a in arrays)


def _blows_up_in(where):
    """n = 2 with x1 = -400: the law overflows (exp(-x1) squared in dalpha_1/dx1); n = 1 with
    eta = exp(50 x1) at x1 = 10: the law is finite, the plant's RK4 stages overflow."""
    act = {"alpha": 1.0, "c": 3.1635, "B1": 0.345}
    if where == "law":
        return Scenario.from_dict({
            "plant": {"n": 2, "phi": [["(1 - exp(-x1)) / (1 + exp(-x1))"], ["0"]],
                      "beta": ["1", "1"], "theta": [1.0], "b": [1.0, 1.0], "x0": [-400.0, 0.0]},
            "actuators": [act, act], "reference": "0.5*sin(t)",
            "controller": {"K": [1.0, 1.0], "b_min": [0.5, 0.5], "b_max": [1.5, 1.5]},
            "simulation": {"dt": 0.001, "duration": 0.01}})
    d = yaml.safe_load(PAPER.read_text())
    d["plant"].update(eta="exp(50*x1)", x0=[10.0])
    d["faults"] = []
    d["simulation"] = {"dt": 0.001, "duration": 0.01}
    return Scenario.from_dict(d)


@pytest.mark.parametrize("where", ["law", "plant"])
@pytest.mark.parametrize("delay", [None, 1e-4])
def test_a_blow_up_in_the_law_or_the_plant_stops_the_run_at_that_sample(where, delay):
    """Lockstep and timed twin: an overflow computing the law at t_0 (no command: u_c, z, alpha
    NaN) or integrating the plant from t_0 ends the run there with diverged_at = 0 and the sample
    as it was (x_0, r_0 = y_r(0), y_r'(0), ...); nothing is raised."""
    from hyst_adaptive.core.timing import LoopTiming
    sc = _blows_up_in(where)
    res = simulate(sc, timing=None if delay is None else LoopTiming.constant(delay))
    assert res.diverged_at == 0.0 and res.samples == 1
    np.testing.assert_array_equal(res.t, [0.0])
    np.testing.assert_array_equal(res.x[0], sc.plant.x0)
    if where == "law":
        np.testing.assert_allclose(res.r[0], [0.0, 0.5, 0.0], rtol=0, atol=1e-15)
        assert np.all(np.isnan(res.uc[0])) and np.all(np.isnan(res.z[0]))
        assert np.isnan(res.alpha[0]) and np.all(np.isnan(res.u[0]))
    else:
        np.testing.assert_allclose(res.r[0], [0.0, 1.0], rtol=0, atol=1e-15)
        np.testing.assert_allclose(res.z[0], [10.0], rtol=0, atol=1e-15)
        assert np.all(np.isfinite(res.uc[0]))


def test_the_timed_twin_integrates_with_substeps_of_dt():
    """The twin integrates each segment in RK4 steps of at most dt / substeps: with dt = 0.05 and
    10 substeps, scipy agrees to 1e-9 (one RK4 step per 0.05 s segment would be ~1e-6 off)."""
    from hyst_adaptive.core.timing import LoopTiming
    d = yaml.safe_load(PAPER.read_text())
    d["faults"] = []
    d["simulation"] = {"dt": 0.05, "duration": 0.15, "substeps": 10}
    sc = Scenario.from_dict(d)
    res = simulate(sc, timing=LoopTiming.constant(0.01))
    ticks = np.arange(4) * 0.05
    delays = np.full((4, 2), 0.01)
    np.testing.assert_allclose(res.t, ticks, rtol=0, atol=1e-15)
    np.testing.assert_allclose(res.x[:, 0], _twin_plant_reference(sc, res, ticks, delays),
                               rtol=0, atol=1e-9)


class _CountingDesign:
    """A BacksteppingDesign that counts its evaluations."""

    def __init__(self, design):
        self._d, self.calls = design, 0

    def __getattr__(self, name):
        return getattr(self._d, name)

    def evaluate(self, *args):
        self.calls += 1
        return self._d.evaluate(*args)


@pytest.mark.parametrize("delay", [None, 2e-4])
def test_a_given_design_is_reused_and_the_result_is_complete(delay):
    """design=: the run evaluates the given design (once per sample) and gives the run a fresh
    derivation gives; the result holds the scenario, v (the hysteresis of u_c), the flags as
    bool arrays per ACTIVITY_NAMES, no link events and a wall time."""
    from hyst_adaptive.core.backstepping import BacksteppingDesign
    from hyst_adaptive.core.controller import ACTIVITY_NAMES
    from hyst_adaptive.core.timing import LoopTiming
    sc = _twin_scenario(duration=0.05)
    timing = None if delay is None else LoopTiming.constant(delay)
    design = _CountingDesign(BacksteppingDesign(sc))
    res = simulate(sc, timing=timing, design=design)
    assert design.calls == res.samples == 51
    fresh = simulate(sc, timing=timing)
    for name in ("x", "uc", "u", "v", "estimates", "alpha"):
        np.testing.assert_array_equal(getattr(res, name), getattr(fresh, name))
    assert res.scenario is sc and res.link_events == [] and res.wall_time > 0.0
    assert list(res.adaptation) == list(ACTIVITY_NAMES)
    assert all(a.dtype == bool and a.shape == (51,) for a in res.adaptation.values())
    assert res.projection.dtype == bool and res.projection.shape == (51,)
    for i, a in enumerate(sc.actuators):
        h = BacklashHysteresis(a.alpha, a.c, a.B1, a.uc0, a.v0)
        np.testing.assert_allclose(res.v[:, i], [h.step(u) for u in res.uc[:, i]], rtol=1e-14,
                                   atol=1e-14)


def test_the_timed_twin_records_the_projection_flag_and_refuses_link_faults():
    """Twin: b_max = 0.78 (b_hat's bound 0.6084): the flag of tick k is set exactly where that
    tick's update was clipped onto the bound; a scenario with communication.faults is refused
    with the reason."""
    from hyst_adaptive.core.timing import LoopTiming
    d = _paper_dict(b_max=[0.78, 0.78])
    d["simulation"] = {"dt": 0.002, "duration": 2.0}
    res = simulate(Scenario.from_dict(d), timing=LoopTiming.constant(3e-4))
    b_hat = res.estimates[:, res.estimate_names.index("b_hat")]
    hi = 0.78 ** 2
    assert res.projection.sum() >= 10
    assert np.all(b_hat[1:][res.projection[:-1]] == hi)
    inside = (np.diff(b_hat) > 0) & (b_hat[1:] < hi)
    assert inside.sum() >= 10 and not np.any(res.projection[:-1][inside])
    d = yaml.safe_load(PAPER.read_text())
    d["communication"] = {"faults": [{"link": "plant_to_controller", "time": 1.0, "drop": 0.5}]}
    with pytest.raises(ValueError) as err:
        simulate(Scenario.from_dict(d), timing=LoopTiming.constant(0.001))
    assert str(err.value) == (
        "loop timing: the twin models the loop's own timing; a scenario with "
        "communication.faults is not supported with a loop timing (the recorded timing of a "
        "realtime run already holds their effect on when outputs arrived)")


def test_the_timed_twin_applies_a_fault_at_the_first_tick_after_it_not_after_its_grid_time():
    """Recorded ticks are off the grid: a fault at 0.03017 s acts from the tick at 0.03096 s
    (k = 31), as the realtime stack's plan (grid=False) does; the grid would put it at t = 0.031
    and so at the next tick, 0.03196 s."""
    from hyst_adaptive.core.timing import LoopTiming
    sc = _twin_scenario(faults=({"actuator": 2, "time": 0.03017, "stuck": 4.5},))
    K = sc.simulation.steps + 1
    ticks = np.arange(K) * 0.001 - 4e-5
    ticks[0] = 0.0
    delays = np.full((K, sc.m), 3e-4)
    res = simulate(sc, timing=LoopTiming.recorded(ticks, delays))
    assert [(e["actuator"], e["step"]) for e in res.events] == [(2, 31)]
    np.testing.assert_allclose(res.events[0]["t"], ticks[31], rtol=0, atol=1e-12)
    assert np.all(res.u[31:, 1] == 4.5) and not np.any(res.u[:31, 1] == 4.5)

