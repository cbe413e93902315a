"""Campaign measurements (docs/results.md, "Fault campaigns"); not a test, no assertions.

  throughput  the batch engine's runs/s against simulate run by run in this process
              (paper_stuck, 20 s runs, one batch of 256: the default batch size; target >= 20x)
  throughput1024  the same with one batch of 1024 runs
  grid        wall time of the shipped 441-run paper grid (config/campaign_paper.yaml) with
              2 workers: dask LocalCluster against ProcessPoolExecutor, and 1 worker
              (target <= 60 s)
  rss         peak resident memory of a 10,000-run campaign in one process (target <= 1 GiB)
  equality    100 random rows of the two shipped campaigns, engine against simulate: the
              largest relative difference of any metric on bounded runs, verdict mismatches

    PYTHONPATH=. .venv/bin/python bench/campaign.py [throughput grid rss equality]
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
from hyst_adaptive.core.config import load_scenario  # noqa: E402
from hyst_adaptive.core.simulator import simulate  # noqa: E402

CONFIG = ROOT / "config"


def load() -> str:
    return f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores"


def throughput(batch: int = 256, reference_runs: int = 3, repeats: int = 3) -> dict:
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
    print(f"throughput (best of {repeats}): engine {batch} runs in {eng:.1f} s = "
          f"{batch / eng:.2f} runs/s (CPU {min(eng_c):.1f} s); simulate {ref:.2f} s/run = "
          f"{1 / ref:.2f} runs/s (CPU {min(ref_c):.2f} s); ratio {out['ratio']:.1f}x wall, "
          f"{out['ratio_cpu']:.1f}x CPU ({out['load']})")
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
    doc = run_campaign(spec, Path(tmp) / "c", progress=False)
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
    parts = sys.argv[1:] or ["throughput", "throughput1024", "grid", "rss", "equality"]
    results = {}
    for p in parts:
        results[p] = (throughput(batch=1024, repeats=2) if p == "throughput1024"
                      else globals()[p]())
    print(json.dumps(results, indent=1, default=str))
