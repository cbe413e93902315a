"""Tables for the console, and one-page Markdown / HTML reports of analysed recordings."""
from __future__ import annotations

import base64
import datetime as _dt
import html
import os
from pathlib import Path

from hyst_adaptive.record import EVENT_TOPICS

__all__ = ["comparison_rows", "drops_label", "format_run", "format_comparison",
           "write_report", "fmt"]


def fmt(v, digits: int = 4) -> str:
    if v is None:
        return "n/a"
    if isinstance(v, bool):
        return "yes" if v else "NO"
    if isinstance(v, float):
        if v == 0:
            return "0"
        a = abs(v)
        return f"{v:.{digits}g}" if 1e-3 <= a < 1e5 else f"{v:.{digits - 1}e}"
    if isinstance(v, (list, tuple)):
        return ", ".join(fmt(x, digits) for x in v)
    return str(v)


def _status(r) -> str:
    if r["truncated"]:
        tr = r["truncation"]
        return (f"TRUNCATED at byte {tr['offset']} of {tr['file_size']} ({tr['reason']}); "
                f"analysed up to t = {r['t_end']:.6g} s")
    if not r["clean_finish"]:
        return f"no end record (run did not finish cleanly); data up to t = {r['t_end']:.6g} s"
    end = r.get("end_metadata") or {}
    if end.get("complete") == "diverged":
        return f"DIVERGED at t = {end.get('diverged_at')} s"
    return "complete" if r["complete"] else f"stopped at t = {r['t_end']:.6g} s"


def _timing_worst(r):
    """Worst per-step topic (event topics such as /diagnostics excluded)."""
    tops = {k: v for k, v in r["timing"]["topics"].items() if k not in EVENT_TOPICS}
    missed = max((v.get("missed_steps", 0) for v in tops.values()), default=0)
    dup = max((v.get("duplicated", 0) for v in tops.values()), default=0)
    p99 = max((v["period_log_s"]["p99"] or 0 for v in tops.values() if "period_log_s" in v),
              default=None)
    lat = r["timing"]["latency"]
    lat99 = lat["state_to_output"]["p99"] if lat.get("available") else None
    return missed, dup, p99, lat99


def drops_label(r) -> str:
    """One line on what the recording lacks: recorder drops (end record) and grid gaps."""
    dr = r.get("drops")
    if dr is None:                             # a document written before drops were reported
        return "n/a"
    if dr["recorder_dropped"] is None:
        rec = "recorder drops unknown" + ("" if dr["end_record"] else " (no end record)")
    else:
        rec = f"recorder dropped {dr['recorder_dropped']}"
        by = {k: v for k, v in (dr.get("dropped_by_topic") or {}).items() if v}
        if by:
            rec += " (" + ", ".join(f"{k} {v}" for k, v in sorted(by.items())) + ")"
    if not dr["grid_gap_count"]:
        return rec + "; no gaps on the sample grid"
    return (rec + f"; {dr['grid_gaps']} controller sample(s) missing in "
                  f"{dr['grid_gap_count']} gap(s), largest {fmt(dr['largest_gap_s'])} s")


def comparison_rows(runs: list) -> list[tuple[str, list]]:
    """(label, [value per run]) rows of the side-by-side table."""
    m = max(r["m"] for r in runs)
    rows = [
        ("file", [Path(r["file"]).name for r in runs]),
        ("scenario", [r["name"] for r in runs]),
        ("source / mode", [f"{r['source']} / {r['mode']}" for r in runs]),
        ("sign(z_n)", [r["sign"]["mode"] + ("" if r["sign"]["mode"] == "sign"
                                            else f" eps={r['sign']['epsilon']:g}") for r in runs]),
        ("dt [s]", [r["dt"] for r in runs]),
        ("status", [_status(r) for r in runs]),
        ("samples", [r["samples"] for r in runs]),
        ("dropped / gaps", [drops_label(r) for r in runs]),
        ("rms_z1", [r["rms_z1"] for r in runs]),
        ("max_abs_z1", [r["max_abs_z1"] for r in runs]),
        ("iae_z1", [r["iae_z1"] for r in runs]),
        ("ise_z1", [r["ise_z1"] for r in runs]),
        ("rms_z1_last25", [r["rms_z1_last25"] for r in runs]),
        ("max_abs_z1_last25", [r["max_abs_z1_last25"] for r in runs]),
    ]
    nf = max(len(r["faults"]) for r in runs)
    for k in range(nf):
        rows.append((f"fault {k + 1}", [_fault_label(r["faults"][k]) if k < len(r["faults"])
                                        else "-" for r in runs]))
        rows.append(("  max |z1| after", [r["faults"][k]["max_abs_z1_window"]
                                           if k < len(r["faults"]) else None for r in runs]))
        rows.append(("  recovery [s] (band)", [
            (("never" if r["faults"][k]["recovery_time"] is None else fmt(r["faults"][k]["recovery_time"])) + f" ({r['band']:g})")
            if k < len(r["faults"]) else "-" for r in runs]))
    for i in range(m):
        def g(key, r, i=i):
            return r[key][i] if i < len(r[key]) else None
        rows += [(f"TV(uc{i + 1})/s", [g("tv_uc_per_s", r) for r in runs]),
                 (f"TV(uc{i + 1})/s last25", [g("tv_uc_per_s_last25", r) for r in runs]),
                 (f"effort int uc{i + 1}^2", [g("effort_uc", r) for r in runs]),
                 (f"max |uc{i + 1}|", [g("max_abs_uc", r) for r in runs]),
                 (f"max |u{i + 1}|", [g("max_abs_u", r) for r in runs])]
    names = []
    for r in runs:
        names += [k for k in r["final_estimates"] if k not in names]
    for nm in names:
        rows.append((f"final {nm}", [r["final_estimates"].get(nm) for r in runs]))
    for nm in [n for n in names if n.startswith("kappa_hat")]:
        rows.append((f"growth {nm} last25", [r["kappa_hat_growth_last25"].get(nm)
                                            for r in runs]))
    rows += [
        ("b_hat in bounds", [r.get("b_hat_within_bounds") for r in runs]),
        ("projection active share", [r.get("projection_active_share") for r in runs]),
        ("bounded", [r["bounded"] for r in runs]),
        ("tracks", [r.get("tracks") for r in runs]),
        ("max |y - y_r| after last fault", [(r["verdicts"].get("tracking") or {}).get(
            "max_abs_error") for r in runs]),
        ("theorem check", [_theorem_label(r) for r in runs]),
    ]
    worst = [_timing_worst(r) for r in runs]
    rows += [("missed steps (worst topic)", [w[0] for w in worst]),
             ("duplicated (worst topic)", [w[1] for w in worst]),
             ("log period p99 [s] (worst)", [w[2] for w in worst]),
             ("latency state->output p99 [s]", [w[3] for w in worst])]
    return rows


def _fault_label(f) -> str:
    what = f"stuck at {f['value']:g}" if f["kind"] == "stuck" else (
        f"rho = {f['value']:g}" if f["value"] is not None else str(f["kind"]))
    return f"t={f['t']:g} a{f['actuator']} {what} ({f['source']})"


def _theorem_label(r) -> str:
    th = r["verdicts"]["theorem"]
    if not th.get("checked"):
        return f"not checked ({th.get('reason')})"
    worst = max((iv["max_increase"] or 0 for iv in th["intervals"]), default=0.0)
    if th["holds"]:
        return f"holds (max rise {fmt(worst, 3)})"
    return (f"{len(th['violations'])} interval(s) above tolerance (max rise {fmt(worst, 3)}"
            + (", O(epsilon) boundary layer" if th["sign_mode"] != "sign" else "") + ")")


def _table_text(header, rows) -> str:
    cells = [[str(h) for h in header]] + [[lab] + [fmt(v) for v in vals] for lab, vals in rows]
    widths = [max(len(c[k]) for c in cells) for k in range(len(header))]
    widths = [min(w, 60) for w in widths]
    out = []
    for j, c in enumerate(cells):
        out.append("  ".join(x.ljust(widths[k]) for k, x in enumerate(c)).rstrip())
        if j == 0:
            out.append("  ".join("-" * w for w in widths))
    return "\n".join(out)


def format_run(r) -> str:
    """The console summary of one analysed recording."""
    lines = [f"{r['file']}: {r['name']} ({r['source']}/{r['mode']}, sign -> {r['sign']['mode']}"
             + ("" if r["sign"]["mode"] == "sign" else f" eps {r['sign']['epsilon']:g}") + ")",
             f"  status         : {_status(r)}; {r['samples']} samples, {r['messages']} messages",
             f"  drops          : {drops_label(r)}",
             f"  |z1|           : rms {fmt(r['rms_z1'])}  max {fmt(r['max_abs_z1'])}  "
             f"IAE {fmt(r['iae_z1'])}  ISE {fmt(r['ise_z1'])}",
             f"  |z1| last 25%  : rms {fmt(r['rms_z1_last25'])}  max {fmt(r['max_abs_z1_last25'])}"]
    for f in r["faults"]:
        lines.append(f"  fault          : {_fault_label(f)}: max |z1| after "
                     f"{fmt(f['max_abs_z1_window'])}, recovery into |z1| <= {r['band']:g}: "
                     + ("never" if f["recovery_time"] is None else f"{f['recovery_time']:.4g} s"))
    for i in range(r["m"]):
        lines.append(f"  uc{i + 1}            : TV/s {fmt(r['tv_uc_per_s'][i])} (last 25% "
                     f"{fmt(r['tv_uc_per_s_last25'][i])})  effort {fmt(r['effort_uc'][i])}  "
                     f"max |uc| {fmt(r['max_abs_uc'][i])}  max |u| {fmt(r['max_abs_u'][i])}")
    lines.append("  final estimates: " + "  ".join(f"{k} {fmt(v)}"
                                                   for k, v in r["final_estimates"].items()))
    if "b_hat_bounds" in r:
        lines.append(f"  b_hat          : in [{r['b_hat_bounds'][0]:g}, {r['b_hat_bounds'][1]:g}]: "
                     f"{fmt(r['b_hat_within_bounds'])}; projection active "
                     f"{100 * (r['projection_active_share'] or 0):.2f} % of the time")
    ad = r.get("adaptation")
    if ad is not None:
        from hyst_adaptive.analysis.adaptation import format_adaptation
        lines.append(f"  adaptation     : {format_adaptation(ad)}")
        for w in ad.get("warnings", []):
            lines.append(f"    WARNING: {w}")
    lines.append("  kappa_hat drift: " + "  ".join(
        f"{k} {fmt(v)}" for k, v in r["kappa_hat_growth_last25"].items()) + " over the last 25%")
    bv = r["verdicts"]["bounded"]
    extra = []
    if bv["nonfinite"]:
        extra.append("non-finite: " + ", ".join(bv["nonfinite"]))
    if bv["over_limit"]:
        extra.append("over limit: " + ", ".join(bv["over_limit"]))
    if bv["growing"]:
        extra.append("growing: " + ", ".join(bv["growing"]))
    if bv["marked_diverged"]:
        extra.append("recording marked diverged")
    lines.append(f"  bounded        : {fmt(bv['bounded'])}" + (f" ({'; '.join(extra)})"
                                                              if extra else ""))
    tr = r["verdicts"].get("tracking")
    if tr is not None:
        from hyst_adaptive.analysis.summary import format_tracking
        lines.append(f"  tracks         : {format_tracking(tr)}")
    lines.append(f"  theorem check  : {_theorem_label(r)}")
    th = r["verdicts"]["theorem"]
    if th.get("gaps"):
        lines.append(f"    {th['gaps']['intervals_spanning_gaps']} interval(s) span gaps "
                     f"({th['gaps']['missing_samples']} samples missing): W not integrated "
                     f"across them")
    for iv in th.get("violations", []):
        lines.append(f"    interval [{iv['t_start']:g}, {iv['t_end']:g}] s: W rose by "
                     f"{fmt(iv['max_increase'])} > tolerance {fmt(iv['tolerance'])}"
                     + (f" (largest rise reached at t = {iv['t_of_max_increase']:.6g} s)"
                        if iv.get("t_of_max_increase") is not None else ""))
    lines += _link_lines(r)
    missed, dup, p99, lat99 = _timing_worst(r)
    lat = r["timing"]["latency"]
    lines.append(f"  timing         : missed steps {missed}, duplicated {dup}, log period p99 "
                 f"{fmt(p99)} s; latency "
                 + (f"state->command p50/p99/max {fmt(lat['state_to_command']['p50'])}/"
                    f"{fmt(lat['state_to_command']['p99'])}/{fmt(lat['state_to_command']['max'])}"
                    f" s, state->output p99 {fmt(lat99)} s ({lat['basis']})"
                    if lat.get("available") else f"n/a ({lat['reason']})"))
    dl = r.get("deadlines") or {}
    if dl.get("available"):
        ld = dl["loop_delay_s"]
        pt = dl["plant_ticks"]
        lines.append(f"  deadlines      : outputs in time {100 * dl['in_time_share']:.2f} %, late "
                     f"{100 * dl['late_share']:.2f} %, never {100 * dl['never_share']:.2f} %; "
                     f"loop delay p50/p99/max {fmt(ld['p50'])}/{fmt(ld['p99'])}/{fmt(ld['max'])}"
                     f" s; plant ticks missed {pt['missed']} "
                     f"({100 * (pt['missed_share'] or 0):.2f} %)")
    return "\n".join(lines)


def _link_fault_label(f) -> str:
    what = ("outage" if f["kind"] == "outage" else
            ", ".join(x for x in ((f"drop {f['drop']:g}" if f.get("drop") else ""),
                                  (f"delay {f['delay'] * 1e3:g} ms" if f.get("delay") else ""))
                      if x))
    end = "end" if f["end"] is None else f"{f['end']:g}"
    return f"{what} [{f['start']:g}, {end}] s ({f['source']})"


def _link_rows(r) -> list:
    rows = []
    for name, L in (r.get("links") or {}).get("links", {}).items():
        if not (L["faults"] or L["state_changes"]):
            continue
        rows.append([name, "; ".join(_link_fault_label(f) for f in L["faults"]) or "none",
                     fmt(L["time_held_s"]), fmt(L["time_safe_s"]), fmt(L["stale_fraction"]),
                     L["stale_episodes"], fmt(L["longest_stale_s"])])
    return rows


_LINK_HEAD = ["link", "faults", "held [s]", "safe [s]", "stale share", "episodes",
              "longest [s]"]


def _link_lines(r) -> list[str]:
    links = r.get("links") or {}
    rows = _link_rows(r)
    out = []
    for row in rows:
        out.append(f"  link           : {row[0]}: {row[1]}; stale {row[2]} s held + {row[3]} s "
                   f"safe ({row[5]} episode(s), longest {row[6]} s)")
    tt = links.get("true_tracking")
    if rows and tt:
        out.append(f"  x1 - y_r       : rms {fmt(tt['rms'])} (last 25% {fmt(tt['rms_last_quarter'])})"
                   f", during link faults {fmt(tt['rms_during_link_faults'])}, outside "
                   f"{fmt(tt['rms_outside_link_faults'])}")
    return out


def format_comparison(runs) -> str:
    header = ["metric"] + [f"[{k + 1}]" for k in range(len(runs))]
    return _table_text(header, comparison_rows(runs))


def _timing_rows(r):
    rows = []
    for topic, v in r["timing"]["topics"].items():
        ps = v.get("period_stamp_s") or {}
        pl = v.get("period_log_s") or {}
        rows.append([topic, v["count"], fmt(v.get("rate_hz")), fmt(ps.get("p50")),
                     fmt(ps.get("p99")), fmt(ps.get("max")), fmt(pl.get("p50")),
                     fmt(pl.get("p99")), fmt(pl.get("max")), v.get("missed_steps", "-"),
                     v.get("duplicated", "-")])
    return rows


_TIMING_HEAD = ["topic", "count", "rate [Hz]", "stamp period p50", "p99", "max",
                "log period p50", "p99", "max", "missed", "dup"]


# ----------------------------------------------------------------------------- md / html
def _md_table(header, rows) -> str:
    esc = (lambda s: str(s).replace("|", "\\|"))
    out = ["| " + " | ".join(esc(h) for h in header) + " |",
           "|" + "|".join("---" for _ in header) + "|"]
    out += ["| " + " | ".join(esc(c) for c in row) + " |" for row in rows]
    return "\n".join(out)


def _html_table(header, rows) -> str:
    out = ["<table><thead><tr>" + "".join(f"<th>{html.escape(str(h))}</th>" for h in header)
           + "</tr></thead><tbody>"]
    out += ["<tr>" + "".join(f"<td>{html.escape(str(c))}</td>" for c in row) + "</tr>"
            for row in rows]
    out.append("</tbody></table>")
    return "\n".join(out)


def _blocks(runs, figures):
    """The report as a list of ('h', level, text) / ('p', text) / ('table', header, rows) /
    ('img', path, caption) / ('pre', text) blocks."""
    b = [("h", 1, "hyst_adaptive recording analysis"),
         ("p", f"Generated {_dt.datetime.now(_dt.timezone.utc).isoformat(timespec='seconds')} "
               f"by `hyst-adaptive analyze` from {len(runs)} recording(s). Numbers are computed "
               "from the recordings alone (signals, fault events, scenario in the MCAP metadata).")]
    for r in runs:
        if (r.get("drops") or {}).get("any"):
            b.append(("p", f"**Warning**: {Path(r['file']).name} lacks records: "
                           f"{drops_label(r)}. Metrics use the samples present (by stamp)."))
    if any(r["truncated"] for r in runs):
        for r in runs:
            if r["truncated"]:
                b.append(("p", f"**Warning**: {Path(r['file']).name} is truncated: "
                               f"{_status(r)}."))
    header = ["metric"] + [f"[{k + 1}] {Path(r['file']).name}" for k, r in enumerate(runs)]
    b.append(("h", 2, "Summary" if len(runs) == 1 else "Side-by-side comparison"))
    b.append(("table", header, [[lab] + [fmt(v) for v in vals]
                                for lab, vals in comparison_rows(runs)]))
    for k, r in enumerate(runs):
        b.append(("h", 2, f"[{k + 1}] {Path(r['file']).name}: {r['name']}"))
        b.append(("p", f"Status: {_status(r)}. Source {r['source']}, mode {r['mode']}, "
                       f"dt = {r['dt']:g} s, sign(z_n) realised as {r['sign']['mode']}"
                       + ("" if r["sign"]["mode"] == "sign"
                          else f" (epsilon {r['sign']['epsilon']:g})") + "."))
        if r["faults"]:
            b.append(("h", 3, "Fault events (from the recording)"))
            b.append(("table", ["t [s]", "actuator", "kind", "value", "source",
                                "max |z1| in window", f"recovery into |z1|<={r['band']:g} [s]"],
                      [[fmt(f["t"]), f["actuator"], f["kind"], fmt(f["value"]), f["source"],
                        fmt(f["max_abs_z1_window"]),
                        "never" if f["recovery_time"] is None else fmt(f["recovery_time"])]
                       for f in r["faults"]]))
        bv, th = r["verdicts"]["bounded"], r["verdicts"]["theorem"]
        b.append(("h", 3, "Verdicts"))
        b.append(("p", f"**bounded: {fmt(bv['bounded'])}**. Rule: {bv['rule']}."
                  + (f" Growing signals: {', '.join(bv['growing'])}." if bv["growing"] else "")
                  + (f" Non-finite: {', '.join(bv['nonfinite'])}." if bv["nonfinite"] else "")))
        tr = r["verdicts"].get("tracking")
        if tr is not None:
            from hyst_adaptive.analysis.summary import format_tracking
            b.append(("p", f"**tracks: {format_tracking(tr)}**. Rule: {tr['rule']}."))
        if th.get("checked"):
            b.append(("p", f"**Theorem 1 check: {_theorem_label(r)}.** Tolerance: "
                           f"{th['tolerance_rule']}. D bound used: {fmt(th['D_bound'])}. "
                           f"{th['note']}"))
            gaps = th.get("gaps")
            if gaps:
                b.append(("p", f"Gaps: {gaps['count']} gap(s), {gaps['missing_samples']} "
                               f"samples missing, {gaps['intervals_spanning_gaps']} interval(s) "
                               f"span a gap; {gaps['rule']}."))
            b.append(("table", ["interval [s]", "W at start", "max rise", "reached at [s]",
                                "tolerance", "within"] + (["gaps", "not integrated"]
                                                          if gaps else []),
                      [[f"[{iv['t_start']:g}, {iv['t_end']:g}]", fmt(iv["W_start"]),
                        fmt(iv["max_increase"]), fmt(iv.get("t_of_max_increase")),
                        fmt(iv["tolerance"]), fmt(iv["within"])]
                       + ([iv.get("gaps", 0), fmt(iv.get("integral_not_integrated"))]
                          if gaps else [])
                       for iv in th["intervals"]]))
        else:
            b.append(("p", f"Theorem check not done: {th.get('reason')}"))
        link_rows = _link_rows(r)
        if link_rows:
            b.append(("h", 3, "Communication links"))
            tt = (r.get("links") or {}).get("true_tracking") or {}
            b.append(("p", "Time each receiver spent with a stale input (held: last value, no "
                           "adaptation; safe: the configured safe command), from /links/events. "
                           f"True tracking error x1 - y_r: rms {fmt(tt.get('rms'))}, during link "
                           f"faults {fmt(tt.get('rms_during_link_faults'))}, outside "
                           f"{fmt(tt.get('rms_outside_link_faults'))}."))
            b.append(("table", _LINK_HEAD, link_rows))
        b.append(("h", 3, "Timing"))
        b.append(("table", _TIMING_HEAD, _timing_rows(r)))
        lat = r["timing"]["latency"]
        if lat.get("available"):
            b.append(("table", ["latency [s]", "p50", "p99", "max"],
                      [[k, fmt(lat[k]["p50"]), fmt(lat[k]["p99"]), fmt(lat[k]["max"])]
                       for k in ("state_to_command", "command_to_output", "state_to_output")]))
        else:
            b.append(("p", f"Latency: not available ({lat['reason']})."))
        for path, caption in figures.get(k, []):
            b.append(("img", path, caption))
    if figures.get("overlay"):
        b.append(("h", 2, "Overlays"))
        for path, caption in figures["overlay"]:
            b.append(("img", path, caption))
    return b


def write_report(path, runs, figures: dict) -> Path:
    """Write ``runs`` (analysis dicts) and ``figures`` ({run index or 'overlay': [(png, caption)]})
    as Markdown (.md) or self-contained HTML (.html, images embedded)."""
    path = Path(path)
    blocks = _blocks(runs, figures)
    if path.suffix.lower() in (".html", ".htm"):
        parts = ["<!DOCTYPE html><html><head><meta charset='utf-8'>"
                 "<title>hyst_adaptive analysis</title><style>"
                 "body{font-family:sans-serif;max-width:1100px;margin:2em auto;}"
                 "table{border-collapse:collapse;margin:1em 0;font-size:90%}"
                 "td,th{border:1px solid #bbb;padding:2px 6px;text-align:left}"
                 "th{background:#eee} img{max-width:100%} figcaption{font-size:85%}"
                 "</style></head><body>"]
        for bl in blocks:
            if bl[0] == "h":
                parts.append(f"<h{bl[1]}>{html.escape(bl[2])}</h{bl[1]}>")
            elif bl[0] == "p":
                txt = html.escape(bl[1])
                while "**" in txt:
                    txt = txt.replace("**", "<b>", 1).replace("**", "</b>", 1)
                parts.append(f"<p>{txt}</p>")
            elif bl[0] == "table":
                parts.append(_html_table(bl[1], bl[2]))
            elif bl[0] == "img":
                data = base64.b64encode(Path(bl[1]).read_bytes()).decode()
                parts.append(f"<figure><img alt='{html.escape(bl[2])}' "
                             f"src='data:image/png;base64,{data}'><figcaption>"
                             f"{html.escape(bl[2])}</figcaption></figure>")
        parts.append("</body></html>")
        path.write_text("\n".join(parts))
    else:
        parts = []
        for bl in blocks:
            if bl[0] == "h":
                parts.append("#" * bl[1] + " " + bl[2])
            elif bl[0] == "p":
                parts.append(bl[1])
            elif bl[0] == "table":
                parts.append(_md_table(bl[1], bl[2]))
            elif bl[0] == "img":
                rel = os.path.relpath(Path(bl[1]).resolve(), path.resolve().parent)
                parts.append(f"![{bl[2]}]({Path(rel).as_posix()})\n\n*{bl[2]}*")
        path.write_text("\n\n".join(parts) + "\n")
    return path
