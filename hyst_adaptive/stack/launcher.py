"""Launch the node stack: every node its own OS process (as ``ros2 launch`` would), or composed.

``launch_stack`` starts plant, controller, one actuator per actuator of the scenario, fault
injector and recorder with the venv's interpreter, each with ``--ros-args --params-file`` (one
generated parameter file, ``/**`` for the common parameters) and its own name/namespace. It
watches /diagnostics until every node is connected (the plant's start barrier, with a timeout),
follows the run, and stops everything with SIGINT (then SIGTERM, then SIGKILL, each after a
timeout) once the recorder has closed the file. If a node dies, the others are stopped, the node
and its exit status are named and the status is non-zero; the recorder finalizes the MCAP on
SIGINT, so the file written so far stays readable. If the recorder cannot write (disk full, I/O
error: its ERROR report on /diagnostics, or its exit status 4), the run is stopped with status
``WRITE_FAILED`` (4) and the recorder's message (file, errno text, records lost).

Before any node starts, ``check_output`` refuses an output that cannot be written (directory
missing, a path component that is a file, a read-only or otherwise unwritable directory, checked
by creating a probe file) or a file system with less free space than the estimated recording
(``estimate_recording_bytes``: (6 + m) messages of 48 B per step; measured 32-41 B), naming the
path and the reason.

``composed=True`` creates the same node objects in this process on one executor.
"""
from __future__ import annotations

import ctypes
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import yaml

from hyst_adaptive import record as R
from hyst_adaptive.core.config import ConfigError, Scenario, load_scenario
from hyst_adaptive.record.writer import WRITE_FAILED, check_output, estimate_recording_bytes
from hyst_adaptive.stack.shm import ShmFiles


__all__ = ["NodeSpec", "LaunchResult", "launch_stack", "node_specs", "common_params",
           "describe_exit", "cpu_seconds",
           "summary_from_recording", "check_output", "estimate_recording_bytes"]

NODE_MODULES = {
    "plant": "hyst_adaptive.stack.plant_node",
    "controller": "hyst_adaptive.stack.controller_node",
    "actuator": "hyst_adaptive.stack.actuator_node",
    "fault_injector": "hyst_adaptive.stack.fault_injector_node",
    "recorder": "hyst_adaptive.stack.recorder_node",
}
#: the live viewer (``launch --foxglove``): its own process, not part of the run
VIEWER_MODULE = "hyst_adaptive.stack.foxglove_bridge_node"


@dataclass
class NodeSpec:
    role: str                  # "plant", "actuator_2", ...
    module: str
    namespace: str = "/"
    params: dict = field(default_factory=dict)

    def argv(self, python: str, params_file: str) -> list[str]:
        args = [python, "-m", self.module, "--ros-args", "--params-file", params_file]
        if self.namespace != "/":
            args += ["-r", f"__ns:={self.namespace}"]
        for k, v in self.params.items():
            args += ["-p", f"{k}:={_param_text(v)}"]
        return args


@dataclass
class LaunchResult:
    status: int
    out: Path | None
    summary: dict | None = None
    message: str = ""
    wall_time: float = 0.0
    #: seconds from the launch until the run started (the plant's /stack/start)
    connect_time: float | None = None
    #: seconds from the start of the run until it ended (the plant finished, or it was stopped)
    run_time: float | None = None
    steps: int = 0
    pids: dict = field(default_factory=dict)
    #: each node's last report on /diagnostics (role -> values), as the launcher saw it
    node_reports: dict = field(default_factory=dict)
    logs: Path | None = None
    #: Fast DDS shared-memory files of killed nodes that the launcher removed
    shm_removed: list = field(default_factory=list)
    #: the /dev/shm files each node had mapped or open while it ran, by role
    shm_used: dict = field(default_factory=dict)
    #: each process's exit status once stopped (negative: killed by that signal)
    exit_codes: dict = field(default_factory=dict)
    _stop: threading.Event = field(default_factory=threading.Event, repr=False)
    _progress: threading.Condition = field(default_factory=threading.Condition, repr=False)
    #: stamp [s] of the newest /plant/state seen (only with ``follow_state``)
    latest_stamp: float | None = None
    #: CPU seconds (user + system, all threads) each process used from the start of the run to
    #: its end, by role (``launcher`` is this process; composed: ``composed``, the one process
    #: of every node); empty where /proc cannot be read
    cpu_s: dict = field(default_factory=dict)

    def request_stop(self) -> None:
        """Stop the run now, as Ctrl-C does (status 130; the recording is finalized). Safe to
        call from any thread, e.g. an ``on_running`` helper thread."""
        self._stop.set()
        with self._progress:
            self._progress.notify_all()

    def wait_for_sample(self, t: float, timeout: float) -> bool:
        """Block until the plant has published its state for sample time >= ``t`` [s] (lockstep:
        sim time; realtime: run time), the run has ended, or ``timeout`` s passed; True if the
        sample was seen. Needs ``launch_stack(..., follow_state=True)``."""
        end = time.monotonic() + timeout
        with self._progress:
            while (self.latest_stamp is None or self.latest_stamp < t) and not self._stop.is_set():
                left = end - time.monotonic()
                if left <= 0 or self._ended:
                    break
                self._progress.wait(min(left, 0.1))
            return self.latest_stamp is not None and self.latest_stamp >= t

    #: the fault events (failures, test-rig repairs) seen on /faults/events, as the recording
    #: has them (``t`` in run time), in arrival order (only with ``follow_state``)
    fault_events: list = field(default_factory=list)

    def wait_for_event(self, match, timeout: float) -> dict | None:
        """Block until a fault event for which ``match(event)`` is true has been seen on
        /faults/events, the run has ended, or ``timeout`` s passed; the event, or None. Needs
        ``launch_stack(..., follow_state=True)``."""
        end = time.monotonic() + timeout
        with self._progress:
            while True:
                found = next((e for e in self.fault_events if match(e)), None)
                left = end - time.monotonic()
                if found is not None or left <= 0 or self._ended or self._stop.is_set():
                    return found
                self._progress.wait(min(left, 0.1))

    def _event(self, ev: dict) -> None:
        with self._progress:
            self.fault_events.append(ev)
            self._progress.notify_all()

    _ended: bool = False

    def _seen(self, stamp: float) -> None:
        with self._progress:
            self.latest_stamp = stamp
            self._progress.notify_all()

    def _end(self) -> None:
        with self._progress:
            self._ended = True
            self._progress.notify_all()


def _param_text(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return repr(v)
    return str(v)


def node_specs(scenario: Scenario, out: Path, node_params: dict | None = None,
               namespace: str = "/") -> list[NodeSpec]:
    """The processes of one stack: plant, controller, m actuators, fault injector, recorder,
    in ``namespace`` (the actuators one level below it, in ``actuator_<i>``)."""
    node_params = node_params or {}
    ns = R.normalize_namespace(namespace, "--namespace")
    specs = [NodeSpec("plant", NODE_MODULES["plant"], ns),
             NodeSpec("controller", NODE_MODULES["controller"], ns)]
    for i in range(1, scenario.m + 1):
        specs.append(NodeSpec(f"actuator_{i}", NODE_MODULES["actuator"],
                              R.in_namespace(ns, R.actuator_namespace(i)), {"index": i}))
    specs.append(NodeSpec("fault_injector", NODE_MODULES["fault_injector"], ns))
    specs.append(NodeSpec("recorder", NODE_MODULES["recorder"], ns, {"output": str(out)}))
    for s in specs:
        key = "actuator" if s.role.startswith("actuator_") else s.role
        s.params.update(node_params.get(key, {}))
        s.params.update(node_params.get(s.role, {}))
    return specs


def common_params(config, scenario: Scenario, mode: str = "lockstep", executor: str = "events",
                  startup_timeout: float = 30.0, stamps: str = "ros") -> dict:
    """The parameters every node gets from the one parameter file (``/**``)."""
    return {"scenario": str(config), "mode": mode, "executor": executor, "stamps": stamps,
            "dt": float(scenario.simulation.dt), "duration": float(scenario.simulation.duration),
            "startup_timeout": float(startup_timeout)}


def describe_exit(code: int) -> str:
    if code < 0:
        try:
            return f"killed by signal {signal.Signals(-code).name}"
        except ValueError:
            return f"killed by signal {-code}"
    return f"exit status {code}"


_CLK_TCK = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100


def cpu_seconds(pid: int) -> float | None:
    """User + system CPU seconds of process ``pid`` (every thread) so far, from /proc; None if
    it cannot be read (gone, or not Linux)."""
    try:
        with open(f"/proc/{pid}/stat", "rb") as fh:
            stat = fh.read()
    except OSError:
        return None
    fields = stat[stat.rindex(b")") + 2:].split()   # after "pid (comm) ": state is field 3
    return (int(fields[11]) + int(fields[12])) / _CLK_TCK     # utime, stime (fields 14, 15)


def _pdeathsig():
    """Child setup: own process group; SIGINT if the launcher itself dies (Linux)."""
    try:
        libc = ctypes.CDLL("libc.so.6", use_errno=True)
        libc.prctl(1, signal.SIGINT)       # PR_SET_PDEATHSIG
    except OSError:
        pass


def summary_from_recording(path, tracking_tol: float | None = None,
                           tracking_settle: float | None = None) -> dict:
    """The run summary (analysis ``summarize``: the same numbers and verdicts as ``simulate``
    and ``analyze``) of a recording."""
    from hyst_adaptive.analysis.run import load_run
    from hyst_adaptive.analysis.summary import summarize
    d = load_run(path)
    s = summarize(d, tracking_tol, tracking_settle)
    s["recording_complete"] = (d.end or {}).get("complete")
    return s


class _Monitor:
    """A small rclpy node in the launcher's process: the run's start (the plant's latched
    /stack/start, seen the moment it is published, not on the next periodic report), node states
    on /diagnostics (a change of state is published at once), and optionally every /plant/state
    stamp (``follow``: best effort, so it never slows the loop)."""

    def __init__(self, context, res: LaunchResult, follow: bool = False,
                 ros_stamps: bool = False, namespace: str = "/", cpu=None):
        from diagnostic_msgs.msg import DiagnosticArray
        from rclpy.node import Node
        from rosgraph_msgs.msg import Clock as ClockMsg

        from hyst_adaptive.stack import messages as M
        self.res = res
        # in the stack's namespace, with its topics relative: it sees its own stack only
        self.node = Node("launch_monitor", context=context, namespace=namespace,
                         start_parameter_services=False)
        self.states: dict[str, dict] = {}
        self.started_at: float | None = None      # perf_counter when /stack/start arrived
        self.ros_stamps = ros_stamps
        self.epoch_ns = 0                         # stamp of t = 0
        self.finished_at: float | None = None     # ... when the plant reported "finished"
        #: ``cpu()``: CPU seconds by role now; read at the start and at the end of the run
        self.cpu = cpu
        self._cpu_start: dict | None = None
        self._cpu_end: dict | None = None
        self.sub = self.node.create_subscription(DiagnosticArray, R.TOPIC_DIAGNOSTICS[1:],
                                                 self._cb, M.DIAG_QOS)
        self.start_sub = self.node.create_subscription(ClockMsg, R.TOPIC_START[1:],
                                                       self._on_start, M.LATCHED_QOS)
        self.state_sub = None
        if follow:
            from hyst_adaptive.record import TOPIC_STATE
            from sensor_msgs.msg import JointState
            self.state_sub = self.node.create_subscription(
                JointState, TOPIC_STATE[1:], self._on_state,
                M.LATEST_QOS, raw=True)
            self.events_sub = self.node.create_subscription(
                DiagnosticArray, R.TOPIC_FAULT_EVENTS[1:], self._on_events, M.EVENTS_QOS)

    def _on_events(self, msg) -> None:
        from hyst_adaptive.stack.messages import stamp_ns
        stamp = stamp_ns(msg)
        for st in msg.status:
            ev = R.fault_event_from_values({kv.key: kv.value for kv in st.values})
            ev["t"] = (stamp - self.epoch_ns) * 1e-9 if self.ros_stamps else stamp * 1e-9
            self.res._event(ev)

    def _on_state(self, data: bytes) -> None:
        if self.ros_stamps and self.started_at is None:
            return                  # t = 0 not known yet: a ROS-time stamp says nothing
        from hyst_adaptive.record import cdr_stamp_ns
        self.res._seen((cdr_stamp_ns(data) - self.epoch_ns) * 1e-9)

    def _on_start(self, msg) -> None:
        if self.started_at is None:
            self.started_at = time.perf_counter()
            if self.cpu is not None:
                self._cpu_start = self.cpu()
            if self.ros_stamps:                # realtime stamps are ROS time: t = 0 is this
                self.epoch_ns = msg.clock.sec * 1_000_000_000 + msg.clock.nanosec

    def cpu_used(self) -> dict:
        """CPU seconds by role over the run (to now if the plant has not finished)."""
        if self._cpu_start is None:
            return {}
        end = self._cpu_end if self._cpu_end is not None else self.cpu()
        return {r: end[r] - s for r, s in self._cpu_start.items()
                if s is not None and end.get(r) is not None}

    def _cb(self, msg) -> None:
        from hyst_adaptive.stack.messages import level_of, values_of
        for st in msg.status:
            v = values_of(st)
            if "state" in v:
                v["_level"] = level_of(st)
                v["_message"] = st.message
                self.states[st.hardware_id] = v
                if (st.hardware_id == "plant" and v["state"] == "finished"
                        and self.finished_at is None):
                    self.finished_at = time.perf_counter()
                    if self.cpu is not None:
                        self._cpu_end = self.cpu()
                if st.hardware_id == "plant" and "t" in v and self.res.latest_stamp is not None:
                    # the plant's own report of its sample time (every diagnostics_period):
                    # progress even if this process misses the best-effort state samples
                    try:
                        t = float(v["t"])
                    except ValueError:
                        continue
                    if t > self.res.latest_stamp:
                        self.res._seen(t)


def _log(stream, text):
    if stream is not None:
        stream.write(text + "\n")
        stream.flush()


def _last_line(path: Path, text: str) -> str:
    """The last line of a node's log containing ``text``, from ``text``'s sentence on."""
    try:
        data = path.read_text(errors="replace").splitlines()
    except OSError:
        return ""
    for ln in reversed(data):
        if text in ln:
            i = ln.find("recording ")
            return ln[i:].strip() if i >= 0 else ln.strip()
    return ""


def _tail(path: Path, lines: int = 12) -> str:
    try:
        data = path.read_text(errors="replace").strip().splitlines()
    except OSError:
        return ""
    return "\n".join("      " + ln for ln in data[-lines:])


def launch_stack(config, *, mode: str = "lockstep", out=None, composed: bool = False,
                 domain_id: int | None = None, executor: str = "events",
                 duration: float | None = None, dt: float | None = None,
                 real_time_factor: float = 0.0, startup_timeout: float = 30.0,
                 timeout: float | None = None, node_params: dict | None = None,
                 log_dir=None, stream="stderr", on_running=None,
                 summary: bool = True, follow_state: bool = False,
                 stamps: str = "ros", foxglove: int | None = None,
                 foxglove_host: str = "127.0.0.1", namespace: str | None = None,
                 tracking_tol: float | None = None,
                 tracking_settle: float | None = None) -> LaunchResult:
    """Run one scenario through the node stack and return the result (status 0 = complete).

    ``on_running(result)`` is called the moment the run starts (the plant's /stack/start);
    with ``follow_state`` the launcher also follows /plant/state, so a helper thread can wait
    for a given sample (``result.wait_for_sample``) and act there, and ``result.request_stop()``
    ends the run as Ctrl-C does. ``foxglove``: also serve the topics live on this WebSocket
    port (0: a free one) with ``foxglove_bridge_node``, in its own process (also when composed).
    ``tracking_tol`` / ``tracking_settle`` override the scenario's tracking verdict.
    ``namespace``: run the whole stack in this ROS namespace (``rig1`` or ``/rig1``): every
    topic and service under it, the barrier and this launcher's monitor looking at it only, so
    that stacks in different namespaces share a domain (docs/node_stack.md, "Namespaces").
    """
    if stream == "stderr":                     # looked up now: the CLI may have wrapped it
        stream = sys.stderr
    try:
        namespace = R.normalize_namespace(namespace, "--namespace")
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    config = Path(config).resolve()
    scenario = load_scenario(config)
    if dt or duration:
        scenario = scenario.replace(**{k: v for k, v in (("dt", dt), ("duration", duration)) if v})
    tracking = (tracking_tol, tracking_settle)
    if tracking != (None, None):               # validated now, not after the run
        from hyst_adaptive.core.config import TrackingConfig
        tc = scenario.tracking
        TrackingConfig(tc.tolerance if tracking_tol is None else tracking_tol,
                       tc.settle if tracking_settle is None else tracking_settle)
    if mode not in ("lockstep", "realtime"):
        raise ConfigError(f"--mode: must be lockstep or realtime, got {mode!r}")
    if out is None:            # stacks in two namespaces do not share a default file
        tag = "" if namespace == "/" else "_" + namespace[1:].replace("/", "_")
        out = Path("bags") / f"{scenario.name}_{mode}{tag}.mcap"
    out = check_output(out, estimate_recording_bytes(scenario))   # before any node starts
    if domain_id is not None:
        if not 0 <= int(domain_id) <= 232:
            raise ConfigError(f"--domain-id: {domain_id} is outside 0..232")
        os.environ["ROS_DOMAIN_ID"] = str(int(domain_id))
    if stamps not in ("ros", "run"):
        raise ConfigError(f"--stamps: must be ros or run, got {stamps!r}")
    common = common_params(config, scenario, mode, executor, startup_timeout, stamps)
    node_params = {k: dict(v) for k, v in (node_params or {}).items()}
    if real_time_factor:
        node_params.setdefault("plant", {})["real_time_factor"] = float(real_time_factor)
    if timeout is None:
        timeout = startup_timeout + (scenario.simulation.duration * 3 + 60 if mode == "realtime"
                                     or real_time_factor else 3600.0)
    viewer = None
    if foxglove is not None:
        viewer = (foxglove_host, free_port(foxglove_host, int(foxglove)))
    run = _launch_composed if composed else _launch_processes
    return run(scenario, config, out, common, node_params, timeout, stream, log_dir, on_running,
               summary, follow_state, viewer, namespace=namespace, tracking=tracking)


def free_port(host: str, port: int) -> int:
    """``port`` if it can be bound on ``host`` now (0: a free one, chosen here so the URL can
    be printed); a ConfigError naming it otherwise (before any node starts)."""
    import socket
    if not 0 <= port <= 65535:
        raise ConfigError(f"--foxglove: port {port} is outside 0..65535")
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        try:
            s.bind((host, port))
        except OSError as exc:
            raise ConfigError(f"--foxglove: cannot serve on {host}:{port}: "
                              f"{exc.strerror or exc}") from None
        return s.getsockname()[1]


def _start_viewer(viewer, logs: Path, stream, namespace: str = "/"):
    """The Foxglove bridge in its own process (off the loop's critical path), in the stack's
    namespace (it then serves that namespace's topics only)."""
    host, port = viewer
    log = logs / "foxglove.log"
    ns_args = [] if namespace == "/" else ["-r", f"__ns:={namespace}"]
    with open(log, "wb") as fh:
        proc = subprocess.Popen(
            [sys.executable, "-m", VIEWER_MODULE, "--ros-args", *ns_args, "-p", f"host:={host}",
             "-p", f"port:={port}"], stdout=fh, stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL, start_new_session=True, preexec_fn=_pdeathsig)
    _log(stream, f"launch: live view at ws://{host}:{port} (Foxglove app: Open connection -> "
                 f"Foxglove WebSocket; layout foxglove/hyst_adaptive_layout.json; log {log})")
    return proc


def realtime_law_line(scenario, controller: dict | None) -> str:
    """What the realtime controller derived from its measured loop delay (the same scenario file
    runs in lockstep and realtime; controller.delay says what may be derived), from its last
    report on /diagnostics; "" when it sent none."""
    if not controller or "epsilon" not in controller:
        return ""
    eps0 = scenario.controller.sign.epsilon
    try:
        eps, delay = float(controller["epsilon"]), float(controller.get("loop_delay_ms", "nan"))
    except ValueError:
        return ""
    dc = scenario.controller.delay
    layer = (f"boundary layer epsilon {eps:g}" + (
        f" (the scenario's {eps0:g}, widened for the loop delay: controller.delay.widen_layer)"
        if abs(eps - eps0) > 1e-12 * eps0 else " (the scenario's)"))
    return (f"measured loop delay {delay:.3g} ms; {layer}; predictor "
            f"{'on' if dc.predictor else 'off'}; late ticks {controller.get('late_ticks', '?')}"
            + (f", adaptation frozen on {controller.get('frozen_late')} of them"
               if dc.freeze_when_late else ""))


def _finish_result(res: LaunchResult, scenario, stream, title, summary: bool,
                   tracking=(None, None)) -> LaunchResult:
    from hyst_adaptive.analysis.summary import format_summary
    if res.out is None or not res.out.exists():
        return res
    try:
        s = summary_from_recording(res.out, *tracking)
    except Exception as exc:       # a recording cut short may hold too little to summarize
        _log(stream, f"launch: cannot summarize {res.out}: {exc}")
        return res
    res.summary = s
    res.steps = s["samples"] - 1
    if summary:
        if "realtime" in title:
            head = f"{scenario.name} ({s['samples']} controller samples in real time) [{title}]"
        else:
            rate = res.steps / res.run_time if res.run_time else 0.0
            head = (f"{scenario.name} ({res.steps} steps in {res.run_time or 0:.2f} s, "
                    f"{rate:,.0f} steps/s) [{title}]")
        print(format_summary(s, head))
        law = realtime_law_line(scenario, res.node_reports.get("controller"))
        if "realtime" in title and law:
            print(f"  realtime law   : {law}")
        print(f"  recording      : {res.out}")
    if res.status == 0:
        res.status = s["exit_status"]      # 3 not bounded, 5 bounded but not tracking
    return res


def _launch_processes(scenario, config, out, common, node_params, timeout, stream, log_dir,
                      on_running, summary, follow_state, viewer=None,
                      namespace: str = "/", tracking=(None, None)) -> LaunchResult:
    import rclpy
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor
    t0 = time.perf_counter()
    specs = node_specs(scenario, out, node_params, namespace)
    logs = Path(log_dir) if log_dir else Path(tempfile.mkdtemp(prefix="hyst_adaptive_launch_"))
    logs.mkdir(parents=True, exist_ok=True)
    params_file = logs / "params.yaml"
    params_file.write_text(yaml.safe_dump({"/**": {"ros__parameters": common}}))
    res = LaunchResult(status=1, out=out, logs=logs)
    procs: dict[str, subprocess.Popen] = {}
    errs: dict[str, Path] = {}
    shm = ShmFiles()
    ctx = Context()
    rclpy.init(context=ctx, signal_handler_options=rclpy.signals.SignalHandlerOptions.NO)
    monitor = None
    previous = None
    ex = SingleThreadedExecutor(context=ctx)

    def ended(status: int, message: str = "") -> None:
        res.status = status
        if message:
            res.message = message
            _log(stream, message)
    try:
        me = os.getpid()
        monitor = _Monitor(ctx, res, follow_state,
                           common["mode"] == "realtime" and common["stamps"] == "ros", namespace,
                           cpu=lambda: dict({r: cpu_seconds(p.pid) for r, p in procs.items()
                                             if r != "foxglove"}, launcher=cpu_seconds(me)))
        ex.add_node(monitor.node)
        for s in specs:
            errs[s.role] = logs / f"{s.role}.log"
            with open(errs[s.role], "wb") as fh:
                procs[s.role] = subprocess.Popen(
                    s.argv(sys.executable, str(params_file)), stdout=fh, stderr=subprocess.STDOUT,
                    stdin=subprocess.DEVNULL, start_new_session=True, preexec_fn=_pdeathsig)
        if viewer is not None:
            procs["foxglove"] = _start_viewer(viewer, logs, stream, namespace)
        res.pids = {r: p.pid for r, p in procs.items()}
        _log(stream, f"launch: {scenario.name}, {common['mode']}, {len(procs)} processes "
                     f"(domain {os.environ.get('ROS_DOMAIN_ID', '0')}{_ns_text(namespace)}, "
                     f"logs {logs})")
        deadline = time.monotonic() + timeout
        last_report = last_shm = time.monotonic()
        previous = _catch_sigint(res.request_stop)
        announced = False
        viewer_reported = False
        while True:
            ex.spin_once(timeout_sec=0.02)
            if res._stop.is_set():
                raise KeyboardInterrupt
            plant = monitor.states.get("plant", {})
            if monitor.started_at is not None and not announced:
                announced = True
                res.connect_time = monitor.started_at - t0
                shm.note(procs)
                _log(stream, f"launch: all {len(procs)} nodes connected after "
                             f"{res.connect_time:.2f} s; running")
                if on_running is not None:
                    on_running(res)
            dead = [(r, p.returncode) for r, p in procs.items() if p.poll() is not None]
            viewer_dead = [c for r, c in dead if r == "foxglove"]
            if viewer_dead and not viewer_reported:
                # the viewer is not part of the run: say so once, carry on
                viewer_reported = True
                _log(stream, f"launch: the live view (foxglove) exited with "
                             f"{describe_exit(viewer_dead[0])}; the run goes on "
                             f"(see {logs / 'foxglove.log'})")
            dead = [(r, c) for r, c in dead if r != "foxglove"]
            if monitor.finished_at is not None:
                # the run is over: nodes leave by themselves (exit_when_finished), status 0
                dead = [(r, c) for r, c in dead if c != 0 or r == "recorder"]
            if ("recorder", 0) in dead:
                ended(0)
                break
            # the recorder could not write (disk full, I/O error): it says so on /diagnostics
            # (state "failed", ERROR) and then exits with WRITE_FAILED; either ends the run
            recorder = monitor.states.get("recorder", {})
            if recorder.get("state") == "failed" or ("recorder", WRITE_FAILED) in dead:
                why = (recorder.get("_message") if recorder.get("state") == "failed"
                       else _last_line(errs["recorder"], "write failed")
                       or f"recorder (pid {procs['recorder'].pid}) exited with "
                          f"{describe_exit(WRITE_FAILED)}: writing the recording failed "
                          f"(see {errs['recorder']})")
                ended(WRITE_FAILED, f"launch: {why}")
                break
            if dead:
                role, code = dead[0]
                tail = _tail(errs[role])
                if role == "plant" and code == 3:
                    msg = (f"launch: start barrier failed: "
                           f"{plant.get('_message') or 'nodes not connected'}")
                else:
                    msg = (f"launch: node {role} (pid {procs[role].pid}) died: "
                           f"{describe_exit(code)}; stopping the others")
                ended(1, msg)
                if tail:
                    _log(stream, f"    last output of {role}:\n{tail}")
                break
            now = time.monotonic()
            if now > deadline:
                waiting = [f"{r}: {v.get('_message')}" for r, v in monitor.states.items()
                           if v.get("state") != "running"]
                ended(124, f"launch: timed out after {timeout:.0f} s"
                      + (f" ({'; '.join(waiting)})" if waiting else ""))
                break
            if announced and now - last_shm > 2.0:
                last_shm = now
                shm.note(procs)
            if now - last_report > 2.0 and stream is not None:
                last_report = now
                if not announced:
                    waiting = sorted(r for r, v in monitor.states.items()
                                     if v.get("state") == "waiting")
                    unseen = [s.role for s in specs if s.role not in monitor.states]
                    _log(stream, "launch: waiting for " + ", ".join(waiting + unseen)
                         if waiting or unseen else "launch: waiting for the start barrier")
                elif plant.get("step"):
                    _log(stream, f"launch: step {plant.get('step')}/{plant.get('steps')}"
                                 + (f" ({plant['steps_per_s']} steps/s)"
                                    if "steps_per_s" in plant else ""))
    except KeyboardInterrupt:
        ended(130, "launch: interrupted; stopping the nodes (the recording is finalized)")
    finally:
        stopped = time.perf_counter()
        if monitor is not None:
            res.cpu_s = monitor.cpu_used()
        res._end()
        _restore_sigint(previous)
        codes = res.exit_codes = _stop_all(procs, stream)
        if monitor is not None:
            _set_run_time(res, monitor.started_at, monitor.finished_at, stopped)
            res.node_reports = {r: dict(v) for r, v in monitor.states.items()}
            monitor.node.destroy_node()
        ex.shutdown()
        rclpy.try_shutdown(context=ctx)
        # after our own participant is gone too (it maps the nodes' segments to read them)
        res.shm_removed = shm.remove_orphans(procs, codes)
        res.shm_used = {role: sorted(names) for role, names in shm.used.items()}
        if res.shm_removed:
            _log(stream, f"launch: removed {len(res.shm_removed)} shared-memory file(s) of "
                         f"killed node(s) from /dev/shm")
        for role, code in codes.items():
            if code not in (0, None) and res.status == 0 and role != "recorder":
                _log(stream, f"launch: {role} exited with {describe_exit(code)} while stopping")
    res.wall_time = time.perf_counter() - t0
    return _finish_result(res, scenario, stream, f"node stack, {common['mode']}, "
                          f"{len(procs)} processes", summary, tracking)


def _set_run_time(res: LaunchResult, started, finished, stopped) -> None:
    """Run time: from the start of the run to the plant's end (or to the stop, for a run that
    ended early), so that steps/s is right for a run that stopped early too."""
    if started is None:
        return
    end = finished if finished is not None and finished >= started else stopped
    res.run_time = max(end - started, 0.0)


def _catch_sigint(action):
    """Ctrl-C runs ``action`` instead of raising inside an executor (main thread only)."""
    import threading
    if threading.current_thread() is not threading.main_thread():
        return None
    return signal.signal(signal.SIGINT, lambda signum, frame: action())


def _restore_sigint(previous) -> None:
    if previous is not None:
        signal.signal(signal.SIGINT, previous)


def _stop_all(procs: dict, stream, grace: float = 10.0) -> dict:
    """SIGINT every child still running, then SIGTERM, then SIGKILL (only our own PIDs)."""
    for sig, wait in ((signal.SIGINT, grace), (signal.SIGTERM, 3.0), (signal.SIGKILL, 3.0)):
        alive = [p for p in procs.values() if p.poll() is None]
        if not alive:
            break
        if sig != signal.SIGINT:
            _log(stream, f"launch: {len(alive)} node(s) did not stop; sending {sig.name}")
        for p in alive:
            try:
                p.send_signal(sig)
            except ProcessLookupError:
                pass
        end = time.monotonic() + wait
        for p in alive:
            try:
                p.wait(timeout=max(0.0, end - time.monotonic()))
            except subprocess.TimeoutExpired:
                pass
    return {r: p.poll() for r, p in procs.items()}


def _ns_text(namespace: str) -> str:
    return "" if namespace == "/" else f", namespace {namespace}"


def build_composed(scenario, config, out, common, node_params, context, namespace: str = "/"):
    """The stack's node objects, all in this process (sharing one loaded scenario), in
    ``namespace``."""
    from rclpy.parameter import Parameter

    from hyst_adaptive.stack.actuator_node import ActuatorNode
    from hyst_adaptive.stack.controller_node import ControllerNode
    from hyst_adaptive.stack.fault_injector_node import FaultInjectorNode
    from hyst_adaptive.stack.plant_node import PlantNode
    from hyst_adaptive.stack.recorder_node import RecorderNode

    def overrides(role, extra=None):
        # in one process the launcher ends the run: no node leaves by itself
        p = dict(common, exit_when_finished=False) if role != "recorder" else dict(common)
        key = "actuator" if role.startswith("actuator_") else role
        p.update(node_params.get(key, {}))
        p.update(node_params.get(role, {}))
        p.update(extra or {})
        return [Parameter(k, value=v) for k, v in p.items()]

    ns = R.normalize_namespace(namespace, "namespace")
    nodes = [PlantNode(scenario=scenario, context=context, namespace=ns,
                       parameter_overrides=overrides("plant")),
             ControllerNode(scenario=scenario, context=context, namespace=ns,
                            parameter_overrides=overrides("controller"))]
    for i in range(1, scenario.m + 1):
        nodes.append(ActuatorNode(index=i, scenario=scenario, context=context,
                                  namespace=R.in_namespace(ns, R.actuator_namespace(i)),
                                  parameter_overrides=overrides(f"actuator_{i}", {"index": i})))
    nodes.append(FaultInjectorNode(scenario=scenario, context=context, namespace=ns,
                                   parameter_overrides=overrides("fault_injector")))
    nodes.append(RecorderNode(scenario=scenario, context=context, namespace=ns,
                              parameter_overrides=overrides("recorder", {"output": str(out)})))
    return nodes


def _launch_composed(scenario, config, out, common, node_params, timeout, stream, log_dir,
                     on_running, summary, follow_state, viewer=None,
                     namespace: str = "/", tracking=(None, None)) -> LaunchResult:
    import rclpy
    from rclpy.context import Context
    from rclpy.task import Future

    from hyst_adaptive.stack.base import make_executor, quiet_gc, release_executor
    t0 = time.perf_counter()
    res = LaunchResult(status=1, out=out)
    ctx = Context()
    rclpy.init(context=ctx, signal_handler_options=rclpy.signals.SignalHandlerOptions.NO)
    nodes = []
    executor = None
    monitor = None
    stopped = None
    viewer_proc = None
    try:
        if viewer is not None:
            logs = Path(log_dir) if log_dir else Path(tempfile.mkdtemp(
                prefix="hyst_adaptive_launch_"))
            logs.mkdir(parents=True, exist_ok=True)
            viewer_proc = _start_viewer(viewer, logs, stream, namespace)
        nodes = build_composed(scenario, config, out, common, node_params, ctx, namespace)
        me = os.getpid()
        monitor = _Monitor(ctx, res, follow_state,
                           common["mode"] == "realtime" and common["stamps"] == "ros", namespace,
                           cpu=lambda: {"composed": cpu_seconds(me)})
        quiet_gc()
        plant, recorder = nodes[0], nodes[-1]
        executor = make_executor(common["executor"], context=ctx)
        for n in nodes + [monitor.node]:
            executor.add_node(n)
        _log(stream, f"launch: {scenario.name}, {common['mode']}, {len(nodes)} nodes composed in "
                     f"one process on one {type(executor).__name__} "
                     f"(domain {os.environ.get('ROS_DOMAIN_ID', '0')}{_ns_text(namespace)})")
        stop = Future()

        def finish(why):
            if not stop.done():
                stop.set_result(why)
        plant.done.add_done_callback(lambda f: finish(("plant", f.result())))
        recorder.done.add_done_callback(lambda f: finish(("recorder", f.result())))
        # Ctrl-C (or request_stop): a KeyboardInterrupt raised inside a callback run by the
        # EventsExecutor's C++ loop comes out as a pybind11 RuntimeError (seen here), so it only
        # sets a flag and the loops below end within 0.05-0.5 s.
        previous = _catch_sigint(res.request_stop)
        try:
            deadline = time.monotonic() + timeout
            while (not plant.started and not stop.done() and not res._stop.is_set()
                   and time.monotonic() < deadline):
                executor.spin_once(timeout_sec=0.05)
            if plant.started and not stop.done():
                started = monitor.started_at or time.perf_counter()
                res.connect_time = started - t0
                _log(stream, f"launch: connected after {res.connect_time:.2f} s; running")
                if on_running is not None:
                    on_running(res)
            while not stop.done() and not res._stop.is_set() and time.monotonic() < deadline:
                executor.spin_until_future_complete(
                    stop, timeout_sec=max(0.0, min(0.5, deadline - time.monotonic())))
        finally:
            _restore_sigint(previous)
            stopped = time.perf_counter()
            res.cpu_s = monitor.cpu_used()
        if res._stop.is_set():
            raise KeyboardInterrupt
        if stop.done() and stop.result() == ("recorder", WRITE_FAILED):
            res.message = f"launch: {recorder.failure or recorder.detail}"
            res.status = WRITE_FAILED
        elif stop.done() and stop.result()[0] == "recorder":
            res.status = 0
        elif stop.done():
            res.message = f"launch: start barrier failed: {plant.detail}"
            res.status = 1
        else:
            res.message = f"launch: timed out after {timeout:.0f} s"
            res.status = 124
        if res.message:
            _log(stream, res.message)
    except KeyboardInterrupt:
        res.status = 130
        res.message = "launch: interrupted; the recording is finalized"
        _log(stream, res.message)
    finally:
        res._end()
        if monitor is not None:
            _set_run_time(res, monitor.started_at, monitor.finished_at,
                          stopped or time.perf_counter())
            res.node_reports = {r: dict(v) for r, v in monitor.states.items()}
        for n in nodes:
            n.close()
        release_executor(executor)
        executor = None
        for n in nodes + ([monitor.node] if monitor is not None else []):
            n.destroy_node()
        rclpy.try_shutdown(context=ctx)
        if viewer_proc is not None:
            _stop_all({"foxglove": viewer_proc}, stream)
    res.wall_time = time.perf_counter() - t0
    return _finish_result(res, scenario, stream, f"node stack, {common['mode']}, composed",
                          summary, tracking)
