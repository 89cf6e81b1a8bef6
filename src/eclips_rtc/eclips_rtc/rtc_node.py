"""RTC node: modal reconstruction and per-mode control, one DM command per WFS frame.

The calibration (interaction matrix, reconstructor) comes from ``eclips_calibrate``;
the controllers from a ControllerSet file written by the analytic optimiser
(per-mode integrator gains or predictive ARMA coefficients), or, without one, an
integrator with the same gain on every mode. Every controller is checked for
closed-loop stability at the configured rate and delay before the node starts.
"""
from __future__ import annotations

import time

from eclips_common.msgconv import from_float64_field, stamp_from_seconds, to_float64_field
from eclips_common.node import LoopNode, run_node
from eclips_common.params import (DELAY_FRAMES, NUM_MODES, PIXELS_ACROSS, RATE_HZ, TIMING, Param, ParameterError,
                                  declare_parameters, load_file)
from eclips_common.qos import LOOP_QOS, TOPIC_COMMAND, TOPIC_RECONSTRUCTED, TOPIC_WFS_IMAGE
from eclips_msgs.msg import DmCommand, ModalVector, WfsFrame
from eclips_wfs.calibration import Calibration

from .rtc import ControllerSet, ModalRtc
from .transfer import LoopModel

PARAMS = [
    RATE_HZ,
    TIMING,
    DELAY_FRAMES,
    Param("calibration_file", "", "WFS calibration (npz from eclips_calibrate)"),
    Param("controller_file", "", "per-mode controllers (ControllerSet npz); '' = integrator_gain on every mode"),
    Param("integrator_gain", 0.3, "gain of every mode when no controller_file is given",
          min_value=0.0, max_value=2.0),
    NUM_MODES,
    PIXELS_ACROSS,
]


class RtcNode(LoopNode):
    def __init__(self, **node_kwargs):
        super().__init__("rtc", **node_kwargs)
        self.p = declare_parameters(self, PARAMS)
        self.rtc = self._build_rtc()
        self.basis_id = self.rtc.calibration.basis_id
        self.image_shape = self.rtc.calibration.reference_image.shape
        self.command_index = 0
        self.last_wfs_index = -1
        self.cmd_pub = self.create_publisher(DmCommand, TOPIC_COMMAND, LOOP_QOS)
        self.res_pub = self.create_publisher(ModalVector, TOPIC_RECONSTRUCTED, LOOP_QOS)
        self.outputs = [self.cmd_pub]
        self.create_subscription(WfsFrame, TOPIC_WFS_IMAGE, self.on_image, LOOP_QOS)
        self.get_logger().info(f"{self.rtc.num_modes} modes of {self.basis_id}, "
                               f"{self.p['rate_hz']} Hz, {self.p['delay_frames']} frames delay")

    def _build_rtc(self) -> ModalRtc:
        p, name = self.p, self.get_name()
        calibration = load_file(name, "calibration_file", p["calibration_file"], Calibration.load)
        if calibration.pixels_across != p["pixels_across"]:
            raise ParameterError(name, "pixels_across", f"is {p['pixels_across']}, calibration_file is for "
                                 f"{calibration.pixels_across} px across")
        loop = LoopModel(p["rate_hz"], p["delay_frames"])
        if p["controller_file"]:
            controllers = load_file(name, "controller_file", p["controller_file"], ControllerSet.load)
            if controllers.basis_id != calibration.basis_id:
                raise ParameterError(name, "controller_file", f"is for basis '{controllers.basis_id}', "
                                     f"the calibration for '{calibration.basis_id}'")
            if controllers.num_modes != p["num_modes"]:
                raise ParameterError(name, "num_modes", f"is {p['num_modes']}, controller_file has "
                                     f"{controllers.num_modes} modes")
        else:
            controllers = ControllerSet.integrators([p["integrator_gain"]] * p["num_modes"],
                                                    calibration.basis_id, p["rate_hz"], p["delay_frames"])
        if p["num_modes"] > calibration.num_modes:
            raise ParameterError(name, "num_modes", f"is {p['num_modes']}, the calibration has "
                                 f"{calibration.num_modes} modes")
        try:
            bank = controllers.bank(loop)
        except ValueError as exc:
            source = "controller_file" if p["controller_file"] else "integrator_gain"
            raise ParameterError(name, source, f"refused: {exc}") from exc
        return ModalRtc(calibration, bank)

    def on_image(self, msg: WfsFrame) -> None:
        started = time.perf_counter()
        self.times.mark("received", msg.frame_index, time.time())
        if msg.frame_index <= self.last_wfs_index:
            self.count_rejected(f"WFS frame {msg.frame_index} out of order or duplicate "
                                f"(last {self.last_wfs_index})")
            return
        try:
            image_e = from_float64_field(msg.image_e, self.image_shape, name="WfsFrame.image_e")
            estimate_m, command_m = self.rtc.step(image_e)
        except ValueError as exc:
            self.count_rejected(f"WFS frame {msg.frame_index}: {exc}")
            return
        if self.last_wfs_index >= 0:
            self.frames_lost += msg.frame_index - self.last_wfs_index - 1
        self.last_wfs_index = msg.frame_index
        stamp = msg.header.stamp if self.p["timing"] == "lockstep" else stamp_from_seconds(time.time())
        res = ModalVector(frame_index=msg.frame_index, basis_id=self.basis_id,
                          quantity=ModalVector.RECONSTRUCTED_RESIDUAL)
        res.header.stamp = stamp
        res.coefficients_m = to_float64_field(estimate_m)
        self.res_pub.publish(res)
        cmd = DmCommand(frame_index=self.command_index, answers_frame_index=msg.frame_index,
                        exposure_end_s=msg.exposure_start_s + msg.exposure_s,
                        basis_id=self.basis_id, space=DmCommand.MODAL)
        cmd.header.stamp = stamp
        cmd.values_m = to_float64_field(command_m)
        self.cmd_pub.publish(cmd)
        self.times.mark("published", msg.frame_index, time.time())
        self.command_index += 1
        self.count_processed(msg.frame_index, started)


def main(args=None):
    raise SystemExit(run_node(RtcNode, args))
