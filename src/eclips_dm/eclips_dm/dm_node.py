"""DM node: applies each command a pure delay after the exposure it answers, and holds it.

Each applied command is published as a DmState (the modal command, or the clipped
actuator strokes), which the WFS turns into OPD with the same DM model; one applied
command in ``record_decimation`` is also published as a full OPD map (DmSurface)
for the recorder.

The command answering the exposure that ended at t_e takes effect at
t_e + delay_frames / rate_hz and is held until the next one (zero-order hold).

- ``lockstep``: time is simulated: the surface is published at once, stamped with
  that application time; the WFS weights it into the exposures it overlaps.
- ``realtime``: each command is applied at its wall-clock time by the node's
  real-time thread (LoopNode.call_at), in time order; a command that arrives
  after its application time is applied at once (after any earlier one still
  due) and counted late if more than half a frame late.

Command watchdog (``realtime`` only): the RTC sends a command every frame, a
safe-state one included. When none came for ``command_timeout_frames`` frame
periods (the RTC, or the link to it, is gone) the DM enters its own safe state,
``safe_hold``: it holds its shape, as any DM does, and says so (status, a WARN, a
NODE_STATE event); the next command puts it back to ``running``. The end of the
series (the telescope ``finished``) stops the watch.
"""
from __future__ import annotations

import threading
import time

from eclips_common.msgconv import from_float64_field
from eclips_common.node import LoopNode, run_node
from eclips_common.params import (BASIS_FILE, DELAY_FRAMES, GRID_SIZE_PX, NUM_ACTUATORS_ACROSS, NUM_MODES,
                                  RATE_HZ, RECORD_DECIMATION, RECORDED, TIMING, Param, ParameterError,
                                  declare_parameters, load_file)
from eclips_common.qos import LOOP_QOS, STATUS_QOS, TOPIC_COMMAND, TOPIC_DM_STATE, TOPIC_RECORD_DM_SURFACE, TOPIC_STATUS
from eclips_common.watchdog import StreamWatchdog
from eclips_common.wire import WirePublisher, create_wire_subscription, stamp_fields
from eclips_disturbance.pca import PcaBasis
from eclips_msgs.msg import DmCommand, DmState, DmSurface, LoopStatus

from .driver import DmDriver
from .state import DmShape, make_modal_dm, opd_of_shape, shape_of_command

PARAMS = [
    RATE_HZ,
    TIMING,
    DELAY_FRAMES,
    GRID_SIZE_PX,
    BASIS_FILE,
    NUM_MODES,
    NUM_ACTUATORS_ACROSS,
    Param("stroke_m", 1e-6, "surface stroke limit of each actuator [m]", min_value=1e-12, max_value=1e-3),
    RECORD_DECIMATION,
    RECORDED,
    Param("command_timeout_frames", 5, "realtime only: no command for this many frame periods puts the DM in "
          "its safe state (it holds its shape and says so); 0 = never", min_value=0),
]
RUNNING, SAFE_HOLD = "running", "safe_hold"


class DmNode(LoopNode):
    def __init__(self, **node_kwargs):
        super().__init__("dm", **node_kwargs)
        self.p = declare_parameters(self, PARAMS)
        self.driver, self.basis_id = self._build_driver()
        self.pupil_id = f"luvoir_a_{self.p['grid_size_px']}px"
        self.period_s = 1.0 / self.p["rate_hz"]
        self.last_answered = -1
        self.last_apply_s = -float("inf")
        self.state_index = 0
        self.pub = WirePublisher(self, DmState, TOPIC_DM_STATE, LOOP_QOS)
        self.add_output(self.pub)
        self.decimation = self.p["record_decimation"]
        self.surface_pub = self.create_record_publisher(DmSurface, TOPIC_RECORD_DM_SURFACE, self.decimation,
                                                        self.p["recorded"])
        create_wire_subscription(self, DmCommand, TOPIC_COMMAND, self.on_command, LOOP_QOS,
                                 on_error=self.count_rejected)
        self.watchdog = None
        # The watchdog runs on the real-time thread, the commands on the executor's.
        self._watch_lock = threading.Lock()
        self._watching = self._watch_stopped = False
        if self.p["timing"] == "realtime" and self.p["command_timeout_frames"]:
            self.watchdog = StreamWatchdog(self.period_s, self.p["command_timeout_frames"])
            self.create_subscription(LoopStatus, TOPIC_STATUS, self.on_status, STATUS_QOS)

    def _build_driver(self) -> tuple[DmDriver, str]:
        p, name = self.p, self.get_name()
        basis = load_file(name, "basis_file", p["basis_file"], PcaBasis.load)
        n = p["grid_size_px"]
        if basis.modes_m.shape[1:] != (n, n):
            raise ParameterError(name, "basis_file", f"holds modes of shape {basis.modes_m.shape[1:]}, "
                                 f"grid_size_px is {n}")
        if p["num_modes"] > basis.num_modes:
            raise ParameterError(name, "num_modes", f"is {p['num_modes']}, the basis has {basis.num_modes}")
        modal = make_modal_dm(basis.modes_m[:p["num_modes"]], p["num_actuators_across"], p["stroke_m"])
        return DmDriver(modal, p["delay_frames"], 1.0 / p["rate_hz"]), basis.basis_id

    def on_command(self, cmd: dict) -> None:
        started = time.perf_counter()
        answers = cmd["answers_frame_index"]
        self.times.mark("received", answers, time.time())
        self.count_input(TOPIC_COMMAND, cmd["frame_index"])
        if cmd["space"] != DmCommand.MODAL or cmd["basis_id"] != self.basis_id:
            self.count_rejected(f"command {cmd['frame_index']}: basis '{cmd['basis_id']}' space {cmd['space']}, "
                                f"expected modal '{self.basis_id}'", kind="foreign")
            return
        if not cmd["safe_state"] and answers <= self.last_answered:
            self.count_rejected(f"command {cmd['frame_index']} answers frame {answers}, after one answering "
                                f"frame {self.last_answered} (out of order or duplicate)", kind="order")
            return
        try:
            values_m = from_float64_field(cmd["values_m"], (self.driver.num_modes,), name="DmCommand.values_m")
        except ValueError as exc:
            self.count_rejected(f"command {cmd['frame_index']}: {exc}", kind="values")
            return
        self.last_answered = max(self.last_answered, answers)
        if self.watchdog is not None:
            self._command_arrived(time.time())
        shape = shape_of_command(self.driver.modal_dm, values_m)
        apply_s = self.driver.apply_time_s(cmd["exposure_end_s"])
        self.times.mark("due", answers, apply_s)
        others_s = 0.0
        if self.p["timing"] == "lockstep":
            self.publish_state(cmd, shape, apply_s)
            others_s = self.pub.direct_readers_s   # the WFS and telescope it ran, if it ran them
        else:
            # Never before a command that precedes it (a safe-state command is due at
            # once, the loop command before it 1.5 frames after its exposure).
            apply_s = max(apply_s, self.last_apply_s)
            self.last_apply_s = apply_s
            self.call_at(apply_s, lambda: self.apply_now(apply_s, cmd, shape))
        # Safe-state commands answer no new frame: the frame accounting counts loop commands.
        if not cmd["safe_state"]:
            self.count_processed(answers, started, others_s=others_s)

    def _command_arrived(self, now_s: float) -> None:
        with self._watch_lock:
            outage_s = self.watchdog.frame(now_s)
            if outage_s is not None:
                self.set_state(RUNNING, f"commands again after {outage_s * 1e3:.1f} ms "
                                        f"({outage_s / self.period_s:.1f} frames) without one", "info")
            if not self._watching and not self._watch_stopped:
                self._watching = True
                self.call_at(self.watchdog.deadline_s, self._watch)

    def _watch(self) -> None:
        """Real-time thread: wakes at the watchdog's deadline; enters the safe state if no command came."""
        with self._watch_lock:
            if self._watch_stopped:
                self._watching = False
                return
            now_s = time.time()
            silence_s = self.watchdog.check(now_s)
            if silence_s is None and not self.watchdog.stopped:
                self.call_at(max(self.watchdog.deadline_s, now_s), self._watch)
                return
            self._watching = False
            if silence_s is not None:
                self.set_state(SAFE_HOLD, f"no command for {silence_s * 1e3:.1f} ms "
                                          f"({silence_s / self.period_s:.2f} frames) after the one answering frame "
                                          f"{self.last_answered}: holding its shape", "warning")

    def on_status(self, msg: LoopStatus) -> None:
        """At the end of the series no more commands come: that is not an RTC failure."""
        if msg.node_name == "telescope" and msg.state == "finished":
            with self._watch_lock:
                self._watch_stopped = True

    def apply_now(self, apply_s: float, cmd: dict, shape: DmShape) -> None:
        """Apply a command whose time has come (real time), counting it late if it is."""
        now_s = time.time()
        if now_s - apply_s > 0.5 * self.period_s and not cmd["safe_state"]:
            self.frames_late += 1
        self.publish_state(cmd, shape, now_s)

    def publish_state(self, cmd: dict, shape: DmShape, applied_s: float) -> None:
        """Publish the shape now held (DmState), and one in ``record_decimation`` as a full map."""
        stamp = stamp_fields(applied_s)
        self.pub.publish({
            **stamp, "state_index": self.state_index, "command_frame_index": cmd["frame_index"],
            "answers_frame_index": cmd["answers_frame_index"], "applied_time_s": applied_s,
            "basis_id": self.basis_id, "clipped_actuators": shape.clipped, "modal_m": shape.modal_m,
            "actuators_m": shape.actuators_m})
        if self.surface_pub is not None and self.state_index % self.decimation == 0:
            opd_m = opd_of_shape(self.driver.modal_dm, shape.modal_m, shape.actuators_m)
            self.surface_pub.publish({
                **stamp, "command_frame_index": cmd["frame_index"], "answers_frame_index": cmd["answers_frame_index"],
                "applied_time_s": applied_s, "grid_size_px": opd_m.shape[0], "pixel_scale_m": 15.0 / opd_m.shape[0],
                "pupil_id": self.pupil_id, "clipped_actuators": shape.clipped, "opd_m": opd_m})
        self.state_index += 1
        self.times.mark("applied", cmd["answers_frame_index"], applied_s)


def main(args=None):
    raise SystemExit(run_node(DmNode, args))
