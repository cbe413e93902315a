"""``hyst-adaptive campaign``: run a fault campaign, rerun one of its rows, maps, reports
(docs/campaigns.md). Argument parsing and printing only."""
from __future__ import annotations

import sys
from pathlib import Path

__all__ = ["register", "normalize_argv", "VERBS", "EXIT_CAMPAIGN", "EXIT_RUN_FAILED",
           "EXIT_WRITE_FAILED"]

VERBS = ("run", "rerun", "map", "report", "summary")
#: exit statuses of ``campaign`` (also in its --help)
EXIT_RUN_FAILED = 4
EXIT_WRITE_FAILED = 6
EXIT_CAMPAIGN = ("0 every row ran (whatever its verdicts: they are the results); 2 bad input "
                 "(the spec, a row the scenario rules refuse, naming the row, its axis values "
                 "and the field; an option; --out already holding another campaign); "
                 f"{EXIT_RUN_FAILED} the campaign could not run (the scheduler is unreachable, a "
                 f"batch failed in a worker); {EXIT_WRITE_FAILED} a result could not be written "
                 "(e.g. disk full; also the report or a map, naming the file): the finished "
                 "batches are kept, run again with --resume; 130 Ctrl-C (finished batches "
                 "kept). rerun: the exit status of simulate or launch for that row")


def normalize_argv(argv: list) -> list:
    """``campaign SPEC ...`` is ``campaign run SPEC ...`` (the verbs: run, rerun, map, report,
    summary)."""
    if len(argv) >= 2 and argv[0] == "campaign" and argv[1] not in VERBS \
            and not argv[1].startswith("-"):
        return [argv[0], "run", *argv[1:]]
    return argv


def _doc_and_table(path):
    from hyst_adaptive.campaign.results import read_results
    from hyst_adaptive.campaign.runner import load_campaign_file
    doc = load_campaign_file(Path(path))
    return doc, read_results(Path(path))


def cmd_run(args) -> int:
    from hyst_adaptive.campaign.results import (CampaignError, CampaignWriteError,
                                                campaign_summary, format_campaign_summary,
                                                write_campaign_report)
    from hyst_adaptive.campaign.runner import run_campaign
    from hyst_adaptive.campaign.spec import load_campaign
    from hyst_adaptive.core.config import ConfigError
    spec = load_campaign(args.spec)
    if args.batch_size is not None:
        if args.batch_size < 1:
            raise ConfigError(f"--batch-size: must be >= 1, got {args.batch_size}")
        spec.batch_size = args.batch_size
    if args.scheduler is not None and not args.scheduler.strip():
        raise ConfigError("--scheduler: give an address such as tcp://HOST:8786")
    try:
        doc = run_campaign(spec, Path(args.out), workers=args.workers,
                           scheduler=args.scheduler, resume=args.resume,
                           executor=args.executor, progress=not args.quiet,
                           connect_timeout=args.connect_timeout)
    except CampaignWriteError as exc:
        print(f"hyst-adaptive: error: {exc}", file=sys.stderr)
        return EXIT_WRITE_FAILED
    except CampaignError as exc:
        print(f"hyst-adaptive: error: {exc}", file=sys.stderr)
        return EXIT_RUN_FAILED
    except KeyboardInterrupt:
        print(f"hyst-adaptive: interrupted; finished batches are kept in {args.out} (run again "
              f"with --resume)", file=sys.stderr)
        return 130
    table = doc.pop("table")
    s = campaign_summary(table, doc)
    print(format_campaign_summary(s, doc))
    print(f"  results        : {Path(args.out) / 'results.parquet'}")
    report = Path(args.report) if args.report else Path(args.out) / "report.html"
    write_campaign_report(args.out, table, doc, report)
    print(f"  report         : {report}")
    return 0


def cmd_summary(args) -> int:
    from hyst_adaptive.campaign.results import campaign_summary, format_campaign_summary
    doc, table = _doc_and_table(args.dir)
    print(format_campaign_summary(campaign_summary(table, doc), doc))
    return 0


def cmd_report(args) -> int:
    from hyst_adaptive.campaign.results import write_campaign_report
    doc, table = _doc_and_table(args.dir)
    metrics = args.metric or ["max_abs_z1_last25"]
    print(write_campaign_report(args.dir, table, doc, args.out, metrics=metrics))
    return 0


def cmd_map(args) -> int:
    from hyst_adaptive.campaign.results import DEFAULT_MAP_METRIC, plot_map
    doc, table = _doc_and_table(args.dir)
    axes = list(doc.get("axes") or [])
    x = args.x or (axes[1] if len(axes) > 1 else None)
    y = args.y or (axes[0] if axes else None)
    from hyst_adaptive.core.config import ConfigError
    if x is None or y is None:
        raise ConfigError("--x/--y: the campaign has one axis; give both columns to plot")
    metric = args.metric or DEFAULT_MAP_METRIC
    out = Path(args.out) if args.out else Path(args.dir) / f"map_{metric}.png"
    print(plot_map(table, x, y, metric, out, f"{doc.get('name')}: {metric}"))
    return 0


def cmd_rerun(args) -> int:
    import yaml
    from hyst_adaptive.analysis.run import RunData
    from hyst_adaptive.analysis.summary import format_summary, summarize
    from hyst_adaptive.campaign.runner import load_campaign_file
    from hyst_adaptive.campaign.spec import CampaignSpec, format_values
    from hyst_adaptive.core.config import ConfigError
    from hyst_adaptive.core.simulator import simulate
    from hyst_adaptive.record import check_output, write_simulation, writing
    doc = load_campaign_file(Path(args.dir))
    spec = CampaignSpec.from_dict(doc["spec"])
    rows = spec.rows()
    if not 0 <= args.row < len(rows):
        raise ConfigError(f"ROW: the campaign has {len(rows)} rows (0..{len(rows) - 1}), got "
                          f"{args.row}")
    values = rows[args.row]
    sc = spec.row_scenario(values, args.row)
    out = Path(args.out)
    check_output(out, option="--out")
    print(f"campaign {spec.name} row {args.row}: {format_values(values)}", file=sys.stderr)
    scenario_file = out.with_suffix(".yaml")
    with writing(scenario_file, "--out"):
        scenario_file.write_text(yaml.safe_dump(sc.to_dict(), sort_keys=False))
    print(f"  scenario       : {scenario_file}")
    if args.stack:
        from hyst_adaptive.stack.launcher import launch_stack
        res = launch_stack(str(scenario_file), mode="lockstep", out=out)
        return res.status
    res = simulate(sc)
    summ = summarize(RunData.from_simulation(res))
    print(format_summary(summ, f"{sc.name}, campaign row {args.row}"))
    with writing(out, "--out"):
        write_simulation(res, out)
    print(f"  recording      : {out}")
    return summ["exit_status"]


def register(sub, add_command) -> None:
    c = add_command(sub, "campaign", EXIT_CAMPAIGN,
                    help="fault campaigns: a scenario swept over grids or random draws of its "
                         "fields (docs/campaigns.md)",
                    description="Run a campaign (`campaign SPEC --out DIR`, short for `campaign "
                                "run`), rerun one row through simulate or the node stack, draw "
                                "maps, print the summary or write the report of a finished "
                                "campaign.")
    cs = c.add_subparsers(dest="campaign_command", required=True, metavar="VERB")
    r = cs.add_parser("run", epilog=c.epilog, help="run a campaign spec (the default verb)")
    r.add_argument("spec", help="campaign spec YAML (docs/campaigns.md; config/campaign_*.yaml)")
    r.add_argument("--out", required=True, metavar="DIR",
                   help="results directory: results.parquet, campaign.json, parts/, report.html")
    r.add_argument("--workers", type=int, default=None, metavar="N",
                   help="local worker processes (default: one per local core, at most one per "
                        "1024 runs and one per batch; 1: the campaign's own process)")
    r.add_argument("--scheduler", metavar="ADDR",
                   help="run on a dask cluster: the scheduler's address, tcp://HOST:PORT")
    r.add_argument("--resume", action="store_true",
                   help="finish a campaign in DIR: run only the batches not written yet")
    r.add_argument("--executor", choices=("serial", "dask", "pool"),
                   help="local execution (default: dask LocalCluster for 2 or more workers, "
                        "serial for 1; pool = concurrent.futures.ProcessPoolExecutor)")
    r.add_argument("--batch-size", type=int, metavar="B",
                   help="runs per batch (default: the spec's batch_size, 256 unless set)")
    r.add_argument("--connect-timeout", type=float, default=10.0, metavar="S",
                   help="give up connecting to --scheduler after S seconds (default 10)")
    r.add_argument("--report", metavar="FILE", help="HTML report (default DIR/report.html)")
    r.add_argument("--quiet", action="store_true", help="no progress output")
    r.set_defaults(func=cmd_run, write_status=EXIT_WRITE_FAILED)
    rr = cs.add_parser("rerun", epilog=c.epilog, help="one row again through simulate (an MCAP recording) or the "
                                     "node stack")
    rr.add_argument("dir", metavar="DIR", help="campaign results directory")
    rr.add_argument("row", type=int, metavar="ROW", help="row index (the results' row column)")
    rr.add_argument("--out", required=True, help="MCAP recording (the scenario beside it, .yaml)")
    rr.add_argument("--stack", action="store_true", help="through the ROS 2 node stack "
                                                         "(lockstep) instead of simulate")
    rr.set_defaults(func=cmd_rerun)
    mp = cs.add_parser("map", epilog=c.epilog, help="PNG heatmap of a metric over two axes")
    mp.add_argument("dir", metavar="DIR")
    mp.add_argument("--x", metavar="AXIS", help="x axis (default the second axis)")
    mp.add_argument("--y", metavar="AXIS", help="y axis (default the first axis)")
    mp.add_argument("--metric", metavar="M", help="a numeric result column (default "
                                                   "max_abs_z1_last25)")
    mp.add_argument("--out", metavar="PNG", help="default DIR/map_<metric>.png")
    mp.set_defaults(func=cmd_map, write_status=EXIT_WRITE_FAILED)
    rp = cs.add_parser("report", epilog=c.epilog, help="HTML report of a finished campaign")
    rp.add_argument("dir", metavar="DIR")
    rp.add_argument("--out", required=True, metavar="FILE.html")
    rp.add_argument("--metric", action="append", metavar="M",
                    help="a metric to map (repeatable; default max_abs_z1_last25)")
    rp.set_defaults(func=cmd_report, write_status=EXIT_WRITE_FAILED)
    sm = cs.add_parser("summary", epilog=c.epilog, help="print the summary of a finished campaign")
    sm.add_argument("dir", metavar="DIR")
    sm.set_defaults(func=cmd_summary)
