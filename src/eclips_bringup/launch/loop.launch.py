"""Start the whole loop, recorder included, on a ROS 2 install.

    ros2 launch eclips_bringup loop.launch.py params_file:=runs/<run>/params.yaml

The parameter file of a prepared run (``eclips_loop --run-dir ...`` writes one with
the bag, basis, calibration and controllers filled in); the installed
``config/loop.yaml`` holds the defaults but names no input files.
"""
import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node

from eclips_bringup.nodes import RECORDED_LOOP


def generate_launch_description():
    default_params = os.path.join(get_package_share_directory("eclips_bringup"), "config", "loop.yaml")
    params_file = LaunchConfiguration("params_file")
    return LaunchDescription(
        [DeclareLaunchArgument("params_file", default_value=default_params,
                               description="ROS 2 parameter file for all loop nodes")]
        + [Node(package=spec.package, executable=spec.executable, name=spec.name,
                parameters=[params_file], output="screen")
           for spec in RECORDED_LOOP])
