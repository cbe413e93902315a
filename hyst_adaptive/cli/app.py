"""The ``hyst-adaptive`` command line: one entry point, one subcommand per job."""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

from hyst_adaptive.cli import analysis as cli_analysis
from hyst_adaptive.cli import stack as cli_stack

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
    return sc


def cmd_simulate(args) -> int:
    from hyst_adaptive.core.config import ConfigError
    from hyst_adaptive.record import write_simulation
    from hyst_adaptive.core.simulator import simulate
    from hyst_adaptive.analysis.run import RunData
    from hyst_adaptive.analysis.summary import format_summary, summarize
    sc = _load(args.config, args.dt, args.duration)
    out = Path(args.out) if args.out else None
    if out is not None:
        _check_writable(out)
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
    summ = summarize(RunData.from_simulation(res))
    if res.link_events:
        from hyst_adaptive.core.links import link_summary
        summ["links"] = link_summary(res.link_events, float(res.t[0]), float(res.t[-1]))
    summ["wall_time_s"] = res.wall_time
    summ["steps_per_s"] = (res.samples - 1) / res.wall_time if res.wall_time > 0 else None
    print(format_summary(summ, f"{sc.name} ({res.samples - 1} steps in {res.wall_time:.2f} s, "
                               f"{summ['steps_per_s']:,.0f} steps/s)"))
    if out is not None:
        write_simulation(res, out)
        print(f"  recording      : {out}")
    if args.plots:
        from hyst_adaptive.analysis.plots import plot_run
        files = plot_run(args.plots, res.t, res.z[:, 0], res.uc, res.u, res.v, res.events,
                         title=f"({sc.name})", estimates=res.estimates,
                         estimate_names=res.estimate_names)
        print(f"  plots          : {', '.join(str(f) for f in files)}")
    if args.json:
        Path(args.json).write_text(json.dumps(summ, indent=2))
    return 0 if summ["bounded"] else 3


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


def _check_writable(path: Path) -> None:
    """Directory exists, is writable (checked by creating a probe file), not a directory."""
    from hyst_adaptive.record import check_output
    check_output(path)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="hyst-adaptive",
        description="Adaptive failure compensation of hysteretic actuators: simulate, run and "
                    "analyse the paper's control scheme.")
    sub = p.add_subparsers(dest="command", required=True)
    s = sub.add_parser("simulate", help="closed-loop simulation in one process")
    s.add_argument("config", help="scenario YAML (see config/)")
    s.add_argument("--out", help="write the run as MCAP (recording format v1)")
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
    s.set_defaults(func=cmd_simulate)
    c = sub.add_parser("check", help="validate a scenario and print it resolved")
    c.add_argument("config")
    c.set_defaults(func=cmd_check)
    # the node stack (launch, inject, faults) and the analysis (analyze, replay); each module
    # imports its layer only inside the commands, so `simulate` starts without rclpy
    cli_stack.register(sub)
    cli_analysis.register(sub)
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
    args = build_parser().parse_args(argv)
    from hyst_adaptive.core.config import ConfigError
    from hyst_adaptive.record import RecordingError
    try:
        return args.func(args)
    except (ConfigError, RecordingError) as exc:       # bad input: named, exit status 2
        print(f"hyst-adaptive: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("hyst-adaptive: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
