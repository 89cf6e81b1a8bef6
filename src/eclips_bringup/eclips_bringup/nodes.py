"""The nodes that make up the loop, and where ``ros2 run`` finds them."""
from __future__ import annotations

import os
from dataclasses import dataclass

from ament_index_python.packages import PackageNotFoundError, get_package_prefix, get_package_share_directory


@dataclass(frozen=True)
class NodeSpec:
    package: str
    executable: str
    name: str


LOOP_NODES = (
    NodeSpec("eclips_dm", "dm_node", "dm"),
    NodeSpec("eclips_rtc", "rtc_node", "rtc"),
    NodeSpec("eclips_wfs", "wfs_node", "wfs"),
    NodeSpec("eclips_disturbance", "telescope_node", "telescope"),
)
RECORDER = NodeSpec("eclips_analysis", "recorder_node", "recorder")
# The supervisor stops nodes in the reverse of their start order: the recorder
# starts first and stops last, so the bag holds the loop's last frames and the
# final status of every node.
RECORDED_LOOP = (RECORDER,) + LOOP_NODES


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
    return os.path.join(get_package_share_directory("eclips_bringup"), "config", "loop.yaml")
