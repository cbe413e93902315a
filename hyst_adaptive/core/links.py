"""Communication links of the loop: faults on them (drop, delay, outage) and the stale-input policy.

Two kinds of link carry the loop's signals between separate nodes, and both can be degraded:

* ``plant_to_controller``: the state x on /plant/state, as the controller receives it;
* ``controller_to_actuator_<i>``: the command u_c on /controller/command, as actuator i
  receives it (record/topics.py ``link_topic``: the topic names are the recording format's).

(The actuator's output reaching the plant is the physical actuator itself, not a message a real
system would lose, so it is not a link here.)

A :class:`LinkFault` degrades one link from ``time`` for ``duration`` seconds (or to the end): each
message is lost with probability ``drop`` (1 = a burst outage) and the survivors arrive ``delay``
seconds late. The receiver applies it in a :class:`LinkReceiver`, which also implements the
stale-input policy of :class:`CommConfig`, measured on the age of the data in use (receiver time
minus the sample's stamp):

* ``fresh``: age <= ``stale_after``: used as is (the controller adapts);
* ``held``: age <= ``stale_after + hold_for``: the last value is held (the controller still
  computes the law on it but freezes adaptation);
* ``safe``: older: the receiver applies ``safe_command`` (the controller commands it, an
  actuator moves to its element).

The same receiver runs in ``simulate``, in the lockstep stack (time = t_k, so both agree exactly)
and in the realtime stack (time = the node's clock), so a degraded run is reproducible in
lockstep and real in realtime. Losses are drawn from a per-link random generator seeded by
``CommConfig.seed``: the same scenario loses the same messages in ``simulate`` and lockstep.
"""
from __future__ import annotations

import heapq
import math
import re
from dataclasses import dataclass
from typing import Iterable, Sequence

import numpy as np

__all__ = ["LinkFault", "LinkError", "CommConfig", "LinkReceiver", "link_names", "link_index",
           "link_receiver_role", "check_link_faults", "STATES", "STATE_LEVEL", "MAX_DELAY",
           "link_state_event", "link_fault_event", "LinkBook", "LinkSet", "controller_response",
           "actuator_input", "stale_intervals", "link_summary"]

#: upper bound of an added delay [s]: the receiver buffers every delayed message
MAX_DELAY = 10.0
#: the states of a link as its receiver sees it, in order of degradation
STATES = ("fresh", "held", "safe")
#: diagnostic_msgs level of each state (OK, WARN, ERROR)
STATE_LEVEL = {"fresh": 0, "held": 1, "safe": 2}
_EPS = 1e-9
_NS = 1_000_000_000
_LINK_RE = re.compile(r"^(plant_to_controller|controller_to_actuator_([1-9][0-9]*))$")


class LinkError(ValueError):
    """A link fault or a communication setting that cannot be applied (names the field)."""


def link_names(m: int) -> list[str]:
    return ["plant_to_controller"] + [f"controller_to_actuator_{i}" for i in range(1, m + 1)]


def link_index(name: str, m: int) -> int:
    """0 for plant_to_controller, i for controller_to_actuator_i; LinkError if no such link."""
    mt = _LINK_RE.match(name) if isinstance(name, str) else None
    if mt is None or (mt.group(2) is not None and not 1 <= int(mt.group(2)) <= m):
        raise LinkError(f"link {name!r} does not exist: the links are {', '.join(link_names(m))}")
    return 0 if mt.group(2) is None else int(mt.group(2))


def link_receiver_role(name: str) -> str:
    """The node that receives on the link (its diagnostics hardware_id)."""
    return "controller" if name == "plant_to_controller" else "actuator_" + name.rsplit("_", 1)[1]


def _num(value, where: str, lo: float | None = None, hi: float | None = None) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise LinkError(f"{where}: must be a number, got {value!r}")
    try:
        v = float(value)
    except OverflowError:
        raise LinkError(f"{where}: {value!r} is out of range") from None
    if not math.isfinite(v):
        raise LinkError(f"{where}: {value!r} is not finite")
    if lo is not None and v < lo:
        raise LinkError(f"{where}: {v:g} must be >= {lo:g}")
    if hi is not None and v > hi:
        raise LinkError(f"{where}: {v:g} must be <= {hi:g}")
    return v


@dataclass(frozen=True)
class LinkFault:
    """From ``time`` for ``duration`` s (None: to the end of the run) the receiver of ``link``
    loses each message with probability ``drop`` and gets the others ``delay`` s late."""

    link: str
    time: float
    duration: float | None = None
    drop: float = 0.0
    delay: float = 0.0
    source: str = "schedule"

    def __post_init__(self):
        where = f"link fault on {self.link!r}"
        if not isinstance(self.link, str) or _LINK_RE.match(self.link) is None:
            raise LinkError(f"{where}: link must be plant_to_controller or "
                            f"controller_to_actuator_<i>")
        _num(self.time, f"{where}: time", lo=0.0)
        if self.duration is not None and _num(self.duration, f"{where}: duration") <= 0:
            raise LinkError(f"{where}: duration = {self.duration:g} must be > 0 (omit it for "
                            f"'to the end of the run')")
        _num(self.drop, f"{where}: drop", lo=0.0, hi=1.0)
        _num(self.delay, f"{where}: delay", lo=0.0, hi=MAX_DELAY)
        if self.drop == 0.0 and self.delay == 0.0:
            raise LinkError(f"{where}: drop = 0 and delay = 0 change nothing; give a drop "
                            f"probability, a delay, or outage")
        if self.source not in ("schedule", "service"):
            raise LinkError(f"{where}: source must be schedule or service, got {self.source!r}")

    @property
    def end(self) -> float:
        return math.inf if self.duration is None else self.time + self.duration

    @property
    def kind(self) -> str:
        return "outage" if self.drop == 1.0 else "degraded"

    def active(self, t: float) -> bool:
        return self.time <= t + _EPS and t + _EPS < self.end

    def describe(self) -> str:
        what = ("outage" if self.kind == "outage" else
                ", ".join(p for p in ((f"drop {self.drop:g}" if self.drop else ""),
                                      (f"delay {self.delay * 1e3:g} ms" if self.delay else ""))
                          if p))
        span = "to the end" if self.duration is None else f"for {self.duration:g} s"
        return f"link {self.link}: {what} from t={self.time:g} s {span} ({self.source})"

    def to_dict(self) -> dict:
        d = {"link": self.link, "time": self.time}
        if self.duration is not None:
            d["duration"] = self.duration
        if self.drop == 1.0 and self.delay == 0.0:
            d["outage"] = True
        else:
            if self.drop:
                d["drop"] = self.drop
            if self.delay:
                d["delay"] = self.delay
        return d

    @classmethod
    def from_dict(cls, d, where: str) -> "LinkFault":
        if not isinstance(d, dict):
            raise LinkError(f"{where}: must be a mapping with link, time and drop/delay/outage")
        unknown = set(d) - {"link", "time", "duration", "drop", "delay", "outage"}
        if unknown:
            raise LinkError(f"{where}: unknown key(s) {', '.join(sorted(map(str, unknown)))}")
        for key in ("link", "time"):
            if key not in d:
                raise LinkError(f"{where}: missing {key!r}")
        outage = d.get("outage", False)
        if not isinstance(outage, bool):
            raise LinkError(f"{where}.outage: must be true or false, got {outage!r}")
        if outage and ("drop" in d or "delay" in d):
            raise LinkError(f"{where}: outage loses every message; do not also give drop/delay")
        drop = 1.0 if outage else _num(d.get("drop", 0.0), f"{where}.drop", 0.0, 1.0)
        delay = _num(d.get("delay", 0.0), f"{where}.delay", 0.0, MAX_DELAY)
        dur = d.get("duration")
        if dur is not None:
            dur = _num(dur, f"{where}.duration")
        try:
            return cls(link=d["link"], time=_num(d["time"], f"{where}.time", lo=0.0),
                       duration=dur, drop=drop, delay=delay)
        except LinkError as exc:
            raise LinkError(f"{where}: {exc}") from None


def check_link_faults(faults: Sequence[LinkFault], m: int, field: str = "link faults") -> None:
    """Each fault names an existing link and no two faults of one link overlap in time."""
    by_link: dict[str, list[tuple[int, LinkFault]]] = {}
    for k, f in enumerate(faults):
        try:
            link_index(f.link, m)
        except LinkError as exc:
            raise LinkError(f"{field}[{k}]: {exc}") from None
        for j, g in by_link.get(f.link, ()):
            if f.time < g.end - _EPS and g.time < f.end - _EPS:
                raise LinkError(f"{field}[{k}]: overlaps {field}[{j}] on link {f.link} "
                                f"({g.describe()}); one fault per link at a time")
        by_link.setdefault(f.link, []).append((k, f))


@dataclass(frozen=True)
class CommConfig:
    """The ``communication`` section of a scenario: the stale-input policy and link faults."""

    stale_after: float | None = None      # s; None: 3 dt
    hold_for: float = 0.1                 # s
    safe_command: tuple = ()              # u_c per actuator; () = all zero
    seed: int = 0
    faults: tuple = ()

    def bind(self, m: int, dt: float) -> "CommConfig":
        """Validated against the scenario (m actuators, period dt), defaults resolved."""
        where = "communication"
        stale = 3.0 * dt if self.stale_after is None else _num(
            self.stale_after, f"{where}.stale_after", lo=0.0, hi=3600.0)
        hold = _num(self.hold_for, f"{where}.hold_for", lo=0.0, hi=3600.0)
        safe = self.safe_command
        if isinstance(safe, (int, float)) and not isinstance(safe, bool):
            safe = (safe,) * m
        if safe in ((), None):
            safe = (0.0,) * m
        if not isinstance(safe, (list, tuple)) or len(safe) != m:
            raise LinkError(f"{where}.safe_command: give one u_c per actuator ({m}) or one "
                            f"number for all, got {self.safe_command!r}")
        safe = tuple(_num(v, f"{where}.safe_command[{i}]") for i, v in enumerate(safe))
        seed = self.seed
        if isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed < 2 ** 63:
            raise LinkError(f"{where}.seed: must be an integer in [0, 2^63), got {seed!r}")
        faults = tuple(self.faults)
        check_link_faults(faults, m, field=f"{where}.faults")
        return CommConfig(stale_after=stale, hold_for=hold, safe_command=safe, seed=seed,
                          faults=faults)

    def to_dict(self) -> dict:
        safe = self.safe_command
        return {"stale_after": self.stale_after, "hold_for": self.hold_for,
                "safe_command": list(safe) if isinstance(safe, (list, tuple)) else safe,
                "seed": self.seed,
                "faults": [f.to_dict() for f in self.faults]}

    @classmethod
    def from_dict(cls, d) -> "CommConfig":
        where = "communication"
        if d is None:
            return cls()
        if not isinstance(d, dict):
            raise LinkError(f"{where}: must be a mapping")
        unknown = set(d) - {"stale_after", "hold_for", "safe_command", "seed", "faults"}
        if unknown:
            raise LinkError(f"{where}: unknown key(s) {', '.join(sorted(map(str, unknown)))}")
        faults = d.get("faults") or []
        if not isinstance(faults, list):
            raise LinkError(f"{where}.faults: must be a list")
        safe = d.get("safe_command", ())
        if isinstance(safe, list):
            safe = tuple(safe)
        return cls(stale_after=d.get("stale_after"), hold_for=d.get("hold_for", 0.1),
                   safe_command=safe, seed=d.get("seed", 0),
                   faults=tuple(LinkFault.from_dict(f, f"{where}.faults[{k}]")
                                for k, f in enumerate(faults)))

    def link_faults(self, link: str) -> list[LinkFault]:
        return [f for f in self.faults if f.link == link]


class LinkReceiver:
    """The receiving end of one link: applies the link's faults to arriving messages and the
    stale-input policy to what it holds.

    Times are integer nanoseconds of the run (lockstep: t_k; realtime: the node's run clock).
    ``offer`` is called for every message that arrived (already validated), ``poll`` once per
    period before using the value; ``poll`` returns ``(values, state, age_s)``.
    """

    __slots__ = ("link", "stale_ns", "limit_ns", "faults", "_rng", "_queue", "_val", "_stamp",
                 "state", "transitions", "offered", "dropped", "delayed", "_last_poll",
                 "time_in")

    def __init__(self, link: str, link_idx: int, comm: CommConfig, initial: Sequence[float],
                 faults: Iterable[LinkFault] = ()):
        self.link = link
        self.stale_ns = int(round(comm.stale_after * _NS))
        self.limit_ns = self.stale_ns + int(round(comm.hold_for * _NS))
        self.faults: list[LinkFault] = sorted(faults, key=lambda f: f.time)
        self._rng = np.random.default_rng([comm.seed, link_idx])
        self._queue: list[tuple[int, int, tuple]] = []   # heap of (release_ns, stamp_ns, values)
        self._val = tuple(initial)          # before the first message: the known initial value
        self._stamp = 0
        self.state = "fresh"
        #: (t_ns, state, age_s) at every change of state
        self.transitions: list[tuple[int, str, float]] = []
        self.offered = self.dropped = self.delayed = 0
        self._last_poll = None
        self.time_in = {s: 0.0 for s in STATES}

    def set_faults(self, faults: Iterable[LinkFault]) -> None:
        self.faults = sorted(faults, key=lambda f: f.time)

    def fault_at(self, t: float) -> LinkFault | None:
        act = None
        for f in self.faults:
            if f.active(t):
                act = f
        return act

    def offer(self, stamp_ns: int, values, now_ns: int) -> None:
        self.offered += 1
        f = self.fault_at(now_ns * 1e-9) if self.faults else None
        if f is not None:
            # draw only under a lossy fault, so that a delay-only fault keeps the sequence
            if f.drop >= 1.0 or (f.drop > 0.0 and self._rng.random() < f.drop):
                self.dropped += 1
                return
            if f.delay > 0.0:
                self.delayed += 1
                heapq.heappush(self._queue, (now_ns + int(round(f.delay * _NS)), stamp_ns,
                                             tuple(values)))
                return
        if stamp_ns >= self._stamp:
            self._val, self._stamp = tuple(values), stamp_ns

    def poll(self, now_ns: int):
        q = self._queue
        while q and q[0][0] <= now_ns:          # a heap by release time: O(log n) per message
            _rel, stamp, val = heapq.heappop(q)
            if stamp >= self._stamp:            # an older sample never replaces a newer
                self._val, self._stamp = val, stamp
        age = now_ns - self._stamp
        state = "fresh" if age <= self.stale_ns else ("held" if age <= self.limit_ns else "safe")
        if self._last_poll is not None:
            self.time_in[self.state] += (now_ns - self._last_poll) * 1e-9
        self._last_poll = now_ns
        if state != self.state:
            self.state = state
            self.transitions.append((now_ns, state, age * 1e-9))
        return self._val, state, age * 1e-9

    @property
    def stamp(self) -> int:
        """Stamp [ns] of the value in use (0: the initial value, before any message)."""
        return self._stamp

    @property
    def next_release(self) -> int | None:
        """When [ns] the next delayed message is due (None: nothing is waiting)."""
        return self._queue[0][0] if self._queue else None

    def counts(self) -> dict:
        return {"offered": self.offered, "dropped": self.dropped, "delayed": self.delayed,
                "queued": len(self._queue)}


# ----------------------------------------------------------------------------- after the run
def stale_intervals(events: list, t0: float, t_end: float) -> list[tuple[float, float, str]]:
    """(start, end, state) of every held or safe stretch, from one link's state events."""
    out = []
    state, since = "fresh", t0
    for ev in events:
        if ev["state"] == state:
            continue
        if state != "fresh":
            out.append((since, ev["t"], state))
        state, since = ev["state"], ev["t"]
    if state != "fresh" and t_end > since:
        out.append((since, t_end, state))
    return out


def link_summary(link_events: list, t0: float, t_end: float) -> dict:
    """Per degraded link: its faults and the seconds its receiver spent held and safe."""
    out = {}
    for ev in link_events:
        row = out.setdefault(ev["link"], {"faults": 0, "held_s": 0.0, "safe_s": 0.0})
        if ev["event"] == "fault" and ev["phase"] == "start":
            row["faults"] += 1
    for link, row in out.items():
        states = [ev for ev in link_events if ev["link"] == link and ev["event"] == "state"]
        for a, b, st in stale_intervals(states, t0, t_end):
            row[f"{st}_s"] += b - a
    return out


# ----------------------------------------------------------------------------- recording
def link_state_event(link: str, t: float, state: str, age: float, receiver: str) -> dict:
    """A receiver's change of link state, as recorded on /links/events."""
    return {"event": "state", "link": link, "t": t, "state": state, "age": age,
            "receiver": receiver}


def link_fault_event(f: LinkFault, t: float, phase: str, requested_time: float | None = None
                     ) -> dict:
    """A link fault taking effect (``phase`` = start) or ending (end), as on /links/events."""
    ev = {"event": "fault", "link": f.link, "t": t, "phase": phase, "kind": f.kind,
          "drop": f.drop, "delay": f.delay, "source": f.source,
          "duration": -1.0 if f.duration is None else f.duration}
    if requested_time is not None:
        ev["requested_time"] = requested_time
    return ev


# ----------------------------------------------------------------------------- the policy
def controller_response(ctrl, x_view, state: str, r, dt: float, safe_command):
    """The controller's answer to its state link being ``state`` (the policy above): the law on
    the value in use; adaptation only on a fresh state; the safe command once it is too old.
    Returns (ControlSample, u_c sent)."""
    s = ctrl.compute(x_view, r)
    if state == "fresh":
        ctrl.update(s, dt)
    else:
        ctrl.hold()          # adaptation frozen on a stale state (recorded as such)
    return s, (s.uc if state != "safe" else list(safe_command))


def actuator_input(uc_view: float, state: str, safe: float) -> float:
    """The u_c an actuator moves to: the command in use, or its safe command once too old."""
    return safe if state == "safe" else uc_view


class LinkSet:
    """Every link of a scenario in one process (``simulate``): the receivers plus the fault
    start/end events, taking effect at the first sample t_k >= t_f as actuator faults do."""

    def __init__(self, comm: CommConfig, m: int, x0, uc0):
        self.comm = comm
        self.state_rx = LinkReceiver("plant_to_controller", 0, comm, x0,
                                     comm.link_faults("plant_to_controller"))
        self.command_rx = [LinkReceiver(f"controller_to_actuator_{i}", i, comm, (uc0[i - 1],),
                                        comm.link_faults(f"controller_to_actuator_{i}"))
                           for i in range(1, m + 1)]
        self._active: set[int] = set()
        self.events: list[dict] = []

    def receivers(self) -> list[LinkReceiver]:
        return [self.state_rx] + self.command_rx

    def faults_at(self, t: float) -> None:
        now = {k for k, f in enumerate(self.comm.faults) if f.active(t)}
        for k in sorted(self._active - now):
            self.events.append(link_fault_event(self.comm.faults[k], t, "end"))
        for k in sorted(now - self._active):
            f = self.comm.faults[k]
            self.events.append(link_fault_event(f, t, "start", f.time))
        self._active = now

    def state_events(self) -> list[dict]:
        out = []
        for rx in self.receivers():
            role = link_receiver_role(rx.link)
            out += [link_state_event(rx.link, ns * 1e-9, st, age, role)
                    for ns, st, age in rx.transitions]
        return out


class LinkBook:
    """The link faults of a run: the schedule plus runtime requests (the fault injector).

    A request on a link takes over from its start: the fault in force then is cut short there,
    a later scheduled fault it would overlap is refused (nothing changes). ``clear`` ends the
    fault in force now (communication recovers, unlike an actuator: Remark 2 is about actuators).
    """

    def __init__(self, m: int, schedule: Iterable[LinkFault] = ()):
        self.m = m
        self.faults: list[LinkFault] = []
        for f in schedule:
            self.faults.append(f)
        check_link_faults(self.faults, m, field="link fault schedule")

    def _cut(self, f: LinkFault, t: float) -> LinkFault | None:
        """f ending at t (None if it would not have started)."""
        if t <= f.time + _EPS:
            return None
        return LinkFault(f.link, f.time, t - f.time, f.drop, f.delay, f.source)

    def request(self, fault: LinkFault, now: float) -> LinkFault:
        link_index(fault.link, self.m)
        if fault.time < now:
            fault = LinkFault(fault.link, now, fault.duration, fault.drop, fault.delay,
                              fault.source)
        kept = []
        for f in self.faults:
            if f.link == fault.link and f.time <= fault.time + _EPS < f.end:
                cut = self._cut(f, fault.time)
                if cut is not None:
                    kept.append(cut)
            else:
                kept.append(f)
        for g in kept:
            if g.link == fault.link and fault.time < g.end - _EPS and g.time < fault.end - _EPS:
                raise LinkError(f"{fault.describe()} would overlap the planned {g.describe()}; "
                                f"give a duration that ends before it")
        self.faults = kept + [fault]
        return fault

    def clear(self, link: str, now: float) -> LinkFault | None:
        """End the fault in force on ``link`` at ``now``; returns it (None if none was)."""
        link_index(link, self.m)
        for k, f in enumerate(self.faults):
            if f.link == link and f.active(now):
                cut = self._cut(f, now)
                if cut is None:
                    del self.faults[k]
                else:
                    self.faults[k] = cut
                return f
        return None

    def of(self, link: str) -> list[LinkFault]:
        return [f for f in self.faults if f.link == link]
