#!/usr/bin/env python
"""How much loop delay a scenario's law tolerates, in the twin of the realtime chain.

    .venv/bin/python bench/delay_tolerance.py [--config config/paper_stuck.yaml]
        [--delays 0,0.0005,0.001,0.0015,0.002,0.003,0.004,0.006,0.008]
        [--epsilons SCENARIO,0.04] [--duration 20]

``simulate`` with a constant loop delay d (every actuator output applied d after its state was
sampled, part-way through a period when d < dt): for each boundary layer epsilon and each
delay, the law with the delay-aware options off (``controller.delay``: predictor and layer
widening off), the layer widening alone (the default), the predictor alone, and both. Prints a Markdown table: RMS z1
over the last 25 % and max TV(u_c)/s over the last 25 %, or where it diverged. The runs are
deterministic (simulation only): the numbers do not depend on the machine's load.
"""
from __future__ import annotations

import argparse
import datetime as _dt
import sys
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from hyst_adaptive.core.config import Scenario, load_scenario  # noqa: E402
from hyst_adaptive.core.simulator import simulate  # noqa: E402
from hyst_adaptive.core.timing import LoopTiming  # noqa: E402

#: (predictor, widen_layer); "default" is the shipped one
OPTIONS = {"off": (False, False), "default": (False, True), "predictor": (True, False),
           "predictor + widen": (True, True)}


def one(args):
    config, eps, option, delay, duration = args
    d = load_scenario(config).to_dict()
    if eps is not None:
        d["controller"]["sign"]["epsilon"] = eps
    pred, widen = OPTIONS[option]
    d["controller"]["delay"] = {"predictor": pred, "widen_layer": widen,
                                "freeze_when_late": False}
    d["simulation"]["duration"] = duration
    sc = Scenario.from_dict(d)
    r = simulate(sc, timing=LoopTiming.constant(delay))
    if r.diverged_at is not None:
        return f"diverged at {r.diverged_at:.1f} s"
    last = r.t >= r.t[-1] * 0.75
    rms = float(np.sqrt(np.mean(r.z[last, 0] ** 2)))
    tv = float(np.max(np.sum(np.abs(np.diff(r.uc[last], axis=0)), axis=0)
                      / (r.t[last][-1] - r.t[last][0])))
    return f"{rms:.2e} (TV {tv:.3g})"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default=str(ROOT / "config" / "paper_stuck.yaml"))
    ap.add_argument("--delays", default="0,0.0005,0.001,0.0015,0.002,0.003,0.004,0.006,0.008")
    ap.add_argument("--epsilons", default="SCENARIO,0.04",
                    help="boundary layers to try; SCENARIO = the scenario's own")
    ap.add_argument("--duration", type=float, default=20.0)
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args(argv)
    delays = [float(v) for v in args.delays.split(",")]
    own = load_scenario(args.config).controller.sign.epsilon
    epsilons = [None if e == "SCENARIO" else float(e) for e in args.epsilons.split(",")]
    jobs = [(args.config, e, o, d, args.duration) for e in epsilons for o in OPTIONS
            for d in delays]
    with ProcessPoolExecutor(args.workers) as ex:
        results = list(ex.map(one, jobs))
    print(f"bench/delay_tolerance.py {' '.join(argv or sys.argv[1:])} "
          f"({_dt.date.today()}): {Path(args.config).name}, {args.duration:g} s, RMS z1 over "
          f"the last 25 % (max TV(u_c)/s over the last 25 %)")
    print()
    print("| epsilon | delay-aware options | " + " | ".join(f"{d * 1e3:g} ms" for d in delays)
          + " |")
    print("|---|---|" + "---|" * len(delays))
    it = iter(results)
    for e in epsilons:
        for o in OPTIONS:
            cells = [next(it) for _ in delays]
            print(f"| {own if e is None else e:g} | {o} | " + " | ".join(cells) + " |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
