"""RTC fault tolerance: WFS outage (safe hold, safe bleed, resume), RTC restart, runtime divergence.

The unit tests of ``eclips_rtc.safety`` and ``ArmaBank.restart_from`` take milliseconds.
The loop tests run the four nodes as processes (supervisor), in real time at 100 Hz on a
64 px pupil and a 32 px WFS, inject the fault (SIGKILL, a negated reconstructor) and
observe the loop with a probe node on its domain (``docs/faults.md``).
"""
import contextlib
import dataclasses
import math
import os
import re
import signal
import threading
import time

import numpy as np
import pytest
import rclpy
import yaml
from rcl_interfaces.msg import Log
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy

from eclips_bringup.composition import node_parameters
from eclips_bringup.nodes import LOOP_NODES
from eclips_bringup.prepare import RunSpec, prepare_run
from eclips_bringup.supervisor import Supervisor
from eclips_common.isolation import allocate_domain_id, environment_set, isolated_environment, transport_environment
from eclips_common.msgconv import seconds_from_stamp
from eclips_common.params import ParameterError
from eclips_common.qos import LOOP_QOS, STATUS_QOS, TOPIC_COMMAND, TOPIC_DM_STATE, TOPIC_STATUS
from eclips_common.watchdog import StreamWatchdog
from eclips_common.wire import WireCodec
from eclips_msgs.msg import DmCommand, DmState, LoopStatus, WfsFrame
from eclips_rtc.controllers import ArmaBank
from eclips_rtc.rtc import ControllerSet
from eclips_rtc.safety import DIVERGENCE_WINDOW_FRAMES, SAFE_BLEED, SAFE_HOLD, DivergenceDetector, SafeCommand
from eclips_wfs.calibration import Calibration

RATE_HZ = 100.0
PERIOD_S = 1.0 / RATE_HZ
SMALL = dict(rate_hz=RATE_HZ, grid_size_px=64, pixels_across=32, series_duration_s=4.0, record=False,
             timing="realtime", duration_s=600.0)
# The RTC's real-time thread wakes at the watchdog's deadline, 3 frames after the last
# frame arrived: it declares the stream stopped then, plus however late the thread woke.
# The test reads the delay from the stamps of the last WFS-driven command and of the
# first safe-state one (shorter by the time the RTC took to process that last frame) and
# allows one more frame and 100 ms for the thread's scheduling: the machine stops the
# loop's processes for 20-80 ms at times (docs/performance.md), and in CI, with the
# suite's other processes beside it, a detection took 92 ms at 100 Hz. A wake-up
# missed, or booked more than ~100 ms late, still fails; the unit tests of
# eclips_common.watchdog.StreamWatchdog check the deadline itself.
SCHEDULING_ALLOWANCE_S = 0.1
DETECTION_MAX_S = 3 * PERIOD_S + PERIOD_S + SCHEDULING_ALLOWANCE_S
# Generous: starting the loop takes 15-30 s on this 2-core machine shared with other test
# runs, restarting a node 5-45 s.
START_S = 120.0
WAIT_S = 30.0


# ---------------------------------------------------------------- unit tests (ms)

def test_watchdog_trips_at_the_first_check_three_frames_after_the_last_frame_and_clears_on_the_next():
    dog = StreamWatchdog(period_s=0.010, timeout_frames=3)
    assert dog.check(0.000) is None and not dog.armed   # no frame yet: the loop has not started
    assert dog.frame(0.001) is None and dog.armed
    for t_s in (0.005, 0.015, 0.025, 0.030):
        assert dog.check(t_s) is None
    assert dog.check(0.035) == pytest.approx(0.034)      # 3.4 frames of silence
    assert dog.stopped
    assert dog.check(0.045) is None                      # said once
    assert dog.frame(0.101) == pytest.approx(0.100)      # outage, from the frame before
    assert not dog.stopped
    assert dog.check(0.105) is None


def test_watchdog_and_safe_command_refuse_bad_settings():
    with pytest.raises(ValueError, match="timeout_frames"):
        StreamWatchdog(0.01, 0)
    with pytest.raises(ValueError, match="bleed_factor_per_frame"):
        SafeCommand("bleed", 1.0)
    with pytest.raises(ValueError, match="safe_state"):
        SafeCommand("flat", 0.9)
    with pytest.raises(ValueError, match="threshold_m"):
        DivergenceDetector(0.0)


def test_hold_repeats_the_last_command_and_bleed_scales_it_each_frame():
    last_m = np.array([2e-12, -1e-12, 0.0])
    hold = SafeCommand("hold", 0.5)
    hold.start(last_m)
    assert hold.state == SAFE_HOLD
    for _ in range(3):
        np.testing.assert_array_equal(hold.next_m(), last_m)
    bleed = SafeCommand("bleed", 0.9)
    bleed.start(last_m)
    assert bleed.state == SAFE_BLEED
    sequence = np.array([bleed.next_m() for _ in range(50)])
    np.testing.assert_allclose(sequence, np.outer(0.9 ** np.arange(1, 51), last_m), rtol=1e-12)
    sequence[0, 0] = 0.0    # the returned commands are copies, not the generator's state
    np.testing.assert_allclose(bleed.next_m(), 0.9 ** 51 * last_m, rtol=1e-12)


def test_divergence_is_the_windowed_rms_passing_the_threshold():
    window = DIVERGENCE_WINDOW_FRAMES
    detector = DivergenceDetector(threshold_m=1e-9)
    # A steady residual of 0.9 nm rms over two modes never opens the loop.
    steady_m = np.array([0.9e-9, 0.0])
    assert all(detector.update(steady_m * s) is None for s in (1, -1) * 20)
    # One frame of 3 nm is noise, not divergence: 10 frames average it down.
    detector.reset()
    frames = [np.array([3e-9, 0.0])] + [np.array([1e-10, 0.0])] * (window - 1)
    assert [detector.update(f) for f in frames] == [None] * window
    # A residual growing 20 % a frame: opens at the first frame whose 10-frame rms passes.
    detector.reset()
    rms_m = 1e-11 * 1.2 ** np.arange(60)
    results = [detector.update(np.array([r / math.sqrt(2), r / math.sqrt(2)])) for r in rms_m]
    windowed = [math.sqrt(np.mean(rms_m[max(0, k - window + 1):k + 1] ** 2)) for k in range(60)]
    first = next(k for k in range(window - 1, 60) if windowed[k] > 1e-9)
    assert all(r is None for r in results[:first])
    assert results[first] == pytest.approx(windowed[first])
    assert rms_m[first] > 1e-9   # the windowed rms lags the last frame's


def test_divergence_is_judged_against_the_noise_the_loop_should_measure():
    window, rng = DIVERGENCE_WINDOW_FRAMES, np.random.default_rng(3)
    # 2 nm rms of white noise on one mode, twice the absolute threshold: the noise floor is 3 x 2 nm.
    noise_var_m2 = np.array([4e-18])
    detector = DivergenceDetector(threshold_m=1e-9, noise_factor=3.0)
    noise_m = rng.normal(0.0, 2e-9, size=(20000, 1))
    assert all(detector.update(n, noise_var_m2) is None for n in noise_m)
    assert detector.noise_rms_m == pytest.approx(2e-9) and detector.threshold_used_m == pytest.approx(6e-9)
    # Without the noise floor the same frames open the loop at once.
    plain = DivergenceDetector(threshold_m=1e-9, noise_factor=0.0)
    assert [plain.update(n, noise_var_m2) for n in noise_m[:window]][-1] is not None
    # A loop growing 5 % a frame from the noise still opens, once its windowed rms passes 6 nm.
    detector.reset()
    rms_m = 2e-9 * 1.05 ** np.arange(100)
    results = [detector.update(np.array([r]), noise_var_m2) for r in rms_m]
    windowed = [math.sqrt(np.mean(rms_m[max(0, k - window + 1):k + 1] ** 2)) for k in range(100)]
    first = next(k for k in range(window - 1, 100) if windowed[k] > 6e-9)
    assert all(r is None for r in results[:first]) and results[first] == pytest.approx(windowed[first])
    # A bright star: the noise is far below the threshold, which alone decides.
    bright = DivergenceDetector(threshold_m=1e-9, noise_factor=3.0)
    frames = [bright.update(np.array([1.1e-9]), np.array([1e-22])) for _ in range(window)]
    assert frames[-1] == pytest.approx(1.1e-9) and bright.threshold_used_m == 1e-9
    with pytest.raises(ValueError, match="noise_factor"):
        DivergenceDetector(1e-9, noise_factor=-1.0)


def test_integrator_restarted_from_a_held_command_integrates_from_it():
    gains = np.array([0.3, 0.5, 0.0])
    bank = ArmaBank(gains[:, None], np.array([[1.0], [1.0], [0.0]]))
    for m in np.random.default_rng(1).normal(size=(5, 3)):
        bank.update(m)
    held_m = np.array([4e-12, -2e-12, 0.0])
    bank.restart_from(held_m)
    measurement = np.array([1e-12, 3e-12, 5e-12])
    np.testing.assert_allclose(bank.update(measurement), held_m + gains * measurement, rtol=1e-12)


@pytest.mark.parametrize("a,b", [([0.6, -0.3, 0.1], [0.5, 0.2]),    # ARMA p = q = 2, no integral action
                                 ([0.4, 0.1, -0.2], [1.2, -0.2]),   # ARMA with a pole at z = 1
                                 ([0.3], [0.95]),                   # leaky integrator
                                 ([0.2, 0.1], [])])                 # FIR, p = 0
def test_arma_restarted_from_a_held_command_is_in_its_steady_state(a, b):
    bank = ArmaBank([a, a], np.array([b, b]).reshape(2, len(b)))
    for m in np.random.default_rng(2).normal(size=(7, 2)):
        bank.update(m)
    held_m = np.array([3e-12, -1e-12])
    bank.restart_from(held_m)
    # The measurement that holds the command: C = sum(b) C + sum(a) M*.
    steady_m = held_m * (1 - sum(b)) / sum(a)
    for _ in range(5):
        np.testing.assert_allclose(bank.update(steady_m), held_m, rtol=1e-9)
    # A step away from it moves the command by a_0 times the step, as from any steady state.
    bank.restart_from(held_m)
    np.testing.assert_allclose(bank.update(steady_m + 1e-12), held_m + a[0] * 1e-12, rtol=1e-9)


def test_uncontrolled_mode_restarts_at_zero():
    bank = ArmaBank([[0.0, 0.0]], [[0.0]])
    bank.restart_from([0.0])
    assert bank.update([1e-9]) == pytest.approx([0.0])
    with pytest.raises(ValueError, match="shape"):
        bank.restart_from([0.0, 1.0])


# ---------------------------------------------------------------- the loop as processes

@pytest.fixture(scope="module")
def small_run(tmp_path_factory):
    root = tmp_path_factory.mktemp("faults")
    return prepare_run(RunSpec(**SMALL), root / "run", bags_dir=root / "bags", cache_dir=root / "cache")


def _params_with(params_file, path, **rtc):
    """A copy of the run's parameter file with ``rtc`` parameters changed."""
    params = yaml.safe_load(params_file.read_text())
    params["rtc"]["ros__parameters"].update(rtc)
    path.write_text(yaml.safe_dump(params, sort_keys=False))
    return path


def test_bleed_factor_outside_the_open_interval_is_refused_by_name(small_run, ros_context):
    from eclips_rtc.rtc_node import RtcNode
    with pytest.raises(ParameterError, match="bleed_factor_per_frame"):
        RtcNode(context=ros_context, parameter_overrides=node_parameters(
            str(small_run), "rtc", {"bleed_factor_per_frame": 1.0}))


def _reference_frames(rtc):
    """Maker of WFS frames, ``age_frames`` old, as ``rtc`` takes them (decoded from the bytes the
    WFS publishes): of the reference image, or of ``image_e``."""
    codec = WireCodec(WfsFrame)

    def frame(index: int, age_frames: float, image_e=None) -> dict:
        end_s = time.time() - age_frames * PERIOD_S
        image_e = rtc.rtc.calibration.reference_image if image_e is None else image_e
        return codec.decode(codec.encode({"frame_index": index, "exposure_start_s": end_s - PERIOD_S,
                                          "exposure_s": PERIOD_S, "image_e": image_e}))
    return frame


@contextlib.contextmanager
def _running_rtc(small_run, ros_context, **overrides):
    """An RTC node in real time, running, in this process: (node, the commands it sent, a frame maker)."""
    from eclips_rtc.rtc_node import RtcNode
    rtc = RtcNode(context=ros_context, parameter_overrides=node_parameters(
        str(small_run), "rtc", {"timing": "realtime", "max_frame_age_frames": 3.0, **overrides}))
    sent = []
    rtc.cmd_pub.publish = sent.append
    rtc.state = "running"
    try:
        yield rtc, sent, _reference_frames(rtc)
    finally:
        rtc.destroy_node()


@pytest.fixture
def realtime_rtc(small_run, ros_context):
    with _running_rtc(small_run, ros_context) as running:
        yield running


@pytest.mark.parametrize("noise_factor", [3.0, 0.0])
def test_a_faint_star_s_noise_opens_the_loop_only_without_the_noise_floor(small_run, ros_context, noise_factor):
    with _running_rtc(small_run, ros_context, divergence_noise_factor=noise_factor,
                      divergence_grace_frames=0) as (rtc, sent, frame):
        calibration, controlled = rtc.rtc.calibration, rtc.rtc.controlled
        # Photon noise of 2.5 nm rms over the controlled modes (one photon per lit pixel gives the
        # weights' sum); the detector's read noise of 1 e- on top, as the WFS draws it.
        photon_var_m2 = calibration.noise_variance_m2(calibration.reference_image, 0.0)[:controlled.size][controlled]
        photons = photon_var_m2.sum() / 2.5e-9 ** 2
        rng = np.random.default_rng(5)
        for k in range(300):
            image_e = rng.poisson(photons * calibration.reference_image) + rng.normal(
                0.0, 1.0, calibration.reference_image.shape)
            rtc.on_image(frame(k, 0.2, image_e))
        measured_m = np.array([c["estimate_m"][:controlled.size][controlled] for c in sent])
        measured_rms_m = np.sqrt(np.mean(np.sum(measured_m ** 2, axis=1)))
        assert measured_rms_m > 2e-9   # far past divergence_threshold_m
        if noise_factor:
            assert rtc.state == "running" and len(sent) == 300 and not any(c["safe_state"] for c in sent)
            # No DM here: the commands go nowhere, so the measurement is the noise alone, without the echo
            # through the loop that the detector adds to it.
            noise_rms_m = np.sqrt(calibration.noise_variance_m2(photons * calibration.reference_image, 1.0)
                                  [:controlled.size][controlled].sum())
            print(f"measured {measured_rms_m * 1e12:.0f} pm rms, noise {noise_rms_m * 1e12:.0f} pm, expected with "
                  f"the loop's echo {rtc.divergence.noise_rms_m * 1e12:.0f} pm")
            assert measured_rms_m == pytest.approx(noise_rms_m, rel=0.05)
            assert rtc.divergence.noise_rms_m > noise_rms_m
        else:
            assert rtc.state == "open_loop" and "loop opened at frame 9" in rtc.last_message, rtc.last_message
            print(rtc.last_message)


def test_a_frame_too_old_to_correct_is_skipped_and_the_next_fresh_one_answered(realtime_rtc):
    rtc, sent, frame = realtime_rtc
    rtc.on_image(frame(0, age_frames=0.2))
    rtc.on_image(frame(1, age_frames=3.5))
    assert [c["answers_frame_index"] for c in sent] == [0]
    assert rtc.frames_late == 1 and "skipped" in rtc.last_message
    rtc.on_image(frame(2, age_frames=0.2))
    assert [c["answers_frame_index"] for c in sent] == [0, 2]
    assert (rtc.frames_lost, rtc.frames_rejected) == (0, 0)


def test_a_frame_older_than_the_controllers_stable_delay_is_skipped_under_a_looser_age_limit(small_run,
                                                                                              ros_context):
    """A command computed from it would land where the loop diverges (an integrator of gain 0.296 goes
    unstable past 4.82 frames of delay): a backlog of such frames after a stall opened a 1 kHz loop."""
    from eclips_rtc.controllers import stable_delay_frames
    from eclips_rtc.transfer import LoopModel
    gain = 0.296
    with _running_rtc(small_run, ros_context, controller_file="", integrator_gain=gain,
                      max_frame_age_frames=10.0) as (rtc, sent, frame):
        limit_frames = stable_delay_frames(LoopModel(RATE_HZ, rtc.p["delay_frames"]), [gain], [1.0], 8.5)
        assert 4.8 < limit_frames < 4.9
        assert rtc.max_frame_age_s == pytest.approx(limit_frames * PERIOD_S)
        rtc.on_image(frame(0, age_frames=limit_frames - 0.3))
        rtc.on_image(frame(1, age_frames=limit_frames + 0.3))
        assert [c["answers_frame_index"] for c in sent] == [0]
        assert rtc.frames_skipped == 1
        assert "unstable past 4.8" in rtc.last_message and "max_frame_age_frames 10" in rtc.last_message
    # A limit below the stable delay is the limit.
    with _running_rtc(small_run, ros_context, controller_file="", integrator_gain=gain,
                      max_frame_age_frames=3.0) as (rtc, sent, frame):
        assert rtc.max_frame_age_s == pytest.approx(3.0 * PERIOD_S)
        assert rtc.frame_age_limit == "max_frame_age_frames 3"
    # 0 answers every frame, however old.
    with _running_rtc(small_run, ros_context, controller_file="", integrator_gain=gain,
                      max_frame_age_frames=0.0) as (rtc, sent, frame):
        rtc.on_image(frame(0, age_frames=20.0))
        assert [c["answers_frame_index"] for c in sent] == [0]


def test_a_new_rtc_whose_stream_stops_before_its_first_command_sends_no_safe_state(small_run, realtime_rtc):
    """Nothing to hold yet: a flat "hold" would undo the shape an earlier RTC left on the DM."""
    rtc, sent, frame = realtime_rtc
    rtc.on_image(frame(0, age_frames=5.0))   # skipped: arms the watchdog, sends nothing
    # The real-time thread wakes 3 frames later and finds the stream stopped.
    assert wait_for(lambda: "before this RTC's first command" in rtc.last_message, 2.0), rtc.last_message
    time.sleep(5 * PERIOD_S)
    assert sent == [] and rtc.state == "running"
    fresh = frame(1, age_frames=0.2)
    rtc.on_image(fresh)
    assert [(c["answers_frame_index"], c["safe_state"]) for c in sent] == [(1, False)]
    assert "clean state" in rtc.last_message
    # From the clean state: one integrator step from zero.
    estimate_m = sent[0]["estimate_m"][:rtc.rtc.num_modes]
    np.testing.assert_allclose(sent[0]["values_m"], _integrator_gains(small_run) * estimate_m, rtol=1e-9,
                               atol=1e-20)


@dataclasses.dataclass
class Command:
    stamp_s: float
    frame_index: int
    answers_frame_index: int
    safe_state: bool
    values_m: np.ndarray


class Probe:
    """Records what the loop publishes, spun by a background executor on the loop's domain."""

    def __init__(self, domain_id: int):
        self.context = Context()
        rclpy.init(context=self.context, domain_id=domain_id)
        self.node = Node("fault_probe", context=self.context)
        self.commands: list[Command] = []
        self.residuals: dict[int, np.ndarray] = {}
        # DM states: command frame index, answered frame, max |modal command| [m], time received (monotonic) [s]
        self.surfaces: list[tuple[int, int, float, float]] = []
        self.rtc_status: list[LoopStatus] = []
        self.rtc_log: list[Log] = []
        self.node.create_subscription(DmCommand, TOPIC_COMMAND, self._on_command, LOOP_QOS)
        self.node.create_subscription(DmState, TOPIC_DM_STATE, lambda m: self.surfaces.append(
            (m.command_frame_index, m.answers_frame_index, float(np.max(np.abs(m.modal_m))), time.monotonic())),
            LOOP_QOS)
        self.node.create_subscription(LoopStatus, TOPIC_STATUS, lambda m: m.node_name == "rtc" and
                                      self.rtc_status.append(m), STATUS_QOS)
        # /rosout keeps its history for late readers: a restarted RTC may log before it is matched.
        self.node.create_subscription(Log, "/rosout", lambda m: m.name == "rtc" and self.rtc_log.append(m),
                                      QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE,
                                                 durability=DurabilityPolicy.TRANSIENT_LOCAL))
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self._thread = threading.Thread(target=self.executor.spin, daemon=True)
        self._thread.start()

    def _on_command(self, msg: DmCommand) -> None:
        # The RTC's estimate of each frame travels with the command answering it.
        if len(msg.estimate_m):
            self.residuals[msg.answers_frame_index] = np.array(msg.estimate_m)
        self.commands.append(Command(seconds_from_stamp(msg.header.stamp), msg.frame_index,
                                     msg.answers_frame_index, msg.safe_state, np.array(msg.values_m)))

    def command_writers(self) -> set[bytes]:
        """The endpoint ids of the command writers the probe has discovered (a killed RTC's until its lease ends)."""
        return {bytes(info.endpoint_gid) for info in self.node.get_publishers_info_by_topic(TOPIC_COMMAND)}

    def loop_commands(self, since: int = 0) -> list[Command]:
        return [c for c in self.commands[since:] if not c.safe_state]

    def safe_commands(self, since: int = 0) -> list[Command]:
        return [c for c in self.commands[since:] if c.safe_state]

    def rtc_state(self, state: str, since: int = 0) -> LoopStatus | None:
        return next((s for s in self.rtc_status[since:] if s.state == state), None)

    def close(self) -> None:
        self.executor.shutdown()
        self._thread.join(5)
        self.node.destroy_node()
        self.context.try_shutdown()


def wait_for(condition, timeout_s: float = WAIT_S, poll_s: float = 0.02) -> bool:
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            return False
        time.sleep(poll_s)
    return True


class LoopUnderTest:
    """The four nodes on a domain of their own, the probe, and the RTC's parameter file.

    Starting the loop takes ~20 s on a loaded 2-core machine, so the loop tests share
    one: each begins with :meth:`closed`, which restarts whatever an earlier test left
    dead or configured otherwise, and waits until the loop runs.
    """

    def __init__(self, params_file):
        self.params_file = str(params_file)
        self.rtc_params_file = self.params_file
        #: Where the current RTC process begins in the probe's commands and RTC statuses.
        self.rtc_started_at = (0, 0)
        domain_id = allocate_domain_id()
        # The probe on the loop's transport: discovery across LOCALHOST and SUBNET participants
        # took long enough for the probe to miss a restarted RTC's first command three times.
        with environment_set(transport_environment("udp")):
            self.probe = Probe(domain_id)
        # UDP only: with shared memory a killed node can leave its peers' frames reaching no
        # reader for the rest of the run (docs/faults.md).
        self.supervisor = Supervisor(LOOP_NODES, self.params_file, isolated_environment(domain_id, transport="udp"))

    def closed(self, rtc_params_file=None, loop_commands: int = 30) -> tuple[Supervisor, Probe]:
        """The loop running, its RTC on ``rtc_params_file`` (the run's by default)."""
        rtc_params_file = str(rtc_params_file or self.params_file)
        supervisor, probe = self.supervisor, self.probe
        if rtc_params_file != self.rtc_params_file or probe.rtc_state("open_loop", since=self.rtc_started_at[1]):
            supervisor.stop_node("rtc")
            time.sleep(0.3)   # for the probe to take the last messages of the stopped RTC
        for name, process in supervisor.processes.items():
            if process.poll() is not None:
                if name == "rtc":
                    self.rtc_params_file = rtc_params_file
                    self.rtc_started_at = len(probe.commands), len(probe.rtc_status)
                supervisor.restart_node(name, rtc_params_file if name == "rtc" else None)
        since = len(probe.commands)
        assert wait_for(lambda: len(probe.loop_commands(since)) >= loop_commands, START_S), "the loop is not running"
        return supervisor, probe

    def close(self) -> None:
        self.supervisor.stop()
        self.probe.close()


@pytest.fixture(scope="module")
def loop(small_run):
    """The loop of the module's tests; stopped whatever happens."""
    loop = LoopUnderTest(small_run)
    try:
        loop.supervisor.start()
        yield loop
    finally:
        loop.close()
    # stop() also stops the nodes the tests restarted.
    assert all(process.poll() is not None for process in loop.supervisor.processes.values())


def _integrator_gains(params_file):
    controllers = ControllerSet.load(yaml.safe_load(params_file.read_text())["rtc"]["ros__parameters"]
                                     ["controller_file"])
    assert controllers.kind == "integrator"
    return controllers.a[:, 0]


def _check_detection(probe: Probe, state: str, statuses: int) -> int:
    """Check the RTC entered ``state`` in time after the WFS was killed.

    Returns the index of the last loop command in ``probe.commands``; the safe-state
    commands follow it. (On a loaded
    machine a WFS frame may come more than 3 frames late before the kill: the RTC
    then holds and resumes once already; the last loop command is the one the kill
    followed.)
    """
    assert wait_for(lambda: probe.rtc_state(state, since=statuses) is not None), f"the RTC never reported {state}"

    def last_loop_command() -> int:
        return max(i for i, c in enumerate(probe.commands) if not c.safe_state)

    assert wait_for(lambda: len(probe.commands) - last_loop_command() > 10)
    last = last_loop_command()
    last_loop = probe.commands[last]
    delay_s = probe.commands[last + 1].stamp_s - last_loop.stamp_s
    message = [s for s in probe.rtc_status[statuses:] if s.state == state][-1].message
    silence_ms = float(re.search(r"no frame for ([0-9.]+) ms", message).group(1))
    print(f"{state}: {message!r}; first safe-state command {delay_s * 1e3:.1f} ms after the last "
          f"WFS-driven one ({delay_s / PERIOD_S:.2f} frames)")
    # Not before the timeout (measured by the RTC from the last frame's arrival) ...
    assert silence_ms >= 3 * PERIOD_S * 1e3, message
    # ... and within one more check period of it (+ the scheduling allowance).
    assert delay_s <= DETECTION_MAX_S, delay_s
    assert wait_for(lambda: any(log.level == Log.WARN and "WFS stream stopped" in log.msg for log in probe.rtc_log))
    return last


def test_wfs_killed_dm_held_then_loop_resumes_when_the_wfs_restarts(small_run, loop):
    supervisor, probe = loop.closed()
    others = {name: supervisor.processes[name].pid for name in ("telescope", "rtc", "dm")}
    statuses = len(probe.rtc_status)
    supervisor.kill_node("wfs")
    last = _check_detection(probe, SAFE_HOLD, statuses)
    last_loop, safe = probe.commands[last], probe.safe_commands(last)
    # Hold: the last command repeated, answering the same frame, applied by the DM at once.
    for command in safe:
        np.testing.assert_array_equal(command.values_m, last_loop.values_m)
        assert command.answers_frame_index == last_loop.answers_frame_index
    assert wait_for(lambda: any(s[0] == safe[-1].frame_index for s in probe.surfaces))

    restarted, statuses = len(probe.commands), len(probe.rtc_status)
    supervisor.restart_node("wfs")
    assert wait_for(lambda: len(probe.loop_commands(restarted)) >= 20, START_S), "the loop did not resume"
    resumed = probe.loop_commands(restarted)
    answered = [c.answers_frame_index for c in resumed]
    assert answered == sorted(set(answered)) and answered[0] > last_loop.answers_frame_index
    assert wait_for(lambda: probe.rtc_state("running", since=statuses) is not None)
    assert "WFS frames again" in probe.rtc_state("running", since=statuses).message
    # The integrator resumed from the command the DM held: C = C_held + g M.
    i_first = next(i for i in range(restarted, len(probe.commands)) if not probe.commands[i].safe_state)
    first, held = probe.commands[i_first], probe.commands[i_first - 1]
    assert held.safe_state
    # Held at the frame rate all along (over seconds: the loaded machine delays single ticks by tens of ms).
    holding = probe.commands[last + 1:i_first]
    assert all(c.safe_state for c in holding)
    rate_hz = (len(holding) - 1) / (holding[-1].stamp_s - holding[0].stamp_s)
    print(f"{len(holding)} hold commands at {rate_hz:.1f} Hz")
    assert rate_hz > 0.5 * RATE_HZ
    assert wait_for(lambda: first.answers_frame_index in probe.residuals)
    estimate_m = probe.residuals[first.answers_frame_index][:held.values_m.size]
    np.testing.assert_allclose(first.values_m, held.values_m + _integrator_gains(small_run) * estimate_m,
                               rtol=1e-9, atol=1e-20)
    assert first.frame_index > safe[-1].frame_index   # the same RTC process: its counter went on
    assert {name: supervisor.processes[name].pid for name in others} == others
    assert supervisor.failed() == {}


def test_rtc_killed_dm_holds_and_the_restarted_rtc_closes_from_a_clean_state(small_run, loop):
    supervisor, probe = loop.closed()
    supervisor.kill_node("rtc")
    # The DM applies what the RTC sent before it died (up to 1.5 frames later), and the
    # probe may lag behind the loop on this machine: wait until its surfaces stop.
    assert wait_for(lambda: time.monotonic() - probe.surfaces[-1][3] > 0.2)
    assert probe.surfaces[-1][0] == probe.commands[-1].frame_index   # the last command sent is held
    applied = len(probe.surfaces)
    time.sleep(0.5)
    assert len(probe.surfaces) == applied, "the DM changed shape with no RTC"
    last_answered = probe.surfaces[-1][1]

    # The probe sees the new RTC's commands once the two have discovered each other,
    # which took up to 1.5 s here, and the RTC commands as soon as WFS frames reach it:
    # in CI the probe missed the first command of three restarts in a row. So the WFS is
    # down while the new RTC starts (a new RTC sends nothing before its first frame),
    # until the probe has seen the new RTC's command writer and a second more for the
    # RTC to match the probe's reader; then the WFS starts again. (Pausing the WFS or
    # the telescope with SIGSTOP instead left the new RTC without frames for 120 s in
    # two restarts of five, and the telescope's catch-up after a pause sent frames too
    # old to answer.) Should the probe still miss the first command, the RTC is
    # restarted again (the behaviour under test is the same; only its observation raced).
    for attempt in range(3):
        restarted = len(probe.commands)
        writers = probe.command_writers()
        supervisor.kill_node("wfs")
        supervisor.restart_node("rtc")
        assert wait_for(lambda: probe.command_writers() - writers, START_S), "the probe never saw the new RTC"
        time.sleep(1.0)
        assert not probe.loop_commands(restarted), "the new RTC commanded with no WFS"
        supervisor.restart_node("wfs")
        assert wait_for(lambda: len(probe.loop_commands(restarted)) >= 20, START_S), "the restarted RTC sent no command"
        first = probe.loop_commands(restarted)[0]
        seen = first.frame_index == 0 and wait_for(lambda: first.answers_frame_index in probe.residuals, 1.0)
        if seen:
            break
        supervisor.kill_node("rtc")
    # A new process: its command counter starts at 0 and its integrators at 0, so its
    # first command is one step from zero, g M, not the held shape plus g M.
    assert seen, f"the probe missed the restarted RTC's first command {attempt + 1} times"
    print(f"restarted RTC observed from its first command at attempt {attempt + 1}")
    estimate_m = probe.residuals[first.answers_frame_index][:first.values_m.size]
    np.testing.assert_allclose(first.values_m, _integrator_gains(small_run) * estimate_m, rtol=1e-9, atol=1e-20)
    # The DM takes them: its surfaces go on answering newer frames.
    assert wait_for(lambda: probe.surfaces[-1][1] > last_answered + 10)
    assert supervisor.failed() == {}


def test_runtime_divergence_opens_the_loop_flattens_the_dm_and_stops_commanding(small_run, loop, tmp_path):
    params = yaml.safe_load(small_run.read_text())
    calibration = Calibration.load(params["rtc"]["ros__parameters"]["calibration_file"])
    # A reconstructor of the opposite sign turns every controlled mode's feedback
    # positive; a quarter of it makes the loop take ~1.5 s to diverge, longer than the
    # probe took to discover a new RTC here.
    negated = dataclasses.replace(calibration, reconstructor=-0.25 * calibration.reconstructor).save(
        tmp_path / "negated.npz")
    supervisor, probe = loop.closed(_params_with(small_run, tmp_path / "diverging.yaml",
                                                 calibration_file=str(negated)), loop_commands=0)
    statuses = loop.rtc_started_at[1]
    assert wait_for(lambda: probe.rtc_state("open_loop", since=statuses) is not None), "the loop never opened"
    status = probe.rtc_state("open_loop", since=statuses)
    print(status.message)
    assert "loop opened at frame" in status.message and "divergence_threshold_m" in status.message
    assert wait_for(lambda: any(log.level == Log.ERROR and "loop opened" in log.msg for log in probe.rtc_log))
    # From the opening on, every frame is answered by a flat safe-state command carrying the frame's
    # estimate: the DM goes flat and stays flat, the record goes on.
    start = loop.rtc_started_at[0]

    def flat(command) -> bool:
        return command.safe_state and not np.any(command.values_m)

    # The opening is the first flat safe-state command: on a loaded machine a stall of the
    # WFS stream before it sends safe_hold commands, safe-state too but holding the shape.
    assert wait_for(lambda: any(flat(c) for c in probe.commands[start:]))
    opened = next(i for i in range(start, len(probe.commands)) if flat(probe.commands[i]))
    assert wait_for(lambda: len(probe.commands) > opened + 50)
    after = probe.commands[opened:]
    assert all(flat(c) for c in after)
    assert [c.answers_frame_index for c in after[1:]] == list(range(after[1].answers_frame_index,
                                                                     after[1].answers_frame_index + len(after) - 1))
    assert all(c.answers_frame_index in probe.residuals for c in after)
    before_flat = next(s for s in reversed(probe.surfaces) if s[0] == probe.commands[opened - 1].frame_index)
    assert before_flat[2] > 1e-9   # the loop had grown: nm of DM command (pm when closed)
    # The DM states of this RTC's commands from the opening on (an earlier RTC's counted higher).
    assert wait_for(lambda: any(s[:2] == (after[-1].frame_index, after[-1].answers_frame_index)
                                for s in probe.surfaces))
    first = max(i for i, s in enumerate(probe.surfaces) if s[:2] == (after[0].frame_index, after[0].answers_frame_index))
    assert all(s[2] == 0.0 for s in probe.surfaces[first:])
    assert probe.rtc_status[-1].state == "open_loop"
    assert supervisor.failed() == {}


def test_wfs_killed_dm_bleeds_to_flat(small_run, loop, tmp_path):
    factor = 0.9
    supervisor, probe = loop.closed(_params_with(small_run, tmp_path / "bleed.yaml", safe_state="bleed",
                                                 bleed_factor_per_frame=factor))
    statuses = len(probe.rtc_status)
    supervisor.kill_node("wfs")
    last = _check_detection(probe, SAFE_BLEED, statuses)
    last_loop, safe = probe.commands[last], probe.safe_commands(last)
    assert np.any(last_loop.values_m != 0)
    for n, command in enumerate(safe, start=1):
        np.testing.assert_allclose(command.values_m, last_loop.values_m * factor ** n, rtol=1e-12)
    assert supervisor.failed() == {"wfs": -9}
