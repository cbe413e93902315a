"""What every node of the stack shares: scenario parameters, time mode, readiness, diagnostics.

Each node declares ``scenario`` (the YAML that ``hyst-adaptive simulate`` takes) plus a few
overridable parameters, loads the scenario with the core's ``load_scenario`` and reports its
state on ``/diagnostics`` (``waiting`` until every topic it needs is matched, then ``ready``,
``running`` once the plant has started the run, ``finished``). The plant starts the run when
every node of the stack reports ready (the start barrier), by publishing ``/stack/start``.
Every topic is named relative to the stack's namespace (``StackNode.stack_topic``), so one
``-r __ns:=/rig1`` per node moves a whole stack (docs/node_stack.md, "Namespaces").
"""
from __future__ import annotations

import faulthandler
import re
import signal
import sys
import time

import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from rclpy.clock import Clock, ClockType
from rclpy.exceptions import ParameterException
from rclpy.signals import SignalHandlerOptions
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.serialization import deserialize_message
from rclpy.task import Future
from rosgraph_msgs.msg import Clock as ClockMsg

from hyst_adaptive import record as R
from hyst_adaptive.core.config import ConfigError, Scenario, load_scenario
from hyst_adaptive.core.timebase import step_time, time_ns
from hyst_adaptive.stack import messages as M
from hyst_adaptive.stack.params import EXECUTORS, MODES, STAMPS, declare, ok, refuse

__all__ = ["StackNode", "make_executor", "run_node", "OK", "WARN", "ERROR", "STALE"]

OK, WARN, ERROR, STALE = 0, 1, 2, 3
_NS = 1_000_000_000


def make_executor(kind: str = "events", context=None):
    """``events``: rclpy.experimental.EventsExecutor (measured fastest here and correct with sim
    time); ``single``: SingleThreadedExecutor."""
    if kind == "events":
        from rclpy.experimental import EventsExecutor
        return EventsExecutor(context=context)
    if kind == "single":
        return SingleThreadedExecutor(context=context)
    raise ValueError(f"executor must be one of {', '.join(EXECUTORS)}, got {kind!r}")


def resolve_scenario(scenario: Scenario, dt: float, duration: float) -> Scenario:
    changes = {}
    if dt > 0 and dt != scenario.simulation.dt:
        changes["dt"] = dt
    if duration > 0 and duration != scenario.simulation.duration:
        changes["duration"] = duration
    return scenario.replace(**changes) if changes else scenario


class StackNode(Node):
    """Base class: common parameters, scenario, time mode, readiness and diagnostics."""

    #: key of this node in the stack (DiagnosticStatus.hardware_id), e.g. "plant", "actuator_2"
    role = "node"
    #: the node logs the end of the run and ends itself then (``exit_when_finished``,
    #: ``_watch_run_end``); the recorder has its own rule (``exit_when_complete``)
    exits_when_finished = True

    def __init__(self, node_name: str, *, scenario: Scenario | None = None, context=None,
                 namespace: str | None = None, parameter_overrides=None, cli_args=None):
        super().__init__(node_name, context=context, namespace=namespace,
                         parameter_overrides=parameter_overrides, cli_args=cli_args)
        #: the namespace of this node's stack ("/" for none): every topic of the recording
        #: format is named relative to it (``stack_topic``), so ``-r __ns:=/rig1`` moves it
        self.stack_namespace = self._stack_namespace()
        self.scenario_path = declare(
            self, "scenario", "", "Scenario YAML file, the same file `hyst-adaptive simulate` "
            "takes (plant, actuators, controller, reference, faults, simulation).", read_only=True)
        self.mode = declare(
            self, "mode", "lockstep", "lockstep: deterministic, sim time owned by the plant, "
            "equals `simulate` step for step; realtime: every node on its own wall timer.",
            read_only=True, choices=MODES)
        dt = declare(self, "dt", 0.0, "Control period [s]; 0 keeps the scenario's simulation.dt.",
                     read_only=True, lo=0.0, hi=1.0)
        duration = declare(self, "duration", 0.0, "Run duration [s]; 0 keeps the scenario's "
                           "simulation.duration.", read_only=True, lo=0.0, hi=1e7)
        self.executor_kind = declare(
            self, "executor", "events", "Executor used by this node's process: events "
            "(rclpy.experimental.EventsExecutor, fastest here) or single "
            "(SingleThreadedExecutor).", read_only=True, choices=EXECUTORS)
        self.stamps = declare(
            self, "stamps", "ros", "Realtime stamps: ros (wall clock since the epoch, ROS time: "
            "tools show real dates) or run (seconds since the run's t = 0). Lockstep stamps are "
            "sim time t_k.", read_only=True, choices=STAMPS)
        self.startup_timeout = declare(
            self, "startup_timeout", 30.0, "Seconds to wait for the other nodes of the stack "
            "before reporting an error (the plant then exits with status 3).", lo=0.5, hi=3600.0)
        self.require_recorder = declare(
            self, "require_recorder", True, "A recorder_node is part of the stack: the plant "
            "starts the run only once it is ready, and every node's per-sample publishers "
            "first wait until they have matched its subscription (none of the first samples "
            "lost). false for a stack run by hand without a recorder.", read_only=True)
        self.diagnostics_period = declare(
            self, "diagnostics_period", 1.0, "Seconds between /diagnostics reports while running "
            "(changes of state are reported at once).", lo=0.05, hi=60.0)
        for name, value, allowed in (("mode", self.mode, MODES),
                                     ("executor", self.executor_kind, EXECUTORS),
                                     ("stamps", self.stamps, STAMPS)):
            if value not in allowed:
                raise ConfigError(f"parameter {name}: must be one of {', '.join(allowed)}, "
                                  f"got {value!r}")
        if scenario is None:
            if not self.scenario_path:
                raise ConfigError("parameter scenario: give the scenario YAML, e.g. "
                                  "--ros-args -p scenario:=config/paper_stuck.yaml")
            scenario = load_scenario(self.scenario_path)
        self.scenario = resolve_scenario(scenario, dt, duration)
        self.dt = self.scenario.simulation.dt
        self.steps = self.scenario.simulation.steps          # N: samples k = 0..N
        self.duration = self.scenario.simulation.duration
        self.dt_ns = int(round(self.dt * 1e9))
        self.lockstep = self.mode == "lockstep"
        #: the QoS of per-sample topics in this mode (lockstep: keep-all, the chain throttles;
        #: realtime: deep keep-last) and of a per-sample input that drives a node (lockstep:
        #: every sample; realtime: only the newest one, best effort)
        self.step_qos = M.step_qos(self.lockstep)
        self.input_qos = self.step_qos if self.lockstep else M.LATEST_QOS
        #: lockstep: the stamp of the newest sample this node has handled (its sim time, the
        #: stamp of what it reports). Not use_sim_time: rclpy's time source would decode every
        #: /clock message in Python in every node (~12 us a node a step, measured), for a time
        #: the nodes already know from the samples themselves
        self.sample_ns = 0
        self.add_on_set_parameters_callback(self._on_set_parameters)
        self._wall = Clock(clock_type=ClockType.STEADY_TIME)
        self._diag_pub = self.create_publisher(DiagnosticArray, R.TOPIC_DIAGNOSTICS, M.DIAG_QOS)
        self.state = "waiting"
        self.level = OK
        self.detail = "starting"
        self.epoch_ns: int | None = None       # realtime: wall (system) time of t = 0
        self.started = False
        self.done = Future()                   # set by nodes that finish on their own
        self._created = time.monotonic()
        self._last_diag = 0.0
        self._report_due = False               # a change waits for REPORT_INTERVAL (set_state)
        self._last_sent = None
        #: the input that drives this node (``drive``), if any
        self.driven = None
        self.rejects = None                    # set by checks_inputs
        self.future_ns = None
        # realtime bookkeeping of the timer nodes (begin_tick)
        self.ticks = 0
        self.missed = 0
        self.finished = False
        self._start_sub = self.create_subscription(ClockMsg, R.TOPIC_START, self._on_start_msg,
                                                   M.LATCHED_QOS)
        self._clock_sub = None                 # follow_clock
        self._wall_timer = self.create_timer(0.05, self._wall_tick, clock=self._wall)
        self._logged = None                    # the last state line logged (_log_state)
        if self.exits_when_finished:
            self._watch_run_end(declare(
                self, "exit_when_finished", True, "Exit with status 0 once the run is over "
                "(the plant or this node finished) and the recorder has closed its file; "
                "false: stay up until stopped (SIGINT).", read_only=True))

    # ------------------------------------------------------------------ parameters
    def _on_set_parameters(self, params):
        for p in params:
            reason = self.validate_parameter(p.name, p.value)
            if reason:
                return refuse(reason)
        for p in params:
            self.apply_parameter(p.name, p.value)
        return ok()

    def validate_parameter(self, name, value) -> str | None:
        """Reason to refuse ``name = value``, or None. Read-only ones rclpy refuses itself."""
        return None

    def apply_parameter(self, name, value) -> None:
        if name == "startup_timeout":
            self.startup_timeout = value
        elif name == "diagnostics_period":
            self.diagnostics_period = value
        elif name == "future_limit":
            self.future_ns = int(round(value * 1e9))

    # ------------------------------------------------------------------ time
    def wall_ns(self) -> int:
        return time.time_ns()

    def run_ns(self) -> int:
        """Realtime: nanoseconds since the run's t = 0 (negative before it)."""
        return time.time_ns() - (self.epoch_ns or 0)

    @property
    def stamp_offset(self) -> int:
        """stamp - run time [ns] of what this node publishes: the epoch with ROS-time stamps
        (realtime, ``stamps`` = ros), else 0 (lockstep sim time, or run-relative stamps)."""
        return (self.epoch_ns or 0) if (not self.lockstep and self.stamps == "ros") else 0

    def now_stamp(self) -> int:
        """Now, in the units of the stamps (realtime)."""
        return self.run_ns() + self.stamp_offset

    def stamp_now(self) -> int:
        """The stamp of what this node reports now: lockstep, the sim time of its newest
        sample; realtime, now (ROS time by default). Before the run starts, the wall clock."""
        if self.lockstep:
            return self.sample_ns
        return self.now_stamp() if self.epoch_ns is not None else time.time_ns()

    def begin_tick(self):
        """Realtime timer bookkeeping shared by the timer nodes: counts ticks and missed periods
        (a gap of g nominal periods counts g - 1) and the largest period error. Returns
        (run_ns, monotonic_ns), or None before t = 0 or after the run."""
        now = self.run_ns()
        if now < 0 or self.finished:
            return None
        mono = time.monotonic_ns()
        last = getattr(self, "_last_tick_ns", None)
        if last is not None:
            period = mono - last
            self.max_period_error = max(getattr(self, "max_period_error", 0.0),
                                        abs(period - self.dt_ns) * 1e-9)
            if period > 1.5 * self.dt_ns:
                self.missed += int(round(period / self.dt_ns)) - 1
        self._last_tick_ns = mono
        self.ticks += 1
        return now, mono

    def step_of(self, ns: int) -> int:
        """The sample index k of a lockstep stamp t_k = k dt."""
        return int(round(ns / self.dt_ns))

    def step_ns(self, k: int) -> int:
        return time_ns(step_time(k, self.dt))

    # ------------------------------------------------------------------ names
    def _stack_namespace(self) -> str:
        """The stack's namespace: this node's own (the actuators sit one level below it)."""
        return self.get_namespace()

    def stack_topic(self, topic: str) -> str:
        """The name this node gives a topic of the recording format (record/topics.py, named
        there without a namespace: ``/plant/state``): relative to the node's namespace
        (``plant/state``), or in full under the stack's namespace for a node in a
        sub-namespace of it (the actuators). Any other name is left as given (``~/...``,
        ``/parameter_events``)."""
        ns = getattr(self, "stack_namespace", None)     # None while rclpy builds the node
        if ns is None or not R.is_stack_topic(topic):
            return topic
        return topic[1:] if ns == self.get_namespace() else R.in_namespace(ns, topic)

    # every publisher and subscription of a stack node goes through these, so that a topic
    # added to the table follows the namespace without code of its own
    def create_publisher(self, msg_type, topic, *args, **kw):
        return super().create_publisher(msg_type, self.stack_topic(topic), *args, **kw)

    def readers_missing(self, pub, readers=()) -> list[str]:
        """What a per-sample publisher still waits for: the subscription of each node in
        ``readers`` (paths under the stack's namespace: ``controller``, ``actuator_2/actuator``)
        and the recorder's (``require_recorder``) in the graph, and every subscription the
        graph shows matched by this writer (``get_subscription_count`` is the writer's own match
        count). A count alone can be met by other readers (the recorder on /plant/state while
        the controller's subscription is not there yet): the chain then stalled at step 0, or a
        recorder missed a run's first samples."""
        topic = pub.topic_name
        graph = self.get_subscriptions_info_by_topic(topic)
        have = {R.in_namespace(i.node_namespace, "/" + i.node_name) for i in graph}
        want = list(readers) + (["recorder"] if self.require_recorder else [])
        miss = [f"the subscription of {path} to {topic}" for path in want
                if R.in_namespace(self.stack_namespace, "/" + path) not in have]
        matched = pub.get_subscription_count()
        if not miss and matched < len(graph):
            miss.append(f"{len(graph) - matched} subscriber(s) of {topic} to match")
        return miss

    def create_subscription(self, msg_type, topic, *args, **kw):
        return super().create_subscription(msg_type, self.stack_topic(topic), *args, **kw)

    # ------------------------------------------------------------------ readiness
    def missing(self) -> list[str]:
        """What this node still waits for (topics not matched yet); empty when connected."""
        return []

    def extra_values(self) -> dict:
        return {}

    def _on_start_msg(self, msg: ClockMsg) -> None:
        if self.started:
            return
        self.epoch_ns = msg.clock.sec * _NS + msg.clock.nanosec
        self.started = True
        self.set_state("running", OK, "run started")
        self.on_start()

    # ------------------------------------------------------------------ the mode's hooks
    # The base class owns what triggers a node in each mode: the run's start, lockstep's
    # samples (the driving input, or /clock), realtime's wall time. A node implements the hooks
    # of what it does; the defaults do nothing.
    def on_start(self) -> None:
        """Called once when the run starts: then ``start_lockstep`` or, after arming the watchdog
        of the node's driven input (delayed messages due, stale inputs; the samples themselves
        drive the node), ``start_realtime``."""
        if self.lockstep:
            self.start_lockstep()
            return
        if self.driven is not None:
            self.driven.start_watchdog()
        self.start_realtime()

    def start_lockstep(self) -> None:
        """Lockstep: the run has started (t = 0; from here the samples drive the node)."""

    def start_realtime(self) -> None:
        """Realtime: the run has started (t = 0 is ``epoch_ns``; ``on_wall_tick`` runs)."""

    def follow_clock(self) -> None:
        """Lockstep: call ``on_clock(k)`` for every sample t_k the plant publishes on /clock,
        with ``sample_ns`` = t_k (``clock_missing`` while it has no publisher). Realtime:
        nothing (the node's time is the run time)."""
        if self.lockstep:
            self._clock_sub = self.create_subscription(ClockMsg, R.TOPIC_CLOCK, self._on_clock,
                                                       self.step_qos, raw=True)

    def _on_clock(self, data: bytes) -> None:
        self.sample_ns = R.cdr_stamp_ns(data)
        self.on_clock(self.step_of(self.sample_ns))

    def on_clock(self, k: int) -> None:
        """Lockstep, with ``follow_clock``: sample k is the plant's current one."""

    def clock_missing(self) -> list[str]:
        """What ``follow_clock`` still waits for (a part of ``missing``)."""
        if self._clock_sub is not None and self._clock_sub.get_publisher_count() < 1:
            return [f"publisher of {R.TOPIC_CLOCK}"]
        return []

    # ------------------------------------------------------------------ the driving input
    def drive(self, link: str, initial, on_sample, *, select=None):
        """Make the topic ``link`` carries (record ``link_topic``) this node's driving input
        (``inputs.DrivenInput``): ``on_sample(ns, t, h, value, state)`` runs once per sample in
        lockstep and once per sample that arrives in realtime."""
        from hyst_adaptive.stack.inputs import DrivenInput
        self.checks_inputs()
        topic = R.link_topic(link)
        sc = self.scenario
        names = R.signal_names(sc.n, sc.m, sc.p)[topic]
        self.driven = DrivenInput(self, topic, names, link, initial, on_sample, select=select)
        return self.driven

    def checks_inputs(self) -> None:
        """This node validates inputs (``accept``): the ``future_limit`` parameter and the
        counts of refused inputs (reported on /diagnostics)."""
        if self.rejects is None:
            self.future_ns = M.declare_future_limit(self)
            self.rejects = M.RejectCounter(self)

    def on_plan(self, plan) -> None:
        """A new fault plan (core ``FaultPlan``) arrived on the driving input's subscription."""

    def report_link(self, level: int, detail: str) -> None:
        """The driving input's link changed state (fresh / held / safe): report it, unless the
        node has something more important to say."""
        if level != self.level or detail.split(" (")[0] != self.detail.split(" (")[0]:
            self.set_state(self.state, level, detail)

    def finish_run(self, why: str = "the run's duration is reached") -> None:
        """Realtime: this node is done (``why`` goes to its log)."""
        self.finished = True
        if self.driven is not None:
            self.driven.stop_watchdog()
        self.get_logger().info(f"finishing: {why}")
        self.set_state("finished", self.level, self.detail)

    def accept(self, check, topic: str, data: bytes, *, expected_step: int | None = None,
               newest_ns: int | None = None):
        """Decode and validate one input (messages.decode_checked): lockstep checks the step,
        realtime the stamp against ``newest_ns`` and the future limit. A rejected message is
        counted (RejectCounter) and None is returned; otherwise (ns, values)."""
        try:
            if self.lockstep:
                return R.decode_checked(check, data, expected_step=expected_step,
                                        dt_ns=self.dt_ns)
            return R.decode_checked(check, data, newest_ns=newest_ns, now_ns=self.now_stamp(),
                                    future_ns=self.future_ns)
        except R.RejectedInput as exc:
            self.rejects.reject(topic, exc)
            return None

    #: a change of level or detail within one state (a link going held and fresh again, an
    #: input stale and fresh) is reported at most this often [s]; the latest one goes out with
    #: the next wall tick. A new state, and anything at ERROR, goes out at once. A loaded
    #: 1 kHz loop flapped like this ~300 times a second, and every node deserialized each report.
    REPORT_INTERVAL = 0.1

    def set_state(self, state: str, level: int = OK, detail: str = "") -> None:
        changed = (state, level, detail) != (self.state, self.level, self.detail)
        new_state = state != self.state
        self.state, self.level, self.detail = state, level, detail
        if changed:
            if (new_state or level >= ERROR
                    or time.monotonic() - self._last_diag >= self.REPORT_INTERVAL):
                self.publish_diagnostics()
            else:
                self._report_due = True
        self._log_state(new_state)

    def _log_state(self, new_state: bool) -> None:
        """One log line per change of state, and while waiting (or ready, waiting for the other
        nodes) one per change of what is awaited, so that a node started by hand says what it
        waits for (a count of seconds in the text does not make a new line)."""
        key = _state_key(self.state, self.detail)
        if key == self._logged or not (new_state or self.state in ("waiting", "ready")):
            return
        self._logged = key
        detail = self.detail
        text = (detail if detail.startswith(self.state) else
                f"{self.state}: {detail}" if detail else self.state)
        # rclpy ties a severity to its call site: one call per severity
        if self.level == ERROR:
            self.get_logger().error(text)
        elif self.level == WARN:
            self.get_logger().warning(text)
        else:
            self.get_logger().info(text)

    def _watch_run_end(self, leave: bool) -> None:
        """The end of the run (docs/node_stack.md, "Starting the nodes one by one"): once this
        node or the plant (its report on /diagnostics) has finished, the node logs it and reports
        ``finished``, whatever ``exit_when_finished``. With ``leave`` (exit_when_finished) it
        then leaves by itself: once the recorder has finished too (or was never seen, or went
        away: no report for ``RECORDER_QUIET`` s, or gone from the graph), the node logs why and
        completes ``done`` with 0 after ``EXIT_GRACE`` s, so that the recorder still takes the
        last messages."""
        seen = {"over": None, "recorder": None, "since": None}

        def on_diagnostics(data: bytes) -> None:
            # every node reads /diagnostics now: take the raw bytes and decode only the rare
            # reports that matter here (a bytes search costs far less than a decode)
            if b"finished" not in data and b"recorder" not in data and b"failed" not in data:
                return
            msg = deserialize_message(data, DiagnosticArray)
            for st in msg.status:
                state = M.values_of(st).get("state")
                if st.hardware_id == "recorder":
                    seen["recorder"] = (state, time.monotonic())
                elif st.hardware_id == "plant" and state == "finished" and not seen["over"]:
                    seen["over"] = f"the plant finished ({st.message})"

        def check() -> None:
            if self.done.done():
                return timer.cancel()
            if self.state == "finished" and not seen["over"]:
                seen["over"] = f"this node finished ({self.detail})"
            if not seen["over"]:
                return
            if self.state not in ("finished", "failed"):
                # the line at INFO whatever the node's health (a stuck actuator stays ERROR
                # on /diagnostics): the end of the run is no error
                detail = f"run over: {seen['over']}"
                self._logged = _state_key("finished", detail)
                self.get_logger().info(f"finished: {detail}")
                self.set_state("finished", self.level, detail)
            if not leave:                          # exit_when_finished:=false: stay up
                return timer.cancel()
            rec, now = seen["recorder"], time.monotonic()
            if rec is not None and rec[0] not in ("finished", "failed") \
                    and now - rec[1] < RECORDER_QUIET and ("recorder", self.stack_namespace) \
                    in self.get_node_names_and_namespaces():
                seen["since"] = None
                return                             # the recorder is still writing
            if seen["since"] is None:
                seen["since"] = now
            elif now - seen["since"] >= EXIT_GRACE:
                why = ("no recorder" if rec is None else
                       f"recorder {rec[0]}" if rec[0] in ("finished", "failed")
                       else "the recorder went away")
                self.get_logger().info(f"exiting: the run is over ({seen['over']}; {why})")
                timer.cancel()
                self.done.set_result(0)
        self._end_sub = self.create_subscription(DiagnosticArray, R.TOPIC_DIAGNOSTICS,
                                                 on_diagnostics, M.DIAG_QOS, raw=True)
        timer = self.create_timer(0.1, check, clock=self._wall)

    def stop_watchdog(self) -> float:
        """Seconds this node may take to stop after a signal (see ``STOP_WATCHDOG``)."""
        return STOP_WATCHDOG

    def request_stop(self, reason: str) -> None:
        """Stop now (SIGINT/SIGTERM): no timer fires again, and ``done`` completes, so the spin
        loop returns while the context is still valid (nothing publishes into a dead context)."""
        self.get_logger().info(f"{reason}: stopping")
        self.finished = True
        for timer in list(self.timers):
            timer.cancel()
        if not self.done.done():
            self.done.set_result(0)

    def _wall_tick(self) -> None:
        now = time.monotonic()
        if self.state in ("waiting", "ready"):
            miss = self.missing()
            if miss:
                waited = now - self._created
                if waited > self.startup_timeout:
                    self.set_state("waiting", ERROR, f"not connected after {waited:.0f} s: "
                                   + ", ".join(miss))
                else:
                    self.set_state("waiting", OK, "waiting for " + ", ".join(miss))
            elif self.state == "waiting":
                self.set_state("ready", OK, "connected")
            self.on_waiting()
            period = 0.1                           # the start barrier listens for these
        else:
            period = self.diagnostics_period
            if self.started and not self.finished and not self.lockstep:
                self.on_wall_tick()
        if now - self._last_diag >= (self.REPORT_INTERVAL if self._report_due else period):
            self.publish_diagnostics()

    def on_waiting(self) -> None:
        """Called every 50 ms of wall time until the run starts."""

    def on_wall_tick(self) -> None:
        """Realtime: called every 50 ms of wall time while the run goes on (lockstep has no
        deadlines: its samples drive every node). Deadlines of a node that change at run time
        are checked here rather than by timers made and cancelled while the executor spins (one
        fixed timer per node is the pattern every executor handles)."""

    def diagnostic_status(self) -> DiagnosticStatus:
        values = {"state": self.state, "mode": self.mode}
        values.update(self.extra_values())
        if self.driven is not None:
            values.update(self.driven.values())
        if self.rejects is not None:
            values.update(self.rejects.values())
        return M.status(self.get_fully_qualified_name(), self.role, self.level, self.detail,
                        values)

    def publish_diagnostics(self, extra: list | None = None) -> None:
        self._last_diag = time.monotonic()
        self._report_due = False
        arr = DiagnosticArray()
        M.set_time(arr.header.stamp, self.stamp_now())
        arr.status = [self.diagnostic_status()] + list(extra or [])
        try:
            self._diag_pub.publish(arr)
        except Exception:  # context already shut down while stopping
            pass

    def close(self) -> None:
        """Release files etc. before destroy_node (the recorder finalizes its MCAP here)."""


def quiet_gc() -> None:
    """Move everything allocated so far (sympy's expression graphs, lambdified code) out of the
    garbage collector's view: a full collection over it stalled a 1 kHz loop for ~30 ms."""
    import gc
    gc.collect()
    gc.freeze()


def _state_key(state: str, detail: str) -> tuple:
    """What makes a new state line (_log_state): a count of seconds in the text does not."""
    return state, re.sub(r"\d+(\.\d+)? s\b", "# s", detail)


#: ``exit_when_finished``: seconds between "the run is over and the recorder is done" and the
#: exit, and how long a recorder may be silent before it counts as gone
EXIT_GRACE = 0.5
RECORDER_QUIET = 10.0

#: on leaving, how long [s] a node waits, in all, for its readers to acknowledge what it has
#: published (``flush_publishers``)
FLUSH_TIMEOUT = 0.5


def flush_publishers(node, timeout: float = FLUSH_TIMEOUT) -> list[str]:
    """Before ``node``'s DDS writers go away: wait (``timeout`` s in all) until every reliable
    reader has acknowledged what they published. A sample a busy reader missed is only re-sent
    by a writer that still exists; without this a Ctrl-C lost the last samples and fault events
    that the recorder had missed (docs/node_stack.md, "DDS settings"). Any rclpy node (the
    Foxglove bridge is not a StackNode). Returns the topics not acknowledged in time."""
    from rclpy.duration import Duration
    end = time.monotonic() + timeout
    late = []
    for pub in list(node.publishers):
        left = max(0.0, end - time.monotonic())
        try:
            if not pub.wait_for_all_acked(Duration(nanoseconds=int(left * 1e9))):
                late.append(pub.topic_name)
        except Exception:            # context already shut down: nothing more to deliver
            break
    return late


#: seconds a node may take to stop after SIGINT/SIGTERM before it dumps its threads' stacks to
#: its log and exits with status 1 (the launcher waits 10 s before it sends SIGTERM); the
#: recorder allows for its drain and close (``StackNode.stop_watchdog``)
STOP_WATCHDOG = 4.0
#: the same after a normal end, for the teardown alone; generous, as only a hang is meant
EXIT_WATCHDOG = 30.0


class _StopSignals:
    """SIGINT/SIGTERM handlers for a node process (rclpy's own handler is off).

    rclpy's handler shuts the context down at once, under a running timer callback, which then
    fails to publish ("publisher's context is invalid"). Here a signal only asks the node to stop:
    its timers are cancelled and ``done`` is completed, the spin loop returns, and the context is
    shut down after the node is destroyed. A second signal, or one during construction, raises
    KeyboardInterrupt; a stop that hangs is ended by the watchdog (stack dump in the log)."""

    def __init__(self):
        self.node = None
        self.signum = None
        self._previous = {s: signal.signal(s, self._handle) for s in (signal.SIGINT,
                                                                      signal.SIGTERM)}

    def _handle(self, signum, frame) -> None:
        first = self.signum is None
        self.signum = signum
        if self.node is None or not first:
            raise KeyboardInterrupt
        faulthandler.dump_traceback_later(self.node.stop_watchdog(), exit=True)
        self.node.request_stop(f"{signal.Signals(signum).name} received")

    def restore(self) -> None:
        # the watchdog stays armed through interpreter exit (Fast DDS teardown runs there)
        for s, h in self._previous.items():
            signal.signal(s, h)


def release_executor(executor) -> None:
    """Let go of an executor before its nodes are destroyed (rclpy.spin's order): it removes
    every node and shuts down. Left to the garbage collector, an EventsExecutor's destructor ran
    after the nodes' entities were gone and could deadlock in an event handler's ``__exit__``
    (2 of 30 by-hand runs: a node logged "exiting" and never left; 0 of 90 since)."""
    if executor is None:
        return
    for node in list(executor.get_nodes()):
        executor.remove_node(node)
    executor.shutdown(timeout_sec=1.0)


def run_node(factory, args=None) -> int:
    """The Jazzy main pattern for one node in its own process; returns the exit status."""
    rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    stop = _StopSignals()
    node = executor = None
    status = 0
    try:
        node = factory()
        stop.node = node
        quiet_gc()
        executor = make_executor(node.executor_kind)
        executor.add_node(node)
        # rclpy 7.1.6's EventsExecutor livelocks in spin_until_future_complete without a
        # timeout (no callback ever runs, SIGINT is never seen): always give one.
        while not node.done.done():
            executor.spin_until_future_complete(node.done, timeout_sec=0.5)
        status = int(node.done.result() or 0)
        if stop.signum is None:
            # a normal end: a teardown that hangs dumps every thread's stack to the log and
            # exits 1 instead of staying up (a signal arms the shorter STOP_WATCHDOG)
            faulthandler.dump_traceback_later(EXIT_WATCHDOG, exit=True)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except (ConfigError, ParameterException) as exc:
        print(f"[{getattr(factory, '__name__', 'node')}] configuration error: {exc}",
              file=sys.stderr)
        status = 2
    finally:
        if node is not None:
            late = flush_publishers(node)
            if late:
                node.get_logger().warning(
                    f"leaving with samples not acknowledged by every reader within "
                    f"{FLUSH_TIMEOUT:g} s (a reader that died or is stalled): " + ", ".join(late))
            node.close()
            if stop.signum is not None:
                node.get_logger().info("stopped")
            release_executor(executor)
            executor = None
            node.destroy_node()
        rclpy.try_shutdown()
        stop.restore()
    return status
