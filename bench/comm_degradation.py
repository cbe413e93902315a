"""How tracking degrades with message loss and delay on the paper's failure scenario (issue 5).

Every run degrades one link from t = 5 s to the end (after actuator 2 has stuck at t = 2 s and
the loop has recovered); each recording is measured with ``analyze`` (analysis.analyze_file):
the true tracking error x1 - y_r over [5, T] and over the last quarter, TV of u_c over the last
quarter, the time the receiver spent stale, and the bounded verdict.

* ``--engine simulate`` (default): the discrete-time model of the impairments in one process,
  which the lockstep stack reproduces bit for bit (test_links_stack.py): reproducible numbers.
* ``--engine realtime``: the node stack in separate processes on wall timers; the link's added
  delay comes on top of the stack's own 1-3 ms. Noisy: ``--repeat`` runs each cell again.

    .venv/bin/python bench/comm_degradation.py --config config/paper_stuck_realtime.yaml
    .venv/bin/python bench/comm_degradation.py --engine realtime --drops 0 0.2 0.5 --delays 0 5
"""
from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import yaml

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from hyst_adaptive.analysis import analyze_file  # noqa: E402
from hyst_adaptive.analysis.analyze import load_run  # noqa: E402
from hyst_adaptive.analysis.links import true_tracking_error  # noqa: E402
from hyst_adaptive.core.config import load_scenario  # noqa: E402
from hyst_adaptive.record import write_simulation  # noqa: E402
from hyst_adaptive.core.simulator import simulate  # noqa: E402

T_FAULT = 5.0


def scenario_with(base, link: str, drop: float, delay_ms: float):
    faults = []
    if drop or delay_ms:
        f = {"link": link, "time": T_FAULT}
        if drop >= 1.0:
            f["outage"] = True
        else:
            if drop:
                f["drop"] = drop
            if delay_ms:
                f["delay"] = delay_ms * 1e-3
        faults.append(f)
    comm = dict(base.to_dict()["communication"], faults=faults)
    return base.replace(communication=comm)


def run_cell(sc, engine: str, tmp: Path, tag: str) -> dict:
    out = tmp / f"{tag}.mcap"
    if engine == "simulate":
        write_simulation(simulate(sc), out)
    else:
        from hyst_adaptive.stack.launcher import launch_stack
        cfg = tmp / f"{tag}.yaml"
        cfg.write_text(yaml.safe_dump(sc.to_dict(), sort_keys=False))
        launch_stack(cfg, mode="realtime", out=out, stream=None, summary=False)
    r = analyze_file(out)
    d = load_run(out)
    e = true_tracking_error(d)
    after = e[d.t >= T_FAULT - 1e-9]
    r["rms_after_fault_start"] = float(np.sqrt(np.mean(after ** 2))) if after.size else None
    os.remove(out)
    return r


def metrics(r: dict, link: str) -> dict:
    L = r["links"]["links"][link]
    tt = r["links"].get("true_tracking") or {}
    return {"bounded": r["bounded"], "rms_fault": r["rms_after_fault_start"],
            "rms_last": tt.get("rms_last_quarter"),
            "tv_last": max(v for v in r["tv_uc_per_s_last25"] if v is not None)
            if any(v is not None for v in r["tv_uc_per_s_last25"]) else None,
            "stale": L["stale_fraction"], "safe_s": L["time_safe_s"]}


def fmt(v, spec=".3g"):
    return "n/a" if v is None else format(v, spec)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--config", default=str(ROOT / "config" / "paper_stuck.yaml"))
    ap.add_argument("--engine", choices=("simulate", "realtime"), default="simulate")
    ap.add_argument("--links", nargs="+", default=["plant_to_controller",
                                                    "controller_to_actuator_1"])
    ap.add_argument("--drops", nargs="+", type=float, default=[0.0, 0.1, 0.3, 0.5])
    ap.add_argument("--delays", nargs="+", type=float, default=[0.0, 1.0, 2.0, 5.0, 10.0],
                    help="added delay [ms]")
    ap.add_argument("--duration", type=float, default=None)
    ap.add_argument("--repeat", type=int, default=1)
    args = ap.parse_args(argv)
    base = load_scenario(args.config)
    if args.duration:
        base = base.replace(duration=args.duration)
    T = base.simulation.duration
    print(f"# {base.name}: {args.engine}, dt {base.simulation.dt:g} s, T {T:g} s; link faults "
          f"from t = {T_FAULT:g} s to the end; x1 - y_r measured by analyze")
    print("| link | drop | delay [ms] | bounded | rms x1-y_r [5,T] | rms last 25% | "
          "TV u_c/s last 25% | stale share | safe [s] |")
    print("|---|---|---|---|---|---|---|---|---|")
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory() as td:
        tmp = Path(td)
        for link in args.links:
            for drop in args.drops:
                for delay in args.delays:
                    for rep in range(args.repeat):
                        sc = scenario_with(base, link, drop, delay)
                        r = run_cell(sc, args.engine, tmp, f"{link}_{drop}_{delay}_{rep}")
                        m = metrics(r, link)
                        rms_fault = m["rms_fault"]
                        print(f"| {link} | {drop:g} | {delay:g} | "
                              f"{'yes' if m['bounded'] else 'NO'} | {fmt(rms_fault)} | "
                              f"{fmt(m['rms_last'])} | {fmt(m['tv_last'])} | "
                              f"{fmt(m['stale'], '.2%')} | {fmt(m['safe_s'])} |", flush=True)
    print(f"# {time.perf_counter() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
