"""actuator_node: one hysteretic actuator (eq. 2) with its failure map (eq. 4).

Run one process per actuator, each in its own namespace with its ``index``:
``ros2 run hyst_adaptive actuator_node --ros-args -r __ns:=/actuator_2 -p index:=2 ...``
(in a stack namespace: ``-r __ns:=/rig1/actuator_2``; its topics are the stack's, one level up).
For each sample of its element u_ci of /controller/command it moves the core's
``HystereticActuator`` and publishes /actuator_<i>/output (u, v); its health goes to
/diagnostics.

The command arrives through the link ``controller_to_actuator_<i>`` (inputs.DrivenInput): the
injector's link faults apply there, and so does the stale-input policy (``communication``): a
stale command is held; past ``stale_after + hold_for`` the actuator moves to its element of
``safe_command``.

Faults come only from the fault injector's plan (/faults/plan, core ``FaultPlan``): at each
sample the entry in force for this actuator (lockstep: at sample k, the first t_k >= t_f as in
``simulate``, since a sample is handled only once the plan's release horizon covers it;
realtime: at run time t) sets the failure map.
"""
from __future__ import annotations

import re
import sys

from sensor_msgs.msg import JointState

from hyst_adaptive import record as R
from hyst_adaptive.core.actuator import HystereticActuator
from hyst_adaptive.core.config import ConfigError
from hyst_adaptive.core.faultplan import FaultPlan
from hyst_adaptive.core.links import actuator_input
from hyst_adaptive.stack.base import ERROR, OK, WARN, StackNode, run_node
from hyst_adaptive.stack.params import declare

__all__ = ["ActuatorNode", "main"]

#: the last token of an actuator's own namespace
_OWN_NAMESPACE = re.compile(r"^actuator_[1-9][0-9]*$")


class ActuatorNode(StackNode):

    def __init__(self, index: int | None = None, **kw):
        if index is not None and kw.get("namespace") is None:
            kw["namespace"] = R.actuator_namespace(index)
        super().__init__("actuator", **kw)
        sc = self.scenario
        self.m = sc.m
        self.index = declare(
            self, "index", int(index or 1), f"Which actuator this is (1..m = 1..{sc.m}); its "
            "topic is /actuator_<index>/output.", read_only=True, lo=1, hi=max(sc.m, 1))
        if not 1 <= self.index <= sc.m:
            raise ConfigError(f"parameter index: {self.index} is not an actuator of the scenario "
                              f"(1..{sc.m})")
        self.role = f"actuator_{self.index}"
        ns, want = self.get_namespace(), R.in_namespace(self.stack_namespace,
                                                        R.actuator_namespace(self.index))
        if ns not in (self.stack_namespace, want):
            self.get_logger().warning(f"namespace {ns}: expected {want}")
        self.actuator = HystereticActuator(sc.actuators[self.index - 1], self.index)
        self.plan = FaultPlan(sc.m, self.dt)
        self._applied = None               # (fault, step) of the plan entry in force
        self._applied_t = None             # sample/run time it took effect
        self.out_pub = self.create_publisher(JointState, R.actuator_topic(self.index),
                                             self.step_qos)
        self._out = R.JointStateEncoder(("u", "v"))
        col = self.index - 1
        self.cmd_in = self.drive(f"controller_to_actuator_{self.index}",
                                 (self.actuator.hysteresis.uc,), self._on_sample,
                                 select=lambda uc: (uc[col],))
        self._safe = self.cmd_in.comm.safe_command[col]

    def _stack_namespace(self) -> str:
        """The namespace above this node's ``actuator_<i>`` (``/rig1`` for ``/rig1/actuator_2``):
        the stack's, which its command and output topics are named under."""
        ns = self.get_namespace()
        head, _, last = ns.rpartition("/")
        return (head or "/") if _OWN_NAMESPACE.match(last) else ns

    @property
    def samples(self) -> int:
        return self.cmd_in.samples

    @property
    def horizon(self) -> int:
        """The plan's lockstep release horizon (the last sample released)."""
        return self.cmd_in.horizon

    def missing(self) -> list[str]:
        return self.cmd_in.missing() + self.readers_missing(self.out_pub, ["plant"])

    def on_plan(self, plan: FaultPlan) -> None:
        self.plan = plan

    def _on_sample(self, ns: int, t: float, h: float, value, state: str) -> None:
        e = (self.plan.active(self.index, step=self.step_of(ns)) if self.lockstep
             else self.plan.active(self.index, time=t))
        applied = None if e is None else (e.fault, e.step)   # a repair scheduled later
        if applied != self._applied:                          # does not change the failure
            self.actuator.set_fault(None if e is None else e.fault)
            self._applied, self._applied_t = applied, t
            self._report_health(t)
        (uc,) = value
        u, v = self.actuator.step(actuator_input(uc, state, self._safe))   # validated: finite
        self.out_pub.publish(self._out.encode(ns, (u, v)))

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

    def report_link(self, level: int, detail: str) -> None:
        if self.actuator.failure.fault is None:   # a failed actuator reports its failure
            super().report_link(level, detail)

    def extra_values(self) -> dict:
        f = self.actuator.failure
        v = {"health": f.health, "rho": repr(f.rho), "u_stuck": repr(f.u_stuck),
             "samples": self.samples}
        if self._applied_t is not None:
            v["applied_time"] = repr(self._applied_t)
        if f.fault is not None:
            v.update(fault_time=repr(f.fault.time), fault_source=f.fault.source)
        return v


def main(args=None):
    sys.exit(run_node(ActuatorNode, args))


if __name__ == "__main__":
    main()
