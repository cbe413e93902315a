"""The "tracks" verdict and the adaptation activity (issue 11, items 2 and 3).

tracks: bounded, and max |y - y_r| <= tracking.tolerance from tracking.settle after the last
fault to the end; one rule (analysis/verdict.py) for simulate, launch and analyze, with its own
exit status 5. Adaptation: /controller/adaptation holds each sample's flags; the analysis reports
them per fault interval and warns when a law was frozen while the plant was not tracking.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from hyst_adaptive.analysis.run import RunData, load_run
from hyst_adaptive.analysis.summary import summarize
from hyst_adaptive.analysis.verdict import (EXIT_NOT_BOUNDED, EXIT_NOT_TRACKING,
                                            TRACKING_MIN_SAMPLES, tracking_rule,
                                            tracking_window_start, verdict_exit_status)
from hyst_adaptive.cli.app import main
from hyst_adaptive.core.config import ConfigError, Scenario, load_scenario
from hyst_adaptive.core.controller import ACTIVITY_NAMES
from hyst_adaptive.core.simulator import simulate
from hyst_adaptive.record import TOPIC_ADAPTATION, adaptation_names, read_recording, write_simulation

CONFIG = Path(__file__).resolve().parents[1] / "config"


# ----------------------------------------------------------------------------- the rule
T = np.arange(0, 1001) * 1e-3


@pytest.mark.parametrize("peak, bounded, expect", [
    (0.01, True, True),          # inside the tolerance after the window start
    (0.03, True, False),         # one sample above it
    (0.01, False, False),        # not bounded: never "tracks"
])
def test_tracking_rule(peak, bounded, expect):
    e = np.full(T.size, 0.005)
    e[T < 0.5] = 1.0                         # a transient before the window: not judged
    e[800] = -peak
    r = tracking_rule(T, e, 0.5, 0.02, bounded)
    assert r["tracks"] is expect
    assert r["samples"] == int(np.sum(T >= 0.5 - 1e-9))
    if bounded:
        np.testing.assert_allclose(r["max_abs_error"], max(peak, 0.005), rtol=0, atol=0)
    if expect is False:
        assert r["reason"]


def test_tracking_not_judged_on_a_short_window():
    r = tracking_rule(T, np.zeros(T.size), T[-TRACKING_MIN_SAMPLES + 1], 0.02)
    assert r["tracks"] is None and "too few" in r["reason"]
    assert verdict_exit_status(True, None) == 0


@pytest.mark.parametrize("faults, links, settle, start", [
    ([], [], 1.0, 1.0),
    ([2.0, 5.0], [], 1.0, 6.0),
    ([2.0], [{"event": "fault", "phase": "start", "t": 3.0, "duration": 4.0, "link": "l"}],
     0.5, 7.5),
    ([2.0], [{"event": "fault", "phase": "end", "t": 9.0, "link": "l"},
             {"event": "state", "t": 12.0, "link": "l"}], 0.0, 9.0),
])
def test_window_start(faults, links, settle, start):
    t0, why = tracking_window_start(faults, links, settle)
    assert t0 == pytest.approx(start, abs=1e-12) and why == ""


def test_a_link_fault_to_the_end_is_not_judged():
    t0, why = tracking_window_start([1.0], [{"event": "fault", "phase": "start", "t": 3.0,
                                             "duration": -1, "link": "c2a_1"}], 1.0)
    assert t0 is None and "c2a_1" in why


@pytest.mark.parametrize("bounded, tracks, status", [
    (True, True, 0), (True, None, 0), (True, False, EXIT_NOT_TRACKING),
    (False, False, EXIT_NOT_BOUNDED)])
def test_exit_status(bounded, tracks, status):
    assert verdict_exit_status(bounded, tracks) == status


# ----------------------------------------------------------------------------- the scenario
@pytest.mark.parametrize("tracking, match", [
    ({"tolerance": 0.0}, "tracking.tolerance"),
    ({"tolerance": -1}, "tracking.tolerance"),
    ({"settle": -0.1}, "tracking.settle"),
    ({"tolerance": "x"}, "tracking.tolerance"),
    ({"tol": 0.1}, "tracking: unknown field"),
])
def test_tracking_section_is_validated(tracking, match):
    d = load_scenario(CONFIG / "paper_stuck.yaml").to_dict()
    d["tracking"] = tracking
    with pytest.raises(ConfigError, match=match):
        Scenario.from_dict(d)


def test_tracking_section_round_trips():
    d = load_scenario(CONFIG / "paper_stuck.yaml").to_dict()
    assert d["tracking"] == {"tolerance": 0.02, "settle": 1.0}
    d["tracking"] = {"tolerance": 0.005}
    sc = Scenario.from_dict(d)
    assert sc.tracking.tolerance == 0.005 and sc.tracking.settle == 1.0
    assert Scenario.from_dict(sc.to_dict()).tracking == sc.tracking


# ----------------------------------------------------------------------------- simulate / analyze
@pytest.fixture(scope="module")
def stuck5(tmp_path_factory):
    """paper_stuck over 5 s, recorded: max |x1 - y_r| after t = 3 s is ~7e-3."""
    sc = load_scenario(CONFIG / "paper_stuck.yaml").replace(duration=5.0)
    res = simulate(sc)
    out = tmp_path_factory.mktemp("verdicts") / "stuck5.mcap"
    write_simulation(res, out)
    return sc, res, out


def test_simulate_and_analyze_give_the_same_verdict(stuck5):
    sc, res, out = stuck5
    s = summarize(RunData.from_simulation(res))
    d = load_run(out)
    r = summarize(d)
    assert s["tracks"] is r["tracks"] is True
    assert s["tracking"]["window"] == r["tracking"]["window"] == [3.0, 5.0]
    assert s["tracking"]["signal"] == r["tracking"]["signal"] == "x1 - y_r"
    np.testing.assert_allclose(r["tracking"]["max_abs_error"], s["tracking"]["max_abs_error"],
                               rtol=1e-12)
    # the error checked is x1 - y_r, exactly what the controller's z1 is without link faults
    e, _ = d.tracking_error()
    np.testing.assert_allclose(e, d.z1, rtol=0, atol=1e-15)
    tight = summarize(d, tracking_tol=1e-3)
    assert tight["tracks"] is False and tight["exit_status"] == EXIT_NOT_TRACKING
    assert "exceeds the tolerance 0.001" in tight["tracking"]["reason"]


def test_exit_status_5_in_simulate_and_analyze(stuck5, tmp_path, capsys):
    _sc, _res, out = stuck5
    cfg = str(CONFIG / "paper_stuck.yaml")
    assert main(["simulate", cfg, "--quiet", "--duration", "5"]) == 0
    assert main(["simulate", cfg, "--quiet", "--duration", "5", "--tracking-tol", "1e-3"]) \
        == EXIT_NOT_TRACKING
    assert "tracks         : NO (max |x1 - y_r|" in capsys.readouterr().out
    assert main(["analyze", str(out), "--quiet"]) == 0
    assert main(["analyze", str(out), "--quiet", "--tracking-tol", "1e-3"]) == EXIT_NOT_TRACKING
    # a settling window past the end: not judged, not a failure
    assert main(["analyze", str(out), "--quiet", "--tracking-tol", "1e-3",
                 "--tracking-settle", "10"]) == 0
    assert "not judged" in capsys.readouterr().out


@pytest.mark.parametrize("args, match", [
    (["--tracking-tol", "0"], "--tracking-tol: must be a number > 0"),
    (["--tracking-tol", "nan"], "--tracking-tol"),
    (["--tracking-settle", "-1"], "--tracking-settle: must be a number >= 0"),
])
def test_bad_tracking_options(stuck5, args, match, capsys):
    _sc, _res, out = stuck5
    assert main(["simulate", str(CONFIG / "paper_stuck.yaml"), "--quiet", "--duration", "0.1",
                 *args]) == 2
    assert match in capsys.readouterr().err
    assert main(["analyze", str(out), "--quiet", *args]) == 2
    assert match in capsys.readouterr().err


def test_a_diverging_run_exits_3_not_5(tmp_path):
    # the paper-exact sign law diverges when run long enough (docs/analysis.md)
    assert main(["simulate", str(CONFIG / "paper_stuck_sign.yaml"), "--quiet",
                 "--duration", "30"]) == EXIT_NOT_BOUNDED


# ----------------------------------------------------------------------------- adaptation
def test_adaptation_is_recorded_and_read_back(stuck5):
    _sc, res, out = stuck5
    rec = read_recording(out)
    tc = rec[TOPIC_ADAPTATION]
    assert tc.names == adaptation_names() == list(ACTIVITY_NAMES)
    flags = np.column_stack([res.adaptation[nm] for nm in ACTIVITY_NAMES]).astype(float)
    assert np.array_equal(tc.values, flags)
    d = load_run(out)
    for nm in ACTIVITY_NAMES:
        assert np.array_equal(d.adaptation[nm], res.adaptation[nm]), nm


def test_adaptation_report_per_interval(stuck5):
    _sc, res, out = stuck5
    rep = summarize(load_run(out))["adaptation"]
    assert rep["recorded"] and rep["warnings"] == []
    assert [(iv["t_start"], iv["t_end"]) for iv in rep["intervals"]] == [(0.0, 2.0), (2.0, 5.0)]
    frozen = res.adaptation["theta_frozen"]
    after = res.t >= 2.0
    np.testing.assert_allclose(rep["intervals"][1]["laws"]["theta"]["frozen"],
                               frozen[after].mean(), rtol=1e-12)
    np.testing.assert_allclose(rep["overall"]["kappa"]["frozen"],
                               res.adaptation["kappa_frozen"].mean(), rtol=1e-12)


def _frozen_case():
    """n = 2, theta_hat0 = -2 (theta = 1), the issue-11 gate (every law frozen while
    |z_n| <= 0.01): |z_1| stays near 0.18 after 1 s with every law frozen (the case of
    test_adaptation_laws.py, failure at 1 s, run to 4 s)."""
    from test_adaptation_laws import scenario
    return scenario(robust={"dead_zone": 0.01, "dead_zone_on": "z_n"}, Gamma=50.0,
                    theta_hat0=[-2.0]).replace(duration=4.0)


def test_frozen_while_not_tracking_is_warned_about(tmp_path, capsys):
    sc = _frozen_case()
    res = simulate(sc)
    s = summarize(RunData.from_simulation(res))
    assert s["bounded"] and s["tracks"] is False
    rep = s["adaptation"]
    assert len(rep["warnings"]) == 2, rep["warnings"]        # before and after the failure
    after = rep["warnings"][1]
    assert "[1, 4] s (after the last failure)" in after and "theta_hat 88 %" in after
    np.testing.assert_allclose(rep["intervals"][1]["frozen_off_track"]["theta"], 0.88, atol=0.005)
    out = tmp_path / "frozen.mcap"
    write_simulation(res, out)
    assert main(["analyze", str(out), "--quiet"]) == EXIT_NOT_TRACKING
    err = capsys.readouterr().err
    assert "adaptation frozen while |x1 - y_r| > 0.02 on most of the interval [1, 4] s" in err


def test_a_recording_without_the_topic_reads(stuck5, tmp_path):
    sc, res, _out = stuck5
    res.adaptation = {}
    out = tmp_path / "old.mcap"
    write_simulation(res, out)
    assert TOPIC_ADAPTATION not in read_recording(out).topics
    rep = summarize(load_run(out))["adaptation"]
    assert rep == {"recorded": False, "warnings": []}


# ----------------------------------------------------------------------------- launch
@pytest.mark.timeout(180)
def test_launch_exits_5_through_the_same_verdict(tmp_path, monkeypatch):
    """The lockstep stack (composed, in this process): the recorded flags equal simulate's, and
    a tolerance the run cannot meet gives status 5 from the same verdict code."""
    pytest.importorskip("rclpy")
    from stack_support import isolate
    from hyst_adaptive.stack.launcher import launch_stack
    isolate(monkeypatch)
    cfg = CONFIG / "paper_stuck.yaml"
    out = tmp_path / "stack.mcap"
    res = launch_stack(cfg, composed=True, duration=3.5, out=out, summary=False,
                       tracking_tol=1e-4)
    assert res.status == EXIT_NOT_TRACKING, res.summary
    assert res.summary["tracks"] is False and res.summary["bounded"] is True
    ref = simulate(load_scenario(cfg).replace(duration=3.5))
    flags = np.column_stack([ref.adaptation[nm] for nm in ACTIVITY_NAMES]).astype(float)
    assert np.array_equal(read_recording(out)[TOPIC_ADAPTATION].values, flags)
    # the same recording with the scenario's own tolerance: tracks, status 0
    assert main(["analyze", str(out), "--quiet"]) == 0
