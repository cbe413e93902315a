"""Timing analysis on recordings with wall-clock publish/receive stamps (realtime-like)."""
import pytest

from hyst_adaptive.analysis.analyze import analyze_file
from hyst_adaptive.analysis.synth import short_scenario, write_stamped
from hyst_adaptive.record import TOPIC_COMMAND, TOPIC_STATE
from hyst_adaptive.core.simulator import simulate


@pytest.fixture(scope="module")
def result():
    return simulate(short_scenario(duration=1.0, dt=0.002, faults=[
        {"actuator": 2, "time": 0.5, "stuck": 4.5}]))


def test_rates_periods_missed_and_duplicated(result, tmp_path):
    p = write_stamped(tmp_path / "rt.mcap", result, drop=(100, 101, 300), duplicate=(200,))
    r = analyze_file(p)
    st = r["timing"]["topics"][TOPIC_STATE]
    assert st["count"] == result.samples - 3 + 1
    assert st["missed_steps"] == 3 and st["duplicated"] == 1
    assert st["rate_hz"] == pytest.approx((result.samples - 3 - 1) / 1.0)
    assert st["period_stamp_s"]["p50"] == pytest.approx(0.002)
    assert st["period_stamp_s"]["max"] == pytest.approx(0.006)     # two steps missing in a row
    assert st["period_log_s"]["p50"] == pytest.approx(0.002, abs=2e-4)
    assert st["off_grid"] == 0
    # the control metrics use each sample once
    assert r["samples"] == result.samples - 3


def test_latency_from_publish_stamps(result, tmp_path):
    p = write_stamped(tmp_path / "lat.mcap", result, state_lat=1e-4, cmd_lat=4e-4,
                      out_lat=9e-4, jitter=1e-6)
    lat = analyze_file(p)["timing"]["latency"]
    assert lat["available"] is True and lat["basis"] == "publish_time"
    assert lat["state_to_command"]["p50"] == pytest.approx(3e-4, abs=1e-5)
    assert lat["state_to_command"]["samples"] == result.samples
    assert lat["command_to_output"]["p99"] == pytest.approx(5e-4, abs=1e-5)
    assert lat["state_to_output"]["max"] == pytest.approx(8e-4, abs=1e-5)
    assert "command_to_output_1" in lat and "command_to_output_2" in lat
    rt = analyze_file(p)["timing"]["topics"][TOPIC_COMMAND]
    assert rt["arrival_jitter_s"]["max"] < 1e-5


def test_no_latency_for_sim_time_recordings(result, tmp_path):
    from hyst_adaptive.record import write_simulation
    p = write_simulation(result, tmp_path / "sim.mcap")
    lat = analyze_file(p)["timing"]["latency"]
    assert lat["available"] is False and "sim-time" in lat["reason"]


def test_realtime_node_stamps_data_age_latency_and_zoh_alignment(result, tmp_path):
    """Realtime stack: each node stamps its own tick; latency = age of the newest input."""
    p = write_stamped(tmp_path / "rt_nodes.mcap", result, state_lat=1e-4, cmd_lat=4e-4,
                      out_lat=9e-4, recv_lat=2e-4, jitter=1e-6, node_stamps=True)
    r = analyze_file(p)
    lat = r["timing"]["latency"]
    assert lat["available"] is True and lat["method"] == "data_age"
    assert lat["state_to_command"]["p50"] == pytest.approx(3e-4, abs=1e-5)
    assert lat["command_to_output"]["p50"] == pytest.approx(5e-4, abs=1e-5)
    assert lat["state_to_output"]["p99"] == pytest.approx(8e-4, abs=1e-5)
    st = r["timing"]["topics"][TOPIC_STATE]
    assert st["log_minus_stamp_s"]["p50"] == pytest.approx(2e-4, abs=1e-6)
    assert st["missed_steps"] == 0 and st["off_grid"] > 0
    # controller topics define the grid; the plant and actuators are held (ZOH) onto it
    assert r["alignment"][TOPIC_COMMAND] == "exact" and r["alignment"][TOPIC_STATE] == "zoh"
    assert r["samples"] == result.samples
    assert r["rms_z1"] == pytest.approx(analyze_file(write_stamped(
        tmp_path / "m.mcap", result))["rms_z1"], rel=1e-3)
