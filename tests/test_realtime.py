"""SCHED_FIFO scheduling of the node processes (eclips_common.realtime)."""
import ctypes
import os
import resource
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from eclips_common.realtime import MAX_PRIORITY, PRIORITY_OFFSETS, loop_priorities, set_process_priority

_PR_CAPBSET_DROP = 24
_CAP_SYS_NICE = 23


def _fifo_allowed() -> bool:
    probe = "import os; os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))"
    return subprocess.run([sys.executable, "-c", probe], capture_output=True).returncode == 0


def _without_realtime_rights() -> None:
    # No rtprio limit, and (when root) no CAP_SYS_NICE after the exec.
    resource.setrlimit(resource.RLIMIT_RTPRIO, (0, 0))
    ctypes.CDLL("libc.so.6", use_errno=True).prctl(_PR_CAPBSET_DROP, _CAP_SYS_NICE, 0, 0, 0)


def _policies(pid: int) -> dict[int, int]:
    """Scheduling policy of every thread of ``pid`` (field 41 of /proc/<pid>/task/<tid>/stat)."""
    policies = {}
    for task in Path(f"/proc/{pid}/task").iterdir():
        fields = task.joinpath("stat").read_text().rsplit(")", 1)[1].split()
        policies[int(task.name)] = int(fields[41 - 3])
    return policies


def _wfs_executable() -> Path:
    return Path(subprocess.check_output(
        [sys.executable, "-c", "from eclips_bringup.nodes import executable_path as p; print(p('eclips_wfs', 'wfs_node'))"],
        text=True).strip())


def test_loop_priorities_put_the_physics_first_and_the_wfs_after_the_rtc():
    priorities = loop_priorities(40)
    order = sorted(priorities, key=priorities.get, reverse=True)
    assert order == ["telescope", "dm", "rtc", "wfs", "recorder"]
    assert priorities["recorder"] == 40
    assert set(loop_priorities(0).values()) == {0}
    assert set(loop_priorities(0)) == set(PRIORITY_OFFSETS)


@pytest.mark.parametrize("base", [-1, MAX_PRIORITY])
def test_loop_priorities_refuse_a_base_out_of_range(base):
    with pytest.raises(ValueError, match="realtime priority base"):
        loop_priorities(base)


@pytest.mark.parametrize("priority", [-1, MAX_PRIORITY + 1])
def test_set_process_priority_refuses_a_priority_out_of_range(priority):
    with pytest.raises(ValueError, match="realtime_priority"):
        set_process_priority(priority)


def test_priority_zero_changes_nothing():
    before = os.sched_getscheduler(0)
    assert set_process_priority(0) == 0
    assert os.sched_getscheduler(0) == before


@pytest.mark.skipif(not _fifo_allowed(), reason="this process may not use SCHED_FIFO")
def test_every_thread_of_the_process_and_threads_started_later_run_fifo():
    script = """
import os, threading
from eclips_common.realtime import set_process_priority
hold = threading.Event()
early = threading.Thread(target=hold.wait); early.start()
set_process_priority(3)
late = threading.Thread(target=hold.wait); late.start()
ids = [early.native_id, late.native_id, threading.get_native_id()]
print(all(os.sched_getscheduler(i) == os.SCHED_FIFO and os.sched_getparam(i).sched_priority == 3 for i in ids))
hold.set()
"""
    result = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=30)
    assert result.stdout.strip() == "True", result.stderr


@pytest.mark.skipif(not _fifo_allowed(), reason="this process may not use SCHED_FIFO")
def test_a_node_with_a_realtime_priority_runs_all_its_threads_fifo():
    node = subprocess.Popen([_wfs_executable(), "--ros-args", "-p", "realtime_priority:=10", "-p", "grid_size_px:=64",
                             "-p", "pixels_across:=32"], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline and node.poll() is None:
            if os.sched_getscheduler(node.pid) == os.SCHED_FIFO:
                break
            time.sleep(0.1)
        assert node.poll() is None, node.stdout.read()
        policies = _policies(node.pid)
        assert len(policies) > 1  # DDS threads, not only the main one
        assert set(policies.values()) == {os.SCHED_FIFO}, policies
    finally:
        node.send_signal(signal.SIGINT)
        output = node.communicate(timeout=30)[0]
    assert node.returncode == 0, output


def test_a_node_refused_realtime_scheduling_exits_naming_the_parameter_and_the_remedy():
    result = subprocess.run([_wfs_executable(), "--ros-args", "-p", "realtime_priority:=10", "-p", "grid_size_px:=64",
                             "-p", "pixels_across:=32"],
                            capture_output=True, text=True, timeout=60, preexec_fn=_without_realtime_rights)
    assert result.returncode == 2, result.stdout + result.stderr
    assert "realtime_priority" in result.stderr and "CAP_SYS_NICE" in result.stderr, result.stderr
