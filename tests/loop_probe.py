"""Runs a prepared loop in-process and collects what the analysis needs (test helper)."""
import time

import numpy as np
from rclpy.context import Context
from eclips_common.node import make_executor
from rclpy.node import Node

from eclips_bringup.composition import compose
from eclips_common.qos import LOOP_QOS, TOPIC_DM_SURFACE, TOPIC_TRUE_DISTURBANCE, TOPIC_TRUE_RESIDUAL
from eclips_msgs.msg import DmSurface, ModalVector


class LoopProbe(Node):
    """Collects the ground-truth modal vectors and the DM answers."""

    def __init__(self, context):
        super().__init__("probe", context=context)
        self.residual, self.disturbance, self.answered = {}, {}, []
        self.create_subscription(ModalVector, TOPIC_TRUE_RESIDUAL,
                                 lambda m: self.residual.__setitem__(m.frame_index, np.array(m.coefficients_m)), LOOP_QOS)
        self.create_subscription(ModalVector, TOPIC_TRUE_DISTURBANCE,
                                 lambda m: self.disturbance.__setitem__(m.frame_index, np.array(m.coefficients_m)), LOOP_QOS)
        self.create_subscription(DmSurface, TOPIC_DM_SURFACE, lambda m: self.answered.append(m.answers_frame_index),
                                 LOOP_QOS)

    def arrays(self):
        frames = sorted(self.residual)
        return (np.array([self.disturbance[k] for k in frames]), np.array([self.residual[k] for k in frames]))


def run_in_process(context: Context, params_file, num_frames: int, overrides=None, timeout_s=600.0):
    """Spin the composition of ``params_file`` until the DM has answered ``num_frames`` frames."""
    nodes = compose(context, str(params_file), overrides)
    probe = LoopProbe(context)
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
