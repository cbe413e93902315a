"""The recording format (version 1): topics and QoS, the CDR codec, event codecs, the writer and
the reader (docs/recording.md). Depends on the core only; never on rclpy.

The public names of the submodules are importable from here.
"""
from hyst_adaptive.record.cdr import (REJECT_REASONS, InputCheck, JointStateEncoder,
                                      RejectedInput, cdr_stamp_ns, clock_message,
                                      decode_checked, joint_state, msgdef, parse_joint_state,
                                      typestore)
from hyst_adaptive.record.events import (Status, diagnostic_array, fault_event_from_values,
                                         fault_event_status, fault_event_values,
                                         link_event_from_values, link_event_status,
                                         link_event_values, plan_from_statuses, plan_statuses)
from hyst_adaptive.record.reader import (RawMessages, Recording, RecordingError, TopicData,
                                         read_raw_messages, read_recording)
from hyst_adaptive.record.topics import (CLOCK, DIAG_QOS, DIAGNOSTIC_ARRAY, END_METADATA_NAME,
                                         EVENT_TOPICS, EVENTS_QOS, FORMAT_VERSION, JOINT_STATE,
                                         LATCHED_QOS, LATEST_QOS, LOCKSTEP_QOS, METADATA_NAME,
                                         STEP_QOS, TOPIC_CLOCK, TOPIC_COMMAND,
                                         TOPIC_DIAGNOSTICS, TOPIC_ESTIMATES,
                                         TOPIC_FAULT_EVENTS, TOPIC_LINK_EVENTS, TOPIC_PLAN,
                                         TOPIC_REFERENCE, TOPIC_START, TOPIC_STATE,
                                         TOPIC_TRACKING_ERROR, Qos, actuator_topic,
                                         required_topics, signal_names, step_qos)
from hyst_adaptive.record.writer import (RecordingWriter, check_output,
                                         estimate_recording_bytes, write_simulation)

__all__ = [name for name in dir() if not name.startswith("_") and name not in (
    "cdr", "events", "reader", "topics", "writer")]
