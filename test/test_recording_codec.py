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


@pytest.mark.parametrize("ns", [0, 1, 5_000_000_123, 2**31 * 10**9 - 1])
def test_clock_encoder_matches_rosbags(ns):
    from hyst_adaptive.record import CLOCK, clock_message, encode_clock
    assert encode_clock(ns) == typestore().serialize_cdr(clock_message(ns), CLOCK).tobytes()


def test_fast_message_path_writes_the_file_add_message_writes(tmp_path, monkeypatch):
    """RecordingWriter's own message path (no mcap Message object per message) gives the same
    file, byte for byte, as mcap's Writer.add_message: records, chunks, indexes, statistics."""
    import datetime as dt

    from hyst_adaptive.record import writer as W
    from hyst_adaptive.record import JOINT_STATE as JS, TOPIC_CLOCK, CLOCK, encode_clock

    class Frozen(dt.datetime):
        @classmethod
        def now(cls, tz=None):
            return dt.datetime(2026, 1, 1, tzinfo=tz)
    monkeypatch.setattr(W._dt, "datetime", Frozen)
    enc = {t: JointStateEncoder(n) for t, n in (("/a", ["x1", "x2"]), ("/b", ["u", "v"]))}
    files = []
    for fast in (True, False):
        path = tmp_path / f"fast_{fast}.mcap"
        w = W.RecordingWriter(path, {"name": "t"}, "test", chunk_size=4096,
                              extra={"mode": "realtime"})
        assert w.fast
        w.fast = fast
        rng = np.random.default_rng(3)
        for k in range(3000):
            ns = k * 1_000_000
            w.write_raw(TOPIC_CLOCK, CLOCK, encode_clock(ns), ns)
            for t, e in enc.items():
                # out-of-order and repeated log times too (realtime receive times)
                log = ns + int(rng.integers(-2_000_000, 2_000_000))
                w.write_raw(t, JS, e.encode(ns, rng.normal(size=2).tolist()), max(log, 0), ns)
            if k % 700 == 0:
                w.sync()
        w.close({"complete": "true"})
        files.append(path.read_bytes())
    assert files[0] == files[1]
