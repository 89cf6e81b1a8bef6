"""DM node: applies each command a pure delay after the exposure it answers, and holds it.

The command answering the exposure that ended at t_e takes effect at
t_e + delay_frames / rate_hz and is held until the next one (zero-order hold).

- ``lockstep``: time is simulated: the surface is published at once, stamped with
  that application time; the WFS weights it into the exposures it overlaps.
- ``realtime``: each command is applied at its wall-clock time by the node's
  real-time thread (LoopNode.call_at), in time order; a command that arrives
  after its application time is applied at once (after any earlier one still
  due) and counted late if more than half a frame late.
"""
from __future__ import annotations

import time

from eclips_common.msgconv import from_float64_field, stamp_from_seconds, to_float64_field
from eclips_common.node import LoopNode, run_node
from eclips_common.params import (BASIS_FILE, DELAY_FRAMES, GRID_SIZE_PX, NUM_MODES, RATE_HZ, TIMING, Param,
                                  ParameterError, declare_parameters, load_file)
from eclips_common.qos import LOOP_QOS, TOPIC_COMMAND, TOPIC_DM_SURFACE
from eclips_disturbance.pca import PcaBasis
from eclips_disturbance.pupil import make_luvoir_a_pupil
from eclips_msgs.msg import DmCommand, DmSurface

from .dm import DeformableMirror, ModalDm
from .driver import DmDriver

PARAMS = [
    RATE_HZ,
    TIMING,
    DELAY_FRAMES,
    GRID_SIZE_PX,
    BASIS_FILE,
    NUM_MODES,
    Param("num_actuators_across", 64, "actuators across the pupil", min_value=2, max_value=256),
    Param("stroke_m", 1e-6, "surface stroke limit of each actuator [m]", min_value=1e-12, max_value=1e-3),
]


class DmNode(LoopNode):
    def __init__(self, **node_kwargs):
        super().__init__("dm", **node_kwargs)
        self.p = declare_parameters(self, PARAMS)
        self.driver, self.basis_id = self._build_driver()
        self.pupil_id = f"luvoir_a_{self.p['grid_size_px']}px"
        self.period_s = 1.0 / self.p["rate_hz"]
        self.last_answered = -1
        self.last_apply_s = -float("inf")
        self.pub = self.create_publisher(DmSurface, TOPIC_DM_SURFACE, LOOP_QOS)
        self.outputs = [self.pub]
        self.create_subscription(DmCommand, TOPIC_COMMAND, self.on_command, LOOP_QOS)

    def _build_driver(self) -> tuple[DmDriver, str]:
        p, name = self.p, self.get_name()
        basis = load_file(name, "basis_file", p["basis_file"], PcaBasis.load)
        n = p["grid_size_px"]
        if basis.modes_m.shape[1:] != (n, n):
            raise ParameterError(name, "basis_file", f"holds modes of shape {basis.modes_m.shape[1:]}, "
                                 f"grid_size_px is {n}")
        if p["num_modes"] > basis.num_modes:
            raise ParameterError(name, "num_modes", f"is {p['num_modes']}, the basis has {basis.num_modes}")
        mirror = DeformableMirror(make_luvoir_a_pupil(n), p["num_actuators_across"], p["stroke_m"])
        modal = ModalDm(mirror, basis.modes_m[:p["num_modes"]])
        return DmDriver(modal, p["delay_frames"], 1.0 / p["rate_hz"]), basis.basis_id

    def on_command(self, msg: DmCommand) -> None:
        started = time.perf_counter()
        self.times.mark("received", msg.answers_frame_index, time.time())
        if msg.space != DmCommand.MODAL or msg.basis_id != self.basis_id:
            self.count_rejected(f"command {msg.frame_index}: basis '{msg.basis_id}' space {msg.space}, "
                                f"expected modal '{self.basis_id}'")
            return
        if not msg.safe_state and msg.answers_frame_index <= self.last_answered:
            self.count_rejected(f"command {msg.frame_index} answers frame {msg.answers_frame_index}, "
                                f"after one answering frame {self.last_answered} (out of order or duplicate)")
            return
        try:
            values_m = from_float64_field(msg.values_m, (self.driver.num_modes,), name="DmCommand.values_m")
        except ValueError as exc:
            self.count_rejected(f"command {msg.frame_index}: {exc}")
            return
        self.last_answered = max(self.last_answered, msg.answers_frame_index)
        opd_m, clipped = self.driver.opd_m(values_m)
        apply_s = self.driver.apply_time_s(msg.exposure_end_s)
        self.times.mark("due", msg.answers_frame_index, apply_s)
        if self.p["timing"] == "lockstep":
            self.publish_surface(msg, opd_m, clipped, apply_s)
        else:
            # Never before a command that precedes it (a safe-state command is due at
            # once, the loop command before it 1.5 frames after its exposure).
            apply_s = max(apply_s, self.last_apply_s)
            self.last_apply_s = apply_s
            self.call_at(apply_s, lambda: self.apply_now(apply_s, msg, opd_m, clipped))
        # Safe-state commands answer no new frame: the frame accounting counts loop commands.
        if not msg.safe_state:
            self.count_processed(msg.answers_frame_index, started)

    def apply_now(self, apply_s: float, msg: DmCommand, opd_m, clipped: int) -> None:
        """Apply a command whose time has come (real time), counting it late if it is."""
        now_s = time.time()
        if now_s - apply_s > 0.5 * self.period_s and not msg.safe_state:
            self.frames_late += 1
        self.publish_surface(msg, opd_m, clipped, now_s)

    def publish_surface(self, command: DmCommand, opd_m, clipped: int, applied_s: float) -> None:
        out = DmSurface(command_frame_index=command.frame_index,
                        answers_frame_index=command.answers_frame_index, applied_time_s=applied_s,
                        grid_size_px=opd_m.shape[0], pixel_scale_m=15.0 / opd_m.shape[0],
                        pupil_id=self.pupil_id, clipped_actuators=clipped)
        out.header.stamp = stamp_from_seconds(applied_s)
        out.opd_m = to_float64_field(opd_m)
        self.pub.publish(out)
        self.times.mark("applied", command.answers_frame_index, applied_s)


def main(args=None):
    raise SystemExit(run_node(DmNode, args))
