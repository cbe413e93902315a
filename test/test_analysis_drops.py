"""Analysis of recordings whose recorder dropped messages (queue overflow under a slow disk):
topics then have different numbers of samples with gaps at different places. Everything must be
combined by stamp, the drops and gaps must be reported, and the theorem check must not
integrate across a gap."""
import copy
import json

import numpy as np
import pytest

from hyst_adaptive.analysis.analyze import analyze_file, analyze_run

from hyst_adaptive.analysis.run import load_run
from hyst_adaptive.analysis.report import format_run, write_report
from hyst_adaptive.analysis.synth import drop_messages, short_scenario, simulate_to
from hyst_adaptive.cli import main
from hyst_adaptive.record import (TOPIC_COMMAND, TOPIC_ESTIMATES, TOPIC_FAULT_EVENTS,
                                     TOPIC_STATE, TOPIC_TRACKING_ERROR, actuator_topic,
                                     write_simulation)

DT = 0.002
CONTROLLER = [TOPIC_TRACKING_ERROR, TOPIC_COMMAND, TOPIC_ESTIMATES]


def _earlier_realisation(sc):
    """These checks were calibrated on the earlier default realisation (tanh eps 0.005, dead zone
    |z_n| <= 0.0025 on every law: a chattering command at dt = 2 ms, and this file layout); pinned
    so that they keep testing the analysis, not the shipped tuning (docs/adaptation.md)."""
    c = sc.to_dict()["controller"]
    c["sign"] = {"mode": "tanh", "epsilon": 0.005}
    c["robust"] = {"dead_zone": 0.0025, "dead_zone_on": "z_n"}
    return sc.replace(controller=c)


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    d = tmp_path_factory.mktemp("drops")
    sc = _earlier_realisation(short_scenario(duration=2.0, dt=DT,
                                             faults=[{"actuator": 2, "time": 1.0, "stuck": 4.5}]))
    bag = d / "full.mcap"
    res = simulate_to(bag, sc)
    return d, bag, res, analyze_file(bag)


def _every(k, phase):
    return lambda i: i % k == phase


@pytest.mark.parametrize("topic", CONTROLLER + [TOPIC_STATE, actuator_topic(1)])
def test_metrics_by_stamp_when_one_topic_drops(run, topic, tmp_path):
    """Every 7th message of one topic dropped: only that topic's metrics may change, and only
    by what the missing samples can change."""
    _, bag, res, full = run
    p = drop_messages(bag, tmp_path / "d.mcap", {topic: _every(7, 3)})
    r = analyze_file(p)
    n_drop = len(range(3, res.samples, 7))
    dr = r["drops"]
    assert dr["recorder_dropped"] == n_drop and dr["dropped_by_topic"] == {topic: n_drop}
    assert dr["recorder_received"] == r["messages"] + n_drop and dr["any"] is True
    if topic in CONTROLLER:
        # one controller sample missing per gap, each gap 2 periods long
        assert dr["grid_gaps"] == n_drop and dr["grid_gap_count"] == n_drop
        np.testing.assert_allclose(dr["largest_gap_s"], 2 * DT, rtol=1e-9)
        assert r["samples"] == res.samples - n_drop
        assert r["verdicts"]["theorem"]["gaps"]["missing_samples"] == n_drop
    else:
        assert dr["grid_gaps"] == 0 and r["samples"] == res.samples
        assert dr["held"][topic]["held"] == n_drop
        np.testing.assert_allclose(dr["held"][topic]["max_age_s"], DT, rtol=1e-9)
    # z1 metrics use /controller/tracking_error alone: exact unless it lost samples; then the
    # trapezoid over a 2-period gap changes the integrals by O(dt^2 z1'') per gap (< 0.2 %)
    z_rtol = 2e-3 if topic == TOPIC_TRACKING_ERROR else 1e-12
    for key in ("rms_z1", "iae_z1", "ise_z1", "rms_z1_last25", "iae_z1_last25"):
        np.testing.assert_allclose(r[key], full[key], rtol=z_rtol, err_msg=key)
    # the max over fewer samples can only be lower, by at most one period's change of z1
    assert r["max_abs_z1"] <= full["max_abs_z1"] + 1e-15
    np.testing.assert_allclose(r["max_abs_z1"], full["max_abs_z1"],
                               rtol=1e-12 if topic != TOPIC_TRACKING_ERROR else 1e-2)
    np.testing.assert_allclose(r["faults"][0]["recovery_time"], full["faults"][0]["recovery_time"],
                               atol=2 * DT if topic == TOPIC_TRACKING_ERROR else 1e-12)
    # u_c metrics use /controller/command alone; TV/s over consecutive samples only, so a
    # chattering command keeps its rate (the old sum over a gap lost ~1/7 of it)
    u_rtol = 2e-2 if topic == TOPIC_COMMAND else 1e-12
    np.testing.assert_allclose(r["tv_uc_per_s"], full["tv_uc_per_s"], rtol=u_rtol)
    np.testing.assert_allclose(r["effort_uc"], full["effort_uc"], rtol=u_rtol)
    np.testing.assert_allclose(r["max_abs_u"], full["max_abs_u"],
                               rtol=1e-2 if topic == actuator_topic(1) else 1e-12)
    # estimates from their own topic: the final value is the last recorded one
    if topic != TOPIC_ESTIMATES:
        assert r["final_estimates"] == full["final_estimates"]
    np.testing.assert_allclose(r["projection_active_share"], full["projection_active_share"],
                               atol=0.02)
    assert r["bounded"] is full["bounded"] is True
    # theorem: every interval present, no rise larger than the full run's + the tolerance
    th, thf = r["verdicts"]["theorem"], full["verdicts"]["theorem"]
    assert [iv["t_start"] for iv in th["intervals"]] == [iv["t_start"] for iv in thf["intervals"]]
    for iv, ivf in zip(th["intervals"], thf["intervals"]):
        assert iv["max_increase"] <= ivf["max_increase"] + iv["tolerance"]
        assert iv.get("spans_gap", False) is (topic in CONTROLLER)
    assert th["holds"] is thf["holds"] is True


def test_drops_on_several_topics_at_different_places(run, tmp_path):
    _, bag, res, full = run
    drop = {TOPIC_ESTIMATES: _every(11, 5), TOPIC_COMMAND: range(300, 340),
            TOPIC_STATE: _every(5, 1), TOPIC_TRACKING_ERROR: [700, 701, 702]}
    p = drop_messages(bag, tmp_path / "multi.mcap", drop, close_dropped={"/clock": 4})
    r = analyze_file(p)
    dr = r["drops"]
    by = dr["dropped_by_topic"]
    assert by[TOPIC_COMMAND] == 40 and by[TOPIC_TRACKING_ERROR] == 3 and by["/clock"] == 4
    assert dr["recorder_dropped"] == sum(by.values())
    # the grid lacks the union of the controller topics' missing stamps
    missing = set(range(5, res.samples, 11)) | set(range(300, 340)) | {700, 701, 702}
    assert r["samples"] == res.samples - len(missing) and dr["grid_gaps"] == len(missing)
    np.testing.assert_allclose(dr["largest_gap_s"], 41 * DT, rtol=1e-9)   # 300..340 missing
    big = [g for g in dr["gaps"] if g["missing"] == 40]
    assert len(big) == 1
    np.testing.assert_allclose([big[0]["t_before"], big[0]["t_after"]],
                               [res.t[299], res.t[340]], rtol=1e-12)
    assert r["alignment"][TOPIC_STATE] == "zoh"
    # z1 lost 3 samples in one place: metrics within what 3 samples can change
    np.testing.assert_allclose(r["rms_z1"], full["rms_z1"], rtol=1e-3)
    np.testing.assert_allclose(r["iae_z1"], full["iae_z1"], rtol=1e-3)
    # u_c lost 40 consecutive samples (80 ms): its integral is interpolated over them
    np.testing.assert_allclose(r["effort_uc"], full["effort_uc"], rtol=0.05)
    np.testing.assert_allclose(r["tv_uc_per_s"], full["tv_uc_per_s"], rtol=0.05)
    th = r["verdicts"]["theorem"]
    assert th["checked"] and th["gaps"]["count"] == dr["grid_gap_count"]
    assert th["gaps"]["intervals_spanning_gaps"] == 2          # est. drops in both intervals
    assert "not integrated" in th["gaps"]["rule"] and "gap" in th["note"]
    # console, Markdown report and JSON say so
    text = format_run(r)
    assert f"recorder dropped {dr['recorder_dropped']}" in text
    assert f"{dr['grid_gaps']} controller sample(s) missing" in text
    md = write_report(tmp_path / "rep.md", [r], {}).read_text()
    assert "lacks records" in md and "not integrated" in md
    out = tmp_path / "a.json"
    assert main(["analyze", str(p), "--json", str(out), "--plots", str(tmp_path / "figs"),
                 "--quiet"]) == 0
    assert (tmp_path / "figs" / "lyapunov.png").stat().st_size > 0     # drawn with gaps
    doc = json.loads(out.read_text())["runs"][0]
    assert doc["drops"]["grid_gaps"] == len(missing)
    assert doc["drops"]["dropped_by_topic"] == by


def test_theorem_does_not_integrate_across_a_gap(run, tmp_path):
    """W = V + int sum K z^2 over gap-free steps: across a gap W changes by exactly the change
    of V (the old check integrated the trapezoid over the missing samples)."""
    _, bag, res, _ = run
    p = drop_messages(bag, tmp_path / "gap.mcap", {TOPIC_ESTIMATES: range(520, 620)})
    d = load_run(p)
    r = analyze_run(d, keep_trace=True)
    tr = r["_trace"]
    (i,) = d.gap_steps
    np.testing.assert_allclose(d.t[[i, i + 1]], res.t[[519, 620]], rtol=1e-12)
    np.testing.assert_allclose(tr.W[i + 1] - tr.W[i], tr.V[i + 1] - tr.V[i], rtol=0,
                               atol=1e-12 * abs(tr.W[i]))
    iv = r["verdicts"]["theorem"]["intervals"][1]
    assert iv["spans_gap"] and iv["gaps"] == 1 and iv["missing_samples"] == 100
    np.testing.assert_allclose(iv["largest_gap_s"], 101 * DT, rtol=1e-9)
    # what was left out: the trapezoid of sum K z^2 over the gap
    K = np.array(d.scenario.controller.K)
    q = np.sum(K * d.z[[i, i + 1]] ** 2, axis=1)
    np.testing.assert_allclose(iv["integral_not_integrated"], 0.5 * q.sum() * 101 * DT,
                               rtol=1e-9)
    assert r["verdicts"]["theorem"]["intervals"][0].get("spans_gap") is False


def test_nonfinite_sample_off_the_grid_is_found(run, tmp_path):
    """A NaN in z at a stamp whose estimates message was dropped is still a recorded sample."""
    _, _, res, _ = run
    bad = copy.copy(res)
    bad.z = res.z.copy()
    bad.z[400, 0] = np.nan
    src = write_simulation(bad, tmp_path / "nan.mcap")
    p = drop_messages(src, tmp_path / "nan_drop.mcap", {TOPIC_ESTIMATES: [400]})
    r = analyze_file(p)
    assert r["verdicts"]["bounded"]["nonfinite"] == ["z1"] and r["bounded"] is False


def test_last_sample_dropped_keeps_final_values_and_completion(run, tmp_path):
    _, bag, res, full = run
    p = drop_messages(bag, tmp_path / "tail.mcap", {TOPIC_TRACKING_ERROR: [res.samples - 1]})
    r = analyze_file(p)
    assert r["final_estimates"] == full["final_estimates"]
    assert r["complete"] is True                # the run reached the end; a sample is missing
    assert r["drops"]["grid_gaps"] == 1
    assert r["drops"]["gaps"] == [{"t_before": pytest.approx(res.t[-2]),
                                   "t_after": pytest.approx(res.t[-1]), "missing": 1,
                                   "at": "end"}]


def test_dropped_fault_event_disables_the_theorem_check(run, tmp_path):
    _, bag, _, _ = run
    p = drop_messages(bag, tmp_path / "noev.mcap", {TOPIC_FAULT_EVENTS: [0]})
    r = analyze_file(p)
    th = r["verdicts"]["theorem"]
    assert th["checked"] is False and TOPIC_FAULT_EVENTS in th["reason"]
    assert r["drops"]["fault_events_dropped"] == 1 and r["faults"] == []


def test_full_and_unfinished_recordings_report_no_drops(run):
    _, bag, _, full = run
    dr = full["drops"]
    assert dr["any"] is False and dr["grid_gaps"] == 0 and dr["largest_gap_s"] == 0.0
    assert dr["recorder_dropped"] is None and dr["end_record"] is True  # simulate: no counts
    assert full["verdicts"]["theorem"]["gaps"] is None
    d = load_run(bag)
    d.rec.end = d.end = None                    # as a recording whose recorder was killed
    r = analyze_run(d)
    assert r["drops"]["end_record"] is False and r["drops"]["any"] is False
    assert r["drops"]["recorder_dropped"] is None
    assert any("no end record" in p for p in r["drops"]["problems"])
