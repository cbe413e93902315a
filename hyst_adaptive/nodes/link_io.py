"""The receiving end of one link in a node: the core's LinkReceiver plus its ROS side.

A node that receives on a link (the controller: plant_to_controller; actuator i:
controller_to_actuator_i) owns one ``LinkPort``. It declares the stale-policy overrides
(``stale_after``, ``hold_for``), takes the link's faults from the injector's /faults/plan,
publishes every change of link state on /links/events (recorded) and reports it on /diagnostics
through the node (``report_link``).
"""
from __future__ import annotations

import dataclasses

from diagnostic_msgs.msg import DiagnosticArray

from ..links import STATE_LEVEL, LinkReceiver, link_index, link_receiver_role, link_state_event
from ..recording import TOPIC_LINK_EVENTS
from . import messages as M
from .params import declare

__all__ = ["LinkPort"]

class LinkPort:

    def __init__(self, node, link: str, initial, *, plan_subscription: bool = True):
        self.node = node
        self.link = link
        sc = node.scenario
        comm = sc.comm
        stale = declare(node, "stale_after", -1.0, "Age [s] beyond which an input on this node's "
                        "link is stale: held (the controller freezes adaptation); -1 = the "
                        "scenario's communication.stale_after (default 3 dt).", read_only=True,
                        lo=-1.0, hi=3600.0)
        hold = declare(node, "hold_for", -1.0, "Seconds a stale input is held before the safe "
                       "command (communication.safe_command) applies; -1 = the scenario's "
                       "communication.hold_for.", read_only=True, lo=-1.0, hi=3600.0)
        changes = {}
        if stale >= 0:
            changes["stale_after"] = stale
        if hold >= 0:
            changes["hold_for"] = hold
        self.comm = dataclasses.replace(comm, **changes) if changes else comm
        self.rx = LinkReceiver(link, link_index(link, sc.m), self.comm, initial,
                               comm.link_faults(link))
        self.role = link_receiver_role(link)
        self.horizon = -1
        self.plan_seen = False
        self._published = 0
        self.events_pub = node.create_publisher(DiagnosticArray, TOPIC_LINK_EVENTS, M.EVENTS_QOS)
        self.plan_sub = (node.create_subscription(DiagnosticArray, M.TOPIC_PLAN, self._on_plan_msg,
                                                  M.LATCHED_QOS)
                         if plan_subscription else None)

    def missing(self) -> list[str]:
        return [] if self.plan_seen else [f"fault plan on {M.TOPIC_PLAN}"]

    def _on_plan_msg(self, msg: DiagnosticArray) -> None:
        self.on_plan(msg)
        self.node.on_plan()

    def on_plan(self, msg: DiagnosticArray) -> list:
        """Take this link's faults and the lockstep release horizon from a plan; returns the
        plan's actuator fault entries (messages.parse_plan) for the node."""
        horizon, _gen, entries = M.parse_plan(msg)
        self.rx.set_faults(f for f in M.parse_plan_links(msg) if f.link == self.link)
        self.horizon = horizon
        self.plan_seen = True
        return entries

    def sample(self, ns: int, values):
        """Lockstep: the sample stamped t_k arrives at t_k; the value in use then (``poll``)."""
        self.rx.offer(ns, values, ns)
        return self.poll(ns)

    def poll(self, now_ns: int):
        """The value in use at ``now_ns`` (``LinkReceiver.poll``); publishes state changes."""
        out = self.rx.poll(now_ns)
        if len(self.rx.transitions) != self._published:
            for ns, state, age in self.rx.transitions[self._published:]:
                ev = link_state_event(self.link, ns * 1e-9, state, age, self.role)
                self.events_pub.publish(M.link_event_msg(ns, ev))
            self._published = len(self.rx.transitions)
            state, age = out[1], out[2]
            what = {"fresh": "fresh", "held": "held, adaptation frozen" if self.role ==
                    "controller" else "held", "safe": "too old: safe command"}[state]
            self.node.report_link(STATE_LEVEL[state], f"link {self.link} {what} "
                                  f"(input {age * 1e3:.1f} ms old)")
        return out

    def values(self) -> dict:
        rx = self.rx
        v = {"link": self.link, "link_state": rx.state,
             "link_stale_after": repr(self.comm.stale_after),
             "link_hold_for": repr(self.comm.hold_for)}
        v.update({f"link_{k}": n for k, n in rx.counts().items()})
        v.update({f"link_time_{s}": f"{t:.6f}" for s, t in rx.time_in.items()})
        return v
