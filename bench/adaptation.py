"""Robust realisations of the update laws (28), measured on every shipped scenario and variants.

Usage: .venv/bin/python bench/adaptation.py [--long] [--sweeps | --sweeps-only] [--jobs N]
       [--only NAME ...] [--no-delay]

Prints Markdown tables (docs/adaptation.md quotes them), all measured by `simulate` at the
scenario's dt (1 ms):

1. every option on every scenario: RMS and max |z1| over the last 25 %, TV(u_c)/s over the last
   25 % (max over actuators), the share of samples at which each law adapts (theta, kappa, D, b),
   the largest relative change of an estimate over the last 25 %, and the outcome with a command
   delay of 1 and 2 samples on every controller_to_actuator_<i> link from t = 0;
2. for the shipped default: what each law does in the 2 s after each failure;
3. with --long: 1000 s runs (paper_stuck, second_order, third_order) with the largest change of an
   estimate over the last 250 s;
4. with --sweeps: on paper_stuck without a dead zone, the bound of kappa_hat_1 against epsilon (the
   loop gain at z_n = 0) with and without delay; and the default on second_order / third_order
   with a faster theta_hat (Gamma).

Options are applied on top of the scenario as shipped (its K, Gammas, sign realisation and the
bounds in its controller.robust); a row that needs bounds takes the file's.
"""
from __future__ import annotations

import argparse
import copy
import json
import math
import sys
import time
from multiprocessing import Pool
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from hyst_adaptive.core.backstepping import BacksteppingDesign  # noqa: E402
from hyst_adaptive.core.config import Scenario, load_scenario  # noqa: E402
from hyst_adaptive.core.controller import LAWS  # noqa: E402
from hyst_adaptive.analysis.metrics import last_fraction, max_abs, rms, total_variation_per_s  # noqa: E402
from hyst_adaptive.core.simulator import simulate  # noqa: E402

SHIPPED = ("paper_normal", "paper_stuck", "second_order", "third_order", "fourth_order")
#: TV(u_c)/s over the last quarter above this (and 10x the undelayed run) counts as chattering
CHATTER_TV = 10.0
OFF = {"dead_zone": 0.0, "sigma": 0.0, "kappa_max": None, "theta_bounds": None,
       "kappa_bounds": None, "D_max": None, "sigma_switch": None, "dead_zone_weights": None}


# ----------------------------------------------------------------------------- variants
def _faults(*faults):
    return lambda d: d.update(faults=[dict(f) for f in faults])


def _gamma(g):
    return lambda d: d["controller"].update(Gamma=g)


#: name -> (shipped file, change of its dict form); checks that the default is not tuned to one case
VARIANTS = {
    "paper_stuck u=6": ("paper_stuck", _faults({"actuator": 2, "time": 2.0, "stuck": 6.0})),
    "paper_stuck u=-2 t=7": ("paper_stuck", _faults({"actuator": 2, "time": 7.0, "stuck": -2.0})),
    "paper_stuck rho1=0.4 t=3": ("paper_stuck", _faults({"actuator": 1, "time": 3.0, "rho": 0.4})),
    "second_order u=-1 t=8, rho=0.4 t=14": ("second_order", _faults(
        {"actuator": 2, "time": 8.0, "stuck": -1.0}, {"actuator": 1, "time": 14.0, "rho": 0.4})),
    "third_order Gamma=200": ("third_order", _gamma(200.0)),
    "third_order u=1 t=6, rho=0.3 t=12": ("third_order", _faults(
        {"actuator": 3, "time": 6.0, "stuck": 1.0}, {"actuator": 1, "time": 12.0, "rho": 0.3})),
    "fourth_order u=-0.5 t=8": ("fourth_order",
                                _faults({"actuator": 2, "time": 8.0, "stuck": -0.5})),
}


def scenario_dict(name: str) -> dict:
    if name in VARIANTS:
        base, change = VARIANTS[name]
        d = load_scenario(ROOT / "config" / f"{base}.yaml").to_dict()
        change(d)
        d["name"] = name
        return d
    return load_scenario(ROOT / "config" / f"{name}.yaml").to_dict()


# ----------------------------------------------------------------------------- options
def _ball(box):
    """Radius of the smallest origin-centred ball containing the box (a known bound on the norm)."""
    return math.sqrt(sum(max(lo * lo, hi * hi) for lo, hi in box)) if box else None


def option(label: str, d: dict) -> dict:
    """The scenario dict ``d`` with its update laws realised as ``label`` says."""
    d = copy.deepcopy(d)
    c = d["controller"]
    shipped = c["robust"]
    bounds = {k: shipped.get(k) for k in ("theta_bounds", "kappa_bounds", "D_max")}
    dz = shipped.get("dead_zone") or 0.004
    rb = dict(OFF)
    if label == "previous default (eps 0.005, dz |z_n| 0.0025)":
        c["sign"] = {"mode": "tanh", "epsilon": 0.005}
        rb.update(dead_zone=0.0025, dead_zone_on="z_n")
    elif label == "no robust option (laws 28)":
        pass
    elif label == "dz |z_n|":
        rb.update(dead_zone=dz, dead_zone_on="z_n")
    elif label == "dz ||z||":
        rb.update(dead_zone=dz, dead_zone_on="norm")
    elif label == "dz per law":
        rb.update(dead_zone=dz, dead_zone_on="per_law")
    elif label == "projection":
        rb.update(bounds)
    elif label == "switching sigma (known balls)":
        rb.update(sigma_switch={"sigma0": 0.1, "theta_radius": _ball(bounds["theta_bounds"]),
                                "kappa_radius": _ball(bounds["kappa_bounds"]),
                                "D_radius": bounds["D_max"]})
    elif label == "switching sigma (tight: |kappa| <= 1, D <= 0.1)":
        rb.update(sigma_switch={"sigma0": 0.1, "kappa_radius": 1.0, "D_radius": 0.1})
    elif label == "dz per law + projection":
        rb.update(bounds, dead_zone=dz, dead_zone_on="per_law")
    elif label == "dz ||z|| + projection (default)":
        rb.update(bounds, dead_zone=dz, dead_zone_on="norm")
    elif label == "dz ||z|| + projection + switching sigma":
        rb.update(bounds, dead_zone=dz, dead_zone_on="norm",
                  sigma_switch={"sigma0": 0.1, "kappa_radius": 1.0, "D_radius": 0.1})
    elif label == "default with eps 0.005, dz 0.001":
        c["sign"] = {"mode": "tanh", "epsilon": 0.005}
        rb.update(bounds, dead_zone=0.001, dead_zone_on="norm")
    else:
        raise ValueError(label)
    c["robust"] = rb
    return d


OPTIONS = ("previous default (eps 0.005, dz |z_n| 0.0025)", "no robust option (laws 28)",
           "dz |z_n|", "dz ||z||", "dz per law", "projection", "switching sigma (known balls)",
           "switching sigma (tight: |kappa| <= 1, D <= 0.1)",
           "dz per law + projection", "dz ||z|| + projection (default)",
           "dz ||z|| + projection + switching sigma", "default with eps 0.005, dz 0.001")
DEFAULT = "dz ||z|| + projection (default)"


def with_delay(d: dict, delay: float, m: int) -> dict:
    d = copy.deepcopy(d)
    d["communication"] = {"faults": [{"link": f"controller_to_actuator_{i}", "time": 0.0,
                                      "delay": delay} for i in range(1, m + 1)]}
    return d


# ----------------------------------------------------------------------------- one run
_DESIGNS: dict = {}


def _design(sc: Scenario):
    # the design depends on the plant structure, K and Gamma only (not on the robust options)
    key = json.dumps([sc.to_dict()["plant"], list(sc.controller.K),
                      [list(r) for r in sc.controller.Gamma], str(sc.controller.h_n)])
    if key not in _DESIGNS:
        _DESIGNS[key] = BacksteppingDesign(sc)
    return _DESIGNS[key]


def measure(d: dict, window: float = 0.25) -> dict:
    sc = Scenario.from_dict(d)
    t0 = time.perf_counter()
    res = simulate(sc, design=_design(sc))
    wall = time.perf_counter() - t0
    out = {"wall": wall, "diverged_at": res.diverged_at}
    if res.diverged_at is not None:
        return out
    t, z1 = res.t, res.z[:, 0]
    last = last_fraction(t, window)
    est = res.estimates[last]
    rel = np.abs(est[-1] - est[0]) / np.maximum(np.abs(est[-1]), 1e-3)
    j = int(np.argmax(rel))
    out.update(
        rms=rms(z1[last], t[last]), max=max_abs(z1[last]),
        tv=max(total_variation_per_s(res.uc[last, i], t[last]) for i in range(sc.m)),
        adapt={law: float(1.0 - res.adaptation[f"{law}_frozen"].mean()) for law in LAWS},
        projected={law: float(res.adaptation[f"{law}_projected"].mean()) for law in LAWS},
        change=float(rel[j]), change_of=res.estimate_names[j],
        final=dict(zip(res.estimate_names, res.estimates[-1].tolist())),
        after_faults=[_after(res, sc, ev) for ev in res.events])
    return out


def _after(res, sc, ev, span: float = 2.0) -> dict:
    sel = (res.t >= ev["t"]) & (res.t < ev["t"] + span)
    e = res.estimates[sel]
    p, m = sc.p, sc.m
    return {"t": ev["t"], "actuator": ev["actuator"], "kind": ev["kind"], "value": ev["value"],
            "adapt": {law: float(1.0 - res.adaptation[f"{law}_frozen"][sel].mean())
                      for law in LAWS},
            "d_kappa": float(np.max(np.abs(e[-1, p:p + m + 1] - e[0, p:p + m + 1]))),
            "d_theta": float(np.max(np.abs(e[-1, :p] - e[0, :p])))}


def sweep_dict(name: str, spec: dict) -> dict:
    """``name`` as shipped with no dead zone, the sign width, the bound of kappa_hat_1, Gamma_kappa
    or Gamma of ``spec`` (the loop-gain and adaptation-gain sweeps)."""
    d = scenario_dict(name)
    c = d["controller"]
    if "epsilon" in spec:
        c["sign"] = {"mode": "tanh", "epsilon": spec["epsilon"]}
    if "dead_zone" in spec:
        c["robust"]["dead_zone"] = spec["dead_zone"]
    if "kappa1_max" in spec:
        kb = [list(b) for b in c["robust"]["kappa_bounds"]]
        if spec["kappa1_max"] is None:
            c["robust"]["kappa_bounds"] = None
        else:
            kb[0][1] = spec["kappa1_max"]
            c["robust"]["kappa_bounds"] = kb
    for key in ("Gamma_kappa", "Gamma"):
        if key in spec:
            c[key] = spec[key]
    return d


#: paper_stuck, no dead zone: bound of kappa_hat_1 x epsilon (the loop gain at z_n = 0)
GAIN_SWEEP = [{"kappa1_max": k, "epsilon": e, "dead_zone": 0.0}
              for k in (0.3, 0.4, 0.5, 0.632, None) for e in (0.005, 0.0075, 0.01, 0.015, 0.02)]
GAIN_SWEEP += [{"kappa1_max": 0.632, "epsilon": e, "dead_zone": 0.0, "Gamma_kappa": 10.0}
               for e in (0.005, 0.02)]
#: the default on second_order / third_order with theta_hat adapting faster
GAMMA_SWEEP = [("second_order", g) for g in (5.0, 50.0, 500.0)] + [
    ("third_order", g) for g in (2.0, 20.0, 200.0, 2000.0)]


def _job(args):
    name, label, delay, duration = args
    if label.startswith("sweep "):
        d = sweep_dict(name, json.loads(label[6:]))
        if delay:
            d = with_delay(d, delay, len(d["actuators"]))
        return args, measure(d)
    d = option(label, scenario_dict(name))
    if duration:
        d["simulation"]["duration"] = duration
    if delay:
        d = with_delay(d, delay, len(d["actuators"]))
    return args, measure(d)


# ----------------------------------------------------------------------------- tables
def _md(text: str) -> str:
    return text.replace("|", "\\|")


def _delay_cell(m: dict, base: dict) -> str:
    if m["diverged_at"] is not None:
        return f"diverged at {m['diverged_at']:.1f} s"
    if "tv" in base and m["tv"] > max(CHATTER_TV, 10 * base["tv"]):
        return f"chatters (TV {m['tv']:.2g}/s, RMS {m['rms']:.2g})"
    return f"ok {m['rms']:.2e}"


def table_options(names, results, delays):
    head = ("| scenario | option | RMS z1 last 25 % | max abs z1 last 25 % | TV(u_c)/s last 25 % | "
            "adapting theta / kappa / D / b [% of samples] | largest change of an estimate over "
            "the last 25 % | " + " | ".join(f"delay {1000 * dl:g} ms" for dl in delays) + " |")
    lines = [head, "|" + "---|" * (7 + len(delays))]
    for name in names:
        for label in OPTIONS:
            m = results.get((name, label, 0.0, None))
            if m is None:
                continue
            if m["diverged_at"] is not None:
                cells = [f"diverged at {m['diverged_at']:.1f} s"] + [""] * 5
            else:
                ad = " / ".join(f"{100 * m['adapt'][law]:.0f}" for law in LAWS)
                cells = [f"{m['rms']:.2e}", f"{m['max']:.2e}", f"{m['tv']:.3g}", ad,
                         f"{100 * m['change']:.2g} % ({m['change_of']})"]
            dcells = [_delay_cell(results[(name, label, dl, None)], m)
                      for dl in delays if (name, label, dl, None) in results]
            lines.append(f"| {name} | {_md(label)} | " + " | ".join(cells + dcells) + " |")
    return "\n".join(lines)


def table_faults(names, results):
    lines = ["| scenario | failure | adapting theta / kappa / D / b in the 2 s after it [%] | "
             "max abs change of kappa_hat | max abs change of theta_hat |", "|---|---|---|---|---|"]
    for name in names:
        m = results.get((name, DEFAULT, 0.0, None))
        if not m or m["diverged_at"] is not None:
            continue
        for f in m["after_faults"]:
            what = (f"actuator {f['actuator']} stuck at {f['value']:g}" if f["kind"] == "stuck"
                    else f"actuator {f['actuator']} rho = {f['value']:g}")
            ad = " / ".join(f"{100 * f['adapt'][law]:.0f}" for law in LAWS)
            lines.append(f"| {name} | t = {f['t']:g} s: {what} | {ad} | {f['d_kappa']:.2e} | "
                         f"{f['d_theta']:.2e} |")
    return "\n".join(lines)


LONG = [("paper_stuck", "previous default (eps 0.005, dz |z_n| 0.0025)", 0.0),
        ("paper_stuck", "no robust option (laws 28)", 0.0),
        ("paper_stuck", "projection", 0.0),
        ("paper_stuck", "dz per law", 0.0),
        ("paper_stuck", "switching sigma (tight: |kappa| <= 1, D <= 0.1)", 0.0),
        ("paper_stuck", DEFAULT, 0.0),
        ("paper_stuck", DEFAULT, 0.001),
        ("paper_stuck", "no robust option (laws 28)", 0.001),
        ("paper_stuck", "default with eps 0.005, dz 0.001", 0.0),
        ("second_order", "projection", 0.0),
        ("second_order", DEFAULT, 0.0),
        ("third_order", "no robust option (laws 28)", 0.0),
        ("third_order", "dz per law + projection", 0.0),
        ("third_order", DEFAULT, 0.0),
        ("third_order", DEFAULT, 0.001)]


def table_long(results, duration):
    lines = ["| scenario | option | command delay | outcome | RMS z1 last 25 % | "
             "max abs z1 last 25 % | TV(u_c)/s last 25 % | adapting theta / kappa / D / b [%] | "
             "largest change of an estimate over the last 25 % | final kappa_hat_1 |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for name, label, dl in LONG:
        m = results.get((name, label, dl, duration))
        if m is None:
            continue
        if m["diverged_at"] is not None:
            lines.append(f"| {name} | {_md(label)} | {1000 * dl:g} ms | diverged at "
                         f"{m['diverged_at']:.1f} s | | | | | | |")
            continue
        ad = " / ".join(f"{100 * m['adapt'][law]:.0f}" for law in LAWS)
        lines.append(f"| {name} | {_md(label)} | {1000 * dl:g} ms | bounded | {m['rms']:.2e} | "
                     f"{m['max']:.2e} | {m['tv']:.3g} | {ad} | {100 * m['change']:.2g} % "
                     f"({m['change_of']}) | {m['final']['kappa_hat_1']:.4g} |")
    return "\n".join(lines)


def table_gain_sweep(results, delays):
    lines = ["| bound of kappa_hat_1 | Gamma_kappa | epsilon | bound / epsilon | "
             "RMS z1 last 25 % | final kappa_hat_1 | "
             + " | ".join(f"delay {1000 * dl:g} ms" for dl in delays) + " |",
             "|" + "---|" * (6 + len(delays))]
    for spec in GAIN_SWEEP:
        label = "sweep " + json.dumps(spec)
        m = results[("paper_stuck", label, 0.0, None)]
        k, e = spec["kappa1_max"], spec["epsilon"]
        ratio = f"{k / e:.0f}" if k is not None else "-"
        head = (f"| {k if k is not None else 'none'} | {spec.get('Gamma_kappa', 1.0):g} | {e:g} | "
                f"{ratio} | ")
        if m["diverged_at"] is not None:
            cells = [f"diverged at {m['diverged_at']:.1f} s", ""]
        else:
            cells = [f"{m['rms']:.2e}", f"{m['final']['kappa_hat_1']:.3f}"]
        cells += [_delay_cell(results[("paper_stuck", label, dl, None)], m) for dl in delays]
        lines.append(head + " | ".join(cells) + " |")
    return "\n".join(lines)


def table_gamma_sweep(results):
    lines = ["| scenario | Gamma | RMS z1 last 25 % | final theta_hat |", "|---|---|---|---|"]
    for name, g in GAMMA_SWEEP:
        m = results[(name, "sweep " + json.dumps({"Gamma": g}), 0.0, None)]
        if m["diverged_at"] is not None:
            lines.append(f"| {name} | {g:g} | diverged at {m['diverged_at']:.2f} s | |")
            continue
        th = [v for k, v in m["final"].items() if k.startswith("theta_hat")]
        lines.append(f"| {name} | {g:g} | {m['rms']:.2e} | {', '.join(f'{v:.3f}' for v in th)} |")
    return "\n".join(lines)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--long", action="store_true", help="also the 1000 s runs (minutes)")
    ap.add_argument("--long-duration", type=float, default=1000.0)
    ap.add_argument("--only", nargs="*", help="scenario or variant names (default: all)")
    ap.add_argument("--no-delay", action="store_true", help="skip the delayed runs")
    ap.add_argument("--sweeps", action="store_true",
                    help="also the loop-gain sweep (paper_stuck) and the Gamma sweep")
    ap.add_argument("--sweeps-only", action="store_true", help="only the sweeps")
    ap.add_argument("--jobs", type=int, default=2)
    a = ap.parse_args(argv)
    names = [] if a.sweeps_only else (a.only or (list(SHIPPED) + list(VARIANTS)))
    delays = [] if a.no_delay else [0.001, 0.002]
    jobs = [(nm, lb, dl, None) for nm in names for lb in OPTIONS for dl in [0.0] + delays]
    sweeps = a.sweeps or a.sweeps_only
    if sweeps:
        jobs += [("paper_stuck", "sweep " + json.dumps(spec), dl, None)
                 for spec in GAIN_SWEEP for dl in [0.0] + delays]
        jobs += [(nm, "sweep " + json.dumps({"Gamma": g}), 0.0, None) for nm, g in GAMMA_SWEEP]
    if a.long and not a.sweeps_only:
        jobs += [(nm, lb, dl, a.long_duration) for nm, lb, dl in LONG
                 if not a.only or nm in a.only]
    # the long runs first: they set the wall time
    jobs.sort(key=lambda j: -(j[3] or 0))
    t0 = time.perf_counter()
    with Pool(a.jobs) as pool:
        results = dict(pool.map(_job, jobs, chunksize=1))
    wall = time.perf_counter() - t0
    print(f"<!-- bench/adaptation.py {' '.join(argv or sys.argv[1:])}: {len(jobs)} runs in "
          f"{wall:.0f} s -->\n")
    if names:
        print("### Every option, 20 s runs (dt = 1 ms)\n")
        print(table_options(names, results, delays))
        print("\n### The default after each failure\n")
        print(table_faults(names, results))
    if sweeps:
        print("\n### Loop gain: paper_stuck, no dead zone, bound of kappa_hat_1 x epsilon\n")
        print(table_gain_sweep(results, delays))
        print("\n### Adaptation gain Gamma with the default\n")
        print(table_gamma_sweep(results))
    if a.long:
        print(f"\n### Long runs ({a.long_duration:g} s)\n")
        print(table_long(results, a.long_duration))


if __name__ == "__main__":
    main()
