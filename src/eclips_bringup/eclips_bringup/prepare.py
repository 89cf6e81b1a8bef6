"""Everything a closed-loop run needs before its nodes start, from a few choices.

A :class:`RunSpec` names the sample, star magnitude, loop rate, controller and WFS
sampling. :func:`prepare_run` makes sure the inputs exist (the sample's bag and
PCA basis, the WFS calibration, cached by content), optimises the controllers
with the analytic model fed with the same inputs (eclips_analysis.emulator_model),
and writes into the run folder the ROS 2 parameter file of every node
(``params.yaml``), the controllers (``controllers.npz``) and the model's
prediction for the run (``prediction.json``).

A run folder is written once: :func:`prepare_run` refuses a folder that holds a
run already (its files are the provenance of a finished run), before writing
anything; :func:`new_run_dir` gives each run a folder of its own.
"""
from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from datetime import datetime, timezone
from pathlib import Path

import yaml

from eclips_analysis.emulator_model import PREDICTION_KEY, design_loop, predict_run
from eclips_common import table1
from eclips_common.param_file import ParameterFile, read_parameter_file
from eclips_common.params import TIMINGS
from eclips_common.isolation import DDS_TRANSPORTS
from eclips_common.realtime import loop_priorities
from eclips_disturbance import bags
from eclips_disturbance.cli import write_sample_bag
from eclips_rtc.learning import LEARNED_KINDS
from eclips_rtc.transfer import LoopModel
from eclips_wfs.calibrate import calibrate_basis
from eclips_wfs.calibration import Calibration
from eclips_wfs.noise import NOISE_MODELS

from .hosts import HOST_BACKENDS, parse_hosts, process_hosts, split_hosts
from .nodes import DEPLOYMENTS, default_params_file, deployment_specs



@dataclass(frozen=True)
class RunSpec:
    """The choices that define one closed-loop run (defaults: the README's main job).

    ``bag_path`` replays a bag of one's own (with its basis) instead of the sample;
    ``time_log_dir`` makes every node write its per-frame event times there;
    ``realtime_priority`` > 0 runs the nodes under SCHED_FIFO from that base
    priority (`eclips_common.realtime.loop_priorities`); ``deployment`` is
    ``composed``, ``processes`` or the groups of a grouped deployment separated
    by ``|`` (e.g. ``telescope,wfs,dm|rtc``; `eclips_bringup.nodes`); ``noise_model``
    is the WFS noise the controllers are optimised for (`eclips_wfs.noise.NOISE_MODELS`:
    the emulated WFS is always the calibrated ZWFS, and the prediction uses its noise);
    ``hosts`` places processes on hosts, ``HOST=NODE,NODE`` entries separated by ``;``
    (e.g. ``bench=telescope,dm;camera=wfs;rtc_box=rtc``), which ``host_backend``
    (`eclips_bringup.hosts.HOST_BACKENDS`) makes: ``local`` (this machine) or
    ``netns`` (a network namespace each); ``dds_transport`` is ``shm`` or ``udp``
    (`eclips_common.isolation.DDS_TRANSPORTS`: ``udp`` for a run whose nodes will be killed);
    ``learning`` (`eclips_rtc.learning.LEARNED_KINDS`, '' for none) makes the RTC learn that
    controller from its telemetry, starting from ``controller``'s (the prediction is for those).
    """

    sample: str = "B"
    magnitude_v: float = table1.MAGNITUDE_V
    rate_hz: float = table1.RATE_HZ
    controller: str = "integrator"
    pixels_across: int = table1.PIXELS_ACROSS
    num_modes: int = 10
    delay_frames: float = table1.DELAY_FRAMES
    duration_s: float = 5.0
    timing: str = "lockstep"
    seed: int = 1
    record_decimation: int = 10
    deployment: str = "composed"
    series_duration_s: float = 20.0
    grid_size_px: int = 128
    record: bool = True
    bag_path: str = ""
    time_log_dir: str = ""
    realtime_priority: int = 0
    noise_model: str = "zwfs"
    hosts: str = ""
    host_backend: str = "local"
    dds_transport: str = "shm"
    learning: str = ""

    def __post_init__(self):
        if self.learning and self.learning not in LEARNED_KINDS:
            raise ValueError(f"learning must be '' or one of {LEARNED_KINDS}, got {self.learning!r}")
        if self.noise_model not in NOISE_MODELS:
            raise ValueError(f"noise_model must be one of {NOISE_MODELS}, got {self.noise_model!r}")
        if self.timing not in TIMINGS:
            raise ValueError(f"timing must be one of {TIMINGS}, got {self.timing!r}")
        if not self.duration_s > 0:
            raise ValueError(f"duration_s must be > 0, got {self.duration_s}")
        loop_priorities(self.realtime_priority)
        if self.dds_transport not in DDS_TRANSPORTS:
            raise ValueError(f"dds_transport must be one of {DDS_TRANSPORTS}, got {self.dds_transport!r}")
        if self.host_backend not in HOST_BACKENDS:
            raise ValueError(f"host_backend must be one of {HOST_BACKENDS}, got {self.host_backend!r}")
        specs = deployment_specs(*self.deployment_groups(), record=self.record)
        process_hosts(specs, parse_hosts(self.host_entries(), {n for spec in specs for n in spec.nodes}))

    def host_entries(self) -> list[str]:
        """``hosts`` as the parameter file's list."""
        return split_hosts(self.hosts)

    def deployment_groups(self) -> tuple[str, list[str]]:
        """``deployment`` as the parameter file's ``deployment`` and ``groups``."""
        if self.deployment in DEPLOYMENTS:
            return self.deployment, []
        return "groups", self.deployment.split("|")

    @property
    def num_frames(self) -> int:
        return int(round(self.duration_s * self.rate_hz))

    def name(self) -> str:
        """The choices that tell runs apart, as a folder name (the replayed bag's name, if one is given)."""
        source = Path(self.bag_path).name if self.bag_path else self.sample.lower()
        controller = f"{self.controller}-{self.learning}" if self.learning else self.controller
        return (f"{source}_{controller}_{self.rate_hz:g}hz_mv{self.magnitude_v:+g}_{self.pixels_across}px_"
                f"{self.num_modes}modes_delay{self.delay_frames:g}_{self.duration_s:g}s_seed{self.seed}_{self.timing}")


#: What a run folder holds once a run was prepared or recorded in it.
RUN_FILES = ("params.yaml", "controllers.npz", "prediction.json", "bag")


def new_run_dir(spec: RunSpec, root: Path = Path("runs")) -> Path:
    """A new, empty folder ``<root>/<spec.name()>_<UTC time>`` for one run, created (reserved) here.

    The time stamp is to the second; two runs started within one second get
    ``-2``, ``-3``, ...: creating the folder is what reserves the name.
    """
    root.mkdir(parents=True, exist_ok=True)
    base = f"{spec.name()}_{datetime.now(timezone.utc):%Y%m%dT%H%M%SZ}"
    for attempt in range(1, 1000):
        path = root / (base if attempt == 1 else f"{base}-{attempt}")
        try:
            path.mkdir()
        except FileExistsError:
            continue
        return path
    raise OSError(f"no free run folder name {base}-N in {root}")


def check_new_run_dir(run_dir: Path) -> None:
    """Refuse a folder that holds a run already.

    Raises
    ------
    ValueError
        Naming the folder and the run files found in it.
    """
    found = [name for name in RUN_FILES if (Path(run_dir) / name).exists()]
    if found:
        raise ValueError(f"run folder {run_dir} holds a run already ({', '.join(found)}): a finished run's files "
                         f"are never rewritten; give another --run-dir, or leave it out for a new folder "
                         f"(runs/<run name>_<UTC time>)")
    if Path(run_dir).exists() and not Path(run_dir).is_dir():
        raise ValueError(f"run folder {run_dir} is a file")


def calibration_for(basis_file: Path, pixels_across: int, cache_dir: Path) -> Path:
    """The calibration of every mode of a basis at one WFS sampling, computed once and cached."""
    basis = bags.load_basis(basis_file.parent)
    path = cache_dir / f"calibration_{basis.basis_id}_{pixels_across}px_{_file_tag(basis_file)}.npz"
    if not path.exists():
        cache_dir.mkdir(parents=True, exist_ok=True)
        calibrate_basis(basis, pixels_across).save(path)
    return path


def _file_tag(path: Path) -> str:
    stat = path.stat()
    return f"{stat.st_size:x}{int(stat.st_mtime):x}"


def _update(params: dict, node: str, **values) -> None:
    params.setdefault(node, {}).update(values)


def prepare_run(spec: RunSpec, run_dir: Path, bags_dir: Path = Path("bags"),
                cache_dir: Path = Path("runs/cache"), template: Path | None = None) -> Path:
    """Write the run folder for ``spec`` and return its parameter file.

    ``run_dir`` is new or empty. ``template`` is the parameter file completed with
    the run's choices (default the installed ``config/loop.yaml``).

    Raises
    ------
    ValueError
        If ``run_dir`` holds a run already (:func:`check_new_run_dir`: nothing is
        written then), or for inputs the run cannot use.
    """
    run_dir, bags_dir, cache_dir = Path(run_dir).resolve(), Path(bags_dir).resolve(), Path(cache_dir).resolve()
    check_new_run_dir(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    if spec.bag_path:
        bag = Path(spec.bag_path).resolve()
    else:
        if (spec.series_duration_s, spec.grid_size_px) != (20.0, 128):
            bags_dir = bags_dir / f"{spec.grid_size_px}px_{spec.series_duration_s:g}s"
        bag = write_sample_bag(bags_dir, spec.sample, duration_s=spec.series_duration_s,
                               grid_size_px=spec.grid_size_px)
    basis_file = bag / bags.BASIS_FILENAME
    basis = bags.load_basis(bag)
    if basis is None:
        raise ValueError(f"bag {bag} has no basis ({bags.BASIS_FILENAME}): the loop needs its control modes")
    calibration_file = calibration_for(basis_file, spec.pixels_across, cache_dir)
    loop = LoopModel(spec.rate_hz, spec.delay_frames)
    calibration = Calibration.load(calibration_file)
    design = design_loop(basis, calibration, loop, spec.magnitude_v,
                         spec.controller, spec.num_modes, noise_model=spec.noise_model)
    controllers = design.controller_set(basis.basis_id, spec.magnitude_v)
    controller_file = controllers.save(run_dir / "controllers.npz")
    params = read_parameter_file(template or default_params_file())
    read_noise_e = float(params.of("wfs").get("read_noise_e", table1.READ_NOISE_E))
    # What the run's WFS ground truth should measure (the analysis reports it beside
    # the measurement, from the bag): the run's controllers on the replayed series.
    emulator_variance_m2 = predict_run(basis, calibration, controllers, spec.magnitude_v, read_noise_e)
    (run_dir / "prediction.json").write_text(json.dumps({
        "spec": asdict(spec),
        "basis_id": basis.basis_id,
        "a": design.solution.a.tolist(), "b": design.solution.b.tolist(),
        "open_loop_variance_m2": design.solution.open_loop_var_m2.tolist(),
        "frame_averaged_residual_variance_m2": design.frame_averaged_variance_m2().tolist(),
        "instantaneous_residual_variance_m2": design.instantaneous_variance_m2().tolist(),
        "sampled_loop_residual_variance_m2": design.sampled_loop_variance_m2().tolist(),
        "noise_psd_m2_per_hz": design.noise_psd_m2_per_hz.tolist(),
        "emulator_read_noise_e": read_noise_e,
        PREDICTION_KEY: emulator_variance_m2.tolist(),
    }, indent=2))
    params = params.sections
    _update(params, "/**", rate_hz=float(spec.rate_hz), timing=spec.timing, delay_frames=float(spec.delay_frames),
            grid_size_px=int(spec.grid_size_px), num_modes=int(spec.num_modes), basis_file=str(basis_file),
            pixels_across=int(spec.pixels_across), time_log_dir=str(spec.time_log_dir),
            recorded=bool(spec.record), record_decimation=int(spec.record_decimation) if spec.record else 0)
    deployment, groups = spec.deployment_groups()
    # rcl's parameter-file parser refuses an empty list: groups only for a grouped
    # deployment, hosts only when some are named.
    _update(params, "eclips_loop", deployment=deployment, host_backend=spec.host_backend,
            dds_transport=spec.dds_transport,
            **({"groups": groups} if groups else {}), **({"hosts": spec.host_entries()} if spec.hosts else {}))
    _update(params, "telescope", source="bag", bag_path=str(bag), max_frames=spec.num_frames)
    _update(params, "wfs", magnitude_v=float(spec.magnitude_v), seed=int(spec.seed))
    _update(params, "rtc", calibration_file=str(calibration_file), controller_file=str(controller_file),
            controller=spec.learning or "fixed")
    for node, priority in loop_priorities(spec.realtime_priority).items():
        _update(params, node, realtime_priority=priority)
    params_file = run_dir / "params.yaml"
    _update(params, "recorder", output_dir=str(run_dir), run_name="bag", config_file=str(params_file),
            prediction_file=str(run_dir / "prediction.json"))
    params_file.write_text(yaml.safe_dump(ParameterFile(params).to_document(), sort_keys=False))
    return params_file
