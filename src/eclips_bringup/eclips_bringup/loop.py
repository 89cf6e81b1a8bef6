"""Run the whole loop: its nodes in the processes of the run's deployment (eclips_bringup.nodes).

Either from a run's choices (the inputs are generated and cached, the controllers
optimised, a run folder written)::

    eclips_loop --sample B --magnitude-v 0 --rate-hz 1000 --controller integrator \\
                --pixels-across 64 --duration-s 10 --timing lockstep --run-dir runs/demo

or from a complete parameter file of your own: ``eclips_loop --params-file my.yaml``
(run as it is: the flags that prepare a run are refused with it).
Without ``--run-dir`` every run gets a folder of its own,
``runs/<run name>_<UTC time>`` (:func:`eclips_bringup.prepare.new_run_dir`); a
``--run-dir`` that holds a run already is refused before anything is written.
A run with ``max_frames`` (a run's duration) stops by itself once the DM has
answered the last frame; otherwise it runs until Ctrl-C or ``--wall-time-s``.
A loop node that exits ends the run; the recorder exiting does not (the loop
runs on without a record, which the end of the run reports). A process that
exits during the run is announced on ``/eclips/events`` (``NODE_DIED``, so the
bag holds it) and in the summary table. A run whose RTC opened the loop ends
with exit status 3 and the RTC's message.
"""
from __future__ import annotations

import argparse
import importlib
import os
import signal
import sys
import time
from contextlib import ExitStack
from dataclasses import fields
from pathlib import Path

from eclips_common.isolation import (DDS_TRANSPORTS, DomainInUse, allocate_domain_id, environment_set,
                                     isolated_environment, lock_domain_id, transport_environment)
from eclips_common.param_file import ParameterFile, read_parameter_file
from eclips_common.params import AGREED_PARAMETERS, TIMING, Param, did_you_mean
from eclips_common.realtime import REALTIME_PRIORITY

from .hosts import HOST_BACKENDS, parse_hosts, placed, process_hosts
from .monitor import StatusMonitor
from .nodes import RECORDED_LOOP, RECORDER, deployment_specs
from .supervisor import Supervisor

#: Section of the parameter file that says how the loop is deployed (see eclips_bringup.nodes).
LOOP_SECTION = "eclips_loop"
DEFAULT_DEPLOYMENT = "composed"

#: Nodes whose exit does not end a run.
NON_ESSENTIAL = frozenset({RECORDER.name})
#: Exit status of a node that refused its parameters at start-up, before touching any topic (run_node).
_REFUSED_AT_START = 2
#: Exit status of a run whose RTC opened the loop (it diverged): its data are not a closed loop's.
LOOP_OPENED_STATUS = 3
#: Parameters of the ``eclips_loop`` section.
LOOP_PARAMETERS = ("deployment", "groups", "host_backend", "hosts", "dds_transport")
#: Sections of the file that name no node.
SHARED_SECTION = "/**"


def declared_params() -> dict[str, dict[str, Param]]:
    """The :class:`Param` each node of the loop declares, by node name and parameter name.

    Every node is a LoopNode (``time_log_dir``, ``realtime_priority``, ``timing``)
    and declares its module's ``PARAMS``.
    """
    from eclips_common.node import TIME_LOG_DIR
    common = [TIME_LOG_DIR, REALTIME_PRIORITY, TIMING]
    return {spec.name: {p.name: p for p in common + importlib.import_module(spec.node_class.partition(":")[0]).PARAMS}
            for spec in RECORDED_LOOP}


def declared_parameters() -> dict[str, set[str]]:
    """The names of the parameters each node of the loop declares (rclpy adds ``use_sim_time``), by node name."""
    return {name: set(params) | {"use_sim_time"} for name, params in declared_params().items()}


def check_names(params: ParameterFile, params_file: str) -> None:
    """Refuse sections and parameters that no node would read: rclpy ignores them silently.

    Raises
    ------
    ValueError
        Listing every unknown section and parameter, each with the closest valid name.
    """
    declared = declared_parameters()
    known = {SHARED_SECTION: set().union(*declared.values()), LOOP_SECTION: set(LOOP_PARAMETERS),
             **declared, **{f"/{name}": names for name, names in declared.items()}}
    problems = []
    for section, values in params.sections.items():
        if section not in known:
            problems.append(f"section '{section}' names no node of the loop{did_you_mean(str(section), known)}")
            continue
        if section in params.extra_keys:
            problems.append(f"section '{section}' must hold only 'ros__parameters'")
            continue
        for name in values:
            if name not in known[section]:
                owner = "any node" if section == SHARED_SECTION else f"'{section}'"
                problems.append(f"'{section}' parameter '{name}' is not a parameter of {owner}"
                                f"{did_you_mean(str(name), known[section])}")
    problems += _disagreements(params)
    if problems:
        raise ValueError(f"parameter file {params_file}: " + "; ".join(problems))


def _disagreements(params: ParameterFile) -> list[str]:
    """Each parameter of ``AGREED_PARAMETERS`` that two nodes of the loop would read differently."""
    problems, nodes = [], declared_params()
    for name in AGREED_PARAMETERS:
        values = {node: params.of(node).get(name, declared[name].default)
                  for node, declared in nodes.items() if name in declared}
        if len(set(map(repr, values.values()))) > 1:
            readings = ", ".join(f"{node} {value!r}" for node, value in values.items())
            problems.append(f"parameter '{name}' must be the same for every node that reads it (set it in "
                            f"'{SHARED_SECTION}'), but they would read: {readings}")
    return problems


def deployment_of(params_file: str) -> tuple:
    """Process specs of the run in ``params_file``: its ``eclips_loop`` deployment, and the
    recorder when its ``/**`` section says the run is ``recorded``.

    Raises
    ------
    ValueError
        If the file cannot be parsed, names a section or parameter no node has
        (:func:`check_names`), or an impossible deployment.
    """
    params = read_parameter_file(params_file)
    check_names(params, params_file)
    section = params.own(LOOP_SECTION)
    recorded = bool(params.sections.get(SHARED_SECTION, {}).get("recorded", False))
    return deployment_specs(section.get("deployment", DEFAULT_DEPLOYMENT), section.get("groups", ()), recorded)


def placement_of(params_file: str, specs) -> tuple[str, dict[str, str]]:
    """The host backend of the run in ``params_file`` and the host of each of its processes (by name).

    Raises
    ------
    ValueError
        For an unknown backend, or ``hosts`` that :func:`eclips_bringup.hosts.parse_hosts`
        or :func:`~eclips_bringup.hosts.process_hosts` refuse.
    """
    section = read_parameter_file(params_file).own(LOOP_SECTION)
    backend = section.get("host_backend", HOST_BACKENDS[0])
    if backend not in HOST_BACKENDS:
        raise ValueError(f"parameter file {params_file}: '{LOOP_SECTION}' host_backend {backend!r} must be one of "
                         f"{', '.join(HOST_BACKENDS)}")
    try:
        node_hosts = parse_hosts(section.get("hosts", ()), {name for spec in specs for name in spec.nodes})
        return backend, process_hosts(specs, node_hosts)
    except ValueError as exc:
        raise ValueError(f"parameter file {params_file}: '{LOOP_SECTION}' hosts: {exc}") from exc


def run_loop(params_file: str, wall_time_s: float = 0.0, domain_id: int | None = None, specs=None) -> int:
    """Start the loop, run it until it finishes, a signal, or ``wall_time_s``; stop it.

    ``specs`` are the processes (default: the file's deployment, :func:`deployment_of`).
    ``domain_id`` (default: a free one) is locked for the run like an automatic one
    (:func:`eclips_common.isolation.lock_domain_id`). A process of
    :data:`NON_ESSENTIAL` (the recorder) that exits during the run is reported at
    once and the loop runs on; one that refused its parameters at start-up (an
    unwritable ``output_dir``) ends the run before its first frame. Any other
    process that exits ends the run; its last lines of output are repeated at the
    end. Every process that exits during the run is published as a ``NODE_DIED``
    event on ``/eclips/events``.

    With ``host_backend: netns`` the processes run on hosts emulated in network
    namespaces (:mod:`eclips_bringup.hosts`), made before the first process starts
    and removed after the last one stopped, whatever ended the run.

    Returns an exit status: 0 when every node ran to the end and stopped cleanly;
    2 when a node refused its parameters, or the file, the domain id or the hosts
    are refused; :data:`LOOP_OPENED_STATUS` when the RTC opened the loop; 1 otherwise.
    """
    if not os.path.isfile(params_file):
        print(f"eclips_loop: parameter file not found: {params_file}", file=sys.stderr)
        return 2
    try:
        specs = deployment_of(params_file) if specs is None else specs
        backend, hosts_of = placement_of(params_file, specs)
        transport = read_parameter_file(params_file).own(LOOP_SECTION).get("dds_transport", DDS_TRANSPORTS[0])
        if transport not in DDS_TRANSPORTS:
            raise ValueError(f"parameter file {params_file}: '{LOOP_SECTION}' dds_transport {transport!r} must be "
                             f"one of {', '.join(DDS_TRANSPORTS)}")
        domain_id = allocate_domain_id() if domain_id is None else lock_domain_id(domain_id)
    except (ValueError, DomainInUse) as exc:
        print(f"eclips_loop: error: {exc}", file=sys.stderr)
        return 2
    with ExitStack() as hosts:
        # The loop's own status monitor on the run's transport too.
        hosts.enter_context(environment_set(transport_environment(transport)))
        try:
            placement = hosts.enter_context(placed(backend, hosts_of, domain_id))
        except OSError as exc:
            print(f"eclips_loop: error: host_backend {backend}: {exc}", file=sys.stderr)
            return 2
        supervisor = Supervisor(specs, params_file, {**isolated_environment(domain_id, transport=transport),
                                                        **placement.environment},
                                launch_prefixes=placement.launch_prefixes)
        where = ("localhost only" if placement.netns is None else "netns hosts: " + ", ".join(
            f"{name} on {host} ({placement.netns.address(host)})" for name, host in hosts_of.items()))
        return _supervise(supervisor, domain_id, wall_time_s, where)


def _supervise(supervisor: Supervisor, domain_id: int, wall_time_s: float, placement: str) -> int:
    """The body of :func:`run_loop` once its processes are placed."""
    specs, params_file = supervisor.specs, supervisor.params_file
    stop_requested = []

    def request_stop(signum, _frame):
        stop_requested.append(signum)

    previous = {s: signal.signal(s, request_stop) for s in (signal.SIGINT, signal.SIGTERM)}
    names = {name for spec in specs for name in spec.nodes}
    print(f"eclips_loop: starting {len(names)} nodes in {len(specs)} processes "
          f"({', '.join(spec.name for spec in specs)}) on ROS domain {domain_id} "
          f"({placement}), parameters {params_file}", flush=True)
    monitor = StatusMonitor(domain_id)
    announced = []
    # Non-essential nodes that exited: no longer watched by the supervisor, reported at the end.
    dropped = {}

    def should_stop() -> bool:
        if not announced and names - set(dropped) <= set(monitor.latest):
            announced.append(True)
            print(f"eclips_loop: all {len(names - set(dropped))} nodes running", flush=True)
        return bool(stop_requested) or monitor.finished()

    def died(exits: dict) -> None:
        """Say in the bag (the recorder still runs) and in the summary that these processes died."""
        for name, code in exits.items():
            monitor.node_died(supervisor.nodes_of(name), name, code)

    def drop(name: str, code: int) -> None:
        dropped[name] = supervisor.processes.pop(name)
        print(f"eclips_loop: WARNING: {name} exited with status {code} during the run; the loop runs on "
              f"without it{' (no record of this run)' if name == RECORDER.name else ''}",
              file=sys.stderr, flush=True)

    deadline_s = time.monotonic() + wall_time_s if wall_time_s > 0 else None
    exited = {}
    refused = []
    try:
        supervisor.start()
        while True:
            remaining_s = 0.0 if deadline_s is None else deadline_s - time.monotonic()
            if deadline_s is not None and remaining_s <= 0:
                break
            exited = supervisor.wait(remaining_s, should_stop=should_stop)
            if exited:
                died(exited)
            if not exited or set(exited) - NON_ESSENTIAL:
                break
            telescope = monitor.latest.get("telescope")
            if exited.get(RECORDER.name) == _REFUSED_AT_START and (telescope is None or
                                                                   telescope.frames_processed == 0):
                refused.append(RECORDER.name)
                break
            for name, code in exited.items():
                drop(name, code)
            exited = {}
    finally:
        monitor.stopping()
        statuses = supervisor.stop(quiet=bool(exited))
        statuses.update({name: process.returncode for name, process in dropped.items()})
        for s, handler in previous.items():
            signal.signal(s, handler)
        # The nodes publish a last status as they stop; give it time to arrive.
        time.sleep(0.3)
        monitor.close()
    print(monitor.summary(), flush=True)
    if exited:
        # Last, below what the others printed as they stopped: why the run ended.
        for name, code in exited.items():
            lines = "\n".join(f"    {line}" for line in supervisor.last_lines(name)[-5:]) or "    (no output)"
            print(f"eclips_loop: error: {name} exited with status {code} during the run; its last output:\n"
                  f"{lines}", file=sys.stderr, flush=True)
        if refused:
            print("eclips_loop: error: the recorder refused its parameters (above); the run stops before its "
                  "first frame", file=sys.stderr, flush=True)
            return _REFUSED_AT_START
        print(f"eclips_loop: node(s) exited during the run: {exited}", file=sys.stderr)
        return _REFUSED_AT_START if set(exited.values()) == {_REFUSED_AT_START} else 1
    if monitor.opened is not None:
        print(f"eclips_loop: error: the RTC opened the loop, the run's data are not a closed loop's: "
              f"{monitor.opened.message}", file=sys.stderr, flush=True)
        return LOOP_OPENED_STATUS
    if dropped:
        print(f"eclips_loop: WARNING: the loop ran without {sorted(dropped)} (exit statuses "
              f"{ {name: statuses[name] for name in dropped} }): the run's record is incomplete or missing",
              file=sys.stderr, flush=True)
        return 1
    print(f"eclips_loop: stopped, exit statuses {statuses}", flush=True)
    # A node stopped by SIGINT before it had set up its handler (still importing)
    # exits with -SIGINT: that is a clean stop too.
    return 0 if all(code in (0, -signal.SIGINT) for code in statuses.values()) else 1


def add_run_arguments(parser: argparse.ArgumentParser) -> None:
    """Flags for every field of RunSpec, with its defaults, and the run's folders."""
    from .prepare import RunSpec
    for f in fields(RunSpec):
        flag = "--" + f.name.replace("_", "-")
        if isinstance(f.default, bool):
            parser.add_argument(flag, action=argparse.BooleanOptionalAction, default=f.default)
        else:
            parser.add_argument(flag, type=type(f.default), default=f.default, help=f"(default {f.default})")
    parser.add_argument("--run-dir", type=Path, default=None,
                        help="run folder, new or empty (default runs/<run name>_<UTC time>)")
    parser.add_argument("--bags-dir", type=Path, default=Path("bags"))
    parser.add_argument("--cache-dir", type=Path, default=Path("runs/cache"))


def run_flags() -> set[str]:
    """The option strings :func:`add_run_arguments` adds: what prepares a run."""
    probe = argparse.ArgumentParser(add_help=False)
    add_run_arguments(probe)
    return {flag for action in probe._actions for flag in action.option_strings}


def spec_from_arguments(args):
    from .prepare import RunSpec
    return RunSpec(**{f.name: getattr(args, f.name) for f in fields(RunSpec)})


def prepare_from_arguments(args) -> Path:
    """Prepare the run the flags describe, in ``--run-dir`` or a new folder; its parameter file.

    Raises
    ------
    ValueError, OSError
        For an impossible run, or a ``--run-dir`` that holds a run (nothing written then).
    """
    from .prepare import new_run_dir, prepare_run
    spec = spec_from_arguments(args)
    return prepare_run(spec, args.run_dir or new_run_dir(spec), args.bags_dir, args.cache_dir)


def main(argv=None) -> int:
    # No abbreviations: --params-file must see every run flag given with it, spelled out.
    parser = argparse.ArgumentParser(prog="eclips_loop", description=__doc__, allow_abbrev=False,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--params-file", default=None, help="run this parameter file as it is")
    parser.add_argument("--wall-time-s", type=float, default=0.0, help="stop after this long (0: when finished)")
    parser.add_argument("--domain-id", type=int, default=None,
                        help="ROS domain (default: a free one); locked for the run, refused if another run holds it")
    add_run_arguments(parser)
    argv = sys.argv[1:] if argv is None else list(argv)
    args = parser.parse_args(argv)
    if args.params_file:
        given = sorted({argument.split("=")[0] for argument in argv} & run_flags())
        if given:
            print(f"eclips_loop: error: {', '.join(given)} cannot be applied to --params-file "
                  f"{args.params_file}, which runs as it is (e.g. its '/**' 'recorded' says whether the run is "
                  f"recorded): edit the file, or leave out --params-file to prepare a new run", file=sys.stderr)
            return 2
        return run_loop(args.params_file, args.wall_time_s, args.domain_id)
    try:
        # Before the minutes of preparation: a domain another run holds refuses the run at once.
        if args.domain_id is not None:
            lock_domain_id(args.domain_id)
        params_file = prepare_from_arguments(args)
    except (ValueError, OSError, DomainInUse) as exc:
        print(f"eclips_loop: error: {exc}", file=sys.stderr)
        return 2
    return run_loop(str(params_file), args.wall_time_s, args.domain_id)


if __name__ == "__main__":
    sys.exit(main())
