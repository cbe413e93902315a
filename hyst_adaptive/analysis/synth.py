"""Small recordings for tests and benchmarks: short simulations, and synthetic node-stack-like
recordings with wall-clock publish/receive stamps (to exercise the timing analysis)."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from hyst_adaptive.core.timebase import time_ns
from hyst_adaptive.record import (CLOCK, DIAGNOSTIC_ARRAY, JOINT_STATE, TOPIC_CLOCK, TOPIC_COMMAND,
                                  TOPIC_ESTIMATES, TOPIC_FAULT_EVENTS, TOPIC_REFERENCE,
                                  TOPIC_STATE, TOPIC_TRACKING_ERROR, RecordingWriter,
                                  actuator_topic, clock_message, diagnostic_array,
                                  fault_event_status, is_actuator_topic, joint_state,
                                  signal_names, typestore)

__all__ = ["short_scenario", "earlier_realisation", "simulate_to", "write_stamped", "drop_messages"]


def short_scenario(config="config/paper_stuck.yaml", duration=4.0, dt=0.002, faults=None,
                   **changes):
    from hyst_adaptive.core.config import load_scenario
    sc = load_scenario(config)
    kw = dict(duration=duration, dt=dt)
    if faults is not None:
        kw["faults"] = faults
    kw.update(changes)
    return sc.replace(**kw)


def earlier_realisation(sc):
    """``sc`` with the default realisation shipped until 2026-12-15 (tanh eps 0.005, dead zone
    |z_n| <= 0.0025 on every law: a command that chatters at dt = 2 ms). Tests whose tolerances
    and file layout were calibrated on it pin it, so that they keep testing the analysis and not
    the shipped tuning (docs/adaptation.md)."""
    c = sc.to_dict()["controller"]
    c["sign"] = {"mode": "tanh", "epsilon": 0.005}
    c["robust"] = {"dead_zone": 0.0025, "dead_zone_on": "z_n"}
    return sc.replace(controller=c)


def simulate_to(path, scenario):
    """Simulate ``scenario`` and write the recording; returns the SimResult."""
    from hyst_adaptive.record import write_simulation
    from hyst_adaptive.core.simulator import simulate
    res = simulate(scenario)
    write_simulation(res, path)
    return res


def write_stamped(path, result, state_lat=1e-4, cmd_lat=3e-4, out_lat=5e-4, recv_lat=2e-4,
                  jitter=5e-5, drop=(), duplicate=(), seed=0, t0_wall=1_700_000_000.0,
                  source="synthetic-realtime", mode="realtime", topics=None,
                  node_stamps=False):
    """Write ``result`` (a SimResult) like a realtime node-stack recording would look:
    header.stamp = sample time t_k; MCAP publish_time = wall time at which the node published
    (t0_wall + t_k + latency + jitter); log_time = publish_time + recv_lat (recorder receive).
    ``drop``: sample indices whose messages are missing on every topic; ``duplicate``: sample
    indices recorded twice. ``topics``: restrict to these topics (to make a bag lacking one).

    ``node_stamps``: like the realtime node stack's recorder instead: every message stamped by
    its sender with the run time at which it published (t_k + latency + jitter), MCAP
    publish_time = that stamp, log_time = receive time on the same clock (stamp + recv_lat)."""
    rng = np.random.default_rng(seed)
    sc = result.scenario
    n, m, p = sc.n, sc.m, sc.p
    names = signal_names(n, m, p)
    ser = typestore().serialize_cdr
    w = RecordingWriter(path, sc.to_dict(), source, extra={"dt": sc.simulation.dt,
                                                           "mode": mode})
    ev_by_step = {}
    for ev in result.events:
        ev_by_step.setdefault(ev["step"], []).append(ev)
    drop, duplicate = set(drop), set(duplicate)
    wall0 = int(round(t0_wall * 1e9))

    tick = {}

    def put(topic, dtype, msg, ns, lat):
        if topics is not None and topic not in topics:
            return
        if node_stamps:
            # one stamp per node and tick (a node publishes all its topics with one stamp)
            key = (ns, lat, topic if is_actuator_topic(topic) else "")
            if key not in tick:
                tick[key] = ns + int(round((lat + abs(rng.normal(0, jitter))) * 1e9))
            pub = tick[key]
            st = msg.clock if dtype == CLOCK else msg.header.stamp
            st.sec, st.nanosec = pub // 1_000_000_000, pub % 1_000_000_000
        else:
            pub = wall0 + ns + int(round((lat + abs(rng.normal(0, jitter))) * 1e9))
        w.write_raw(topic, dtype, ser(msg, dtype).tobytes(), pub + int(recv_lat * 1e9), pub)

    try:
        for k in range(result.samples):
            if k in drop:
                continue
            for _rep in range(2 if k in duplicate else 1):
                ns = time_ns(result.t[k])
                put(TOPIC_CLOCK, CLOCK, clock_message(ns), ns, 0.0)
                put(TOPIC_REFERENCE, JOINT_STATE,
                    joint_state(ns, names[TOPIC_REFERENCE], result.r[k]), ns, cmd_lat)
                put(TOPIC_STATE, JOINT_STATE, joint_state(ns, names[TOPIC_STATE], result.x[k]),
                    ns, state_lat)
                put(TOPIC_TRACKING_ERROR, JOINT_STATE,
                    joint_state(ns, names[TOPIC_TRACKING_ERROR], result.z[k]), ns, cmd_lat)
                put(TOPIC_COMMAND, JOINT_STATE, joint_state(ns, names[TOPIC_COMMAND],
                                                            result.uc[k]), ns, cmd_lat)
                if _rep == 0:
                    for ev in ev_by_step.get(k, ()):
                        put(TOPIC_FAULT_EVENTS, DIAGNOSTIC_ARRAY,
                            diagnostic_array(ns, [fault_event_status(ev)]), ns, cmd_lat)
                for i in range(m):
                    put(actuator_topic(i + 1), JOINT_STATE,
                        joint_state(ns, ("u", "v"), (result.u[k, i], result.v[k, i])), ns,
                        out_lat)
                put(TOPIC_ESTIMATES, JOINT_STATE,
                    joint_state(ns, names[TOPIC_ESTIMATES], result.estimates[k]), ns, cmd_lat)
    finally:
        w.close({"complete": "true", "diverged_at": None, "samples": result.samples})
    return Path(path)


def drop_messages(src, dst, drop: dict, close_dropped: dict | None = None):
    """Copy the recording ``src`` to ``dst`` without some messages, as the node stack's recorder
    leaves a file when its queue overflows (slow disk): ``drop`` = {topic: per-topic message
    indices (0-based, file order) or a predicate ``f(k) -> bool``}. The end record keeps the
    original keys and counts the drops like the recorder (``dropped_messages``,
    ``dropped_by_topic`` as JSON, ``received_messages`` = written + dropped); ``close_dropped``
    adds drops that left no gap (counted only, as at the recorder's close). Returns ``dst``."""
    import json

    from mcap.writer import CompressionType, Writer as McapWriter

    from hyst_adaptive.record import END_METADATA_NAME, METADATA_NAME, msgdef
    from hyst_adaptive.record import read_recording, read_raw_messages
    raw = read_raw_messages(src)
    end = dict(read_recording(src).end or {})
    sel = {t: (d if callable(d) else set(d).__contains__) for t, d in drop.items()}
    unknown = [t for t in sel if t not in raw.types]
    if unknown:
        raise ValueError(f"drop_messages: {src} has no topic(s) {', '.join(unknown)}")
    dropped = {t: int(v) for t, v in (close_dropped or {}).items()}
    written = 0
    with open(dst, "wb") as fh:
        w = McapWriter(fh, chunk_size=1 << 20, compression=CompressionType.ZSTD)
        w.start(profile="ros2", library="hyst_adaptive synth.drop_messages")
        w.add_metadata(METADATA_NAME, raw.metadata)
        sch, chans, seen = {}, {}, {}
        for lg, pb, topic, data in raw.messages:
            k = seen[topic] = seen.get(topic, -1) + 1
            if topic in sel and sel[topic](k):
                dropped[topic] = dropped.get(topic, 0) + 1
                continue
            dt = raw.types[topic]
            if dt not in sch:
                sch[dt] = w.register_schema(dt, "ros2msg", msgdef(dt).encode())
            if topic not in chans:
                chans[topic] = w.register_channel(topic, "cdr", sch[dt])
            w.add_message(chans[topic], log_time=lg, publish_time=pb, data=data,
                          sequence=written)
            written += 1
        total = sum(dropped.values())
        end.update({"dropped_messages": str(total),
                    "dropped_by_topic": json.dumps(dropped, sort_keys=True),
                    "received_messages": str(written + total)})
        w.add_metadata(END_METADATA_NAME, end)
        w.finish()
    return Path(dst)
