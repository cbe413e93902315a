"""Property-based tests (hypothesis) of the nodes' message validation (no ROS needed).

``hyst_adaptive.record.cdr.InputCheck`` / ``decode_checked``, the one place the nodes check
inputs: random bytes, random float vectors and names are accepted exactly when valid, and
otherwise raise ``RejectedInput`` with a reason of ``REJECT_REASONS`` and a non-empty detail.
(The properties of the scenario and fault rules are in test_properties.py.)

Bounded: at most 200 examples per test, no deadline (the machine is shared).
"""
from __future__ import annotations

import math
import struct

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

pytestmark = pytest.mark.timeout(120)

SETTINGS = settings(max_examples=200, deadline=None, derandomize=True,
                    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])

from hyst_adaptive.record import cdr as M  # noqa: E402
from hyst_adaptive.record import JointStateEncoder  # noqa: E402

NAMES = ["theta_hat_1", "kappa_hat_1", "kappa_hat_2_1", "kappa_hat_2_2", "D_hat", "b_hat"]
CHECK = M.InputCheck("/controller/estimates", NAMES)
GOOD = JointStateEncoder(NAMES).encode(1_500_000_000, [0.5] * len(NAMES))
FLOATS = st.floats(allow_nan=True, allow_infinity=True, width=64)


def _reject_ok(exc):
    assert isinstance(exc, M.RejectedInput)
    assert exc.reason in M.REJECT_REASONS and exc.detail.strip(), repr(exc)
    assert str(exc).startswith(exc.reason + ": ")


@SETTINGS
@given(st.binary(max_size=300))
def test_random_bytes_are_rejected_with_a_reason(data):
    for blob in (data, b"\x00\x01\x00\x00" + data, GOOD[:12] + data):
        try:
            ns, vals = CHECK.decode(blob)
        except M.RejectedInput as exc:
            _reject_ok(exc)
        else:          # it happened to be a valid JointState with exactly these names
            assert len(vals) == len(NAMES) and all(math.isfinite(v) for v in vals)


@SETTINGS
@given(st.data())
def test_corrupted_valid_messages_never_crash(data):
    blob = bytearray(GOOD)
    for _ in range(data.draw(st.integers(min_value=1, max_value=4))):
        how = data.draw(st.sampled_from(["flip", "truncate", "extend"]))
        if how == "flip" and blob:
            i = data.draw(st.integers(min_value=0, max_value=len(blob) - 1))
            blob[i] = data.draw(st.integers(min_value=0, max_value=255))
        elif how == "truncate":
            del blob[data.draw(st.integers(min_value=0, max_value=len(blob))):]
        else:
            blob += data.draw(st.binary(max_size=16))
    try:
        ns, vals = CHECK.decode(bytes(blob))
    except M.RejectedInput as exc:
        _reject_ok(exc)
    else:
        assert len(vals) == len(NAMES) and all(math.isfinite(v) for v in vals)


@SETTINGS
@given(st.lists(FLOATS, min_size=len(NAMES), max_size=len(NAMES)),
       st.integers(min_value=0, max_value=2 ** 31 - 1),
       st.integers(min_value=0, max_value=10 ** 9 - 1))
def test_vectors_are_accepted_iff_finite(values, sec, nsec):
    ns = sec * 10 ** 9 + nsec
    fast = JointStateEncoder(NAMES).encode(ns, values)
    from rclpy.serialization import serialize_message
    from sensor_msgs.msg import JointState
    msg = JointState()
    msg.header.stamp.sec, msg.header.stamp.nanosec = sec, nsec
    msg.header.frame_id = "other"
    msg.name, msg.position = NAMES, values
    slow = serialize_message(msg)             # rclpy's bytes: another layout, the general path
    for blob in (fast, slow):
        try:
            got_ns, got = CHECK.decode(blob)
        except M.RejectedInput as exc:
            _reject_ok(exc)
            assert exc.reason == "nonfinite"
            assert not all(math.isfinite(v) for v in values)
            bad = next(n for n, v in zip(NAMES, values) if not math.isfinite(v))
            assert exc.detail.startswith(bad + " = ")            # names the offending value
        else:
            assert all(math.isfinite(v) for v in values)
            assert got_ns == ns
            assert struct.pack(f"<{len(got)}d", *got) == struct.pack(f"<{len(values)}d", *values)


NAME_POOL = st.sampled_from(NAMES + ["x1", "u", "v", "", "theta_hat_2", "b_hat "])


@SETTINGS
@given(st.lists(NAME_POOL, max_size=8), st.data())
def test_names_are_accepted_iff_exactly_the_expected_ones(names, data):
    values = data.draw(st.lists(st.floats(min_value=-1e6, max_value=1e6), min_size=len(names),
                                max_size=len(names)))
    from rclpy.serialization import serialize_message
    from sensor_msgs.msg import JointState
    msg = JointState()
    msg.name, msg.position = names, values
    blobs = [serialize_message(msg)]
    if all(names):
        blobs.append(JointStateEncoder(names).encode(0, values))
    for blob in blobs:
        try:
            CHECK.decode(blob)
        except M.RejectedInput as exc:
            _reject_ok(exc)
            assert names != NAMES
            assert exc.reason == ("length" if len(names) != len(NAMES) else "names")
        else:
            assert names == NAMES


@SETTINGS
@given(st.integers(min_value=0, max_value=10 ** 12), st.one_of(st.none(), st.integers(
    min_value=0, max_value=10 ** 12)), st.integers(min_value=0, max_value=10 ** 12),
    st.integers(min_value=0, max_value=10 ** 10), st.integers(min_value=0, max_value=1000))
def test_stamp_rules(ns, newest, now, future, step):
    blob = JointStateEncoder(NAMES).encode(ns, [0.0] * len(NAMES))
    try:
        got, _ = M.decode_checked(CHECK, blob, newest_ns=newest, now_ns=now, future_ns=future)
    except M.RejectedInput as exc:
        _reject_ok(exc)
        assert (exc.reason == "past" and ns < newest) or (exc.reason == "future"
                                                           and ns > now + future)
    else:
        assert got == ns and (newest is None or ns >= newest) and ns <= now + future
    dt_ns = 1_000_000
    try:
        M.decode_checked(CHECK, blob, expected_step=step, dt_ns=dt_ns)
    except M.RejectedInput as exc:
        _reject_ok(exc)
        assert exc.reason == "step" and round(ns / dt_ns) != step
    else:
        assert round(ns / dt_ns) == step
