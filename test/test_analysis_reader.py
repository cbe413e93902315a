"""The columnar reader on MCAP variants: unchunked, lz4, odd message layouts, corrupt chunks."""
import numpy as np
import pytest
from mcap.writer import CompressionType, Writer as McapWriter

from hyst_adaptive.analysis.analyze import analyze_file
from hyst_adaptive.record import read_recording, read_raw_messages
from hyst_adaptive.analysis.synth import short_scenario, simulate_to
from hyst_adaptive.record import (END_METADATA_NAME, JOINT_STATE, METADATA_NAME,
                                     TOPIC_COMMAND, TOPIC_TRACKING_ERROR, joint_state, msgdef,
                                     typestore)


@pytest.fixture(scope="module")
def bag(tmp_path_factory):
    path = tmp_path_factory.mktemp("reader") / "run.mcap"
    res = simulate_to(path, short_scenario(duration=1.0, dt=0.002, faults=[
        {"actuator": 1, "time": 0.5, "rho": 0.4}]))
    return path, res


def _rewrite(src, dst, *, chunking=True, compression=CompressionType.ZSTD, chunk_size=1 << 16,
             tamper=None):
    """Copy a recording message by message with another MCAP layout; ``tamper(topic, k, data)``
    may replace message k of a topic."""
    raw = read_raw_messages(src)
    with open(dst, "wb") as fh:
        w = McapWriter(fh, chunk_size=chunk_size, compression=compression,
                       use_chunking=chunking)
        w.start(profile="ros2", library="test")
        w.add_metadata(METADATA_NAME, raw.metadata)
        sch, chans, seen = {}, {}, {}
        for lg, pb, topic, data in raw.messages:
            dt = raw.types[topic]
            if dt not in sch:
                sch[dt] = w.register_schema(dt, "ros2msg", msgdef(dt).encode())
            if topic not in chans:
                chans[topic] = w.register_channel(topic, "cdr", sch[dt])
            k = seen[topic] = seen.get(topic, -1) + 1
            if tamper is not None:
                data = tamper(topic, k, data)
            w.add_message(chans[topic], log_time=lg, publish_time=pb, data=data)
        w.add_metadata(END_METADATA_NAME, {"complete": "true"})
        w.finish()
    return dst


@pytest.mark.parametrize("variant", ["unchunked", "lz4", "uncompressed", "small_chunks"])
def test_layouts_decode_identically(bag, tmp_path, variant):
    path, res = bag
    kw = {"unchunked": dict(chunking=False), "lz4": dict(compression=CompressionType.LZ4),
          "uncompressed": dict(compression=CompressionType.NONE),
          "small_chunks": dict(chunk_size=1024)}[variant]
    other = _rewrite(path, tmp_path / f"{variant}.mcap", **kw)
    a, b = read_recording(path), read_recording(other)
    assert not b.truncated and b.message_count == a.message_count
    for topic, tc in a.topics.items():
        np.testing.assert_array_equal(b[topic].log_ns, tc.log_ns)
        np.testing.assert_array_equal(b[topic].stamp_ns, tc.stamp_ns)
        if tc.values is not None:
            np.testing.assert_array_equal(b[topic].values, tc.values)
    assert b.events == a.events and b.events[0]["kind"] == "loss" and b.events[0]["rho"] == 0.4


def test_truncated_unchunked_reads_every_complete_message(bag, tmp_path):
    path, res = bag
    full = _rewrite(path, tmp_path / "flat.mcap", chunking=False)
    data = full.read_bytes()
    cut = tmp_path / "flat_cut.mcap"
    cut.write_bytes(data[:len(data) // 2])
    rec = read_recording(cut)
    assert rec.truncated and "cut off" in rec.truncation["reason"]
    n = rec[TOPIC_TRACKING_ERROR].count
    assert 0.4 * res.samples < n < 0.6 * res.samples
    np.testing.assert_array_equal(rec[TOPIC_TRACKING_ERROR].values, res.z[:n])


def test_message_with_other_layout_is_decoded_by_name(bag, tmp_path):
    path, res = bag
    ser = typestore().serialize_cdr

    def tamper(topic, k, data):
        if topic == TOPIC_COMMAND and k == 7:       # same values, names in the other order
            ns = int(round(res.t[k] * 1e9))
            return ser(joint_state(ns, ["uc2", "uc1"], [res.uc[k, 1], res.uc[k, 0]]),
                       JOINT_STATE).tobytes()
        if topic == TOPIC_COMMAND and k == 9:       # a frame_id: different length
            msg = joint_state(int(round(res.t[k] * 1e9)), ["uc1", "uc2"], res.uc[k])
            msg.header.frame_id = "base"
            return ser(msg, JOINT_STATE).tobytes()
        return data
    other = _rewrite(path, tmp_path / "odd.mcap", tamper=tamper)
    tc = read_recording(other)[TOPIC_COMMAND]
    assert tc.irregular == 2
    np.testing.assert_array_equal(tc.values, res.uc)


def test_corrupt_chunk_stops_there_and_says_so(bag, tmp_path):
    path, res = bag
    small = _rewrite(path, tmp_path / "chunks.mcap", chunk_size=1 << 14,
                     compression=CompressionType.NONE)
    data = bytearray(small.read_bytes())
    mid = len(data) // 2
    # flip bytes in the middle of the file: lands in a chunk, whose CRC then fails
    for k in range(mid, mid + 64):
        data[k] ^= 0xFF
    bad = tmp_path / "corrupt.mcap"
    bad.write_bytes(bytes(data))
    r = analyze_file(bad)
    assert r["truncated"] and "CRC" in r["truncation"]["reason"]
    assert 0 < r["samples"] < res.samples
    assert r["truncation"]["offset"] <= mid


def test_agrees_with_the_mcap_library_message_by_message(bag):
    """Every message the mcap package's reader yields is in the columns, with its times."""
    from mcap.reader import make_reader
    path, _ = bag
    rec = read_recording(path)
    seen = {}
    with open(path, "rb") as fh:
        reader = make_reader(fh)
        meta = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
        for schema, channel, msg in reader.iter_messages(log_time_order=False):
            seen.setdefault(channel.topic, []).append((msg.log_time, msg.publish_time,
                                                       schema.name))
    assert meta[METADATA_NAME] == rec.metadata and meta[END_METADATA_NAME] == rec.end
    assert set(seen) == set(rec.topics)
    for topic, rows in seen.items():
        tc = rec[topic]
        assert tc.datatype == rows[0][2]
        np.testing.assert_array_equal(tc.log_ns, [r[0] for r in rows])
        np.testing.assert_array_equal(tc.publish_ns, [r[1] for r in rows])
