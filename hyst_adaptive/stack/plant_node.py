"""plant_node: integrates the plant (true theta, b, d̄, eta) and publishes its state.

Lockstep (default): owns /clock. Publishes /clock and /plant/state for sample k, then waits for
/controller/command, /controller/estimates and every /actuator_<i>/output of sample k, checks
the run is still bounded (as ``simulate`` does) and integrates k -> k+1 (RK4, u held). As fast
as possible, or paced to ``real_time_factor``. Also the start barrier: the run starts when every
node of the stack reports ``ready`` on /diagnostics.

Realtime: a wall timer at 1/dt integrates from the previous tick to now with the newest actuator
outputs (zero-order hold) and publishes the state stamped with the run time; stale or missing
actuator outputs are reported on /diagnostics.
"""
from __future__ import annotations

import math
import sys
import time

from diagnostic_msgs.msg import DiagnosticArray
from rosgraph_msgs.msg import Clock as ClockMsg
from sensor_msgs.msg import JointState

from hyst_adaptive import record as R
from hyst_adaptive.core.plant import StrictFeedbackPlant
from hyst_adaptive.record import (TOPIC_COMMAND, TOPIC_ESTIMATES, TOPIC_STATE, actuator_topic,
                         signal_names)
from hyst_adaptive.core.simulator import DIVERGENCE_LIMIT
from hyst_adaptive.stack import messages as M
from hyst_adaptive.stack.base import ERROR, OK, WARN, StackNode, run_node
from hyst_adaptive.stack.params import declare

__all__ = ["PlantNode", "main", "EXIT_STARTUP_TIMEOUT"]

EXIT_STARTUP_TIMEOUT = 3


_UNDER_LIMIT = DIVERGENCE_LIMIT.__gt__


def _bounded(values) -> bool:
    # every |v| < L, looped in C (no generator frame per value); L > nan is False
    return all(map(_UNDER_LIMIT, map(abs, values)))


class PlantNode(StackNode):
    role = "plant"

    def __init__(self, **kw):
        super().__init__("plant", **kw)
        sc = self.scenario
        self.real_time_factor = declare(
            self, "real_time_factor", 0.0, "Lockstep pacing: sim seconds per wall second "
            "(1.0 = real time); 0 runs as fast as possible.", lo=0.0, hi=1000.0)
        self.start_lead = declare(
            self, "start_lead", 0.2, "Realtime: seconds between the start barrier and t = 0 "
            "(lets every node arm its timer).", read_only=True, lo=0.0, hi=10.0)
        self.stale_periods = declare(
            self, "stale_periods", 3, "Realtime: an actuator output older than this many periods "
            "is stale (reported; the plant holds it, as a zero-order hold would).", lo=1, hi=100000)
        self.input_timeout = declare(
            self, "input_timeout", 0.1, "Realtime: seconds without an actuator output before it is "
            "reported as an ERROR.", lo=0.0, hi=3600.0)
        self.plant = StrictFeedbackPlant(sc.plant)
        self.m = sc.m
        self.substeps = sc.simulation.substeps
        self.x = [float(v) for v in sc.plant.x0]
        self.k = 0
        self.diverged_at = None
        self._state_msg = R.JointStateEncoder(signal_names(sc.n, sc.m, sc.p)[TOPIC_STATE])
        self.clock_pub = self.create_publisher(ClockMsg, R.TOPIC_CLOCK, self.step_qos)
        self.state_pub = self.create_publisher(JointState, TOPIC_STATE, self.step_qos)
        self.start_pub = self.create_publisher(ClockMsg, R.TOPIC_START, M.LATCHED_QOS)
        self.checks_inputs()
        names = signal_names(sc.n, sc.m, sc.p)
        self._out_checks = [R.InputCheck(actuator_topic(i + 1), names[actuator_topic(i + 1)])
                            for i in range(self.m)]
        self._cmd_check = R.InputCheck(TOPIC_COMMAND, names[TOPIC_COMMAND])
        self._est_check = R.InputCheck(TOPIC_ESTIMATES, names[TOPIC_ESTIMATES])
        self._have = [False] * (self.m + 2)       # lockstep: inputs of step k arrived (dedup)
        self._newest = [None] * self.m            # realtime: newest accepted output stamps
        self.u = [a.v0 for a in sc.actuators]       # resting output before the first message
        self._got = [False] * self.m
        self._rx_ns = [None] * self.m
        output_cb = self._lockstep_output_cb if self.lockstep else self._realtime_output_cb
        self.out_subs = [self.create_subscription(
            JointState, actuator_topic(i + 1), output_cb(i), self.input_qos, raw=True)
            for i in range(self.m)]
        self._uc = None
        self._est = None
        if self.lockstep:
            self.cmd_sub = self.create_subscription(JointState, TOPIC_COMMAND, self._on_command,
                                                    M.LOCKSTEP_QOS, raw=True)
            self.est_sub = self.create_subscription(JointState, TOPIC_ESTIMATES,
                                                    self._on_estimates, M.LOCKSTEP_QOS, raw=True)
        self._ready_roles: set[str] = set()
        self._diag_sub = self.create_subscription(DiagnosticArray, R.TOPIC_DIAGNOSTICS,
                                                  self._on_diagnostics, M.DIAG_QOS)
        self._pending_advance = False
        self._arrivals: list = []     # realtime: (arrival t, actuator, u, sample t) since the tick
        #: realtime, per actuator: sample time of the output in force and its arrival (-1: none)
        self._in_force = [-1.0] * (2 * self.m)
        if not self.lockstep:
            self._inputs_msg = R.JointStateEncoder(R.plant_input_names(self.m))
            self.inputs_pub = self.create_publisher(JointState, R.TOPIC_PLANT_INPUTS,
                                                    M.step_qos(False))
        self._pace_timer = None
        self._rt_timer = None
        self._t0_wall = None
        self._n_missing = 0
        # realtime statistics (ticks, missed: the base class)
        self.max_period_error = 0.0
        self._last_tick_ns = None
        self._t_prev_ns = None
        self.stale_events = 0
        self._stale = [False] * self.m

    # ------------------------------------------------------------------ barrier
    def expected_roles(self) -> list[str]:
        roles = ["controller"] + [f"actuator_{i}" for i in range(1, self.m + 1)]
        roles.append("fault_injector")
        if self.require_recorder:
            roles.append("recorder")
        return roles

    def _on_diagnostics(self, msg: DiagnosticArray) -> None:
        if self.started:
            return self._watch_controller(msg)
        for st in msg.status:
            v = M.values_of(st)
            if v.get("state") in ("ready", "running"):
                self._ready_roles.add(st.hardware_id)
            elif v.get("state") == "waiting":          # it lost a match again: not ready
                self._ready_roles.discard(st.hardware_id)

    def _watch_controller(self, msg: DiagnosticArray) -> None:
        """During the run: the controller's blow-up verdict (its NaN/inf command is refused
        like any non-finite input) stops the run as diverged, where ``simulate`` stops."""
        if self.finished:
            return
        for st in msg.status:
            if st.hardware_id != "controller":
                continue
            v = M.values_of(st)
            if "blown_up_at" not in v:
                continue
            try:
                if self.lockstep:
                    k = int(v.get("blown_up_step", -1))
                    if k == self.k:
                        self._finish(diverged_at=k * self.dt)
                else:
                    self._finish(diverged_at=float(v["blown_up_at"]))
            except ValueError:
                self.get_logger().warning(f"/diagnostics: bad controller blow-up report {v}")
            return

    def missing(self) -> list[str]:
        miss = self.readers_missing(self.state_pub, ["controller"])
        miss += self.readers_missing(self.clock_pub, ["fault_injector"] if self.lockstep else [])
        if not self.lockstep:
            miss += self.readers_missing(self.inputs_pub, ["controller"])
        for i, s in enumerate(self.out_subs):
            if s.get_publisher_count() < 1:
                miss.append(f"publisher of {actuator_topic(i + 1)}")
        if self.lockstep:
            for s, topic in ((self.cmd_sub, TOPIC_COMMAND), (self.est_sub, TOPIC_ESTIMATES)):
                if s.get_publisher_count() < 1:
                    miss.append(f"publisher of {topic}")
        return miss

    def on_waiting(self) -> None:
        if self.started:
            return
        not_ready = [r for r in self.expected_roles() if r not in self._ready_roles]
        if self.state == "ready" and not not_ready:
            self._start_run()
            return
        waited = time.monotonic() - self._created
        if not_ready and self.state == "ready":
            self.set_state("ready", OK, "waiting for nodes: " + ", ".join(not_ready))
        if waited > self.startup_timeout:
            what = (self.detail if self.state == "waiting" else
                    "nodes not ready: " + ", ".join(not_ready))
            self.set_state("failed", ERROR, f"start barrier timed out after {waited:.1f} s: "
                           + what.replace("waiting for ", ""))
            self.get_logger().error(self.detail)
            self.done.set_result(EXIT_STARTUP_TIMEOUT)

    def _start_run(self) -> None:
        """The start barrier is passed: the plant publishes the run's t = 0 (sim time 0 in
        lockstep, the wall time ``start_lead`` from now in realtime) and starts its loop
        (``start_lockstep`` / ``start_realtime``)."""
        self.started = True
        self.epoch_ns = 0 if self.lockstep else time.time_ns() + int(self.start_lead * 1e9)
        start = ClockMsg()
        M.set_time(start.clock, self.epoch_ns)
        self.start_pub.publish(start)
        self.set_state("running", OK, "run started")
        self._t0_wall = time.perf_counter()
        self.on_start()

    def _on_start_msg(self, msg) -> None:   # the plant publishes the start; it never waits for it
        pass

    def start_lockstep(self) -> None:
        self._publish_step()
        if self.real_time_factor > 0:
            self._make_pace_timer()

    def start_realtime(self) -> None:
        self._rt_timer = self.create_timer(self.dt, self._rt_tick, clock=self._wall)

    # ------------------------------------------------------------------ lockstep
    def _publish_step(self) -> None:
        ns = self.sample_ns = self.step_ns(self.k)
        self.clock_pub.publish(R.encode_clock(ns))    # bytes: no message object to serialize
        self.state_pub.publish(self._state_msg.encode(ns, self.x))
        self._n_missing = self.m + 2
        have = self._have
        for i in range(len(have)):
            have[i] = False

    def _lockstep_output_cb(self, i: int):
        """Actuator i's output of step k: one of the inputs the step waits for."""
        check = self._out_checks[i]
        topic = check.topic
        reject = self.rejects.reject
        decode = check.decode

        def cb(data: bytes) -> None:
            if self.finished:
                return
            # the input check inlined (StackNode.accept's, which counts a refusal)
            try:
                ns, vals = decode(data)
            except R.RejectedInput:
                ns = None
            if ns is None or int(round(ns / self.dt_ns)) != self.k:
                got = self.accept(check, topic, data, expected_step=self.k)
                if got is None:
                    return
                ns, vals = got
            if self._have[i]:
                return reject(topic, R.RejectedInput(
                    "duplicate", f"second sample for step {self.k}"))
            self._have[i] = True
            self.u[i] = vals[0]
            self._arrived()
        return cb

    def _realtime_output_cb(self, i: int):
        """Actuator i's newest output, applied from the moment it arrived (at the next tick,
        piecewise)."""
        check = self._out_checks[i]
        topic = check.topic

        def cb(data: bytes) -> None:
            got = self.accept(check, topic, data, newest_ns=self._newest[i])
            if got is None:
                return
            ns, vals = got
            self._newest[i] = ns
            self._arrivals.append((self.run_ns() * 1e-9, i, vals[0],
                                   (ns - self.stamp_offset) * 1e-9))
            self._got[i] = True
            self._rx_ns[i] = time.monotonic_ns()
        return cb

    def _checked(self, check, slot: int, data: bytes):
        """Lockstep command/estimates of step k (watched for divergence, as simulate's bounded
        check): validated like every input (finite, names, step), duplicates refused."""
        if self.finished:
            return None
        try:
            ns, vals = R.decode_checked(check, data, expected_step=self.k, dt_ns=self.dt_ns)
            if self._have[slot]:
                raise R.RejectedInput("duplicate", f"second sample for step {self.k}")
        except R.RejectedInput as exc:
            self.rejects.reject(check.topic, exc)
            return None
        self._have[slot] = True
        return vals

    def _on_command(self, data: bytes) -> None:
        vals = self._checked(self._cmd_check, self.m, data)
        if vals is not None:
            self._uc = vals
            self._arrived()

    def _on_estimates(self, data: bytes) -> None:
        vals = self._checked(self._est_check, self.m + 1, data)
        if vals is not None:
            self._est = vals
            self._arrived()

    def _arrived(self) -> None:
        self._n_missing -= 1
        if self._n_missing:
            return
        k = self.k
        t = k * self.dt
        if not (_bounded(self.x) and _bounded(self._uc) and _bounded(self._est)):
            return self._finish(diverged_at=t)
        if k >= self.steps:
            return self._finish()
        try:
            self.x = self.plant.step(t, self.x, self.u, self.dt, self.substeps)
        except (OverflowError, ZeroDivisionError, ValueError):
            return self._finish(diverged_at=t)
        self.k = k + 1
        if not all(map(math.isfinite, self.x)):
            # the controller would refuse this state (nonfinite): simulate stops here too
            self._publish_step()
            return self._finish(diverged_at=self.k * self.dt)
        if self.real_time_factor > 0:
            self._pending_advance = True
        else:
            self._publish_step()

    def _make_pace_timer(self) -> None:
        if self._pace_timer is not None:
            self.destroy_timer(self._pace_timer)
            self._pace_timer = None
        if self.real_time_factor > 0:
            self._pace_timer = self.create_timer(self.dt / self.real_time_factor, self._pace_tick,
                                                 clock=self._wall)

    def _pace_tick(self) -> None:
        if self._pending_advance and not self.finished:
            self._pending_advance = False
            self._publish_step()

    def _finish(self, diverged_at=None) -> None:
        self.finished = True
        self.diverged_at = diverged_at
        for tm in (self._pace_timer, self._rt_timer):
            if tm is not None:
                tm.cancel()
        if diverged_at is not None:
            self.set_state("finished", WARN, f"DIVERGED at t = {diverged_at:.6g} s (step {self.k})")
        else:
            self.set_state("finished", OK, f"run complete: {self.k} steps")
        # repeated so a late listener (launcher, recorder) cannot miss it
        self._finish_timer = self.create_timer(0.5, self.publish_diagnostics, clock=self._wall)

    def apply_parameter(self, name, value) -> None:
        super().apply_parameter(name, value)
        if name == "real_time_factor":
            self.real_time_factor = value
            if self.started and self.lockstep and not self.finished:
                self._make_pace_timer()
                if value == 0 and self._pending_advance:
                    self._pending_advance = False
                    self._publish_step()
        elif name == "stale_periods":
            self.stale_periods = value
        elif name == "input_timeout":
            self.input_timeout = value

    # ------------------------------------------------------------------ realtime
    def _rt_tick(self) -> None:
        """Realtime: the plant (the physical system and its driver) samples its state at the
        fixed rate. Between two ticks it integrates in continuous time, each actuator output
        applied from the moment it arrived (core ``StrictFeedbackPlant.advance``)."""
        tick = self.begin_tick()
        if tick is None:
            return
        now, mono = tick
        t = now * 1e-9
        self._check_inputs(mono)
        arrivals, self._arrivals = self._arrivals, []
        if self._t_prev_ns is not None:
            changes = sorted((ta, i, u) for ta, i, u, _ts in arrivals)
            try:
                self.x, self.u = self.plant.advance(self._t_prev_ns * 1e-9, t, self.x, self.u,
                                                    changes, self.dt / self.substeps)
            except (OverflowError, ZeroDivisionError, ValueError):
                return self._finish(diverged_at=t)
        else:
            for _ta, i, u, _ts in arrivals:
                self.u[i] = u
        for ta, i, _u, ts in arrivals:
            self._in_force[2 * i:2 * i + 2] = (ts, ta)
        self._t_prev_ns = now
        stamp = now + self.stamp_offset
        self.clock_pub.publish(R.encode_clock(stamp))
        self.state_pub.publish(self._state_msg.encode(stamp, self.x))
        # which sample each output in force answers and when it came: the loop delays
        self.inputs_pub.publish(self._inputs_msg.encode(stamp, self._in_force))
        self.k += 1
        if not _bounded(self.x):
            return self._finish(diverged_at=t)
        if t >= self.duration:
            self._finish()

    def _check_inputs(self, mono: int) -> None:
        stale_ns = self.stale_periods * self.dt_ns
        worst = None
        for i in range(self.m):
            rx = self._rx_ns[i]
            age = None if rx is None else mono - rx
            stale = rx is None or age > stale_ns
            if stale and not self._stale[i]:
                self.stale_events += 1
            self._stale[i] = stale
            if stale:
                what = (f"no {actuator_topic(i + 1)} yet" if rx is None else
                        f"{actuator_topic(i + 1)} stale ({age * 1e-6:.1f} ms old)")
                late = (age if age is not None else (mono - self._created * 1e9)) * 1e-9
                lvl = ERROR if late > self.input_timeout else WARN
                if worst is None or lvl > worst[0]:
                    worst = (lvl, what)
        if worst is None:
            if self.level != OK and self.state == "running":
                self.set_state("running", OK, "inputs fresh")
        elif self.state == "running" and (worst[0], worst[1].split(" (")[0]) != (
                self.level, self.detail.split(" (")[0]):
            self.set_state("running", worst[0], worst[1] + "; holding the last output")

    def extra_values(self) -> dict:
        v = {"step": self.k, "steps": self.steps}
        if self.lockstep:
            t, rate = self.k * self.dt, {}
            if self._t0_wall is not None:
                el = time.perf_counter() - self._t0_wall
                rate["steps_per_s"] = f"{self.k / el:.0f}" if el > 0 else "0"
        else:
            t = (self._t_prev_ns or 0) * 1e-9
            rate = dict(ticks=self.ticks, missed_periods=self.missed,
                        max_period_error_ms=f"{self.max_period_error * 1e3:.3f}",
                        stale_events=self.stale_events)
        if self.started:               # the sample time reached (run time [s])
            v["t"] = repr(t)
        if self.finished:
            v["last_step"] = self.k
            v["diverged_at"] = "none" if self.diverged_at is None else repr(self.diverged_at)
        v.update(rate)
        return v


def main(args=None):
    sys.exit(run_node(PlantNode, args))


if __name__ == "__main__":
    main()
