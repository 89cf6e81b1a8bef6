"""RTC node: modal reconstruction and per-mode control, one DM command per WFS frame.

The calibration (interaction matrix, reconstructor) comes from ``eclips_calibrate``;
the controllers from a ControllerSet file written by the analytic optimiser
(per-mode integrator gains or predictive ARMA coefficients), or, without one, an
integrator with the same gain on every mode. Every controller is checked for
closed-loop stability at the configured rate and delay before the node starts.

Faults (``docs/faults.md``, logic in ``safety.py``):

- ``realtime`` only: when no WFS frame came for ``wfs_timeout_frames`` periods, the
  RTC enters ``safe_hold`` or ``safe_bleed`` and sends the DM a safe-state command
  every frame; the next WFS frame closes the loop again from the command the DM
  holds. An RTC that has sent no command yet sends none then: it holds nothing,
  and the DM keeps the shape an earlier RTC left. (In lockstep, time stops with
  the frames: a dead WFS stalls the loop.)
- ``realtime`` only: a WFS frame older at arrival than ``max_frame_age_frames``, or
  than the delay past which a mode's closed loop is unstable if it is less
  (``ArmaBank.stable_delay_frames``: its command would land that late, and a backlog
  of such frames makes the loop diverge), is
  skipped (no command; the DM holds; counted late and skipped), and so is every
  older frame still queued behind it: the RTC answers the newest one (it catches
  up at once after a stall instead of going through the backlog frame by frame).
  After ``wfs_timeout_frames`` skipped in a row the RTC is ``skipping`` (the loop
  no longer commands), until its next command.
- When the windowed residual of the controlled modes passes
  ``divergence_threshold_m`` (judged from ``divergence_grace_frames`` frames
  after the loop closes: the start-up transient is not a divergence), the RTC
  opens the loop (``open_loop``): it commands
  the DM flat once and sends nothing more until it is restarted.

Learned controllers (``controller``: ``learned_predictor``, ``lqg``,
``adaptive_integrator``; ``learning.py``, ``online.py``): the loop starts with the
fixed controllers, the RTC keeps the pseudo-open-loop telemetry of every frame
(sent with each command, ``pseudo_open_loop_m``), a fit runs every
``learning_update_period_s`` on the last ``learning_window_s``, and a fit whose closed
loop passes the pole check is swapped in between two frames; a refused one is
logged, the controllers in use stay. Each outcome is a CONTROLLER_UPDATE event.
"""
from __future__ import annotations

import copy
import threading
import time

import numpy as np

from eclips_common import intra
from eclips_common.msgconv import from_float64_field
from eclips_common.node import REHEARSALS, LoopNode, run_node
from eclips_common.params import (DELAY_FRAMES, NUM_MODES, PIXELS_ACROSS, RATE_HZ, READ_NOISE_E, RECORDED, TIMING,
                                  Param, ParameterError, declare_parameters, load_file)
from eclips_common.qos import (LOOP_QOS, STATUS_QOS, TOPIC_COMMAND, TOPIC_STATUS, TOPIC_WFS_IMAGE,
                               VECTOR_QOS)
from eclips_common.watchdog import StreamWatchdog
from eclips_common.wire import WireCodec, create_wire_subscription, stamp_fields
from eclips_msgs.msg import DmCommand, LoopEvent, LoopStatus, WfsFrame
from eclips_wfs.calibration import Calibration

from .learning import LEARNED_KINDS, LearningConfig
from .online import OnlineLearner
from .rtc import ControllerSet, ModalRtc
from .safety import (DIVERGENCE_NOISE_FACTOR, DIVERGENCE_WINDOW_FRAMES, OPEN_LOOP, RUNNING, SAFE_STATES, SKIPPING,
                     DivergenceDetector, SafeCommand)
from .telemetry import PolTelemetry
from .transfer import LoopModel

FIXED = "fixed"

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
    Param("wfs_timeout_frames", 3, "frame periods without a WFS frame after which the DM is put in its safe "
          "state (realtime only)", min_value=1, max_value=1000),
    Param("safe_state", "hold", "DM safe state while the WFS stream is stopped: hold the last command, or "
          "bleed it to flat", choices=tuple(SAFE_STATES)),
    Param("bleed_factor_per_frame", 0.99, "factor on the command each frame in the bleed safe state, in (0, 1)",
          min_value=0.0, max_value=1.0),
    Param("max_frame_age_frames", 10.0, "realtime only: a WFS frame that reaches the RTC more than this many "
          "frame periods after its exposure ended is skipped (no command: the DM holds; counted late), and so is "
          "one older than the delay past which the controllers' loop is unstable, when that is less; "
          "0 = use every frame", min_value=0.0, max_value=1000.0),
    Param("divergence_threshold_m", 1e-9, f"rms of the reconstructed residual of the controlled modes, over "
          f"{DIVERGENCE_WINDOW_FRAMES} frames, that opens the loop [m]", min_value=1e-15, max_value=1.0),
    Param("divergence_noise_factor", DIVERGENCE_NOISE_FACTOR, "the loop opens only where the residual also "
          "passes this many times the rms the WFS noise alone gives the measured residual of the controlled modes "
          "(the image's photon and read noise through the reconstructor and each mode's closed loop); 0 = "
          "divergence_threshold_m alone", min_value=0.0, max_value=1e3),
    READ_NOISE_E,
    Param("divergence_grace_frames", 100, "frames after the loop closes (start, resume) that the divergence "
          "detector does not judge: the start-up transient", min_value=0, max_value=1_000_000),
    Param("controller", FIXED, "fixed: controller_file, or integrator_gain on every mode; learned_predictor, "
          "lqg, adaptive_integrator: start as fixed, then learn from the pseudo-open-loop telemetry",
          choices=(FIXED,) + LEARNED_KINDS),
    Param("learning_update_period_s", 2.0, "time between two fits of a learned controller [s] (simulated time "
          "in lockstep)", min_value=0.001, max_value=3600.0),
    Param("learning_window_s", 10.0, "telemetry a fit uses, the most recent [s]", min_value=0.01,
          max_value=600.0),
    Param("learning_min_window_s", 2.0, "telemetry before the first fit [s]; <= learning_window_s",
          min_value=0.01, max_value=600.0),
    Param("learning_max_fits", 0, "fits after which the learned controller in use stays (frozen); 0 = no limit",
          min_value=0, max_value=1_000_000),
    Param("learning_delay_margin_frames", 0.0, "a learned controller must keep the loop stable with the delay off "
          "by up to this many frames, or it is refused; 0 = the nominal delay only", min_value=0.0, max_value=10.0),
    Param("predictor_order", 10, "learned_predictor: taps of the POL predictor per mode", min_value=1,
          max_value=200),
    Param("predictor_regularisation", -1.0, "learned_predictor: ridge weight, relative to the mean power of "
          "its regressors; -1 = chosen by cross-validation on the window", min_value=-1.0, max_value=1e3),
    Param("lqg_max_lines", 2, "lqg: vibration lines identified per mode", min_value=0, max_value=5),
    RECORDED,
]


class RtcNode(LoopNode):
    def __init__(self, **node_kwargs):
        super().__init__("rtc", **node_kwargs)
        self.p = declare_parameters(self, PARAMS)
        self.rtc = self._build_rtc()
        self.basis_id = self.rtc.calibration.basis_id
        self.image_shape = self.rtc.calibration.reference_image.shape
        self.period_s = 1.0 / self.p["rate_hz"]
        self.delay_s = self.p["delay_frames"] * self.period_s
        # How far past the nominal delay the controllers' stable delay matters: up to the age limit.
        self.stable_delay_search_frames = (max(self.p["max_frame_age_frames"] - self.p["delay_frames"], 0.0)
                                           if self.p["timing"] == "realtime" else 0.0)
        self.max_frame_age_s = None
        self._set_frame_age_limit(self.rtc.controllers)
        self.command_index = 0
        self.last_wfs_index = -1
        self.last_command_m = np.zeros(self.rtc.num_modes)
        self.safe_command, self.divergence = self._build_safety()
        self.telemetry, self.learner = self._build_learning()
        self.controller_updates = 0
        self.controller_updates_refused = 0
        self.cmd_pub = self.create_recorded_publisher(DmCommand, TOPIC_COMMAND, VECTOR_QOS)
        # The DM, and the recorder: the command is the run's record of every frame.
        self.add_output(self.cmd_pub, 2 if self.p["recorded"] else 1)
        self.image_sub = create_wire_subscription(self, WfsFrame, TOPIC_WFS_IMAGE, self.on_image, LOOP_QOS,
                                                  on_error=self.count_rejected)
        self._image_codec = WireCodec(WfsFrame)
        self.frames_skipped = 0
        self.frames_before_start = 0
        self._skipped_in_row = 0
        self.watchdog = None
        # The watchdog runs on the real-time thread (LoopNode.call_at), the frames on
        # the executor's: the lock keeps the loop state whole between the two.
        self._lock = threading.Lock()
        self._watching = False
        self._watch_stopped = False
        if self.p["timing"] == "realtime":
            self.watchdog = StreamWatchdog(self.period_s, self.p["wfs_timeout_frames"])
            self.create_subscription(LoopStatus, TOPIC_STATUS, self.on_status, STATUS_QOS)
        self.get_logger().info(f"{self.rtc.num_modes} modes of {self.basis_id}, "
                               f"{self.p['rate_hz']} Hz, {self.p['delay_frames']} frames delay")

    def _build_safety(self) -> tuple[SafeCommand, DivergenceDetector]:
        p, name = self.p, self.get_name()
        try:
            safe_command = SafeCommand(p["safe_state"], p["bleed_factor_per_frame"])
        except ValueError as exc:
            raise ParameterError(name, "bleed_factor_per_frame", f"refused: {exc}") from exc
        return safe_command, DivergenceDetector(p["divergence_threshold_m"], grace_frames=p["divergence_grace_frames"],
                                                noise_factor=p["divergence_noise_factor"])

    def _set_frame_age_limit(self, bank) -> None:
        """The age [s] past which a WFS frame is skipped (0: none is) with ``bank``, and the words that say why;
        logged when it changes."""
        limit_frames = self.p["max_frame_age_frames"] if self.p["timing"] == "realtime" else 0.0
        age_s, why = limit_frames * self.period_s, f"max_frame_age_frames {limit_frames:g}"
        if self.stable_delay_search_frames:
            # Known already for a bank a learner's worker made (LearningConfig.stable_delay_search_frames).
            stable_frames = bank.stable_delay_frames(self.stable_delay_search_frames)
            if stable_frames < limit_frames:
                age_s, why = stable_frames * self.period_s, (f"the controllers' loop is unstable past "
                                                             f"{stable_frames:.2f} frames of delay; {why}")
        if age_s and age_s != self.max_frame_age_s:
            self.get_logger().info(f"WFS frames older than {age_s / self.period_s:.2f} frames at arrival are "
                                   f"skipped ({why})")
        self.max_frame_age_s, self.frame_age_limit = age_s, why

    def _build_learning(self) -> tuple[PolTelemetry, OnlineLearner | None]:
        p, name = self.p, self.get_name()
        loop = LoopModel(p["rate_hz"], p["delay_frames"])
        num_modes = self.rtc.num_modes
        if p["controller"] == FIXED:
            return PolTelemetry(loop, num_modes, loop.discrete_plant().size), None
        if p["learning_min_window_s"] > p["learning_window_s"]:
            raise ParameterError(name, "learning_min_window_s", f"is {p['learning_min_window_s']} s, more than "
                                 f"learning_window_s ({p['learning_window_s']} s)")
        window_frames = max(int(round(p["learning_window_s"] * p["rate_hz"])), loop.discrete_plant().size)
        config = LearningConfig(p["controller"], window_frames, p["predictor_order"],
                                None if p["predictor_regularisation"] < 0 else p["predictor_regularisation"],
                                p["lqg_max_lines"], p["learning_delay_margin_frames"],
                                self.stable_delay_search_frames)
        learner = OnlineLearner(config, loop, update_frames=max(1, int(round(p["learning_update_period_s"]
                                                                             * p["rate_hz"]))),
                                min_frames=max(1, int(round(p["learning_min_window_s"] * p["rate_hz"]))),
                                background=p["timing"] == "realtime", max_fits=p["learning_max_fits"],
                                fixed=self.rtc.controllers)
        return PolTelemetry(loop, num_modes, window_frames), learner

    def _take_update(self, frame_index: int) -> None:
        """Swap in the learned controller whose fit finished, between two frames (or report its refusal)."""
        update = self.learner.take()
        if update is None:
            return
        what = f"{self.p['controller']} fit {update.fit_index} on {update.frames_used} frames"
        refused = update.refused
        if update.bank is not None:
            # Only the span the new loop takes to forget its start from rest: filtering the
            # whole window (10 s) in the frame's callback costs milliseconds, frames at 1 kHz.
            span = update.bank.settling_frames(self.telemetry.loop)
            try:
                self.rtc.swap_controllers(update.bank, self.telemetry.pol_m(span))
            except ValueError as exc:
                refused = f"at the swap: {exc}"
            else:
                self._set_frame_age_limit(update.bank)
        if update.bank is None or refused:
            self.controller_updates_refused += 1
            message = f"{what} refused: {refused}; the controllers in use stay"
            self.get_logger().warning(message)
        else:
            self.controller_updates += 1
            message = f"{what} swapped in at WFS frame {frame_index}"
            self.get_logger().info(message)
        self.publish_event(LoopEvent.CONTROLLER_UPDATE, f"{self.get_name()}: {message}")

    def destroy_node(self):
        if self.learner is not None:
            self.learner.close()
        return super().destroy_node()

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
        return ModalRtc(calibration, bank, loop)

    def rehearse(self) -> None:
        """The reference image's estimate, noise and control, :data:`REHEARSALS` times, on copies of the
        controllers and the divergence detector (whose state a frame advances)."""
        image_e = self.rtc.calibration.reference_image
        controlled = self.rtc.controlled
        controllers, divergence = copy.deepcopy(self.rtc.controllers), copy.deepcopy(self.divergence)
        for _ in range(REHEARSALS):
            measured_m = self.rtc.estimate(image_e)[:self.rtc.num_modes]
            noise_m2 = self.rtc.measured_noise_var_m2(image_e, self.p["read_noise_e"])
            divergence.update(measured_m[controlled], noise_m2[controlled])
            controllers.update(measured_m)

    def on_image(self, frame: dict) -> None:
        started = time.perf_counter()
        received_s = time.time()
        self.times.mark("received", frame["frame_index"], received_s)
        with self._lock:
            self._on_image(frame, started, received_s)

    def _on_image(self, frame: dict, started: float, received_s: float) -> None:
        k = frame["frame_index"]
        if self.state == "waiting":
            # A command sent before the DM is matched is lost: the loop closes once
            # the DM can hear it, so that its first command is the one applied. Such a
            # frame is no fault of the frame: counted apart from the rejected ones.
            self.frames_before_start += 1
            self.warn("waiting", f"WFS frame {k} dropped: command output not matched yet (the loop is not closed)")
            return
        if k <= self.last_wfs_index:
            self.count_rejected(f"WFS frame {k} out of order or duplicate (last {self.last_wfs_index})", kind="order")
            return
        exposure_end_s = frame["exposure_start_s"] + frame["exposure_s"]
        age_s = received_s - exposure_end_s
        stale = bool(self.max_frame_age_s) and age_s > self.max_frame_age_s
        try:
            image_e = from_float64_field(frame["image_e"], self.image_shape, name="WfsFrame.image_e")
            estimate_m = None if stale else self.rtc.estimate(image_e)
        except ValueError as exc:
            self.count_rejected(f"WFS frame {k}: {exc}", kind="values")
            return
        if self.watchdog is not None:
            outage_s = self.watchdog.frame(received_s)
            if outage_s is not None and self.state != OPEN_LOOP:
                self._resume(k, outage_s)
            if not self._watching:
                self._watching = True
                self.call_at(self.watchdog.deadline_s, self._watch)
        self.frames_lost += self.count_input(TOPIC_WFS_IMAGE, k)
        self.last_wfs_index = k
        if stale:
            self._skip_stale(k, age_s)
            newest = self._newest_queued()
            if newest is not None:
                self._on_image(newest, time.perf_counter(), time.time())
            return
        if self.state == SKIPPING:
            self.set_state(RUNNING, f"commanding again from WFS frame {k} after {self._skipped_in_row} frames "
                                     f"skipped", "info")
        self._skipped_in_row = 0
        stamp = self.stamp_like(frame)
        truth = {"estimate_m": estimate_m, "true_residual_m": frame["true_residual_m"],
                 "true_disturbance_m": frame["true_disturbance_m"]}
        measured_m = estimate_m[:self.rtc.num_modes]
        if self.state == OPEN_LOOP:
            # Open: the DM stays flat, and every frame is still answered (a lockstep loop
            # goes on in simulated time) and recorded.
            flat_m = np.zeros(self.rtc.num_modes)
            truth["pseudo_open_loop_m"] = self.telemetry.add(measured_m, flat_m)
            self.publish_command(flat_m, exposure_end_s, stamp, safe_state=True, record=truth)
        else:
            controlled = self.rtc.controlled
            rms_m = self.divergence.update(measured_m[controlled], self.rtc.measured_noise_var_m2(
                image_e, self.p["read_noise_e"])[controlled])
            if rms_m is not None:
                self._open_loop(k, rms_m, exposure_end_s, stamp, truth)
            else:
                if self.learner is not None:
                    self._take_update(k)
                command_m = self.rtc.control(estimate_m)
                truth["pseudo_open_loop_m"] = self.telemetry.add(measured_m, command_m)
                self.publish_command(command_m, exposure_end_s, stamp, record=truth)
                self.times.mark("published", k, self.cmd_pub.sent_at_s)
                if self.learner is not None:
                    self.learner.frame(self.telemetry)
        # Every branch published a command: its direct readers' work (the DM) is not the RTC's.
        self.count_processed(k, started, others_s=self.cmd_pub.direct_readers_s)

    def _skip_stale(self, frame_index: int, age_s: float) -> None:
        """A frame too old to correct anything: no command, the DM holds.

        A command computed from it would land frames later than the controllers
        were designed for; after a stall of the machine the queued frames would
        all do so, and that extra delay makes an aggressive loop unstable. Real
        RTCs skip frames they are too late for, and so does this one. Skipped
        in a row for ``wfs_timeout_frames``, the loop no longer commands: the
        RTC says so (state ``skipping``) instead of "running".
        """
        self.frames_late += 1
        self.frames_skipped += 1
        self._skipped_in_row += 1
        message = (f"WFS frame {frame_index} skipped: {age_s / self.period_s:.1f} frames old at the RTC "
                   f"({self.frame_age_limit}); the DM holds")
        if self.state == RUNNING and self._skipped_in_row >= self.p["wfs_timeout_frames"]:
            self.set_state(SKIPPING, f"{self._skipped_in_row} frames skipped in a row, the loop no longer "
                                      f"commands: {message}", "warning")
        else:
            self.warn("stale", message)

    def _newest_queued(self) -> dict | None:
        """Take every WFS frame queued behind the current one; return the newest, decoded (None if none).

        After a stall the frames queued meanwhile arrive one callback each, all too
        old: answering them in turn would keep the RTC behind (every decode and
        callback costs time the loop needs). The older ones are skipped unread.
        """
        bus = intra.current()
        if bus is not None and bus.readers(TOPIC_WFS_IMAGE):
            return None  # delivered by a direct call (eclips_common.intra): nothing queues behind a frame
        newest = None
        while True:
            with self.image_sub.handle:
                taken = self.image_sub.handle.take_message(WfsFrame, True)
            if taken is None:
                break
            if newest is not None:
                self._skip_queued(newest)
            newest = taken[0]
        if newest is None:
            return None
        try:
            return self._image_codec.decode(newest)
        except ValueError as exc:
            self.count_rejected(f"{TOPIC_WFS_IMAGE}: {exc}")
            return None

    def _skip_queued(self, data: bytes) -> None:
        """A frame taken from the queue behind a newer one: skipped, its counter noted (nothing lost)."""
        k = self._image_codec.decode(data)["frame_index"]
        if k > self.last_wfs_index:
            self.frames_lost += self.count_input(TOPIC_WFS_IMAGE, k)
            self.last_wfs_index = k
            self.frames_late += 1
            self.frames_skipped += 1
            self._skipped_in_row += 1

    def status(self) -> LoopStatus:
        msg = super().status()
        msg.frames_skipped = self.frames_skipped
        msg.frames_before_start = self.frames_before_start
        return msg

    def publish_command(self, values_m: np.ndarray, exposure_end_s: float, stamp: dict, safe_state: bool = False,
                        record: dict | None = None) -> None:
        """Send the DM a command answering the last WFS frame (a safe-state one answers it again).

        ``record`` (estimate and ground truth of the frame) travels with a loop command.
        """
        self.cmd_pub.publish({
            **stamp, "frame_index": self.command_index, "answers_frame_index": self.last_wfs_index,
            "exposure_end_s": exposure_end_s, "basis_id": self.basis_id, "space": DmCommand.MODAL,
            "values_m": values_m, "safe_state": safe_state, **(record or {})})
        self.last_command_m = values_m
        self.command_index += 1

    def publish_safe_command(self, values_m: np.ndarray, record: dict | None = None) -> None:
        """A safe-state command that the DM applies at once (real time)."""
        now_s = time.time()
        # The DM applies a command delay_s after the exposure end it answers.
        self.publish_command(values_m, now_s - self.delay_s, stamp_fields(now_s), safe_state=True, record=record)

    def on_status(self, msg: LoopStatus) -> None:
        """At the end of the series no more WFS frames come: that is not a WFS failure."""
        if msg.node_name == "telescope" and msg.state == "finished":
            with self._lock:
                if self.state in (RUNNING, SKIPPING):
                    self._watch_stopped = True

    def _watch(self) -> None:
        """Real-time thread: the WFS watchdog, and each frame's safe-state command while in one.

        It wakes at the watchdog's deadline, three frames after the last WFS frame
        (not every frame: a wake-up costs CPU the 1 kHz loop does not have), and
        books itself again.
        """
        with self._lock:
            if self._watch_stopped or self.state == OPEN_LOOP:
                return
            now_s = time.time()
            if self.state in SAFE_STATES.values():
                self.publish_safe_command(self.safe_command.next_m())
                self.call_at(now_s + self.period_s, self._watch)
                return
            silence_s = self.watchdog.check(now_s)
            if silence_s is None:
                self.call_at(max(self.watchdog.deadline_s, now_s), self._watch)
                return
            if self.command_index == 0:
                # An RTC that has not commanded yet (its first frames all skipped as too
                # old) has nothing to hold: its "last command" would be a flat one, and the
                # DM keeps the shape an earlier RTC left. The next frame re-arms the watch.
                self._watching = False
                self.warn("wfs_stopped", f"WFS stream stopped: no frame for {silence_s * 1e3:.1f} ms "
                                         f"({silence_s / self.period_s:.2f} frames) after frame "
                                         f"{self.last_wfs_index}, before this RTC's first command: no "
                                         f"safe-state command, the DM keeps its shape")
                return
            self._enter_safe_state(silence_s)
            self.call_at(now_s + self.period_s, self._watch)

    def _enter_safe_state(self, silence_s: float) -> None:
        self.state = self.safe_command.state
        self.safe_command.start(self.last_command_m)
        # Under load the stream "stops" and resumes every few frames: counted, logged once a second.
        self.warn("wfs_stopped", f"WFS stream stopped: no frame for {silence_s * 1e3:.1f} ms "
                                 f"({silence_s / self.period_s:.2f} frames) after frame {self.last_wfs_index}; "
                                 f"DM in {self.state}")
        self.publish_safe_command(self.safe_command.next_m())
        self.publish_status()

    def _resume(self, frame_index: int, outage_s: float) -> None:
        """Close the loop again from the command the DM holds after a WFS outage."""
        self.rtc.restart_from(self.last_command_m)
        self.telemetry.reset(self.last_command_m)
        if self.learner is not None:
            self.learner.restart()
        self.divergence.reset()
        left = self.state
        self.state = RUNNING
        held = "the command the DM holds" if self.command_index else "a clean state (no command sent yet)"
        self.warn("wfs_resumed", f"WFS frames again from frame {frame_index} after {outage_s * 1e3:.1f} ms "
                                 f"(left {left}); loop closed from {held}")
        self.publish_status()

    def _open_loop(self, frame_index: int, rms_m: float, exposure_end_s: float, stamp: dict, record: dict) -> None:
        """Runtime instability: reset the controllers, flatten the DM, stay open.

        Every later frame is answered by a flat safe-state command that carries its
        estimate and ground truth: the record goes on, and in lockstep so does time.
        """
        self.rtc.reset()
        flat_m = np.zeros(self.rtc.num_modes)
        self.telemetry.reset()
        if self.learner is not None:
            self.learner.restart()
        record["pseudo_open_loop_m"] = self.telemetry.add(record["estimate_m"][:self.rtc.num_modes], flat_m)
        if self.p["timing"] == "lockstep":
            # Simulated time: the flat command lands when the frame's own command would have.
            self.publish_command(flat_m, exposure_end_s, stamp, safe_state=True, record=record)
        else:
            self.publish_safe_command(flat_m, record)
        detector = self.divergence
        self.set_state(OPEN_LOOP, f"loop opened at frame {frame_index}: residual {rms_m * 1e12:.1f} pm rms over "
                                   f"{detector.window_frames} frames passed divergence_threshold_m "
                                   f"({detector.threshold_m * 1e12:.1f} pm) and divergence_noise_factor "
                                   f"{detector.noise_factor:g} x the {detector.noise_rms_m * 1e12:.1f} pm the WFS "
                                   f"noise alone gives; DM commanded flat; restart the RTC to close it", "error")


def main(args=None):
    raise SystemExit(run_node(RtcNode, args))
