"""Recorder node: every loop topic into one rosbag2 MCAP bag per run.

Subscriptions are ``raw``: rclpy hands over the serialized CDR bytes, which go
into the bag as they are (no deserialisation, ~10 us per message). Small topics
are written at full rate, large ones (full frames) one message in
``large_topic_decimation``; the bag time of a message is its receive time, as
``ros2 bag record`` does. A message that could not be written is counted in
LoopStatus ``frames_rejected`` and logged; frames that never reached the
recorder (jumps of the frame counter every loop message carries after its
header) are counted in ``frames_lost`` and logged. (DDS ``message_lost`` event
callbacks are not used: with the EventsExecutor of rclpy 7.1.6 they deadlock in
``take_data``, measured here.) The bag is finished
(summary, ``metadata.yaml``) when the node is destroyed, i.e. on SIGINT/SIGTERM;
a SIGKILLed bag is rebuilt by :func:`eclips_analysis.recording.recover_bag`.
"""
from __future__ import annotations

import copy
import importlib
import time
from datetime import datetime, timezone
from functools import partial
from pathlib import Path

from rclpy.qos import QoSProfile, ReliabilityPolicy

from eclips_common.node import LoopNode, run_node
from eclips_common.params import Param, ParameterError, declare_parameters
from eclips_common.qos import LOOP_QOS, LOOP_TOPICS, STATUS_QOS, TOPIC_STATUS

from .recording import RunRecorder, TopicSpec, WriteResult, qos_from_profile, run_configuration

PARAMS = [
    Param("output_dir", "runs", "folder that receives the run bag"),
    Param("run_name", "", "bag folder name inside output_dir ('' = run_<UTC date and time>)"),
    Param("config_file", "", "parameter YAML of the run; its full text is stored in the bag"),
    Param("large_topic_decimation", 10, "record one large-topic message (full frame) in this many",
          min_value=1, max_value=1_000_000),
    Param("small_queue_depth", 1000, "subscription history of a small topic [messages]",
          min_value=1, max_value=100_000),
    Param("large_queue_depth", 10, "subscription history of a large topic [messages]",
          min_value=1, max_value=10_000),
    Param("flush_interval_s", 1.0, "longest time recorded data stays in memory (what a kill loses) [s]",
          min_value=0.05, max_value=60.0),
]


def topic_qos(topic: str) -> QoSProfile:
    """QoS the loop publishes ``topic`` with (telemetry is best effort)."""
    return STATUS_QOS if topic == TOPIC_STATUS else LOOP_QOS


def subscription_qos(topic: str, size: str, depth: int) -> QoSProfile:
    """The recorder's QoS for ``topic``: the publishers' own, adapted so as not to disturb them.

    DDS acknowledges a sample once it is in the reader's history, whatever the
    Python side is doing: a deep history lets the recorder's callbacks fall
    behind for a while (CPU contention on two cores) without losing small
    messages, where the loop's depth of 10 allows 10 ms at 1 kHz. Large topics
    (kept 1 in N anyway) are read best effort: a slow reliable reader makes the
    loop's publishers resend 32-128 KiB frames, which slows the loop itself.
    """
    qos = copy.copy(topic_qos(topic))
    qos.depth = max(qos.depth, depth)
    if size == "large":
        qos.reliability = ReliabilityPolicy.BEST_EFFORT
    return qos


def message_class(msgtype: str):
    """rclpy message class of ``pkg/msg/Type``."""
    package, _, name = msgtype.split("/")
    return getattr(importlib.import_module(f"{package}.msg"), name)


class RecorderNode(LoopNode):
    """Records LOOP_TOPICS; see the module docstring."""

    def __init__(self, **node_kwargs):
        super().__init__("recorder", **node_kwargs)
        p = self.p = declare_parameters(self, PARAMS)
        config_yaml = ""
        if p["config_file"]:
            try:
                config_yaml = Path(p["config_file"]).read_text("utf8")
            except OSError as error:
                raise ParameterError(self.get_name(), "config_file", f"cannot be read: {error}") from error
        else:
            self.get_logger().warning("no config_file given: the bag will not hold the run configuration")
        run_name = p["run_name"] or datetime.now(timezone.utc).strftime("run_%Y%m%dT%H%M%SZ")
        path = Path(p["output_dir"]) / run_name
        if path.exists():
            raise ParameterError(self.get_name(), "run_name", f"names an existing path {path}")
        specs = [TopicSpec(topic, msgtype, qos_from_profile(topic_qos(topic)),
                           p["large_topic_decimation"] if size == "large" else 1,
                           counts_frames=topic != TOPIC_STATUS)
                 for topic, (msgtype, size) in LOOP_TOPICS.items()]
        self.recorder = RunRecorder(path, specs, flush_interval_s=p["flush_interval_s"],
                                    custom_data=run_configuration(config_yaml, p["config_file"], run_name))
        self.recorder.open()
        # offer() flushes while messages flow; the timer covers a quiet loop.
        self.create_timer(p["flush_interval_s"], self.flush)
        self.received = 0
        for spec, (_, size) in zip(specs, LOOP_TOPICS.values()):
            depth = p["large_queue_depth"] if size == "large" else p["small_queue_depth"]
            self.create_subscription(message_class(spec.msgtype), spec.topic,
                                     partial(self.on_message, spec.topic),
                                     subscription_qos(spec.topic, size, depth),
                                     raw=True)
        self.get_logger().info(f"recording {len(specs)} topics into {path} "
                               f"(large topics 1 in {p['large_topic_decimation']})")

    def on_message(self, topic: str, data: bytes) -> None:
        started = time.perf_counter()
        self.received += 1
        counters = self.recorder.counters[topic]
        lost_before = counters.lost
        if self.recorder.offer(topic, time.time_ns(), data) is WriteResult.FAILED:
            self.count_rejected(f"could not write a message: {self.recorder.last_error}")
        else:
            self.count_processed(self.received, started)
        if counters.lost != lost_before:
            self.frames_lost += counters.lost - lost_before
            self.last_message = (f"{topic}: {counters.lost - lost_before} frame(s) before frame "
                                 f"{counters.last_frame} never reached the recorder")
            self.get_logger().warning(self.last_message, throttle_duration_sec=1.0)

    def flush(self) -> None:
        if not self.recorder.is_open:
            return
        try:
            self.recorder.flush()
        except Exception as error:  # a full disk must be reported, not kill the recorder
            self.count_rejected(f"could not flush the bag: {type(error).__name__}: {error}")

    def close(self) -> None:
        """Finish the bag and log what went into it."""
        if not self.recorder.is_open:
            return
        self.recorder.close()
        written = sum(c.written for c in self.recorder.counters.values())
        failed, lost = self.recorder.total_failed, self.recorder.total_lost
        log = self.get_logger().warning if failed or lost else self.get_logger().info
        log(f"bag {self.recorder.path} finished: {written} messages written, {failed} failed, "
            f"{lost} frames never reached the recorder")

    def destroy_node(self):
        self.close()
        return super().destroy_node()


def main(args=None):
    raise SystemExit(run_node(RecorderNode, args))
