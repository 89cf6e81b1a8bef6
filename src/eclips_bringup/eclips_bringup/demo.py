"""The main job: a closed loop on the built-in default data, then its analysis.

``./eclips demo`` runs this. At the walking-skeleton stage the loop runs on
PLACEHOLDER PHYSICS (see eclips_common.placeholder) and the analysis is the
per-node frame accounting read from the loop's telemetry.
"""
from __future__ import annotations

import argparse
import sys

from .loop import default_params_file, run_loop


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--duration-s", type=float, default=5.0, help="loop run time [s]")
    parser.add_argument("--params-file", default=None, help="ROS 2 parameter YAML for all nodes")
    args = parser.parse_args(argv)
    return run_loop(args.params_file or default_params_file(), args.duration_s)


if __name__ == "__main__":
    sys.exit(main())
