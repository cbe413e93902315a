"""Truncated recordings, wrong files, missing topics; the bag is never written."""
import hashlib
import json
import os

import pytest
from mcap.writer import Writer as McapWriter

from hyst_adaptive.analysis.analyze import analyze_file
from hyst_adaptive.record import read_recording
from hyst_adaptive.analysis.synth import short_scenario, simulate_to, write_stamped
from hyst_adaptive.cli import main
from hyst_adaptive.record import TOPIC_COMMAND, TOPIC_TRACKING_ERROR, RecordingError


def _earlier_realisation(sc):
    """These checks were calibrated on the earlier default realisation (tanh eps 0.005, dead zone
    |z_n| <= 0.0025 on every law: a chattering command at dt = 2 ms, and this file layout); pinned
    so that they keep testing the analysis, not the shipped tuning (docs/adaptation.md)."""
    c = sc.to_dict()["controller"]
    c["sign"] = {"mode": "tanh", "epsilon": 0.005}
    c["robust"] = {"dead_zone": 0.0025, "dead_zone_on": "z_n"}
    return sc.replace(controller=c)


@pytest.fixture(scope="module")
def bag(tmp_path_factory):
    d = tmp_path_factory.mktemp("robust")
    path = d / "run.mcap"
    res = simulate_to(path, _earlier_realisation(short_scenario(duration=4.0, dt=0.002)))
    return path, res


def _digest(path):
    st = os.stat(path)
    return hashlib.sha256(path.read_bytes()).hexdigest(), st.st_size, st.st_mtime_ns


# The 4 s bag (1 MiB chunks, zstd) has two chunks, the first ending at ~31 % of the file: these
# cuts keep the first chunk. The mcap library yields a chunk's messages only once the whole chunk
# has been read, so a cut chunk's messages are lost (see test_cut_inside_the_first_chunk).
@pytest.mark.parametrize("fraction", [0.35, 0.6])
def test_truncated_recording_is_analysed_as_far_as_it_goes(bag, tmp_path, fraction, capsys):
    path, res = bag
    data = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[:int(len(data) * fraction)])
    r = analyze_file(cut)
    assert r["truncated"] is True and r["complete"] is False and r["clean_finish"] is False
    tr = r["truncation"]
    assert tr["file_size"] == cut.stat().st_size and 0 < tr["offset"] <= tr["file_size"]
    assert tr["reason"]
    assert 0 < r["samples"] < res.samples
    assert r["t_end"] == pytest.approx(res.t[r["samples"] - 1])
    # values up to the cut are the full run's values
    full = read_recording(path)
    part = read_recording(cut)
    n = part[TOPIC_TRACKING_ERROR].count
    assert (part[TOPIC_TRACKING_ERROR].values == full[TOPIC_TRACKING_ERROR].values[:n]).all()
    # CLI: exit 0, says truncated and where, in the table, the JSON and the report
    js, md = tmp_path / "a.json", tmp_path / "r.md"
    assert main(["analyze", str(cut), "--json", str(js), "--report", str(md), "--quiet"]) == 0
    out = capsys.readouterr()
    assert "TRUNCATED at byte" in out.out and "truncated" in out.err
    assert json.loads(js.read_text())["runs"][0]["truncation"]["offset"] == tr["offset"]
    assert "truncated" in md.read_text() and str(tr["offset"]) in md.read_text()


def test_cut_inside_the_first_chunk_is_a_clear_error(bag, tmp_path):
    path, _ = bag
    data = path.read_bytes()
    cut = tmp_path / "cut15.mcap"
    cut.write_bytes(data[:int(len(data) * 0.15)])   # metadata complete, first chunk cut off
    rec = read_recording(cut)
    assert rec.truncated and rec.message_count == 0 and "cut off" in rec.truncation["reason"]
    assert rec.metadata and 0 < rec.truncation["offset"] < len(data) * 0.15
    with pytest.raises(RecordingError, match="lacks topic.*truncated at byte .*chunk cut off"):
        analyze_file(cut)


def test_cut_in_summary_keeps_all_data(bag, tmp_path):
    path, res = bag
    data = path.read_bytes()
    cut = tmp_path / "nofooter.mcap"
    cut.write_bytes(data[:-30])              # footer and closing magic gone
    r = analyze_file(cut)
    assert r["truncated"] and r["samples"] == res.samples
    assert r["truncation"]["data_section_complete"] is True
    assert r["clean_finish"] is True         # the end record is in the data section


def test_cut_before_metadata_is_a_clear_error(bag, tmp_path):
    path, _ = bag
    cut = tmp_path / "tiny.mcap"
    cut.write_bytes(path.read_bytes()[:40])
    with pytest.raises(RecordingError, match="truncated at byte .* before the 'hyst_adaptive'"):
        analyze_file(cut)


def test_wrong_files_give_clear_errors(tmp_path, capsys):
    txt = tmp_path / "notes.mcap"
    txt.write_text("hello, not a bag\n")
    with pytest.raises(RecordingError, match="not an MCAP file"):
        analyze_file(txt)
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    with pytest.raises(RecordingError, match="not an MCAP file"):
        analyze_file(empty)
    with pytest.raises(RecordingError, match="no such file"):
        analyze_file(tmp_path / "missing.mcap")
    with pytest.raises(RecordingError, match="directory"):
        analyze_file(tmp_path)
    # a valid MCAP that is not a hyst_adaptive recording
    other = tmp_path / "other.mcap"
    with open(other, "wb") as fh:
        w = McapWriter(fh)
        w.start(profile="ros2", library="test")
        sid = w.register_schema("std_msgs/msg/String", "ros2msg", b"string data")
        cid = w.register_channel("/chatter", "cdr", sid)
        w.add_message(cid, log_time=1, publish_time=1, data=b"\x00\x01\x00\x00\x03\x00\x00\x00hi\x00")
        w.add_metadata("something_else", {"k": "v"})
        w.finish()
    with pytest.raises(RecordingError, match="not a hyst_adaptive recording .*something_else"):
        analyze_file(other)
    assert main(["analyze", str(other), "--quiet"]) == 2
    assert "not a hyst_adaptive recording" in capsys.readouterr().err


def test_missing_topic_is_named(bag, tmp_path):
    _, res = bag
    from hyst_adaptive.record import TOPIC_CLOCK, TOPIC_ESTIMATES, TOPIC_STATE, actuator_topic
    keep = {TOPIC_CLOCK, TOPIC_STATE, TOPIC_TRACKING_ERROR, TOPIC_ESTIMATES,
            actuator_topic(1), actuator_topic(2)}
    p = write_stamped(tmp_path / "nocmd.mcap", res, topics=keep)
    with pytest.raises(RecordingError, match=f"lacks topic\\(s\\) {TOPIC_COMMAND} "):
        analyze_file(p)


def test_bag_is_never_written(bag, tmp_path, capsys):
    path, _ = bag
    before = _digest(path)
    assert main(["analyze", str(path), "--json", str(tmp_path / "x.json"), "--plots",
                 str(tmp_path / "f"), "--report", str(tmp_path / "x.html"), "--quiet"]) == 0
    # refusing to overwrite the recording with the outputs
    assert main(["analyze", str(path), "--json", str(path), "--quiet"]) == 2
    assert main(["analyze", str(path), "--report", str(path), "--quiet"]) == 2
    capsys.readouterr()
    assert _digest(path) == before


def test_diverged_and_nonfinite_runs_are_not_bounded(bag, tmp_path, capsys):
    import copy

    import numpy as np

    from hyst_adaptive.record import write_simulation
    _, res = bag
    div = copy.copy(res)
    div.diverged_at = 3.5
    p = write_simulation(div, tmp_path / "div.mcap")
    r = analyze_file(p)
    assert r["bounded"] is False and r["verdicts"]["bounded"]["marked_diverged"] is True
    assert r["verdicts"]["bounded"]["diverged_at"] == 3.5
    bad = copy.copy(res)
    bad.z = res.z.copy()
    bad.z[-5:, 0] = np.nan
    bad.uc = res.uc.copy()
    bad.uc[-1, 1] = np.inf
    p2 = write_simulation(bad, tmp_path / "nan.mcap")
    js = tmp_path / "nan.json"
    assert main(["analyze", str(p), str(p2), "--json", str(js), "--quiet"]) == 3
    capsys.readouterr()
    r2 = json.loads(js.read_text())["runs"][1]          # strict JSON: NaN written as null
    assert r2["bounded"] is False
    assert {"z1", "uc2"} <= set(r2["verdicts"]["bounded"]["nonfinite"])
    assert r2["rms_z1"] is None and r2["tv_uc_per_s"][1] is None


def test_growth_rule_flags_exponential_not_linear_drift(bag, tmp_path):
    import copy

    import numpy as np

    from hyst_adaptive.record import write_simulation
    _, res = bag
    names = res.estimate_names
    drift = copy.copy(res)
    drift.estimates = res.estimates.copy()
    t = res.t
    drift.estimates[:, names.index("kappa_hat_1")] += 0.1 * np.exp(3 * np.clip(t - 2, 0, None))
    drift.estimates[:, names.index("D_hat")] += 0.5 * t          # linear creep: allowed
    r = analyze_file(write_simulation(drift, tmp_path / "drift.mcap"))
    bv = r["verdicts"]["bounded"]
    assert r["bounded"] is False and bv["finite_and_below_limit"] is True
    assert "kappa_hat_1" in bv["growing"] and "D_hat" not in bv["growing"]
    assert bv["growth_segment"] == [2.0, 4.0] and bv["growth_checked"] is True
    assert 1.0 < bv["growth_ratio"]["D_hat"] < 2.0
