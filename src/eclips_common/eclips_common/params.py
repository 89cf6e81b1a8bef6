"""Declaration and validation of node parameters.

Every parameter is declared with a descriptor (description, type, range) so that
``ros2 param describe`` documents it and rclpy itself refuses out-of-range values
from a YAML file at start-up. Constraints that a descriptor cannot express
(choices, cross-parameter checks) raise :class:`ParameterError` naming the parameter.

rclpy ignores a value given for a parameter the node never declares, so a
misspelled name (``integrator_gian``) would run with the default unnoticed: a
node started on a parameter file refuses the names of its own section that it
does not declare, with the closest declared name (:func:`did_you_mean`).
"""
from __future__ import annotations

import difflib
import sys
from dataclasses import dataclass


from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor
from rclpy.node import Node

from . import table1
from .param_file import ParameterFileError, read_parameter_file


class ParameterError(ValueError):
    """A parameter value that the node cannot run with."""

    def __init__(self, node_name: str, parameter: str, problem: str):
        super().__init__(f"{node_name}: parameter '{parameter}' {problem}")
        self.parameter = parameter


@dataclass(frozen=True)
class Param:
    """One declared parameter: its default, meaning and admissible values."""

    name: str
    default: object
    description: str
    min_value: float | None = None
    max_value: float | None = None
    choices: tuple[str, ...] = ()
    read_only: bool = True

    def descriptor(self) -> ParameterDescriptor:
        descriptor = ParameterDescriptor(name=self.name, description=self.description,
                                         read_only=self.read_only)
        if self.choices:
            descriptor.additional_constraints = "one of: " + ", ".join(map(str, self.choices))
        if self.min_value is not None or self.max_value is not None:
            lo = self.min_value if self.min_value is not None else -1e300
            hi = self.max_value if self.max_value is not None else 1e300
            if isinstance(self.default, bool) or not isinstance(self.default, (int, float)):
                raise TypeError(f"range given for non-numeric parameter {self.name}")
            if isinstance(self.default, int):
                descriptor.integer_range = [IntegerRange(from_value=int(max(lo, -2**62)),
                                                         to_value=int(min(hi, 2**62)), step=0)]
            else:
                descriptor.floating_point_range = [FloatingPointRange(from_value=float(lo),
                                                                      to_value=float(hi), step=0.0)]
        return descriptor


def declare_parameters(node: Node, params: list[Param]) -> dict:
    """Declare ``params`` on ``node`` and return their validated values by name.

    Raises
    ------
    ParameterError
        If a value is outside its range or choices.
    """
    values = {}
    for p in params:
        if node.has_parameter(p.name):
            # Declared by a base class (LoopNode declares what every loop node needs).
            values[p.name] = node.get_parameter(p.name).value
            continue
        try:
            value = node.declare_parameter(p.name, p.default, p.descriptor()).value
        except Exception as exc:  # rclpy raises several types for a bad override
            raise ParameterError(node.get_name(), p.name, f"was refused: {exc}") from exc
        if p.choices and value not in p.choices:
            raise ParameterError(node.get_name(), p.name,
                                 f"is {value!r}, must be one of {', '.join(map(str, p.choices))}")
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            if p.min_value is not None and value < p.min_value:
                raise ParameterError(node.get_name(), p.name, f"is {value}, must be >= {p.min_value}")
            if p.max_value is not None and value > p.max_value:
                raise ParameterError(node.get_name(), p.name, f"is {value}, must be <= {p.max_value}")
        values[p.name] = value
    # A node's module lists every parameter it declares beyond LoopNode's in PARAMS, declared
    # last: only then is an undeclared name in the file known to be unknown.
    if params is getattr(sys.modules.get(type(node).__module__), "PARAMS", None):
        refuse_undeclared(node, file_parameters(node.get_name()))
    return values


def did_you_mean(name: str, known) -> str:
    """``"; did you mean 'x'?"`` for the name of ``known`` closest to a misspelled ``name``, else ``""``."""
    close = difflib.get_close_matches(name, sorted(known), n=1)
    return f"; did you mean '{close[0]}'?" if close else ""


def parameter_files(argv=None) -> list[str]:
    """The files given to ``--params-file`` among the ROS arguments of ``argv`` (default ``sys.argv``)."""
    argv = sys.argv if argv is None else argv
    ros = argv[argv.index("--ros-args"):] if "--ros-args" in argv else []
    return [ros[i + 1] for i, argument in enumerate(ros[:-1]) if argument == "--params-file"]


def file_parameters(node_name: str, argv=None) -> set[str]:
    """Names set in the own section of node ``node_name`` (``name`` or ``/name``) of the process's parameter files.

    The ``/**`` section is left out: it holds what some node of the loop
    declares, not necessarily this one (``eclips_loop`` checks it against all).
    Unreadable files are rclpy's to refuse (it parsed them before the node was built).
    """
    names = set()
    for path in parameter_files(argv):
        try:
            names.update(read_parameter_file(path).own(node_name))
        except ParameterFileError:
            continue
    return names


def refuse_undeclared(node: Node, names) -> None:
    """Refuse the first of ``names`` that ``node`` does not declare, with the closest it does.

    Raises
    ------
    ParameterError
        Naming the unknown parameter.
    """
    unknown = sorted(name for name in names if not node.has_parameter(name))
    if unknown:
        declared = node.get_parameters_by_prefix("")
        raise ParameterError(node.get_name(), unknown[0], f"is not a parameter of {node.get_name()} (rclpy would "
                             f"ignore it){did_you_mean(unknown[0], declared)}")


def load_file(node_name: str, parameter: str, path: str, loader):
    """``loader(path)`` for a file named by a parameter, any failure reported under its name.

    Raises
    ------
    ParameterError
        If ``path`` is empty or the file cannot be read.
    """
    if not path:
        raise ParameterError(node_name, parameter, "must be set")
    try:
        return loader(path)
    except (OSError, KeyError, ValueError) as exc:
        raise ParameterError(node_name, parameter, f"could not be read ({path}): {exc}") from exc


# What every loop node must agree on: the `/**` section of the loop's parameter file.
TIMINGS = ("lockstep", "realtime")
RATE_HZ = Param("rate_hz", table1.RATE_HZ, "loop frame rate [Hz]; the WFS exposes for the whole frame",
                min_value=1.0, max_value=10000.0)
TIMING = Param("timing", "lockstep", "lockstep (simulated time) or realtime (wall clock)", choices=TIMINGS)
DELAY_FRAMES = Param("delay_frames", table1.DELAY_FRAMES, "pure delay from exposure end to DM application [frames]",
                     min_value=0.0, max_value=10.0)
GRID_SIZE_PX = Param("grid_size_px", 128, "pixels across the pupil grid of OPD frames and DM surfaces",
                     min_value=8, max_value=256)
PIXELS_ACROSS = Param("pixels_across", table1.PIXELS_ACROSS, "WFS detector pixels across the pupil",
                      choices=(8, 16, 32, 64, 128))
NUM_MODES = Param("num_modes", 10, "controlled modes (the first of the basis)", min_value=1, max_value=10000)
BASIS_FILE = Param("basis_file", "", "control basis (PcaBasis npz stored with the bag)")
NUM_ACTUATORS_ACROSS = Param("num_actuators_across", 64, "DM actuators across the pupil (the DM applies them, the "
                             "WFS turns the DM state into its OPD)", min_value=2, max_value=256)
RECORD_DECIMATION = Param("record_decimation", 10, "full frames (OPD, WFS image, DM surface) published for the "
                          "recorder on their /record topics: one in N; 0 = none", min_value=0, max_value=1_000_000)
RECORDED = Param("recorded", False, "a recorder records this run: every publisher it reads waits for it before "
                 "frame 0 (nothing before the record starts)")
READ_NOISE_E = Param("read_noise_e", table1.READ_NOISE_E, "WFS detector read noise [e- rms] (the WFS draws it, "
                     "the RTC expects it in its measurements)", min_value=0.0, max_value=100.0)
#: What the nodes that declare them must read alike: the loop's frame, pupil and modes, and the
#: detector noise the WFS draws and the RTC expects (``eclips_bringup.loop.check_names``).
AGREED_PARAMETERS = tuple(p.name for p in (RATE_HZ, TIMING, DELAY_FRAMES, GRID_SIZE_PX, PIXELS_ACROSS, NUM_MODES,
                                            BASIS_FILE, NUM_ACTUATORS_ACROSS, READ_NOISE_E))
