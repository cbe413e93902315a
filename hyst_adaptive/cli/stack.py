"""``hyst-adaptive launch | inject | faults``: the node stack from the command line.

``inject`` and ``faults`` make the same service calls as ``ros2 param set`` /
``ros2 service call`` (docs/node_stack.md, "Fault injection"), for users without ros2cli.
"""
from __future__ import annotations

import json
import os
import sys
from pathlib import Path

from hyst_adaptive.stack.client import INJECTOR, InjectorClient, list_faults

__all__ = ["register", "cmd_launch", "cmd_inject", "cmd_faults", "namespace_type"]


def namespace_type(text: str) -> str:
    """argparse type of ``--namespace``: the absolute namespace, or an error naming the value
    (exit status 2 before anything starts)."""
    import argparse

    from hyst_adaptive.record import normalize_namespace
    try:
        return normalize_namespace(text, "namespace")
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"{exc} (a ROS namespace: tokens of letters, digits "
                                         f"and '_' not starting with a digit, e.g. rig1 or "
                                         f"/lab/rig1)") from None



def _domain(args) -> None:
    if getattr(args, "domain_id", None) is not None:
        if not 0 <= args.domain_id <= 232:
            from hyst_adaptive.core.config import ConfigError
            raise ConfigError(f"--domain-id: {args.domain_id} is outside 0..232")
        os.environ["ROS_DOMAIN_ID"] = str(args.domain_id)


def _node_params(items) -> dict:
    """``--param plant.real_time_factor=1.0`` -> {"plant": {"real_time_factor": 1.0}}."""
    from hyst_adaptive.core.config import ConfigError
    out: dict = {}
    for item in items or ():
        key, sep, text = item.partition("=")
        node, dot, name = key.partition(".")
        if not sep or not dot or not name:
            raise ConfigError(f"--param {item!r}: use NODE.NAME=VALUE, e.g. "
                              f"plant.real_time_factor=1.0")
        from hyst_adaptive.core.config import yaml_load
        out.setdefault(node, {})[name] = yaml_load(text, f"--param {item!r}")
    return out


def cmd_launch(args) -> int:
    from hyst_adaptive.cli.options import tracking_args
    from hyst_adaptive.record import check_output, check_output_dir
    from hyst_adaptive.stack.launcher import launch_stack
    _domain(args)
    tol, settle = tracking_args(args)
    out = Path(args.out) if args.out else None      # checked by launch_stack before any node
    # the other outputs before any node too: a bad path must not cost the run
    if args.json:
        check_output(Path(args.json), option="--json")
    for opt in ("plots", "log_dir"):
        if getattr(args, opt):
            check_output_dir(Path(getattr(args, opt)), option="--" + opt.replace("_", "-"))
    res = launch_stack(args.config, mode=args.mode, out=out, composed=args.composed,
                       executor=args.executor, duration=args.duration, dt=args.dt,
                       real_time_factor=args.real_time_factor,
                       startup_timeout=args.startup_timeout, timeout=args.timeout,
                       node_params=_node_params(args.param), log_dir=args.log_dir,
                       stamps=args.stamps,
                       foxglove=args.foxglove, foxglove_host=args.foxglove_host,
                       tracking_tol=tol, tracking_settle=settle, namespace=args.namespace)
    # a write that fails (disk full, I/O error) ends the command with WRITE_FAILED, naming the
    # file; the recording and the outputs written before it are kept
    from hyst_adaptive.record import writing
    if args.plots and res.out is not None and res.out.exists():
        from hyst_adaptive.analysis.plots import plot_recording
        with writing(args.plots, "--plots"):
            files = plot_recording(res.out, args.plots)
        print(f"  plots          : {', '.join(str(f) for f in files)}")
    if args.json and res.summary is not None:
        s = dict(res.summary)
        s.update(status=res.status, connect_time_s=res.connect_time, run_time_s=res.run_time,
                 steps_per_s=(res.steps / res.run_time if res.run_time else None),
                 cpu_s=res.cpu_s, recording=str(res.out), mode=args.mode,
                 composed=args.composed)
        with writing(args.json, "--json"):
            Path(args.json).write_text(json.dumps(s, indent=2))
    if res.status and res.out is not None and res.out.exists():
        print(f"launch: recording so far: {res.out}", file=sys.stderr)
    return res.status


def cmd_launch_file(args) -> int:
    """Write launch/stack.launch.py for ros2 launch, from the launcher's node specs."""
    from hyst_adaptive.core.config import load_scenario
    from hyst_adaptive.stack.launch_file import launch_file_text
    text = launch_file_text(args.config, load_scenario(args.config))
    if args.out:
        from hyst_adaptive.record import check_output, writing
        check_output(Path(args.out), option="--out")
        with writing(args.out, "--out"):
            Path(args.out).write_text(text)
        print(f"launch file: {args.out}", file=sys.stderr)
    else:
        sys.stdout.write(text)
    return 0


def _format_health(h: dict) -> str:
    lines = [f"t = {h['t']:.4g} s ({h['mode']}); refused requests: {h['refused_requests']}"]
    for r in h["actuators"]:
        if r["state"] == "normal":
            what = "normal"
        else:
            what = (f"stuck at {r['u_stuck']:g}" if r["state"] == "stuck"
                    else f"partial loss rho = {r['rho']:g}")
            what += (f" from t = {r['time']:g} s ({r['source']})"
                     + ("" if r.get("in_effect") else "  [pending]"))
        lines.append(f"  actuator {r['actuator']}: {what}")
    for r in h.get("links", []):
        what = ("outage" if r.get("outage") else
                ", ".join(x for x in ((f"drop {r['drop']:g}" if r.get("drop") else ""),
                                      (f"delay {r['delay'] * 1e3:g} ms" if r.get("delay")
                                       else "")) if x))
        span = (f"for {r['duration']:g} s" if "duration" in r else "to the end")
        lines.append(f"  link {r['link']}: {what} from t = {r['time']:g} s {span} "
                     f"({r['source']})" + ("  [in effect]" if r.get("in_effect") else ""))
    return "\n".join(lines)


def _deprecated_loss(args) -> None:
    """``--loss RHO`` was the effectiveness *kept* (so ``--loss 0.2`` lost 80 %): it is now
    ``--rho``; the old spelling still works, with a one-line warning."""
    if args.loss is not None:
        print(f"hyst-adaptive inject: warning: --loss is deprecated; use --rho {args.loss:g} "
              f"(rho = the effectiveness kept: u = rho v, so {args.loss:g} keeps "
              f"{100 * args.loss:g} %)", file=sys.stderr)
        args.rho = args.loss


def _fault_text(e: dict, now: bool) -> str:
    """One accepted plan entry of ``~/list_faults`` ("events"), in words; ``now``: requested
    without a time (its requested time is then the injector's "now")."""
    what = (f"stuck at {e['u_stuck']:g} (rho = 0)" if e["kind"] == "stuck"
            else f"partial loss, rho = {e['rho']:g} (u = {e['rho']:g} v)")
    req = e.get("requested_time")
    asked = ("requested now" if now or req is None else f"requested for t = {req:g} s")
    return (f"actuator {e['actuator']} {what}; {asked}, takes effect at t = {e['time']:g} s "
            f"(step {e['step']})")


def cmd_inject(args) -> int:
    _domain(args)
    _deprecated_loss(args)
    if args.link is not None:
        return _inject_link(args)
    if args.actuator is None or not (args.stuck is not None or args.rho is not None
                                     or args.repair):
        print("hyst-adaptive inject: give --actuator I with --stuck, --rho or --repair, or "
              "--link NAME with --drop/--delay/--outage/--clear", file=sys.stderr)
        return 2
    try:
        with InjectorClient(args.node, args.timeout, args.namespace) as client:
            m = len(client.list_faults()["actuators"])
            if not 1 <= args.actuator <= m:
                print(f"refused: actuator {args.actuator} does not exist (there are {m} "
                      f"actuators, numbered 1..{m})", file=sys.stderr)
                return 1
            accepted, reason = client.inject(args.actuator, args.stuck, args.rho, args.at,
                                             args.repair, or_now=args.or_now)
            if not accepted:
                print(f"refused: {reason}", file=sys.stderr)
                return 1
            if reason:          # --or-now: the time had passed, injected now instead
                print(f"hyst-adaptive inject: warning: {reason.split(';')[0]}; injected "
                      f"now instead (--or-now)", file=sys.stderr)
            health = client.list_faults()
    except TimeoutError as exc:
        print(f"hyst-adaptive inject: {exc}", file=sys.stderr)
        return 4
    # the accepted fault as the injector holds it (~/list_faults): effective time and values
    i = args.actuator
    row = health["actuators"][i - 1]
    if args.repair:
        print(f"accepted: actuator {i} repaired (test rig) -> {row['state']}; "
              f"run at t = {health['t']:g} s")
        return 0
    entries = [e for e in health.get("events", []) if e["actuator"] == i
               and e["source"] == "service" and e.get("repaired_step") is None]
    if entries:
        now = args.at is None or bool(reason)
        print(f"accepted: {_fault_text(entries[-1], now)}; run at t = {health['t']:g} s"
              + ("" if row.get("in_effect") else " [pending]"))
    else:                           # an injector without the entry list: its health row
        print(f"accepted: actuator {i} -> {row['state']}"
              + (f" from t = {row['time']:g} s" if row["time"] is not None else ""))
    return 0


def _inject_link(args) -> int:
    if args.actuator is not None or args.stuck is not None or args.rho is not None \
            or args.repair:
        print("hyst-adaptive inject: --link takes --drop/--delay/--outage/--clear, not actuator "
              "options", file=sys.stderr)
        return 2
    if args.clear:
        if args.drop or args.delay or args.outage is not None:
            print("hyst-adaptive inject: --clear takes no --drop/--delay/--outage",
                  file=sys.stderr)
            return 2
        drop, delay, duration = 0.0, 0.0, None
    elif args.outage is not None:
        if args.drop or args.delay or args.duration is not None:
            print("hyst-adaptive inject: --outage S is a burst of S seconds: no --drop/--delay/"
                  "--duration with it", file=sys.stderr)
            return 2
        drop, delay, duration = 1.0, 0.0, args.outage
    else:
        drop, delay, duration = args.drop or 0.0, args.delay or 0.0, args.duration
        if drop == 0.0 and delay == 0.0:
            print("hyst-adaptive inject: --link needs --drop P, --delay S, --outage S or "
                  "--clear", file=sys.stderr)
            return 2
    try:
        with InjectorClient(args.node, args.timeout, args.namespace) as client:
            from hyst_adaptive.core.links import LinkError, link_index
            try:
                link_index(args.link, len(client.list_faults()["actuators"]))
            except LinkError as exc:
                print(f"refused: {exc}", file=sys.stderr)
                return 1
            accepted, reason = client.inject_link(args.link, drop, delay, duration, args.at,
                                                  or_now=args.or_now)
            if not accepted:
                print(f"refused: {reason}", file=sys.stderr)
                return 1
            if reason:
                print(f"hyst-adaptive inject: warning: {reason.split(';')[0]}; injected "
                      f"now instead (--or-now)", file=sys.stderr)
            rows = [r for r in client.list_faults().get("links", []) if r["link"] == args.link]
    except TimeoutError as exc:
        print(f"hyst-adaptive inject: {exc}", file=sys.stderr)
        return 4
    if args.clear:
        print(f"accepted: link {args.link} cleared")
    else:
        r = rows[-1]
        print(f"accepted: link {args.link} -> "
              + ("outage" if r.get("outage") else f"drop {r.get('drop', 0):g}, delay "
                 f"{r.get('delay', 0) * 1e3:g} ms") + f" from t = {r['time']:g} s"
              + (f" for {r['duration']:g} s" if "duration" in r else " to the end")
              + ("" if r.get("in_effect") else " [pending]"))
    return 0


def cmd_faults(args) -> int:
    _domain(args)
    try:
        h = list_faults(args.timeout, args.node, args.namespace)
    except TimeoutError as exc:
        print(f"hyst-adaptive faults: {exc}", file=sys.stderr)
        return 4
    print(json.dumps(h, indent=2) if args.json else _format_health(h))
    return 0


LAUNCH_EXIT = ("0 complete, bounded and tracking (or tracking not judged); 1 a node died, or "
               "the start barrier failed; 2 bad input (scenario, option, parameter, an output "
               "that cannot be written); 3 completed, not bounded; 4 the recording, or another "
               "output (--json, --plots), could not be written (disk full, I/O error); 5 "
               "completed and bounded, but it does not track; 124 --timeout reached; 130 "
               "Ctrl-C")
INJECT_EXIT = ("0 accepted (inject) / listed (faults); 1 refused, with the reason; 2 options "
               "that do not go together, or a bad --domain-id; 4 no fault injector answered "
               "within --timeout")


def register(sub, add_command) -> None:
    la = add_command(sub, "launch", LAUNCH_EXIT,
                     help="run a scenario through the ROS 2 node stack")
    la.add_argument("config", help="scenario YAML (the same file simulate takes)")
    la.add_argument("--stamps", choices=("ros", "run"), default="ros",
                    help="realtime stamps: ros = wall-clock ROS time (tools show real dates; "
                         "the recording keeps the epoch), run = seconds since the start "
                         "(default %(default)s)")
    la.add_argument("--mode", choices=("lockstep", "realtime"), default="lockstep",
                    help="lockstep (default): deterministic, equals simulate; realtime: the "
                         "plant samples at 1/dt on its wall clock and the controller and "
                         "actuators compute as each sample arrives")
    la.add_argument("--out", help="MCAP recording (default bags/<scenario>_<mode>.mcap)")
    la.add_argument("--composed", action="store_true",
                    help="all nodes in this one process on one executor")
    la.add_argument("--domain-id", type=int, help="ROS_DOMAIN_ID (default: the environment's)")
    la.add_argument("--namespace", type=namespace_type, default="/", metavar="NS",
                    help="run the whole stack in this ROS namespace (e.g. rig1): its topics, "
                         "services and clock under /NS, so that stacks in different namespaces "
                         "share a domain")
    la.add_argument("--executor", choices=("events", "single"), default="events",
                    help="events = rclpy.experimental.EventsExecutor (default, fastest here)")
    la.add_argument("--duration", type=float, help="override simulation.duration [s]")
    la.add_argument("--dt", type=float, help="override simulation.dt [s]")
    la.add_argument("--real-time-factor", type=float, default=0.0,
                    help="lockstep pacing (1.0 = real time); 0 = as fast as possible")
    la.add_argument("--startup-timeout", type=float, default=30.0,
                    help="seconds to wait until every node is connected")
    la.add_argument("--timeout", type=float, help="give up after this many seconds in all")
    la.add_argument("--param", action="append", metavar="NODE.NAME=VALUE",
                    help="extra node parameter, e.g. fault_injector.allow_repair=true")
    la.add_argument("--log-dir", help="keep each node's output here (default: a temp dir)")
    la.add_argument("--json", metavar="FILE", help="write the summary numbers as JSON")
    la.add_argument("--plots", metavar="DIR", help="write PNG figures (paper Figs. 1-6) here, "
                    "from the recording")
    la.add_argument("--foxglove", nargs="?", type=int, const=8765, metavar="PORT",
                    help="also serve the topics live for the Foxglove app on this WebSocket "
                         "port (default 8765; 0 = any free port)")
    la.add_argument("--foxglove-host", default="127.0.0.1", metavar="HOST",
                    help="address the live view binds (default %(default)s)")
    from hyst_adaptive.cli.options import add_tracking_options
    add_tracking_options(la)
    la.set_defaults(func=cmd_launch)

    lf = add_command(sub, "launch-file", "0 written; 2 an invalid scenario or an output that "
                     "cannot be written; 4 writing the output failed (disk full, I/O error)",
                     help="write a ros2 launch file of the node stack (full ROS 2 installs)",
                     description="Write a launch file (launch_ros) that starts the same nodes "
                                 "with the same ROS arguments as `launch`; the shipped "
                                 "launch/stack.launch.py is this for config/paper_stuck.yaml.")
    lf.add_argument("config", nargs="?", default="config/paper_stuck.yaml",
                    help="scenario whose shape (m actuators) and file name to use (default "
                         "%(default)s)")
    lf.add_argument("--out", metavar="FILE", help="write here (default: stdout)")
    lf.set_defaults(func=cmd_launch_file)

    inj = add_command(sub, "inject", INJECT_EXIT,
                      help="inject an actuator or link fault into a running stack")
    inj.add_argument("--actuator", type=int, help="actuator index (from 1)")
    g = inj.add_mutually_exclusive_group()
    g.add_argument("--stuck", type=float, metavar="VALUE", help="total failure: stuck at VALUE")
    g.add_argument("--rho", type=float, metavar="RHO",
                   help="partial loss of effectiveness: u = RHO v, RHO = the effectiveness "
                        "kept (0 <= RHO < 1; --rho 0.2 loses 80 %%)")
    g.add_argument("--loss", type=float, metavar="RHO", help="deprecated spelling of --rho")
    g.add_argument("--repair", action="store_true",
                   help="test rig only: repair (needs fault_injector allow_repair:=true)")
    inj.add_argument("--at", type=float, metavar="T", help="take effect at time T [s] "
                     "(default: at once); a T that has passed is refused")
    inj.add_argument("--or-now", action="store_true",
                     help="if --at has already passed, inject now instead (with a warning)")
    inj.add_argument("--link", metavar="NAME", help="degrade a link instead: "
                     "plant_to_controller or controller_to_actuator_<i>")
    inj.add_argument("--drop", type=float, metavar="P", help="link: loss probability (0..1)")
    inj.add_argument("--delay", type=float, metavar="S", help="link: added delay [s]")
    inj.add_argument("--duration", type=float, metavar="S",
                     help="link: fault lasts S seconds (default: to the end of the run)")
    inj.add_argument("--outage", type=float, metavar="S", help="link: burst outage, every "
                     "message lost for S seconds")
    inj.add_argument("--clear", action="store_true", help="link: end its fault now")
    inj.add_argument("--domain-id", type=int, help="ROS_DOMAIN_ID (default: the environment's)")
    inj.add_argument("--node", default=INJECTOR, help="fault injector node (default %(default)s)")
    inj.add_argument("--namespace", type=namespace_type, default="/", metavar="NS",
                     help="the stack's namespace (launch --namespace NS): the injector is "
                          "/NS/fault_injector")
    inj.add_argument("--timeout", type=float, default=10.0)
    inj.set_defaults(func=cmd_inject)

    fa = add_command(sub, "faults", INJECT_EXIT,
                     help="list the health of every actuator of a running stack")
    fa.add_argument("--domain-id", type=int, help="ROS_DOMAIN_ID (default: the environment's)")
    fa.add_argument("--node", default=INJECTOR, help="fault injector node (default %(default)s)")
    fa.add_argument("--namespace", type=namespace_type, default="/", metavar="NS",
                    help="the stack's namespace (launch --namespace NS)")
    fa.add_argument("--timeout", type=float, default=10.0)
    fa.add_argument("--json", action="store_true", help="print the raw JSON")
    fa.set_defaults(func=cmd_faults)
