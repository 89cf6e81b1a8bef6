"""RTC node: modal reconstruction and per-mode control, one command per WFS frame."""
from __future__ import annotations

import time

import numpy as np

from eclips_common.msgconv import from_float64_field, stamp_from_seconds, to_float64_field
from eclips_common.node import LoopNode, run_node
from eclips_common.params import Param, declare_parameters
from eclips_common.placeholder import placeholder_basis, placeholder_reconstruct
from eclips_common.qos import LOOP_QOS, TOPIC_COMMAND, TOPIC_RECONSTRUCTED, TOPIC_WFS_IMAGE
from eclips_msgs.msg import DmCommand, ModalVector, WfsFrame
from eclips_wfs.photometry import PhotonBudget

PARAMS = [
    Param("rate_hz", 100.0, "loop frame rate [Hz]", min_value=1.0, max_value=10000.0),
    Param("grid_size_px", 32, "pixels across the WFS image", min_value=8, max_value=256),
    Param("magnitude_v", 5.0, "V magnitude assumed for the flux normalisation", min_value=-10.0, max_value=25.0),
    Param("gain", 0.5, "integrator gain, same for every mode", min_value=0.0, max_value=2.0),
    Param("basis_id", "placeholder_tip_tilt_focus", "control basis name"),
]


class RtcNode(LoopNode):
    def __init__(self, **node_kwargs):
        super().__init__("rtc", **node_kwargs)
        self.p = declare_parameters(self, PARAMS)
        self.get_logger().warning("PLACEHOLDER PHYSICS: ideal-sensor reconstructor on tip/tilt/focus")
        n = self.p["grid_size_px"]
        self.modes_m, self.mask = placeholder_basis(n)
        self.photons_per_pixel = float(PhotonBudget().photons_per_pixel(
            self.p["magnitude_v"], 1.0 / self.p["rate_hz"], n))
        self.command_m = np.zeros(len(self.modes_m))
        self.command_index = 0
        self.last_wfs_index = -1
        self.cmd_pub = self.create_publisher(DmCommand, TOPIC_COMMAND, LOOP_QOS)
        self.res_pub = self.create_publisher(ModalVector, TOPIC_RECONSTRUCTED, LOOP_QOS)
        self.create_subscription(WfsFrame, TOPIC_WFS_IMAGE, self.on_image, LOOP_QOS)

    def on_image(self, msg: WfsFrame) -> None:
        started = time.perf_counter()
        n = self.p["grid_size_px"]
        if msg.frame_index <= self.last_wfs_index:
            self.count_rejected(f"WFS frame {msg.frame_index} out of order or duplicate "
                                f"(last {self.last_wfs_index})")
            return
        try:
            image_e = from_float64_field(msg.image_e, (n, n), name="WfsFrame.image_e")
        except ValueError as exc:
            self.count_rejected(str(exc))
            return
        if self.last_wfs_index >= 0:
            self.frames_lost += msg.frame_index - self.last_wfs_index - 1
        self.last_wfs_index = msg.frame_index
        residual_m = placeholder_reconstruct(image_e, self.photons_per_pixel, self.modes_m, self.mask)
        self.command_m += self.p["gain"] * residual_m
        now = stamp_from_seconds(time.time())
        res = ModalVector(frame_index=msg.frame_index, basis_id=self.p["basis_id"],
                          quantity=ModalVector.RECONSTRUCTED_RESIDUAL)
        res.header.stamp = now
        res.coefficients_m = to_float64_field(residual_m)
        self.res_pub.publish(res)
        cmd = DmCommand(frame_index=self.command_index, answers_frame_index=msg.frame_index,
                        basis_id=self.p["basis_id"], space=DmCommand.MODAL)
        cmd.header.stamp = now
        cmd.values_m = to_float64_field(self.command_m)
        self.cmd_pub.publish(cmd)
        self.command_index += 1
        self.count_processed(msg.frame_index, started)


def main(args=None):
    raise SystemExit(run_node(RtcNode, args))
