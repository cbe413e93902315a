#!/usr/bin/env python
"""Realtime node stack on config/paper_stuck.yaml (issue 12): does it track, and how late is it.

    .venv/bin/python bench/realtime.py [--runs 5] [--duration 60] [--rates 1000,500]
        [--layouts processes,composed] [--delays 0,0.005] [--twin] [--json out.json]
        [--keep DIR]
    .venv/bin/python bench/realtime.py --twin-from DIR

For each rate, layout (6 processes or composed) and command-link delay (a delay on
controller_to_actuator_1 from t = 5 s), RUNS realtime runs of DURATION s, each analysed from
its recording: bounded, tracks (analysis's verdict), RMS z1 over the last 25 %, TV(u_c)/s over the last 25 %, missed plant
ticks, outputs late for the next tick, loop delay p50/p99 (from /plant/inputs), the CPU the
run's processes used (cores, /proc; medians over the runs). With --twin,
each run is replayed by ``simulate --timing-from`` (its own ticks and loop delays) and the
twin's RMS z1 and verdict are compared with the run's. Prints one Markdown table (the machine,
date and load average in its head); a measurement, not a test.
"""
from __future__ import annotations

import argparse
import datetime as _dt
import json
import os
import sys
import tempfile
from pathlib import Path

import numpy as np
import yaml

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from hyst_adaptive.analysis.analyze import analyze_file  # noqa: E402
from hyst_adaptive.analysis.deadlines import loop_timing  # noqa: E402
from hyst_adaptive.analysis.run import RunData  # noqa: E402
from hyst_adaptive.analysis.summary import summarize  # noqa: E402
from hyst_adaptive.cli.app import _twin_scenario  # noqa: E402
from hyst_adaptive.core.config import load_scenario  # noqa: E402
from hyst_adaptive.core.simulator import simulate  # noqa: E402
from hyst_adaptive.record import read_recording  # noqa: E402
from hyst_adaptive.stack.launcher import launch_stack  # noqa: E402

CONFIG = ROOT / "config" / "paper_stuck.yaml"


def scenario_file(tmp: Path, delay: float) -> Path:
    d = yaml.safe_load(CONFIG.read_text())
    if delay:
        d.setdefault("communication", {})["faults"] = [
            {"link": "controller_to_actuator_1", "time": 5.0, "delay": delay}]
    path = tmp / f"paper_stuck_delay{delay * 1e3:g}ms.yaml"
    path.write_text(yaml.safe_dump(d, sort_keys=False))
    return path


def one_run(cfg: Path, rate: float, composed: bool, duration: float, out: Path, twin: bool):
    res = launch_stack(cfg, mode="realtime", out=out, duration=duration, dt=1.0 / rate,
                       composed=composed, stream=None, summary=False)
    if not out.exists():
        return {"error": res.message or f"status {res.status}"}
    r = analyze_file(out)
    dl = r["deadlines"]
    tracking = r["verdicts"]["tracking"]
    row = {"status": res.status, "bounded": bool(r["bounded"]),
           # the tracking verdict (analysis/verdict.py): None = not judged (a link fault
           # that lasts to the end of the run)
           "tracks": tracking["tracks"], "max_error_settled": tracking.get("max_abs_error"),
           "rms_z1_last25": r["rms_z1_last25"], "tv_last25": max(r["tv_uc_per_s_last25"]),
           "missed_ticks": dl["plant_ticks"]["missed_share"] if dl["available"] else None,
           "late": (dl["late_share"] + dl["never_share"]) if dl["available"] else None,
           "loop_p50": dl["loop_delay_s"]["p50"] if dl["available"] else None,
           "loop_p99": dl["loop_delay_s"]["p99"] if dl["available"] else None,
           # every process of the run (the launcher too: composed, it hosts the nodes)
           "cpu_cores": (sum(res.cpu_s.values()) / res.run_time
                         if res.cpu_s and res.run_time else None)}
    if twin and dl["available"]:
        row.update(twin_row(cfg, rate, out, r))
    return row


def tracks_cell(runs: list[dict]) -> str:
    """'3/5 (2.9e-02)': runs that track, of those judged, and the largest settled error."""
    judged = [r for r in runs if r.get("tracks") is not None]
    if not judged:
        return "not judged"
    worst = max(r["max_error_settled"] for r in judged)
    cell = f"{sum(bool(r['tracks']) for r in judged)}/{len(judged)} ({worst:.1e})"
    return cell + (f", {len(runs) - len(judged)} not judged" if len(judged) < len(runs) else "")


def kept_run(out: Path) -> tuple[Path, float]:
    """The scenario file and rate of a recording ``--keep DIR`` left: rt_RATE_LAYOUT_DELAY_K."""
    _rt, rate, _layout, delay, _k = out.stem.split("_")
    return out.parent / f"paper_stuck_delay{float(delay) * 1e3:g}ms.yaml", float(rate)


def twin_summary(scenario, timing) -> dict:
    """``scenario`` replayed in ``simulate`` with a run's own ticks and loop delays
    (--timing-from): the summary, verdicts included."""
    sc = _twin_scenario(scenario, timing)
    return summarize(RunData.from_simulation(simulate(sc, timing=timing)))


def twin_row(cfg: Path, rate: float, out: Path, r: dict) -> dict:
    """The run replayed in ``simulate`` with its own ticks and loop delays (--timing-from)."""
    timing = loop_timing(read_recording(out))
    s = twin_summary(load_scenario(cfg).replace(dt=1.0 / rate), timing)
    return {"twin_rms_z1_last25": s["rms_z1_last25"], "twin_bounded": bool(s["bounded"]),
            "twin_ratio": s["rms_z1_last25"] / r["rms_z1_last25"] if r["rms_z1_last25"]
            else None}


def twin_from(directory: Path) -> int:
    """--twin-from DIR: the twin of every recording a --keep run left in DIR."""
    print("| recording | run: bounded, RMS z1 last 25 % | twin: bounded, RMS z1 last 25 % "
          "| twin / run |")
    print("|---|---|---|---|")
    for out in sorted(directory.glob("rt_*.mcap")):
        cfg, rate = kept_run(out)
        r = analyze_file(out)
        t = twin_row(cfg, rate, out, r)
        print(f"| {out.name} | {'yes' if r['bounded'] else 'NO'}, {r['rms_z1_last25']:.3e} | "
              f"{'yes' if t['twin_bounded'] else 'NO'}, {t['twin_rms_z1_last25']:.3e} | "
              f"{t['twin_ratio']:.2f} |", flush=True)
    return 0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--duration", type=float, default=60.0)
    ap.add_argument("--rates", default="1000,500")
    ap.add_argument("--layouts", default="processes,composed")
    ap.add_argument("--delays", default="0,0.005")
    ap.add_argument("--twin", action="store_true")
    ap.add_argument("--json")
    ap.add_argument("--keep", help="keep every run's recording in this "
                    "directory (for simulate --timing-from)")
    ap.add_argument("--twin-from", metavar="DIR", help="only replay in the twin the "
                    "recordings a --keep run left in DIR")
    args = ap.parse_args(argv)
    if args.twin_from:
        return twin_from(Path(args.twin_from))
    os.environ.setdefault("ROS_DOMAIN_ID", str(1 + os.getpid() % 100))
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    print(f"bench/realtime.py {' '.join(argv or sys.argv[1:])}: {os.cpu_count()} cores, load "
          f"{os.getloadavg()[0]:.1f}, {_dt.datetime.now(_dt.timezone.utc):%Y-%m-%d %H:%M}Z")
    results = []
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        for rate in (float(r) for r in args.rates.split(",")):
            for layout in args.layouts.split(","):
                for delay in (float(d) for d in args.delays.split(",")):
                    cfg = scenario_file(tmp, delay)
                    rows = []
                    for k in range(args.runs):
                        out = tmp / f"rt_{rate:g}_{layout}_{delay:g}_{k}.mcap"
                        rows.append(one_run(cfg, rate, layout == "composed", args.duration,
                                            out, args.twin))
                        if args.keep and out.exists():
                            Path(args.keep).mkdir(parents=True, exist_ok=True)
                            cfg_copy = Path(args.keep) / cfg.name
                            cfg_copy.write_text(cfg.read_text())
                            out.replace(Path(args.keep) / out.name)
                        out.unlink(missing_ok=True)
                        print(f"  {rate:g} Hz {layout} delay {delay * 1e3:g} ms run {k + 1}: "
                              f"{rows[-1]}", file=sys.stderr, flush=True)
                    results.append({"rate": rate, "layout": layout, "delay": delay,
                                    "runs": rows})
    print()
    print("| rate | layout | c2a_1 delay from 5 s | bounded | tracks (max \\|y − y_r\\| settled) "
          "| RMS z1 last 25 % (median, max) "
          "| TV(u_c)/s last 25 % (max) | missed ticks | outputs late | loop delay p50 / p99 "
          "| CPU [cores] |"
          + (" twin RMS / run RMS (min-max), same verdict |" if args.twin else ""))
    print("|---|---|---|---|---|---|---|---|---|---|---|" + ("---|" if args.twin else ""))
    for g in results:
        ok = [r for r in g["runs"] if "error" not in r]
        med = (lambda key: float(np.median([r[key] for r in ok if r[key] is not None]))
               if ok else float("nan"))
        mx = (lambda key: float(np.max([r[key] for r in ok if r[key] is not None]))
              if ok else float("nan"))
        line = (f"| {g['rate']:g} Hz | {g['layout']} | {g['delay'] * 1e3:g} ms | "
                f"{sum(r['bounded'] for r in ok)}/{len(g['runs'])} | {tracks_cell(ok)} | "
                f"{med('rms_z1_last25'):.2e}, {mx('rms_z1_last25'):.2e} | {mx('tv_last25'):.3g} | "
                f"{100 * med('missed_ticks'):.2f} % | {100 * med('late'):.2f} % | "
                f"{1e3 * med('loop_p50'):.2f} / {1e3 * med('loop_p99'):.2f} ms | "
                f"{med('cpu_cores'):.2f} |")
        if args.twin:
            ratios = [r["twin_ratio"] for r in ok if r.get("twin_ratio")]
            same = sum(r.get("twin_bounded") == r["bounded"] for r in ok)
            line += (f" {min(ratios):.2f}-{max(ratios):.2f}, {same}/{len(ok)} |" if ratios
                     else " n/a |")
        print(line)
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
