"""Same nodes, same topics, same results: a lockstep run records the same bytes in every deployment."""
import subprocess
import sys

import pytest
from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_typestore

from eclips_bringup.nodes import LOOP_NODES, GroupSpec, deployment_specs
from eclips_common.isolation import allocate_domain_id
from eclips_common.qos import TOPIC_COMMAND, TOPIC_RECORD_DM_SURFACE, TOPIC_RECORD_OPD, TOPIC_RECORD_WFS_IMAGE

# Small enough for a test, large enough to cover the delay, decimation and noise.
SMALL = ["--rate-hz", "200", "--grid-size-px", "64", "--pixels-across", "32", "--series-duration-s", "4",
         "--duration-s", "0.6", "--record-decimation", "7", "--timing", "lockstep"]
DEPLOYMENTS = ("composed", "processes", "telescope,wfs,dm|rtc")
# Status and events carry wall-clock times and CPU timings: everything else is simulated.
COMPARED = (TOPIC_COMMAND, TOPIC_RECORD_OPD, TOPIC_RECORD_WFS_IMAGE, TOPIC_RECORD_DM_SURFACE)


def recorded_bytes(bag) -> dict:
    with AnyReader([bag], default_typestore=get_typestore(Stores.ROS2_JAZZY)) as reader:
        connections = [c for c in reader.connections if c.topic in COMPARED]
        messages = {topic: [] for topic in COMPARED}
        for connection, _, data in reader.messages(connections=connections):
            messages[connection.topic].append(bytes(data))
    return messages


@pytest.fixture(scope="module")
def bags(tmp_path_factory):
    root = tmp_path_factory.mktemp("deployments")
    found = {}
    for deployment in DEPLOYMENTS:
        run_dir = root / deployment.replace("|", "_").replace(",", "-")
        result = subprocess.run([sys.executable, "-m", "eclips_bringup.loop", *SMALL, "--deployment", deployment,
                                 "--run-dir", str(run_dir), "--bags-dir", str(root / "bags"),
                                 "--cache-dir", str(root / "cache"), "--domain-id", str(allocate_domain_id())],
                                capture_output=True, text=True, timeout=300)
        assert result.returncode == 0, result.stdout + result.stderr
        found[deployment] = recorded_bytes(run_dir / "bag")
    return found


def test_every_deployment_records_the_same_bytes(bags):
    reference = bags["processes"]
    assert len(reference[TOPIC_COMMAND]) == 120
    assert len(reference[TOPIC_RECORD_OPD]) == len(range(0, 120, 7))
    for deployment in DEPLOYMENTS:
        for topic in COMPARED:
            assert bags[deployment][topic] == reference[topic], f"{deployment}: {topic} differs"


def test_deployments_place_each_loop_node_once():
    names = sorted(spec.name for spec in LOOP_NODES)
    for deployment, groups in (("composed", ()), ("processes", ()), ("groups", ["rtc", "telescope, wfs,dm"])):
        specs = deployment_specs(deployment, groups, record=True)
        assert specs[0].name == "recorder"
        assert sorted(n for spec in specs[1:] for n in spec.nodes) == names
    [composed] = deployment_specs("composed")
    assert isinstance(composed, GroupSpec) and composed.name == "dm+rtc+wfs+telescope"
    assert "--nodes" in composed.command("p.yaml") and "__node:=" not in " ".join(composed.command("p.yaml"))


@pytest.mark.parametrize("deployment, groups, problem", [
    ("together", (), "must be one of composed, processes, groups"),
    ("groups", ["telescope,wfs", "rtc"], "must hold each loop node once"),
    ("groups", ["telescope,wfs,dm", "rtc,dm"], "must hold each loop node once"),
    ("groups", ["telescope,wfs,dm", "rtcc"], r"unknown node\(s\) \['rtcc'\]"),
])
def test_impossible_deployments_are_refused_by_name(deployment, groups, problem):
    with pytest.raises(ValueError, match=problem):
        deployment_specs(deployment, groups)
