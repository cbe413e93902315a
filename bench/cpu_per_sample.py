#!/usr/bin/env python
"""CPU per sample of the node stack against its floor, the bare chain (issue 12, item 8).

    .venv/bin/python bench/cpu_per_sample.py [--duration 5] [--rounds 5] [--layouts composed,processes]
        [--realtime-duration 20] [--realtime-runs 1] [--skip-lockstep] [--json out.json]

Lockstep: in each round, for each layout (composed: every node in one process; processes: one
process per node), the bare chain (bench/bare_chain.py: the same topology with nodes that do no
work) and the stack (``launch_stack``, config/paper_stuck.yaml) run one after the other, the
order swapped every round, so each round's ratio stack / bare comes from one machine state.
Every run has a ROS_DOMAIN_ID of its own (a participant that has just left still matches for a
while, and a stale match once made the stack's recorder ready too early). Prints per round the
steps/s of both, their ratio, and the CPU each process used per 1,000 samples (from /proc:
user + system, every thread; the same as microseconds per sample), then the medians against the
targets (stack >= 0.7 x the bare chain in processes, >= 0.5 x composed) and the CPU ratio (the
bare chain's CPU per sample / the stack nodes' CPU per sample, the launcher left out): the
steps/s ratio moves with the machine's load, the CPU ratio much less.

Realtime (``--realtime-duration S`` > 0): ``launch --mode realtime`` of config/paper_stuck.yaml
at its dt (1 kHz), six processes: missed plant ticks and outputs late for the next tick (the
deadline report of ``analyze``) and the CPU share of each process over the run.

The load average is printed with every round: the machine is shared. A measurement, not a test.
"""
from __future__ import annotations

import argparse
import datetime as _dt
import fcntl
import json
import os
import statistics
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

import bare_chain  # noqa: E402
from hyst_adaptive.core.config import load_scenario  # noqa: E402
from hyst_adaptive.stack.launcher import launch_stack  # noqa: E402

CONFIG = ROOT / "config" / "paper_stuck.yaml"
TARGETS = {"processes": 0.7, "composed": 0.5}


class own_domain:
    """A ROS_DOMAIN_ID no test or bench on this machine holds (the lock files of
    test/stack_support.py ``fresh_domain``), set in the environment (children inherit it) and
    held while in the ``with`` block."""

    _next = 0

    def __enter__(self) -> int:
        locks = Path(tempfile.gettempdir()) / "hyst_adaptive_test_domains"
        locks.mkdir(exist_ok=True)
        for i in range(100):
            own_domain._next += 1
            dom = 1 + (os.getpid() * 7 + 31 + own_domain._next + i) % 100
            fd = os.open(locks / f"{dom}.lock", os.O_CREAT | os.O_RDWR, 0o666)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError:
                os.close(fd)
                continue
            self.fd = fd
            os.environ["ROS_DOMAIN_ID"] = str(dom)
            return dom
        raise RuntimeError("no free ROS_DOMAIN_ID in 1..100")

    def __exit__(self, *exc) -> None:
        os.close(self.fd)


def per_1000(cpu: dict, steps: int) -> dict:
    """CPU milliseconds per 1,000 samples, by process."""
    return {r: 1e6 * s / steps for r, s in cpu.items()} if steps else {}


def bare(steps: int, m: int, layout: str) -> dict:
    with own_domain():
        try:
            r = bare_chain.run_measured(steps, m, processes=layout == "processes")
        except RuntimeError as exc:            # stalled (a lost first message)
            return {"error": str(exc)}
    return {"steps_per_s": r["steps_per_s"], "cpu_ms_per_1000": per_1000(r["cpu_s"], r["steps"])}


def stack(config: Path, duration: float, layout: str, tmp: Path) -> dict:
    out = tmp / f"stack_{layout}.mcap"
    with own_domain():
        r = launch_stack(config, out=out, duration=duration, composed=layout == "composed",
                         stream=None, summary=False, timeout=120 + 30 * duration)
    if r.status or not r.run_time:
        return {"error": r.message or f"status {r.status}"}
    return {"steps_per_s": r.steps / r.run_time,
            "cpu_ms_per_1000": per_1000(r.cpu_s, r.steps)}


def nodes_cpu(cpu: dict) -> float:
    """CPU per 1,000 samples of the chain's own processes (the launcher left out)."""
    return sum(v for role, v in cpu.items() if role != "launcher")


def fmt_cpu(cpu: dict) -> str:
    return ", ".join(f"{r} {v:.0f}" for r, v in cpu.items())


def lockstep(args, results: dict) -> None:
    config = Path(args.config).resolve()
    sc = load_scenario(config)
    steps = int(round(args.duration / sc.simulation.dt))
    layouts = args.layouts.split(",")
    rounds = results["rounds"] = []
    with tempfile.TemporaryDirectory() as tmp:
        for k in range(args.rounds):
            row = {"load_avg": os.getloadavg()}
            for layout in layouts:
                order = ("bare", "stack") if k % 2 == 0 else ("stack", "bare")
                got = {}
                for what in order:
                    got[what] = (bare(steps, sc.m, layout) if what == "bare"
                                 else stack(config, args.duration, layout, Path(tmp)))
                b, s = got["bare"], got["stack"]
                if "error" in b:
                    s["error"] = s.get("error") or f"bare chain: {b['error']}"
                if "error" not in s:
                    s["ratio"] = s["steps_per_s"] / b["steps_per_s"]
                    s["cpu_ratio"] = (nodes_cpu(b["cpu_ms_per_1000"])
                                      / nodes_cpu(s["cpu_ms_per_1000"]))
                row[layout] = got
                print(f"round {k + 1} {layout:9s} (load {row['load_avg'][0]:.1f}): bare "
                      + (f"ERROR {b['error']}" if "error" in b else
                         f"{b['steps_per_s']:7,.0f} steps/s") + ", stack "
                      + (f"ERROR {s['error']}" if "error" in s else
                         f"{s['steps_per_s']:7,.0f} steps/s = {s['ratio']:.2f} x; CPU ratio "
                         f"{s['cpu_ratio']:.2f}"), flush=True)
                print(f"    CPU ms / 1000 samples: bare [{fmt_cpu(b.get('cpu_ms_per_1000', {}))}]"
                      + ("" if "error" in s else f"; stack [{fmt_cpu(s['cpu_ms_per_1000'])}]"),
                      flush=True)
            rounds.append(row)
    print()
    summary = results["summary"] = {}
    for layout in layouts:
        ok = [r[layout] for r in rounds if "error" not in r[layout]["stack"]]
        if not ok:
            continue

        def med(what, key):
            return statistics.median(r[what][key] for r in ok)

        def med_cpu(what):
            roles = ok[0][what]["cpu_ms_per_1000"]
            return {role: statistics.median(r[what]["cpu_ms_per_1000"].get(role, 0.0)
                                            for r in ok) for role in roles}
        ratio = statistics.median(r["stack"]["ratio"] for r in ok)
        s = summary[layout] = {
            "rounds": len(ok), "bare_steps_per_s": med("bare", "steps_per_s"),
            "stack_steps_per_s": med("stack", "steps_per_s"), "ratio": ratio,
            "ratios": [r["stack"]["ratio"] for r in ok], "target": TARGETS.get(layout),
            "cpu_ratio": med("stack", "cpu_ratio"),
            "cpu_ratios": [r["stack"]["cpu_ratio"] for r in ok],
            "bare_cpu_ms_per_1000": med_cpu("bare"), "stack_cpu_ms_per_1000": med_cpu("stack")}
        s["bare_cpu_total"] = nodes_cpu(s["bare_cpu_ms_per_1000"])
        s["stack_cpu_total"] = nodes_cpu(s["stack_cpu_ms_per_1000"])
        target = TARGETS.get(layout)
        verdict = "" if target is None else (" (target >= %.1f x: %s)" % (
            target, "met" if ratio >= target else "missed"))
        print(f"{layout:9s} median of {len(ok)} rounds: bare {s['bare_steps_per_s']:,.0f} "
              f"steps/s, stack {s['stack_steps_per_s']:,.0f} steps/s; ratio {ratio:.2f} x"
              f"{verdict}; ratios {', '.join(f'{x:.2f}' for x in s['ratios'])}")
        print(f"    CPU ms per 1000 samples (median): bare [{fmt_cpu(s['bare_cpu_ms_per_1000'])}]"
              f" = {s['bare_cpu_total']:.0f}; stack [{fmt_cpu(s['stack_cpu_ms_per_1000'])}]"
              f" = {s['stack_cpu_total']:.0f} without the launcher; CPU ratio (median) "
              f"{s['cpu_ratio']:.2f}; CPU ratios {', '.join(f'{x:.2f}' for x in s['cpu_ratios'])}")


def realtime(args, results: dict) -> None:
    from hyst_adaptive.analysis.analyze import analyze_file
    config = Path(args.config).resolve()
    runs = results["realtime"] = []
    with tempfile.TemporaryDirectory() as tmp:
        for k in range(args.realtime_runs):
            load = os.getloadavg()
            out = Path(tmp) / f"realtime_{k}.mcap"
            with own_domain():
                r = launch_stack(config, mode="realtime", out=out,
                                 duration=args.realtime_duration, stream=None, summary=False)
            if not out.exists():
                runs.append({"error": r.message or f"status {r.status}"})
                print(f"realtime run {k + 1}: ERROR {runs[-1]['error']}")
                continue
            dl = analyze_file(out)["deadlines"]
            span = r.run_time or args.realtime_duration
            share = {role: 100 * s / span for role, s in r.cpu_s.items()}
            row = {"status": r.status, "load_avg": load, "run_s": span,
                   "plant_ticks": dl["plant_ticks"]["count"],
                   "missed_ticks": dl["plant_ticks"]["missed"],
                   "missed_share": dl["plant_ticks"]["missed_share"],
                   "late_share": dl["late_share"], "never_share": dl["never_share"],
                   "loop_delay_p99_ms": 1e3 * (dl["loop_delay_s"].get("p99") or 0.0),
                   "cpu_pct": share,
                   "cpu_pct_nodes": sum(v for role, v in share.items() if role != "launcher")}
            runs.append(row)
            print(f"realtime run {k + 1} (status {r.status}, load {load[0]:.1f}): "
                  f"{row['plant_ticks']} plant ticks, missed {row['missed_ticks']} "
                  f"({100 * row['missed_share']:.2f} %); outputs late {100 * row['late_share']:.2f}"
                  f" %, never {100 * row['never_share']:.2f} %; loop delay p99 "
                  f"{row['loop_delay_p99_ms']:.2f} ms")
            print(f"    CPU % of one core over the run: "
                  + ", ".join(f"{role} {v:.0f}" for role, v in share.items())
                  + f"; the six nodes {row['cpu_pct_nodes']:.0f} % (of 200 %)")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default=str(CONFIG))
    ap.add_argument("--duration", type=float, default=5.0, help="lockstep sim seconds per run")
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--layouts", default="composed,processes")
    ap.add_argument("--skip-lockstep", action="store_true")
    ap.add_argument("--realtime-duration", type=float, default=0.0,
                    help="realtime run length [s] (0: no realtime run)")
    ap.add_argument("--realtime-runs", type=int, default=1)
    ap.add_argument("--json", help="write all numbers here")
    args = ap.parse_args(argv)
    os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    os.environ.pop("ROS_LOCALHOST_ONLY", None)
    results: dict = {"date": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
                     "cpus": os.cpu_count(), "load_avg": os.getloadavg(),
                     "duration": args.duration}
    print(f"{results['date']}, {results['cpus']} cores, load average "
          f"{' '.join(f'{x:.2f}' for x in results['load_avg'])}; {args.config}, "
          f"{args.duration:g} s runs", flush=True)
    if not args.skip_lockstep:
        lockstep(args, results)
    if args.realtime_duration > 0:
        realtime(args, results)
    results["load_avg_after"] = os.getloadavg()
    print(f"load average after: {' '.join(f'{x:.2f}' for x in results['load_avg_after'])}")
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
