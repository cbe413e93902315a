"""A campaign's results: the parquet table, the printed summary and boundary, maps, the report.

``DIR/results.parquet`` has one row per run: ``row``, ``batch``, one column per axis (named as
the axis), then the engine's metric columns (``engine.metric_columns``; docs/campaigns.md,
"Results"). ``DIR/parts/`` holds one part file per finished batch (what ``--resume`` reads).
"""
from __future__ import annotations

import base64
import html
import io
import math
import os
from pathlib import Path

import numpy as np

from hyst_adaptive.core.config import ConfigError

__all__ = ["CampaignError", "CampaignWriteError", "CAMPAIGN_FILE", "PARTS_DIR", "RESULTS_FILE",
           "FORMAT_VERSION", "part_path", "rows_table", "combine_parts", "read_results", "campaign_summary", "boundary",
           "format_campaign_summary", "plot_map", "write_campaign_report", "column",
           "DEFAULT_MAP_METRIC", "map_metrics"]

CAMPAIGN_FILE = "campaign.json"
PARTS_DIR = "parts"
RESULTS_FILE = "results.parquet"
#: version of the results directory layout (campaign.json, parts/, results.parquet)
FORMAT_VERSION = 1
DEFAULT_MAP_METRIC = "max_abs_z1_last25"
#: rows listed as the worst cells in the summary
WORST = 5


class CampaignError(RuntimeError):
    """The campaign could not run (scheduler unreachable, a batch failed): exit status 4."""


class CampaignWriteError(CampaignError):
    """A result could not be written (disk full, ...): the finished batches are kept; exit
    status 6."""


def part_path(out: Path, batch_id: int) -> Path:
    return Path(out) / PARTS_DIR / f"batch-{batch_id:06d}.parquet"


def rows_table(axis_names: list, axis_rows: list, rows: list):
    """A pyarrow table of one batch: row, batch, the axes, the metrics (in that order)."""
    import pyarrow as pa
    cols: dict = {"row": [r["row"] for r in rows], "batch": [r["batch"] for r in rows]}
    for nm in axis_names:
        cols[nm] = [float(v[nm]) for v in axis_rows]
    names = []
    for r in rows:
        for k in r:
            if k not in cols and k not in names:
                names.append(k)
    for k in names:
        cols[k] = [r.get(k) for r in rows]
    table = pa.table(cols)
    # a column that is all null in one batch must not lose its type across parts
    fixed = []
    for f in table.schema:
        if pa.types.is_null(f.type):
            t = pa.bool_() if f.name == "tracks" else pa.float64()
            fixed.append(pa.field(f.name, t))
        else:
            fixed.append(f)
    return table.cast(pa.schema(fixed))


def combine_parts(out: Path, batch_ids: list):
    """Every part file into ``results.parquet`` (sorted by row), atomically; the table."""
    import pyarrow as pa
    import pyarrow.parquet as pq
    tables = [pq.read_table(part_path(out, b)) for b in batch_ids]
    table = pa.concat_tables(tables, promote_options="permissive") if tables else pa.table({})
    if table.num_rows:
        table = table.sort_by("row")
    path = Path(out) / RESULTS_FILE
    tmp = path.with_name("." + path.name + ".tmp")
    try:
        pq.write_table(table, tmp)
        os.replace(tmp, path)
    except OSError as exc:
        try:
            tmp.unlink()
        except OSError:
            pass
        raise CampaignWriteError(f"cannot write {path}: {exc.strerror or exc}; the part files "
                                 f"are kept (run again with --resume)") from None
    return table


def read_results(out):
    import pyarrow.parquet as pq
    path = Path(out) / RESULTS_FILE
    if not path.exists():
        raise ConfigError(f"{out}: no {RESULTS_FILE} (the campaign has not finished; run it "
                          f"again with --resume)")
    return pq.read_table(path)


def column(table, name: str) -> np.ndarray:
    """A column as numpy (floats with NaN for null; booleans with nulls as an object array)."""
    import pyarrow as pa
    col = table.column(name)
    if pa.types.is_boolean(col.type):
        return np.array(col.to_pylist(), dtype=object)
    if pa.types.is_integer(col.type) or pa.types.is_floating(col.type):
        return np.array(col.to_pylist(), dtype=float)
    return np.array(col.to_pylist(), dtype=object)


def map_metrics(table) -> list[str]:
    import pyarrow as pa
    return [f.name for f in table.schema if (pa.types.is_floating(f.type)
                                             or pa.types.is_integer(f.type))
            and f.name not in ("row", "batch")]


# ----------------------------------------------------------------------------- summary
def _fmt(v) -> str:
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "n/a"
    if isinstance(v, float):
        a = abs(v)
        return "0" if v == 0 else (f"{v:.4g}" if 1e-3 <= a < 1e5 else f"{v:.3e}")
    return str(v)


def boundary(table, a: str, b: str) -> list[dict]:
    """For each value of axis ``a``: the values of axis ``b`` at which every run tracks (over
    any other axes), their range, and whether they are one contiguous stretch of b's values."""
    av, bv = column(table, a), column(table, b)
    tr = column(table, "tracks")
    b_all = np.unique(bv)
    out = []
    for x in np.unique(av):
        sel = av == x
        ok_vals = []
        for y in b_all:
            cell = sel & (bv == y)
            if cell.any() and all(v is True for v in tr[cell]):
                ok_vals.append(float(y))
        pos = [int(np.searchsorted(b_all, y)) for y in ok_vals]
        contiguous = bool(pos) and pos[-1] - pos[0] + 1 == len(pos)
        out.append({"value": float(x), "tracks_count": len(ok_vals), "of": int(b_all.size),
                    "tracks_from": ok_vals[0] if ok_vals else None,
                    "tracks_to": ok_vals[-1] if ok_vals else None,
                    "contiguous": contiguous})
    return out


def campaign_summary(table, doc: dict) -> dict:
    """The numbers of the printed summary: counts, the worst cells, the boundary."""
    axes = list(doc.get("axes") or [])
    n = table.num_rows
    bounded = column(table, "bounded")
    tracks = column(table, "tracks")
    diverged = ~np.isnan(column(table, "diverged_at"))
    engines = column(table, "engine")
    worst_metric = DEFAULT_MAP_METRIC
    wm = column(table, worst_metric)
    rows = column(table, "row")
    axis_cols = {a: column(table, a) for a in axes}
    worst = []
    order = [int(i) for i in np.nonzero(diverged)[0]][:WORST]
    finite = [i for i in np.argsort(-np.nan_to_num(wm, nan=-np.inf)) if not diverged[i]]
    for i in order + [int(i) for i in finite[:WORST]]:
        worst.append({"row": int(rows[i]), **{a: float(axis_cols[a][i]) for a in axes},
                      "bounded": bool(bounded[i]), "tracks": tracks[i],
                      "diverged_at": None if not diverged[i] else
                      float(column(table, "diverged_at")[i]),
                      worst_metric: None if math.isnan(wm[i]) else float(wm[i])})
    out = {"runs": n, "bounded": int(sum(v is True for v in bounded)),
           "tracks": int(sum(v is True for v in tracks)),
           "not_tracking": int(sum(v is False for v in tracks)),
           "tracking_not_judged": int(sum(v is None for v in tracks)),
           "diverged": int(diverged.sum()),
           "engine": {str(e): int(sum(engines == e)) for e in np.unique(engines)},
           "worst_metric": worst_metric, "worst": worst, "boundary": None}
    grid_axes = [a for a in axes if np.unique(axis_cols[a]).size <= 200]
    if len(grid_axes) >= 2:
        out["boundary"] = {"axis": grid_axes[0], "over": grid_axes[1],
                           "rows": boundary(table, grid_axes[0], grid_axes[1])}
    elif len(axes) == 1:
        a = axes[0]
        ok = sorted(float(v) for v, t in zip(axis_cols[a], tracks) if t is True)
        out["boundary"] = {"axis": a, "tracks_from": ok[0] if ok else None,
                           "tracks_to": ok[-1] if ok else None, "tracks_count": len(ok)}
    return out


def format_campaign_summary(s: dict, doc: dict) -> str:
    timing = doc.get("timing") or {}
    lines = [f"campaign {doc.get('name')}: {s['runs']} runs"
             + (f", {timing['run_s']:.1f} s" if timing.get("run_s") is not None else "")
             + (f" ({timing['runs_per_s']:.1f} runs/s)" if timing.get("runs_per_s") else ""),
             f"  bounded        : {s['bounded']}/{s['runs']}"
             + (f"  ({s['diverged']} diverged)" if s["diverged"] else ""),
             f"  tracks         : {s['tracks']}/{s['runs']}"
             + (f"  (not judged {s['tracking_not_judged']})" if s["tracking_not_judged"] else ""),
             "  engine         : " + ", ".join(f"{k} {v}" for k, v in s["engine"].items())]
    if s["worst"]:
        lines.append(f"  worst cells ({s['worst_metric']}, diverged first):")
        for w in s["worst"]:
            vals = ", ".join(f"{k} = {_fmt(v)}" for k, v in w.items()
                             if k not in ("row", "bounded", "tracks", "diverged_at",
                                          s["worst_metric"]))
            what = (f"DIVERGED at t = {w['diverged_at']:.4g} s" if w["diverged_at"] is not None
                    else f"{_fmt(w[s['worst_metric']])}, tracks {_fmt(w['tracks'])}")
            lines.append(f"    row {w['row']:>6}: {vals}: {what}")
    b = s.get("boundary")
    if b and "rows" in b:
        lines.append(f"  boundary       : for each {b['axis']}, the {b['over']} where it tracks")
        for r in b["rows"]:
            rng = ("none" if r["tracks_from"] is None else
                   f"[{_fmt(r['tracks_from'])}, {_fmt(r['tracks_to'])}]"
                   + ("" if r["contiguous"] else " (not contiguous)"))
            lines.append(f"    {b['axis']} = {_fmt(r['value']):>8}: {rng}  "
                         f"({r['tracks_count']}/{r['of']})")
    elif b:
        lines.append(f"  boundary       : tracks for {b['axis']} in "
                     + ("none" if b["tracks_from"] is None else
                        f"[{_fmt(b['tracks_from'])}, {_fmt(b['tracks_to'])}]")
                     + f" ({b['tracks_count']} runs)")
    return "\n".join(lines)


# ----------------------------------------------------------------------------- maps
def _cells(table, x: str, y: str, metric: str):
    """Per (x, y) cell over the other axes: the worst (largest) metric, all bounded, all
    tracking."""
    xv, yv, mv = column(table, x), column(table, y), column(table, metric)
    bd, tr = column(table, "bounded"), column(table, "tracks")
    xs, ys = np.unique(xv), np.unique(yv)
    M = np.full((ys.size, xs.size), np.nan)
    B = np.ones_like(M, dtype=bool)
    TR = np.ones_like(M, dtype=bool)
    xi = np.searchsorted(xs, xv)
    yi = np.searchsorted(ys, yv)
    for k in range(xv.size):
        i, j = yi[k], xi[k]
        if not math.isnan(mv[k]):
            M[i, j] = mv[k] if math.isnan(M[i, j]) else max(M[i, j], mv[k])
        B[i, j] &= bd[k] is True
        TR[i, j] &= tr[k] is True
    return xs, ys, M, B, TR


def plot_map(table, x: str, y: str, metric: str, path, title: str = "") -> Path:
    """A PNG heatmap of ``metric`` over axes x and y (the worst over any other axes); cells
    not bounded marked with a cross, bounded but not tracking with a circle. Axes with more
    than 200 distinct values (random draws) are drawn as a scatter plot instead."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import LogNorm
    names = set(table.schema.names)
    for opt, nm in (("--x", x), ("--y", y), ("--metric", metric)):
        if nm not in names:
            raise ConfigError(f"{opt}: no column {nm!r} in the results (axes and metrics: "
                              f"{', '.join(n for n in table.schema.names if n not in ('row', 'batch'))})")
    if metric not in map_metrics(table):
        raise ConfigError(f"--metric: {metric!r} is not a numeric column")
    xs, ys, M, B, TR = _cells(table, x, y, metric)
    fig, ax = plt.subplots(figsize=(6.4, 4.8), dpi=100)
    finite = M[np.isfinite(M)]
    norm = None
    if finite.size and finite.min() > 0 and finite.max() / finite.min() > 100:
        norm = LogNorm(vmin=finite.min(), vmax=finite.max())
    scatter = xs.size > 200 or ys.size > 200
    if scatter:
        xv, yv, mv = column(table, x), column(table, y), column(table, metric)
        bd, tr = column(table, "bounded"), column(table, "tracks")
        sc = ax.scatter(xv, yv, c=mv, s=14, cmap="viridis", norm=norm)
        nb = np.array([v is not True for v in bd])
        nt = np.array([v is not True for v in tr]) & ~nb
        ax.scatter(xv[nb], yv[nb], marker="x", c="red", s=20, label="not bounded")
        ax.scatter(xv[nt], yv[nt], marker="o", facecolors="none", edgecolors="black", s=24,
                   label="bounded, not tracking")
    else:
        def edges(v):
            if v.size == 1:
                return np.array([v[0] - 0.5, v[0] + 0.5])
            mid = (v[1:] + v[:-1]) / 2
            return np.concatenate([[v[0] - (mid[0] - v[0])], mid, [v[-1] + (v[-1] - mid[-1])]])
        sc = ax.pcolormesh(edges(xs), edges(ys), np.ma.masked_invalid(M), cmap="viridis",
                           norm=norm, shading="flat")
        X, Y = np.meshgrid(xs, ys)
        nb = ~B
        nt = B & ~TR
        ax.scatter(X[nb], Y[nb], marker="x", c="red", s=22, label="not bounded")
        ax.scatter(X[nt], Y[nt], marker="o", facecolors="none", edgecolors="white", s=22,
                   linewidths=0.8, label="bounded, not tracking")
    fig.colorbar(sc, ax=ax, label=metric)
    ax.set_xlabel(x)
    ax.set_ylabel(y)
    ax.set_title(title or f"{metric}")
    from matplotlib.lines import Line2D
    # proxies: the circles are white on the map, black in the legend
    ax.legend(handles=[Line2D([], [], marker="x", color="red", linestyle="none"),
                       Line2D([], [], marker="o", markerfacecolor="none",
                              markeredgecolor="black", linestyle="none")],
              labels=["not bounded", "bounded, not tracking"], loc="upper left",
              bbox_to_anchor=(0, -0.13), ncol=2, fontsize=8, frameon=False)
    fig.tight_layout()
    path = Path(path)
    from hyst_adaptive.record.writer import writing
    try:
        with writing(path, "--out"):
            fig.savefig(path)
    finally:
        plt.close(fig)
    return path


# ----------------------------------------------------------------------------- report
def _table_html(head, rows) -> str:
    h = "".join(f"<th>{html.escape(str(c))}</th>" for c in head)
    body = "".join("<tr>" + "".join(f"<td>{html.escape(_fmt(c) if not isinstance(c, str) else c)}"
                                    f"</td>" for c in r) + "</tr>" for r in rows)
    return f"<table><tr>{h}</tr>{body}</table>"


def write_campaign_report(out, table, doc: dict, path, metrics=(DEFAULT_MAP_METRIC,)) -> Path:
    """A self-contained HTML page: the counts, the boundary, the worst cells, a map of each
    metric over the first two axes (images embedded), the spec and the timing."""
    import json
    import tempfile
    s = campaign_summary(table, doc)
    axes = list(doc.get("axes") or [])
    parts = ["<!DOCTYPE html><html><head><meta charset='utf-8'>"
             f"<title>campaign {html.escape(str(doc.get('name')))}</title><style>"
             "body{font-family:sans-serif;max-width:1100px;margin:2em auto;}"
             "table{border-collapse:collapse;margin:1em 0;font-size:90%}"
             "td,th{border:1px solid #bbb;padding:2px 6px;text-align:left}"
             "th{background:#eee} img{max-width:100%} figcaption{font-size:85%}"
             "pre{background:#f6f6f6;padding:0.5em;font-size:85%}"
             "</style></head><body>",
             f"<h1>Campaign {html.escape(str(doc.get('name')))}</h1>",
             f"<p>{s['runs']} runs; bounded {s['bounded']}, tracking {s['tracks']} (not tracking "
             f"{s['not_tracking']}, not judged {s['tracking_not_judged']}), diverged "
             f"{s['diverged']}. Engine: "
             + html.escape(", ".join(f"{k} {v}" for k, v in s["engine"].items())) + ".</p>"]
    b = s.get("boundary")
    if b and "rows" in b:
        parts.append(f"<h2>Boundary: for each {html.escape(b['axis'])}, the "
                     f"{html.escape(b['over'])} where every run tracks</h2>")
        parts.append(_table_html([b["axis"], "tracks from", "to", "cells", "contiguous"],
                                 [[r["value"], r["tracks_from"], r["tracks_to"],
                                   f"{r['tracks_count']}/{r['of']}", str(r["contiguous"])]
                                  for r in b["rows"]]))
    if s["worst"]:
        parts.append(f"<h2>Worst cells ({html.escape(s['worst_metric'])}, diverged first)</h2>")
        head = ["row", *axes, "bounded", "tracks", "diverged at", s["worst_metric"]]
        parts.append(_table_html(head, [[w["row"], *[w[a] for a in axes], str(w["bounded"]),
                                         str(w["tracks"]), w["diverged_at"],
                                         w[s["worst_metric"]]] for w in s["worst"]]))
    if len(axes) >= 2:
        parts.append("<h2>Maps</h2>")
        with tempfile.TemporaryDirectory() as tmp:
            for metric in metrics:
                png = Path(tmp) / "map.png"
                plot_map(table, axes[1], axes[0], metric, png,
                         f"{doc.get('name')}: {metric}")
                data = base64.b64encode(png.read_bytes()).decode()
                cap = (f"{metric} over {axes[1]} and {axes[0]} (worst over any other axes); "
                       f"x: not bounded, o: bounded but not tracking")
                parts.append(f"<figure><img alt='{html.escape(cap)}' src='data:image/png;base64,"
                             f"{data}'><figcaption>{html.escape(cap)}</figcaption></figure>")
    parts.append("<h2>Timing and versions</h2>")
    parts.append(_table_html(["", "value"], [[k, v] for k, v in (doc.get("timing") or {}).items()]
                             + [[k, str(v)] for k, v in (doc.get("versions") or {}).items()]))
    spec = dict(doc.get("spec") or {})
    spec.pop("scenario", None)
    parts.append("<h2>Spec</h2><pre>" + html.escape(json.dumps(spec, indent=1)) + "</pre>")
    parts.append("</body></html>")
    path = Path(path)
    from hyst_adaptive.record.writer import writing
    with writing(path, "--report"):
        path.write_text("\n".join(parts))
    return path
