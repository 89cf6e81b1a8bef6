"""Learned controllers in the running loop (issue 17): real ROS runs of the RTC with ``controller`` set.

Sample B regenerated on a 64 px pupil with a 32 px WFS, 100 Hz, M_V 0 (as ``test_closed_loop``,
to keep the suite fast). The runs (the first three shared through module fixtures):

- lockstep, fixed integrator, 20 s: the reference;
- lockstep, ``learned_predictor``, 20 s: swaps, the recorded pseudo-open-loop telemetry recomputed
  from the recorded estimates and commands, and a lower residual than the reference;
- lockstep, a fit that can never pass (``predictor_order`` 200 on a 2 s = 200 frame window: the
  predictor needs ``order + len(plant) - 1 + 4 * order`` frames), 8 s: refused every time, nothing
  swapped, the residual bit for bit the reference's;
- real time, each learned controller fitted every second, 12 s at M_V 5: the fits run in a worker process;
- lockstep, a learned predictor and an LQG fitted once and frozen, 31 s: their residual per mode
  against the sampled-loop model.

The refusals of impossible settings at start-up start the RTC node alone (seconds), as
``test_integrity_params`` does.
"""
import re
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml
from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_typestore

from eclips_analysis.loop_events import EventKind
from eclips_analysis.runs import load_run
from eclips_bringup.nodes import executable_path
from eclips_bringup.prepare import RunSpec, prepare_run
from eclips_common.isolation import allocate_domain_id
from eclips_common.qos import TOPIC_COMMAND
from eclips_rtc.transfer import LoopModel

RATE_HZ = 100.0
SMALL = dict(sample="B", magnitude_v=0.0, rate_hz=RATE_HZ, controller="integrator", grid_size_px=64,
             pixels_across=32, series_duration_s=20.0)
LOCKSTEP_S = 20.0
REFUSED_S = 8.0
REALTIME_S = 12.0
# The real-time runs' star: a bright star's learned controllers are tuned to the 1.5-frame delay and
# diverge when a loaded machine applies commands late (docs/closed_loop.md); at M_V 5 they are not.
REALTIME_MAGNITUDE_V = 5.0
# predictor_order 200 on a 200-frame window: fit_pol_predictor needs 200 + 4 - 1 + 4 * 200 frames.
NEVER_FITS = {"controller": "learned_predictor", "predictor_order": 200, "learning_window_s": 2.0,
              "learning_min_window_s": 2.0}
NODES = ("dm", "recorder", "rtc", "telescope", "wfs")
SWAPPED = re.compile(r"rtc: learned_predictor fit (\d+) on (\d+) frames swapped in at WFS frame (\d+)$")


# -- helpers ------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def root(tmp_path_factory):
    return tmp_path_factory.mktemp("learned")


def _prepare(root, name, rtc=None, **spec):
    """A prepared run folder's parameter file, its RTC section updated with ``rtc``."""
    params_file = prepare_run(RunSpec(**{**SMALL, **spec}), root / name, bags_dir=root / "bags",
                              cache_dir=root / "cache")
    if rtc:
        params = yaml.safe_load(params_file.read_text())
        params["rtc"]["ros__parameters"].update(rtc)
        params_file.write_text(yaml.safe_dump(params, sort_keys=False))
    return params_file


def _run(params_file, timeout_s, watch=None):
    """``eclips_loop --params-file``: the completed process (its output kept).

    ``watch(pid)``, if given, is called every 0.2 s while the loop runs.
    """
    out, err = params_file.parent / "loop.out", params_file.parent / "loop.err"
    with open(out, "w") as stdout, open(err, "w") as stderr:
        process = subprocess.Popen([sys.executable, "-m", "eclips_bringup.loop", "--params-file", str(params_file),
                                    "--domain-id", str(allocate_domain_id())], stdout=stdout, stderr=stderr,
                                   text=True)
        deadline_s = time.monotonic() + timeout_s
        try:
            while process.poll() is None:
                assert time.monotonic() < deadline_s, f"the loop ran past {timeout_s} s"
                if watch is not None:
                    watch(process.pid)
                time.sleep(0.2)
        finally:
            if process.poll() is None:
                process.kill()
                process.wait()
    result = subprocess.CompletedProcess(process.args, process.returncode, out.read_text(), err.read_text())
    print(f"\n{params_file.parent.name}: exit status {result.returncode}\n{result.stdout[-1500:]}")
    return result


def _descendants(pid: int) -> dict[int, str]:
    """Every live process under ``pid``: its command line."""
    children = {}
    for entry in Path("/proc").iterdir():
        try:
            stat = (entry / "stat").read_text()
            cmdline = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
        except (OSError, ValueError):
            continue
        if entry.name.isdigit():
            # pid (comm) state ppid ...: comm may hold spaces, the fields after its ')' do not.
            children.setdefault(int(stat.rsplit(")", 1)[1].split()[1]), []).append((int(entry.name), cmdline))
    found, todo = {}, [pid]
    while todo:
        for child, cmdline in children.get(todo.pop(), []):
            found[child] = cmdline
            todo.append(child)
    return found


def _summary(stdout: str) -> dict:
    """The loop's closing table: ``{node: {column: value}}``."""
    lines = stdout.splitlines()
    header = next(line.split() for line in lines if line.startswith("node "))
    return {fields[0]: dict(zip(header, fields)) for fields in map(str.split, lines)
            if fields and fields[0] in NODES}


def _commands(bag) -> list:
    """Every DmCommand of the bag, in the order the RTC sent them (its command counter)."""
    with AnyReader([bag], default_typestore=get_typestore(Stores.ROS2_JAZZY)) as reader:
        connections = [c for c in reader.connections if c.topic == TOPIC_COMMAND]
        messages = [reader.deserialize(data, c.msgtype) for c, _, data in reader.messages(connections=connections)]
    return sorted(messages, key=lambda msg: msg.frame_index)


def _controller_updates(run) -> list[str]:
    return [e.message for e in run.events if e.kind == EventKind.CONTROLLER_UPDATE]


def _mean_square_residual_m2(run, num_modes: int, second_half_from: int) -> float:
    residual = run.records["residual"]
    keep = residual.frame_index >= second_half_from
    return float(np.mean(residual.coefficients_m[keep, :num_modes] ** 2, axis=0).sum())


def _finished(result) -> dict:
    """The run ended cleanly, every node stopped after answering its frames; its summary."""
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    rows = _summary(result.stdout)
    assert sorted(rows) == sorted(NODES), result.stdout
    assert all(row["state"] == "stopped" for row in rows.values()), result.stdout
    return rows


# -- the runs -------------------------------------------------------------------------------------

def _lockstep_run(root, name, **spec):
    """A finished lockstep run of LOCKSTEP_S whose RTC processed every frame: its parameter file and bag."""
    params_file = _prepare(root, name, duration_s=LOCKSTEP_S, **spec)
    result = _run(params_file, timeout_s=300)
    rows = _finished(result)
    assert int(rows["rtc"]["processed"]) == int(LOCKSTEP_S * RATE_HZ), result.stdout
    return params_file, load_run(params_file.parent / "bag")


@pytest.fixture(scope="module")
def fixed_run(root):
    return _lockstep_run(root, "fixed")


@pytest.fixture(scope="module")
def learned_run(root):
    return _lockstep_run(root, "learned", learning="learned_predictor")


@pytest.fixture(scope="module")
def refused_run(root):
    params_file = _prepare(root, "never_fits", duration_s=REFUSED_S, learning="learned_predictor", rtc=NEVER_FITS)
    result = _run(params_file, timeout_s=300)
    return params_file, result


# -- 1. lockstep learned_predictor --------------------------------------------------------------------

def test_lockstep_learned_predictor_swaps_at_every_update_period(learned_run):
    params_file, run = learned_run
    rtc = yaml.safe_load(params_file.read_text())["rtc"]["ros__parameters"]
    assert rtc["controller"] == "learned_predictor"
    updates = _controller_updates(run)
    print("\n" + "\n".join(updates))
    swaps = [SWAPPED.search(message) for message in updates]
    assert swaps and all(swaps), updates
    # Lockstep fits in the RTC's thread at the frame they are due: the first once the telemetry
    # holds learning_min_window_s, then every learning_update_period_s; the window caps the rows.
    period = int(round(rtc["learning_update_period_s"] * RATE_HZ))
    first = int(round(rtc["learning_min_window_s"] * RATE_HZ))
    window = int(round(rtc["learning_window_s"] * RATE_HZ))
    expected = list(range(first, int(LOCKSTEP_S * RATE_HZ), period))
    assert [int(s.group(3)) for s in swaps] == expected, updates
    assert [int(s.group(1)) for s in swaps] == list(range(1, len(expected) + 1))
    assert [int(s.group(2)) for s in swaps] == [min(frame, window) for frame in expected]


def test_recorded_pseudo_open_loop_is_the_estimate_plus_the_plant_on_the_recorded_commands(learned_run):
    params_file, run = learned_run
    params = yaml.safe_load(params_file.read_text())["/**"]["ros__parameters"]
    num_modes = params["num_modes"]
    plant = LoopModel(params["rate_hz"], params["delay_frames"]).discrete_plant()
    np.testing.assert_array_equal(plant, [0.0, 0.0, 0.5, 0.5])   # 1.5 frames, exposure-averaged
    commands = _commands(params_file.parent / "bag")
    frames = int(LOCKSTEP_S * RATE_HZ)
    # Lockstep: one loop command per WFS frame, none in a safe state, in frame order.
    assert [c.frame_index for c in commands] == list(range(frames))
    assert [c.answers_frame_index for c in commands] == list(range(frames))
    assert not any(c.safe_state for c in commands)
    values = np.array([c.values_m for c in commands])
    estimate = np.array([c.estimate_m for c in commands])[:, :num_modes]
    recorded = np.array([c.pseudo_open_loop_m for c in commands])
    assert values.shape == recorded.shape == (frames, num_modes)

    def pol(plant_taps):
        # POL_k = M_k + sum_{j>=1} p_j C_{k-j}, no command before the first frame.
        past = np.zeros_like(values)
        for j, p_j in enumerate(plant_taps):
            if j and p_j:
                past[j:] += p_j * values[:-j]
        return estimate + past

    expected = pol(plant)
    error_m = np.abs(recorded - expected).max()
    # The check tells a frame apart: the same commands one frame earlier miss by far more.
    shifted_m = np.abs(recorded - pol(np.concatenate([plant[1:], [0.0]]))).max()
    print(f"\nPOL: max |recorded - recomputed| {error_m:.2e} m; one frame off: {shifted_m:.2e} m; "
          f"rms POL {np.sqrt(np.mean(recorded ** 2)):.2e} m")
    assert error_m <= 1e-15
    assert shifted_m > 1e3 * max(error_m, 1e-17)
    # load_run reads the same series, by the WFS frame each command answers.
    np.testing.assert_array_equal(run.records["pseudo_open_loop"].frame_index, np.arange(frames))
    np.testing.assert_array_equal(run.records["pseudo_open_loop"].coefficients_m, recorded)
    np.testing.assert_array_equal(run.records["reconstructed"].coefficients_m[:, :num_modes], estimate)


def test_learned_predictor_leaves_less_residual_than_the_fixed_integrator(learned_run, fixed_run):
    (params_file, learned), (_, fixed) = learned_run, fixed_run
    num_modes = yaml.safe_load(params_file.read_text())["/**"]["ros__parameters"]["num_modes"]
    half = int(LOCKSTEP_S * RATE_HZ) // 2
    learned_m2 = _mean_square_residual_m2(learned, num_modes, half)
    fixed_m2 = _mean_square_residual_m2(fixed, num_modes, half)
    print(f"\nresidual of the {num_modes} controlled modes over the second half (frames {half}..): "
          f"fixed integrator {np.sqrt(fixed_m2) * 1e12:.3f} pm rms, learned_predictor "
          f"{np.sqrt(learned_m2) * 1e12:.3f} pm rms (variance ratio {learned_m2 / fixed_m2:.3f})")
    assert learned_m2 < fixed_m2
    assert not _controller_updates(fixed)


# -- 2. a fit that is always refused --------------------------------------------------------------------

def test_a_fit_always_refused_leaves_the_fixed_loop_bit_for_bit(refused_run, fixed_run):
    (params_file, result), (fixed_params, fixed) = refused_run, fixed_run
    rows = _finished(result)
    assert int(rows["rtc"]["processed"]) == int(REFUSED_S * RATE_HZ), result.stdout
    run = load_run(params_file.parent / "bag")
    updates = _controller_updates(run)
    print("\n" + "\n".join(updates))
    # A fit due every 2 s from 2 s on; the one due at the last frame is never taken.
    assert len(updates) == int(REFUSED_S / NEVER_FITS["learning_window_s"]) - 1, updates
    for message in updates:
        assert "refused: ValueError: 200 frames of telemetry for a predictor of order 200: at least 1003 needed; " \
               "the controllers in use stay" in message, message
    assert "swapped in" not in result.stdout + result.stderr
    assert "refused" in result.stdout + result.stderr   # the RTC's warnings
    # Same seed, same series, nothing swapped: the residual is the fixed integrator's, bit for bit.
    frames = int(REFUSED_S * RATE_HZ)
    residual, reference = run.records["residual"], fixed.records["residual"]
    np.testing.assert_array_equal(residual.frame_index, np.arange(frames))
    np.testing.assert_array_equal(residual.coefficients_m, reference.coefficients_m[:frames])
    assert [c.values_m.tolist() for c in _commands(params_file.parent / "bag")] == \
        [c.values_m.tolist() for c in _commands(fixed_params.parent / "bag")[:frames]]


# -- 3. impossible settings refused at start-up ------------------------------------------------------

@pytest.mark.parametrize("change, expected", [
    ({"learning_min_window_s": 5.0, "learning_window_s": 4.0},
     "[FATAL] rtc: parameter 'learning_min_window_s' is 5.0 s, more than learning_window_s (4.0 s)"),
    ({"controller": "bogus"},
     "[FATAL] rtc: parameter 'controller' is 'bogus', must be one of fixed, learned_predictor, lqg, "
     "adaptive_integrator"),
], ids=["min_window_over_window", "bogus_controller"])
def test_the_rtc_refuses_impossible_learning_settings_at_start(root, tmp_path, change, expected):
    params_file = root / "settings" / "params.yaml"
    if not params_file.exists():
        _prepare(root, "settings", duration_s=1.0, learning="learned_predictor", record=False)
    params = yaml.safe_load(params_file.read_text())
    params["rtc"]["ros__parameters"].update(change)
    bad = tmp_path / "params.yaml"
    bad.write_text(yaml.safe_dump(params))
    result = subprocess.run([executable_path("eclips_rtc", "rtc_node"), "--ros-args", "--params-file", str(bad)],
                            capture_output=True, text=True, timeout=60)
    assert result.returncode == 2, result.stdout + result.stderr
    assert expected in result.stderr, result.stderr


# -- 4. real time ------------------------------------------------------------------------------------

@pytest.mark.parametrize("kind", ["learned_predictor", "lqg", "adaptive_integrator"])
def test_realtime_learned_controller_fits_in_the_worker_and_swaps(root, kind):
    """Fits every second, the first once 2 s of telemetry is there (the LQG identifies its models on
    80 % of the window and needs 128 frames): a WFS outage (the machine is shared) resets the
    telemetry, so a short first window leaves time for a swap in 12 s whatever happens. The RTC here
    declares the WFS stream stopped after 20 frames of silence, not 3: with the LQG's fits (seconds
    each) in the worker beside the loop, the 3-frame watchdog tripped every 1-3 s on this 2-core
    machine, and every outage drops the fit in progress (twice in three runs no fit survived 24 s)."""
    # An LQG fit takes seconds in the worker (up to 10 s on 250 frames, measured), the others milliseconds.
    duration_s = 2 * REALTIME_S if kind == "lqg" else REALTIME_S
    params_file = _prepare(root, f"realtime_{kind}", duration_s=duration_s, timing="realtime", learning=kind,
                           magnitude_v=REALTIME_MAGNITUDE_V,
                           rtc={"learning_update_period_s": 1.0, "learning_min_window_s": 2.0,
                                "wfs_timeout_frames": 20})
    workers = {}

    def watch(pid):
        workers.update({child: cmdline for child, cmdline in _descendants(pid).items() if "spawn_main" in cmdline})

    result = _run(params_file, timeout_s=300, watch=watch)
    frames = int(duration_s * RATE_HZ)
    rows = _finished(result)
    # Loose: the machine is shared and noisy; frames may be late, lost or skipped.
    assert int(rows["rtc"]["processed"]) >= frames // 2, result.stdout
    assert int(rows["telescope"]["processed"]) >= frames // 2, result.stdout
    run = load_run(params_file.parent / "bag")
    updates = _controller_updates(run)
    outages = [c.answers_frame_index for c in _commands(params_file.parent / "bag") if c.safe_state]
    print("\n" + "\n".join(updates) + f"\nsafe-state commands answering WFS frames {outages}"
          f"\nworker processes seen: {workers}")
    swapped = re.compile(rf"rtc: {kind} fit (\d+) on (\d+) frames swapped in at WFS frame (\d+)$")
    swaps = [m for m in map(swapped.search, updates) if m]
    assert swaps, updates
    assert all(swapped.search(m) or "refused" in m for m in updates), updates
    # In real time the fits run in a worker process the RTC's learner spawned (multiprocessing "spawn"):
    # the loop's only child process that runs multiprocessing's spawn_main.
    assert len(workers) == 1, workers


# -- 5. a frozen learned controller against the analytic model ---------------------------------------

FROZEN = {"learning_update_period_s": 10.0, "learning_window_s": 10.0, "learning_min_window_s": 10.0,
          "learning_max_fits": 1}
FIT_FRAMES = int(FROZEN["learning_window_s"] * RATE_HZ)
# One fit on the first 10 s, swapped in at frame 1000; 1 s to settle, then one full period of the
# 20 s replayed series (the model's PSDs are its periodogram: exact over a whole period).
FROZEN_S = FROZEN["learning_window_s"] + 1.0 + SMALL["series_duration_s"]


@pytest.mark.parametrize("kind", ["learned_predictor", "lqg"])
def test_a_frozen_learned_controller_matches_the_sampled_loop_model_per_mode(root, kind):
    """Emulated residual of each controlled mode within 15 % of the analytic model for the learned coefficients.

    The coefficients are fitted again here from the recorded telemetry of the fit's window
    (the same function on the same numbers as the RTC), then fed to the sampled-loop model of
    ``eclips_analysis.emulator_model`` with the run's basis, calibration and noise.
    """
    from eclips_analysis.emulator_model import predict_run
    from eclips_disturbance.pca import PcaBasis
    from eclips_rtc.learning import LearningConfig, learn_controller
    from eclips_rtc.rtc import ControllerSet
    from eclips_wfs.calibration import Calibration

    params_file = _prepare(root, f"frozen_{kind}", duration_s=FROZEN_S, learning=kind, rtc=FROZEN)
    _finished(_run(params_file, timeout_s=600))
    run = load_run(params_file.parent / "bag")
    updates = _controller_updates(run)
    assert len(updates) == 1 and f"swapped in at WFS frame {FIT_FRAMES}" in updates[0], updates
    params = yaml.safe_load(params_file.read_text())
    rtc = params["rtc"]["ros__parameters"]
    pol = run.records["pseudo_open_loop"]
    assert pol.frame_index[:FIT_FRAMES].tolist() == list(range(FIT_FRAMES))
    loop = LoopModel(RATE_HZ, params["/**"]["ros__parameters"]["delay_frames"])
    config = LearningConfig(kind, FIT_FRAMES, rtc["predictor_order"], None, rtc["lqg_max_lines"])
    shared = params["/**"]["ros__parameters"]
    if rtc["controller_file"]:
        fixed = ControllerSet.load(rtc["controller_file"]).bank(loop)
    else:
        fixed = ControllerSet.integrators([rtc["integrator_gain"]] * shared["num_modes"], "", RATE_HZ,
                                           loop.delay_frames).bank(loop)
    a, b = learn_controller(config, pol.coefficients_m[:FIT_FRAMES], loop, fixed=(fixed.a, fixed.b))
    basis = PcaBasis.load(params["/**"]["ros__parameters"]["basis_file"])
    calibration = Calibration.load(rtc["calibration_file"])
    controllers = ControllerSet("predictive", a, b, basis.basis_id, RATE_HZ, loop.delay_frames)
    predicted = predict_run(basis, calibration, controllers, SMALL["magnitude_v"])[:a.shape[0]]
    residual = run.records["residual"]
    period = int(SMALL["series_duration_s"] * RATE_HZ)
    keep = residual.frame_index >= residual.frame_index[-1] + 1 - period
    assert keep.sum() == period and residual.frame_index[keep][0] >= FIT_FRAMES + RATE_HZ
    measured = residual.coefficients_m[keep, :a.shape[0]].var(axis=0)
    ratio = measured / predicted
    print(f"\n{kind}: measured / predicted per mode {np.round(ratio, 3).tolist()}; "
          f"total {measured.sum() / predicted.sum():.3f}")
    assert np.all(np.abs(ratio - 1.0) < 0.15), ratio
