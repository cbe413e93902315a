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
