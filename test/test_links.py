"""Link faults and the stale-input policy, without ROS (hyst_adaptive.core.links and simulate)."""
from __future__ import annotations

import math

import numpy as np
import pytest

from hyst_adaptive.core.config import ConfigError, load_scenario
from hyst_adaptive.core.links import (CommConfig, LinkBook, LinkError, LinkFault, LinkReceiver,
                                 link_index, link_names)
from hyst_adaptive.core.simulator import simulate
from stack_support import CONFIG

MS = 1_000_000


def _rx(faults=(), stale=0.003, hold=0.01, seed=0, initial=(0.0,)):
    comm = CommConfig(stale_after=stale, hold_for=hold, seed=seed).bind(2, 0.001)
    return LinkReceiver("plant_to_controller", 0, comm, initial, faults)


def test_policy_states_follow_the_age_of_the_data():
    rx = _rx()
    rx.offer(0, (1.0,), 0)
    seen = [(t, rx.poll(t * MS)) for t in range(0, 20)]
    states = {t: st for t, (_v, st, _a) in seen}
    assert all(states[t] == "fresh" for t in range(0, 4))          # age <= 3 ms
    assert all(states[t] == "held" for t in range(4, 14))          # <= 3 + 10 ms
    assert all(states[t] == "safe" for t in range(14, 20))
    assert seen[15][1][0] == (1.0,)                                # the last value is kept
    np.testing.assert_allclose(seen[15][1][2], 0.015, atol=1e-12)
    assert [(ns // MS, st) for ns, st, _ in rx.transitions] == [(4, "held"), (14, "safe")]
    rx.offer(19 * MS, (2.0,), 19 * MS)
    assert rx.poll(19 * MS)[:2] == ((2.0,), "fresh")
    np.testing.assert_allclose([rx.time_in["fresh"], rx.time_in["held"], rx.time_in["safe"]],
                               [0.004, 0.010, 0.005], atol=1e-12)


def test_delay_releases_each_sample_late_and_in_order():
    rx = _rx([LinkFault("plant_to_controller", 0.0, None, delay=0.005)], stale=0.01)
    got = []
    for k in range(12):
        rx.offer(k * MS, (float(k),), k * MS)
        (v,), st, age = rx.poll(k * MS)
        got.append((v, round(age, 6)))
    # nothing before 5 ms but the initial value, then sample k - 5 with an age of 5 ms
    assert got[:5] == [(0.0, k * 1e-3) for k in range(5)]
    assert got[5:] == [(float(k - 5), 0.005) for k in range(5, 12)]
    assert rx.counts()["delayed"] == 12 and rx.counts()["dropped"] == 0


@pytest.mark.parametrize("drop", [0.1, 0.5, 0.9])
def test_drop_probability_is_what_is_lost(drop):
    rx = _rx([LinkFault("plant_to_controller", 0.0, None, drop=drop)], hold=10.0)
    n = 20000
    for k in range(n):
        rx.offer(k * MS, (float(k),), k * MS)
        rx.poll(k * MS)
    # binomial: 4.5 standard deviations
    tol = 4.5 * math.sqrt(drop * (1 - drop) / n)
    np.testing.assert_allclose(rx.dropped / n, drop, atol=tol)


def test_losses_are_reproducible_by_seed_and_independent_per_link():
    def lost(seed, link_idx):
        comm = CommConfig(seed=seed).bind(2, 0.001)
        link = link_names(2)[link_idx]
        rx = LinkReceiver(link, link_idx, comm, (0.0,), [LinkFault(link, 0.0, None, drop=0.5)])
        out = []
        for k in range(200):
            before = rx.dropped
            rx.offer(k * MS, (0.0,), k * MS)
            out.append(rx.dropped > before)
        return out
    assert lost(1, 0) == lost(1, 0)
    assert lost(1, 0) != lost(2, 0)
    assert lost(1, 0) != lost(1, 1)


def test_outage_loses_everything_only_while_it_lasts():
    rx = _rx([LinkFault("plant_to_controller", 0.005, 0.003, drop=1.0)], stale=0.0015)
    states = []
    for k in range(12):
        rx.offer(k * MS, (float(k),), k * MS)
        states.append(rx.poll(k * MS)[1])
    assert rx.dropped == 3                                   # samples 5, 6, 7
    assert states[:5] == ["fresh"] * 5 and states[8:] == ["fresh"] * 4
    assert states[5:8] == ["fresh", "held", "held"]          # age 1, 2, 3 ms > 1.5 ms


def test_an_older_sample_never_replaces_a_newer_one():
    rx = _rx()
    rx.offer(5 * MS, (5.0,), 5 * MS)
    rx.offer(3 * MS, (3.0,), 6 * MS)                          # reordered by the network
    assert rx.poll(6 * MS)[0] == (5.0,)


@pytest.mark.parametrize("kw, match", [
    ({"link": "plant_to_actuator_1", "time": 0, "drop": 0.1}, "link must be"),
    ({"link": "plant_to_controller", "time": -1, "drop": 0.1}, "time"),
    ({"link": "plant_to_controller", "time": 0, "drop": 1.5}, "drop"),
    ({"link": "plant_to_controller", "time": 0, "delay": -0.1}, "delay"),
    ({"link": "plant_to_controller", "time": 0, "delay": 11.0}, "delay"),
    ({"link": "plant_to_controller", "time": 0}, "change nothing"),
    ({"link": "plant_to_controller", "time": 0, "drop": 0.1, "duration": 0}, "duration"),
    ({"link": "plant_to_controller", "time": math.nan, "drop": 0.1}, "not finite"),
    ({"link": "plant_to_controller", "time": 0, "drop": True}, "number"),
])
def test_link_fault_validation_names_the_field(kw, match):
    with pytest.raises(LinkError, match=match):
        LinkFault(**kw)


@pytest.mark.parametrize("comm, match", [
    ({"faults": [{"link": "controller_to_actuator_3", "time": 1, "drop": 0.1}]},
     r"communication.faults\[0\]: link 'controller_to_actuator_3' does not exist"),
    ({"faults": [{"link": "plant_to_controller", "time": 1, "outage": True, "drop": 0.2}]},
     "outage loses every message"),
    ({"faults": [{"link": "plant_to_controller", "time": 1, "duration": 2, "drop": 0.2},
                 {"link": "plant_to_controller", "time": 2, "delay": 0.01}]},
     r"faults\[1\]: overlaps .*faults\[0\]"),
    ({"faults": [{"link": "plant_to_controller", "time": 1, "lag": 0.2}]}, "unknown key.*lag"),
    ({"safe_command": [0.0]}, "safe_command: give one u_c per actuator"),
    ({"stale_after": -0.1}, "stale_after"),
    ({"hold_for": "long"}, "hold_for: must be a number"),
    ({"seed": 1.5}, "seed"),
    ({"faults": {"link": "plant_to_controller"}}, "faults: must be a list"),
    ({"deadline": 1}, "unknown key"),
])
def test_communication_section_errors_name_the_field(comm, match):
    sc = load_scenario(CONFIG)
    with pytest.raises(ConfigError, match=match):
        sc.replace(communication=comm)


def test_communication_defaults_and_round_trip():
    sc = load_scenario(CONFIG)
    assert sc.comm.stale_after == pytest.approx(3 * sc.simulation.dt)
    assert sc.comm.safe_command == (0.0, 0.0)
    sc2 = sc.replace(communication={"safe_command": 0.5, "faults": [
        {"link": "plant_to_controller", "time": 1, "duration": 0.5, "outage": True}]})
    assert sc2.comm.safe_command == (0.5, 0.5)
    again = type(sc2).from_dict(sc2.to_dict())
    assert again.comm == sc2.comm
    # the default follows dt when dt changes
    assert sc.replace(dt=0.002).comm.stale_after == pytest.approx(0.006)


def test_link_book_takes_over_and_clears():
    f0 = LinkFault("plant_to_controller", 1.0, 2.0, drop=0.5)
    book = LinkBook(2, [f0])
    new = book.request(LinkFault("plant_to_controller", 0.0, None, delay=0.01,
                                 source="service"), 1.5)
    assert new.time == 1.5                                   # moved to now
    assert [(f.time, f.end) for f in book.faults] == [(1.0, 1.5), (1.5, math.inf)]
    assert book.clear("plant_to_controller", 2.0) == new
    assert book.faults[-1].end == pytest.approx(2.0)
    assert book.clear("plant_to_controller", 3.0) is None
    with pytest.raises(LinkError, match="does not exist"):
        book.clear("controller_to_actuator_7", 3.0)


def test_link_index():
    assert [link_index(n, 3) for n in link_names(3)] == [0, 1, 2, 3]
    with pytest.raises(LinkError, match="does not exist"):
        link_index("controller_to_actuator_4", 3)


# ----------------------------------------------------------------------------- simulate
def _short(**comm):
    return load_scenario(CONFIG).replace(duration=3.0, communication=comm)


def test_healthy_links_change_nothing():
    """A link fault that never starts inside the run leaves simulate bit for bit unchanged."""
    ref = simulate(_short())
    late = simulate(_short(faults=[{"link": "plant_to_controller", "time": 2.9995,
                                    "drop": 0.5}]).replace(duration=2.999))
    np.testing.assert_array_equal(late.z, ref.z[:len(late.z)])
    np.testing.assert_array_equal(late.estimates, ref.estimates[:len(late.z)])


def test_state_outage_freezes_adaptation_then_commands_the_safe_value():
    sc = _short(hold_for=0.05, safe_command=[0.25, -0.5],
                faults=[{"link": "plant_to_controller", "time": 1.0, "duration": 0.5,
                         "outage": True}])
    res = simulate(sc)
    t = res.t
    held = (t > 1.0035) & (t <= 1.053)
    safe = (t > 1.0535) & (t < 1.4995)
    assert held.any() and safe.any()
    # adaptation frozen while held and safe: estimates constant
    est = res.estimates[(t > 1.0035) & (t < 1.4995)]
    np.testing.assert_array_equal(est, np.broadcast_to(est[0], est.shape))
    np.testing.assert_array_equal(res.uc[safe], np.broadcast_to([0.25, -0.5],
                                                                res.uc[safe].shape))
    states = [(round(e["t"], 6), e["state"]) for e in res.link_events if e["event"] == "state"]
    # the sample of t = 1.0 is the first lost: 0.999 s is the newest until 1.5 s
    assert states == [(1.003, "held"), (1.053, "safe"), (1.5, "fresh")]


def test_command_outage_moves_the_actuator_to_its_safe_command():
    sc = _short(hold_for=0.02, safe_command=[0.0, 0.0],
                faults=[{"link": "controller_to_actuator_1", "time": 1.0, "duration": 0.3,
                         "outage": True}])
    res = simulate(sc)
    from hyst_adaptive.core.hysteresis import BacklashHysteresis
    a = sc.actuators[0]
    # replay actuator 1's input: command, held command, then the safe 0 from 1.0235 s on
    k0 = int(round(1.0 / sc.simulation.dt))
    h = BacklashHysteresis(a.alpha, a.c, a.B1, a.uc0, a.v0)
    v = []
    for k, t in enumerate(res.t):
        if 1.0 - 1e-9 <= t < 1.3 - 1e-9:
            age = t - res.t[k0 - 1]
            uc = 0.0 if age > 0.003 + 0.02 + 1e-9 else res.uc[k0 - 1, 0]
        else:
            uc = res.uc[k, 0]
        v.append(h.step(uc))
    np.testing.assert_allclose(res.v[:, 0], v, rtol=0, atol=1e-12)


def test_same_seed_same_run_other_seed_other_losses():
    faults = [{"link": "plant_to_controller", "time": 0.5, "duration": 1.0, "drop": 0.4}]
    a = simulate(_short(seed=3, faults=faults))
    b = simulate(_short(seed=3, faults=faults))
    c = simulate(_short(seed=4, faults=faults))
    np.testing.assert_array_equal(a.z, b.z)
    assert not np.array_equal(a.z, c.z)


def test_link_events_survive_the_recording(tmp_path):
    from hyst_adaptive.record import read_recording, write_simulation
    res = simulate(_short(faults=[{"link": "plant_to_controller", "time": 0.5, "duration": 0.2,
                                   "drop": 0.6}]))
    write_simulation(res, tmp_path / "l.mcap")
    rec = read_recording(tmp_path / "l.mcap")
    assert len(rec.link_events) == len(res.link_events) > 3
    for got, want in zip(rec.link_events, res.link_events):
        assert got.keys() >= want.keys()          # (the reader adds log_ns, level, message)
        for k, v in want.items():
            if isinstance(v, float):
                np.testing.assert_allclose(got[k], v, rtol=0, atol=1e-9)
            else:
                assert got[k] == v


# ----------------------------------------------------------------------------- CLI
@pytest.mark.parametrize("argv, match", [
    (["inject"], "give --actuator I"),
    (["inject", "--link", "plant_to_controller"], "needs --drop P"),
    (["inject", "--link", "plant_to_controller", "--drop", "0.2", "--actuator", "1"],
     "not actuator options"),
    (["inject", "--link", "plant_to_controller", "--outage", "0.5", "--drop", "0.2"],
     "burst of S seconds"),
    (["inject", "--link", "plant_to_controller", "--clear", "--delay", "0.01"], "--clear takes no"),
])
def test_inject_link_arguments_are_checked_before_any_call(argv, match, capsys):
    from hyst_adaptive.cli import main
    assert main(argv) == 2
    assert match in capsys.readouterr().err


def test_faults_listing_shows_links():
    from hyst_adaptive.cli.stack import _format_health
    h = {"t": 6.0, "mode": "realtime", "refused_requests": 0, "actuators": [
        {"actuator": 1, "state": "normal"}],
        "links": [dict(LinkFault("plant_to_controller", 5.0, 2.0, drop=0.3).to_dict(),
                       source="service", kind="degraded", in_effect=True),
                  dict(LinkFault("controller_to_actuator_1", 7.0, None, drop=1.0).to_dict(),
                       source="schedule", kind="outage", in_effect=False)]}
    text = _format_health(h)
    assert "link plant_to_controller: drop 0.3 from t = 5 s for 2 s (service)  [in effect]" in text
    assert "link controller_to_actuator_1: outage from t = 7 s to the end (schedule)" in text


def test_analysis_reports_stale_time_per_link_and_draws_it(tmp_path):
    from hyst_adaptive.analysis import analyze_file
    from hyst_adaptive.analysis.run import load_run
    from hyst_adaptive.analysis.figures import plot_recording
    from hyst_adaptive.record import write_simulation
    sc = _short(hold_for=0.05, faults=[{"link": "plant_to_controller", "time": 1.0,
                                        "duration": 0.3, "outage": True}])
    res = simulate(sc)
    write_simulation(res, tmp_path / "o.mcap")
    r = analyze_file(tmp_path / "o.mcap")
    L = r["links"]["links"]["plant_to_controller"]
    # held from 1.003 to 1.053 s, safe to the end of the outage at 1.3 s (then fresh at once)
    np.testing.assert_allclose([L["time_held_s"], L["time_safe_s"]], [0.05, 0.247], atol=1e-9)
    assert L["stale_episodes"] == 1 and L["faults"][0]["kind"] == "outage"
    np.testing.assert_allclose(L["faults"][0]["time_stale_s"], 0.297, atol=1e-9)
    assert r["links"]["links"]["controller_to_actuator_1"]["time_stale_s"] == 0.0
    tt = r["links"]["true_tracking"]
    assert tt["rms_during_link_faults"] > tt["rms_outside_link_faults"] > 0
    files = [p.name for p, _ in plot_recording(tmp_path / "fig", load_run(tmp_path / "o.mcap"))]
    assert "links.png" in files and (tmp_path / "fig" / "links.png").stat().st_size > 10_000
