"""foxglove_bridge_node: the stack's topics, live, over the Foxglove WebSocket protocol.

A viewer, not part of the loop (docs/node_stack.md, "Live view in Foxglove"): it serves every
topic of the recording format that it finds in the ROS graph as a Foxglove channel (schema = the
ROS 2 message definition, ``ros2msg``; messages = the CDR bytes as published, no re-encoding),
with the pinned ``foxglove-sdk``'s WebSocket server, so the Foxglove app ("Open connection" ->
"Foxglove WebSocket", ``ws://HOST:PORT``) shows a running stack, and the layout
``foxglove/hyst_adaptive_layout.json`` plots it.

It stays off the lockstep critical path: a topic is subscribed only while a Foxglove client
subscribes to its channel, and then best effort (a reliable reader would make the stack's
keep-all publishers wait for it; a best-effort one is never waited for and may lose samples
when it lags). It is not in the start barrier and never publishes. ``hyst-adaptive launch
--foxglove [PORT]`` starts it in its own process; by hand:
``python -m hyst_adaptive.stack.foxglove_bridge_node --ros-args -p port:=8765`` (with
``-r __ns:=/rig1``: only the topics of the stack in ``/rig1``).
"""
from __future__ import annotations

import sys
import threading
import time

from rclpy.node import Node
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.task import Future

from hyst_adaptive import record as R
from hyst_adaptive.stack.params import declare
from hyst_adaptive.stack.replay import message_class

__all__ = ["FoxgloveBridgeNode", "main", "VIEW_QOS"]

#: best effort: the stack's publishers never wait for the viewer (keep-last 100 absorbs a burst)
VIEW_QOS = QoSProfile(depth=100, reliability=ReliabilityPolicy.BEST_EFFORT,
                      history=HistoryPolicy.KEEP_LAST)
#: the ROS types of the recording format (the classes: replay.message_class)
_TYPES = (R.JOINT_STATE, R.CLOCK, R.DIAGNOSTIC_ARRAY)


class _Listener:
    """Foxglove server callbacks (another thread): only note which channels are wanted."""

    def __init__(self):
        self.lock = threading.Lock()
        self.wanted: dict[int, int] = {}             # channel id -> subscribed clients

    def on_subscribe(self, client, channel) -> None:
        with self.lock:
            self.wanted[channel.id] = self.wanted.get(channel.id, 0) + 1

    def on_unsubscribe(self, client, channel) -> None:
        with self.lock:
            n = self.wanted.get(channel.id, 0) - 1
            if n > 0:
                self.wanted[channel.id] = n
            else:
                self.wanted.pop(channel.id, None)

    def snapshot(self) -> set[int]:
        with self.lock:
            return set(self.wanted)


class FoxgloveBridgeNode(Node):
    role = "foxglove"
    executor_kind = "single"           # subscribe-only process: see docs/node_stack.md

    def __init__(self, *, context=None, parameter_overrides=None, cli_args=None):
        super().__init__("foxglove_bridge", context=context,
                         parameter_overrides=parameter_overrides, cli_args=cli_args)
        import foxglove
        self.host = declare(self, "host", "127.0.0.1", "Address the WebSocket server binds "
                            "(0.0.0.0: every interface).", read_only=True)
        self.port = declare(self, "port", 8765, "WebSocket port (0: any free port, printed "
                            "at start).", read_only=True, lo=0, hi=65535)
        self.discover_period = declare(
            self, "discover_period", 0.5, "Seconds between looks at the ROS graph for topics "
            "of the recording format to advertise.", read_only=True, lo=0.05, hi=60.0)
        self.done = Future()
        self.listener = _Listener()
        self.fg = foxglove.Context()
        try:
            self.server = foxglove.start_server(
                name="hyst_adaptive", host=self.host, port=self.port, context=self.fg,
                server_listener=self.listener, supported_encodings=["cdr"])
        except Exception as exc:          # the SDK raises its own error types (port in use)
            from hyst_adaptive.core.config import ConfigError
            raise ConfigError(f"parameter port: cannot serve on {self.host}:{self.port}: "
                              f"{exc}") from None
        self.url = f"ws://{self.host}:{self.server.port}"
        self.channels: dict[str, object] = {}         # topic -> foxglove Channel
        self.topic_of: dict[int, str] = {}            # channel id -> topic
        self.subs: dict[str, object] = {}             # topic -> rclpy subscription
        self.forwarded = 0
        self.get_logger().info(f"serving the stack's topics at {self.url} (Foxglove app: Open "
                               f"connection -> Foxglove WebSocket)")
        self._discover()
        self.create_timer(self.discover_period, self._discover)
        self.create_timer(0.05, self._sync)

    def _discover(self) -> None:
        """Advertise a channel for every topic of a recording-format type in the graph (in a
        namespace: under it only, the one stack's; served under their full names)."""
        from foxglove import Channel, Schema
        ns = self.get_namespace()
        for topic, types in self.get_topic_names_and_types():
            datatype = next((t for t in types if t in _TYPES), None)
            if datatype is None or topic in self.channels or (
                    ns != "/" and not topic.startswith(ns + "/")):
                continue
            ch = Channel(topic, schema=Schema(name=datatype, encoding="ros2msg",
                                              data=R.msgdef(datatype).encode()),
                         message_encoding="cdr", context=self.fg)
            self.channels[topic] = ch
            self.topic_of[ch.id()] = topic

    def _sync(self) -> None:
        """Subscribe to what a client watches, drop what nobody watches (this thread only)."""
        wanted = {self.topic_of[c] for c in self.listener.snapshot() if c in self.topic_of}
        for topic in wanted - set(self.subs):
            ch = self.channels[topic]
            datatype = ch.schema_name()

            def forward(data: bytes, ch=ch) -> None:
                ch.log(data, log_time=time.time_ns())
                self.forwarded += 1
            self.subs[topic] = self.create_subscription(message_class(datatype), topic,
                                                        forward, VIEW_QOS, raw=True)
            self.get_logger().info(f"client watches {topic}: subscribed (best effort)")
        for topic in set(self.subs) - wanted:
            self.destroy_subscription(self.subs.pop(topic))
            self.get_logger().info(f"nobody watches {topic}: unsubscribed")

    # what run_node needs of a node
    def stop_watchdog(self) -> float:
        return 4.0

    def request_stop(self, reason: str) -> None:
        self.get_logger().info(f"{reason}: stopping ({self.forwarded} messages forwarded)")
        for timer in list(self.timers):
            timer.cancel()
        if not self.done.done():
            self.done.set_result(0)

    def close(self) -> None:
        self.server.stop()


def main(args=None):
    from hyst_adaptive.stack.base import run_node
    sys.exit(run_node(FoxgloveBridgeNode, args))


if __name__ == "__main__":
    main()
