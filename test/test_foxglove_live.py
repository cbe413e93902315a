"""``launch --foxglove``: a running stack served live over the Foxglove WebSocket protocol
(docs/node_stack.md, "Live view in Foxglove"), checked with a real WebSocket client (the
``websockets`` package) as the Foxglove app would connect: the channel of
/controller/tracking_error is advertised with the ROS 2 message definition (``ros2msg``) and
CDR encoding, a subscription delivers messages that decode to z1 with advancing stamps, and the
viewer (best effort, subscribed only on demand) does not stop the run from completing.
"""
from __future__ import annotations

import json
import socket
import struct
import threading
import time

import pytest

pytest.importorskip("foxglove")
websockets = pytest.importorskip("websockets")

from hyst_adaptive import record as R  # noqa: E402

from stack_support import CONFIG, isolate  # noqa: E402

TOPIC = R.TOPIC_TRACKING_ERROR


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def watch(port: int, want: int, report: dict, deadline: float) -> None:
    """Connect, wait for the channel, subscribe, take ``want`` messages."""
    from websockets.sync.client import connect
    while True:
        try:
            ws = connect(f"ws://127.0.0.1:{port}", subprotocols=["foxglove.sdk.v1"],
                         open_timeout=5, max_size=None)
            break
        except OSError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.2)
    with ws:
        report["subprotocol"] = ws.subprotocol
        channel = None
        while channel is None:
            msg = ws.recv(timeout=max(0.1, deadline - time.monotonic()))
            if isinstance(msg, str):
                doc = json.loads(msg)
                if doc.get("op") == "advertise":
                    for ch in doc["channels"]:
                        report.setdefault("advertised", []).append(ch["topic"])
                        if ch["topic"] == TOPIC:
                            channel = ch
        report["channel"] = channel
        ws.send(json.dumps({"op": "subscribe",
                            "subscriptions": [{"id": 7, "channelId": channel["id"]}]}))
        msgs = []
        while len(msgs) < want:
            msg = ws.recv(timeout=max(0.1, deadline - time.monotonic()))
            if isinstance(msg, bytes) and msg[0] == 0x01:      # message data
                sub, log_time = struct.unpack_from("<IQ", msg, 1)
                msgs.append((sub, log_time, msg[13:]))
            elif isinstance(msg, str):     # channels the viewer discovers later are advertised
                doc = json.loads(msg)      # then: keep them, whatever the discovery order
                if doc.get("op") == "advertise":
                    report["advertised"] += [ch["topic"] for ch in doc["channels"]]
        report["messages"] = msgs
        need = {TOPIC, R.TOPIC_STATE, R.TOPIC_COMMAND}
        while not need <= set(report["advertised"]):   # discovery may lag the first messages
            msg = ws.recv(timeout=max(0.1, deadline - time.monotonic()))
            if isinstance(msg, str) and json.loads(msg).get("op") == "advertise":
                report["advertised"] += [ch["topic"] for ch in json.loads(msg)["channels"]]


@pytest.mark.timeout(240)
def test_live_view_of_a_running_stack(tmp_path, monkeypatch):
    from hyst_adaptive.stack.launcher import launch_stack
    isolate(monkeypatch)
    port = _free_port()
    report: dict = {}

    def on_running(res):
        def run():
            try:
                watch(port, 200, report, time.monotonic() + 120)
            except Exception as exc:             # reported by the assertions below
                report["error"] = repr(exc)
        th = threading.Thread(target=run, daemon=True)
        th.start()
        threads.append(th)
    threads: list = []
    # paced at real time so that the client sees the run while it runs; 4 s is long enough
    res = launch_stack(CONFIG, out=tmp_path / "live.mcap", duration=4.0, real_time_factor=1.0,
                       foxglove=port, on_running=on_running, log_dir=tmp_path / "logs",
                       summary=False)
    for th in threads:
        th.join(timeout=60)
    log = (tmp_path / "logs" / "foxglove.log").read_text()
    assert "error" not in report, (report.get("error"), log)
    assert res.status == 0, (res.message, log)          # the viewer did not disturb the run
    assert report["subprotocol"] == "foxglove.sdk.v1"
    ch = report["channel"]
    assert ch["encoding"] == "cdr" and ch["schemaEncoding"] == "ros2msg"
    assert ch["schemaName"] == R.JOINT_STATE and ch["schema"] == R.msgdef(R.JOINT_STATE)
    assert {TOPIC, R.TOPIC_STATE, R.TOPIC_COMMAND} <= set(report["advertised"])
    stamps = []
    for sub, _log_time, payload in report["messages"]:
        assert sub == 7
        ns, names, values = R.parse_joint_state(payload)
        assert names == ["z1"] and len(values) == 1
        stamps.append(ns)
    assert all(b > a for a, b in zip(stamps, stamps[1:])), stamps[:20]   # they advance
    assert stamps[-1] - stamps[0] >= 100 * 1_000_000                       # >= 100 samples
    assert "client watches /controller/tracking_error: subscribed (best effort)" in log
    # the bridge left cleanly too (its exit once raised in the shared node shutdown)
    assert "Traceback" not in log and res.exit_codes.get("foxglove") == 0, (res.exit_codes, log)
    # the recording is whole: the viewer's best-effort reader never held the loop back
    rec = R.read_recording(tmp_path / "live.mcap")
    assert rec.end["complete"] == "true" and rec[R.TOPIC_STATE].count == 4001


def test_busy_port_is_refused_before_any_node(tmp_path):
    from hyst_adaptive.cli import main
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        rc = main(["launch", str(CONFIG), "--out", str(tmp_path / "x.mcap"), "--foxglove",
                   str(port)])
    assert rc == 2
