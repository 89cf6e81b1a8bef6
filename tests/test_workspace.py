"""The workspace is built and laid out so that ``ros2 run`` and ``ros2 launch`` find everything."""
import ast
import os
import re
from pathlib import Path

import pytest
from ament_index_python.packages import get_package_share_directory, get_packages_with_prefixes

from eclips_bringup.nodes import executable_path

SRC = Path(__file__).resolve().parents[1] / "src"
PYTHON_PACKAGES = sorted(p.name for p in SRC.iterdir() if (p / "setup.py").exists())


def console_scripts(package):
    """Executable names a package's setup.py declares."""
    tree = ast.parse((SRC / package / "setup.py").read_text())
    scripts = [node.value for node in ast.walk(tree)
               if isinstance(node, ast.Constant) and isinstance(node.value, str) and " = " in node.value]
    return [re.split(r"\s*=\s*", s)[0] for s in scripts]


def test_every_package_is_in_the_ament_index():
    indexed = get_packages_with_prefixes()
    for package in PYTHON_PACKAGES + ["eclips_msgs"]:
        assert package in indexed, f"{package} missing from the ament index"


@pytest.mark.parametrize("package", PYTHON_PACKAGES)
def test_every_executable_resolves_like_ros2_run(package):
    for executable in console_scripts(package):
        path = executable_path(package, executable)
        assert os.access(path, os.X_OK)


def test_interfaces_are_installed_with_their_definitions():
    share = Path(get_package_share_directory("eclips_msgs")) / "msg"
    names = {p.stem for p in share.glob("*.msg")}
    assert {"OpdFrame", "WfsFrame", "ModalVector", "DmCommand", "DmSurface", "LoopStatus"} <= names


def test_launch_file_and_parameters_are_installed():
    share = Path(get_package_share_directory("eclips_bringup"))
    launch = share / "launch" / "loop.launch.py"
    ast.parse(launch.read_text())
    assert "generate_launch_description" in launch.read_text()
    text = (share / "config" / "loop.yaml").read_text()
    for node in ("telescope", "wfs", "rtc", "dm"):
        assert re.search(rf"^{node}:\n  ros__parameters:", text, re.M), node
