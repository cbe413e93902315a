"""The "bounded" verdict: one rule for ``simulate``, ``launch`` and ``analyze`` (docs/analysis.md)."""
from __future__ import annotations

import numpy as np

from hyst_adaptive.analysis import metrics as M
from hyst_adaptive.analysis.metrics import json_float
from hyst_adaptive.analysis.run import RunData
from hyst_adaptive.core.simulator import DIVERGENCE_LIMIT

__all__ = ["BOUND_LIMIT", "GROWTH_FACTOR", "GROWTH_FLOOR", "BOUNDED_RULE", "bounded_verdict"]

#: a state, command or estimate at or beyond this stops ``simulate`` and fails the verdict
BOUND_LIMIT = DIVERGENCE_LIMIT
GROWTH_FACTOR = M.GROWTH_FACTOR
GROWTH_FLOOR = M.GROWTH_FLOOR
#: the "bounded" rule (also printed in the JSON)
BOUNDED_RULE = (f"bounded = every recorded sample of x, z, u_c, u, v and the estimates is finite "
                f"and below {BOUND_LIMIT:g} in magnitude, the recording is not marked diverged, "
                f"and, on the part of the run after the last fault, no signal's max |.| over "
                f"the last quarter exceeds {GROWTH_FACTOR:g} x its max |.| over the first three "
                f"quarters + {GROWTH_FLOOR:g} (growth faster than ~t^2.4 is taken as unbounded)")


def bounded_verdict(d: RunData) -> dict:
    signals = {}
    for i in range(d.n):
        signals[f"x{i + 1}"] = d.x[:, i]
        signals[f"z{i + 1}"] = d.z[:, i]
    for i in range(d.m):
        signals[f"uc{i + 1}"] = d.uc[:, i]
        signals[f"u{i + 1}"] = d.u[:, i]
        signals[f"v{i + 1}"] = d.v[:, i]
    for j, nm in enumerate(d.estimate_names):
        signals[nm] = d.est[:, j]
    t = d.t
    t_last_fault = max([e["t"] for e in d.events], default=t[0])
    g = M.growth_check(t, signals, t_last_fault, GROWTH_FACTOR, GROWTH_FLOOR)
    growth_checked, ratios, growing = g["checked"], {k: json_float(v) for k, v in g["ratios"].items()}, \
        {k: json_float(v) for k, v in g["growing"].items()}
    nonfinite, over = [], []
    # rule 1 on every recorded sample, not only the grid: a sample whose partner on another
    # topic was dropped is off the grid but still recorded
    for nm, s in d.recorded.items():
        if not np.all(np.isfinite(s)):
            nonfinite.append(nm)
            continue
        if s.size and np.abs(s).max() >= BOUND_LIMIT:
            over.append(nm)
    end = d.end or {}
    diverged = end.get("complete") == "diverged" or end.get("diverged_at") not in (None, "None",
                                                                                     "")
    ok = not (nonfinite or over or growing or diverged)
    return {"bounded": ok, "rule": BOUNDED_RULE,
            # the simulator's own stopping criterion: finite, below the limit, not diverged
            "finite_and_below_limit": not (nonfinite or over or diverged),
            "nonfinite": nonfinite, "over_limit": over, "growing": growing,
            "growth_checked": growth_checked, "growth_ratio": ratios,
            "growth_segment": [json_float(t_last_fault), json_float(t[-1])], "marked_diverged": bool(diverged),
            "diverged_at": json_float(end.get("diverged_at")) if diverged and end.get(
                "diverged_at") not in (None, "None", "") else None}
