"""The loop across hosts: placement in the run's YAML, hosts emulated in network namespaces, teardown."""
import dataclasses
import os
import re
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest
from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_typestore
from test_deployments import COMPARED, SMALL, recorded_bytes
from test_recording_faults import read_events

from eclips_analysis.loop_events import EventKind

from eclips_bringup.hosts import (NETNS_PREFIX, NetnsHosts, netns_objects, netns_unavailable, parse_hosts,
                                  process_hosts, remove_stale)
from eclips_bringup.loop import placement_of
from eclips_bringup.nodes import deployment_specs
from eclips_bringup.prepare import RunSpec
from eclips_common.isolation import allocate_domain_id, node_pids
from eclips_common.qos import TOPIC_COMMAND

NODES = {"telescope", "wfs", "rtc", "dm", "recorder"}
THREE_HOSTS = ["--deployment", "telescope,dm|wfs|rtc", "--hosts", "bench=telescope,dm;camera=wfs;rtc_box=rtc"]
needs_netns = pytest.mark.skipif(netns_unavailable() is not None, reason=f"no network namespaces here: "
                                 f"{netns_unavailable()}")


def leftovers(pid: int) -> list[str]:
    """Namespaces and links of the netns run of process ``pid`` still on this machine."""
    return sorted(name for name, owner in netns_objects().items() if owner == pid)


def loop_command(run_dir, root, *extra, domain_id=None) -> list[str]:
    return [sys.executable, "-m", "eclips_bringup.loop", *SMALL, *extra, "--run-dir", str(run_dir),
            "--bags-dir", str(root / "bags"), "--cache-dir", str(root / "cache"),
            "--domain-id", str(allocate_domain_id() if domain_id is None else domain_id)]


def test_hosts_name_each_node_once_and_keep_a_process_on_one_host():
    assert parse_hosts(["bench=telescope, dm", "rtc_box=rtc"], NODES) == {
        "telescope": "bench", "dm": "bench", "rtc": "rtc_box", "wfs": "local", "recorder": "local"}
    specs = deployment_specs("groups", ["telescope,dm", "wfs", "rtc"], record=True)
    assert process_hosts(specs, parse_hosts(["bench=telescope,dm", "camera=wfs"], NODES)) == {
        "recorder": "local", "dm+telescope": "bench", "wfs": "camera", "rtc": "local"}
    composed = deployment_specs("composed")
    with pytest.raises(ValueError, match="share one process but are placed on hosts bench, local"):
        process_hosts(composed, parse_hosts(["bench=telescope"], NODES))


@pytest.mark.parametrize("entries, problem", [
    (["bench:telescope"], "must read HOST=NODE"),
    (["Bench=telescope"], "host name 'Bench'"),
    (["a_host_name_far_too_long=wfs"], "16 at most"),
    (["bench=telescope,camera"], "unknown node 'camera'"),
    (["bench=telescope", "other=telescope"], "placed on two hosts, 'bench' and 'other'"),
])
def test_bad_hosts_are_refused_by_name(entries, problem):
    with pytest.raises(ValueError, match=problem):
        parse_hosts(entries, NODES)


def test_a_run_refuses_bad_hosts_before_anything_is_written(tmp_path):
    with pytest.raises(ValueError, match="host_backend must be one of"):
        RunSpec(host_backend="docker")
    with pytest.raises(ValueError, match="share one process"):
        RunSpec(deployment="composed", hosts="bench=telescope")
    params = tmp_path / "params.yaml"
    params.write_text("eclips_loop:\n  ros__parameters:\n    host_backend: vm\n")
    with pytest.raises(ValueError, match=r"host_backend 'vm' must be one of local, netns"):
        placement_of(str(params), deployment_specs("composed"))
    params.write_text("eclips_loop:\n  ros__parameters:\n    hosts: [\"bench=telescope,wfs,dm,rtc\", \"x=tele\"]\n")
    with pytest.raises(ValueError, match=r"'eclips_loop' hosts: .*unknown node 'tele'"):
        placement_of(str(params), deployment_specs("composed"))


def test_netns_names_fit_the_kernels_limits():
    hosts = NetnsHosts(("bench", "camera", "local", "camera"), subnet_index=101, owner_pid=4194304)
    assert hosts.hosts == ("bench", "camera")
    assert all(len(name) <= 15 for name in (hosts.bridge, hosts.veth("bench"), hosts.veth("camera")))
    assert [hosts.address(h) for h in ("local", "bench", "camera")] == ["10.213.101.1", "10.213.101.2",
                                                                          "10.213.101.3"]
    assert hosts.launch_prefix("local") == []
    with pytest.raises(RuntimeError, match="profiles exist only between up"):
        hosts.environment()


@needs_netns
def test_a_lockstep_run_over_three_namespaces_records_the_bytes_of_one_host(tmp_path):
    runs = {}
    for backend in ("local", "netns"):
        run_dir = tmp_path / backend
        process = subprocess.Popen(loop_command(run_dir, tmp_path, *THREE_HOSTS, "--host-backend", backend),
                                   stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        out, err = process.communicate(timeout=300)
        assert process.returncode == 0, out + err
        assert leftovers(process.pid) == []
        runs[backend] = recorded_bytes(run_dir / "bag")
    assert "camera (10.213." in out and "netns hosts" in out
    assert len(runs["netns"][COMPARED[0]]) == 120
    for topic in COMPARED:
        assert runs["netns"][topic] == runs["local"][topic], f"{topic} differs across hosts"


@needs_netns
def test_the_wfs_s_frames_cross_the_camera_s_link_and_stop_when_it_is_cut(tmp_path):
    """No shared memory between hosts: a cut veth stops the WFS's frames, and the RTC holds the DM."""
    def check_then_cut(loop):
        # The WFS on the camera, the recorder on this machine (the bridge's address).
        for name, host in (("wfs", "camera"), ("recorder", "local")):
            environ = dict(item.split("=", 1) for item in
                           Path(f"/proc/{loop.pids[name]}/environ").read_text().split("\0") if "=" in item)
            assert environ["ROS_STATIC_PEERS"].split(";")[0] == loop.addresses["local"]
            assert f"<address>{loop.addresses[host]}</address>" in Path(
                environ["FASTRTPS_DEFAULT_PROFILES_FILE"]).read_text()
            threads = {(task / "comm").read_text().strip() for task in Path(f"/proc/{loop.pids[name]}/task").iterdir()}
            assert not any(t.startswith("dds.shm") for t in threads), (name, threads)
        subprocess.run(["ip", "link", "set", loop.links["camera"], "down"], check=True)
        time.sleep(1.0)
        subprocess.run(["ip", "link", "set", loop.links["camera"], "up"], check=True)

    status, output, _, _ = faulted_run(tmp_path, check_then_cut)
    assert status == 0, output
    assert "WFS stream stopped" in output and "WFS frames again" in output, output


@needs_netns
@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGKILL])
def test_a_stopped_or_killed_netns_run_leaves_no_namespace_link_or_bridge(tmp_path, signum):
    command = loop_command(tmp_path / "run", tmp_path, *THREE_HOSTS, "--host-backend", "netns",
                           "--timing", "realtime", "--duration-s", "60")
    process = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    deadline = time.monotonic() + 120
    while not any(name.startswith(NETNS_PREFIX) for name in leftovers(process.pid)):
        assert process.poll() is None and time.monotonic() < deadline, process.stdout.read()
        time.sleep(0.2)
    time.sleep(2.0)
    os.kill(process.pid, signum)
    process.wait(60)
    if signum == signal.SIGKILL:
        # Nothing ran to clean up: the next run removes what a dead one left.
        left = leftovers(process.pid)
        assert left and set(left) <= set(remove_stale())
    assert leftovers(process.pid) == []
    assert list(Path(tempfile.gettempdir()).glob(f"{NETNS_PREFIX}{process.pid}-*")) == []   # the hosts' profiles


# -- network faults (issue 18): each on a real-time run over THREE_HOSTS at 100 Hz -------------
FAULT_RATE_HZ = 100.0
#: The DM's command watchdog (dm command_timeout_frames, loop.yaml) and an allowance for the
#: loaded machine's scheduling of its real-time thread (see test_faults_rtc).
DM_TIMEOUT_FRAMES, SCHEDULING_ALLOWANCE_S = 5, 0.1


@dataclasses.dataclass
class RunningLoop:
    """A netns run under way: each host's address and veth, each node's pid."""

    addresses: dict
    links: dict
    pids: dict


def faulted_run(tmp_path, fault, duration_s: float = 10.0):
    """A recorded real-time run over three namespaces; ``fault(RunningLoop)`` is called 2 s after
    every node runs. Returns the exit status, the output, the bag and the wall-clock time of the fault."""
    domain_id = allocate_domain_id()
    command = loop_command(tmp_path / "run", tmp_path, *THREE_HOSTS, "--host-backend", "netns", "--timing",
                           "realtime", "--rate-hz", str(FAULT_RATE_HZ), "--duration-s", str(duration_s),
                           domain_id=domain_id)
    process = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    lines = []
    for line in process.stdout:
        lines.append(line)
        if "all 5 nodes running" in line:
            break
    # "<process> on <host> (10.213.<domain>.<2 + the host's index>)": the host's veth is eclv<pid>h<index>.
    addresses = dict(re.findall(r"on (\w+) \((10\.213\.\d+\.\d+)\)", "".join(lines)))
    links = {host: f"eclv{process.pid}h{int(address.split('.')[-1]) - 2}"
             for host, address in addresses.items() if host != "local"}
    addresses["local"] = f"10.213.{domain_id}.1"
    time.sleep(2.0)
    fault_s = time.time()
    fault(RunningLoop(addresses, links, node_pids(domain_id)))
    output = "".join(lines) + process.communicate(timeout=180)[0]
    assert leftovers(process.pid) == []
    return process.returncode, output, tmp_path / "run" / "bag", fault_s


def recorded_commands(bag) -> list:
    """(issue time [s], answers_frame_index, safe_state) of every command in ``bag``."""
    with AnyReader([bag], default_typestore=get_typestore(Stores.ROS2_JAZZY)) as reader:
        connections = [c for c in reader.connections if c.topic == TOPIC_COMMAND]
        return [(msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9, msg.answers_frame_index, msg.safe_state)
                for msg in (reader.deserialize(raw, c.msgtype) for c, _, raw in reader.messages(connections))]


def node_states(events, node: str) -> list:
    """(time [s], state) of the NODE_STATE events of ``node``."""
    return [(e.stamp_ns * 1e-9, e.message.split(": ")[1]) for e in events
            if e.kind == EventKind.NODE_STATE and e.node_name == node]


def check_nothing_lost_before(commands, fault_s: float) -> None:
    """Every frame the RTC answered before the fault is in the record, in order."""
    answered = [k for t, k, safe in commands if t < fault_s and not safe]
    assert answered and answered == list(range(answered[0], answered[-1] + 1))


def check_dm_held_then_loop_closed(events, commands, fault_s: float, outage_s: float, what: str) -> None:
    """The DM entered its safe state within its watchdog time of the fault, was back after the
    ``outage_s`` outage, the loop closed again, and nothing recorded before the fault is lost."""
    dm = node_states(events, "dm")
    hold_s = next(t for t, state in dm if state == "safe_hold" and t > fault_s)
    back_s = next(t for t, state in dm if state == "running" and t > hold_s)
    period_s = 1.0 / FAULT_RATE_HZ
    print(f"{what}: DM safe_hold {(hold_s - fault_s) / period_s:.1f} frames after the fault, "
          f"running again {(back_s - fault_s) / period_s:.1f} frames after it")
    # The last command sent before the fault may still arrive: the watchdog counts from it.
    assert hold_s - fault_s <= DM_TIMEOUT_FRAMES * period_s + SCHEDULING_ALLOWANCE_S + period_s
    assert back_s - fault_s >= outage_s
    assert any(t > back_s and not safe for t, _, safe in commands), "no command answering a new frame after"
    check_nothing_lost_before(commands, fault_s)


@needs_netns
def test_the_rtc_host_cut_off_for_half_a_second_puts_the_dm_in_its_safe_state_then_the_loop_closes(tmp_path):
    def cut(loop):
        subprocess.run(["ip", "link", "set", loop.links["rtc_box"], "down"], check=True)
        time.sleep(0.5)
        subprocess.run(["ip", "link", "set", loop.links["rtc_box"], "up"], check=True)

    status, output, bag, fault_s = faulted_run(tmp_path, cut)
    assert status == 0, output
    events, commands = read_events(bag), recorded_commands(bag)
    # The DM's safe_hold and running events mark the outage in the bag.
    check_dm_held_then_loop_closed(events, commands, fault_s, 0.5, "RTC host cut 0.5 s")
    # Every frame the RTC never answered is accounted for in the record: marked as a gap (skipped
    # when its WFS frame reached the RTC too old, after the link came back), or answered again by a
    # safe-state hold (the RTC's watchdog holds the DM answering the last WFS frame it took, which
    # may be one it skipped). DDS repairs the rest, answered late.
    answered = {k for _, k, safe in commands if not safe}
    held = {k for _, k, safe in commands if safe}
    missing = set(range(min(answered), max(answered) + 1)) - answered
    gaps = [e for e in events if e.kind == EventKind.FRAME_GAP and e.topic == TOPIC_COMMAND]
    in_gaps = {k for k in missing if any(e.first_missing_frame <= k <= e.last_missing_frame for e in gaps)}
    assert missing <= in_gaps | held, (sorted(missing - in_gaps - held), events)
    print(f"RTC host cut 0.5 s: {len(missing)} frames never answered: {len(in_gaps)} marked in {len(gaps)} "
          f"FRAME_GAP events, {len(missing - in_gaps)} answered by a safe-state hold")


@needs_netns
def test_the_wfs_host_cut_off_for_good_leaves_the_dm_held_and_the_run_says_so(tmp_path):
    def cut(loop):
        subprocess.run(["ip", "link", "set", loop.links["camera"], "down"], check=True)

    status, output, bag, fault_s = faulted_run(tmp_path, cut)
    assert status == 0, output
    assert "WFS stream stopped" in output and "wfs: silent: no status for the last" in output, output
    events, commands = read_events(bag), recorded_commands(bag)
    assert any(e.kind == EventKind.NODE_SILENT and e.node_name == "wfs" for e in events), events
    # Held to the end: safe-state commands from the cut on, none answering a new frame.
    after = [(k, safe) for t, k, safe in commands if t > fault_s + 0.5]
    assert after and all(safe for _, safe in after)
    assert len({k for k, _ in after}) == 1
    check_nothing_lost_before(commands, fault_s)


@needs_netns
def test_the_rtc_process_stopped_for_a_second_puts_the_dm_in_its_safe_state_then_the_loop_closes(tmp_path):
    def stop(loop):
        os.kill(loop.pids["rtc"], signal.SIGSTOP)
        time.sleep(1.0)
        os.kill(loop.pids["rtc"], signal.SIGCONT)

    status, output, bag, fault_s = faulted_run(tmp_path, stop)
    assert status == 0, output
    check_dm_held_then_loop_closed(read_events(bag), recorded_commands(bag), fault_s, 1.0, "RTC stopped 1 s")
