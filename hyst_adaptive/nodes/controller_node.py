"""controller_node: reference, adaptive control law (27) and update laws (28).

Lockstep: on /plant/state of sample k it evaluates the core's ``AdaptiveController.step`` at
t_k = k dt with the reference r_k and publishes /controller/command, /controller/estimates,
/reference and /controller/tracking_error, all stamped t_k.

Realtime: a wall timer at 1/dt uses the newest state. A state older than ``stale_periods``
periods is reported and adaptation is frozen (the law still runs on it); after
``input_timeout`` seconds without a state it stops commanding and reports an ERROR.
"""
from __future__ import annotations

import math
import sys
import time

from sensor_msgs.msg import JointState

from ..controller import AdaptiveController, ControlSample
from ..recording import (TOPIC_COMMAND, TOPIC_ESTIMATES, TOPIC_REFERENCE, TOPIC_STATE,
                         TOPIC_TRACKING_ERROR, signal_names)
from ..reference import Reference
from . import messages as M
from .base import ERROR, OK, WARN, StackNode, run_node
from .params import declare

__all__ = ["ControllerNode", "main"]


def _finite(values) -> bool:
    return all(map(math.isfinite, values))


class ControllerNode(StackNode):
    role = "controller"

    def __init__(self, **kw):
        super().__init__("controller", **kw)
        sc = self.scenario
        self.stale_periods = declare(
            self, "stale_periods", 3, "Realtime: a state older than this many periods is stale "
            "(reported; adaptation frozen while stale).", lo=1, hi=100000)
        self.input_timeout = declare(
            self, "input_timeout", 0.1, "Realtime: seconds without a state before the controller "
            "stops commanding (ERROR on /diagnostics).", lo=0.0, hi=3600.0)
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
        self.samples = 0
        self.blown_up_at = None         # sample time where the law's output was not finite
        self.blown_up_step = None
        # realtime
        self._x = None
        self._x_rx = None
        self._x_stamp = None
        self._timer = None
        self._last_t = None
        self.ticks = 0
        self.missed = 0
        self.frozen = 0
        self.skipped = 0
        self.finished = False

    def missing(self) -> list[str]:
        miss = []
        if self.state_sub.get_publisher_count() < 1:
            miss.append(f"publisher of {TOPIC_STATE}")
        need = self.m + (1 if self.lockstep else 0)        # the actuators (+ the plant)
        if self.cmd_pub.get_subscription_count() < need:
            miss.append(f"{need} subscribers of {TOPIC_COMMAND}")
        if self.lockstep and self.est_pub.get_subscription_count() < 1:
            miss.append(f"subscriber of {TOPIC_ESTIMATES}")
        return miss

    def _publish(self, ns: int, r, s) -> None:
        self.cmd_pub.publish(self._cmd.fill(ns, s.uc))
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
        t = self.step_of(ns) * self.dt          # t_k exactly as simulate computes it
        r = self.ref(t)
        try:
            s = self.ctrl.step(list(x), r, self.dt)
        except (OverflowError, ZeroDivisionError, ValueError):
            s = self._blown_up(t)
        else:
            if not (_finite(s.uc) and _finite(self.ctrl.estimates())):
                self._report_blow_up(t)     # overflowed to inf/NaN without raising
        self._publish(ns, r, s)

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
        self._x = list(x)
        self._x_rx = time.monotonic_ns()

    def _tick(self) -> None:
        tick = self.begin_tick()
        if tick is None:
            return
        now, mono = tick
        t = now * 1e-9
        if self._x is None:
            self.skipped += 1
            lvl = ERROR if t > self.input_timeout else WARN
            self._report(lvl, f"no {TOPIC_STATE} yet: not commanding")
        else:
            age = mono - self._x_rx
            if age > self.input_timeout * 1e9:
                self.skipped += 1
                self._report(ERROR, f"{TOPIC_STATE} lost ({age * 1e-6:.0f} ms old): "
                             f"not commanding")
            else:
                stale = age > self.stale_periods * self.dt_ns
                h = self.dt if self._last_t is None else min(t - self._last_t, 10 * self.dt)
                r = self.ref(t)
                try:
                    s = self.ctrl.compute(self._x, r)
                except (OverflowError, ZeroDivisionError, ValueError):
                    self._publish(now, r, self._blown_up(t))
                    self.finished = True
                    self._timer.cancel()
                    return
                if stale:
                    self.frozen += 1
                    self._report(WARN, f"{TOPIC_STATE} stale ({age * 1e-6:.1f} ms old): "
                                 f"adaptation frozen")
                else:
                    self.ctrl.update(s, h)
                    self._report(OK, "running")
                self._publish(now, r, s)
        self._last_t = t
        if t >= self.duration:
            self.finished = True
            self._timer.cancel()
            self.set_state("finished", self.level, self.detail)

    def _report(self, level: int, detail: str) -> None:
        if level != self.level or detail.split(" (")[0] != self.detail.split(" (")[0]:
            self.set_state("running", level, detail)

    def apply_parameter(self, name, value) -> None:
        super().apply_parameter(name, value)
        if name in ("stale_periods", "input_timeout"):
            setattr(self, name, value)
        elif name == "future_limit":
            self.future_ns = int(round(value * 1e9))

    def extra_values(self) -> dict:
        v = {"samples": self.samples}
        if self.blown_up_at is not None:
            v["blown_up_at"] = repr(self.blown_up_at)
            if self.blown_up_step is not None:
                v["blown_up_step"] = self.blown_up_step
        if not self.lockstep:
            v.update(ticks=self.ticks, missed_periods=self.missed, frozen=self.frozen,
                     not_commanded=self.skipped)
        v.update(self.rejects.values())
        return v


def main(args=None):
    sys.exit(run_node(ControllerNode, args))


if __name__ == "__main__":
    main()
