"""The loop closes end to end: in-process for frame accounting, as processes for start/stop."""
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from eclips_bringup.composition import compose
from eclips_bringup.prepare import RunSpec, prepare_run
from eclips_bringup.supervisor import Supervisor
from eclips_common.isolation import allocate_domain_id, node_pids
from loop_probe import LoopProbe, recorded

N_FRAMES = 60
SMALL = dict(rate_hz=100.0, grid_size_px=64, pixels_across=32, series_duration_s=4.0, record=False)


@pytest.fixture(scope="module")
def small_run(tmp_path_factory):
    root = tmp_path_factory.mktemp("loop")
    spec = RunSpec(duration_s=N_FRAMES / SMALL["rate_hz"], **SMALL)
    return root, prepare_run(spec, root / "run", bags_dir=root / "bags", cache_dir=root / "cache")


@pytest.mark.parametrize("timing", ["realtime", "lockstep"])
def test_closed_loop_delivers_every_frame_in_order(ros_context, spin_until, small_run, timing):
    probe = LoopProbe(ros_context)
    nodes = compose(ros_context, str(small_run[1]),
                    recorded({name: {"timing": timing} for name in ("telescope", "wfs", "rtc", "dm")}))
    # The probe hears a command as the DM does: wait for the DM to have taken the last one too.
    assert spin_until([probe] + nodes, lambda: len(probe.answered) >= N_FRAMES and
                      all(node.frames_processed >= N_FRAMES for node in nodes), timeout_s=60)
    assert probe.answered[:N_FRAMES] == list(range(N_FRAMES)), probe.answered
    for node in nodes:
        assert (node.frames_rejected, node.frames_lost) == (0, 0), node.get_name()
        assert node.frames_processed == N_FRAMES, node.get_name()


def test_out_of_range_parameter_is_refused_by_name():
    wfs = Path(subprocess.check_output([sys.executable, "-c",
               "from eclips_bringup.nodes import executable_path as p; print(p('eclips_wfs', 'wfs_node'))"],
               text=True).strip())
    result = subprocess.run([wfs, "--ros-args", "-p", "magnitude_v:=99.0"],
                            capture_output=True, text=True, timeout=30)
    assert result.returncode == 2
    assert "magnitude_v" in result.stderr


@pytest.mark.parametrize("deployment, processes", [("composed", ["dm+rtc+wfs+telescope"]),
                                                  ("processes", ["dm", "rtc", "wfs", "telescope"])])
@pytest.mark.parametrize("stop", ["finished", "sigint"])
def test_loop_processes_start_and_stop_cleanly(small_run, stop, deployment, processes):
    root, _ = small_run
    domain_id = allocate_domain_id()
    args = [sys.executable, "-m", "eclips_bringup.loop", "--domain-id", str(domain_id),
            "--run-dir", str(root / f"cli_{stop}_{deployment}"), "--bags-dir", str(root / "bags"),
            "--cache-dir", str(root / "cache"), "--no-record", "--deployment", deployment,
            "--duration-s", "2" if stop == "finished" else "600"]
    for name, value in SMALL.items():
        if name != "record":
            args += ["--" + name.replace("_", "-"), str(value)]
    process = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    lines = []
    if stop == "sigint":
        for line in process.stdout:
            lines.append(line)
            if "all 4 nodes running" in line:
                break
        pids = node_pids(domain_id)
        assert sorted(pids) == ["dm", "rtc", "telescope", "wfs"]
        assert len(set(pids.values())) == len(processes)
        process.send_signal(signal.SIGINT)
    output, _ = process.communicate(timeout=120)
    output = "".join(lines) + output
    assert process.returncode == 0, output
    for name in processes:
        assert f"'{name}': 0" in output
    assert node_pids(domain_id) == {}
    dm_line = next(line for line in output.splitlines() if line.startswith("dm "))
    if stop == "finished":
        assert dm_line.split()[2] == "200"
    else:
        # Lockstep, composed: the whole series is one chain of direct calls, run a frame an
        # executor task, so the stop request ends it mid-series (60000 frames).
        assert int(dm_line.split()[2]) < 60000, dm_line


def test_realtime_100hz_for_20s_loses_no_frame_and_reports_late_ones(small_run):
    root, _ = small_run
    domain_id = allocate_domain_id()
    run_dir = root / "realtime"
    args = [sys.executable, "-m", "eclips_bringup.loop", "--domain-id", str(domain_id), "--run-dir", str(run_dir),
            "--bags-dir", str(root / "bags"), "--cache-dir", str(root / "cache"), "--timing", "realtime",
            "--duration-s", "20", "--record"]
    for name, value in SMALL.items():
        if name != "record":
            args += ["--" + name.replace("_", "-"), str(value)]
    result = subprocess.run(args, capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stdout + result.stderr
    # Composed (the default) in real time: the loop's messages go by direct calls (eclips_common.intra).
    assert "delivered in the process, without DDS: /dm/state, /rtc/command, /telescope/opd, /wfs/image" in \
        result.stdout + result.stderr
    rows = {line.split()[0]: line.split() for line in result.stdout.splitlines()
            if line.split() and line.split()[0] in ("telescope", "wfs", "rtc", "dm", "recorder")}
    header = next(line.split() for line in result.stdout.splitlines() if line.startswith("node"))
    table = {name: dict(zip(header, rows[name])) for name in ("telescope", "wfs", "rtc", "dm")}
    for name, row in table.items():
        assert (row["rejected"], row["lost"]) == ("0", "0"), rows[name]
        assert row["late"].isdigit()   # counted and reported, whatever the machine load gives
    assert table["telescope"]["processed"] == table["wfs"]["processed"] == "2000"
    # A frame too old at the RTC is skipped by design (the DM holds), counted late:
    # every frame is either answered or skipped, and every answer reaches the DM.
    rtc = table["rtc"]
    assert int(rtc["processed"]) + int(rtc["skipped"]) == 2000, rows["rtc"]
    assert int(rtc["late"]) >= int(rtc["skipped"]), rows["rtc"]
    assert table["dm"]["processed"] == rtc["processed"], (rows["rtc"], rows["dm"])
    # The recorder counts the frames missing from its record: the RTC's skipped ones, no others.
    recorder = dict(zip(header, rows["recorder"]))
    assert (recorder["rejected"], recorder["lost"]) == ("0", rtc["skipped"]), (rows["recorder"], rows["rtc"])
    assert (run_dir / "bag" / "metadata.yaml").is_file()


def test_two_runs_on_one_machine_do_not_cross_talk(small_run):
    """Each run locks its own ROS domain: run together, each sees only its own frames."""
    root, _ = small_run
    processes = []
    for name in ("first", "second"):
        args = [sys.executable, "-m", "eclips_bringup.loop", "--run-dir", str(root / f"isolation_{name}"),
                "--bags-dir", str(root / "bags"), "--cache-dir", str(root / "cache"), "--no-record",
                "--timing", "realtime", "--duration-s", "4"]
        for key, value in SMALL.items():
            if key != "record":
                args += ["--" + key.replace("_", "-"), str(value)]
        processes.append(subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True))
    try:
        outputs = [p.communicate(timeout=300)[0] for p in processes]
    finally:
        for p in processes:
            p.kill()
    domains = set()
    for process, output in zip(processes, outputs):
        assert process.returncode == 0, output
        domains.add(next(line for line in output.splitlines() if "ROS domain" in line).split("ROS domain ")[1].split()[0])
        header = next(line.split() for line in output.splitlines() if line.startswith("node"))
        rows = {fields[0]: dict(zip(header, fields)) for fields in map(str.split, output.splitlines())
                if fields and fields[0] in ("telescope", "wfs", "rtc", "dm")}
        # Frames of the other run would show up as duplicates (rejected) or extra frames.
        assert all(row["rejected"] == "0" for row in rows.values()), output
        assert (rows["telescope"]["processed"], rows["wfs"]["processed"]) == ("400", "400"), output
        # Two loops on two cores stall each other: the RTC may skip frames too old to
        # correct (counted late), which the DM then never gets.
        assert int(rows["rtc"]["processed"]) + int(rows["rtc"]["late"]) == 400, output
        assert rows["dm"]["processed"] == rows["rtc"]["processed"], output
    assert len(domains) == 2


def test_supervised_nodes_get_one_blas_thread_unless_the_caller_says_otherwise():
    assert Supervisor((), "params.yaml", {"ROS_DOMAIN_ID": "7"}).env == {
        "OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "ROS_DOMAIN_ID": "7"}
    assert Supervisor((), "params.yaml", {"OPENBLAS_NUM_THREADS": "2"}).env["OPENBLAS_NUM_THREADS"] == "2"


def test_the_wfs_takes_the_telescope_s_projection_on_its_own_basis_only_and_rejects_a_non_finite_one(
        ros_context, small_run):
    """The ground truth of a WFS frame: the projection the telescope sent, when it is on the WFS's basis."""
    import numpy as np

    nodes = {node.get_name(): node for node in compose(ros_context, str(small_run[1]))}
    try:
        telescope, wfs = nodes["telescope"], nodes["wfs"]
        coefficients = telescope.coefficients_of(5)
        opd_m = telescope.source.frame_opd_m(6, telescope.exposure_s)   # the map frame 5 publishes
        sent_m = coefficients @ telescope.projection[0] + telescope.projection[1]
        own_m = wfs.basis.project(opd_m, remove_mean=False)
        # Equal to the float32 synthesis's rounding, gamma_(K+2) of the terms (eclips_disturbance.replay);
        # another basis would differ by the coefficients themselves.
        gamma = (len(coefficients) + 2) * np.finfo(np.float32).eps / 2
        np.testing.assert_allclose(sent_m, own_m, rtol=0, atol=gamma * np.abs(own_m).max())
        frame = {"frame_index": 5, "basis_id": telescope.basis_id, "basis_coefficients_m": sent_m + 1e-9}
        # Taken as sent (here deliberately off by 1 nm, to tell it from the WFS's own).
        np.testing.assert_array_equal(wfs._disturbance_on_basis(frame, opd_m), sent_m + 1e-9)
        for foreign in ({"basis_id": "another_basis"}, {"basis_coefficients_m": sent_m[:-1]},
                        {"basis_coefficients_m": np.zeros(0)}):
            np.testing.assert_array_equal(wfs._disturbance_on_basis({**frame, **foreign}, opd_m), own_m)
        rejected = wfs.frames_rejected
        bad = sent_m.copy()
        bad[2] = np.nan
        assert wfs._disturbance_on_basis({**frame, "basis_coefficients_m": bad}, opd_m) is None
        assert wfs.frames_rejected == rejected + 1
        assert "basis_coefficients_m" in wfs.last_message and "NaN" in wfs.last_message
    finally:
        for node in nodes.values():
            node.destroy_node()
