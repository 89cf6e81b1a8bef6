"""WFS node: telescope OPD minus DM, exposed on the Zernike WFS, with photon and read noise.

Subscribes to the telescope OPD frames (each the mean over its exposure window)
and to the DM states (each with the time it was applied; the OPD follows from the
same DM model as the DM node's, eclips_dm.state), and publishes one detector image
per telescope frame, carrying as ground truth for the analysis the projections of
the telescope OPD and of the residual on the control basis. One frame in
``record_decimation`` also goes to the recorder's topic.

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

from eclips_common import table1
from eclips_common.msgconv import from_float64_field
from eclips_common.node import REHEARSALS, LoopNode, run_node
from eclips_common.params import (BASIS_FILE, DELAY_FRAMES, GRID_SIZE_PX, NUM_ACTUATORS_ACROSS, NUM_MODES,
                                  PIXELS_ACROSS, RATE_HZ, READ_NOISE_E, RECORD_DECIMATION, RECORDED, TIMING, Param,
                                  ParameterError, declare_parameters, load_file)
from eclips_common.qos import (LOOP_QOS, TOPIC_DM_STATE, TOPIC_OPD, TOPIC_RECORD_WFS_IMAGE,
                               TOPIC_WFS_IMAGE)
from eclips_common.wire import WirePublisher, create_wire_subscription
from eclips_disturbance.pca import PcaBasis
from eclips_disturbance.pupil import make_luvoir_a_pupil
from eclips_dm.state import make_modal_dm, opd_of_shape
from eclips_msgs.msg import DmState, OpdFrame, WfsFrame

from .detector import ZwfsDetector
from .sensor import DmHistory, DmTruth, ExposureModel, ModalDmHistory, last_command_affecting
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
    Param("magnitude_v", table1.MAGNITUDE_V, "V magnitude of the guide star", min_value=-10.0, max_value=25.0),
    READ_NOISE_E,
    Param("seed", 1, "seed of the photon and read noise", min_value=0),
    BASIS_FILE,
    NUM_MODES,
    NUM_ACTUATORS_ACROSS,
    RECORD_DECIMATION,
    RECORDED,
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
        self.dm_model = None
        if self.basis is not None:
            if p["num_modes"] > self.basis.num_modes:
                raise ParameterError(self.get_name(), "num_modes", f"is {p['num_modes']}, the basis has "
                                     f"{self.basis.num_modes}")
            self.dm_model = make_modal_dm(self.basis.modes_m[:p["num_modes"]], p["num_actuators_across"])
            self.dm_truth = DmTruth(self.basis, self.dm_model.fitted_opd_m)
            self.dm_truths = DmHistory(np.zeros(self.basis.num_modes))
            self.exposure.dm = ModalDmHistory(self.dm_model)
        self.pending: dict[int, dict] = {}
        self.next_frame = 0
        self.dm_answered = -1
        self.last_image_window = (-np.inf, -np.inf)
        self.image_pub = WirePublisher(self, WfsFrame, TOPIC_WFS_IMAGE, LOOP_QOS)
        self.add_output(self.image_pub)
        self.decimation = p["record_decimation"]
        self.record_pub = self.create_record_publisher(WfsFrame, TOPIC_RECORD_WFS_IMAGE, self.decimation,
                                                       p["recorded"])
        create_wire_subscription(self, OpdFrame, TOPIC_OPD, self.on_opd, LOOP_QOS, on_error=self.count_rejected)
        create_wire_subscription(self, DmState, TOPIC_DM_STATE, self.on_dm, LOOP_QOS, on_error=self.count_rejected)

    def _load_basis(self) -> PcaBasis | None:
        # Without a basis the node still senses the telescope; it publishes no ground
        # truth and cannot follow a DM (whose states are modal).
        if not self.p["basis_file"]:
            return None
        basis = load_file(self.get_name(), "basis_file", self.p["basis_file"], PcaBasis.load)
        if basis.modes_m.shape[1:] != self.dm_shape:
            raise ParameterError(self.get_name(), "basis_file",
                                 f"holds modes of shape {basis.modes_m.shape[1:]}, grid_size_px is {self.dm_shape[0]}")
        return basis

    def on_dm(self, state: dict) -> None:
        answers = state["answers_frame_index"]
        self.times.mark("dm_received", answers, time.time())
        # A DM state that never arrived leaves its exposures with the previous shape: counted per hop.
        self.count_input(TOPIC_DM_STATE, state["state_index"])
        if self.dm_model is None:
            self.count_rejected("DM state received, but without basis_file the WFS has no DM model", kind="dm")
            return
        if state["basis_id"] != self.basis.basis_id:
            self.count_rejected(f"DM state {state['state_index']} in basis '{state['basis_id']}', expected "
                                f"'{self.basis.basis_id}'", kind="dm")
            return
        try:
            modal_m = from_float64_field(state["modal_m"], (self.dm_model.num_modes,), name="DmState.modal_m")
            actuators_m = from_float64_field(state["actuators_m"], name="DmState.actuators_m")
            # A modal state needs no map (ModalDmHistory); clipped strokes do.
            clipped_opd_m = None if len(actuators_m) == 0 else opd_of_shape(self.dm_model, modal_m, actuators_m)
            truth_m = self.dm_truth.of_state(modal_m, actuators_m, clipped_opd_m)
            self.exposure.dm.add(state["applied_time_s"], modal_m, clipped_opd_m)
            self.dm_truths.add(state["applied_time_s"], truth_m)
        except ValueError as exc:
            self.count_rejected(str(exc), kind="dm")
            return
        applied_s = state["applied_time_s"]
        if self.last_image_window[0] <= applied_s < self.last_image_window[1]:
            self.frames_late += 1
        self.dm_answered = max(self.dm_answered, answers)
        # Exposures only forget the DM states they are past; without exposures (no
        # telescope frames) safe-state surfaces would pile up.
        self.exposure.dm.discard_before(applied_s - DM_HISTORY_S)
        self.dm_truths.discard_before(applied_s - DM_HISTORY_S)
        self.process_ready()

    def on_opd(self, frame: dict) -> None:
        k = frame["frame_index"]
        self.times.mark("received", k, time.time())
        self.count_input(TOPIC_OPD, k)
        if k < self.next_frame or k in self.pending:
            self.count_rejected(f"OPD frame {k} duplicate or out of order (next expected {self.next_frame})",
                                kind="order")
            return
        if frame["grid_size_px"] != self.dm_shape[0]:
            self.count_rejected(f"OPD frame {k} is {frame['grid_size_px']} px across, "
                                f"grid_size_px is {self.dm_shape[0]}", kind="size")
            return
        self.pending[k] = frame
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

    def expose(self, frame: dict) -> None:
        started = time.perf_counter()
        k = frame["frame_index"]
        try:
            opd_m = from_float64_field(frame["opd_m"], self.dm_shape, name="OpdFrame.opd_m")
        except ValueError as exc:
            self.count_rejected(f"OPD frame {k}: {exc}", kind="values")
            return
        # Before the exposure: a frame whose projection is refused costs nothing more.
        disturbance_m = None if self.basis is None else self._disturbance_on_basis(frame, opd_m)
        if self.basis is not None and disturbance_m is None:
            return
        start_s = frame["exposure_start_s"]
        end_s = start_s + (frame["exposure_s"] or self.period_s)
        result = self.exposure.expose(k, opd_m, start_s, end_s)
        result.image_e.flags.writeable = False   # a fresh image no one changes: readers in the process share it
        truths = ((), ())
        if disturbance_m is not None:
            truths = (disturbance_m, disturbance_m - self.dm_truths.mean_opd_m(start_s, end_s))
            self.dm_truths.discard_before(end_s)
        self.exposure.dm.discard_before(end_s)
        self.last_image_window = (start_s, end_s)
        record = self.record_pub if self.record_pub is not None and k % self.decimation == 0 else None
        self.image_pub.publish({
            **self.stamp_like(frame), "frame_index": k, "exposure_start_s": start_s, "exposure_s": end_s - start_s,
            "grid_size_px": self.p["pixels_across"],
            "pixel_scale_m": frame["pixel_scale_m"] * self.dm_shape[0] / self.p["pixels_across"],
            "pupil_id": frame["pupil_id"], "star_magnitude_v": float(self.p["magnitude_v"]),
            "image_e": result.image_e, "basis_id": self.basis.basis_id if self.basis is not None else "",
            "true_disturbance_m": truths[0], "true_residual_m": truths[1]}, also=record)
        self.times.mark("published", k, self.image_pub.sent_at_s)
        self.count_processed(k, started, others_s=self.image_pub.direct_readers_s)

    def rehearse(self) -> None:
        """A flat frame's exposure and projections, :data:`REHEARSALS` times; the exposure model's
        output is a fresh array and its noise is seeded by the frame index, so nothing changes."""
        flat_m = np.zeros(self.dm_shape)
        for _ in range(REHEARSALS):
            self.exposure.expose(0, flat_m, 0.0, self.period_s)
            if self.basis is not None:
                self.basis.project(flat_m, remove_mean=False)
                self.dm_truths.mean_opd_m(0.0, self.period_s)

    def _disturbance_on_basis(self, frame: dict, opd_m: np.ndarray) -> np.ndarray | None:
        """The frame's OPD on the basis: the telescope's projection when it sent one on this basis, else its own.

        None (the frame counted rejected) when the projection sent holds a NaN or infinity.
        """
        sent_m = frame["basis_coefficients_m"]
        if frame["basis_id"] != self.basis.basis_id or sent_m.size != self.basis.num_modes:
            return self.basis.project(opd_m, remove_mean=False)
        try:
            return from_float64_field(sent_m, (self.basis.num_modes,), name="OpdFrame.basis_coefficients_m")
        except ValueError as exc:
            self.count_rejected(f"OPD frame {frame['frame_index']}: {exc}", kind="values")
            return None


def main(args=None):
    raise SystemExit(run_node(WfsNode, args))
