"""controller_node: reference, adaptive control law (27) and update laws (28).

For each sample of /plant/state (lockstep: sample k at t_k = k dt; realtime: each tick of its
wall timer, with the newest state) it evaluates the core's ``AdaptiveController`` with the
reference r(t) and publishes /controller/command, /controller/estimates, /reference and
/controller/tracking_error, all stamped with the sample.

The state arrives through the link ``plant_to_controller`` (inputs.DrivenInput): the faults the
injector puts on it (drop, delay, outage) apply there, and so does the stale-input policy of the
scenario's ``communication`` section: a fresh state is used and adapted on; a held one (older
than ``stale_after``) still drives the law, adaptation frozen; past ``stale_after + hold_for``
the controller commands ``safe_command`` (core ``links.controller_response``).
"""
from __future__ import annotations

import math
import sys
import time

from sensor_msgs.msg import JointState

from hyst_adaptive import record as R
from hyst_adaptive.core.controller import AdaptiveController, ControlSample
from hyst_adaptive.core.delay import DelayCompensation
from hyst_adaptive.core.links import controller_response
from hyst_adaptive.core.reference import Reference
from hyst_adaptive.stack import messages as M
from hyst_adaptive.stack.base import ERROR, StackNode, run_node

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
        names = R.signal_names(sc.n, sc.m, sc.p)
        self._cmd = R.JointStateEncoder(names[R.TOPIC_COMMAND])
        self._est = R.JointStateEncoder(names[R.TOPIC_ESTIMATES])
        self._ref = R.JointStateEncoder(names[R.TOPIC_REFERENCE])
        self._z = R.JointStateEncoder(names[R.TOPIC_TRACKING_ERROR])
        self._act = R.JointStateEncoder(R.adaptation_names())
        qos = self.step_qos
        self.cmd_pub = self.create_publisher(JointState, R.TOPIC_COMMAND, qos)
        self.est_pub = self.create_publisher(JointState, R.TOPIC_ESTIMATES, qos)
        self.ref_pub = self.create_publisher(JointState, R.TOPIC_REFERENCE, qos)
        self.z_pub = self.create_publisher(JointState, R.TOPIC_TRACKING_ERROR, qos)
        self.act_pub = self.create_publisher(JointState, R.TOPIC_ADAPTATION, qos)
        self.state_in = self.drive("plant_to_controller", sc.plant.x0, self._on_sample)
        self.blown_up_at = None         # sample time where the law's output was not finite
        self.blown_up_step = None
        # realtime: the loop delay the plant reports (/plant/inputs) drives the delay-aware law
        # (core/delay.py); lockstep has no loop delay, and the plain law equals simulate
        self.comp = None
        self._layer_logged = -math.inf
        if not self.lockstep:
            self.comp = DelayCompensation(sc, self.ctrl, self.ref, on_layer=self._on_layer)
            self._inputs_check = R.InputCheck(R.TOPIC_PLANT_INPUTS, R.plant_input_names(sc.m))
            self.inputs_sub = self.create_subscription(
                JointState, R.TOPIC_PLANT_INPUTS, self._on_plant_inputs, M.LATEST_QOS, raw=True)

    @property
    def samples(self) -> int:
        return self.state_in.samples

    def missing(self) -> list[str]:
        miss = []
        # the actuators (+ the plant in lockstep: it waits for the command and the estimates)
        plant = ["plant"] if self.lockstep else []
        miss += self.readers_missing(self.cmd_pub, [f"actuator_{i}/actuator"
                                                    for i in range(1, self.m + 1)] + plant)
        miss += self.readers_missing(self.est_pub, plant)
        for pub in (self.ref_pub, self.z_pub, self.act_pub):
            miss += self.readers_missing(pub)
        return self.state_in.missing() + miss

    def _on_sample(self, ns: int, t: float, h: float, x, state: str) -> None:
        safe = self.state_in.comm.safe_command
        z = r = None
        est = self.ctrl.estimates()         # the values the law uses at this sample (t_k)
        try:
            if self.comp is None:
                r = self.ref(t)
                s, uc = controller_response(self.ctrl, x, state, r, h, safe)
                z = s.z
            else:
                s, uc, r, z = self.comp.response(x, t, h, state, safe)
        except (OverflowError, ZeroDivisionError, ValueError):
            s = self._blown_up(t)
            uc, z, r = s.uc, s.z, r if r is not None else self.ref(t)
        else:
            if not (_finite(uc) and _finite(self.ctrl.estimates())):
                self._report_blow_up(t)     # overflowed to inf/NaN without raising
        self.cmd_pub.publish(self._cmd.encode(ns, uc))    # first: the loop waits for it
        # the update laws' activity at t_k (before the estimates: the lockstep recorder
        # finishes on the last sample's estimates)
        self.act_pub.publish(self._act.encode(ns, [1.0 if f else 0.0
                                                   for f in self.ctrl.activity]))
        self.est_pub.publish(self._est.encode(ns, est))
        self.ref_pub.publish(self._ref.encode(ns, r))
        self.z_pub.publish(self._z.encode(ns, z))
        if self.blown_up_at is not None and not self.lockstep and not self.finished:
            self.finish_run(f"the control law blew up at t = {self.blown_up_at:.6g} s")

    def _on_plant_inputs(self, data: bytes) -> None:
        """When each actuator's output reached the plant: the loop delay of its sample."""
        try:
            ns, v = self._inputs_check.decode(data)
        except R.RejectedInput as exc:
            self.rejects.reject(R.TOPIC_PLANT_INPUTS, exc)
            return
        loop = self.comp.loop
        for i in range(self.m):
            loop.observe(i, v[2 * i], v[2 * i + 1])
        loop.tick((ns - self.stamp_offset) * 1e-9)

    def _on_layer(self, epsilon: float, delay: float) -> None:
        # at most one line a second: rclpy finds a log call's caller through inspect (8 % of
        # the controller's CPU in a loaded 1 kHz run), and such a loop moves the layer often
        now = time.monotonic()
        if now - self._layer_logged < 1.0:
            return
        self._layer_logged = now
        self.get_logger().info(f"loop delay {delay * 1e3:.2f} ms: boundary layer epsilon = "
                               f"{epsilon:g} (controller.delay.widen_layer)")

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
            self.blown_up_step = self.samples - 1 if self.lockstep else None
            self.set_state(self.state, ERROR, f"control law blew up at t = {t:.6g} s")

    def report_link(self, level: int, detail: str) -> None:
        if self.blown_up_at is None:
            super().report_link(level, detail)

    def extra_values(self) -> dict:
        v = {"samples": self.samples}
        if self.comp is not None:
            v.update(loop_delay_ms=f"{self.comp.loop.delay * 1e3:.3f}",
                     epsilon=repr(self.comp.epsilon0 * self.comp.factor),
                     predictor_gain=f"{self.comp.predictor.gain:.4g}",
                     late_ticks=self.comp.loop.late_ticks,
                     frozen_late=self.comp.frozen_late)
        if self.blown_up_at is not None:
            v["blown_up_at"] = repr(self.blown_up_at)
            if self.blown_up_step is not None:
                v["blown_up_step"] = self.blown_up_step
        return v


def main(args=None):
    sys.exit(run_node(ControllerNode, args))


if __name__ == "__main__":
    main()
