"""Run the whole loop, every node in its own process: ``eclips_loop --duration-s 10``."""
from __future__ import annotations

import argparse
import os
import signal
import sys
import time

from ament_index_python.packages import get_package_share_directory

from eclips_common.isolation import allocate_domain_id, isolated_environment

from .monitor import StatusMonitor
from .nodes import LOOP_NODES
from .supervisor import Supervisor


def default_params_file() -> str:
    return os.path.join(get_package_share_directory("eclips_bringup"), "config", "loop.yaml")


def run_loop(params_file: str, duration_s: float, domain_id: int | None = None) -> int:
    """Start the loop, run it ``duration_s`` (until a signal if 0), stop it. Returns an exit status."""
    if not os.path.isfile(params_file):
        print(f"eclips_loop: parameter file not found: {params_file}", file=sys.stderr)
        return 2
    domain_id = allocate_domain_id() if domain_id is None else domain_id
    supervisor = Supervisor(LOOP_NODES, params_file, isolated_environment(domain_id))
    stop_requested = []

    def request_stop(signum, _frame):
        stop_requested.append(signum)

    previous = {s: signal.signal(s, request_stop) for s in (signal.SIGINT, signal.SIGTERM)}
    print(f"eclips_loop: starting {len(LOOP_NODES)} nodes on ROS domain {domain_id} "
          f"(localhost only), parameters {params_file}", flush=True)
    monitor = StatusMonitor(domain_id)
    names = {spec.name for spec in LOOP_NODES}
    announced = []

    def should_stop() -> bool:
        if not announced and names <= set(monitor.latest):
            announced.append(True)
            print(f"eclips_loop: all {len(names)} nodes running", flush=True)
        return bool(stop_requested)

    try:
        supervisor.start()
        exited = supervisor.wait(duration_s, should_stop=should_stop)
    finally:
        statuses = supervisor.stop()
        for s, handler in previous.items():
            signal.signal(s, handler)
        # The nodes publish a last status as they stop; give it time to arrive.
        time.sleep(0.3)
        monitor.close()
    print(monitor.summary(), flush=True)
    if exited:
        print(f"eclips_loop: node(s) exited during the run: {exited}", file=sys.stderr)
        return 1
    print(f"eclips_loop: stopped, exit statuses {statuses}", flush=True)
    # A node stopped by SIGINT before it had set up its handler (still importing)
    # exits with -SIGINT: that is a clean stop too.
    return 0 if all(code in (0, -signal.SIGINT) for code in statuses.values()) else 1


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--params-file", default=None, help="ROS 2 parameter YAML for all nodes")
    parser.add_argument("--duration-s", type=float, default=0.0, help="run time; 0 = until Ctrl-C")
    parser.add_argument("--domain-id", type=int, default=None, help="ROS domain (default: a free one)")
    args = parser.parse_args(argv)
    return run_loop(args.params_file or default_params_file(), args.duration_s, args.domain_id)


if __name__ == "__main__":
    sys.exit(main())
