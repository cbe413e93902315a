"""controller_node: reference, adaptive control law (27) and update laws (28).

Lockstep: on /plant/state of sample k it evaluates the core's ``AdaptiveController`` at
t_k = k dt with the reference r_k and publishes /controller/command, /controller/estimates,
/reference and /controller/tracking_error, all stamped t_k.

Realtime: a wall timer at 1/dt uses the newest state.

In both modes the state arrives through the link ``plant_to_controller`` (links.LinkReceiver):
the faults the injector puts on it (drop, delay, outage) apply there, and so does the stale-input
policy of the scenario's ``communication`` section: a fresh state is used and adapted on; a held
one (older than ``stale_after``) still drives the law, adaptation frozen; past ``stale_after +
hold_for`` the controller commands ``safe_command``. Changes of link state go to /links/events.
"""
from __future__ import annotations

import math
import sys

from sensor_msgs.msg import JointState

from ..controller import AdaptiveController, ControlSample
from ..links import controller_response
from ..recording import (TOPIC_COMMAND, TOPIC_ESTIMATES, TOPIC_REFERENCE, TOPIC_STATE,
                         TOPIC_TRACKING_ERROR, signal_names)
from ..reference import Reference
from . import messages as M
from .base import ERROR, OK, WARN, StackNode, run_node
from .link_io import LinkPort

__all__ = ["ControllerNode", "main"]


def _finite(values) -> bool:
    return all(map(math.isfinite, values))


class ControllerNode(StackNode):
    role = "controller"

    def __init__(self, **kw):
        super().__init__("controller", **kw)
        sc = self.scenario
        self.ctrl = AdaptiveController(sc)
        self.ref = Reference(sc.reference_expr, sc.n)
        self.m = sc.m
        names = signal_names(sc.n, sc.m, sc.p)
        self._cmd = M.VectorMsg(names[TOPIC_COMMAND])
        self._est = M.VectorMsg(names[TOPIC_ESTIMATES])
        self._ref = M.VectorMsg(names[TOPIC_REFERENCE])
        self._z = M.VectorMsg(names[TOPIC_TRACKING_ERROR])
        self.cmd_pub = self.create_publisher(JointState, TOPIC_COMMAND, M.step_qos(self.lockstep))
        self.est_pub = self.create_publisher(JointState, TOPIC_ESTIMATES, M.step_qos(self.lockstep))
        self.ref_pub = self.create_publisher(JointState, TOPIC_REFERENCE, M.step_qos(self.lockstep))
        self.z_pub = self.create_publisher(JointState, TOPIC_TRACKING_ERROR,
                                           M.step_qos(self.lockstep))
        self.future_ns = M.declare_future_limit(self)
        self.rejects = M.RejectCounter(self)
        self._state_check = M.InputCheck(TOPIC_STATE, names[TOPIC_STATE])
        self.state_sub = self.create_subscription(
            JointState, TOPIC_STATE, self._on_state_lockstep if self.lockstep else self._on_state,
            M.step_qos(self.lockstep) if self.lockstep else M.LATEST_QOS, raw=True)
        self.port = LinkPort(self, "plant_to_controller", sc.plant.x0)
        self._pending = None            # lockstep: a state beyond the plan's horizon
        self.samples = 0
        self.blown_up_at = None         # sample time where the law's output was not finite
        self.blown_up_step = None
        # realtime
        self._x_stamp = None            # newest accepted state (the stamp check)
        self._last_t = None

    def missing(self) -> list[str]:
        miss = []
        if self.state_sub.get_publisher_count() < 1:
            miss.append(f"publisher of {TOPIC_STATE}")
        need = self.m + (1 if self.lockstep else 0)        # the actuators (+ the plant)
        if self.cmd_pub.get_subscription_count() < need:
            miss.append(f"{need} subscribers of {TOPIC_COMMAND}")
        if self.lockstep and self.est_pub.get_subscription_count() < 1:
            miss.append(f"subscriber of {TOPIC_ESTIMATES}")
        return miss + self.port.missing()

    def on_plan(self) -> None:
        if self._pending is not None and self.step_of(self._pending[0]) <= self.port.horizon:
            pending, self._pending = self._pending, None
            self._handle_lockstep(*pending)

    def _publish(self, ns: int, r, s, uc=None) -> None:
        self.cmd_pub.publish(self._cmd.fill(ns, s.uc if uc is None else uc))
        self.est_pub.publish(self._est.fill(ns, self.ctrl.estimates()))
        self.ref_pub.publish(self._ref.fill(ns, r))
        self.z_pub.publish(self._z.fill(ns, s.z))
        self.samples += 1

    # ------------------------------------------------------------------ lockstep
    def _on_state_lockstep(self, data: bytes) -> None:
        # the chain is strict: state k+1 comes only after the answer to state k
        got = self.accept(self._state_check, TOPIC_STATE, data, expected_step=self.samples)
        if got is None:
            return
        ns, x = got
        if self.step_of(ns) > self.port.horizon:
            self._pending = (ns, x)         # a link fault may still land here: wait for the plan
            return
        self._handle_lockstep(ns, x)

    def _handle_lockstep(self, ns: int, x) -> None:
        k = self.step_of(ns)
        t = k * self.dt                     # t_k exactly as simulate computes it
        r = self.ref(t)
        xv, state, _age = self.port.sample(ns, x)
        try:
            s, uc = controller_response(self.ctrl, xv, state, r, self.dt,
                                        self.port.comm.safe_command)
        except (OverflowError, ZeroDivisionError, ValueError):
            s = self._blown_up(t)
            uc = s.uc
        else:
            if not (_finite(uc) and _finite(self.ctrl.estimates())):
                self._report_blow_up(t)     # overflowed to inf/NaN without raising
        self._publish(ns, r, s, uc)

    def _blown_up(self, t: float) -> ControlSample:
        """The law itself overflowed at this sample: publish NaN (recorded, refused by the
        receivers) and report the blow-up, on which the plant stops the run as diverged,
        exactly as ``simulate`` records it."""
        nan = math.nan
        self._report_blow_up(t)
        return ControlSample(uc=[nan] * self.m, z=[nan] * self.scenario.n, alpha=nan,
                             omega=[], tau=[], beta=nan, h_n=nan)

    def _report_blow_up(self, t: float) -> None:
        """The law's output is not finite at t: the receivers refuse a NaN/inf command (rogue
        input rule), so the verdict goes on /diagnostics (``blown_up_step``/``blown_up_at``),
        where the plant stops the run as diverged, as ``simulate`` does at this sample."""
        if self.blown_up_at is None:
            self.blown_up_at = t
            self.blown_up_step = self.samples if self.lockstep else None
            self.set_state(self.state, ERROR, f"control law blew up at t = {t:.6g} s")

    # ------------------------------------------------------------------ realtime
    def _on_state(self, data: bytes) -> None:
        got = self.accept(self._state_check, TOPIC_STATE, data, newest_ns=self._x_stamp)
        if got is None:
            return
        ns, x = got
        self._x_stamp = ns
        self.port.rx.offer(ns, x, self.run_ns())

    def _tick(self) -> None:
        tick = self.begin_tick()
        if tick is None:
            return
        now, _mono = tick
        t = now * 1e-9
        xv, state, _age = self.port.poll(now)
        h = self.dt if self._last_t is None else min(t - self._last_t, 10 * self.dt)
        r = self.ref(t)
        try:
            s, uc = controller_response(self.ctrl, xv, state, r, h, self.port.comm.safe_command)
        except (OverflowError, ZeroDivisionError, ValueError):
            self._publish(now, r, self._blown_up(t))
            self.finished = True
            self._timer.cancel()
            return
        self._publish(now, r, s, uc)
        self._last_t = t
        if t >= self.duration:
            self.finished = True
            self._timer.cancel()
            self.set_state("finished", self.level, self.detail)

    def _report(self, level: int, detail: str) -> None:
        if level != self.level or detail.split(" (")[0] != self.detail.split(" (")[0]:
            self.set_state("running", level, detail)

    def report_link(self, level: int, detail: str) -> None:
        if self.blown_up_at is None:
            self._report(level, detail)

    def apply_parameter(self, name, value) -> None:
        super().apply_parameter(name, value)
        if name == "future_limit":
            self.future_ns = int(round(value * 1e9))

    def extra_values(self) -> dict:
        v = {"samples": self.samples}
        if self.blown_up_at is not None:
            v["blown_up_at"] = repr(self.blown_up_at)
            if self.blown_up_step is not None:
                v["blown_up_step"] = self.blown_up_step
        if not self.lockstep:
            v.update(ticks=self.ticks, missed_periods=self.missed)
        v.update(self.port.values())
        v.update(self.rejects.values())
        return v


def main(args=None):
    sys.exit(run_node(ControllerNode, args))


if __name__ == "__main__":
    main()
