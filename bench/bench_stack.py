#!/usr/bin/env python
"""Benchmark of the ROS 2 node stack (not a test): run with the venv's interpreter.

    .venv/bin/python bench/bench_stack.py [--duration 5] [--realtime-duration 5] [--json out.json]

In one run, on one machine state:
  * lockstep steps/s: ``simulate`` (in-process reference), the stack as separate processes and
    composed in one process, each with EventsExecutor and SingleThreadedExecutor;
  * realtime at 500 Hz and 1 kHz with the whole stack (plant, controller, two actuators, fault
    injector, recorder) as separate processes, and 1 kHz composed: period error p50/p99/max and missed periods of
    every node's timer, measured from the stamps in the recording, and state -> command ->
    actuator output latency.
Targets (issue 3): separate-process lockstep >= 1000 steps/s; composed >= 0.25 x simulate;
1 kHz p99 period error <= 0.5 ms and <= 0.5 % missed periods.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from hyst_adaptive.core.config import load_scenario  # noqa: E402
from hyst_adaptive.stack.launcher import launch_stack  # noqa: E402
from hyst_adaptive.record import (TOPIC_COMMAND, TOPIC_STATE, actuator_topic,  # noqa: E402
                                     read_recording)
from hyst_adaptive.core.simulator import simulate  # noqa: E402

CONFIG = ROOT / "config" / "paper_stuck.yaml"


def lockstep(config, duration, composed, executor, tmp):
    out = Path(tmp) / f"ls_{'c' if composed else 'p'}_{executor}.mcap"
    r = launch_stack(config, out=out, duration=duration, composed=composed, executor=executor,
                     stream=None, summary=False)
    if r.status:
        return {"error": r.message or f"status {r.status}"}
    return {"steps_per_s": r.steps / r.run_time, "connect_s": r.connect_time,
            "run_s": r.run_time, "steps": r.steps}


def period_stats(stamps, dt):
    d = np.diff(np.asarray(stamps))
    err = np.abs(d - dt)
    missed = np.maximum(np.rint(d / dt) - 1, 0).sum()
    expected = (stamps[-1] - stamps[0]) / dt
    return {"p50_ms": float(np.percentile(err, 50) * 1e3),
            "p99_ms": float(np.percentile(err, 99) * 1e3), "max_ms": float(err.max() * 1e3),
            "missed_pct": float(100 * missed / max(expected, 1)), "ticks": int(len(stamps))}


def latency(t_from, t_to):
    """For each sample of t_to: age of the newest t_from sample at or before it."""
    t_from = np.asarray(t_from)
    t_to = np.asarray(t_to)
    idx = np.searchsorted(t_from, t_to, side="right") - 1
    ok = idx >= 0
    age = t_to[ok] - t_from[idx[ok]]
    return {"p50_ms": float(np.percentile(age, 50) * 1e3),
            "p99_ms": float(np.percentile(age, 99) * 1e3)}


def robust_variant(config, tmp) -> Path:
    """config/paper_stuck_realtime.yaml: in real time the loop sees 1-3 ms of latency, under which
    the lockstep default (tanh eps 0.005) chatters and its estimates drift; the timing
    measurement needs a run that lasts its whole duration."""
    return Path(__file__).resolve().parents[1] / "config" / "paper_stuck_realtime.yaml"


def realtime(config, rate_hz, duration, tmp, composed=False):
    dt = 1.0 / rate_hz
    out = Path(tmp) / f"rt_{rate_hz}_{composed}.mcap"
    r = launch_stack(config, mode="realtime", out=out, duration=duration, dt=dt, stream=None,
                     summary=False, composed=composed)
    if not out.exists():
        return {"error": r.message}
    rec = read_recording(out)
    sc = load_scenario(config)
    nodes = {"plant": TOPIC_STATE, "controller": TOPIC_COMMAND}
    for i in range(1, sc.m + 1):
        nodes[f"actuator_{i}"] = actuator_topic(i)
    res = {"status": r.status, "bounded": (r.summary or {}).get("bounded")}
    for node, topic in nodes.items():
        res[node] = period_stats(np.sort(rec[topic].t), dt)
    res["latency_state_to_command"] = latency(np.sort(rec[TOPIC_STATE].t),
                                              np.sort(rec[TOPIC_COMMAND].t))
    res["latency_command_to_output"] = latency(np.sort(rec[TOPIC_COMMAND].t),
                                               np.sort(rec[actuator_topic(1)].t))
    return res


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default=str(CONFIG))
    ap.add_argument("--duration", type=float, default=5.0, help="lockstep sim seconds per run")
    ap.add_argument("--realtime-duration", type=float, default=5.0)
    ap.add_argument("--executors", default="events,single")
    ap.add_argument("--skip-realtime", action="store_true")
    ap.add_argument("--realtime-as-is", action="store_true",
                    help="realtime runs with the scenario's own law (default: a robust variant, "
                         "see robust_variant)")
    ap.add_argument("--json", help="write all numbers here")
    args = ap.parse_args(argv)
    os.environ.setdefault("ROS_DOMAIN_ID", str(1 + os.getpid() % 100))
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    results: dict = {"cpus": os.cpu_count(), "load_avg": os.getloadavg(),
                     "domain": os.environ["ROS_DOMAIN_ID"]}
    sc = load_scenario(args.config).replace(duration=args.duration)
    sim = simulate(sc)
    sim_rate = (sim.samples - 1) / sim.wall_time
    results["simulate_steps_per_s"] = sim_rate
    print(f"simulate                      : {sim_rate:10,.0f} steps/s")
    with tempfile.TemporaryDirectory() as tmp:
        # the floor: the same topology with nodes that do no work (bench/bare_chain.py), in
        # this machine state; the stack's lockstep rates are given as a share of it
        import bare_chain
        steps = int(args.duration / sc.simulation.dt)
        bare = {"composed": bare_chain.run(steps, sc.m, processes=False),
                "processes": bare_chain.run(steps, sc.m, processes=True)}
        results["bare_chain_steps_per_s"] = bare
        for k, v in bare.items():
            print(f"bare chain {k:19s}: {v:10,.0f} steps/s")
        for ex in args.executors.split(","):
            for composed in (False, True):
                key = f"lockstep_{'composed' if composed else 'processes'}_{ex}"
                r = lockstep(args.config, args.duration, composed, ex, tmp)
                results[key] = r
                if "error" in r:
                    print(f"{key:30s}: ERROR {r['error']}")
                    continue
                floor = bare["composed" if composed else "processes"]
                r["share_of_bare_chain"] = r["steps_per_s"] / floor
                print(f"{key:30s}: {r['steps_per_s']:10,.0f} steps/s  "
                      f"({r['steps_per_s'] / floor:.2f} x the bare chain, "
                      f"{r['steps_per_s'] / sim_rate:.3f} x simulate; connect "
                      f"{r['connect_s']:.1f} s)")
        sim2 = simulate(sc)           # simulate again: the machine is shared, bracket the runs
        results["simulate_steps_per_s_after"] = (sim2.samples - 1) / sim2.wall_time
        print(f"simulate (again)              : {results['simulate_steps_per_s_after']:10,.0f} "
              f"steps/s")
        if not args.skip_realtime:
            rt_config = args.config if args.realtime_as_is else robust_variant(args.config, tmp)
            for hz, composed in ((500, False), (1000, False), (1000, True)):
                r = realtime(rt_config, hz, args.realtime_duration, tmp, composed)
                what = f"realtime {hz} Hz {'composed' if composed else '6 processes'}"
                results[f"realtime_{hz}" + ("_composed" if composed else "")] = r
                if "error" in r:
                    print(f"{what}: ERROR {r['error']}")
                    continue
                print(f"{what} (status {r['status']}, bounded {r['bounded']}):")
                for node in [k for k in r if isinstance(r[k], dict) and "ticks" in r[k]]:
                    s = r[node]
                    print(f"  {node:12s} period error p50 {s['p50_ms']:.3f}  p99 {s['p99_ms']:.3f}"
                          f"  max {s['max_ms']:.2f} ms   missed {s['missed_pct']:.2f} %  "
                          f"({s['ticks']} ticks)")
                for k in ("latency_state_to_command", "latency_command_to_output"):
                    print(f"  {k:30s} p50 {r[k]['p50_ms']:.3f}  p99 {r[k]['p99_ms']:.3f} ms")
    results["load_avg_after"] = os.getloadavg()
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
