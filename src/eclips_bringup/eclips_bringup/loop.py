"""Run the whole loop, every node in its own process.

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
from .nodes import LOOP_NODES, RECORDED_LOOP, RECORDER
from .supervisor import Supervisor

#: Nodes whose exit does not end a run.
NON_ESSENTIAL = frozenset({RECORDER.name})
#: Exit status of a node that refused its parameters at start-up, before touching any topic (run_node).
_REFUSED_AT_START = 2


def _params_without_recorder(params_file: str) -> str | None:
    """A copy of ``params_file`` whose telescope waits for one OPD subscriber less, or None if it need not.

    prepare_run makes the telescope wait for the WFS and the recorder before frame
    0 (``min_subscribers``); once the recorder is gone it would wait forever.
    """
    params = yaml.safe_load(Path(params_file).read_text("utf8"))
    telescope = (params.get("telescope") or {}).get("ros__parameters") or {}
    if telescope.get("min_subscribers", 1) < 2:
        return None
    telescope["min_subscribers"] -= 1
    path = Path(params_file).with_suffix(".without_recorder.yaml")
    path.write_text(yaml.safe_dump(params, sort_keys=False), "utf8")
    return str(path)


def run_loop(params_file: str, wall_time_s: float = 0.0, domain_id: int | None = None,
             nodes=LOOP_NODES) -> int:
    """Start the loop, run it until it finishes, a signal, or ``wall_time_s``; stop it.

    A node of :data:`NON_ESSENTIAL` (the recorder) that exits is reported at once
    and the loop runs on; if it refused its parameters at start-up (an unwritable
    ``output_dir``), a telescope still waiting for it is started again without
    waiting for it. Any other node that exits ends the run.

    Returns an exit status: 0 when every node ran to the end and stopped cleanly.
    """
    if not os.path.isfile(params_file):
        print(f"eclips_loop: parameter file not found: {params_file}", file=sys.stderr)
        return 2
    domain_id = allocate_domain_id() if domain_id is None else domain_id
    supervisor = Supervisor(nodes, params_file, isolated_environment(domain_id))
    stop_requested = []

    def request_stop(signum, _frame):
        stop_requested.append(signum)

    previous = {s: signal.signal(s, request_stop) for s in (signal.SIGINT, signal.SIGTERM)}
    print(f"eclips_loop: starting {len(nodes)} nodes on ROS domain {domain_id} "
          f"(localhost only), parameters {params_file}", flush=True)
    monitor = StatusMonitor(domain_id)
    names = {spec.name for spec in nodes}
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
        telescope = monitor.latest.get("telescope")
        if (name == RECORDER.name and code == _REFUSED_AT_START and "telescope" in supervisor.processes
                and (telescope is None or telescope.frames_processed == 0)):
            without = _params_without_recorder(supervisor.params_file)
            if without is not None:
                print(f"eclips_loop: starting the telescope again with {without}: it was waiting for the "
                      "recorder's subscription", file=sys.stderr, flush=True)
                supervisor.params_file = without
                supervisor.stop_node("telescope")
                supervisor.start_node(next(spec for spec in nodes if spec.name == "telescope"))

    deadline_s = time.monotonic() + wall_time_s if wall_time_s > 0 else None
    exited = {}
    try:
        supervisor.start()
        while True:
            remaining_s = 0.0 if deadline_s is None else deadline_s - time.monotonic()
            if deadline_s is not None and remaining_s <= 0:
                break
            exited = supervisor.wait(remaining_s, should_stop=should_stop)
            if not exited or set(exited) - NON_ESSENTIAL:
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
    nodes = RECORDED_LOOP if spec.record else LOOP_NODES
    return run_loop(str(params_file), args.wall_time_s, args.domain_id, nodes)


if __name__ == "__main__":
    sys.exit(main())
