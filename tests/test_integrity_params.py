"""Hostile inputs refused before any node starts (issue 14): a reused run folder, a domain id another run
holds, run flags given with --params-file, misspelled parameters and sections, impossible choices.

Everything here runs in seconds: refusals come before any preparation or node start, and the
runs that must start use the stand-in node processes of ``test_recording_faults.fake_nodes``.
"""
import subprocess
import sys
import time

import pytest
import yaml
from test_recording_faults import fake_nodes  # noqa: F401  (a fixture)

from eclips_bringup import loop
from eclips_bringup.nodes import executable_path
from eclips_bringup.prepare import RUN_FILES, RunSpec, new_run_dir, prepare_run
from eclips_common.isolation import allocate_domain_id

SMALL_ARGS = ["--rate-hz", "100", "--grid-size-px", "64", "--pixels-across", "32", "--series-duration-s", "4",
              "--duration-s", "1"]


# -- item 1: a finished run's files are never touched again ----------------------------------

@pytest.fixture
def finished_run(tmp_path):
    """A run folder as a finished run leaves it (its files' bytes), without spending minutes on one."""
    run_dir = tmp_path / "run"
    (run_dir / "bag").mkdir(parents=True)
    for name in RUN_FILES[:-1]:
        (run_dir / name).write_bytes(f"provenance of the finished run: {name}".encode())
    (run_dir / "bag" / "metadata.yaml").write_text("rosbag2_bagfile_information: {}\n")
    return run_dir, {path: path.read_bytes() for path in run_dir.rglob("*") if path.is_file()}


def test_prepare_run_refuses_a_folder_holding_a_run_and_writes_nothing(finished_run, tmp_path):
    run_dir, before = finished_run
    with pytest.raises(ValueError, match=f"run folder {run_dir} holds a run already .*another --run-dir"):
        prepare_run(RunSpec(), run_dir, tmp_path / "bags", tmp_path / "cache")
    assert {path: path.read_bytes() for path in run_dir.rglob("*") if path.is_file()} == before
    assert not (tmp_path / "bags").exists() and not (tmp_path / "cache").exists()


def test_eclips_loop_refuses_an_explicit_run_dir_holding_a_run(finished_run, tmp_path, capsys):
    run_dir, before = finished_run
    started_s = time.monotonic()
    status = loop.main(["--run-dir", str(run_dir), "--bags-dir", str(tmp_path / "bags"),
                        "--cache-dir", str(tmp_path / "cache"), *SMALL_ARGS])
    error = capsys.readouterr().err
    assert status == 2 and f"run folder {run_dir} holds a run already" in error, error
    assert time.monotonic() - started_s < 5.0   # before any preparation
    assert {path: path.read_bytes() for path in run_dir.rglob("*") if path.is_file()} == before


def test_default_run_folders_are_new_for_every_run_and_named_by_what_tells_runs_apart(tmp_path):
    spec = RunSpec(duration_s=3.0, seed=7, num_modes=5, delay_frames=2.0, bag_path="/data/my_series")
    first, second = new_run_dir(spec, tmp_path), new_run_dir(spec, tmp_path)
    assert first != second and first.is_dir() and second.is_dir()
    assert first.name.startswith(spec.name()) and second.name.startswith(spec.name())
    for part in ("my_series", "5modes", "delay2", "3s", "seed7"):
        assert part in spec.name()
    # Every choice that changes the run changes the name.
    for change in (dict(duration_s=4.0), dict(seed=8), dict(num_modes=6), dict(delay_frames=1.5),
                   dict(bag_path="/data/other")):
        assert RunSpec(**{**vars(spec), **change}).name() != spec.name(), change


# -- item 2: an explicit domain id is locked like an automatic one ---------------------------

@pytest.fixture
def domain_held_by_another_run():
    """A domain id locked by another live process, as a running eclips_loop holds its own."""
    holder = subprocess.Popen([sys.executable, "-c", "import sys, time\n"
                               "from eclips_common.isolation import allocate_domain_id\n"
                               "print(allocate_domain_id(), flush=True)\nsys.stdin.read()"],
                              stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        yield int(holder.stdout.readline())
    finally:
        holder.kill()
        holder.wait()


def test_an_explicit_domain_id_another_run_holds_is_refused(domain_held_by_another_run, fake_nodes, capfd):
    params, starts = fake_nodes
    domain_id = domain_held_by_another_run
    status = loop.main(["--params-file", str(params), "--domain-id", str(domain_id)])
    error = capfd.readouterr().err
    assert status == 2, error
    assert f"ROS domain id {domain_id} is in use by another run" in error and "--domain-id" in error
    assert not starts.exists()   # no node started


def test_an_explicit_domain_id_is_refused_before_a_run_is_prepared(domain_held_by_another_run, tmp_path, capsys):
    status = loop.main(["--domain-id", str(domain_held_by_another_run), "--run-dir", str(tmp_path / "run"),
                        *SMALL_ARGS])
    assert status == 2 and "is in use by another run" in capsys.readouterr().err
    assert not (tmp_path / "run").exists()


def test_a_domain_id_the_caller_holds_is_handed_to_the_run_it_starts():
    """A test (or script) locks an id, then starts ``eclips_loop --domain-id`` on it: that is the run's own."""
    domain_id = allocate_domain_id()
    script = ("import sys\nfrom eclips_common.isolation import DomainInUse, lock_domain_id\n"
              f"try:\n    lock_domain_id({domain_id})\nexcept DomainInUse as exc:\n    sys.exit(str(exc))\n")
    result = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True)
    assert result.returncode == 0, result.stderr


# -- item 3: --params-file runs the file as it is ----------------------------------------------

def test_params_file_starts_the_recorder_when_the_file_says_recorded(fake_nodes):
    params, starts = fake_nodes
    assert loop.main(["--params-file", str(params), "--wall-time-s", "2"]) == 0
    assert "recorder" in [line.split()[1] for line in starts.read_text().splitlines()]


@pytest.mark.parametrize("flag", ["--no-record", "--record", "--duration-s=3", "--run-dir"])
def test_run_flags_with_params_file_are_refused_not_ignored(fake_nodes, flag, capsys):
    params, starts = fake_nodes
    argv = ["--params-file", str(params), *flag.split()] + (["somewhere"] if flag == "--run-dir" else [])
    assert loop.main(argv) == 2
    error = capsys.readouterr().err
    assert f"{flag.split('=')[0]} cannot be applied to --params-file {params}" in error, error
    assert "edit the file" in error and not starts.exists()


# -- item 12: unknown names refused with the closest valid one -----------------------------------

def _params(tmp_path, sections):
    path = tmp_path / "params.yaml"
    path.write_text(yaml.safe_dump(sections))
    return str(path)


@pytest.mark.parametrize("sections, expected", [
    ({"rtc": {"ros__parameters": {"integrator_gian": 0.2}}},
     "'rtc' parameter 'integrator_gian' is not a parameter of 'rtc'; did you mean 'integrator_gain'?"),
    ({"rtcc": {"ros__parameters": {"integrator_gain": 0.2}}},
     "section 'rtcc' names no node of the loop; did you mean 'rtc'?"),
    ({"/**": {"ros__parameters": {"rate_hzz": 100.0}}},
     "'/**' parameter 'rate_hzz' is not a parameter of any node; did you mean 'rate_hz'?"),
    ({"eclips_loop": {"ros__parameters": {"deploymnet": "processes"}}},
     "did you mean 'deployment'?"),
    ({"wfs": {"ros__parameters": {"integrator_gain": 0.2}}},
     "'wfs' parameter 'integrator_gain' is not a parameter of 'wfs'"),
    # The WFS would draw 3 e- of read noise while the RTC expects the default 1 e-.
    ({"wfs": {"ros__parameters": {"read_noise_e": 3.0}}},
     "parameter 'read_noise_e' must be the same for every node that reads it (set it in '/**'), but they would "
     "read: rtc 1.0, wfs 3.0"),
    ({"/**": {"ros__parameters": {"rate_hz": 100.0}}, "dm": {"ros__parameters": {"rate_hz": 1000.0}}},
     "parameter 'rate_hz' must be the same for every node that reads it"),
])
def test_unknown_sections_and_parameters_are_refused_before_any_node_starts(tmp_path, sections, expected,
                                                                             fake_nodes, capfd):
    _, starts = fake_nodes
    status = loop.run_loop(_params(tmp_path, sections), wall_time_s=5.0, domain_id=allocate_domain_id())
    error = capfd.readouterr().err
    assert status == 2 and expected in error, error
    assert not starts.exists()


def test_every_parameter_of_the_shipped_file_is_known():
    from eclips_bringup.nodes import default_params_file
    loop.deployment_of(default_params_file())


def test_a_node_started_directly_refuses_a_misspelled_parameter_of_its_section(tmp_path):
    params = _params(tmp_path, {"dm": {"ros__parameters": {"stroke_mm": 1e-6}}})
    result = subprocess.run([executable_path("eclips_dm", "dm_node"), "--ros-args", "--params-file", params],
                            capture_output=True, text=True, timeout=60)
    assert result.returncode == 2, result.stderr
    assert "dm: parameter 'stroke_mm' is not a parameter of dm" in result.stderr
    assert "did you mean 'stroke_m'?" in result.stderr


def test_pixels_across_not_among_its_choices_is_refused_by_name(tmp_path):
    params = _params(tmp_path, {"/**": {"ros__parameters": {"pixels_across": 48}}})
    result = subprocess.run([executable_path("eclips_rtc", "rtc_node"), "--ros-args", "--params-file", params],
                            capture_output=True, text=True, timeout=60)
    assert result.returncode == 2, result.stderr
    assert "parameter 'pixels_across' is 48, must be one of 8, 16, 32, 64, 128" in result.stderr


def test_a_synthesis_dtype_not_among_its_choices_is_refused_by_name(tmp_path):
    params = _params(tmp_path, {"telescope": {"ros__parameters": {"synthesis_dtype": "float16"}}})
    result = subprocess.run([executable_path("eclips_disturbance", "telescope_node"), "--ros-args",
                             "--params-file", params], capture_output=True, text=True, timeout=60)
    assert result.returncode == 2, result.stderr
    assert "parameter 'synthesis_dtype' is 'float16', must be one of float32, float64" in result.stderr
