"""Runs a prepared loop in-process and collects what the analysis needs (test helper)."""
import time

import numpy as np
from rclpy.context import Context
from eclips_common.node import make_executor
from rclpy.node import Node

from eclips_bringup.composition import compose
from eclips_common.qos import TOPIC_COMMAND, VECTOR_QOS
from eclips_msgs.msg import DmCommand

#: The probe stands for the recorder: the RTC waits for it, no full frames are published.
RECORDED_OVERRIDES = {"recorded": True, "record_decimation": 0}


def recorded(overrides=None) -> dict:
    """``overrides`` ({node: {parameter: value}}) with every loop node told it is recorded by the probe."""
    overrides = dict(overrides or {})
    for name in ("telescope", "wfs", "rtc", "dm"):
        overrides[name] = {**RECORDED_OVERRIDES, **overrides.get(name, {})}
    return overrides


class LoopProbe(Node):
    """Collects the ground truth the commands carry, and the frames they answer.

    It reads the commands as the recorder does: the loop runs with ``recorded``
    (RECORDED_OVERRIDES), so the RTC waits for it before its first command.
    """

    def __init__(self, context):
        super().__init__("probe", context=context)
        self.residual, self.disturbance, self.answered = {}, {}, []
        self.create_subscription(DmCommand, TOPIC_COMMAND, self._on_command, VECTOR_QOS)

    def _on_command(self, msg: DmCommand) -> None:
        if not msg.safe_state:
            self.answered.append(msg.answers_frame_index)
            self.residual[msg.answers_frame_index] = np.array(msg.true_residual_m)
            self.disturbance[msg.answers_frame_index] = np.array(msg.true_disturbance_m)

    def arrays(self):
        frames = sorted(self.residual)
        return (np.array([self.disturbance[k] for k in frames]), np.array([self.residual[k] for k in frames]))


def run_in_process(context: Context, params_file, num_frames: int, overrides=None, timeout_s=600.0):
    """Spin the composition of ``params_file`` until the RTC has answered ``num_frames`` frames."""
    probe = LoopProbe(context)
    nodes = compose(context, str(params_file), recorded(overrides))
    executor = make_executor(context)
    for node in nodes + [probe]:
        executor.add_node(node)
    deadline = time.monotonic() + timeout_s
    while len(probe.answered) < num_frames and time.monotonic() < deadline:
        executor.spin_once(timeout_sec=0.05)
    # The last frames' truths are published before their answers; nothing is in flight now.
    executor.shutdown()
    for node in nodes + [probe]:
        node.destroy_node()
    return nodes, probe
