"""Helpers for the node-stack tests: DDS isolation and paths (imported by test_nodes_* / e2e)."""
from __future__ import annotations

import itertools
import os
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / "config" / "paper_stuck.yaml"
PYTHON = ROOT / ".venv" / "bin" / "python"

_counter = itertools.count()


def fresh_domain() -> int:
    """A ROS_DOMAIN_ID in 1..100 unique within this pytest process, derived from its pid.

    (Ids >= 102 fall into this machine's ephemeral port range; 233 crashes create_node.)
    """
    return 1 + (os.getpid() * 7 + 13 * next(_counter)) % 100


def isolate(monkeypatch) -> int:
    dom = fresh_domain()
    monkeypatch.setenv("ROS_DOMAIN_ID", str(dom))
    monkeypatch.setenv("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    monkeypatch.delenv("ROS_LOCALHOST_ONLY", raising=False)
    return dom


def env_for(domain: int) -> dict:
    env = dict(os.environ)
    env.update(ROS_DOMAIN_ID=str(domain), ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST")
    env.pop("ROS_LOCALHOST_ONLY", None)
    return env


@pytest.fixture
def ctx(monkeypatch):
    """A private, initialised rclpy Context on an isolated domain; always shut down."""
    import rclpy
    from rclpy.context import Context
    isolate(monkeypatch)
    c = Context()
    rclpy.init(context=c)
    try:
        yield c
    finally:
        rclpy.try_shutdown(context=c)


def spin_composed(ctx, nodes, extra=(), timeout=60.0):
    """Spin a composed stack (launcher.build_composed, the recorder last) plus ``extra`` nodes on
    one EventsExecutor until the recorder is done; always closes and destroys every node.
    Returns whether the recorder finished."""
    from hyst_adaptive.nodes.base import make_executor
    ex = make_executor("events", ctx)
    for n in list(nodes) + list(extra):
        ex.add_node(n)
    try:
        ex.spin_until_future_complete(nodes[-1].done, timeout_sec=timeout)
        done = nodes[-1].done.done()
    finally:
        for n in nodes:
            n.close()
        ex.shutdown()
        for n in list(nodes) + list(extra):
            n.destroy_node()
    return done


def composed_lockstep(ctx, sc, out, before_spin=None, timeout=60.0):
    """Build and run the lockstep stack for ``sc`` in-process, recording to ``out``;
    ``before_spin({role: node})`` may act on the nodes before the run."""
    from hyst_adaptive.launcher import build_composed
    common = {"scenario": str(CONFIG), "mode": "lockstep", "executor": "events",
              "dt": sc.simulation.dt, "duration": sc.simulation.duration,
              "startup_timeout": 20.0}
    nodes = build_composed(sc, CONFIG, out, common, {}, ctx)
    if before_spin is not None:
        try:
            before_spin({n.role: n for n in nodes})
        except BaseException:
            for n in nodes:
                n.close()
                n.destroy_node()
            raise
    assert spin_composed(ctx, nodes, timeout=timeout), [f"{n.role}: {n.state} {n.detail}"
                                                        for n in nodes]
    return nodes
