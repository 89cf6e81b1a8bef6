"""DM node: applies each command and publishes the surface it gives."""
from __future__ import annotations

import time

import numpy as np

from eclips_common.msgconv import from_float64_field, stamp_from_seconds, to_float64_field
from eclips_common.node import LoopNode, run_node
from eclips_common.params import Param, declare_parameters
from eclips_common.placeholder import placeholder_basis
from eclips_common.qos import LOOP_QOS, TOPIC_COMMAND, TOPIC_DM_SURFACE
from eclips_msgs.msg import DmCommand, DmSurface

PARAMS = [
    Param("grid_size_px", 32, "pixels across the pupil grid", min_value=8, max_value=256),
    Param("basis_id", "placeholder_tip_tilt_focus", "control basis the commands must use"),
]


class DmNode(LoopNode):
    def __init__(self, **node_kwargs):
        super().__init__("dm", **node_kwargs)
        self.p = declare_parameters(self, PARAMS)
        self.get_logger().warning("PLACEHOLDER PHYSICS: modal DM with exact mode shapes")
        self.modes_m, _ = placeholder_basis(self.p["grid_size_px"])
        self.pub = self.create_publisher(DmSurface, TOPIC_DM_SURFACE, LOOP_QOS)
        self.create_subscription(DmCommand, TOPIC_COMMAND, self.on_command, LOOP_QOS)

    def on_command(self, msg: DmCommand) -> None:
        started = time.perf_counter()
        if msg.space != DmCommand.MODAL or msg.basis_id != self.p["basis_id"]:
            self.count_rejected(f"command {msg.frame_index}: basis '{msg.basis_id}' "
                                f"space {msg.space}, expected modal '{self.p['basis_id']}'")
            return
        try:
            values_m = from_float64_field(msg.values_m, (len(self.modes_m),), name="DmCommand.values_m")
        except ValueError as exc:
            self.count_rejected(str(exc))
            return
        applied_s = time.time()
        out = DmSurface(command_frame_index=msg.frame_index, answers_frame_index=msg.answers_frame_index,
                        applied_time_s=applied_s, grid_size_px=self.p["grid_size_px"],
                        pixel_scale_m=15.0 / self.p["grid_size_px"],
                        pupil_id=f"placeholder_disk_{self.p['grid_size_px']}px")
        out.header.stamp = stamp_from_seconds(applied_s)
        out.opd_m = to_float64_field(np.tensordot(values_m, self.modes_m, axes=1))
        self.pub.publish(out)
        self.count_processed(msg.answers_frame_index, started)


def main(args=None):
    raise SystemExit(run_node(DmNode, args))
