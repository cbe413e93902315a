"""The input that drives a node: the controller's state, an actuator's command.

A ``DrivenInput`` owns everything between the topic and the node's own work, the same in both
modes, so that a node writes only what it does with a sample (``on_sample``):

* the subscription and the one input check (record.cdr ``InputCheck``: names, finite values,
  well-formed; lockstep: the expected step; realtime: stamp order and the future limit);
* the link the input arrives through (core ``LinkReceiver``): the injector's drop/delay/outage
  faults and the stale-input policy (fresh / held / safe) of the scenario's ``communication``
  section, with the ``stale_after`` / ``hold_for`` overrides; link state changes go to
  /links/events and to the node's /diagnostics (``node.report_link``);
* the fault plan on /faults/plan: its link faults, and in lockstep its release horizon: a
  sample beyond the horizon waits until the injector releases it, so a fault requested at
  runtime lands on the same sample in every node (``node.on_plan(plan)`` for the rest of it);
* the triggering: lockstep calls ``on_sample`` once per sample k in order, at t_k = k dt with
  h = dt; realtime calls it as soon as a sample arrives (sensor-driven), at the sample's own
  time t (its stamp, the state's sampling time) with h = the time since the previous sample
  (at most 10 dt), and the node's output carries the same stamp. A watchdog marks the link
  held when no sample came for ``stale_after`` and ends the node's run at the scenario's
  duration; it ticks every ``stale_after`` but at least every 10 ms (so a link whose samples
  stop is marked held up to 10 ms late), and every dt only while it has more to do: a message
  a link fault delayed is waiting, or the link is held or safe (so the safe value comes within
  dt of its time, and is sent every dt). A 1 kHz timer of its own costs a process 5-7 % of a
  core here in wake-ups (bench/timer_wakeups.py), and three processes had one.
"""
from __future__ import annotations

import dataclasses
from typing import Callable

from diagnostic_msgs.msg import DiagnosticArray
from sensor_msgs.msg import JointState

from hyst_adaptive import record as R
from hyst_adaptive.core.links import (STATE_LEVEL, LinkReceiver, link_index, link_receiver_role,
                                      link_state_event)
from hyst_adaptive.stack import messages as M
from hyst_adaptive.stack.params import declare

__all__ = ["DrivenInput"]


class DrivenInput:
    """``on_sample(ns, t, h, value, state)``: ``value`` is the tuple in use at stamp ``ns``
    (``select(values)`` of the newest accepted message, held or replaced by the stale policy),
    ``state`` its link state (fresh / held / safe)."""

    def __init__(self, node, topic: str, names, link: str, initial,
                 on_sample: Callable, *, select: Callable | None = None):
        self.node = node
        self.topic = topic
        self.link = link
        self.on_sample = on_sample
        self.select = select or tuple
        self.check = R.InputCheck(topic, names)
        self._decode = self.check.decode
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
        self.next_step = 0                 # lockstep: the only step accepted next
        self.newest_ns = None              # realtime: stamp of the newest accepted message
        self._pending = None               # lockstep: a sample beyond the plan's horizon
        self._last_t = None                # realtime: time of the last on_sample (its stamp)
        self._delivered = 0                # realtime: stamp (run ns) of the last sample used
        self.superseded = 0                # realtime: samples older than an output already sent
        self.samples = 0
        self._coarse = self._fine = None   # realtime: the watchdog's timers (start_watchdog)
        self._fine_on = False
        self.sub = node.create_subscription(
            JointState, topic, self._on_lockstep if node.lockstep else self._on_realtime,
            node.input_qos, raw=True)
        self.events_pub = node.create_publisher(DiagnosticArray, R.TOPIC_LINK_EVENTS,
                                                M.EVENTS_QOS)
        self.plan_sub = node.create_subscription(DiagnosticArray, R.TOPIC_PLAN, self._on_plan,
                                                 M.LATCHED_QOS)

    def missing(self) -> list[str]:
        miss = [] if self.sub.get_publisher_count() else [f"publisher of {self.topic}"]
        return miss + ([] if self.plan_seen else [f"fault plan on {R.TOPIC_PLAN}"])

    # ------------------------------------------------------------------ the plan
    def _on_plan(self, msg: DiagnosticArray) -> None:
        plan, links = R.plan_from_statuses(M.statuses_of(msg), self.node.scenario.m,
                                           self.node.dt)
        self.rx.set_faults(f for f in links if f.link == self.link)
        self.horizon = plan.horizon
        self.plan_seen = True
        self.node.on_plan(plan)
        if self._pending is not None and self._pending[2] <= self.horizon:
            pending, self._pending = self._pending, None
            self._sample(*pending)

    # ------------------------------------------------------------------ lockstep
    def _on_lockstep(self, data: bytes) -> None:
        # the chain is strict: sample k+1 comes only after the answer to sample k. The one input
        # check, inlined (node.accept is the same check through three calls): decoded and
        # validated, and the stamp must be t_k's; anything refused goes through node.accept,
        # which counts it with its reason
        k = self.next_step
        node = self.node
        try:
            ns, values = self._decode(data)
        except R.RejectedInput:
            ns = None
        if ns is None or int(round(ns / node.dt_ns)) != k:
            got = node.accept(self.check, self.topic, data, expected_step=k)
            if got is None:
                return
            ns, values = got
        self.next_step = k + 1
        if k > self.horizon:
            self._pending = (ns, values, k)   # a fault may still land here: wait for the plan
            return
        self._sample(ns, values, k)

    def _sample(self, ns: int, values, k: int) -> None:
        node = self.node
        node.sample_ns = ns
        t = k * node.dt                       # t_k exactly as simulate computes it
        self.rx.offer(ns, self.select(values), ns)   # sample t_k arrives at t_k
        value, state, _age = self.poll(ns)
        self.samples += 1
        self.on_sample(ns, t, node.dt, value, state)

    # ------------------------------------------------------------------ realtime
    def _on_realtime(self, data: bytes) -> None:
        """A sample arrived: through the link, and on to the node at once (sensor-driven: the
        loop delay is transport and compute, no timer phase)."""
        node = self.node
        if node.epoch_ns is None or node.finished:
            return          # before the run's start is known here, a stamp has no run time
        got = node.accept(self.check, self.topic, data, newest_ns=self.newest_ns)
        if got is None:
            return
        ns, values = got
        self.newest_ns = ns
        now = node.run_ns()
        self.rx.offer(ns - node.stamp_offset, self.select(values), now)
        self._deliver(now)

    def start_watchdog(self) -> None:
        """Realtime, at the run's start: the coarse watchdog (every ``stale_after``, 10 ms at
        the least); the fine one (every dt) comes and goes with ``_needs_fine``."""
        node = self.node
        period = max(self.comm.stale_after, node.dt, 0.01)
        self._coarse = node.create_timer(period, self.watchdog, clock=node._wall)

    def stop_watchdog(self) -> None:
        for tm in (self._coarse, self._fine):
            if tm is not None:
                tm.cancel()
        self._coarse = self._fine = None
        self._fine_on = False

    def _needs_fine(self) -> bool:
        return self.rx.state != "fresh" or self.rx.next_release is not None

    def _tune_watchdog(self) -> None:
        """The fine watchdog exists only while a delayed message waits or the link is not
        fresh (so that a delayed message is released, and the safe value sent, within dt)."""
        if self._coarse is None:
            return
        need = self._needs_fine()
        if need and not self._fine_on:
            node = self.node
            if self._fine is None:
                self._fine = node.create_timer(node.dt, self.watchdog, clock=node._wall)
            else:
                self._fine.reset()
        elif not need and self._fine_on:
            self._fine.cancel()                 # (reset() arms it again)
        self._fine_on = need

    def watchdog(self) -> None:
        """The node's wall timer (realtime): a delayed message that is due now, a link gone
        held or safe (the safe value is sent while it stays so), the end of the run."""
        node = self.node
        if node.finished or node.epoch_ns is None:
            return
        now = node.run_ns()
        if now < 0:
            return
        self._deliver(now, watchdog=True)
        if now * 1e-9 >= node.duration + 10 * node.dt and not node.finished:
            node.finish_run("no sample of the run's end came")

    def _deliver(self, now: int, watchdog: bool = False) -> None:
        node = self.node
        value, state, _age = self.poll(now)
        if self._fine_on != self._needs_fine():
            self._tune_watchdog()
        stamp = self.rx.stamp
        if stamp != self._delivered:                     # a new sample is in use
            self._delivered = stamp
            if self._last_t is not None and stamp * 1e-9 <= self._last_t:
                # it arrived after the safe value went out stamped later (a stalled link):
                # an answer stamped before that would go back in time, and the next node
                # would refuse it as past. The next sample is answered as usual.
                self.superseded += 1
                return
            t = stamp * 1e-9
        elif watchdog and state == "safe":               # nothing new, and too old: act now
            t = now * 1e-9
            stamp = now
        else:
            return
        h = node.dt if self._last_t is None else min(max(t - self._last_t, 0.0), 10 * node.dt)
        self._last_t = t
        self.samples += 1
        self.on_sample(stamp + node.stamp_offset, t, h, value, state)
        if t >= node.duration and not node.finished:
            node.finish_run(f"sample t = {t:.6g} s reached the run's duration")

    # ------------------------------------------------------------------ the link
    def poll(self, now_ns: int):
        """The value in use at ``now_ns`` (``LinkReceiver.poll``); publishes state changes."""
        out = self.rx.poll(now_ns)
        if len(self.rx.transitions) != self._published:
            for ns, state, age in self.rx.transitions[self._published:]:
                ev = link_state_event(self.link, ns * 1e-9, state, age, self.role)
                self.events_pub.publish(M.diag_array(ns + self.node.stamp_offset,
                                                     [R.link_event_status(ev)]))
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
             "link_hold_for": repr(self.comm.hold_for), "horizon_step": self.horizon}
        v.update({f"link_{k}": n for k, n in rx.counts().items()})
        if not self.node.lockstep:
            v["link_superseded"] = self.superseded
        v.update({f"link_time_{s}": f"{t:.6f}" for s, t in rx.time_in.items()})
        return v
