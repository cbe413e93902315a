"""What the live view costs a lockstep run (docs/results.md, "Live view cost").

Alternates, in one bench run (compare ratios, not absolute numbers: the machine is shared),
lockstep runs of paper_stuck through six processes: without the viewer; with ``--foxglove`` and
no client; with a client watching /controller/tracking_error; with a client watching every
per-sample topic. Prints steps/s per run and the median per variant.

    .venv/bin/python bench/foxglove_cost.py [--duration 5] [--repeats 3]
"""
from __future__ import annotations

import argparse
import json
import os
import socket
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "test"))

from hyst_adaptive import record as R  # noqa: E402
from hyst_adaptive.stack.launcher import launch_stack  # noqa: E402

STEP_TOPICS = [R.TOPIC_TRACKING_ERROR, R.TOPIC_COMMAND, R.TOPIC_ESTIMATES, R.TOPIC_STATE,
               R.TOPIC_REFERENCE, R.TOPIC_CLOCK, "/actuator_1/output", "/actuator_2/output"]


def _port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _client(port: int, topics: list[str], stop: threading.Event, counts: dict) -> None:
    from websockets.sync.client import connect
    deadline = time.monotonic() + 60
    while True:
        try:
            ws = connect(f"ws://127.0.0.1:{port}", subprotocols=["foxglove.sdk.v1"])
            break
        except OSError:
            if time.monotonic() > deadline:
                return
            time.sleep(0.2)
    with ws:
        subscribed: set = set()
        n = 0
        while not stop.is_set():
            try:
                msg = ws.recv(timeout=0.2)
            except TimeoutError:
                continue
            except Exception:
                break
            if isinstance(msg, str):
                doc = json.loads(msg)
                if doc.get("op") == "advertise":
                    subs = [{"id": c["id"], "channelId": c["id"]} for c in doc["channels"]
                            if c["topic"] in topics and c["topic"] not in subscribed]
                    subscribed |= {c["topic"] for c in doc["channels"] if c["topic"] in topics}
                    if subs:
                        ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
            else:
                n += 1
        counts["messages"] = n


def run(variant: str, duration: float) -> tuple[float, int]:
    if "HYST_BENCH_DOMAIN" not in os.environ:   # a domain no other run on this machine uses
        from stack_support import fresh_domain
        os.environ["HYST_BENCH_DOMAIN"] = os.environ["ROS_DOMAIN_ID"] = str(fresh_domain())
        os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    port = _port() if variant != "none" else None
    topics = {"none": [], "viewer": [], "z1": [R.TOPIC_TRACKING_ERROR],
              "all": STEP_TOPICS}[variant]
    stop, counts, threads = threading.Event(), {}, []

    def on_running(res):
        if topics:
            th = threading.Thread(target=_client, args=(port, topics, stop, counts), daemon=True)
            th.start()
            threads.append(th)
    tmp = Path(tempfile.mkdtemp(prefix="hyst_adaptive_bench_"))
    res = launch_stack(ROOT / "config" / "paper_stuck.yaml", out=tmp / "b.mcap",
                       duration=duration, foxglove=port, on_running=on_running,
                       summary=False, stream=None, log_dir=tmp)
    stop.set()
    for th in threads:
        th.join(timeout=10)
    if res.status != 0:
        print(f"  {variant}: {res.message} (logs in {tmp})", flush=True)
        return float("nan"), 0
    (tmp / "b.mcap").unlink()
    return res.steps / res.run_time, counts.get("messages", 0)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--duration", type=float, default=5.0)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    got: dict = {}
    for k in range(args.repeats):
        for variant in ("none", "viewer", "z1", "all"):
            rate, msgs = run(variant, args.duration)
            got.setdefault(variant, []).append(rate)
            print(f"run {k + 1} {variant:7s}: {rate:7.0f} steps/s"
                  + (f" ({msgs} messages to the client)" if variant in ("z1", "all") else ""),
                  flush=True)
    ok = {v: [r for r in rates if r == r] for v, rates in got.items()}
    base = statistics.median(ok["none"])
    for variant, rates in ok.items():
        med = statistics.median(rates) if rates else float("nan")
        print(f"median {variant:7s}: {med:7.0f} steps/s ({med / base:.2f} x without)")


if __name__ == "__main__":
    main()
