"""The physics and algorithm modules import without ROS (issue 16 item 7).

Offline work (analysis, sweeps, calibration, bag making) runs where no ROS is
installed, and a core module that imports rclpy at the top would tie it to
one. Each module is imported in a fresh interpreter in which ``rclpy``,
``rclpy.*`` and ``rosidl_runtime_py`` cannot be imported.
"""
import importlib
import json
import pkgutil
import subprocess
import sys

import pytest

#: The ROS-free core of each package: every module of these packages is here or in ROS_SIDE.
CORE_MODULES = {
    "eclips_common": ("param_file", "table1", "share", "scheduler", "timing_log", "isolation", "watchdog", "intra"),
    "eclips_wfs": ("zwfs", "detector", "calibration", "calibrate", "noise", "photometry", "sensor"),
    "eclips_rtc": ("transfer", "controllers", "optimize", "rtc", "safety", "telemetry", "learning", "online"),
    "eclips_dm": ("dm", "driver", "state"),
    "eclips_disturbance": ("synthetic", "pca", "pupil", "replay", "bags", "importer", "cli"),
    "eclips_analysis": ("analytic", "analytic_sweeps", "contrast_model", "coronagraph", "aplc_design",
                        "emulator_model", "runs", "spectra", "analyze", "report", "figures", "loop_events",
                        "provenance", "recording", "recovery", "paper_comparison", "published"),
}
#: The nodes: these may import rclpy.
ROS_SIDE = {"eclips_common": ("node", "params", "qos", "wire", "msgconv", "realtime"), "eclips_wfs": ("wfs_node",), "eclips_rtc": ("rtc_node",), "eclips_dm": ("dm_node",),
            "eclips_disturbance": ("telescope_node",), "eclips_analysis": ("recorder_node",)}
BLOCKED = ("rclpy", "rosidl_runtime_py")

# Run in the child: a finder ahead of every other that refuses the blocked names, then each
# import on its own, reporting the failures (with the project frames of the traceback) as JSON.
_CHILD = """
import importlib, importlib.abc, json, sys, traceback
BLOCKED = {blocked!r}
class RefuseRos(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in BLOCKED:
            raise ImportError(f"{{name}} is made unimportable by this test")
sys.meta_path.insert(0, RefuseRos())
failures = {{}}
for name in {modules!r}:
    try:
        importlib.import_module(name)
    except Exception as error:
        frames = [f"{{f.filename}}:{{f.lineno}}" for f in traceback.extract_tb(error.__traceback__)
                  if "eclips" in f.filename]
        failures[name] = f"{{type(error).__name__}}: {{error}} (via {{' <- '.join(reversed(frames))}})"
print(json.dumps({{"failures": failures, "loaded": sorted(m for m in sys.modules if m.split(".")[0] in BLOCKED)}}))
"""


def _import_without_ros(modules) -> dict:
    code = _CHILD.format(blocked=BLOCKED, modules=list(modules))
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=240)
    assert done.returncode == 0, done.stderr
    return json.loads(done.stdout.splitlines()[-1])


def test_the_core_modules_import_without_rclpy():
    modules = [f"{package}.{name}" for package, names in CORE_MODULES.items() for name in names]
    result = _import_without_ros(modules)
    assert result["failures"] == {}, "\n".join(f"{m}: {why}" for m, why in result["failures"].items())
    assert result["loaded"] == []


def test_the_blocker_refuses_rclpy():
    # Without this the first test could pass by importing nothing ROS-free at all.
    result = _import_without_ros(["eclips_wfs.wfs_node", "rosidl_runtime_py"])
    assert set(result["failures"]) == {"eclips_wfs.wfs_node", "rosidl_runtime_py"}
    assert "rclpy" in result["failures"]["eclips_wfs.wfs_node"]


@pytest.mark.parametrize("package", sorted(CORE_MODULES))
def test_every_module_is_listed_as_core_or_ros_side(package):
    on_disk = {name for _, name, _ in pkgutil.iter_modules(importlib.import_module(package).__path__)}
    assert on_disk == set(CORE_MODULES[package]) | set(ROS_SIDE[package])
