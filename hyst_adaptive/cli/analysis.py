"""``hyst-adaptive analyze`` and ``hyst-adaptive replay`` (plugged into cli.py by register())."""
from __future__ import annotations

import datetime as _dt
import json
import sys
import time
from pathlib import Path

from hyst_adaptive.cli.stack import namespace_type

__all__ = ["register", "cmd_analyze", "cmd_replay", "analysis_document"]


def _byte_progress(name: str, stream=None, every: float = 0.5, min_size: int = 8 << 20):
    """Progress on long files: one line (or a \\r-updated line on a terminal) every ``every`` s."""
    stream = stream or sys.stderr              # looked up now: main() may have wrapped it
    start = time.perf_counter()
    state = {"next": start + every, "shown": False}

    def report(done: int, total: int):
        if total < min_size:
            return
        now = time.perf_counter()
        if done < total and now < state["next"]:
            return
        if done >= total and not state["shown"]:
            return
        state["next"] = now + every
        state["shown"] = True
        rate = done / max(now - start, 1e-9) / 1e6
        tty = stream.isatty()
        end = "\n" if done >= total or not tty else "\r"
        stream.write(f"  reading {name}: {100 * done / max(total, 1):5.1f} % "
                     f"({done / 1e6:.1f}/{total / 1e6:.1f} MB, {rate:.0f} MB/s){end}")
        stream.flush()
    return report


def _json_default(o):
    import numpy as np
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def analysis_document(runs: list, band: float, window) -> dict:
    from hyst_adaptive import __version__
    from hyst_adaptive.analysis.analyze import SCHEMA_VERSION
    from hyst_adaptive.analysis.report import comparison_rows
    doc = {"schema_version": SCHEMA_VERSION, "tool": "hyst-adaptive analyze",
           "tool_version": __version__,
           "generated": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
           "band": band, "window": window, "runs": runs}
    if len(runs) > 1:
        doc["comparison"] = [{"metric": lab, "values": vals}
                             for lab, vals in comparison_rows(runs)]
    return doc


def cmd_analyze(args) -> int:
    from hyst_adaptive.analysis.analyze import analyze_file
    from hyst_adaptive.analysis.verdict import EXIT_NOT_BOUNDED, EXIT_NOT_TRACKING
    from hyst_adaptive.cli.options import tracking_args
    from hyst_adaptive.analysis.report import format_comparison, format_run, write_report
    from hyst_adaptive.record import RecordingError
    if args.band is not None and not args.band > 0:
        print("hyst-adaptive: error: --band must be > 0", file=sys.stderr)
        return 2
    if args.window is not None and not args.window > 0:
        print("hyst-adaptive: error: --window must be > 0", file=sys.stderr)
        return 2
    if not (args.theorem_tol >= 0 and args.theorem_rtol >= 0):
        print("hyst-adaptive: error: --theorem-tol and --theorem-rtol must be >= 0",
              file=sys.stderr)
        return 2
    for opt in ("json", "report"):
        target = getattr(args, opt)
        if target and target != "-" and any(Path(target).resolve() == Path(b).resolve()
                                            for b in args.bags):
            print(f"hyst-adaptive: error: --{opt} would overwrite the recording {target}",
                  file=sys.stderr)
            return 2
    if args.report and Path(args.report).suffix.lower() not in (".md", ".html", ".htm"):
        print("hyst-adaptive: error: --report must end in .md or .html", file=sys.stderr)
        return 2
    # every output checked before the (possibly long) reading of the recordings
    from hyst_adaptive.record import check_output, check_output_dir
    for opt in ("json", "report"):
        target = getattr(args, opt)
        if target and target != "-":
            check_output(Path(target), option=f"--{opt}")
    if args.plots:
        check_output_dir(Path(args.plots), option="--plots")
    elif args.report:
        rp = Path(args.report)
        check_output_dir(rp.with_name(rp.stem + "_figures"), option="--report (its figures)")
    try:
        tol, settle = tracking_args(args)
    except ValueError as exc:
        print(f"hyst-adaptive: error: {exc}", file=sys.stderr)
        return 2
    band = args.band
    from hyst_adaptive.analysis.analyze import DEFAULT_BAND
    band = DEFAULT_BAND if band is None else band
    want_plots = bool(args.plots or args.report)
    runs, datas, traces = [], [], []
    for bag in args.bags:
        prog = None if args.quiet else _byte_progress(Path(bag).name)
        try:
            r, d = analyze_file(bag, band=band, window=args.window, progress=prog,
                                theorem_rtol=args.theorem_rtol,
                                theorem_atol=args.theorem_tol, keep=True,
                                tracking_tol=tol, tracking_settle=settle)
        except RecordingError as exc:
            print(f"hyst-adaptive: error: {exc}", file=sys.stderr)
            return 2
        trace = r.pop("_trace", None)
        runs.append(r)
        if want_plots:
            datas.append(d)
            traces.append(trace)
        from hyst_adaptive.record import FORMAT_VERSION, READABLE_FORMAT_VERSIONS
        if r["format_version"] not in READABLE_FORMAT_VERSIONS:
            print(f"hyst-adaptive: warning: {bag} has recording format version "
                  f"{r['format_version']!r}; this tool writes version {FORMAT_VERSION!r} and "
                  f"reads {', '.join(READABLE_FORMAT_VERSIONS)}", file=sys.stderr)
        if r["drops"]["any"]:
            from hyst_adaptive.analysis.report import drops_label
            print(f"hyst-adaptive: warning: {bag}: {drops_label(r)}", file=sys.stderr)
        for w in (r.get("adaptation") or {}).get("warnings", []):
            print(f"hyst-adaptive: warning: {bag}: {w}", file=sys.stderr)
        th = r["verdicts"]["theorem"]
        for iv in th.get("violations", []):
            # the theorem is a check of the realisation, not a verdict: a warning with its size
            rise, tol = iv["max_increase"], iv["tolerance"]
            size = (f"{rise:.3g}, tolerance {tol:.3g} ({rise / tol:.3g}x)"
                    if rise is not None and tol else f"{rise} (not finite), tolerance {tol}")
            print(f"hyst-adaptive: warning: {bag}: theorem check: W rose by {size} over "
                  f"[{iv['t_start']:g}, {iv['t_end']:g}] s", file=sys.stderr)
        if r["truncated"]:
            print(f"hyst-adaptive: warning: {bag} is truncated "
                  f"({r['truncation']['reason']} at byte {r['truncation']['offset']}); "
                  f"analysed up to t = {r['t_end']:.6g} s", file=sys.stderr)
    for r in runs:
        print(format_run(r))
    if len(runs) > 1:
        print()
        print(format_comparison(runs))
    # a write that fails (disk full, I/O error) ends the command with WRITE_FAILED, naming the
    # file; the outputs written before it are kept
    from hyst_adaptive.record import writing
    figures = {}
    if want_plots:
        from hyst_adaptive.analysis.figures import plot_overlays, plot_recording
        if args.plots:
            pdir, opt = Path(args.plots), "--plots"
        else:
            rp = Path(args.report)
            pdir, opt = rp.with_name(rp.stem + "_figures"), "--report (its figures)"
        with writing(pdir, opt):
            for k, (d, tr) in enumerate(zip(datas, traces)):
                sub = pdir if len(datas) == 1 else pdir / f"{k + 1}_{Path(args.bags[k]).stem}"
                figures[k] = plot_recording(sub, d, tr, title=f"({d.scenario.name})")
            if len(datas) > 1:
                labels = [f"[{k + 1}] {Path(b).stem}" for k, b in enumerate(args.bags)]
                figures["overlay"] = plot_overlays(pdir, datas, labels, traces)
        nfig = sum(len(v) for v in figures.values())
        print(f"  plots          : {nfig} PNG files in {pdir}")
    doc = analysis_document(runs, band, args.window)
    if args.json:
        text = json.dumps(doc, indent=2, default=_json_default, allow_nan=False)
        if args.json == "-":
            print(text)
        else:
            with writing(args.json, "--json"):
                Path(args.json).write_text(text + "\n")
            print(f"  json           : {args.json}")
    if args.report:
        with writing(args.report, "--report"):
            write_report(args.report, runs, figures)
        print(f"  report         : {args.report}")
    if not all(r["bounded"] for r in runs):
        return EXIT_NOT_BOUNDED
    return EXIT_NOT_TRACKING if any(r["tracks"] is False for r in runs) else 0


def cmd_replay(args) -> int:
    try:
        from hyst_adaptive.stack.replay import replay
    except ImportError as exc:
        print(f"hyst-adaptive: error: replay needs rclpy ({exc})", file=sys.stderr)
        return 2
    if not args.rate > 0:
        print("hyst-adaptive: error: --rate must be > 0", file=sys.stderr)
        return 2
    try:
        stats = replay(args.bag, rate=args.rate, topics=args.topics, loop=args.loop,
                       clock=not args.no_clock, wait_subscribers=args.wait_subscribers,
                       wait_timeout=args.wait_timeout, start=args.start,
                       verbose=not args.quiet, namespace=args.namespace)
    except KeyboardInterrupt:
        print("hyst-adaptive: replay interrupted", file=sys.stderr)
        return 130
    if not args.quiet:
        print(f"replayed {stats['published']} messages on {len(stats['topics'])} topics in "
              f"{stats['wall_s']:.2f} s ({stats['loops']} pass(es), at most "
              f"{stats['max_lag_s'] * 1e3:.1f} ms behind schedule)"
              + (f"; recording truncated at byte {stats['truncation']['offset']}"
                 if stats.get("truncation") else ""))
    return 0


def _shape(source) -> tuple[tuple[int, int, int], str]:
    """(n, m, p) of a scenario YAML or of a recording's scenario, and the recording's
    namespace ("/" for a scenario). A file that is neither, or a recording cut off before its
    scenario, is a RecordingError/ConfigError naming it; a recording cut off after it (a killed
    recorder) still has its shape, with a warning."""
    from hyst_adaptive.core.config import Scenario, load_scenario
    path = Path(source)
    try:
        with open(path, "rb") as fh:
            magic = fh.read(8)
    except OSError as exc:
        from hyst_adaptive.core.config import ConfigError
        raise ConfigError(f"cannot read {path}: {exc.strerror}") from None
    if magic == b"\x89MCAP0\r\n":
        from hyst_adaptive.record import RecordingError, read_recording
        try:
            rec = read_recording(path)
            sc = Scenario.from_dict(rec.scenario_dict)
        except ValueError as exc:
            raise RecordingError(str(exc)) from None
        if rec.truncated:
            print(f"hyst-adaptive: warning: {path} is truncated ({rec.truncation['reason']} at "
                  f"byte {rec.truncation['offset']}); the layout takes the shape of its "
                  f"scenario (n={sc.n}, m={sc.m}, p={sc.p})", file=sys.stderr)
        return (sc.n, sc.m, sc.p), rec.namespace
    sc = load_scenario(path)
    return (sc.n, sc.m, sc.p), "/"


def cmd_foxglove_layout(args) -> int:
    from hyst_adaptive.analysis.layout import PAPER_SHAPE, foxglove_layout
    shape, namespace = _shape(args.source) if args.source else (PAPER_SHAPE, "/")
    if args.namespace is not None:
        namespace = args.namespace
    text = foxglove_layout(*shape, namespace=namespace)
    if args.out:
        from hyst_adaptive.record import check_output, writing
        check_output(Path(args.out), option="--out")
        with writing(args.out, "--out"):
            Path(args.out).write_text(text)
        print(f"foxglove layout for n={shape[0]}, m={shape[1]}, p={shape[2]}"
              + ("" if namespace == "/" else f", namespace {namespace}") + f": {args.out}",
              file=sys.stderr)
    else:
        sys.stdout.write(text)
    return 0


def register(sub, add_command) -> None:
    a = add_command(
        sub, "analyze", "0 analysed (also a truncated recording, with a warning); 2 a file is "
        "unreadable or not a recording, a bad option, or an output that cannot be written; "
        "3 a run is not bounded; 4 writing an output failed (disk full, I/O error; the message "
        "names the file; the outputs written before it are kept); 5 every run is bounded, but "
        "one does not track",
        help="control metrics, fault recovery, verdicts and timing of recordings",
        description="Analyse hyst_adaptive MCAP recordings (the scenario comes from the MCAP "
                    "metadata).")
    a.add_argument("bags", nargs="+", metavar="BAG", help="MCAP recording(s)")
    a.add_argument("--json", metavar="FILE", help="write the numbers as JSON ('-' = stdout)")
    a.add_argument("--plots", metavar="DIR", help="write PNG figures (Figs. 1-6, estimates, V, links)")
    a.add_argument("--report", metavar="FILE", help="one-page report, FILE.md or FILE.html")
    a.add_argument("--window", type=float, metavar="S",
                   help="fault window length [s] (default: until the next fault or the end)")
    a.add_argument("--band", type=float, metavar="EPS",
                   help="recovery band: recovered when |z1| <= EPS for the rest of the window "
                        "(default 0.02)")
    from hyst_adaptive.cli.options import add_tracking_options
    add_tracking_options(a)
    a.add_argument("--theorem-tol", type=float, default=1e-3, metavar="A",
                   help="theorem check: allowed rise of W = V + int sum K z^2 within an "
                        "interval between failures, absolute (default 1e-3)")
    a.add_argument("--theorem-rtol", type=float, default=1e-6, metavar="R",
                   help="theorem check: additional allowed rise relative to |W| at the "
                        "interval start (default 1e-6)")
    a.add_argument("--quiet", action="store_true", help="no progress output")
    a.set_defaults(func=cmd_analyze)

    r = add_command(
        sub, "replay", "0 replayed; 2 not a readable recording, --rate <= 0, or rclpy missing; "
        "130 Ctrl-C",
        help="republish a recording onto ROS 2 topics with /clock (sim time)",
        description="Republish the recorded topics at --rate times real time, with /clock "
                    "carrying the recorded sample time; stops at the end unless --loop.")
    r.add_argument("bag", metavar="BAG", help="MCAP recording (give it before --topics)")
    r.add_argument("--rate", type=float, default=1.0, metavar="X",
                   help="speed factor (default 1 = real time)")
    r.add_argument("--topics", nargs="+", metavar="TOPIC", help="only these topics")
    r.add_argument("--loop", action="store_true", help="start over at the end")
    r.add_argument("--no-clock", action="store_true", help="do not publish /clock")
    r.add_argument("--start", type=float, default=0.0, metavar="T",
                   help="skip messages logged before T seconds into the recording")
    r.add_argument("--wait-subscribers", type=int, default=0, metavar="N",
                   help="before starting, wait until every publisher has N subscribers")
    r.add_argument("--wait-timeout", type=float, default=5.0, metavar="S",
                   help="give up waiting for subscribers after S seconds (default 5)")
    r.add_argument("--quiet", action="store_true", help="no progress or summary output")
    r.add_argument("--namespace", type=namespace_type, metavar="NS",
                   help="republish under this ROS namespace instead of the recorded one "
                        "('/' for the plain names; default: the names recorded)")
    r.set_defaults(func=cmd_replay)

    fl = add_command(
        sub, "foxglove-layout", "0 written (also for a truncated recording that still has its "
        "scenario, with a warning); 2 a file that is not a scenario or a recording, a "
        "recording cut off before its scenario, or an output that cannot be written; 4 "
        "writing the output failed (disk full, I/O error)",
        help="write a Foxglove layout (plots of z1, u_c, u and the estimates)",
        description="A Foxglove layout for the shape (n, m, p) of a scenario or recording "
                    "(default: the paper's, as shipped in foxglove/hyst_adaptive_layout.json).")
    fl.add_argument("source", nargs="?", metavar="SCENARIO_OR_BAG",
                    help="scenario YAML or MCAP recording whose shape to use")
    fl.add_argument("--out", metavar="FILE", help="write here (default: stdout)")
    fl.add_argument("--namespace", type=namespace_type, metavar="NS",
                    help="topics under this ROS namespace (default: the recording's; none "
                         "for a scenario)")
    fl.set_defaults(func=cmd_foxglove_layout)
