"""What a run says about itself when it goes wrong (issue 14): a loop that opened ends non-zero and its report
says so, a node that died is in the bag and the summary, an RTC that skips frames says so and catches up,
and the message of a node that refused its parameters comes last, not under the others' tracebacks.
"""
import dataclasses
import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import yaml
from test_recording_faults import read_events

from eclips_analysis import analyze
from eclips_analysis.loop_events import EventKind
from eclips_bringup.composition import node_parameters
from eclips_bringup.loop import LOOP_OPENED_STATUS, run_loop
from eclips_bringup.prepare import RunSpec, prepare_run
from eclips_common.isolation import allocate_domain_id, node_pids
from eclips_common.qos import TOPIC_COMMAND
from eclips_common.wire import WireCodec
from eclips_msgs.msg import OpdFrame, WfsFrame
from eclips_wfs.calibration import Calibration

SMALL = dict(rate_hz=100.0, grid_size_px=64, pixels_across=32, series_duration_s=4.0)


def _with(params_file, path, **sections):
    params = yaml.safe_load(params_file.read_text())
    for node, values in sections.items():
        params.setdefault(node, {}).setdefault("ros__parameters", {}).update(values)
    path.write_text(yaml.safe_dump(params, sort_keys=False))
    return path


def _loop(params_file, domain_id, **kwargs):
    return subprocess.Popen([sys.executable, "-m", "eclips_bringup.loop", "--params-file", str(params_file),
                             "--domain-id", str(domain_id)], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, **kwargs)


# -- item 4: a lockstep run whose loop opens -------------------------------------------------------

def test_a_lockstep_run_whose_loop_opens_fails_says_why_and_its_report_warns(tmp_path):
    params_file = prepare_run(RunSpec(**SMALL, duration_s=3.0, timing="lockstep", record=True), tmp_path / "run",
                              bags_dir=tmp_path / "bags", cache_dir=tmp_path / "cache")
    rtc = yaml.safe_load(params_file.read_text())["rtc"]["ros__parameters"]
    calibration = Calibration.load(rtc["calibration_file"])
    # A reconstructor of the wrong sign: positive feedback on every controlled mode.
    negated = dataclasses.replace(calibration, reconstructor=-calibration.reconstructor).save(tmp_path / "neg.npz")
    _with(params_file, params_file, rtc={"calibration_file": str(negated), "divergence_grace_frames": 20})
    process = _loop(params_file, allocate_domain_id())
    out, err = process.communicate(timeout=240)
    assert process.returncode == LOOP_OPENED_STATUS, out + err
    assert "the RTC opened the loop" in err and "loop opened at frame" in err, err
    report_dir = tmp_path / "report"
    assert analyze.main([str(params_file.parent / "bag"), "-o", str(report_dir), "--coronagraph", "stand_in"]) == 0
    run = json.loads((report_dir / "summary.json").read_text())["runs"][0]
    assert "loop opened at frame" in run["loop_opened"]["message"]
    assert "WARNING: the RTC opened the loop" in (report_dir / "report.md").read_text()
    states = [e for e in read_events(params_file.parent / "bag") if e.kind == EventKind.NODE_STATE]
    assert any(e.node_name == "rtc" and "open_loop" in e.message for e in states), states


# -- items 9, 10, 11: a stalled RTC, then a killed WFS, in real time ----------------------------------

def test_a_stalled_rtc_catches_up_and_a_killed_node_is_in_the_bag_and_the_summary(tmp_path):
    params_file = prepare_run(RunSpec(**SMALL, duration_s=600.0, timing="realtime", record=True,
                                      deployment="processes"), tmp_path / "run",
                              bags_dir=tmp_path / "bags", cache_dir=tmp_path / "cache")
    domain_id = allocate_domain_id()
    process = _loop(params_file, domain_id)
    try:
        for line in process.stdout:
            if "all 5 nodes running" in line:
                break
        time.sleep(2.0)
        pids = node_pids(domain_id)
        os.kill(pids["rtc"], signal.SIGSTOP)
        time.sleep(1.0)
        os.kill(pids["rtc"], signal.SIGCONT)
        time.sleep(3.0)
        os.kill(pids["wfs"], signal.SIGKILL)
        out, err = process.communicate(timeout=120)
    finally:
        process.kill()
    out = line + out
    assert process.returncode == 1, out + err
    header = next(line.split() for line in out.splitlines() if line.startswith("node"))
    rows = {fields[0]: dict(zip(header, fields)) for fields in map(str.split, out.splitlines())
            if fields and fields[0] in ("telescope", "wfs", "rtc", "dm", "recorder")}
    assert rows["wfs"]["state"] == f"died({-signal.SIGKILL})", out
    # The frames queued during the stall were skipped (counted apart), and the RTC went on commanding.
    assert int(rows["rtc"]["skipped"]) >= 50, out
    assert "wfs exited with status -9 during the run" in err.splitlines()[-2] or \
        "wfs exited with status -9" in err, err
    bag = params_file.parent / "bag"
    events = read_events(bag)
    died = [e for e in events if e.kind == EventKind.NODE_DIED]
    assert [e.node_name for e in died] == ["wfs"] and "exited with status -9" in died[0].message, events
    gaps = [e for e in events if e.kind == EventKind.FRAME_GAP and e.topic == TOPIC_COMMAND]
    assert gaps and all("missing from the record" in e.message for e in gaps), gaps
    # Commands answered frames well after the stall: the RTC caught up.
    stall_end = max(e.last_missing_frame for e in gaps if e.missing_frames >= 50)
    report_dir = tmp_path / "report"
    assert analyze.main([str(bag), "-o", str(report_dir), "--coronagraph", "stand_in"]) == 0
    run = json.loads((report_dir / "summary.json").read_text())["runs"][0]
    assert run["rtc_frames_skipped"] >= 50 and "The RTC skipped" in (report_dir / "report.md").read_text()
    residual_frames = run["series"]["residual"]
    assert residual_frames["frames"] > stall_end + 200 - residual_frames["missing_frames"], residual_frames


# -- item 10: the skipping state, in-process ---------------------------------------------------------

@pytest.fixture(scope="module")
def small_run(tmp_path_factory):
    root = tmp_path_factory.mktemp("skipping")
    return prepare_run(RunSpec(**SMALL, timing="realtime", record=False, duration_s=600.0), root / "run",
                       bags_dir=root / "bags", cache_dir=root / "cache")


def test_an_rtc_skipping_every_frame_says_so_and_runs_again_at_its_next_command(small_run, ros_context):
    from eclips_rtc.rtc_node import RtcNode
    rtc = RtcNode(context=ros_context, parameter_overrides=node_parameters(
        str(small_run), "rtc", {"timing": "realtime", "max_frame_age_frames": 3.0, "wfs_timeout_frames": 3}))
    sent, events = [], []
    rtc.cmd_pub.publish = sent.append
    rtc.events_pub.publish = events.append
    codec = WireCodec(WfsFrame)

    def frame(index: int, age_frames: float) -> dict:
        end_s = time.time() - age_frames * rtc.period_s
        return codec.decode(codec.encode({"frame_index": index, "exposure_start_s": end_s - rtc.period_s,
                                          "exposure_s": rtc.period_s, "image_e": rtc.rtc.calibration.reference_image}))
    try:
        rtc.on_image(frame(0, 0.2))
        assert rtc.state == "waiting" and rtc.frames_before_start == 1 and rtc.frames_rejected == 0
        rtc.state = "running"
        for k in range(1, 4):
            rtc.on_image(frame(k, 5.0))
        assert rtc.state == "skipping" and rtc.status().frames_skipped == 3
        assert [e.kind for e in events] == [EventKind.NODE_STATE] and "skipping" in events[0].message
        rtc.on_image(frame(4, 0.2))
        assert rtc.state == "running" and [c["answers_frame_index"] for c in sent] == [4]
        assert "running" in events[-1].message and "commanding again" in events[-1].message
        assert np.all(np.isfinite(sent[0]["values_m"]))
    finally:
        rtc.destroy_node()


def test_an_rtc_flapping_between_states_records_every_transition_and_logs_and_publishes_few(
        small_run, ros_context, monkeypatch):
    """Overloaded, the RTC skips and commands again every few frames: each transition is an event, but
    its log line is throttled and counted, and its status waits out the interval, then comes with a frame."""
    from eclips_common import node as loop_node
    from eclips_rtc.rtc_node import RtcNode
    rtc = RtcNode(context=ros_context, parameter_overrides=node_parameters(
        str(small_run), "rtc", {"timing": "realtime", "max_frame_age_frames": 3.0, "wfs_timeout_frames": 2}))
    statuses, events, logged = [], [], []
    rtc.cmd_pub.publish = lambda values, also=None: None
    rtc.events_pub.publish = events.append
    rtc._status_pub.publish = statuses.append

    class Logger:
        def info(self, message):
            logged.append(("info", message))

        def warning(self, message):
            logged.append(("warning", message))

        error = warning

    rtc.get_logger = Logger
    codec = WireCodec(WfsFrame)
    index = iter(range(1, 10_000))

    def frame(age_frames: float) -> dict:
        end_s = time.time() - age_frames * rtc.period_s
        return codec.decode(codec.encode({"frame_index": next(index), "exposure_start_s": end_s - rtc.period_s,
                                          "exposure_s": rtc.period_s, "image_e": rtc.rtc.calibration.reference_image}))
    try:
        rtc.state = "running"
        monkeypatch.setattr(loop_node, "STATE_STATUS_INTERVAL_S", 3600.0)
        for _ in range(10):
            rtc.on_image(frame(5.0))
            rtc.on_image(frame(5.0))
            rtc.on_image(frame(0.2))
        states = [e.message.split(": ")[1] for e in events if e.kind == EventKind.NODE_STATE]
        assert states == ["skipping", "running"] * 10
        # One status for the first transition; the other 19 wait, and so do the log lines after the
        # first of each state (the stale frames' warnings are throttled too).
        assert len(statuses) == 1 and statuses[0].state == "skipping"
        assert [severity for severity, message in logged] == ["warning", "warning", "info"], logged
        assert "commanding again" in logged[2][1]
        assert rtc.status().warnings_repeated >= 18
        monkeypatch.setattr(loop_node, "STATE_STATUS_INTERVAL_S", 0.0)
        rtc.on_image(frame(0.2))
        assert len(statuses) == 2 and statuses[-1].state == "running"
        rtc.on_image(frame(0.2))
        assert len(statuses) == 2, "no status is due: nothing changed since the last"
    finally:
        rtc.destroy_node()


def _same_state(a, b) -> bool:
    """Equal attributes, arrays compared by value (the state a frame advances)."""
    return vars(a).keys() == vars(b).keys() and all(
        np.array_equal(x, y) if isinstance(x, np.ndarray) else x == y for x, y in zip(vars(a).values(), vars(b).values()))


def test_a_rehearsal_changes_nothing_the_wfs_and_the_rtc_then_compute(small_run, ros_context):
    """LoopNode.rehearse runs a frame's code before the start: it leaves the controllers' and the divergence
    detector's state as it found it, and a rehearsed pair's images and commands are bit-identical to those of
    a pair that did not rehearse."""
    import copy

    from eclips_rtc.rtc_node import RtcNode
    from eclips_wfs.wfs_node import WfsNode
    overrides = {"timing": "realtime", "max_frame_age_frames": 0.0}
    outputs = {}
    nodes = []
    opd_codec, image_codec = WireCodec(OpdFrame), WireCodec(WfsFrame)
    try:
        for rehearsed in (True, False):
            wfs = WfsNode(context=ros_context, parameter_overrides=node_parameters(str(small_run), "wfs", overrides))
            rtc = RtcNode(context=ros_context, parameter_overrides=node_parameters(str(small_run), "rtc", overrides))
            nodes += [wfs, rtc]
            images, commands = [], []
            wfs.image_pub.publish = lambda values, also=None, images=images: images.append(values)
            rtc.cmd_pub.publish = lambda values, also=None, commands=commands: commands.append(values)
            rtc.state = "running"
            n = wfs.dm_shape[0]
            rng = np.random.default_rng(5)
            for k in range(5):
                if k == 2 and rehearsed:
                    # Mid-run, so that the state it must not touch is not the initial zeros.
                    before = copy.deepcopy((rtc.rtc.controllers, rtc.divergence))
                    wfs.rehearse()
                    rtc.rehearse()
                    assert _same_state(before[0], rtc.rtc.controllers) and _same_state(before[1], rtc.divergence)
                opd_m = 20e-9 * rng.standard_normal((n, n))
                wfs.on_opd(opd_codec.decode(opd_codec.encode({
                    "frame_index": k, "grid_size_px": n, "pixel_scale_m": 15.0 / n, "opd_m": opd_m,
                    "exposure_start_s": k * wfs.period_s, "exposure_s": wfs.period_s})))
                rtc.on_image(image_codec.decode(image_codec.encode(images[-1])))
            outputs[rehearsed] = [(np.asarray(i["image_e"]), np.asarray(c["values_m"])) for i, c in
                                  zip(images, commands)]
        assert len(outputs[True]) == len(outputs[False]) == 5
        for (image_r, command_r), (image, command) in zip(outputs[True], outputs[False]):
            assert np.array_equal(image_r, image) and np.array_equal(command_r, command)
        assert np.any(outputs[True][1][1] != 0), "the state before the rehearsal is not all zeros"
    finally:
        for node in nodes:
            node.destroy_node()


# -- item 13: the refusal comes last ------------------------------------------------------------------

# A node that refuses (wfs) or one still importing (no signal handlers: SIGINT would print a traceback).
REFUSING_NODE = """#!{python}
import sys, time
name = next(a.split(":=")[1] for a in sys.argv if a.startswith("__node:="))
if name == "wfs":
    time.sleep(1.0)
    print("[FATAL] wfs: parameter 'magnitude_v' is 99.0, must be <= 30.0", file=sys.stderr, flush=True)
    sys.exit(2)
while True:
    time.sleep(1)
"""


def test_a_refusing_node_s_message_comes_last_and_the_others_stop_quietly(tmp_path, monkeypatch, capfd):
    from eclips_bringup import nodes
    fake = tmp_path / "fake_node"
    fake.write_text(REFUSING_NODE.format(python=sys.executable))
    fake.chmod(0o755)
    monkeypatch.setattr(nodes, "executable_path", lambda package, executable: str(fake))
    params = tmp_path / "params.yaml"
    params.write_text(yaml.safe_dump({"eclips_loop": {"ros__parameters": {"deployment": "processes"}}}))
    assert run_loop(str(params), wall_time_s=30.0, domain_id=allocate_domain_id()) == 2
    err = capfd.readouterr().err
    assert "KeyboardInterrupt" not in err and "Traceback" not in err, err
    tail = err.strip().splitlines()[-3:]
    assert tail[0].startswith("eclips_loop: error: wfs exited with status 2 during the run"), err
    assert "[FATAL] wfs: parameter 'magnitude_v'" in tail[1], err
