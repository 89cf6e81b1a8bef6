"""The stage attribution of the frame profiler (benchmarks/profile_frame.py) on py-spy stacks with known answers."""
import importlib.util
import os
import sys
from pathlib import Path

import pytest

_PATH = Path(__file__).resolve().parents[1] / "benchmarks" / "profile_frame.py"
_SPEC = importlib.util.spec_from_file_location("profile_frame", _PATH)
profile_frame = importlib.util.module_from_spec(_SPEC)
sys.modules["profile_frame"] = profile_frame
_SPEC.loader.exec_module(profile_frame)

RT = "thread (101): loop-rt"
CHAIN = [RT, "Thread.run (threading.py:982)", "TelescopeNode.tick (eclips_disturbance/telescope_node.py:166)",
         "IntraProcessBus.deliver (eclips_common/intra.py:113)", "WfsNode.expose (eclips_wfs/wfs_node.py:188)",
         "ExposureModel.expose (eclips_wfs/sensor.py:128)"]


@pytest.mark.parametrize("leaf, stage", [
    # The innermost stage wins: noise inside the exposure inside the WFS inside the delivery.
    (["ZwfsDetector.add_noise (eclips_wfs/detector.py:143)"], "WFS: detector noise (photon, read)"),
    ([], "WFS: exposure, rest (noise seed, residual)"),
    # numpy's own frames under a stage do not hide it.
    (["ZwfsDetector.normalized_image (eclips_wfs/detector.py:77)", "bincount (numpy/_core/multiarray.py:1)"],
     "WFS: ZWFS intensity and binning"),
])
def test_a_sample_goes_to_the_innermost_stage_on_its_stack(leaf, stage):
    assert profile_frame.stage_of(CHAIN + leaf) == stage


def test_a_node_callback_outside_every_stage_is_that_nodes_rest_and_a_bare_stack_is_other():
    assert profile_frame.stage_of([RT, "RtcNode._on_image (eclips_rtc/rtc_node.py:288)",
                                   "LoopNode.stamp_like (eclips_common/node.py:228)"]) == \
        "node bookkeeping (counters, time marks, status)"
    assert profile_frame.stage_of([RT, "RtcNode._on_image (eclips_rtc/rtc_node.py:288)"]) == "RTC node, rest"
    assert profile_frame.stage_of([RT, "Thread.run (threading.py:982)"]) == "other"


def test_raw_samples_are_counted_per_thread_and_stage(tmp_path):
    raw = tmp_path / "profile.txt"
    raw.write_text(";".join(CHAIN + ["ZwfsDetector.add_noise (eclips_wfs/detector.py:143)"]) + " 7\n"
                   + ";".join(CHAIN) + " 2\n"
                   + "thread (100): MainThread;run_nodes (eclips_common/node.py:366) 3\n")
    threads = profile_frame.parse_raw(raw)
    assert threads[RT] == {"WFS: detector noise (photon, read)": 7, "WFS: exposure, rest (noise seed, residual)": 2}
    assert threads["thread (100): MainThread"] == {"other": 3}


def test_inclusive_function_counts_take_each_function_once_a_stack_without_its_line(tmp_path):
    raw = tmp_path / "profile.txt"
    recursive = ["RtcNode._on_image (eclips_rtc/rtc_node.py:288)", "RtcNode._on_image (eclips_rtc/rtc_node.py:300)"]
    raw.write_text(";".join(CHAIN + recursive) + " 4\n" + ";".join(CHAIN) + " 1\n")
    functions = profile_frame.parse_raw(raw, keys=profile_frame.functions_on)[RT]
    assert functions["RtcNode._on_image (eclips_rtc/rtc_node.py)"] == 4
    assert functions["TelescopeNode.tick (eclips_disturbance/telescope_node.py)"] == 5
    assert RT not in functions and len(functions) == len(CHAIN) - 1 + 1


def test_the_cpu_of_this_processs_threads_is_read_by_thread_id():
    cpu = profile_frame.thread_cpu_s(os.getpid())
    assert os.getpid() in cpu and all(seconds >= 0 for seconds in cpu.values())


def test_lockstep_frames_are_the_commands_the_recorder_received_in_the_window(tmp_path):
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    from eclips_common.qos import TOPIC_COMMAND
    store = get_typestore(Stores.ROS2_JAZZY)
    empty = store.serialize_cdr(store.types["std_msgs/msg/Empty"](), "std_msgs/msg/Empty")
    with Writer(tmp_path / "bag", version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        command = writer.add_connection(TOPIC_COMMAND, "std_msgs/msg/Empty", typestore=store)
        other = writer.add_connection("/eclips/status", "std_msgs/msg/Empty", typestore=store)
        for t_ns in range(1000, 2000, 10):        # 100 commands, 10 ns apart
            writer.write(command, t_ns, empty)
            writer.write(other, t_ns, empty)       # not a frame
    assert profile_frame.commands_received(tmp_path / "bag", 1200, 1490) == 30
    assert profile_frame.commands_received(tmp_path / "bag", 0, 10**9) == 100
    assert profile_frame.commands_received(tmp_path / "bag", 3000, 4000) == 0


def test_a_lockstep_profile_without_the_recorder_is_refused_before_anything_runs(capsys):
    with pytest.raises(SystemExit) as exit_info:
        profile_frame.main(["--timing", "lockstep", "--no-record"])
    assert exit_info.value.code == 2
    assert "--no-record needs --timing realtime" in capsys.readouterr().err
