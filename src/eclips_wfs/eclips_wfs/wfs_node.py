"""WFS node: the residual wavefront (telescope OPD minus DM) becomes a detector image."""
from __future__ import annotations

import time

import numpy as np

from eclips_common.msgconv import from_float64_field, stamp_from_seconds, to_float64_field
from eclips_common.node import LoopNode, run_node
from eclips_common.params import Param, declare_parameters
from eclips_common.placeholder import placeholder_image_e
from eclips_common.qos import LOOP_QOS, TOPIC_DM_SURFACE, TOPIC_OPD, TOPIC_WFS_IMAGE
from eclips_msgs.msg import DmSurface, OpdFrame, WfsFrame
from eclips_wfs.photometry import PhotonBudget

PARAMS = [
    Param("rate_hz", 100.0, "loop frame rate [Hz]; exposure = 1 / rate", min_value=1.0, max_value=10000.0),
    Param("grid_size_px", 32, "pixels across the pupil grid", min_value=8, max_value=256),
    Param("magnitude_v", 5.0, "V magnitude of the guide star", min_value=-10.0, max_value=25.0),
    Param("seed", 1, "seed of the detector noise", min_value=0),
]


class WfsNode(LoopNode):
    def __init__(self, **node_kwargs):
        super().__init__("wfs", **node_kwargs)
        self.p = declare_parameters(self, PARAMS)
        self.get_logger().warning("PLACEHOLDER PHYSICS: ideal linear phase sensor")
        n = self.p["grid_size_px"]
        self.exposure_s = 1.0 / self.p["rate_hz"]
        self.photons_per_pixel = float(PhotonBudget().photons_per_pixel(
            self.p["magnitude_v"], self.exposure_s, n))
        self.rng = np.random.default_rng(self.p["seed"])
        self.dm_opd_m = np.zeros((n, n))
        self.pub = self.create_publisher(WfsFrame, TOPIC_WFS_IMAGE, LOOP_QOS)
        self.create_subscription(OpdFrame, TOPIC_OPD, self.on_opd, LOOP_QOS)
        self.create_subscription(DmSurface, TOPIC_DM_SURFACE, self.on_dm, LOOP_QOS)

    def on_dm(self, msg: DmSurface) -> None:
        n = self.p["grid_size_px"]
        try:
            self.dm_opd_m = from_float64_field(msg.opd_m, (n, n), name="DmSurface.opd_m").copy()
        except ValueError as exc:
            self.count_rejected(str(exc))

    def on_opd(self, msg: OpdFrame) -> None:
        started = time.perf_counter()
        n = self.p["grid_size_px"]
        try:
            opd_m = from_float64_field(msg.opd_m, (n, n), name="OpdFrame.opd_m")
        except ValueError as exc:
            self.count_rejected(str(exc))
            return
        image_e = placeholder_image_e(opd_m - self.dm_opd_m, self.photons_per_pixel, self.rng)
        out = WfsFrame()
        out.header.stamp = stamp_from_seconds(time.time())
        out.frame_index = msg.frame_index
        out.exposure_start_s = msg.exposure_start_s
        out.exposure_s = self.exposure_s
        out.grid_size_px = n
        out.pixel_scale_m = msg.pixel_scale_m
        out.pupil_id = msg.pupil_id
        out.star_magnitude_v = float(self.p["magnitude_v"])
        out.image_e = to_float64_field(image_e)
        self.pub.publish(out)
        self.count_processed(msg.frame_index, started)


def main(args=None):
    raise SystemExit(run_node(WfsNode, args))
