"""Telescope node: publishes the disturbance OPD at the loop rate.

Sources: the built-in synthetic LUVOIR-A samples (generated at start-up, seeded;
``series_knee_hz`` and ``series_low_frequency_line`` set their low-frequency
content, see eclips_disturbance.synthetic) or a rosbag2 bag of OpdFrame messages.

Timing:

- ``realtime``: frame k's exposure ends at t0 + (k + 1) / rate_hz on the wall
  clock (a camera's own clock) and is published then by the node's real-time
  thread (LoopNode.call_at), stamped with that time. A frame published more
  than half a period after its exposure end is counted in ``frames_late`` (it
  is still published: the series never skips, as a camera's readout buffer).
- ``lockstep``: simulated time. Frame k is stamped (k + 1) / rate_hz, the end of
  its exposure, and published as
  soon as the loop has answered frame k - 1 - ``lockstep_lookahead_frames`` (a
  DmSurface message carries the WFS frame it answers). The loop then runs as fast
  as the slowest node, and the published series does not depend on timing.
  Where the DM states reach this node by direct calls (the whole loop in one
  process, eclips_common.intra), a frame's answer arrives before its publish
  returns: ``lockstep_frames_per_task`` frames are published per executor task,
  and the next task is posted; the executor runs its timers, the status and a
  stop request between tasks.

Frame k covers the exposure window [k, k + 1) / rate_hz in lockstep, and the
period that ended at the tick in real time; the stamp and ``exposure_start_s``
say which (simulated seconds, or wall-clock seconds in real time). With
``exposure_average`` the OPD is the boxcar mean over that window (the paper's
H_WFS), otherwise the instantaneous OPD at its end.
"""
from __future__ import annotations

import time

from eclips_common import intra
from eclips_common.node import LoopNode, run_node
from eclips_common.params import (GRID_SIZE_PX, RATE_HZ, RECORD_DECIMATION, RECORDED, TIMING, Param,
                                  ParameterError, declare_parameters, load_file)
from eclips_common.qos import (LOOP_QOS, STATUS_QOS, TOPIC_DM_STATE, TOPIC_OPD, TOPIC_RECORD_OPD,
                               TOPIC_STATUS)
from eclips_common.wire import WirePublisher, create_wire_subscription, stamp_fields
from eclips_msgs.msg import DmState, LoopStatus, OpdFrame

from .pca import pca
from .pupil import LUVOIR_A_DIAMETER_M
from .replay import MODES, SYNTHESIS_DTYPES, TelescopeSource
from .synthetic import DEFAULT_KNEE_HZ, SAMPLE_NAMES, generate_sample

# The nodes whose outputs must be connected before frame 0 (wait_for_loop).
LOOP_PEERS = ("wfs", "rtc", "dm")

PARAMS = [
    RATE_HZ,
    TIMING,
    Param("lockstep_lookahead_frames", 2, "frames published ahead of the last answered one (lockstep)",
          min_value=0, max_value=100),
    Param("lockstep_frames_per_task", 8, "lockstep, loop in one process: frames run per executor task; "
          "between two, the executor runs its timers and sees a stop request", min_value=1, max_value=1000),
    Param("source", "synthetic", "disturbance source", choices=("synthetic", "bag")),
    Param("sample", "B", "synthetic sample", choices=tuple(SAMPLE_NAMES)),
    Param("series_duration_s", 20.0, "length of the synthetic series [s]", min_value=0.1, max_value=3600.0),
    Param("series_rate_hz", 400.0, "sampling rate of the synthetic series [Hz]", min_value=1.0, max_value=100000.0),
    Param("seed", 2021, "seed of the synthetic series", min_value=0),
    Param("series_knee_hz", DEFAULT_KNEE_HZ, "synthetic structural continua flat below this frequency [Hz], "
          "below series_rate_hz / 2 (eclips_disturbance.synthetic)", min_value=1e-4, max_value=50000.0),
    Param("series_low_frequency_line", True, "synthetic samples A, B, C: the 0.9 Hz line of mode 2 "
          "(without it, its variance goes to the mode's continuum)"),
    Param("bag_path", "", "rosbag2 bag of OpdFrame messages (source = bag)"),
    GRID_SIZE_PX,
    Param("replay_mode", "loop", "repeat the series or stop at its end", choices=tuple(MODES)),
    Param("offset_s", 0.0, "series time of loop frame 0 [s]", min_value=0.0),
    Param("speed", 1.0, "series seconds per loop second", min_value=1e-3, max_value=1e3),
    Param("exposure_average", True, "publish the OPD averaged over each frame's exposure"),
    Param("synthesis_dtype", "float32", "arithmetic of a modal frame's synthesis: float32 reads half the "
          "bytes a frame, each pixel within 2.5e-6 of the sum of its terms' magnitudes "
          "(eclips_disturbance.replay); float64 for frames exact to float64 rounding",
          choices=SYNTHESIS_DTYPES),
    Param("synthesis_block_frames", 16, "modal frames synthesised together, in one matrix-matrix product "
          "(eclips_disturbance.replay): the synthesis matrix is read once per block instead of once a frame; "
          "1: each frame on its own", min_value=1, max_value=1024),
    Param("max_frames", 0, "stop publishing after this many frames (0: never)", min_value=0),
    Param("wait_for_loop", True, "before frame 0, wait until WFS, RTC and DM report their outputs connected"),
    RECORD_DECIMATION,
    RECORDED,
]


class TelescopeNode(LoopNode):
    def __init__(self, **node_kwargs):
        super().__init__("telescope", **node_kwargs)
        self.p = declare_parameters(self, PARAMS)
        self.period_s = 1.0 / self.p["rate_hz"]
        self._build_source()
        self.frame_index = 0
        self.last_answered = -1
        self.pub = WirePublisher(self, OpdFrame, TOPIC_OPD, LOOP_QOS)
        self.add_output(self.pub)
        self.decimation = self.p["record_decimation"]
        self.record_pub = self.create_record_publisher(OpdFrame, TOPIC_RECORD_OPD, self.decimation,
                                                       self.p["recorded"])
        self.started = False
        self.answers_direct = False
        self._next_posted = False
        self.peer_states = {}
        self.create_subscription(LoopStatus, TOPIC_STATUS, self.on_status, STATUS_QOS)
        if self.p["timing"] == "lockstep":
            # Only lockstep paces on the answers; in real time a second reader of the
            # DM states would only cost the DM and this node a message each frame.
            create_wire_subscription(self, DmState, TOPIC_DM_STATE, self.on_answer, LOOP_QOS,
                                     on_error=self.count_rejected)
        # Frame 0 waits until the loop (and the recorder) are connected: frames
        # published before would be lost to them.
        self.timer = self.create_timer(0.05, self.start)

    def _build_source(self) -> None:
        p = self.p
        if p["source"] == "synthetic":
            if not p["series_knee_hz"] < p["series_rate_hz"] / 2:
                raise ParameterError(self.get_name(), "series_knee_hz",
                                     f"is {p['series_knee_hz']} Hz, must be below the series' Nyquist frequency "
                                     f"series_rate_hz / 2 = {p['series_rate_hz'] / 2:g} Hz")
            series = generate_sample(p["sample"], duration_s=p["series_duration_s"],
                                     rate_hz=p["series_rate_hz"], grid_size_px=p["grid_size_px"],
                                     seed=p["seed"], knee_hz=p["series_knee_hz"],
                                     low_frequency_line=p["series_low_frequency_line"])
            # Named after the sample and its non-default settings (e.g. sample_b_knee0.5hz_pca),
            # so a calibration made for other settings is not taken for this basis.
            basis = pca(series)
            source = TelescopeSource.from_series(series, p["rate_hz"], basis=basis, mode=p["replay_mode"],
                                                 offset_s=p["offset_s"], speed=p["speed"],
                                                 synthesis_dtype=p["synthesis_dtype"],
                                                 synthesis_block_frames=p["synthesis_block_frames"])
            self.pupil_id, self.pixel_scale_m = series.pupil.pupil_id, series.pupil.pixel_scale_m
        else:
            source = load_file(self.get_name(), "bag_path", p["bag_path"], lambda path: TelescopeSource.from_bag(
                path, p["rate_hz"], mode=p["replay_mode"], offset_s=p["offset_s"], speed=p["speed"],
                synthesis_dtype=p["synthesis_dtype"], synthesis_block_frames=p["synthesis_block_frames"]))
            self.pupil_id = source.basis.pupil_id if source.basis is not None else ""
            self.pixel_scale_m = LUVOIR_A_DIAMETER_M / source.mask.shape[0]
        self.basis_id = source.basis.basis_id if source.basis is not None else ""
        self.source = source
        self.exposure_s = self.period_s if p["exposure_average"] else 0.0
        self.coefficients_of = lambda k: source.coefficients(k + 1, self.exposure_s)
        # The WFS takes the frame's projection on the basis (its ground truth) from the
        # message: a 40 x 40 product here instead of a projection of every pupil pixel there.
        self.projection = None if source.basis is None else source.projection_onto(source.basis)
        # The first call filters the whole series (the exposure boxcar, ~0.1 s): done
        # now, not on frame 0, where it held the real-time loop 70 frames behind.
        self.coefficients_of(0)
        self.get_logger().info(f"source {p['source']} ({self.basis_id or 'no basis'}), "
                               f"{p['rate_hz']} Hz, {p['timing']}")
        if source.synthesis_matrix is not None and source.dynamic_rms_m > 0:
            self.get_logger().info(
                f"{p['synthesis_dtype']} synthesis: a pixel's rounding stays below "
                f"{source.synthesis_rounding_m:.1e} m, {source.synthesis_rounding_m / source.dynamic_rms_m:.1e} "
                f"of the series' rms OPD ({source.dynamic_rms_m:.2e} m)")

    def _finished(self) -> bool:
        p = self.p
        limit = p["max_frames"]
        if self.source.num_frames is not None:
            # Frame k ends at source sample k + 1: a "once" replay has one frame less.
            available = self.source.num_frames - 1
            limit = min(limit or available, available)
        return bool(limit) and self.frame_index >= limit

    def rehearse(self) -> None:
        """The first frame's map, ahead: its block is made (and the next one started) before the first tick."""
        if not self._finished():
            self.source.frame_opd_m(self.frame_index + 1, self.exposure_s)

    def publish_frame(self, exposure_end_s: float) -> None:
        """Publish the frame whose exposure ends at ``exposure_end_s`` (simulated or wall clock)."""
        started = time.perf_counter()
        k = self.frame_index
        opd_m = self.source.frame_opd_m(k + 1, self.exposure_s)
        opd_m.flags.writeable = False   # a map no one changes: readers in the process share it, uncopied
        projection_m = (None if self.projection is None
                        else self.coefficients_of(k) @ self.projection[0] + self.projection[1])
        record = self.record_pub if self.record_pub is not None and k % self.decimation == 0 else None
        self.pub.publish({
            **stamp_fields(exposure_end_s), "frame_id": "pupil", "frame_index": k,
            "grid_size_px": opd_m.shape[0], "pixel_scale_m": self.pixel_scale_m, "pupil_id": self.pupil_id,
            "basis_id": self.basis_id, "exposure_start_s": exposure_end_s - self.period_s,
            "exposure_s": self.exposure_s, "opd_m": opd_m,
            "basis_coefficients_m": projection_m}, also=record)
        self.times.mark("exposure_end", k, exposure_end_s)
        self.times.mark("published", k, self.pub.sent_at_s)
        self.count_processed(k, started, others_s=self.pub.direct_readers_s)
        self.frame_index += 1

    def tick(self) -> None:
        """Publish the frame whose exposure has just ended and book the next one."""
        if self._finished():
            self.finish()
            return
        exposure_end_s = self._exposure_end_s(self.frame_index)
        if time.time() - exposure_end_s > 0.5 * self.period_s:
            self.frames_late += 1
        self.publish_frame(exposure_end_s)
        self.call_at(self._exposure_end_s(self.frame_index), self.tick)

    def _exposure_end_s(self, k: int) -> float:
        # From t0 each time: adding periods would accumulate rounding (0.24 us per
        # addition at today's epoch seconds).
        return self.t0_s + (k + 1) * self.period_s

    def start(self) -> None:
        if not self.outputs_connected():
            return
        if self.p["wait_for_loop"] and not self._loop_connected():
            return
        self.timer.cancel()
        self.started = True
        bus = intra.current()
        self.answers_direct = bus is not None and bus.readers(TOPIC_DM_STATE) > 0
        if self.p["timing"] == "realtime":
            self.t0_s = time.time()
            self.call_at(self._exposure_end_s(self.frame_index), self.tick)
        else:
            self.publish_allowed()

    def _loop_connected(self) -> bool:
        """WFS, RTC and DM have each reported that their output is matched (LoopNode.outputs)."""
        return all(self.peer_states.get(name, "waiting") != "waiting" for name in LOOP_PEERS)

    def on_status(self, msg: LoopStatus) -> None:
        self.peer_states[msg.node_name] = msg.state

    def on_answer(self, state: dict) -> None:
        self.count_input(TOPIC_DM_STATE, state["state_index"])
        self.last_answered = max(self.last_answered, state["answers_frame_index"])
        if not self.started:
            return
        if self.answers_direct:
            self._post_next()
        else:
            self.publish_allowed()

    def _allowed(self) -> bool:
        return (not self._finished()
                and self.frame_index <= self.last_answered + 1 + self.p["lockstep_lookahead_frames"])

    def publish_allowed(self) -> None:
        frames = 0
        while self._allowed():
            self.publish_frame((self.frame_index + 1) * self.period_s)
            frames += 1
            if self.answers_direct and frames == self.p["lockstep_frames_per_task"]:
                # Each frame's whole chain, its answer included, ran inside its publish:
                # a few frames a task, or the series would run inside this one callback and
                # the executor would never run its timers or see a stop request.
                self._post_next()
                break
        if self._finished() and self.state != "finished":
            self.finish()

    def _post_next(self) -> None:
        if not self._next_posted and self._allowed():
            self._next_posted = True
            self.post(self._publish_next)

    def _publish_next(self) -> None:
        self._next_posted = False
        self.publish_allowed()

    def finish(self) -> None:
        """The series is over: say so at once (the RTC then stops watching for WFS frames)."""
        self.state = "finished"
        self.publish_status()


def main(args=None):
    raise SystemExit(run_node(TelescopeNode, args))
