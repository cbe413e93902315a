"""Old recordings stay readable: a format-1 file written before the package was split into
layers (test/data/paper_stuck_links_v1_pre_layers.mcap: ``simulate`` of paper_stuck_links at
dt = 10 ms for 6 s, by the pre-layers code) reads the same today, and today's writer writes the
same run again, message for message, but for the one change of format 2: the estimates stamped
t_k are those the law used at t_k, where format 1 held the values after that sample's update."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from hyst_adaptive.core.config import Scenario
from hyst_adaptive.core.simulator import simulate
from hyst_adaptive.core.timebase import time_ns
from hyst_adaptive.analysis.run import load_run
from hyst_adaptive.record import FORMAT_VERSION, read_recording, write_simulation

OLD = Path(__file__).parent / "data" / "paper_stuck_links_v1_pre_layers.mcap"


@pytest.fixture(scope="module")
def old():
    return read_recording(OLD)


def test_pre_layers_recording_reads_the_same(old):
    assert old.metadata["format_version"] == "1" and old.end["complete"] == "true"
    res = simulate(Scenario.from_dict(old.scenario_dict))
    # the same run again: every signal to the bit, every event (the math did not move)
    for topic, want in (("/plant/state", res.x), ("/controller/tracking_error", res.z),
                        ("/controller/command", res.uc), ("/reference", res.r)):
        np.testing.assert_array_equal(old[topic].values, want, err_msg=topic)
    # format 1: the estimates after each sample's update, theta_hat(t_k+1) at t_k ...
    np.testing.assert_array_equal(old["/controller/estimates"].values[:-1], res.estimates[1:])
    # ... which the analysis shifts back: each sample then holds what the law used there
    np.testing.assert_array_equal(load_run(OLD).est, res.estimates)
    for i in range(res.scenario.m):
        np.testing.assert_array_equal(old[f"/actuator_{i + 1}/output"].values,
                                      np.column_stack([res.u[:, i], res.v[:, i]]))
    np.testing.assert_array_equal(old["/clock"].stamp_ns, [time_ns(t) for t in res.t])
    keys = ("t", "step", "actuator", "kind", "value", "rho", "u_stuck", "source")
    assert [tuple(e[k] for k in keys) for e in old.events] == \
        [tuple(e[k] for k in keys) for e in res.events] == [(2.0, 200, 2, "stuck", 4.5, 0.0,
                                                              4.5, "schedule")]
    assert len(old.link_events) == len(res.link_events) == 37
    for got, want in zip(old.link_events, res.link_events):
        for k, v in want.items():
            assert got[k] == (pytest.approx(v, abs=1e-9) if isinstance(v, float) else v), k


def test_todays_writer_writes_the_same_messages(old, tmp_path):
    res = simulate(Scenario.from_dict(old.scenario_dict))
    new = read_recording(write_simulation(res, tmp_path / "new.mcap"))
    assert new.metadata["format_version"] == FORMAT_VERSION == "2"
    # format 2 adds /controller/adaptation (one message per sample); the rest is unchanged
    assert sorted(new.topics) == sorted([*old.topics, "/controller/adaptation"])
    assert new.message_count == old.message_count + res.samples
    assert new["/controller/adaptation"].count == res.samples
    for topic, tc in old.topics.items():
        nc = new[topic]
        assert (nc.datatype, nc.names, nc.count) == (tc.datatype, tc.names, tc.count), topic
        np.testing.assert_array_equal(nc.log_ns, tc.log_ns)
        np.testing.assert_array_equal(nc.stamp_ns, tc.stamp_ns)
        if topic == "/controller/estimates":
            np.testing.assert_array_equal(nc.values[1:], tc.values[:-1])     # one sample later
        elif tc.values is not None:
            np.testing.assert_array_equal(nc.values, tc.values)
    assert {k: v for k, v in new.end.items()} == {k: v for k, v in old.end.items()}


def test_a_future_format_version_is_refused_naming_it(tmp_path, capsys):
    """A file of a newer format than this code reads (here 3) is refused with the version
    named, by the reader, by replay's raw reader and by ``analyze`` (exit 2), not read as
    if it were format 2."""
    from hyst_adaptive.analysis.synth import short_scenario
    from hyst_adaptive.cli import main
    from hyst_adaptive.record import (CLOCK, READABLE_FORMAT_VERSIONS, TOPIC_CLOCK,
                                      RecordingError, RecordingWriter, encode_clock,
                                      read_raw_messages)
    assert "3" not in READABLE_FORMAT_VERSIONS
    future = tmp_path / "future.mcap"
    w = RecordingWriter(future, short_scenario(duration=0.05, dt=0.01).to_dict(), "simulate",
                        extra={"format_version": "3", "mode": "simulate"})
    w.write_raw(TOPIC_CLOCK, CLOCK, encode_clock(0), 0)
    w.close({"complete": "true"})
    for read in (read_recording, read_raw_messages):
        with pytest.raises(RecordingError, match=r"format version '3' is unknown .* reads "
                                                 r"versions 1, 2"):
            read(future)
    assert main(["analyze", str(future)]) == 2
    assert "recording format version '3'" in capsys.readouterr().err
