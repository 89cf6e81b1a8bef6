"""WFS node: telescope OPD minus DM, exposed on the Zernike WFS, with photon and read noise.

Subscribes to the telescope OPD frames (each the mean over its exposure window)
and to the DM surfaces (each with the time it was applied), and publishes one
detector image per telescope frame, plus, as ground truth for the analysis, the
projections of the telescope OPD and of the residual on the control basis.

Timing:

- ``lockstep``: frame k is exposed once every DM command that lands inside its
  window has arrived, i.e. the DM has answered frame
  ``last_command_affecting(k, delay_frames)``. Frames wait in a buffer until then,
  so the images do not depend on message timing.
- ``realtime``: frame k is exposed on arrival with the DM states applied so far
  (wall-clock times). A DM state applied inside the window after the image was
  formed is a late DM update: it is counted in ``frames_late``.
"""
from __future__ import annotations

import time

import numpy as np

from eclips_common.msgconv import from_float64_field, stamp_from_seconds, to_float64_field
from eclips_common.node import LoopNode, run_node
from eclips_common.params import (BASIS_FILE, DELAY_FRAMES, GRID_SIZE_PX, PIXELS_ACROSS, RATE_HZ, TIMING, Param,
                                  ParameterError, declare_parameters, load_file)
from eclips_common.qos import (LOOP_QOS, TOPIC_DM_SURFACE, TOPIC_OPD, TOPIC_TRUE_DISTURBANCE,
                               TOPIC_TRUE_RESIDUAL, TOPIC_WFS_IMAGE, VECTOR_QOS)
from eclips_disturbance.pca import PcaBasis
from eclips_disturbance.pupil import make_luvoir_a_pupil
from eclips_msgs.msg import DmSurface, ModalVector, OpdFrame, WfsFrame

from .detector import ZwfsDetector
from .sensor import ExposureModel, last_command_affecting
from .zwfs import DEFAULT_DOT_DIAMETER_LOD, make_zwfs_pair

# DM states kept before the latest one when no exposure consumes them [s].
DM_HISTORY_S = 1.0

PARAMS = [
    RATE_HZ,
    TIMING,
    DELAY_FRAMES,
    GRID_SIZE_PX,
    PIXELS_ACROSS,
    Param("dot_diameter_lod", DEFAULT_DOT_DIAMETER_LOD, "ZWFS dot diameter [lambda/D]", min_value=0.1, max_value=10.0),
    Param("magnitude_v", 5.0, "V magnitude of the guide star", min_value=-10.0, max_value=25.0),
    Param("read_noise_e", 1.0, "detector read noise [e- rms]", min_value=0.0, max_value=100.0),
    Param("seed", 1, "seed of the photon and read noise", min_value=0),
    BASIS_FILE,
]


class WfsNode(LoopNode):
    def __init__(self, **node_kwargs):
        super().__init__("wfs", **node_kwargs)
        self.p = declare_parameters(self, PARAMS)
        p = self.p
        self.period_s = 1.0 / p["rate_hz"]
        n = p["grid_size_px"]
        self.dm_shape = (n, n)
        if n % p["pixels_across"]:
            raise ParameterError(self.get_name(), "pixels_across",
                                 f"({p['pixels_across']}) must divide grid_size_px ({n})")
        _, fast = make_zwfs_pair(make_luvoir_a_pupil(n), dot_diameter_lod=p["dot_diameter_lod"])
        detector = ZwfsDetector(fast, p["pixels_across"], read_noise_e=p["read_noise_e"])
        self.exposure = ExposureModel(detector, p["magnitude_v"], self.period_s, p["seed"])
        self.basis = self._load_basis()
        self.pending: dict[int, OpdFrame] = {}
        self.next_frame = 0
        self.dm_answered = -1
        self.last_image_window = (-np.inf, -np.inf)
        self.image_pub = self.create_publisher(WfsFrame, TOPIC_WFS_IMAGE, LOOP_QOS)
        self.residual_pub = self.create_publisher(ModalVector, TOPIC_TRUE_RESIDUAL, VECTOR_QOS)
        self.disturbance_pub = self.create_publisher(ModalVector, TOPIC_TRUE_DISTURBANCE, VECTOR_QOS)
        self.outputs = [self.image_pub]
        self.create_subscription(OpdFrame, TOPIC_OPD, self.on_opd, LOOP_QOS)
        self.create_subscription(DmSurface, TOPIC_DM_SURFACE, self.on_dm, LOOP_QOS)

    def _load_basis(self) -> PcaBasis | None:
        # Without a basis the node still senses; it only publishes no ground truth.
        if not self.p["basis_file"]:
            return None
        basis = load_file(self.get_name(), "basis_file", self.p["basis_file"], PcaBasis.load)
        if basis.modes_m.shape[1:] != self.dm_shape:
            raise ParameterError(self.get_name(), "basis_file",
                                 f"holds modes of shape {basis.modes_m.shape[1:]}, grid_size_px is {self.dm_shape[0]}")
        return basis

    def on_dm(self, msg: DmSurface) -> None:
        self.times.mark("dm_received", msg.answers_frame_index, time.time())
        try:
            opd_m = from_float64_field(msg.opd_m, self.dm_shape, name="DmSurface.opd_m").copy()
            self.exposure.dm.add(msg.applied_time_s, opd_m)
        except ValueError as exc:
            self.count_rejected(str(exc))
            return
        if self.last_image_window[0] <= msg.applied_time_s < self.last_image_window[1]:
            self.frames_late += 1
        self.dm_answered = max(self.dm_answered, msg.answers_frame_index)
        # Exposures only forget the DM states they are past; without exposures (no
        # telescope frames) safe-state surfaces would pile up.
        self.exposure.dm.discard_before(msg.applied_time_s - DM_HISTORY_S)
        self.process_ready()

    def on_opd(self, msg: OpdFrame) -> None:
        self.times.mark("received", msg.frame_index, time.time())
        if msg.frame_index < self.next_frame or msg.frame_index in self.pending:
            self.count_rejected(f"OPD frame {msg.frame_index} duplicate or out of order "
                                f"(next expected {self.next_frame})")
            return
        if msg.grid_size_px != self.dm_shape[0]:
            self.count_rejected(f"OPD frame {msg.frame_index} is {msg.grid_size_px} px across, "
                                f"grid_size_px is {self.dm_shape[0]}")
            return
        self.pending[msg.frame_index] = msg
        self.process_ready()

    def _ready(self, k: int) -> bool:
        if self.p["timing"] == "realtime":
            return True
        return self.dm_answered >= last_command_affecting(k, self.p["delay_frames"])

    def process_ready(self) -> None:
        while self.pending:
            k = min(self.pending)
            if not self._ready(k):
                return
            if k > self.next_frame:
                self.frames_lost += k - self.next_frame
            self.expose(self.pending.pop(k))
            self.next_frame = k + 1

    def expose(self, msg: OpdFrame) -> None:
        started = time.perf_counter()
        try:
            opd_m = from_float64_field(msg.opd_m, self.dm_shape, name="OpdFrame.opd_m")
        except ValueError as exc:
            self.count_rejected(f"OPD frame {msg.frame_index}: {exc}")
            return
        start_s = msg.exposure_start_s
        end_s = start_s + (msg.exposure_s or self.period_s)
        result = self.exposure.expose(msg.frame_index, opd_m, start_s, end_s)
        self.exposure.dm.discard_before(end_s)
        self.last_image_window = (start_s, end_s)
        stamp = msg.header.stamp if self.p["timing"] == "lockstep" else stamp_from_seconds(time.time())
        out = WfsFrame(frame_index=msg.frame_index, exposure_start_s=start_s, exposure_s=end_s - start_s,
                       grid_size_px=self.p["pixels_across"],
                       pixel_scale_m=msg.pixel_scale_m * self.dm_shape[0] / self.p["pixels_across"],
                       pupil_id=msg.pupil_id, star_magnitude_v=float(self.p["magnitude_v"]))
        out.header.stamp = stamp
        out.image_e = to_float64_field(result.image_e)
        self.image_pub.publish(out)
        self.times.mark("published", msg.frame_index, time.time())
        if self.basis is not None:
            truths = self.basis.project(np.stack([opd_m, result.residual_opd_m]), remove_mean=False)
            for pub, quantity, coefficients_m in ((self.disturbance_pub, ModalVector.DISTURBANCE, truths[0]),
                                                  (self.residual_pub, ModalVector.TRUE_RESIDUAL, truths[1])):
                vec = ModalVector(frame_index=msg.frame_index, basis_id=self.basis.basis_id, quantity=quantity)
                vec.header.stamp = stamp
                vec.coefficients_m = to_float64_field(coefficients_m)
                pub.publish(vec)
        self.count_processed(msg.frame_index, started)


def main(args=None):
    raise SystemExit(run_node(WfsNode, args))
