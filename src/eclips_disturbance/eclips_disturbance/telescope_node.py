"""Telescope node: publishes the disturbance OPD at the loop rate."""
from __future__ import annotations

import time

from eclips_common.msgconv import stamp_from_seconds, to_float64_field
from eclips_common.node import LoopNode, run_node
from eclips_common.params import Param, declare_parameters
from eclips_common.placeholder import placeholder_basis, placeholder_opd_m
from eclips_common.qos import LOOP_QOS, TOPIC_OPD
from eclips_msgs.msg import OpdFrame

PARAMS = [
    Param("rate_hz", 100.0, "loop frame rate [Hz]", min_value=1.0, max_value=10000.0),
    Param("grid_size_px", 32, "pixels across the pupil grid", min_value=8, max_value=256),
    Param("source", "placeholder", "disturbance source", choices=("placeholder",)),
    Param("max_frames", 0, "stop publishing after this many frames (0: never)", min_value=0),
]


class TelescopeNode(LoopNode):
    def __init__(self, **node_kwargs):
        super().__init__("telescope", **node_kwargs)
        self.p = declare_parameters(self, PARAMS)
        self.get_logger().warning("PLACEHOLDER PHYSICS: sinusoidal low-order modes on a disk")
        self.modes_m, _ = placeholder_basis(self.p["grid_size_px"])
        self.frame_index = 0
        self.t0_s = time.time()
        self.pub = self.create_publisher(OpdFrame, TOPIC_OPD, LOOP_QOS)
        self.timer = self.create_timer(1.0 / self.p["rate_hz"], self.tick)

    def tick(self) -> None:
        max_frames = self.p["max_frames"]
        if max_frames and self.frame_index >= max_frames:
            self.timer.cancel()
            self.state = "finished"
            return
        started = time.perf_counter()
        period_s = 1.0 / self.p["rate_hz"]
        sim_time_s = self.frame_index * period_s
        msg = OpdFrame()
        msg.header.stamp = stamp_from_seconds(time.time())
        msg.header.frame_id = "pupil"
        msg.frame_index = self.frame_index
        msg.grid_size_px = self.p["grid_size_px"]
        msg.pixel_scale_m = 15.0 / self.p["grid_size_px"]
        msg.pupil_id = f"placeholder_disk_{self.p['grid_size_px']}px"
        msg.exposure_start_s = sim_time_s
        msg.exposure_s = 0.0
        msg.opd_m = to_float64_field(placeholder_opd_m(sim_time_s, self.modes_m))
        self.pub.publish(msg)
        self.count_processed(self.frame_index, started)
        self.frame_index += 1


def main(args=None):
    raise SystemExit(run_node(TelescopeNode, args))
