"""The template JointState encoder must produce exactly rosbags' CDR bytes."""
import numpy as np
import pytest

from hyst_adaptive.record import JOINT_STATE, JointStateEncoder, joint_state, typestore


@pytest.mark.parametrize("names", [["u", "v"], ["x1"], ["theta_hat_1", "kappa_hat_1", "D_hat"],
                                   [f"y_r_d{k}" for k in range(7)]])
@pytest.mark.parametrize("ns", [0, 1, 999_999_999, 1_000_000_000, 20_000_000_000, 2**31 * 10**9 - 1])
def test_template_encoder_matches_rosbags(names, ns):
    rng = np.random.default_rng(len(names) + ns % 97)
    values = rng.normal(scale=1e3, size=len(names)).tolist()
    ref = typestore().serialize_cdr(joint_state(ns, names, values), JOINT_STATE).tobytes()
    assert JointStateEncoder(names).encode(ns, values) == ref


def test_template_encoder_roundtrip_decodes_values():
    enc = JointStateEncoder(["a", "b"])
    msg = typestore().deserialize_cdr(enc.encode(3_500_000_000, [1.25, -2.5]), JOINT_STATE)
    assert (msg.header.stamp.sec, msg.header.stamp.nanosec) == (3, 500_000_000)
    assert list(msg.name) == ["a", "b"]
    np.testing.assert_array_equal(msg.position, [1.25, -2.5])
