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

from hyst_adaptive.campaign.spec import show_value
from hyst_adaptive.core.config import ConfigError

__all__ = ["CampaignError", "CampaignWriteError", "CAMPAIGN_FILE", "PARTS_DIR", "RESULTS_FILE",
           "FORMAT_VERSION", "part_path", "rows_table", "combine_parts", "read_results",
           "campaign_summary", "boundary", "boundary_1d", "format_campaign_summary", "plot_map",
           "write_campaign_report", "column", "DEFAULT_MAP_METRIC", "map_metrics", "TRACKS",
           "NOT_TRACKING", "NOT_JUDGED"]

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


def rows_table(axis_names: list, axis_rows: list, rows: list, axis_kinds: dict | None = None):
    """A pyarrow table of one batch: row, batch, the axes, the metrics (in that order).

    ``axis_kinds`` (name -> ``spec.AXIS_KINDS``, default number) fixes each axis column's type,
    the same in every part: float64 (null for a null value), bool, or string."""
    import pyarrow as pa
    kinds = axis_kinds or {}
    cols: dict = {"row": [r["row"] for r in rows], "batch": [r["batch"] for r in rows]}
    for nm in axis_names:
        vals = [v[nm] for v in axis_rows]
        kind = kinds.get(nm, "number")
        if kind == "number":
            cols[nm] = pa.array([None if v is None else float(v) for v in vals], pa.float64())
        elif kind == "bool":
            cols[nm] = pa.array([None if v is None else bool(v) for v in vals], pa.bool_())
        else:
            cols[nm] = pa.array([None if v is None else v if isinstance(v, str) else
                                 show_value(v) for v in vals], pa.string())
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
#: what a cell (the runs sharing the values of the axes looked at) counts as: every run tracks;
#: some run does not (a run that is not bounded does not track); no run fails but the tracking
#: of some was not judged (its tracking window holds too few samples or never starts, e.g. a link
#: fault lasting to the end: the verdict's ``tracks`` is null)
TRACKS, NOT_TRACKING, NOT_JUDGED = "tracks", "not tracking", "not judged"


def _fmt(v) -> str:
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "n/a"
    if isinstance(v, float):
        a = abs(v)
        return "0" if v == 0 else (f"{v:.4g}" if 1e-3 <= a < 1e5 else f"{v:.3e}")
    return str(v)


def _fmt_axis(v) -> str:
    """An axis value: numbers as _fmt, text as is, true/false, null."""
    v = _level(v)
    return _fmt(v) if isinstance(v, float) else show_value(v)


def _fmt_tracks(v) -> str:
    return NOT_JUDGED if v is None else str(v)


def _level(v):
    """An axis value as a cell key: numpy scalars as Python values, NaN (a null number) and
    None as None."""
    if isinstance(v, np.generic):
        v = v.item()
    if isinstance(v, float) and math.isnan(v):
        return None
    return v


def _levels(values) -> list:
    """The distinct values of an axis column, sorted (null first)."""
    return sorted({_level(v) for v in values},
                  key=lambda v: (v is not None, isinstance(v, str), 0 if v is None else v))


def _category(tracks) -> str:
    """TRACKS, NOT_TRACKING or NOT_JUDGED for the ``tracks`` verdicts of one cell's runs."""
    tracks = list(tracks)
    if any(v is False for v in tracks):
        return NOT_TRACKING
    if any(v is None for v in tracks):
        return NOT_JUDGED
    return TRACKS


def _stretch(ran: list, cats: list) -> dict:
    """Where the cells ``ran`` (in axis order) of categories ``cats`` track: counts, the range,
    and whether the tracking cells are one stretch of the cells that ran (a cell not judged
    between two tracking ones breaks it)."""
    ok = [k for k, c in enumerate(cats) if c == TRACKS]
    return {"tracks_count": len(ok), "not_tracking": cats.count(NOT_TRACKING),
            "not_judged": cats.count(NOT_JUDGED), "of": len(ran),
            "tracks_from": ran[ok[0]] if ok else None, "tracks_to": ran[ok[-1]] if ok else None,
            "contiguous": bool(ok) and ok[-1] - ok[0] + 1 == len(ok)}


def boundary(table, a: str, b: str) -> list[dict]:
    """For each value of axis ``a``: the values of axis ``b`` at which every run tracks (over
    any other axes), their range, and whether they are one contiguous stretch. Only the cells
    (a, b) that ran count (``of``): a zip campaign or a partial grid has fewer b values per a
    than b has overall; cells whose tracking was not judged are counted apart (``not_judged``),
    neither tracking nor not tracking."""
    av = [_level(v) for v in column(table, a)]
    bv = [_level(v) for v in column(table, b)]
    cells: dict = {}
    for x, y, t in zip(av, bv, column(table, "tracks")):
        cells.setdefault((x, y), []).append(t)
    b_levels = _levels(bv)
    out = []
    for x in _levels(av):
        ran = [y for y in b_levels if (x, y) in cells]
        out.append({"value": x, **_stretch(ran, [_category(cells[(x, y)]) for y in ran])})
    return out


def boundary_1d(table, a: str) -> dict:
    """The values of axis ``a`` at which every run tracks (over any other axes)."""
    cells: dict = {}
    for x, t in zip(column(table, a), column(table, "tracks")):
        cells.setdefault(_level(x), []).append(t)
    ran = _levels(cells)
    return {"axis": a, **_stretch(ran, [_category(cells[x]) for x in ran])}


def _tied(av, bv) -> bool:
    """Axis b's value follows from axis a's in every run (zipped axes): no boundary over b."""
    pairs = {(_level(x), _level(y)) for x, y in zip(av, bv)}
    return len(pairs) == len({p[0] for p in pairs})


def campaign_summary(table, doc: dict) -> dict:
    """The numbers of the printed summary: counts, the worst cells, the boundary.

    The boundary is taken for the first axis with at most 200 distinct values, over the next
    such axis not tied to it (zip), from the cells that ran; with no such second axis, over the
    first axis alone."""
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
        worst.append({"row": int(rows[i]), **{a: _level(axis_cols[a][i]) for a in axes},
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
    grid_axes = [a for a in axes if len(_levels(axis_cols[a])) <= 200]
    if axes and n:
        a = (grid_axes or axes)[0]
        over = next((b for b in grid_axes if b != a
                     and not _tied(axis_cols[a], axis_cols[b])), None)
        if over is not None:
            out["boundary"] = {"axis": a, "over": over, "rows": boundary(table, a, over)}
        else:
            out["boundary"] = boundary_1d(table, a)
    return out


def _counts(r: dict, unit: str = "") -> str:
    return (f"{r['tracks_count']}/{r['of']}{unit} track"
            + (f", {r['not_judged']} not judged" if r["not_judged"] else ""))


def format_campaign_summary(s: dict, doc: dict) -> str:
    timing = doc.get("timing") or {}
    lines = [f"campaign {doc.get('name')}: {s['runs']} runs"
             + (f", {timing['run_s']:.1f} s" if timing.get("run_s") is not None else "")
             + (f" ({timing['runs_per_s']:.1f} runs/s)" if timing.get("runs_per_s") else ""),
             f"  bounded        : {s['bounded']}/{s['runs']}"
             + (f"  ({s['diverged']} diverged)" if s["diverged"] else ""),
             f"  tracks         : {s['tracks']}/{s['runs']}  (not tracking {s['not_tracking']}"
             + (f", not judged {s['tracking_not_judged']}: too few samples in the tracking "
                f"window, or it never starts" if s["tracking_not_judged"] else "") + ")",
             "  engine         : " + ", ".join(f"{k} {v}" for k, v in s["engine"].items())]
    if s["worst"]:
        lines.append(f"  worst cells ({s['worst_metric']}, diverged first):")
        for w in s["worst"]:
            vals = ", ".join(f"{k} = {_fmt_axis(v)}" for k, v in w.items()
                             if k not in ("row", "bounded", "tracks", "diverged_at",
                                          s["worst_metric"]))
            what = (f"DIVERGED at t = {w['diverged_at']:.4g} s" if w["diverged_at"] is not None
                    else f"{_fmt(w[s['worst_metric']])}, " + ("tracking not judged"
                                                               if w["tracks"] is None
                                                               else f"tracks {w['tracks']}"))
            lines.append(f"    row {w['row']:>6}: {vals}: {what}")
    b = s.get("boundary")
    if b and "rows" in b:
        lines.append(f"  boundary       : for each {b['axis']}, the {b['over']} where it tracks "
                     f"(of the cells that ran)")
        for r in b["rows"]:
            rng = ("none" if r["tracks_from"] is None else
                   f"[{_fmt_axis(r['tracks_from'])}, {_fmt_axis(r['tracks_to'])}]"
                   + ("" if r["contiguous"] else " (not contiguous)"))
            lines.append(f"    {b['axis']} = {_fmt_axis(r['value']):>8}: {rng}  ({_counts(r)})")
    elif b:
        lines.append(f"  boundary       : tracks for {b['axis']} in "
                     + ("none" if b["tracks_from"] is None else
                        f"[{_fmt_axis(b['tracks_from'])}, {_fmt_axis(b['tracks_to'])}]"
                        + ("" if b["contiguous"] else " (not contiguous)"))
                     + f" ({_counts(b, ' values')})")
    return "\n".join(lines)


# ----------------------------------------------------------------------------- maps
#: a map cell: no run there, every run tracks, some run not bounded, all bounded but some not
#: tracking, none failing but some not judged (the markers of plot_map)
CELL_EMPTY, CELL_TRACKS, CELL_NOT_BOUNDED, CELL_NOT_TRACKING, CELL_NOT_JUDGED = range(5)


def _run_cell(bounded, tracks) -> int:
    if bounded is not True:
        return CELL_NOT_BOUNDED
    return {TRACKS: CELL_TRACKS, NOT_TRACKING: CELL_NOT_TRACKING,
            NOT_JUDGED: CELL_NOT_JUDGED}[_category([tracks])]


def _cells(table, x: str, y: str, metric: str):
    """Per (x, y) cell over the other axes: the worst (largest) metric and what the cell is
    (CELL_*: the worst of its runs, not bounded before not tracking before not judged)."""
    xv = [_level(v) for v in column(table, x)]
    yv = [_level(v) for v in column(table, y)]
    mv = column(table, metric)
    bd, tr = column(table, "bounded"), column(table, "tracks")
    xs, ys = _levels(xv), _levels(yv)
    xi = {v: k for k, v in enumerate(xs)}
    yi = {v: k for k, v in enumerate(ys)}
    M = np.full((len(ys), len(xs)), np.nan)
    C = np.full(M.shape, CELL_EMPTY, dtype=int)
    rank = {CELL_EMPTY: 0, CELL_TRACKS: 1, CELL_NOT_JUDGED: 2, CELL_NOT_TRACKING: 3,
            CELL_NOT_BOUNDED: 4}
    for k in range(len(xv)):
        i, j = yi[yv[k]], xi[xv[k]]
        if not math.isnan(mv[k]):
            M[i, j] = mv[k] if math.isnan(M[i, j]) else max(M[i, j], mv[k])
        c = _run_cell(bd[k], tr[k])
        if rank[c] > rank[int(C[i, j])]:
            C[i, j] = c
    return xs, ys, M, C


def _coords(levels: list):
    """Plot coordinates of an axis's values: the numbers themselves, or 0, 1, ... with the
    values as tick labels (text, true/false, null)."""
    if all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in levels):
        return np.array(levels, dtype=float), None
    return np.arange(len(levels), dtype=float), [show_value(v) for v in levels]


#: the markers of plot_map: (cell, marker, colour on the map, label)
_MARKS = ((CELL_NOT_BOUNDED, "x", "red", "not bounded"),
          (CELL_NOT_TRACKING, "o", "white", "bounded, not tracking"),
          (CELL_NOT_JUDGED, "^", "orange", "bounded, tracking not judged"))


def plot_map(table, x: str, y: str, metric: str, path, title: str = "") -> Path:
    """A PNG heatmap of ``metric`` over axes x and y (the worst over any other axes); cells
    not bounded marked with a cross, bounded but not tracking with a circle, bounded with the
    tracking not judged (no failing run) with a triangle; cells that did not run are blank.
    Text, true/false and null values are drawn as evenly spaced labelled columns or rows. Axes
    with more than 200 distinct values (random draws) are drawn as a scatter plot instead."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import LogNorm
    from matplotlib.lines import Line2D
    names = set(table.schema.names)
    for opt, nm in (("--x", x), ("--y", y), ("--metric", metric)):
        if nm not in names:
            raise ConfigError(f"{opt}: no column {nm!r} in the results (axes and metrics: "
                              f"{', '.join(n for n in table.schema.names if n not in ('row', 'batch'))})")
    if metric not in map_metrics(table):
        raise ConfigError(f"--metric: {metric!r} is not a numeric column")
    xs, ys, M, C = _cells(table, x, y, metric)
    cx, xlabels = _coords(xs)
    cy, ylabels = _coords(ys)
    fig, ax = plt.subplots(figsize=(6.4, 4.8), dpi=100)
    finite = M[np.isfinite(M)]
    norm = None
    if finite.size and finite.min() > 0 and finite.max() / finite.min() > 100:
        norm = LogNorm(vmin=finite.min(), vmax=finite.max())
    scatter = len(xs) > 200 or len(ys) > 200
    if scatter:
        xi = {v: k for k, v in enumerate(xs)}
        yi = {v: k for k, v in enumerate(ys)}
        xv = np.array([cx[xi[_level(v)]] for v in column(table, x)])
        yv = np.array([cy[yi[_level(v)]] for v in column(table, y)])
        mv = column(table, metric)
        cell = np.array([_run_cell(b, t) for b, t in zip(column(table, "bounded"),
                                                         column(table, "tracks"))])
        sc = ax.scatter(xv, yv, c=mv, s=14, cmap="viridis", norm=norm)
        for c, marker, colour, label in _MARKS:
            sel = cell == c
            kw = ({"c": "red"} if marker == "x" else
                  {"facecolors": "none", "edgecolors": "black" if c == CELL_NOT_TRACKING
                   else colour})
            ax.scatter(xv[sel], yv[sel], marker=marker, s=22, label=label, **kw)
    else:
        def edges(v):
            if v.size == 1:
                return np.array([v[0] - 0.5, v[0] + 0.5])
            mid = (v[1:] + v[:-1]) / 2
            return np.concatenate([[v[0] - (mid[0] - v[0])], mid, [v[-1] + (v[-1] - mid[-1])]])
        sc = ax.pcolormesh(edges(cx), edges(cy), np.ma.masked_invalid(M), cmap="viridis",
                           norm=norm, shading="flat")
        X, Y = np.meshgrid(cx, cy)
        for c, marker, colour, label in _MARKS:
            sel = C == c
            kw = ({"c": colour} if marker == "x" else
                  {"facecolors": "none", "edgecolors": colour, "linewidths": 0.8})
            ax.scatter(X[sel], Y[sel], marker=marker, s=22, label=label, **kw)
    if xlabels is not None:
        ax.set_xticks(cx, xlabels)
    if ylabels is not None:
        ax.set_yticks(cy, ylabels)
    fig.colorbar(sc, ax=ax, label=metric)
    ax.set_xlabel(x)
    ax.set_ylabel(y)
    ax.set_title(title or f"{metric}")
    # proxies: the circles are white on the map, black in the legend
    ax.legend(handles=[Line2D([], [], marker=marker, linestyle="none",
                              **({"color": colour} if marker == "x" else
                                 {"markerfacecolor": "none",
                                  "markeredgecolor": "black" if colour == "white" else colour}))
                       for _c, marker, colour, _label in _MARKS],
              labels=[label for *_rest, label in _MARKS], loc="upper left",
              bbox_to_anchor=(0, -0.13), ncol=3, fontsize=8, frameon=False)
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
                     f"{html.escape(b['over'])} where every run tracks (of the cells that "
                     f"ran)</h2>")
        parts.append(_table_html([b["axis"], "tracks from", "to", "cells tracking",
                                  "not judged", "contiguous"],
                                 [[_fmt_axis(r["value"]), _fmt_axis(r["tracks_from"]),
                                   _fmt_axis(r["tracks_to"]), f"{r['tracks_count']}/{r['of']}",
                                   r["not_judged"], str(r["contiguous"])]
                                  for r in b["rows"]]))
    elif b:
        parts.append(f"<h2>Boundary: the {html.escape(b['axis'])} where every run tracks</h2>")
        parts.append(_table_html(["tracks from", "to", "values tracking", "not judged",
                                  "contiguous"],
                                 [[_fmt_axis(b["tracks_from"]), _fmt_axis(b["tracks_to"]),
                                   f"{b['tracks_count']}/{b['of']}", b["not_judged"],
                                   str(b["contiguous"])]]))
    if s["worst"]:
        parts.append(f"<h2>Worst cells ({html.escape(s['worst_metric'])}, diverged first)</h2>")
        head = ["row", *axes, "bounded", "tracks", "diverged at", s["worst_metric"]]
        parts.append(_table_html(head, [[w["row"], *[_fmt_axis(w[a]) for a in axes],
                                         str(w["bounded"]), _fmt_tracks(w["tracks"]),
                                         w["diverged_at"], w[s["worst_metric"]]]
                                        for w in s["worst"]]))
    if len(axes) >= 2:
        parts.append("<h2>Maps</h2>")
        with tempfile.TemporaryDirectory() as tmp:
            for metric in metrics:
                png = Path(tmp) / "map.png"
                plot_map(table, axes[1], axes[0], metric, png,
                         f"{doc.get('name')}: {metric}")
                data = base64.b64encode(png.read_bytes()).decode()
                cap = (f"{metric} over {axes[1]} and {axes[0]} (worst over any other axes); "
                       f"x: not bounded, o: bounded but not tracking, triangle: bounded, "
                       f"tracking not judged")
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
