"""simulate -> recording -> analyze: keys and values consistent with the simulator's summary;
independent readers decode the recording to the published values; plots, report, comparison.

The comparison with ``summarize`` is a consistency check only (both call hyst_adaptive.metrics);
the numbers themselves are checked against an independent reading of the MCAP, and the Theorem 1
check against an independently rebuilt Lyapunov function, in test_analysis_independent.py."""
import copy
import json
import warnings

import numpy as np
import pytest

from hyst_adaptive.analysis.analyze import SCHEMA_VERSION, analyze_file
from hyst_adaptive.record import read_recording
from hyst_adaptive.analysis.synth import short_scenario, simulate_to
from hyst_adaptive.cli import main
from hyst_adaptive.record import (TOPIC_COMMAND, TOPIC_ESTIMATES, TOPIC_STATE,
                                     TOPIC_TRACKING_ERROR, actuator_topic, write_simulation)
from hyst_adaptive.analysis.run import RunData
from hyst_adaptive.analysis.summary import summarize


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    d = tmp_path_factory.mktemp("e2e")
    sc = short_scenario(duration=4.0, dt=0.002)       # actuator 2 stuck at 4.5 from t = 2 s
    bag = d / "run.mcap"
    res = simulate_to(bag, sc)
    return d, bag, res


def _summary(res):
    return summarize(RunData.from_simulation(res))


def test_analyze_json_matches_simulator_summary(run, capsys):
    d, bag, res = run
    out = d / "a.json"
    assert main(["analyze", str(bag), "--json", str(out), "--quiet"]) == 0
    printed = capsys.readouterr().out
    assert "theorem check" in printed and "bounded" in printed
    doc = json.loads(out.read_text())
    assert doc["schema_version"] == SCHEMA_VERSION
    assert len(doc["runs"]) == 1 and "comparison" not in doc
    r = doc["runs"][0]
    for key in ("rms_z1", "iae_z1", "ise_z1", "max_abs_z1", "rms_z1_last25",
                "max_abs_z1_last25", "faults", "tv_uc_per_s", "tv_uc_per_s_last25",
                "effort_uc", "max_abs_uc", "max_abs_u", "final_estimates", "b_hat_within_bounds",
                "projection_active_share", "kappa_hat_growth_last25", "bounded", "verdicts",
                "timing", "truncated", "complete"):
        assert key in r, key
    s = _summary(res)          # consistency with simulate's summary (same metric functions)
    for key in ("rms_z1", "max_abs_z1", "rms_z1_last25", "max_abs_z1_last25"):
        assert r[key] == pytest.approx(s[key], rel=1e-12, abs=1e-15), key
    assert r["tv_uc_per_s"] == pytest.approx(s["tv_uc_per_s"], rel=1e-12)
    assert r["tv_uc_per_s_last25"] == pytest.approx(s["tv_uc_per_s_last25"], rel=1e-12)
    assert r["final_estimates"] == pytest.approx(s["final_estimates"], rel=1e-15)
    assert r["samples"] == s["samples"] and r["t_end"] == pytest.approx(s["t_end"])
    assert r["complete"] is s["complete"] is True
    assert r["bounded"] is s["bounded"] is True
    assert r["verdicts"]["bounded"]["finite_and_below_limit"] is True
    assert len(r["faults"]) == len(s["faults"]) == 1
    f, fs = r["faults"][0], s["faults"][0]
    for key in ("t", "actuator", "kind", "value", "source"):
        assert f[key] == fs[key], key
    assert f["max_abs_z1_window"] == pytest.approx(fs["max_abs_z1_after"], rel=1e-12)
    assert f["recovery_time"] is None or 0 <= f["recovery_time"] <= 2.0
    # effort and maxima straight from the arrays
    t = res.t
    for i in range(res.scenario.m):
        assert r["effort_uc"][i] == pytest.approx(np.trapezoid(res.uc[:, i] ** 2, t), rel=1e-12)
        assert r["max_abs_u"][i] == pytest.approx(np.abs(res.u[:, i]).max(), rel=1e-15)
    # estimates and projection
    lo, hi = res.scenario.controller.b_bounds
    assert r["b_hat_bounds"] == [lo, hi] and r["b_hat_within_bounds"] is True
    assert r["projection_active_share"] == pytest.approx(res.projection.mean(), abs=1e-12)
    # theorem: the default boundary-layer run passes within tolerance, intervals split at 2 s
    th = r["verdicts"]["theorem"]
    assert th["checked"] and [iv["t_start"] for iv in th["intervals"]] == [0.0, 2.0]
    assert th["holds"] is True and r["theorem_holds"] is True and th["violations"] == []
    assert all(iv["max_increase"] <= iv["tolerance"] for iv in th["intervals"])
    # timing of a simulate recording: exact grid, no latency stamps
    tm = r["timing"]
    st = tm["topics"][TOPIC_STATE]
    assert st["count"] == res.samples and st["missed_steps"] == 0 and st["duplicated"] == 0
    assert st["rate_hz"] == pytest.approx(1 / 0.002)
    assert st["period_stamp_s"]["p99"] == pytest.approx(0.002)
    assert tm["latency"]["available"] is False


def test_columnar_reader_matches_simulation(run):
    _, bag, res = run
    rec = read_recording(bag)
    assert not rec.truncated and rec.end["complete"] == "true"
    np.testing.assert_array_equal(rec[TOPIC_TRACKING_ERROR].values, res.z)
    np.testing.assert_array_equal(rec[TOPIC_COMMAND].values, res.uc)
    np.testing.assert_array_equal(rec[TOPIC_ESTIMATES].values, res.estimates)
    np.testing.assert_array_equal(rec[actuator_topic(2)].values, np.column_stack(
        [res.u[:, 1], res.v[:, 1]]))
    assert rec[TOPIC_STATE].values.dtype == np.float64
    assert rec[TOPIC_STATE].values.nbytes == 8 * res.samples * res.scenario.n
    assert [e["t"] for e in rec.events] == [ev["t"] for ev in res.events]


def test_independent_readers_decode_published_values(run):
    """rosbags AnyReader and the mcap_ros2 reader both open the recording."""
    _, bag, res = run
    from rosbags.highlevel import AnyReader
    with AnyReader([bag]) as reader:
        conns = [c for c in reader.connections if c.topic == TOPIC_COMMAND]
        assert conns and conns[0].msgtype == "sensor_msgs/msg/JointState"
        rows, stamps = [], []
        for conn, ts, raw in reader.messages(connections=conns):
            msg = reader.deserialize(raw, conn.msgtype)
            rows.append(msg.position)
            stamps.append(msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec)
            assert ts == stamps[-1]
        np.testing.assert_array_equal(np.array(rows), res.uc)
        np.testing.assert_array_equal(np.array(stamps), np.rint(res.t * 1e9).astype(np.int64))
        assert {c.topic for c in reader.connections} >= {TOPIC_STATE, "/clock", "/faults/events"}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        from mcap_ros2.reader import read_ros2_messages
    z = [m.ros_msg.position[0] for m in read_ros2_messages(str(bag),
                                                           topics=[TOPIC_TRACKING_ERROR])]
    np.testing.assert_array_equal(np.array(z), res.z[:, 0])
    ev = list(read_ros2_messages(str(bag), topics=["/faults/events"]))
    assert len(ev) == 1
    kv = {v.key: v.value for v in ev[0].ros_msg.status[0].values}
    assert kv["actuator"] == "2" and kv["kind"] == "stuck" and float(kv["value"]) == 4.5


def test_plots_report_and_comparison(run, capsys):
    d, bag, res = run
    # a second run with other gains, for the side-by-side table
    sc2 = res.scenario.replace(controller=dict(res.scenario.to_dict()["controller"], K=[3.0]))
    bag2 = d / "k3.mcap"
    simulate_to(bag2, sc2)
    out = d / "cmp.json"
    md, html = d / "rep" / "report.md", d / "report.html"
    md.parent.mkdir()
    assert main(["analyze", str(bag), str(bag2), "--json", str(out), "--plots",
                 str(d / "figs"), "--report", str(md), "--quiet"]) == 0
    text = capsys.readouterr().out
    assert "metric" in text and "[2]" in text
    doc = json.loads(out.read_text())
    assert len(doc["runs"]) == 2
    rows = {row["metric"]: row["values"] for row in doc["comparison"]}
    assert rows["rms_z1"] == [doc["runs"][0]["rms_z1"], doc["runs"][1]["rms_z1"]]
    pngs = sorted(p.relative_to(d / "figs").as_posix() for p in (d / "figs").rglob("*.png"))
    for name in ("tracking_error", "commands", "outputs", "estimates", "lyapunov"):
        assert f"1_run/{name}.png" in pngs and f"2_k3/{name}.png" in pngs
    assert "overlay_tracking_error.png" in pngs and "overlay_lyapunov.png" in pngs
    body = md.read_text()
    assert "| rms_z1 |" in body and "Theorem 1 check" in body
    for line in body.splitlines():
        if line.startswith("!["):
            target = line.rsplit("](", 1)[1][:-1]
            assert (md.parent / target).exists(), target
    assert main(["analyze", str(bag), "--report", str(html), "--quiet"]) == 0
    h = html.read_text()
    assert h.startswith("<!DOCTYPE html>") and "<table>" in h and "data:image/png;base64," in h
    assert (d / "report_figures" / "lyapunov.png").exists()


def test_theorem_check_lists_interval_where_V_rises(run, tmp_path):
    """A bump injected into z between failures must be reported as a rise of W."""
    _, _, res = run
    bad = copy.copy(res)
    bad.z = res.z.copy()
    sel = (res.t > 1.0) & (res.t < 1.2)
    bad.z[sel, 0] += 0.5 * np.sin(np.pi * (res.t[sel] - 1.0) / 0.2)
    bag = tmp_path / "bump.mcap"
    write_simulation(bad, bag)
    r = analyze_file(bag)
    th = r["verdicts"]["theorem"]
    assert th["holds"] is False and r["theorem_holds"] is False
    assert [(v["t_start"], v["t_end"]) for v in th["violations"]] == [(0.0, 2.0)]
    assert th["violations"][0]["max_increase"] > th["violations"][0]["tolerance"]
    assert 1.0 < th["violations"][0]["t_of_max_increase"] <= 1.2
    # a stricter/looser tolerance is honoured
    assert analyze_file(bag, theorem_atol=1e3)["theorem_holds"] is True


def test_progress_is_reported(run):
    import io
    from hyst_adaptive.cli.analysis import _byte_progress
    _, bag, _ = run
    calls = []
    read_recording(bag, progress=lambda done, total: calls.append((done, total)))
    size = bag.stat().st_size
    assert calls and calls[-1] == (size, size)
    assert all(0 < d <= t == size for d, t in calls)
    buf = io.StringIO()
    rep = _byte_progress("run.mcap", stream=buf, every=0.0, min_size=0)
    rep(size // 2, size)
    read_recording(bag, progress=rep)
    text = buf.getvalue()
    assert "reading run.mcap:  50.0 %" in text and "reading run.mcap: 100.0 %" in text
    quiet = io.StringIO()                     # small files: no progress lines at all
    read_recording(bag, progress=_byte_progress("run.mcap", stream=quiet))
    assert quiet.getvalue() == ""


def test_projection_share_matches_the_controller(tmp_path):
    base = short_scenario(duration=2.0, dt=0.002)
    ctrl = dict(base.to_dict()["controller"], b_max=[0.78, 0.78])   # b_hat hits 0.78^2
    sc = base.replace(controller=ctrl)
    res = simulate_to(tmp_path / "proj.mcap", sc)
    assert res.projection.any()
    r = analyze_file(tmp_path / "proj.mcap")
    assert r["projection_active_share"] == pytest.approx(res.projection.mean(), abs=2.0 / res.samples)
    assert r["b_hat_within_bounds"] is True
    assert r["b_hat_range"][1] == pytest.approx(0.78 ** 2)
