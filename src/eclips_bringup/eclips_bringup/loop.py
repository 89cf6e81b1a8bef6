"""Run the whole loop: its nodes in the processes of the run's deployment (eclips_bringup.nodes).

Either from a run's choices (the inputs are generated and cached, the controllers
optimised, a run folder written)::

    eclips_loop --sample B --magnitude-v 0 --rate-hz 1000 --controller integrator \\
                --pixels-across 64 --duration-s 10 --timing lockstep --run-dir runs/demo

or from a complete parameter file of your own: ``eclips_loop --params-file my.yaml``.
A run with ``max_frames`` (a run's duration) stops by itself once the DM has
answered the last frame; otherwise it runs until Ctrl-C or ``--wall-time-s``.
A loop node that exits ends the run; the recorder exiting does not (the loop
runs on without a record, which the end of the run reports).
"""
from __future__ import annotations

import argparse
import os
import signal
import sys
import time
from dataclasses import fields
from pathlib import Path

import yaml

from eclips_common.isolation import allocate_domain_id, isolated_environment

from .monitor import StatusMonitor
from .nodes import RECORDER, deployment_specs
from .supervisor import Supervisor

#: Section of the parameter file that says how the loop is deployed (see eclips_bringup.nodes).
LOOP_SECTION = "eclips_loop"
DEFAULT_DEPLOYMENT = "composed"

#: Nodes whose exit does not end a run.
NON_ESSENTIAL = frozenset({RECORDER.name})
#: Exit status of a node that refused its parameters at start-up, before touching any topic (run_node).
_REFUSED_AT_START = 2


def deployment_of(params_file: str) -> tuple:
    """Process specs of the run in ``params_file``: its ``eclips_loop`` deployment, and the
    recorder when its ``/**`` section says the run is ``recorded``.

    Raises
    ------
    ValueError
        If the file cannot be parsed or names an impossible deployment.
    """
    try:
        params = yaml.safe_load(Path(params_file).read_text("utf8")) or {}
    except (OSError, yaml.YAMLError) as exc:
        raise ValueError(f"parameter file {params_file} cannot be read: {exc}") from exc
    section = (params.get(LOOP_SECTION) or {}).get("ros__parameters") or {}
    recorded = bool(((params.get("/**") or {}).get("ros__parameters") or {}).get("recorded", False))
    return deployment_specs(section.get("deployment", DEFAULT_DEPLOYMENT), section.get("groups", ()), recorded)


def run_loop(params_file: str, wall_time_s: float = 0.0, domain_id: int | None = None, specs=None) -> int:
    """Start the loop, run it until it finishes, a signal, or ``wall_time_s``; stop it.

    ``specs`` are the processes (default: the file's deployment, :func:`deployment_of`).
    A process of :data:`NON_ESSENTIAL` (the recorder) that exits during the run is
    reported at once and the loop runs on; one that refused its parameters at
    start-up (an unwritable ``output_dir``) ends the run before its first frame.
    Any other process that exits ends the run.

    Returns an exit status: 0 when every node ran to the end and stopped cleanly.
    """
    if not os.path.isfile(params_file):
        print(f"eclips_loop: parameter file not found: {params_file}", file=sys.stderr)
        return 2
    try:
        specs = deployment_of(params_file) if specs is None else specs
    except ValueError as exc:
        print(f"eclips_loop: error: {exc}", file=sys.stderr)
        return 2
    domain_id = allocate_domain_id() if domain_id is None else domain_id
    supervisor = Supervisor(specs, params_file, isolated_environment(domain_id))
    stop_requested = []

    def request_stop(signum, _frame):
        stop_requested.append(signum)

    previous = {s: signal.signal(s, request_stop) for s in (signal.SIGINT, signal.SIGTERM)}
    names = {name for spec in specs for name in spec.nodes}
    print(f"eclips_loop: starting {len(names)} nodes in {len(specs)} processes "
          f"({', '.join(spec.name for spec in specs)}) on ROS domain {domain_id} "
          f"(localhost only), parameters {params_file}", flush=True)
    monitor = StatusMonitor(domain_id)
    announced = []
    # Non-essential nodes that exited: no longer watched by the supervisor, reported at the end.
    dropped = {}

    def should_stop() -> bool:
        if not announced and names - set(dropped) <= set(monitor.latest):
            announced.append(True)
            print(f"eclips_loop: all {len(names - set(dropped))} nodes running", flush=True)
        return bool(stop_requested) or monitor.finished()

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
            if not exited or set(exited) - NON_ESSENTIAL:
                break
            telescope = monitor.latest.get("telescope")
            if exited.get(RECORDER.name) == _REFUSED_AT_START and (telescope is None or
                                                                   telescope.frames_processed == 0):
                print("eclips_loop: error: the recorder refused its parameters (its message is above); "
                      "the run stops before its first frame", file=sys.stderr, flush=True)
                refused.append(True)
                break
            for name, code in exited.items():
                drop(name, code)
            exited = {}
    finally:
        statuses = supervisor.stop()
        statuses.update({name: process.returncode for name, process in dropped.items()})
        for s, handler in previous.items():
            signal.signal(s, handler)
        # The nodes publish a last status as they stop; give it time to arrive.
        time.sleep(0.3)
        monitor.close()
    print(monitor.summary(), flush=True)
    if refused:
        return _REFUSED_AT_START
    if exited:
        print(f"eclips_loop: node(s) exited during the run: {exited}", file=sys.stderr)
        return 1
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
    """Flags for every field of RunSpec, with its defaults."""
    from .prepare import RunSpec
    for f in fields(RunSpec):
        flag = "--" + f.name.replace("_", "-")
        if isinstance(f.default, bool):
            parser.add_argument(flag, action=argparse.BooleanOptionalAction, default=f.default)
        else:
            parser.add_argument(flag, type=type(f.default), default=f.default, help=f"(default {f.default})")
    parser.add_argument("--run-dir", type=Path, default=None, help="run folder (default runs/<run name>)")
    parser.add_argument("--bags-dir", type=Path, default=Path("bags"))
    parser.add_argument("--cache-dir", type=Path, default=Path("runs/cache"))


def spec_from_arguments(args):
    from .prepare import RunSpec
    return RunSpec(**{f.name: getattr(args, f.name) for f in fields(RunSpec)})


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="eclips_loop", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--params-file", default=None, help="run this parameter file as it is")
    parser.add_argument("--wall-time-s", type=float, default=0.0, help="stop after this long (0: when finished)")
    parser.add_argument("--domain-id", type=int, default=None, help="ROS domain (default: a free one)")
    add_run_arguments(parser)
    args = parser.parse_args(argv)
    if args.params_file:
        return run_loop(args.params_file, args.wall_time_s, args.domain_id)
    from .prepare import prepare_run
    try:
        spec = spec_from_arguments(args)
        params_file = prepare_run(spec, args.run_dir or Path("runs") / spec.name(), args.bags_dir, args.cache_dir)
    except (ValueError, OSError) as exc:
        print(f"eclips_loop: error: {exc}", file=sys.stderr)
        return 2
    return run_loop(str(params_file), args.wall_time_s, args.domain_id)


if __name__ == "__main__":
    sys.exit(main())
