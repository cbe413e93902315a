"""The ``hyst-adaptive`` command line: one entry point, one subcommand per job."""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

from hyst_adaptive.cli import analysis as cli_analysis
from hyst_adaptive.cli import campaign as cli_campaign
from hyst_adaptive.cli.options import add_tracking_options, tracking_args
from hyst_adaptive.cli import stack as cli_stack
from hyst_adaptive.cli.options import add_tracking_options, tracking_args

__all__ = ["main"]


def _progress(stream=None):
    stream = stream or sys.stderr              # looked up now: main() may have wrapped it
    start = time.perf_counter()

    def report(k: int, total: int):
        if not stream.isatty() and k < total:
            # keep logs short when not on a terminal: one line per ~10 %
            step = max(total // 10, 1)
            if k // step == getattr(report, "_last", -1):
                return
            report._last = k // step
        el = time.perf_counter() - start
        rate = k / el if el > 0 else 0.0
        eta = (total - k) / rate if rate > 0 else float("nan")
        end = "\n" if k >= total or not stream.isatty() else "\r"
        stream.write(f"  step {k}/{total} ({100 * k / max(total, 1):5.1f} %)  "
                     f"{rate:,.0f} steps/s  eta {eta:5.1f} s{end}")
        stream.flush()
    return report


def _load(path, dt=None, duration=None):
    from hyst_adaptive.core.config import load_scenario
    sc = load_scenario(path)
    if dt is not None or duration is not None:
        changes = {}
        if dt is not None:
            changes["dt"] = dt
        if duration is not None:
            changes["duration"] = duration
        sc = sc.replace(**changes)
    for w in sc.warnings:      # the paper's assumptions the scenario breaks (config.paper_checks)
        print(f"hyst-adaptive: warning: {w}", file=sys.stderr)
    return sc


def available_memory() -> int | None:
    """Bytes of memory the kernel says a new allocation can take without swapping
    (MemAvailable), or None where that is not known."""
    try:
        with open("/proc/meminfo") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    try:
        return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError, AttributeError):
        return None


#: ``simulate`` holds its whole result in memory; it refuses a run whose arrays would take more
#: than this share of the available memory (the summary and the recording need room too)
MEMORY_SHARE = 0.5


def _size(n: float) -> str:
    for unit in ("B", "KiB", "MiB", "GiB", "TiB", "PiB"):
        if n < 1024 or unit == "PiB":
            return f"{n:.1f} {unit}" if unit != "B" else f"{n:.0f} B"
        n /= 1024
    return f"{n:.1f} PiB"


def check_memory(sc, args) -> None:
    """Refuse, before allocating, a run whose result arrays do not fit in memory: the message
    names the option (or scenario field) that sets the length, with the estimate."""
    from hyst_adaptive.core.config import ConfigError
    from hyst_adaptive.core.simulator import result_bytes
    need = result_bytes(sc)
    avail = available_memory()
    limit = None if avail is None else int(avail * MEMORY_SHARE)
    if limit is None or need <= limit:
        return
    what = ("--duration" if args.duration is not None else "--dt" if args.dt is not None
            else f"simulation.duration (in {args.config})")
    raise ConfigError(
        f"{what}: {sc.simulation.duration:g} s at dt = {sc.simulation.dt:g} s is "
        f"{sc.simulation.steps:,} steps; simulate would hold about {_size(need)} of results in "
        f"memory, more than it may use here ({_size(limit)}: {MEMORY_SHARE:.0%} of the "
        f"{_size(avail)} available); shorten the run or use a longer dt")


def _check_outputs(args, names=("out", "json")) -> None:
    """Every output of a command checked before the run (a bad path must not cost the run):
    files (``--out``, ``--json``, ``--report``) and the ``--plots`` directory."""
    from hyst_adaptive.record import check_output, check_output_dir
    for name in names:
        target = getattr(args, name, None)
        if target and target != "-":
            check_output(Path(target), option=f"--{name}")
    if getattr(args, "plots", None):
        check_output_dir(Path(args.plots), option="--plots")


def cmd_simulate(args) -> int:
    from hyst_adaptive.core.config import ConfigError
    from hyst_adaptive.record import write_simulation, writing
    from hyst_adaptive.core.simulator import simulate
    from hyst_adaptive.analysis.run import RunData
    from hyst_adaptive.analysis.summary import format_summary, summarize
    sc = _load(args.config, args.dt, args.duration)
    tracking = tracking_args(args)
    out = Path(args.out) if args.out else None
    _check_outputs(args)
    check_memory(sc, args)
    print(f"simulate {sc.name}: n={sc.n}, m={sc.m}, p={sc.p}, dt={sc.simulation.dt:g} s, "
          f"{sc.simulation.duration:g} s, sign(z_n) -> {sc.controller.sign.mode}"
          + (f" (epsilon {sc.controller.sign.epsilon:g})" if sc.controller.sign.mode != "sign"
             else ""), file=sys.stderr)
    timing = None
    if args.loop_delay is not None:
        from hyst_adaptive.core.timing import LoopTiming
        if not args.loop_delay >= 0:
            raise ConfigError(f"--loop-delay: must be >= 0 s, got {args.loop_delay:g}")
        timing = LoopTiming.constant(args.loop_delay)
    elif args.timing_from:
        from hyst_adaptive.analysis.deadlines import loop_timing
        from hyst_adaptive.record import read_recording
        timing = loop_timing(read_recording(args.timing_from))
        sc = _twin_scenario(sc, timing)
    if timing is not None:
        print(f"  loop timing    : {timing.source}", file=sys.stderr)
    try:
        res = simulate(sc, progress=_progress() if not args.quiet else None, timing=timing)
    except ValueError as exc:
        if "loop timing" in str(exc):
            raise ConfigError(str(exc)) from None
        raise
    summ = summarize(RunData.from_simulation(res), *tracking)
    if res.link_events:
        from hyst_adaptive.core.links import link_summary
        summ["links"] = link_summary(res.link_events, float(res.t[0]), float(res.t[-1]))
    summ["wall_time_s"] = res.wall_time
    summ["steps_per_s"] = (res.samples - 1) / res.wall_time if res.wall_time > 0 else None
    print(format_summary(summ, f"{sc.name} ({res.samples - 1} steps in {res.wall_time:.2f} s, "
                               f"{summ['steps_per_s']:,.0f} steps/s)"))
    # a write that fails (disk full, I/O error) ends the command with WRITE_FAILED, naming the
    # file; the outputs written before it are kept
    if out is not None:
        with writing(out, "--out"):
            write_simulation(res, out)
        print(f"  recording      : {out}")
    if args.plots:
        from hyst_adaptive.analysis.plots import plot_run
        with writing(args.plots, "--plots"):
            files = plot_run(args.plots, res.t, res.z[:, 0], res.uc, res.u, res.v, res.events,
                             title=f"({sc.name})", estimates=res.estimates,
                             estimate_names=res.estimate_names)
        print(f"  plots          : {', '.join(str(f) for f in files)}")
    if args.json:
        with writing(args.json, "--json"):
            Path(args.json).write_text(json.dumps(summ, indent=2))
    return summ["exit_status"]             # 0, 3 not bounded, 5 bounded but not tracking


def _twin_scenario(sc, timing):
    """The scenario for replaying a recorded timing: its duration is the recording's, and
    the command links' faults are already in the recorded arrival times."""
    from hyst_adaptive.core.config import ConfigError
    if any(f.link == "plant_to_controller" for f in sc.comm.faults):
        raise ConfigError("--timing-from: the scenario degrades plant_to_controller; the twin "
                          "replays when outputs arrived, not what the controller saw")
    d = sc.to_dict()
    d["communication"]["faults"] = []
    dt = sc.simulation.dt                 # (the twin runs on the recorded ticks themselves)
    d["simulation"]["duration"] = round(float(timing.ticks[-1]) / dt) * dt
    return type(sc).from_dict(d)


def cmd_check(args) -> int:
    import yaml
    sc = _load(args.config)
    print(yaml.safe_dump(sc.to_dict(), sort_keys=False))
    print(f"# ok: n={sc.n}, m={sc.m}, p={sc.p}, {len(sc.faults)} fault(s)", file=sys.stderr)
    return 0


def version_text() -> str:
    """``hyst-adaptive --version``: the version and where the package was imported from (an
    installed copy, e.g. colcon's install tree, or a source checkout)."""
    import hyst_adaptive
    return f"hyst-adaptive {hyst_adaptive.__version__} ({Path(hyst_adaptive.__file__).parent})"


#: exit statuses, printed at the end of every --help (docs/analysis.md, docs/node_stack.md)
EXIT_STATUS = {
    "hyst-adaptive": "0 ok; 2 bad input (the message names the field or option); each command "
                     "lists its own statuses in its --help",
    "simulate": "0 the run is bounded and tracks (or tracking is not judged); 2 bad input "
                "(scenario, option, an output path that cannot be written, a run too large "
                "for memory); 3 the run is not bounded; 4 writing an output failed (disk "
                "full, I/O error; the message names the file; the outputs written before it "
                "are kept); 5 bounded but it does not track "
                "(|y - y_r| above the tracking tolerance after the last fault); 130 Ctrl-C",
    "check": "0 the scenario is valid; 2 it is not (the message names the field)",
}


def exit_epilog(command: str) -> str:
    return "exit status: " + EXIT_STATUS[command]


class _Version(argparse.Action):
    """``--version``: one unwrapped line (argparse's own action wraps a long path)."""

    def __init__(self, option_strings, dest=argparse.SUPPRESS, default=argparse.SUPPRESS,
                 help=None):
        super().__init__(option_strings, dest=dest, default=default, nargs=0, help=help)

    def __call__(self, parser, namespace, values, option_string=None):
        print(version_text())
        parser.exit()


def add_version(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--version", action=_Version,
                        help="print the version and the package location, and exit")


def add_command(sub, name: str, exit_text: str, **kw) -> argparse.ArgumentParser:
    """A subcommand with ``--version`` and its exit statuses in the --help epilog."""
    EXIT_STATUS.setdefault(name, exit_text)
    p = sub.add_parser(name, epilog=exit_epilog(name), **kw)
    add_version(p)
    return p


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="hyst-adaptive",
        description="Adaptive failure compensation of hysteretic actuators: simulate, run and "
                    "analyse the paper's control scheme.", epilog=exit_epilog("hyst-adaptive"))
    add_version(p)
    sub = p.add_subparsers(dest="command", required=True)
    s = add_command(sub, "simulate", EXIT_STATUS["simulate"],
                    help="closed-loop simulation in one process")
    s.add_argument("config", help="scenario YAML (see config/)")
    s.add_argument("--out", help="write the run as MCAP (docs/recording.md)")
    s.add_argument("--plots", metavar="DIR", help="write PNG figures (paper Figs. 1-6) here")
    s.add_argument("--duration", type=float, help="override simulation.duration [s]")
    s.add_argument("--dt", type=float, help="override simulation.dt [s]")
    tw = s.add_mutually_exclusive_group()
    tw.add_argument("--loop-delay", type=float, metavar="S",
                    help="model the realtime chain: every actuator output reaches the plant S "
                         "seconds after its state was sampled, applied from then on (part-way "
                         "through a period); 0 = lockstep")
    tw.add_argument("--timing-from", metavar="BAG",
                    help="model the realtime chain with the ticks and per-sample loop delays "
                         "of a realtime recording (its /plant/inputs): the twin of that run")
    s.add_argument("--json", metavar="FILE", help="write the summary numbers as JSON")
    s.add_argument("--quiet", action="store_true", help="no progress output")
    add_tracking_options(s)
    s.set_defaults(func=cmd_simulate)
    c = add_command(sub, "check", EXIT_STATUS["check"],
                    help="validate a scenario and print it resolved")
    c.add_argument("config", help="scenario YAML")
    c.set_defaults(func=cmd_check)
    # the node stack (launch, inject, faults) and the analysis (analyze, replay); each module
    # imports its layer only inside the commands, so `simulate` starts without rclpy
    cli_stack.register(sub, add_command)
    cli_analysis.register(sub, add_command)
    cli_campaign.register(sub, add_command)
    return p


class _ClosedPipeSafe:
    """A text stream that goes quiet when its reader goes away (``hyst-adaptive … | head``):
    the first BrokenPipeError points the file descriptor at /dev/null and the command carries
    on, so files being written (a recording) are still completed and no traceback is printed."""

    def __init__(self, stream):
        self._stream = stream
        self.closed_pipe = False

    def _gone(self) -> None:
        self.closed_pipe = True
        try:
            fd = self._stream.fileno()
            null = os.open(os.devnull, os.O_WRONLY)
            os.dup2(null, fd)
            os.close(null)
        except (OSError, ValueError):
            pass

    def write(self, text):
        if not self.closed_pipe:
            try:
                return self._stream.write(text)
            except BrokenPipeError:
                self._gone()
        return len(text)

    def flush(self):
        if not self.closed_pipe:
            try:
                self._stream.flush()
            except BrokenPipeError:
                self._gone()

    def __getattr__(self, name):
        return getattr(self._stream, name)


def _guard_pipes() -> None:
    for name in ("stdout", "stderr"):
        stream = getattr(sys, name)
        try:
            stream.fileno()                     # a real pipe or file (not a test's capture)
        except (AttributeError, OSError, ValueError):
            continue
        if not isinstance(stream, _ClosedPipeSafe):
            setattr(sys, name, _ClosedPipeSafe(stream))


def main(argv=None) -> int:
    _guard_pipes()
    argv = cli_campaign.normalize_argv(list(sys.argv[1:] if argv is None else argv))
    args = build_parser().parse_args(argv)
    from hyst_adaptive.core.config import ConfigError
    from hyst_adaptive.record import OutputError, RecordingError
    from hyst_adaptive.record.writer import WRITE_FAILED
    try:
        return args.func(args)
    except (ConfigError, RecordingError) as exc:       # bad input: named, exit status 2
        print(f"hyst-adaptive: error: {exc}", file=sys.stderr)
        return 2
    except OutputError as exc:      # a write failed (disk full): named, the command's status
        print(f"hyst-adaptive: error: {exc}", file=sys.stderr)
        return getattr(args, "write_status", WRITE_FAILED)
    except KeyboardInterrupt:
        print("hyst-adaptive: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
