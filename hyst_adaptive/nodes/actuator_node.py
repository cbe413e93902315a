"""actuator_node: one hysteretic actuator (eq. 2) with its failure map (eq. 4).

Run one process per actuator, each in its own namespace with its ``index``:
``ros2 run hyst_adaptive actuator_node --ros-args -r __ns:=/actuator_2 -p index:=2 ...``.
It takes its element u_ci of /controller/command, moves the core's ``HystereticActuator`` and
publishes /actuator_<i>/output (u, v); its health goes to /diagnostics.

The command arrives through the link ``controller_to_actuator_<i>`` (links.LinkReceiver, via
``link_io.LinkPort``): the injector's link faults apply there, and so does the stale-input policy
(``communication``): a stale command is held; past ``stale_after + hold_for`` the actuator moves
to its element of ``safe_command``. Link state changes go to /links/events.

Faults come only from the fault injector's /faults/plan. In lockstep the actuator handles the
command of sample k only once the plan's release horizon covers k, so a fault takes effect at
exactly the sample the injector assigned (the first t_k >= t_f, as in ``simulate``).
"""
from __future__ import annotations

import sys

from diagnostic_msgs.msg import DiagnosticArray
from sensor_msgs.msg import JointState

from ..actuator import HystereticActuator
from ..failure import FailureState, Fault
from ..links import actuator_input
from ..recording import TOPIC_COMMAND, actuator_topic, signal_names
from . import messages as M
from .base import ERROR, OK, WARN, StackNode, run_node
from .link_io import LinkPort
from .params import declare

__all__ = ["ActuatorNode", "main"]

_EPS = 1e-9


class ActuatorNode(StackNode):

    def __init__(self, index: int | None = None, **kw):
        if index is not None and kw.get("namespace") is None:
            kw["namespace"] = f"/actuator_{index}"
        super().__init__("actuator", **kw)
        sc = self.scenario
        self.m = sc.m
        self.index = declare(
            self, "index", int(index or 1), f"Which actuator this is (1..m = 1..{sc.m}); its "
            "topic is /actuator_<index>/output.", read_only=True, lo=1, hi=max(sc.m, 1))
        if not 1 <= self.index <= sc.m:
            from ..config import ConfigError
            raise ConfigError(f"parameter index: {self.index} is not an actuator of the scenario "
                              f"(1..{sc.m})")
        self.role = f"actuator_{self.index}"
        ns = self.get_namespace()
        if ns not in ("/", f"/actuator_{self.index}"):
            self.get_logger().warning(f"namespace {ns}: expected /actuator_{self.index}")
        self.future_ns = M.declare_future_limit(self)
        self.rejects = M.RejectCounter(self)
        self._cmd_check = M.InputCheck(TOPIC_COMMAND, signal_names(sc.n, sc.m, sc.p)[TOPIC_COMMAND])
        self._next_step = 0                # lockstep: the only command step accepted next
        self._uc_ns = None                 # realtime: stamp of the newest accepted command
        self.actuator = HystereticActuator(sc.actuators[self.index - 1], self.index)
        self._col = self.index - 1
        self.port = LinkPort(self, f"controller_to_actuator_{self.index}",
                             (self.actuator.hysteresis.uc,), plan_subscription=False)
        self._safe = self.port.comm.safe_command[self._col]
        self.out_pub = self.create_publisher(JointState, actuator_topic(self.index),
                                             M.step_qos(self.lockstep))
        self._out = M.VectorMsg(("u", "v"))
        self.cmd_sub = self.create_subscription(
            JointState, TOPIC_COMMAND, self._on_command_lockstep if self.lockstep
            else self._on_command, M.step_qos(self.lockstep) if self.lockstep else M.LATEST_QOS,
            raw=True)
        self.plan_sub = self.create_subscription(DiagnosticArray, M.TOPIC_PLAN, self._on_plan,
                                                 M.LATCHED_QOS)
        self._entries: list[dict] = []     # this actuator's plan entries
        self._applied = None               # the entry in force
        self._pending = None               # lockstep command waiting for the horizon
        self._applied_t = None             # sample/run time the entry in force took effect
        self.samples = 0

    def missing(self) -> list[str]:
        miss = []
        if self.cmd_sub.get_publisher_count() < 1:
            miss.append(f"publisher of {TOPIC_COMMAND}")
        if self.out_pub.get_subscription_count() < 1:
            miss.append(f"subscriber of {actuator_topic(self.index)}")
        return miss + self.port.missing()

    @property
    def horizon(self) -> int:
        """The plan's lockstep release horizon (the last sample released)."""
        return self.port.horizon

    # ------------------------------------------------------------------ faults
    def _on_plan(self, msg: DiagnosticArray) -> None:
        entries = self.port.on_plan(msg)    # the link's faults too: a release may use them
        self._entries = [e for e in entries if e["actuator"] == self.index]
        if self._pending is not None and self.step_of(self._pending[0]) <= self.horizon:
            pending, self._pending = self._pending, None
            self._handle(*pending)

    def _active(self, k: int | None, t: float):
        """The plan entry in force at sample k (lockstep) or run time t (realtime)."""
        act = None
        for e in self._entries:
            if k is not None:
                on = e["step"] <= k and (e["repaired_step"] is None or e["repaired_step"] > k)
            else:
                on = e["time"] <= t + _EPS and (e["repaired_time"] is None
                                               or e["repaired_time"] > t + _EPS)
            if on:
                act = e
        return act

    def _apply_faults(self, k: int | None, t: float) -> None:
        e = self._active(k, t)
        if e is self._applied or (e is not None and self._applied is not None
                                  and _same(e, self._applied)):
            return
        if self._applied is not None:         # test-rig repair: back to a healthy failure map
            self.actuator.failure = FailureState()
        if e is not None:
            self.actuator.fail(Fault(self.index, e["time"], e["rho"], e["u_stuck"], e["source"]))
        self._applied = e
        self._applied_t = t
        self._report_health(t)

    def _report_health(self, t: float) -> None:
        f = self.actuator.failure.fault
        if f is None:
            self.set_state(self.state, OK, f"normal (repaired at t = {t:g} s)")
        elif f.total:
            self.set_state(self.state, ERROR, f"stuck at {f.u_stuck:g} since t = {t:g} s "
                           f"({f.source})")
        else:
            self.set_state(self.state, WARN, f"partial loss rho = {f.rho:g} since t = {t:g} s "
                           f"({f.source})")

    # ------------------------------------------------------------------ lockstep
    def _on_command_lockstep(self, data: bytes) -> None:
        got = self.accept(self._cmd_check, TOPIC_COMMAND, data, expected_step=self._next_step)
        if got is None:
            return
        ns, uc = got
        self._next_step += 1
        if self.step_of(ns) > self.horizon:
            self._pending = (ns, uc)            # released by the next plan
            return
        self._handle(ns, uc)

    def _handle(self, ns: int, ucs) -> None:
        k = self.step_of(ns)
        self._apply_faults(k, k * self.dt)
        (uc,), state, _age = self.port.sample(ns, (ucs[self._col],))
        u, v = self.actuator.step(actuator_input(uc, state, self._safe))   # validated: finite
        self.out_pub.publish(self._out.fill(ns, (u, v)))
        self.samples += 1

    # ------------------------------------------------------------------ realtime
    def _on_command(self, data: bytes) -> None:
        got = self.accept(self._cmd_check, TOPIC_COMMAND, data, newest_ns=self._uc_ns)
        if got is None:
            return
        ns, uc = got
        self._uc_ns = ns
        self.port.rx.offer(ns, (uc[self._col],), self.run_ns())

    def _tick(self) -> None:
        tick = self.begin_tick()
        if tick is None:
            return
        now, _mono = tick
        t = now * 1e-9
        self._apply_faults(None, t)
        (uc,), state, _age = self.port.poll(now)
        u, v = self.actuator.step(actuator_input(uc, state, self._safe))  # validated: finite
        self.out_pub.publish(self._out.fill(now, (u, v)))
        self.samples += 1
        if t >= self.duration:
            self.finished = True
            self._timer.cancel()
            self.set_state("finished", self.level, self.detail)

    def _report(self, level: int, detail: str) -> None:
        if level != self.level or detail.split(" (")[0] != self.detail.split(" (")[0]:
            self.set_state(self.state, level, detail)

    def report_link(self, level: int, detail: str) -> None:
        if self.actuator.failure.fault is None:   # a failed actuator reports its failure
            self._report(level, detail)

    def apply_parameter(self, name, value) -> None:
        super().apply_parameter(name, value)
        if name == "future_limit":
            self.future_ns = int(round(value * 1e9))

    def extra_values(self) -> dict:
        f = self.actuator.failure
        v = {"health": f.health, "rho": repr(f.rho), "u_stuck": repr(f.u_stuck),
             "samples": self.samples, "horizon_step": self.horizon}
        if f.fault is not None:
            v.update(fault_time=repr(f.fault.time), fault_source=f.fault.source,
                     applied_time=repr(self._applied_t))
        if not self.lockstep:
            v.update(ticks=self.ticks, missed_periods=self.missed)
        v.update(self.port.values())
        v.update(self.rejects.values())
        return v


def _same(a: dict, b: dict) -> bool:
    keys = ("step", "kind", "rho", "u_stuck", "source", "repaired_step")
    return all(a.get(k) == b.get(k) for k in keys)


def main(args=None):
    sys.exit(run_node(ActuatorNode, args))


if __name__ == "__main__":
    main()
