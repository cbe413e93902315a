"""Helpers for the node-stack tests: DDS isolation and paths (imported by test_nodes_* / e2e)."""
from __future__ import annotations

import collections
import fcntl
import itertools
import os
import tempfile
from pathlib import Path

import pytest

# the stack's Fast DDS profile (hyst_adaptive/stack/dds.py), named before any test's first Context
import hyst_adaptive.stack  # noqa: E402,F401

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / "config" / "paper_stuck.yaml"
REALTIME_CONFIG = ROOT / "config" / "paper_stuck_realtime.yaml"
#: boundary layer of the realtime end-to-end tests: those test the stack's plumbing (injection,
#: crashes, stops, links), not its control quality (bench/), and must not depend on how much
#: loop delay a loaded machine adds; tanh(z_n / 0.5) keeps the loop gain near 20/s, which
#: tolerates tens of ms of delay
TOLERANT_EPSILON = 0.5
PYTHON = ROOT / ".venv" / "bin" / "python"

_counter = itertools.count()


#: shared by every session on this machine: the system's temp dir, not the session's own
#: (conftest.py moves that under pytest's base directory)
_LOCKS = Path(os.environ.get("HYST_ADAPTIVE_SYSTEM_TMP") or tempfile.gettempdir()) \
    / "hyst_adaptive_test_domains"
_held: collections.deque = collections.deque()      # (domain, fd) this process holds


def fresh_domain() -> int:
    """A ROS_DOMAIN_ID in 1..100 that no other test process on this machine is using.

    Domains are the only isolation between runs on one host, and two pytest sessions (two
    checkouts, CI beside a developer) once picked the same id and talked to each other. Each
    id is taken with an exclusive flock on a file under the temp directory, held until this
    process has taken four more (tests run one after another) or exits. The search starts at
    a pid-derived id so that sessions rarely contend.
    (Ids >= 102 fall into this machine's ephemeral port range; 233 crashes create_node.)
    """
    _LOCKS.mkdir(exist_ok=True)
    start = os.getpid() * 7 + 13 * next(_counter)
    for i in range(100):
        dom = 1 + (start + i) % 100
        fd = os.open(_LOCKS / f"{dom}.lock", os.O_CREAT | os.O_RDWR, 0o666)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)   # also refuses ids we hold
        except OSError:
            os.close(fd)
            continue
        _held.append((dom, fd))
        while len(_held) > 5:
            os.close(_held.popleft()[1])                     # closing releases the lock
        return dom
    raise RuntimeError(f"no free ROS_DOMAIN_ID in 1..100 (locks in {_LOCKS})")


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
    from hyst_adaptive.stack.base import make_executor, release_executor
    ex = make_executor("events", ctx)
    for n in list(nodes) + list(extra):
        ex.add_node(n)
    try:
        ex.spin_until_future_complete(nodes[-1].done, timeout_sec=timeout)
        done = nodes[-1].done.done()
    finally:
        for n in nodes:
            n.close()
        release_executor(ex)    # before the nodes go (base.release_executor)
        for n in list(nodes) + list(extra):
            n.destroy_node()
    return done


def composed_lockstep(ctx, sc, out, before_spin=None, timeout=60.0, node_params=None):
    """Build and run the lockstep stack for ``sc`` in-process, recording to ``out``;
    ``before_spin({role: node})`` may act on the nodes before the run; ``node_params`` as
    ``launch --param`` gives them ({"fault_injector": {"allow_repair": True}})."""
    from hyst_adaptive.stack.launcher import build_composed
    common = {"scenario": str(CONFIG), "mode": "lockstep", "executor": "events",
              "dt": sc.simulation.dt, "duration": sc.simulation.duration,
              "startup_timeout": 20.0}
    nodes = build_composed(sc, CONFIG, out, common, node_params or {}, ctx)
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


def set_parameters(node: str, values: dict, timeout: float = 60.0) -> bool:
    """``ros2 param set`` from the test process: set ``values`` on the running ``node`` (a fully
    qualified name) through its parameter services, from a private Context on this process's
    domain; True if every one was accepted."""
    import rclpy
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node
    from rclpy.parameter import Parameter
    from rclpy.parameter_client import AsyncParameterClient

    from hyst_adaptive.stack.base import release_executor
    ctx = Context()
    rclpy.init(context=ctx)
    try:
        n = Node("test_parameter_client", context=ctx)
        client = AsyncParameterClient(n, node)
        if not client.wait_for_services(timeout_sec=timeout):
            return False
        fut = client.set_parameters([Parameter(k, value=v) for k, v in values.items()])
        ex = SingleThreadedExecutor(context=ctx)
        ex.add_node(n)
        ex.spin_until_future_complete(fut, timeout_sec=timeout)
        ok = fut.done() and all(r.successful for r in fut.result().results)
        release_executor(ex)    # before the nodes go (base.release_executor)
        n.destroy_node()
        return ok
    finally:
        rclpy.try_shutdown(context=ctx)


def tolerant_realtime_config(tmp_path, changes=None) -> Path:
    """``paper_stuck_realtime.yaml`` with the delay-tolerant boundary layer (TOLERANT_EPSILON)
    and ``changes`` (a dict merged into the scenario), written under ``tmp_path``."""
    import yaml
    d = yaml.safe_load(REALTIME_CONFIG.read_text())
    d["controller"]["sign"] = {"mode": "tanh", "epsilon": TOLERANT_EPSILON}
    for key, value in (changes or {}).items():
        if isinstance(value, dict) and isinstance(d.get(key), dict):
            d[key].update(value)
        else:
            d[key] = value
    path = tmp_path / "realtime_tolerant.yaml"
    path.write_text(yaml.safe_dump(d, sort_keys=False))
    return path


def plan_message(sc, horizon: int, faults=(), requested=None):
    """A /faults/plan message as the injector publishes it (lockstep grid): ``faults``
    (core ``Fault``s) accepted in order, samples up to ``horizon`` released."""
    from hyst_adaptive import record as R
    from hyst_adaptive.core.faultplan import FaultPlan
    from hyst_adaptive.stack import messages as M
    plan = FaultPlan(sc.m, sc.simulation.dt, horizon=horizon)
    for f in faults:
        plan.request(f, requested=requested)
    return M.diag_array(0, R.plan_statuses(plan))


def short_recording(tmp_path_factory, name: str, duration: float) -> Path:
    """A recording of ``simulate`` on the short paper scenario (analysis/synth.py), for module
    fixtures of tests that need a real file to read."""
    from hyst_adaptive.analysis.synth import short_scenario, simulate_to
    path = tmp_path_factory.mktemp(name) / "run.mcap"
    simulate_to(path, short_scenario(duration=duration))
    return path

