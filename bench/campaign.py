"""Campaign measurements (docs/results.md, "Fault campaigns"); not a test, no assertions.

  throughput  the shipped campaign end to end against simulate run by run, in this process
              (target >= 20x): every one of the 441 rows of config/campaign_paper.yaml (20 s
              runs) through run_campaign --workers 1 (validation, batches, the engine with its
              design compiled afresh, the parquet files), against building each row's scenario
              and calling simulate on it, for all 441 rows; alternately, best of --repeats (2)
  batch       one in-process engine batch of 256 rows of the paper grid (the default batch
              size) against simulate on 3 of them (the per-batch number)
  batch1024   the same with one batch of 1024 runs
  grid        wall time of the shipped 441-run paper grid (config/campaign_paper.yaml) with
              2 workers: dask LocalCluster against ProcessPoolExecutor, and 1 worker
              (target <= 60 s)
  rss         peak resident memory of a 10,000-run campaign in one process (target <= 1 GiB)
  equality    100 random rows of the two shipped campaigns, engine against simulate: the
              largest relative difference of any metric on bounded runs, verdict mismatches
  chaotic     where equality ends: paper_stuck with K = 150 at dt = 5 ms and a boundary layer
              eps = 0.05 (bounded but chattering) for the grid's 21 stuck values; engine against
              simulate, and simulate against itself with x0 moved by 1e-15

    PYTHONPATH=. .venv/bin/python bench/campaign.py [throughput batch ...] [--repeats N]

Times are wall and this process's CPU time (every part is single-threaded but grid); on a
shared machine the CPU time is what other jobs move least.
"""
from __future__ import annotations

import json
import math
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from hyst_adaptive.campaign.engine import row_from_simulation, run_batch  # noqa: E402
from hyst_adaptive.campaign.runner import run_campaign  # noqa: E402
from hyst_adaptive.campaign.spec import CampaignSpec, load_campaign  # noqa: E402
from hyst_adaptive.core.config import Scenario, load_scenario  # noqa: E402
from hyst_adaptive.core.simulator import simulate  # noqa: E402

CONFIG = ROOT / "config"


def load() -> str:
    return f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores"


def batch(batch: int = 256, reference_runs: int = 3, repeats: int = 3) -> dict:
    """Best of ``repeats`` alternating measurements of each, in wall time and in this process's
    CPU time (both are single-threaded; CPU time is what other jobs on a shared machine move
    least)."""
    spec = load_campaign(CONFIG / "campaign_paper.yaml")
    rows = spec.rows()
    # rows of the paper grid (repeated for a batch beyond its 441 rows)
    idx = np.random.default_rng(1).choice(len(rows), batch, replace=batch > len(rows))
    scs = [spec.row_scenario(rows[i], int(i)) for i in idx]
    run_batch(scs[:1])                                  # compile the structure once
    eng_w, eng_c, ref_w, ref_c = [], [], [], []
    for _ in range(repeats):
        w0, c0 = time.perf_counter(), time.process_time()
        run_batch(scs)
        eng_w.append(time.perf_counter() - w0)
        eng_c.append(time.process_time() - c0)
        w0, c0 = time.perf_counter(), time.process_time()
        for sc in scs[:reference_runs]:
            simulate(sc)
        ref_w.append((time.perf_counter() - w0) / reference_runs)
        ref_c.append((time.process_time() - c0) / reference_runs)
    eng, ref = min(eng_w), min(ref_w)
    out = {"batch": batch, "repeats": repeats, "engine_s": eng, "engine_cpu_s": min(eng_c),
           "engine_runs_per_s": batch / eng, "simulate_s_per_run": ref,
           "simulate_cpu_s_per_run": min(ref_c), "simulate_runs_per_s": 1 / ref,
           "ratio": (batch / eng) * ref, "ratio_cpu": (batch / min(eng_c)) * min(ref_c),
           "all_wall": {"engine": eng_w, "simulate": ref_w}, "load": load()}
    print(f"batch (best of {repeats}): engine {batch} runs in {eng:.1f} s = "
          f"{batch / eng:.2f} runs/s (CPU {min(eng_c):.1f} s); simulate {ref:.2f} s/run = "
          f"{1 / ref:.2f} runs/s (CPU {min(ref_c):.2f} s); ratio {out['ratio']:.1f}x wall, "
          f"{out['ratio_cpu']:.1f}x CPU ({out['load']})")
    return out


def _cpu_wall():
    return time.perf_counter(), time.process_time()


def throughput(repeats: int = 2) -> dict:
    """The shipped paper campaign end to end, engine against the simulate loop, both over all
    its rows in this process, alternately; best of ``repeats`` of each, wall and CPU."""
    from hyst_adaptive.campaign import engine
    spec = load_campaign(CONFIG / "campaign_paper.yaml")
    rows = spec.rows()
    eng_w, eng_c, ref_w, ref_c, rates = [], [], [], [], []
    for rep in range(repeats):
        engine._COMPILED.clear()                        # the design derived and compiled again
        with tempfile.TemporaryDirectory() as tmp:
            w0, c0 = _cpu_wall()
            doc = run_campaign(spec, Path(tmp) / "c", workers=1, progress=False)
            eng_w.append(time.perf_counter() - w0)
            eng_c.append(time.process_time() - c0)
        rates.append(doc["timing"]["runs_per_s"])
        w0, c0 = _cpu_wall()
        for i, values in enumerate(rows):
            simulate(spec.row_scenario(values, i))
        ref_w.append(time.perf_counter() - w0)
        ref_c.append(time.process_time() - c0)
        print(f"  repeat {rep + 1}: engine {eng_w[-1]:.1f} s wall, {eng_c[-1]:.1f} s CPU; "
              f"simulate loop {ref_w[-1]:.1f} s wall, {ref_c[-1]:.1f} s CPU ({load()})",
              flush=True)
    n = len(rows)
    ew, ec, rw, rc = min(eng_w), min(eng_c), min(ref_w), min(ref_c)
    out = {"rows": n, "repeats": repeats, "engine_wall_s": ew, "engine_cpu_s": ec,
           "simulate_wall_s": rw, "simulate_cpu_s": rc, "engine_runs_per_s": n / ew,
           "simulate_runs_per_s": n / rw, "ratio_wall": rw / ew, "ratio_cpu": rc / ec,
           "all": {"engine_wall": eng_w, "engine_cpu": eng_c, "simulate_wall": ref_w,
                   "simulate_cpu": ref_c, "campaign_runs_per_s": rates}, "load": load()}
    print(f"throughput, {n} rows end to end (best of {repeats}): engine {ew:.1f} s wall "
          f"({n / ew:.1f} runs/s), {ec:.1f} s CPU; simulate loop {rw:.1f} s wall "
          f"({n / rw:.2f} runs/s), {rc:.1f} s CPU; ratio {rw / ew:.1f}x wall, "
          f"{rc / ec:.1f}x CPU ({out['load']})")
    return out


def _rel(a: dict, b: dict) -> dict:
    """The relative difference of each number of two rows (0 where |a - b| <= 1e-12)."""
    out = {}
    for key, v in b.items():
        if key == "batch_wall_s" or not isinstance(v, float) or not math.isfinite(v):
            continue
        d = abs(a[key] - v)
        out[key] = d / max(abs(v), 1e-12) if d > 1e-12 else 0.0
    return out


#: the whole-run numbers of a row (the others are last-quarter, per-fault or share counts)
WHOLE_RUN = ("rms_z1", "max_abs_z1", "tracking_max_abs_error", "tv_uc1_per_s", "tv_uc2_per_s")


def chaotic(durations=(10.0, 20.0)) -> dict:
    """Bounded rows whose numbers are not reproducible: K = 150 at dt = 5 ms with a boundary
    layer eps = 0.05 on paper_stuck, for the 21 stuck values of the paper grid (fault at 2 s),
    runs of 10 and 20 s; each row by the engine and by simulate, and by simulate again with
    x0 + 1e-15. The largest relative difference over the bounded rows, of every number and of
    the whole-run ones (WHOLE_RUN)."""
    base = load_scenario(CONFIG / "paper_stuck.yaml").to_dict()
    out = {"load": load()}
    for duration in durations:
        diffs = {"engine_vs_simulate": [], "simulate_vs_x0_moved": []}
        mismatches, bounded = 0, 0
        for u in np.linspace(-8.0, 8.0, 21):
            d = json.loads(json.dumps(base))
            d["simulation"].update(dt=0.005, duration=duration)
            d["controller"]["K"] = [150.0]
            d["controller"]["sign"]["epsilon"] = 0.05
            d["faults"][0]["stuck"] = float(u)
            sc = Scenario.from_dict(d)
            d["plant"]["x0"] = [d["plant"]["x0"][0] + 1e-15]
            moved = Scenario.from_dict(d)
            got = run_batch([sc])[0]
            want = row_from_simulation(simulate(sc))
            again = row_from_simulation(simulate(moved))
            mismatches += any(got[k] != want[k] for k in ("bounded", "tracks", "exit_status",
                                                          "growing"))
            if want["bounded"]:
                bounded += 1
                diffs["engine_vs_simulate"].append(_rel(got, want))
                diffs["simulate_vs_x0_moved"].append(_rel(again, want))
        res = {"rows": 21, "bounded": bounded, "verdict_mismatches": mismatches}
        for what, ds in diffs.items():
            every = max((max(dd.values()) for dd in ds), default=float("nan"))
            whole = max((max(dd[k] for k in WHOLE_RUN) for dd in ds), default=float("nan"))
            median = float(np.median([max(dd.values()) for dd in ds])) if ds else float("nan")
            res[what] = {"max_any": every, "median_row_max_any": median, "max_whole_run": whole}
        out[f"{duration:g}s"] = res
        e, x = res["engine_vs_simulate"], res["simulate_vs_x0_moved"]
        print(f"chaotic, {duration:g} s runs: {bounded} of 21 bounded, verdict mismatches "
              f"engine/simulate {mismatches}; largest relative difference of any number "
              f"(median of the rows' largest), of the whole-run numbers: engine vs simulate "
              f"{e['max_any']:.1e} ({e['median_row_max_any']:.1e}), {e['max_whole_run']:.1e}; "
              f"simulate vs simulate with x0 + 1e-15 {x['max_any']:.1e} "
              f"({x['median_row_max_any']:.1e}), {x['max_whole_run']:.1e}", flush=True)
    return out


def grid() -> dict:
    spec = load_campaign(CONFIG / "campaign_paper.yaml")
    out = {}
    for label, kw in (("dask, 2 workers", {"workers": 2, "executor": "dask"}),
                      ("pool, 2 workers", {"workers": 2, "executor": "pool"}),
                      ("serial, 1 worker", {"workers": 1})):
        with tempfile.TemporaryDirectory() as tmp:
            t0 = time.perf_counter()
            doc = run_campaign(spec, Path(tmp) / "c", progress=False, **kw)
            wall = time.perf_counter() - t0
        t = doc["table"]
        out[label] = {"wall_s": wall, "run_s": doc["timing"]["run_s"], "rows": t.num_rows,
                      "load": load()}
        print(f"grid 441 runs, {label}: wall {wall:.1f} s (running {doc['timing']['run_s']:.1f}"
              f" s) ({load()})")
    return out


_RSS_CHILD = r"""
import resource, sys, tempfile, time
from pathlib import Path
sys.path.insert(0, sys.argv[1])
from hyst_adaptive.campaign.runner import run_campaign
from hyst_adaptive.campaign.spec import CampaignSpec
spec = CampaignSpec.from_dict({"name": "rss", "scenario": sys.argv[1] + "/config/paper_stuck.yaml",
    "axes": [{"path": "faults[0].stuck", "grid": {"start": -8, "stop": 8, "num": 100}},
             {"path": "faults[0].time", "grid": {"start": 0.2, "stop": 1.5, "num": 100}}],
    "set": {"simulation.duration": float(sys.argv[2])}})
with tempfile.TemporaryDirectory() as tmp:
    t0 = time.perf_counter()
    doc = run_campaign(spec, Path(tmp) / "c", workers=1, progress=False)
    wall = time.perf_counter() - t0
print(doc["table"].num_rows, resource.getrusage(resource.RUSAGE_SELF).ru_maxrss, wall)
"""


def rss(duration: float = 2.0) -> dict:
    """10,000 runs (100 x 100 grid) of paper_stuck in one process (serial executor); the runs
    are shortened to ``duration`` s: the engine keeps O(runs) state, so the peak does not
    depend on the run length."""
    res = subprocess.run([sys.executable, "-c", _RSS_CHILD, str(ROOT), str(duration)],
                         capture_output=True, text=True, check=True)
    rows, kib, wall = res.stdout.split()
    out = {"rows": int(rows), "peak_rss_mib": int(kib) / 1024, "wall_s": float(wall),
           "duration_s": duration, "load": load()}
    print(f"rss: {rows} runs of {duration:g} s in one process: peak RSS {out['peak_rss_mib']:.0f}"
          f" MiB, {float(wall):.0f} s ({load()})")
    return out


def equality(count: int = 100) -> dict:
    rng = np.random.default_rng(100)
    worst, mismatches, bounded, compared = 0.0, [], 0, 0
    worst_at = None
    per = {"campaign_paper.yaml": count // 2, "campaign_third_order.yaml": count - count // 2}
    for name, k in per.items():
        spec = load_campaign(CONFIG / name)
        rows = spec.rows()
        idx = rng.choice(len(rows), k, replace=False)
        scs = [spec.row_scenario(rows[i], int(i)) for i in idx]
        got = run_batch(scs)
        for i, sc, g in zip(idx, scs, got):
            want = row_from_simulation(simulate(sc))
            compared += 1
            for key in ("bounded", "tracks", "exit_status", "complete", "growing"):
                if g[key] != want[key]:
                    mismatches.append((name, int(i), key, g[key], want[key]))
            if not want["bounded"]:
                continue
            bounded += 1
            for key, v in want.items():
                if isinstance(v, float) and key not in ("batch_wall_s",) and math.isfinite(v):
                    d = abs(g[key] - v) / max(abs(v), 1e-12)
                    if abs(g[key] - v) > 1e-12 and d > worst:
                        worst, worst_at = d, (name, int(i), key)
    out = {"rows": compared, "bounded": bounded, "max_rel_diff": worst, "at": worst_at,
           "verdict_mismatches": mismatches}
    print(f"equality: {compared} rows ({bounded} bounded): largest relative difference "
          f"{worst:.2e} ({worst_at}); verdict mismatches: {len(mismatches)} {mismatches}")
    return out


if __name__ == "__main__":
    args = sys.argv[1:]
    repeats = 2
    if "--repeats" in args:
        k = args.index("--repeats")
        repeats = int(args[k + 1])
        del args[k:k + 2]
    parts = args or ["throughput", "batch", "batch1024", "grid", "rss", "equality", "chaotic"]
    results = {}
    for p in parts:
        if p == "throughput":
            results[p] = throughput(repeats)
        elif p == "batch1024":
            results[p] = batch(batch=1024, repeats=2)
        else:
            results[p] = globals()[p]()
    print(json.dumps(results, indent=1, default=str))
