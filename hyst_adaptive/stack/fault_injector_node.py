"""fault_injector_node: the single place where actuator faults enter the stack.

Faults come from the scenario's schedule and from runtime requests, both accepted into the core's
``FaultPlan`` (Remark 2: an actuator fails once; Assumption 1: at most m - 1 total failures;
activation at the first sample t_k >= t_f, as in ``simulate``).
The interface is plain ROS 2 parameters (rcl_interfaces services every node has):

* ``actuator_<i>.stuck`` (double): stuck value u_k of a total failure; NaN = not stuck.
* ``actuator_<i>.rho`` (double in [0, 1]): remaining effectiveness; 1 = normal; 0 <= rho < 1 is
  a failure (eq. 4). Setting 1.0 is a repair, refused unless ``allow_repair`` (test rig).
* ``actuator_<i>.at`` (double): time [s] at which the fault takes effect, set together with
  stuck/rho in one ``set_parameters_atomically`` call; -1 (or not given) = now.

``ros2 param set /fault_injector actuator_2.stuck 4.5`` injects at once; a refused request
returns ``successful: false`` with the reason and changes nothing. ``~/list_faults``
(std_srvs/Trigger) returns the health of every actuator as JSON. Accepted faults (and test-rig
repairs, kind ``repair``) are published on /faults/events (recording format) when they take
effect, and the plan (record/events.py codec) on /faults/plan, which the actuators follow.

Link faults (links.py) are parameters too, one group per link (``plant_to_controller``,
``controller_to_actuator_<i>``):

* ``<link>.drop`` (probability in [0, 1]; 1 = outage), ``<link>.delay`` (s added to every
  message that gets through), ``<link>.duration`` (s; -1 = to the end of the run) and
  ``<link>.at`` (start time [s]; -1 = now). Setting drop or delay requests a link fault from
  ``at`` (it takes over from a fault in force then); drop = 0 and delay = 0 clears the link now.

They join the scenario's ``communication.faults`` in the plan on /faults/plan, which the link's
receiver applies; their start and end go to /links/events.

Lockstep: the injector releases samples to the actuators in blocks (``fault_lead_steps``, the
plan's horizon); a fault requested for "now" takes effect at the first sample not yet released,
so it lands on one deterministic sample in every actuator and in the recording.
"""
from __future__ import annotations

import json
import math
import sys

from diagnostic_msgs.msg import DiagnosticArray
from rclpy.parameter import Parameter
from std_srvs.srv import Trigger

from hyst_adaptive import record as R
from hyst_adaptive.core.config import ConfigError
from hyst_adaptive.core.failure import Fault, FaultError, check_faults
from hyst_adaptive.core.faultplan import FaultPlan, PlanEntry, activation_step
from hyst_adaptive.core.links import (MAX_DELAY, LinkBook, LinkError, LinkFault, link_fault_event,
                                      link_names)
from hyst_adaptive.core.timebase import step_time, time_ns
from hyst_adaptive.stack import messages as M
from hyst_adaptive.stack.base import ERROR, OK, WARN, StackNode, run_node
from hyst_adaptive.stack.client import PAST_AT
from hyst_adaptive.stack.params import declare, ok, refuse

__all__ = ["FaultInjectorNode", "main"]

_EPS = 1e-9
_FIELDS = ("stuck", "rho", "at")
_LINK_FIELDS = ("drop", "delay", "duration", "at")


class FaultInjectorNode(StackNode):
    role = "fault_injector"

    def __init__(self, **kw):
        self._internal = True                  # declarations are not requests
        super().__init__("fault_injector", **kw)
        sc = self.scenario
        self.m = sc.m
        self.allow_repair = declare(
            self, "allow_repair", False, "Test rig only: allow setting actuator_<i>.rho back to "
            "1.0 to repair an actuator (the paper's actuators never recover, Remark 2).",
            read_only=True)
        self.lead = declare(
            self, "fault_lead_steps", 200, "Lockstep: samples released to the actuators ahead of "
            "the plant; a fault requested for 'now' takes effect at the first unreleased sample.",
            read_only=True, lo=2, hi=1_000_000)
        sched = {f.actuator: f for f in sc.faults}
        for i in range(1, self.m + 1):
            f = sched.get(i)
            declare(self, f"actuator_{i}.stuck", f.u_stuck if f is not None and f.total
                    else math.nan, f"Actuator {i} stuck at this value u_k (total failure, "
                    f"rho = 0, eq. 4); NaN = not stuck. Setting it injects the fault.")
            declare(self, f"actuator_{i}.rho", f.rho if f is not None else 1.0,
                    f"Actuator {i} effectiveness rho (eq. 4): 1 = normal, 0 <= rho < 1 = failure. "
                    f"Setting it injects a partial loss (1.0 = repair, test rig only).",
                    lo=0.0, hi=1.0)
            declare(self, f"actuator_{i}.at", f.time if f is not None else -1.0,
                    f"Time [s] at which actuator {i}'s fault takes effect; -1 = at once. Set it "
                    f"together with stuck or rho (set_parameters_atomically).",
                    lo=-1.0, hi=1e7)
        self.link_names = link_names(self.m)
        for name in self.link_names:
            declare(self, f"{name}.drop", 0.0, f"Link {name}: probability that a message is "
                    f"lost (1 = outage). Setting it requests a link fault.", lo=0.0, hi=1.0)
            declare(self, f"{name}.delay", 0.0, f"Link {name}: seconds added to every message "
                    f"that gets through. Setting it requests a link fault.", lo=0.0, hi=MAX_DELAY)
            declare(self, f"{name}.duration", -1.0, f"Link {name}: how long [s] the requested "
                    f"fault lasts; -1 = to the end of the run.", lo=-1.0, hi=1e7)
            declare(self, f"{name}.at", -1.0, f"Link {name}: when [s] the requested fault "
                    f"starts; -1 = now.", lo=-1.0, hi=1e7)
        self.links = LinkBook(self.m, sc.comm.faults)
        self._link_announced: set = set()
        self.link_events_pub = self.create_publisher(DiagnosticArray, R.TOPIC_LINK_EVENTS,
                                                     M.EVENTS_QOS)
        # the plan: lockstep entries take effect at their sample's time, realtime ones at t_f
        self.plan = FaultPlan(self.m, self.dt, grid=self.lockstep,
                              horizon=min(self.lead if self.lockstep else self.steps, self.steps))
        self.k_now = -1
        self.refused = 0
        self._announced: set[tuple[int, str]] = set()     # (entry index, "fault" | "repair")
        #: realtime: (entry index, "fault" | "repair") -> run time [s] of the fallback
        self._fallbacks: dict[tuple[int, str], float] = {}
        self._accepted_now: list[PlanEntry] = []
        self._repaired_now: list[int] = []
        self.events_pub = self.create_publisher(DiagnosticArray, R.TOPIC_FAULT_EVENTS,
                                                M.EVENTS_QOS)
        self.plan_pub = self.create_publisher(DiagnosticArray, R.TOPIC_PLAN, M.LATCHED_QOS)
        try:
            for f in self._schedule_from_parameters():
                self._accept(f, requested=f.time)
        except FaultError as exc:
            raise ConfigError(f"fault schedule: {exc}") from None
        self.follow_clock()                    # lockstep: on_clock at every sample
        if not self.lockstep:
            # realtime: the event carries the time the actuator really applied the fault (its
            # tick), reported on /diagnostics; a plan that reaches a starved actuator late must
            # not make the recording claim an earlier effect
            self.diag_sub = self.create_subscription(DiagnosticArray, R.TOPIC_DIAGNOSTICS,
                                                     self._on_diagnostics, M.DIAG_QOS)
        self.list_srv = self.create_service(Trigger, "~/list_faults", self._on_list)
        self.add_post_set_parameters_callback(self._after_set)
        self._internal = False
        self._publish_plan()

    @property
    def entries(self) -> list[PlanEntry]:
        return self.plan.entries

    @property
    def horizon(self) -> int:
        return self.plan.horizon

    # ------------------------------------------------------------------ schedule
    def _schedule_from_parameters(self) -> list[Fault]:
        out = []
        for i in range(1, self.m + 1):
            stuck = self.get_parameter(f"actuator_{i}.stuck").value
            rho = self.get_parameter(f"actuator_{i}.rho").value
            at = self.get_parameter(f"actuator_{i}.at").value
            if math.isnan(stuck) and rho == 1.0:
                continue
            t = max(at, 0.0)
            if not math.isnan(stuck):
                out.append(Fault(i, t, 0.0 if rho == 1.0 else rho, stuck, "schedule"))
            else:
                out.append(Fault(i, t, rho, 0.0, "schedule"))
        check_faults(out, self.m, field="fault schedule")
        return out

    # ------------------------------------------------------------------ time
    def now_s(self) -> float:
        """Lockstep: the first sample not yet released; realtime: the run time."""
        if self.lockstep:
            return step_time(self.horizon + 1, self.dt)
        return max(self.run_ns() * 1e-9, 0.0) if self.started else 0.0

    def _accept(self, fault: Fault, requested: float) -> PlanEntry:
        now = self.now_s() if fault.source == "service" else None
        e = self.plan.request(fault, now=now, requested=requested)
        self._arm_fallback(len(self.entries) - 1, "fault")
        return e

    def _run_over(self) -> bool:
        """Lockstep: the plant's /clock has reached the last sample (realtime: the run's end is
        the duration, checked against each request's time)."""
        return self.lockstep and self.k_now >= self.steps

    # ------------------------------------------------------------------ requests
    def _on_set_parameters(self, params):
        if self._internal:
            return ok()
        groups: dict[int, dict] = {}
        link_groups: dict[str, dict] = {}
        others = []
        for p in params:
            head, _, tail = p.name.partition(".")
            if head.startswith("actuator_") and tail in _FIELDS:
                groups.setdefault(int(head.split("_")[1]), {})[tail] = p.value
            elif head in self.link_names and tail in _LINK_FIELDS:
                link_groups.setdefault(head, {})[tail] = p.value
            else:
                others.append(p)
        result = super()._on_set_parameters(others)
        if not result.successful or not (groups or link_groups):
            return result
        if link_groups:
            result = self._link_request(link_groups)
            if not result.successful or not groups:
                return result
        try:
            plan = [self._request_of(i, g) for i, g in sorted(groups.items())]
            faults = [f for kind, f, _ in plan if kind == "fault"]
            if faults:
                self.plan.check(faults)
        except FaultError as exc:
            self.refused += 1
            self.get_logger().warning(f"refused: {exc}")
            return refuse(str(exc))
        for kind, f, requested in plan:
            if kind == "repair":
                self._repair(f)
            else:
                e = self._accept(f, requested)
                self._accepted_now.append(e)
                self.get_logger().info(f"accepted: {f.describe()} -> takes effect at step "
                                       f"{e.step} (t = {e.time:g} s)")
        self._publish_plan()
        return ok()

    def _request_of(self, i: int, g: dict):
        """One actuator's part of a request -> ("fault", Fault, requested) or ("repair", i, None)."""
        if not 1 <= i <= self.m:
            raise FaultError(f"actuator {i} does not exist (there are {self.m} actuators, "
                             f"numbered 1..{self.m})")
        if self._run_over():
            raise FaultError("the run has finished")
        if set(g) == {"at"}:
            raise FaultError(f"actuator_{i}.at alone changes nothing: set it together with "
                             f"actuator_{i}.stuck or actuator_{i}.rho in one "
                             f"set_parameters_atomically request")
        at = g.get("at", -1.0)
        if not (isinstance(at, float) and math.isfinite(at)):
            raise FaultError(f"actuator_{i}.at = {at!r} is not finite")
        in_force = [f for f in self.plan.in_force if f.actuator == i]
        if "rho" in g and g["rho"] == 1.0 and "stuck" not in g:
            if not self.allow_repair:
                raise FaultError(
                    f"actuator {i}: rho = 1 would repair it, but actuators never return to normal "
                    f"(Remark 2); repairs are a test-rig action: start the fault injector with "
                    f"allow_repair:=true")
            if not in_force:
                raise FaultError(f"actuator {i} is normal: nothing to repair")
            return ("repair", i, None)
        if in_force:
            raise FaultError(f"actuator {i} has already failed ({in_force[0].describe()}); an "
                             f"actuator fails only once and never returns to normal (Remark 2)")
        stuck = g.get("stuck")
        rho = g.get("rho", 0.0)
        if stuck is None:
            stuck = 0.0
        now = self.now_s()
        self._refuse_past(f"actuator_{i}.at", at)
        t = now if at < 0 else at
        if t > self.duration + _EPS:
            raise FaultError(f"t = {t:g} s is after the end of the run ({self.duration:g} s)")
        fault = Fault(i, float(max(t, now)), float(rho), float(stuck), "service")
        return ("fault", fault, float(t if at >= 0 else now))

    def _refuse_past(self, name: str, at: float) -> None:
        """A requested time that has already passed is refused, naming both times, rather than
        silently moved to "now" (docs/node_stack.md, "What is accepted"). The run's time is the
        latest /clock sample in lockstep (a time between it and the release horizon is still
        ahead of the loop: it takes effect at the first unreleased sample) and the run time in
        realtime."""
        if at < 0:
            return
        current = (max(self.k_now, 0) * self.dt if self.lockstep else self.now_s())
        if at < current - _EPS:
            raise FaultError(f"{name} = {at:g} s {PAST_AT}: the run is at t = {current:g} s; "
                             f"give a later time, or leave {name} unset (-1) for now")

    def _link_request(self, link_groups: dict):
        """Apply link fault requests (all or nothing) to the LinkBook; refuse with the reason."""
        book = LinkBook(self.m, self.links.faults)
        now = self.now_s()
        done = []
        try:
            if self._run_over():
                raise LinkError("the run has finished")
            for link, g in sorted(link_groups.items()):
                if set(g) <= {"at", "duration"}:
                    raise LinkError(f"{link}.at / {link}.duration alone change nothing: set them "
                                    f"together with {link}.drop or {link}.delay in one "
                                    f"set_parameters_atomically request")
                drop, delay = g.get("drop", 0.0), g.get("delay", 0.0)
                at, dur = g.get("at", -1.0), g.get("duration", -1.0)
                if drop == 0.0 and delay == 0.0:
                    cleared = book.clear(link, now)
                    done.append(("cleared", link, cleared))
                    continue
                try:
                    self._refuse_past(f"{link}.at", at)
                except FaultError as exc:
                    raise LinkError(str(exc)) from None
                t = now if at < 0 else at
                if t > self.duration + _EPS:
                    raise LinkError(f"{link}: t = {t:g} s is after the end of the run "
                                    f"({self.duration:g} s)")
                f = book.request(LinkFault(link, max(t, now), None if dur < 0 else dur,
                                           drop, delay, "service"), now)
                done.append(("fault", link, f))
        except LinkError as exc:
            self.refused += 1
            self.get_logger().warning(f"refused: {exc}")
            return refuse(str(exc))
        self.links = book
        self.plan.generation += 1
        for kind, link, f in done:
            if kind == "fault":
                self.get_logger().info(f"accepted: {f.describe()}")
            else:
                self.get_logger().info(f"link {link} cleared at t = {now:g} s"
                                       + ("" if f is not None else " (it had no fault)"))
        self._publish_plan()
        return ok()

    def _announce_links(self, t: float) -> None:
        """Start/end events of the link faults, at the first sample t_k >= t_f (lockstep) or
        as run time passes (realtime), stamped with that sample / the planned time."""
        for f in self.links.faults:
            for phase, when in (("start", f.time), ("end", f.end)):
                key = (f.link, f.time, phase, when)
                if key in self._link_announced or when == math.inf:
                    continue
                ts = step_time(activation_step(when, self.dt), self.dt) if self.lockstep else when
                if ts > t + _EPS:
                    continue
                self._link_announced.add(key)
                ev = link_fault_event(f, ts, phase, f.time if phase == "start" else None)
                self.link_events_pub.publish(M.diag_array(time_ns(ts) + self.stamp_offset,
                                                          [R.link_event_status(ev)]))

    def _after_set(self, params) -> None:
        if self._internal:
            return
        updates = []
        for e in self._accepted_now:
            i = e.actuator
            updates += [Parameter(f"actuator_{i}.at", Parameter.Type.DOUBLE, float(e.time)),
                        Parameter(f"actuator_{i}.stuck", Parameter.Type.DOUBLE,
                                  e.u_stuck if e.kind == "stuck" else math.nan),
                        Parameter(f"actuator_{i}.rho", Parameter.Type.DOUBLE, float(e.rho))]
        for i in self._repaired_now:
            updates += [Parameter(f"actuator_{i}.at", Parameter.Type.DOUBLE, -1.0),
                        Parameter(f"actuator_{i}.stuck", Parameter.Type.DOUBLE, math.nan),
                        Parameter(f"actuator_{i}.rho", Parameter.Type.DOUBLE, 1.0)]
        self._accepted_now, self._repaired_now = [], []
        if updates:
            self._internal = True
            try:
                self.set_parameters(updates)       # mirror what was accepted (effective time)
            finally:
                self._internal = False

    def _repair(self, i: int) -> None:
        now = self.now_s()
        e = self.plan.repair(i, now)
        self._repaired_now.append(i)
        self._arm_fallback(self.entries.index(e), "repair")
        self.get_logger().warning(f"test rig: actuator {i} repaired at t = {now:g} s")
        self.set_state(self.state, WARN, f"actuator {i} repaired at t = {now:g} s (test rig)")

    # ------------------------------------------------------------------ plan and events
    def _publish_plan(self) -> None:
        ns = self.stamp_now()
        self.plan_pub.publish(M.diag_array(ns, R.plan_statuses(self.plan, self.links.faults)))

    def on_clock(self, k: int) -> None:
        """Lockstep, sample k: its events, and the next block of samples released in time."""
        self.k_now = k
        for idx, e in enumerate(self.entries):
            if e.step <= k:
                self._announce(idx, "fault")
            if e.repaired_step is not None and e.repaired_step <= k:
                self._announce(idx, "repair")
        if self.links.faults:
            self._announce_links(step_time(k, self.dt))
        if self.horizon < self.steps and self.horizon - k < self.lead // 2:
            self.plan.release(min(self.steps, k + self.lead))
            self._publish_plan()

    def _on_diagnostics(self, msg: DiagnosticArray) -> None:
        for st in msg.status:
            if not st.hardware_id.startswith("actuator_"):
                continue
            v = M.values_of(st)
            if v.get("applied_time") in (None, "None"):
                continue
            i = int(st.hardware_id.split("_")[1])
            health = v.get("health")
            for idx, e in enumerate(self.entries):
                if e.actuator != i:
                    continue
                if health == e.kind and not e.repaired:
                    self._announce(idx, "fault", float(v["applied_time"]))
                elif health == "normal" and e.repaired:
                    self._announce(idx, "repair", float(v["applied_time"]))

    def _announce(self, idx: int, what: str, applied: float | None = None) -> None:
        """Publish entry ``idx``'s failure (or repair) on /faults/events, once; stamped with its
        sample (lockstep) or the time the actuator applied it (realtime)."""
        if (idx, what) in self._announced:
            return
        self._announced.add((idx, what))
        e = self.entries[idx]
        ev = e.event() if what == "fault" else e.repair_event()
        if applied is not None:
            ev.update(t=applied, step=int(round(applied / self.dt)))
        self.events_pub.publish(M.diag_array(time_ns(ev["t"]) + self.stamp_offset,
                                             [R.fault_event_status(ev)]))
        # a line per event, what a user at the terminal waits for (realtime: and how its time
        # is known)
        how = ("" if self.lockstep else "; confirmed by the actuator" if applied is not None
               else "; planned time")
        kind = {"loss": "partial loss", "repair": "repaired"}.get(ev["kind"], ev["kind"])
        self.get_logger().info(f"event: actuator {e.actuator} {kind} in effect from "
                               f"t = {ev['t']:g} s ({e.source}{how})")
        if what == "fault":
            self.set_state(self.state, ERROR if e.fault.total else WARN,
                           f"actuator {e.actuator} {e.kind} at t = {ev['t']:g} s ({e.source})")

    def start_realtime(self) -> None:
        for idx, e in enumerate(self.entries):
            self._arm_fallback(idx, "fault")
            if e.repaired:
                self._arm_fallback(idx, "repair")

    def on_wall_tick(self) -> None:
        """Realtime, every 50 ms: link-fault starts and ends as run time passes, and the
        fallback announcement of an event no actuator confirmed within 1 s."""
        now = self.run_ns() * 1e-9
        if self.links.faults:
            self._announce_links(now)
        for key, deadline in list(self._fallbacks.items()):
            if now < deadline:
                continue
            del self._fallbacks[key]
            if key not in self._announced:
                idx, what = key
                self.get_logger().warning(
                    f"actuator {self.entries[idx].actuator} did not confirm its {what} within "
                    f"1 s; event stamped with the planned time")
                self._announce(idx, what)

    def _arm_fallback(self, idx: int, what: str) -> None:
        """Realtime, once the run has started (``start_realtime`` arms the plan's entries so
        far): announce at the planned time + 1 s if no actuator confirmed by then."""
        if self.lockstep or not self.started:
            return
        e = self.entries[idx]
        planned = e.time if what == "fault" else e.repaired_time
        self._fallbacks[(idx, what)] = planned + 1.0

    def missing(self) -> list[str]:
        miss = []
        if self.plan_pub.get_subscription_count() < self.m:
            miss.append(f"{self.m} subscribers of {R.TOPIC_PLAN}")
        return miss + self.clock_missing()

    # ------------------------------------------------------------------ health
    def health(self) -> dict:
        rows = self.plan.health()
        t = self.now_s()
        for r in rows:
            r["in_effect"] = (self.plan.active(r["actuator"], step=self.k_now) if self.lockstep
                              else self.plan.active(r["actuator"], time=t)) is not None
        return {"t": (self.k_now * self.dt if self.lockstep else t), "mode": self.mode,
                "actuators": rows, "refused_requests": self.refused,
                "repairs_allowed": self.allow_repair,
                "links": [dict(f.to_dict(), source=f.source, kind=f.kind,
                               in_effect=f.active(t)) for f in self.links.faults],
                "events": [self._entry_row(e) for e in self.entries]}

    @staticmethod
    def _entry_row(e: PlanEntry) -> dict:
        return {"actuator": e.actuator, "kind": e.kind, "rho": e.rho, "u_stuck": e.u_stuck,
                "source": e.source, "requested_time": e.requested_time, "time": e.time,
                "step": e.step, "repaired_step": e.repaired_step,
                "repaired_time": e.repaired_time}

    def _on_list(self, request, response):
        response.success = True
        response.message = json.dumps(self.health())
        return response

    def publish_diagnostics(self, extra=None) -> None:
        rows = []
        for r in self.plan.health():
            lvl = OK if r["state"] == "normal" else (ERROR if r["state"] == "stuck" else WARN)
            rows.append(M.status(f"{self.get_fully_qualified_name()}: actuator_{r['actuator']}",
                                 "fault_injector", lvl, r["state"],
                                 {k: r[k] for k in ("rho", "u_stuck", "time", "source")}))
        super().publish_diagnostics(rows)

    def extra_values(self) -> dict:
        return {"accepted": len(self.plan.in_force), "refused": self.refused,
                "horizon_step": self.horizon, "link_faults": len(self.links.faults)}


def main(args=None):
    sys.exit(run_node(FaultInjectorNode, args))


if __name__ == "__main__":
    main()
