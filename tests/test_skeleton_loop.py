"""The loop closes end to end: in-process for frame accounting, as processes for start/stop."""
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from rclpy.node import Node

from eclips_bringup.composition import compose
from eclips_bringup.loop import default_params_file
from eclips_common.qos import LOOP_QOS, TOPIC_DM_SURFACE
from eclips_msgs.msg import DmSurface

N_FRAMES = 60


@pytest.mark.parametrize("timing", ["realtime", "lockstep"])
def test_closed_loop_delivers_every_frame_in_order(ros_context, spin_until, timing):
    nodes = compose(ros_context, default_params_file(),
                    {"telescope": {"max_frames": N_FRAMES, "timing": timing}})
    probe = Node("probe", context=ros_context)
    answered = []
    probe.create_subscription(DmSurface, TOPIC_DM_SURFACE,
                              lambda msg: answered.append(msg.answers_frame_index), LOOP_QOS)
    assert spin_until(nodes + [probe], lambda: len(answered) >= N_FRAMES, timeout_s=30)
    assert answered == list(range(N_FRAMES))
    for node in nodes:
        assert node.frames_rejected == 0, node.get_name()


def test_out_of_range_parameter_is_refused_by_name():
    wfs = Path(subprocess.check_output([sys.executable, "-c",
               "from eclips_bringup.nodes import executable_path as p; print(p('eclips_wfs', 'wfs_node'))"],
               text=True).strip())
    result = subprocess.run([wfs, "--ros-args", "-p", "magnitude_v:=99.0"],
                            capture_output=True, text=True, timeout=30)
    assert result.returncode == 2
    assert "magnitude_v" in result.stderr


def _loop_children(domain_id):
    """PIDs of node processes running on ``domain_id``."""
    pids = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            cmdline = (entry / "cmdline").read_bytes()
            environ = (entry / "environ").read_bytes().split(b"\0")
        except OSError:
            continue
        if b"__node:=" in cmdline and f"ROS_DOMAIN_ID={domain_id}".encode() in environ:
            pids.append(int(entry.name))
    return pids


@pytest.mark.parametrize("stop", ["duration", "sigint"])
def test_loop_processes_start_and_stop_cleanly(stop):
    from eclips_common.isolation import allocate_domain_id
    domain_id = allocate_domain_id()
    args = [sys.executable, "-m", "eclips_bringup.loop", "--domain-id", str(domain_id),
            "--duration-s", "4" if stop == "duration" else "0"]
    process = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    lines = []
    if stop == "sigint":
        for line in process.stdout:
            lines.append(line)
            if "all 4 nodes running" in line:
                break
        assert len(_loop_children(domain_id)) == 4
        process.send_signal(signal.SIGINT)
    output, _ = process.communicate(timeout=60)
    output = "".join(lines) + output
    assert process.returncode == 0, output
    assert "'telescope': 0" in output
    assert _loop_children(domain_id) == []
