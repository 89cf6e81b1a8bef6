"""``loop_container``: several loop nodes in one process, on one context and one executor.

The process form of a composed deployment (:mod:`eclips_bringup.nodes`)::

    loop_container --nodes dm,rtc,wfs,telescope --ros-args --params-file params.yaml

Each node keeps its own name and its section of the parameter file; the process
behaves as a single node's does (exit status 2 when a node refuses its
parameters, clean stop on SIGINT/SIGTERM).
"""
from __future__ import annotations

import argparse
import importlib
import sys

from eclips_common.node import run_nodes

from .nodes import NODES_BY_NAME


def node_class(name: str):
    """The class of loop node ``name``.

    Raises
    ------
    ValueError
        If no loop node has that name.
    """
    if name not in NODES_BY_NAME:
        raise ValueError(f"no loop node named {name!r} (known: {', '.join(NODES_BY_NAME)})")
    module, _, cls = NODES_BY_NAME[name].node_class.partition(":")
    return getattr(importlib.import_module(module), cls)


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    ros_args = argv[argv.index("--ros-args"):] if "--ros-args" in argv else []
    parser = argparse.ArgumentParser(prog="loop_container", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--nodes", required=True, help="comma-separated loop node names")
    args = parser.parse_args(argv[:len(argv) - len(ros_args)])
    try:
        classes = [node_class(name.strip()) for name in args.nodes.split(",") if name.strip()]
    except ValueError as exc:
        print(f"[FATAL] loop_container: {exc}", file=sys.stderr)
        return 2
    return run_nodes(classes, ["loop_container", *ros_args])


if __name__ == "__main__":
    sys.exit(main())
