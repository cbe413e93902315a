"""Codecs of the event topics: fault events, link events and the fault plan, as statuses.

A status is ``Status(level, name, message, hardware_id, values)``, the fields of a
diagnostic_msgs/DiagnosticStatus with ``values`` as (key, value) strings. The node stack turns a
status into an rclpy message and back (stack/messages.py), the writer into a rosbags one
(``diagnostic_array``); the reader decodes the CDR itself. So each event and the plan have one
encoding, written here once:

* /faults/events: one status per failure (kind ``stuck`` or ``loss``) or test-rig repair (kind
  ``repair``) taking effect (``fault_event_status`` / ``fault_event_from_values``);
* /links/events: link fault start/end and receiver state changes (``link_event_*``);
* /faults/plan: the injector's cumulative plan, status[0] the release horizon, then one status
  per accepted failure and one per link fault (``plan_statuses`` / ``plan_from_statuses``).
"""
from __future__ import annotations

from typing import Iterable, NamedTuple

from hyst_adaptive.core.failure import Fault
from hyst_adaptive.core.faultplan import FaultPlan, PlanEntry
from hyst_adaptive.core.links import STATE_LEVEL, LinkFault
from hyst_adaptive.record.cdr import header, typestore
from hyst_adaptive.record.topics import DIAGNOSTIC_ARRAY

__all__ = ["Status", "fault_event_status", "fault_event_values", "fault_event_from_values",
           "link_event_status", "link_event_values", "link_event_from_values",
           "plan_statuses", "plan_from_statuses", "diagnostic_array", "FAULT_EVENT_LEVEL"]


class Status(NamedTuple):
    level: int
    name: str
    message: str
    hardware_id: str
    values: list


def _text(v) -> str:
    return repr(float(v)) if isinstance(v, float) else str(v)


# ----------------------------------------------------------------------------- fault events
_FAULT_KEYS = ("actuator", "kind", "value", "rho", "u_stuck", "source", "requested_time", "step")
#: ERROR for a total failure, WARN for a partial loss, OK for a repair
FAULT_EVENT_LEVEL = {"stuck": 2, "loss": 1, "repair": 0}


def fault_event_values(ev: dict) -> list[tuple[str, str]]:
    """The key/value pairs of one fault event status (docs/recording.md)."""
    return [(k, _text(ev[k])) for k in _FAULT_KEYS if k in ev]


def fault_event_from_values(kvs: dict) -> dict:
    """The typed fault event from a status's key/value strings (inverse of fault_event_values)."""
    ev = dict(kvs)
    for key in ("actuator", "step"):
        if key in ev:
            ev[key] = int(ev[key])
    for key in ("value", "rho", "u_stuck", "requested_time"):
        if key in ev:
            ev[key] = float(ev[key])
    return ev


def fault_event_status(ev: dict) -> Status:
    kind = ev["kind"]
    what = {"stuck": f"stuck at {ev['u_stuck']:g}",
            "loss": f"partial loss of effectiveness rho={ev['rho']:g}",
            "repair": "repaired (test rig): back to normal"}[kind]
    hw = f"actuator_{ev['actuator']}"
    return Status(FAULT_EVENT_LEVEL[kind], hw, f"{what} ({ev['source']})", hw,
                  fault_event_values(ev))


# ----------------------------------------------------------------------------- link events
#: key order of a /links/events status; "event" is "fault" (injector) or "state" (receiver)
_LINK_EVENT_KEYS = ("event", "link", "phase", "kind", "drop", "delay", "duration", "source",
                    "requested_time", "state", "age", "receiver")
_LINK_EVENT_FLOATS = ("drop", "delay", "duration", "requested_time", "age")


def link_event_values(ev: dict) -> list[tuple[str, str]]:
    """The key/value pairs of one /links/events status (docs/recording.md)."""
    return [(k, repr(float(ev[k])) if k in _LINK_EVENT_FLOATS else str(ev[k]))
            for k in _LINK_EVENT_KEYS if k in ev]


def link_event_from_values(kvs: dict) -> dict:
    ev = dict(kvs)
    for key in _LINK_EVENT_FLOATS:
        if key in ev:
            ev[key] = float(ev[key])
    return ev


def link_event_status(ev: dict) -> Status:
    if ev["event"] == "fault":
        what = ("outage" if ev["kind"] == "outage" else
                f"drop {ev['drop']:g}, delay {ev['delay'] * 1e3:g} ms")
        return Status(1 if ev["phase"] == "start" else 0, ev["link"],
                      f"link fault {ev['phase']}: {what} ({ev['source']})", "fault_injector",
                      link_event_values(ev))
    return Status(STATE_LEVEL.get(ev["state"], 1), ev["link"],
                  f"{ev['state']} (input {ev['age'] * 1e3:.1f} ms old)", ev["receiver"],
                  link_event_values(ev))


# ----------------------------------------------------------------------------- the plan
_LINK_PLAN = "link:"
_PLAN_HEAD = "fault_injector/plan"


def plan_statuses(plan: FaultPlan, link_faults: Iterable[LinkFault] = ()) -> list[Status]:
    """The plan as statuses: the head (horizon, generation), each entry, each link fault.

    Each message holds everything, so a latched depth-1 topic is enough and a late joiner is
    never missing a fault; one writer and reliable delivery keep plans in order.
    """
    out = [Status(0, _PLAN_HEAD, "plan", "fault_injector",
                  [("horizon_step", str(plan.horizon)), ("generation", str(plan.generation)),
                   ("grid", "true" if plan.grid else "false")])]
    for e in plan.entries:
        f = e.fault
        vals = [("actuator", str(f.actuator)), ("kind", f.kind), ("rho", _text(f.rho)),
                ("u_stuck", _text(f.u_stuck)), ("source", f.source),
                ("fault_time", _text(f.time)), ("requested_time", _text(e.requested_time)),
                ("time", _text(e.time)), ("step", str(e.step))]
        if e.repaired:
            vals += [("repaired_step", str(e.repaired_step)),
                     ("repaired_time", _text(e.repaired_time))]
        out.append(Status(0, f"actuator_{f.actuator}", f.kind, f"actuator_{f.actuator}", vals))
    for lf in link_faults:
        out.append(Status(0, _LINK_PLAN + lf.link, lf.kind, "fault_injector",
                          [("link", lf.link), ("time", _text(float(lf.time))),
                           ("duration", _text(-1.0 if lf.duration is None
                                              else float(lf.duration))),
                           ("drop", _text(float(lf.drop))), ("delay", _text(float(lf.delay))),
                           ("source", lf.source)]))
    return out


def plan_from_statuses(statuses: Iterable[Status], m: int, dt: float
                       ) -> tuple[FaultPlan, list[LinkFault]]:
    """The plan the injector published (inverse of ``plan_statuses``); entries are taken as they
    are (the injector validated them)."""
    statuses = list(statuses)
    head = dict(statuses[0].values)
    plan = FaultPlan(m, dt, grid=head.get("grid", "true") == "true",
                     horizon=int(head["horizon_step"]))
    links = []
    for st in statuses[1:]:
        v = dict(st.values)
        if st.name.startswith(_LINK_PLAN):
            dur = float(v["duration"])
            links.append(LinkFault(v["link"], float(v["time"]), None if dur < 0 else dur,
                                   float(v["drop"]), float(v["delay"]), v["source"]))
            continue
        fault = Fault(int(v["actuator"]), float(v["fault_time"]), float(v["rho"]),
                      float(v["u_stuck"]), v["source"])
        plan.entries.append(PlanEntry(
            fault=fault, step=int(v["step"]), time=float(v["time"]),
            requested_time=float(v["requested_time"]),
            repaired_step=int(v["repaired_step"]) if "repaired_step" in v else None,
            repaired_time=float(v["repaired_time"]) if "repaired_time" in v else None))
    plan.generation = int(head["generation"])
    return plan, links


# ----------------------------------------------------------------------------- as messages
def diagnostic_array(ns: int, statuses: Iterable[Status]):
    """A rosbags diagnostic_msgs/DiagnosticArray of ``statuses`` stamped ``ns`` (the writer's
    encoding of an event)."""
    types = typestore().types
    kv = types["diagnostic_msgs/msg/KeyValue"]
    ds = types["diagnostic_msgs/msg/DiagnosticStatus"]
    return types[DIAGNOSTIC_ARRAY](header=header(ns), status=[
        ds(level=st.level, name=st.name, message=st.message, hardware_id=st.hardware_id,
           values=[kv(key=k, value=v) for k, v in st.values]) for st in statuses])
