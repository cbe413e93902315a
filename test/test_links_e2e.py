"""Realtime, separate processes: a scheduled burst outage on the state link and a lossy command
link requested with `hyst-adaptive inject --link` both land in the recording; the controller
holds, then commands the safe value, and `analyze` reports the time stale per link."""
from __future__ import annotations

import subprocess
import threading

import numpy as np
import pytest
import yaml

pytest.importorskip("rclpy")

from stack_support import (CONFIG, PYTHON, env_for, isolate, set_parameters,  # noqa: E402
                           tolerant_realtime_config)

pytestmark = pytest.mark.timeout(400)

# before actuator 2 sticks (moved to STUCK_AT): with a stuck actuator pushing, a safe command 0
# is a large transient, and a realtime loop on a loaded machine may then not recover (not the
# point)
OUTAGE = (1.0, 1.2)           # start, duration [s]
STUCK_AT = 3.0
HOLD = 0.1
# how late a realtime reaction may be stamped: a whole-machine stall of 0.33 s was seen on CI
# (docs/testing.md); the watchdog's own latency is a few ms
SLACK = 1.0
DURATION_LS = 6.0             # s of the lockstep run
INJECT_AT = 8.0               # run time [s]: the request is made before the run starts


def _inject(report: dict, key: str, dom: int, args: list) -> None:
    """`hyst-adaptive inject ARGS` in its own process, as a user without ros2cli runs it:
    report[key] = (exit status, output); an exception goes to report["error"]."""
    try:
        p = subprocess.run([str(PYTHON), "-m", "hyst_adaptive.cli", "inject", *args,
                            "--domain-id", str(dom), "--timeout", "150"],
                           env=env_for(dom), capture_output=True, text=True, timeout=200)
        report[key] = (p.returncode, p.stdout + p.stderr)
    except Exception as exc:     # reported by the test's assertions
        report["error"] = repr(exc)


def _scenario(tmp_path):
    d = yaml.safe_load(tolerant_realtime_config(tmp_path).read_text())
    d["name"] = "links_e2e"
    d["simulation"].update(dt=0.002, duration=12.0)
    for f in d["faults"]:
        f["time"] = STUCK_AT
    d["communication"] = {"hold_for": HOLD, "safe_command": [0.0, 0.0], "faults": [
        {"link": "plant_to_controller", "time": OUTAGE[0], "duration": OUTAGE[1],
         "outage": True}]}
    path = tmp_path / "links_e2e.yaml"
    path.write_text(yaml.safe_dump(d, sort_keys=False))
    return path


def test_realtime_link_outage_and_injected_loss(tmp_path, monkeypatch):
    from hyst_adaptive.analysis import analyze_file
    from hyst_adaptive.stack.launcher import launch_stack
    from hyst_adaptive.record import TOPIC_COMMAND, read_recording
    dom = isolate(monkeypatch)
    out = tmp_path / "links.mcap"
    report = {}

    def run(key, args):
        _inject(report, key, dom, args)
    # The requests go out while the stack starts, so the injector usually takes them before
    # t = 0; on a loaded machine the client's discovery can take longer than INJECT_AT, and
    # then --or-now makes the fault start when it is accepted (what we check is that a
    # requested link fault lands in the recording where the injector says it does)
    threads = [threading.Thread(target=run, args=(key, args), daemon=True) for key, args in (
        ("inject", ["--link", "controller_to_actuator_1", "--drop", "0.5",
                    "--at", str(INJECT_AT), "--duration", "1.0", "--or-now"]),
        ("bad", ["--link", "controller_to_actuator_9", "--drop", "0.5"]))]
    for th in threads:
        th.start()
    res = launch_stack(_scenario(tmp_path), mode="realtime", out=out,
                       log_dir=tmp_path / "logs", summary=False)
    for th in threads:
        th.join(timeout=200)
    assert "error" not in report, report
    assert report["inject"][0] == 0, report["inject"]
    assert "accepted: link controller_to_actuator_1" in report["inject"][1]
    assert report["bad"][0] == 1 and "does not exist" in report["bad"][1], report["bad"]
    assert res.status in (0, 3, 5), res.message       # 3, 5: verdicts, not a crash

    rec = read_recording(out)
    faults = {(e["link"], e["phase"], e["source"]): e["t"] for e in rec.link_events
              if e["event"] == "fault"}
    np.testing.assert_allclose(faults[("plant_to_controller", "start", "schedule")], OUTAGE[0],
                               atol=1e-9)
    np.testing.assert_allclose(faults[("plant_to_controller", "end", "schedule")], sum(OUTAGE),
                               atol=1e-9)
    t_inj = faults[("controller_to_actuator_1", "start", "service")]
    if "injected now instead" in report["inject"][1]:
        assert INJECT_AT <= t_inj < 12.0, (t_inj, report["inject"])
    else:
        np.testing.assert_allclose(t_inj, INJECT_AT, atol=1e-9)
    # the controller's input: stale (held) once no state came for stale_after, safe hold_for
    # later. On a loaded machine the input can already be held when the outage starts (late
    # states), so the hold that leads to the safe command is the last one before it
    trans = [(e["t"], e["state"]) for e in rec.link_events
             if e["event"] == "state" and e["link"] == "plant_to_controller"]
    end = OUTAGE[0] + OUTAGE[1]
    safe = next(t for t, s in trans if s == "safe" and OUTAGE[0] < t <= end + SLACK)
    held = max(t for t, s in trans if s == "held" and t <= safe)
    assert not [t for t, s in trans if s == "fresh" and held < t < safe], trans
    # safe once the newest state (sampled before the outage) is stale_after + hold_for old:
    # never earlier than hold_for after the outage start (less one period: that state may be a
    # sample older), later only by a late tick (SLACK). The hold itself is seen at a poll,
    # which a loaded machine can delay, so safe - held can be a little under hold_for
    assert held < OUTAGE[0] + SLACK, trans
    assert OUTAGE[0] + HOLD - 0.002 <= safe <= held + HOLD + SLACK, (held, safe)
    cmd = rec[TOPIC_COMMAND]
    # the poll that saw the input go safe published the safe command at that instant (stamped
    # `safe`), so there is at least that one however few ticks a loaded machine lets the
    # controller run (~135 at 2 ms when none is missed); no state stamped inside the outage
    # gets through, so every command from then to its end is the safe one
    during = (cmd.t >= safe - 1e-6) & (cmd.t < max(end - 0.01, safe + 1e-6))
    assert during.sum() >= 1, (safe, cmd.t[(cmd.t > OUTAGE[0]) & (cmd.t < end + 0.1)])
    np.testing.assert_array_equal(cmd.values[during], 0.0)       # the safe command

    r = analyze_file(out)
    L = r["links"]["links"]
    # inside the outage: stale from stale_after (3 dt) after its start to its end
    (outage,) = L["plant_to_controller"]["faults"]
    np.testing.assert_allclose(outage["time_stale_s"], OUTAGE[1] - 0.006, atol=SLACK)
    # safe from hold_for after the hold to the end of the outage (a late tick: SLACK)
    assert L["plant_to_controller"]["time_safe_s"] >= OUTAGE[1] - HOLD - SLACK
    assert L["controller_to_actuator_1"]["faults"][0]["source"] == "service"
    assert L["controller_to_actuator_1"]["faults"][0]["time_stale_s"] > 0.0


def test_lockstep_runtime_injection_across_processes_equals_simulate(tmp_path, monkeypatch):
    """Six processes in paced lockstep; an actuator fault and a link fault requested mid-run with
    `hyst-adaptive inject` land on deterministic samples: the recording equals `simulate` of the
    scenario with both faults scheduled where the recorded events say they took effect."""
    from hyst_adaptive.core.config import load_scenario
    from hyst_adaptive.stack.launcher import launch_stack
    from hyst_adaptive.record import (TOPIC_COMMAND, TOPIC_ESTIMATES, TOPIC_TRACKING_ERROR,
                                         read_recording)
    from hyst_adaptive.core.simulator import simulate
    dom = isolate(monkeypatch)
    out = tmp_path / "lockstep.mcap"
    report = {}

    def run(key, args):
        _inject(report, key, dom, args)
    threads = []

    def on_running(_res):
        def both():
            run("actuator", ["--actuator", "1", "--rho", "0.5"])
            run("link", ["--link", "plant_to_controller", "--drop", "0.4", "--delay", "0.002",
                         "--duration", "0.5"])
            # both requests are in: the rest of the run as fast as it goes
            report["speed"] = set_parameters("/plant", {"real_time_factor": 0.0})
        th = threading.Thread(target=both, daemon=True)
        th.start()
        threads.append(th)
    # paced at 1/20 of real time until both requests are in (a new client needs seconds to
    # discover the injector here; the run lasts 120 s of wall time at this pace), so that they
    # always arrive mid-run; then at full speed
    res = launch_stack(CONFIG, out=out, duration=DURATION_LS, real_time_factor=0.05,
                       on_running=on_running, log_dir=tmp_path / "logs", summary=False)
    for th in threads:
        th.join(timeout=200)
    assert "error" not in report, report
    assert report["actuator"][0] == 0 and report["link"][0] == 0, report
    assert report["speed"], report
    assert res.status == 0, res.message
    rec = read_recording(out)
    (act,) = [e for e in rec.events if e["actuator"] == 1]
    (start,) = [e for e in rec.link_events if e["event"] == "fault" and e["phase"] == "start"]
    assert act["source"] == "service" and start["source"] == "service"
    sc = load_scenario(CONFIG).replace(duration=DURATION_LS)
    d = sc.to_dict()
    d["faults"].append({"actuator": 1, "time": act["t"], "rho": 0.5})
    d["communication"]["faults"] = [{"link": "plant_to_controller", "time": start["t"],
                                     "duration": 0.5, "drop": 0.4, "delay": 0.002}]
    ref = simulate(type(sc).from_dict(d))
    assert [e["step"] for e in ref.events if e["actuator"] == 1] == [act["step"]]
    np.testing.assert_array_equal(rec[TOPIC_TRACKING_ERROR].values, ref.z)
    np.testing.assert_array_equal(rec[TOPIC_COMMAND].values, ref.uc)
    np.testing.assert_array_equal(rec[TOPIC_ESTIMATES].values, ref.estimates)
    states = [(round(e["t"], 9), e["state"]) for e in rec.link_events if e["event"] == "state"]
    assert states == [(round(e["t"], 9), e["state"]) for e in ref.link_events
                      if e["event"] == "state"]
    assert states                                     # the loss and delay did show
