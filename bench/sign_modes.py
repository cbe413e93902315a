"""Paper-exact sign(z_n) vs the shipped default, at dt = 1 ms and 0.1 ms (docs/results.md, "Sign modes").

Usage: .venv/bin/python bench/sign_modes.py [--long SECONDS] [--only-long]
Prints a Markdown table measured by `simulate` on the shipped scenarios; with --long also runs the
default and the paper-exact law on paper_stuck for SECONDS simulated seconds at dt = 1 ms, and the
robust variants (no dead zone, sigma-modification) for comparison.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from hyst_adaptive.core.config import Scenario, load_scenario  # noqa: E402
from hyst_adaptive.core.simulator import simulate  # noqa: E402
from hyst_adaptive.analysis.run import RunData  # noqa: E402
from hyst_adaptive.analysis.summary import summarize  # noqa: E402


def row(label, sc: Scenario):
    t0 = time.perf_counter()
    res = simulate(sc)
    wall = time.perf_counter() - t0
    s = summarize(RunData.from_simulation(res))
    p = sc.p
    est = res.estimates
    last = res.t >= res.t[-1] * 0.75
    k1 = est[:, p]
    growth = float(k1[last][-1] - k1[last][0]) if last.any() else float("nan")
    status = "bounded" if s["bounded"] and s["complete"] else (
        f"diverged at {res.diverged_at:.1f} s" if res.diverged_at is not None else "unbounded")
    tv = max(s["tv_uc_per_s"])
    tvq = max(s["tv_uc_per_s_last25"])
    return (f"| {label} | {sc.simulation.dt:g} | {sc.simulation.duration:g} | {status} | "
            f"{s['rms_z1_last25']:.2e} | {s['max_abs_z1_last25']:.2e} | {tv:.3g} | {tvq:.3g} | "
            f"{float(np.max(np.abs(k1))):.3g} | {growth:.2e} | {wall:.1f} |")


HEADER = ("| scenario / law | dt [s] | T [s] | outcome | RMS z1 last 25 % | max abs z1 last 25 % | "
          "max TV(uc)/s | max TV(uc)/s last 25 % | max abs kappa_hat_1 | kappa_hat_1 growth last 25 % "
          "| wall [s] |\n|---|---|---|---|---|---|---|---|---|---|---|")


def with_robust(sc: Scenario, **robust) -> Scenario:
    d = sc.to_dict()
    d["controller"]["robust"].update(robust)
    return Scenario.from_dict(d)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--long", type=float, default=0.0)
    ap.add_argument("--only-long", action="store_true")
    a = ap.parse_args()
    print(HEADER)
    if not a.only_long:
        for name in ("paper_normal", "paper_normal_sign", "paper_stuck", "paper_stuck_sign"):
            sc = load_scenario(ROOT / "config" / f"{name}.yaml")
            for dt in (1e-3, 1e-4):
                print(row(name, sc.replace(dt=dt)), flush=True)
    if a.long:
        sc = load_scenario(ROOT / "config" / "paper_stuck.yaml").replace(duration=a.long)
        print(row("paper_stuck (default)", sc), flush=True)
        print(row("paper_stuck, no dead zone", with_robust(sc, dead_zone=0.0)), flush=True)
        print(row("paper_stuck, sigma=0.01, no dead zone",
                  with_robust(sc, dead_zone=0.0, sigma=0.01)), flush=True)
        sc = load_scenario(ROOT / "config" / "paper_stuck_sign.yaml").replace(duration=a.long)
        print(row("paper_stuck_sign", sc), flush=True)


if __name__ == "__main__":
    main()
