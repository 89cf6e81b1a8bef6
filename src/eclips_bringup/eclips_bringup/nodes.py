"""The nodes that make up the loop, where ``ros2 run`` finds them, and how they share processes.

A deployment says which loop nodes share a process (the section ``eclips_loop``
of the run's parameter file):

- ``composed``: telescope, WFS, RTC and DM in one process, each a ROS 2 node of
  its own on one context (ROS 2 composition). They hand each other messages by
  direct calls (``eclips_common.intra``): in real time on the process's
  real-time thread, in lockstep a few frames an executor task. The recorder runs
  in a process of its own.
- ``processes``: one process per node.
- ``groups``: the processes listed in ``groups``, e.g. ``["telescope,wfs,dm", "rtc"]``
  (the plant on one side, the RTC on the other).

Every deployment runs the same nodes on the same topics: a lockstep run gives
the same bag whatever the deployment (tested).
"""
from __future__ import annotations

import os
from dataclasses import dataclass

from ament_index_python.packages import PackageNotFoundError, get_package_prefix

from eclips_common.share import share_path


@dataclass(frozen=True)
class NodeSpec:
    """One node: its package, ``ros2 run`` executable, node name and class (``module:Class``)."""

    package: str
    executable: str
    name: str
    node_class: str

    @property
    def nodes(self) -> tuple[str, ...]:
        return (self.name,)

    def command(self, params_file: str) -> list[str]:
        """The process running this node alone, as ``ros2 run`` starts it."""
        return [executable_path(self.package, self.executable), "--ros-args", "--params-file", params_file,
                "-r", f"__node:={self.name}"]


@dataclass(frozen=True)
class GroupSpec:
    """Several nodes in one process (``eclips_bringup loop_container``), named ``a+b+c``."""

    members: tuple[NodeSpec, ...]

    @property
    def name(self) -> str:
        return "+".join(spec.name for spec in self.members)

    @property
    def nodes(self) -> tuple[str, ...]:
        return tuple(spec.name for spec in self.members)

    def command(self, params_file: str) -> list[str]:
        return [executable_path("eclips_bringup", "loop_container"), "--nodes", ",".join(self.nodes),
                "--ros-args", "--params-file", params_file]


LOOP_NODES = (
    NodeSpec("eclips_dm", "dm_node", "dm", "eclips_dm.dm_node:DmNode"),
    NodeSpec("eclips_rtc", "rtc_node", "rtc", "eclips_rtc.rtc_node:RtcNode"),
    NodeSpec("eclips_wfs", "wfs_node", "wfs", "eclips_wfs.wfs_node:WfsNode"),
    NodeSpec("eclips_disturbance", "telescope_node", "telescope", "eclips_disturbance.telescope_node:TelescopeNode"),
)
RECORDER = NodeSpec("eclips_analysis", "recorder_node", "recorder", "eclips_analysis.recorder_node:RecorderNode")
# The supervisor stops processes in the reverse of their start order: the recorder
# starts first and stops last, so the bag holds the loop's last frames and the
# final status of every node.
RECORDED_LOOP = (RECORDER,) + LOOP_NODES
NODES_BY_NAME = {spec.name: spec for spec in RECORDED_LOOP}

DEPLOYMENTS = ("composed", "processes", "groups")


def deployment_specs(deployment: str, groups=(), record: bool = False) -> tuple:
    """Process specs of a deployment of the loop, in start order (the recorder first when ``record``).

    Raises
    ------
    ValueError
        For an unknown deployment, or groups that do not hold each loop node exactly once.
    """
    loop_names = [spec.name for spec in LOOP_NODES]
    if deployment == "composed":
        grouped = [loop_names]
    elif deployment == "processes":
        grouped = [[name] for name in loop_names]
    elif deployment == "groups":
        grouped = [[name.strip() for name in group.split(",") if name.strip()] for group in groups]
        listed = [name for group in grouped for name in group]
        unknown = sorted(set(listed) - set(loop_names))
        if unknown:
            raise ValueError(f"deployment groups name unknown node(s) {unknown}; the loop nodes are {loop_names}")
        if sorted(listed) != sorted(loop_names):
            raise ValueError(f"deployment groups {list(groups)} must hold each loop node once: {loop_names}")
    else:
        raise ValueError(f"deployment is {deployment!r}, must be one of {', '.join(DEPLOYMENTS)}")
    # Within a process, nodes are built in the order they start as processes (DM first):
    # the telescope, built last, finds its peers ready.
    order = {name: i for i, name in enumerate(loop_names)}
    specs = tuple(NODES_BY_NAME[group[0]] if len(group) == 1 else
                  GroupSpec(tuple(NODES_BY_NAME[name] for name in sorted(group, key=order.get)))
                  for group in sorted(grouped, key=lambda g: min(order[n] for n in g)))
    return ((RECORDER,) if record else ()) + specs


def executable_path(package: str, executable: str) -> str:
    """Resolve an executable as ``ros2 run`` does: ``<prefix>/lib/<package>/<executable>``.

    Raises
    ------
    FileNotFoundError
        If the package is not in the ament index or has no such executable.
    """
    try:
        prefix = get_package_prefix(package)
    except PackageNotFoundError as exc:
        raise FileNotFoundError(f"package '{package}' is not in the ament index "
                                "(is the workspace built and sourced?)") from exc
    path = os.path.join(prefix, "lib", package, executable)
    if not (os.path.isfile(path) and os.access(path, os.X_OK)):
        raise FileNotFoundError(f"no executable '{executable}' in package '{package}' ({path})")
    return path


def default_params_file() -> str:
    """The installed parameter file of the loop (Table 1 defaults)."""
    return str(share_path("eclips_bringup", "config", "loop.yaml"))
