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


_STAMPS = [0, 1, 999_999_999, 1_000_000_000, 7 * 10**9 + 999_999_999,
           1_800_000_000 * 10**9 + 123_456_789, (2**31 - 1) * 10**9 + 999_999_999]


def _stamped_messages(ns: int, little_endian: bool = True) -> list:
    """A JointState, a Clock and a DiagnosticArray at ``ns``, serialized by rosbags."""
    from hyst_adaptive.record import CLOCK, DIAGNOSTIC_ARRAY, clock_message
    from hyst_adaptive.record.cdr import header
    ts = typestore()
    diag = ts.types[DIAGNOSTIC_ARRAY](header=header(ns), status=[])
    return [ts.serialize_cdr(msg, typ, little_endian=little_endian).tobytes()
            for msg, typ in ((joint_state(ns, ["x1", "x2"], [0.5, -1.0]), JOINT_STATE),
                             (clock_message(ns), CLOCK), (diag, DIAGNOSTIC_ARRAY))]


def _batch(messages):
    lengths = np.array([len(m) for m in messages], dtype=np.int64)
    offsets = np.concatenate([[0], np.cumsum(lengths)[:-1]]).astype(np.int64)
    return np.frombuffer(b"".join(messages), dtype=np.uint8), offsets, lengths


@pytest.mark.parametrize("little_endian", [True, False])
@pytest.mark.parametrize("ns", _STAMPS)
def test_stamp_of_one_message_matches_rosbags(ns, little_endian):
    """cdr_stamp_ns reads the stamp of every message type of the format, in either byte
    order, as rosbags wrote it (nanosec up to 999999999, sec up to 2^31 - 1)."""
    from hyst_adaptive.record import cdr_stamp_ns
    for data in _stamped_messages(ns, little_endian):
        assert cdr_stamp_ns(data) == ns


def test_stamps_of_a_batch_match_rosbags():
    """cdr_stamps_ns (the reader's) gives the same stamps as rosbags wrote, for a batch of
    messages of different types and lengths at once."""
    from hyst_adaptive.record.cdr import cdr_stamps_ns
    messages, want = [], []
    for ns in _STAMPS:
        for data in _stamped_messages(ns):
            messages.append(data)
            want.append(ns)
    stamps = cdr_stamps_ns(*_batch(messages))
    assert stamps.dtype == np.int64 and stamps.tolist() == want


@pytest.mark.parametrize("head, what", [(b"\x00\x00", "big-endian CDR"),
                                        (b"\x00\x03", "unknown CDR encapsulation")])
def test_stamps_of_a_batch_refuse_other_encapsulations(head, what):
    """A big-endian (or unknown) message among little-endian ones is refused, naming its
    encapsulation header, rather than read as a wrong time."""
    from hyst_adaptive.record import RejectedInput
    from hyst_adaptive.record.cdr import cdr_stamps_ns
    good = _stamped_messages(5 * 10**9)
    if head == b"\x00\x00":
        odd = _stamped_messages(5 * 10**9, little_endian=False)[1]
    else:
        odd = head + good[1][2:]
    with pytest.raises(RejectedInput, match=f"{what}.*{head.hex(' ')}"):
        cdr_stamps_ns(*_batch(good + [odd]))
    with pytest.raises(RejectedInput, match="too short"):
        cdr_stamps_ns(*_batch(good + [good[1][:8]]))


def test_reader_refuses_a_big_endian_clock(tmp_path):
    """A recording with a big-endian /clock message is refused on reading, naming the topic
    and the encapsulation (the reader's stamps are little-endian columns)."""
    from hyst_adaptive.record import (CLOCK, TOPIC_CLOCK, RecordingError, RecordingWriter,
                                      clock_message, read_recording)
    path = tmp_path / "be.mcap"
    w = RecordingWriter(path, {"name": "t"}, "test")
    w.write_raw(TOPIC_CLOCK, CLOCK, typestore().serialize_cdr(
        clock_message(10**9), CLOCK, little_endian=False).tobytes(), 10**9)
    w.close({"complete": "true"})
    with pytest.raises(RecordingError, match=f"{TOPIC_CLOCK}.*big-endian CDR"):
        read_recording(path)
