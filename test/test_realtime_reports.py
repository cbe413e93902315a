"""What a realtime node spends per period on bookkeeping: its /diagnostics reports of link-state
changes (at most every REPORT_INTERVAL, a new state and ERROR at once) and its driven input's
watchdog (coarse, and at dt only while there is more to do). In-process on a private Context;
the wall clock is not waited on: the report time is set, the watchdog's input is called."""
from __future__ import annotations

import pytest

rclpy = pytest.importorskip("rclpy")
from rclpy.parameter import Parameter  # noqa: E402

from hyst_adaptive.core.config import load_scenario  # noqa: E402
from stack_support import CONFIG, ctx  # noqa: E402,F401  (ctx: fixture)

pytestmark = pytest.mark.timeout(120)


@pytest.fixture()
def actuator(ctx):
    from hyst_adaptive.stack.actuator_node import ActuatorNode
    sc = load_scenario(CONFIG).replace(duration=3.0)
    params = [Parameter(k, value=v) for k, v in
              {"scenario": str(CONFIG), "mode": "realtime", "duration": 3.0,
               "index": 1}.items()]
    node = ActuatorNode(index=1, scenario=sc, context=ctx, parameter_overrides=params)
    published = []
    real = node.publish_diagnostics

    def counted(extra=None):
        published.append((node.state, node.level, node.detail))
        real(extra)
    node.publish_diagnostics = counted
    try:
        yield node, published
    finally:
        node.destroy_node()


def test_link_state_flapping_is_reported_at_most_every_interval(actuator):
    from hyst_adaptive.stack.base import ERROR, OK, WARN
    node, published = actuator
    node.set_state("running", OK, "run started")               # a new state: at once
    assert published[-1] == ("running", OK, "run started")
    n = len(published)
    for _ in range(50):                                          # a loaded loop's flapping
        node.set_state("running", WARN, "link controller_to_actuator_1 held")
        node.set_state("running", OK, "link controller_to_actuator_1 fresh")
    node.set_state("running", WARN, "link controller_to_actuator_1 held")
    assert len(published) == n and node._report_due             # deferred, not lost
    node._last_diag -= node.REPORT_INTERVAL                      # the interval has passed
    node._wall_tick()
    assert published[-1] == ("running", WARN, "link controller_to_actuator_1 held")
    assert len(published) == n + 1 and not node._report_due     # the latest one, once
    node.set_state("running", ERROR, "link controller_to_actuator_1 too old")
    assert published[-1][1] == ERROR                             # ERROR: at once
    node.set_state("finished", OK, "done")
    assert published[-1][0] == "finished"                        # a new state: at once


def test_the_fine_watchdog_runs_only_while_the_link_is_not_fresh(actuator):
    node, _published = actuator
    driven = node.driven
    node.epoch_ns = 0
    driven.start_watchdog()
    coarse = driven._coarse
    # every stale_after (3 dt = 3 ms), but at least 10 ms
    assert coarse.timer_period_ns == max(int(round(driven.comm.stale_after * 1e9)), 10_000_000)
    assert driven._fine is None and not driven._fine_on
    ms = 1_000_000
    driven.rx.offer(1 * ms, (0.5,), 1 * ms)
    driven._deliver(1 * ms)
    assert driven.rx.state == "fresh" and not driven._fine_on
    driven._deliver(20 * ms, watchdog=True)                      # no sample for 19 ms: held
    assert driven.rx.state == "held" and driven._fine_on
    assert driven._fine.timer_period_ns == node.dt_ns and not driven._fine.is_canceled()
    driven.rx.offer(21 * ms, (0.6,), 21 * ms)                    # a fresh sample again
    driven._deliver(21 * ms)
    assert driven.rx.state == "fresh" and not driven._fine_on and driven._fine.is_canceled()
    driven._deliver(40 * ms, watchdog=True)                      # held again: armed again
    assert driven._fine_on and not driven._fine.is_canceled()
    driven.stop_watchdog()
    assert coarse.is_canceled() and driven._coarse is None and not driven._fine_on


def test_a_sample_older_than_the_safe_value_already_sent_is_not_answered(actuator):
    """A stalled link catching up: the watchdog sent the safe command stamped at its own time;
    the stale sample that arrives next is stamped before that and is not answered (the plant
    would reject a command that goes back in time); the next new sample is answered."""
    node, _published = actuator
    driven = node.driven
    node.epoch_ns = 0
    answered = []
    real = driven.on_sample

    def record(ns, t, h, value, state):
        answered.append((ns - node.stamp_offset, state))
        real(ns, t, h, value, state)
    driven.on_sample = record
    ms = 1_000_000
    hold = driven.comm.stale_after + driven.comm.hold_for
    driven.rx.offer(1 * ms, (0.5,), 1 * ms)
    driven._deliver(1 * ms)
    safe_at = int(round((hold + 0.01) * 1e9))                    # nothing came since 1 ms
    driven._deliver(safe_at, watchdog=True)
    assert driven.rx.state == "safe" and answered[-1] == (safe_at, "safe")
    late = safe_at - 2 * ms                                      # stamped before the safe value
    driven.rx.offer(late, (0.6,), safe_at + 1 * ms)
    driven._deliver(safe_at + 1 * ms)
    assert answered[-1] == (safe_at, "safe") and driven.superseded == 1
    assert node.driven.values()["link_superseded"] == 1
    newer = safe_at + 2 * ms                                     # the stream resumes
    driven.rx.offer(newer, (0.7,), newer)
    driven._deliver(newer)
    assert answered[-1] == (newer, "fresh")
    stamps = [ns for ns, _ in answered]
    assert stamps == sorted(stamps) and len(set(stamps)) == len(stamps)
