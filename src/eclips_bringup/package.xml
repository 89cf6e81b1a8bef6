<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>eclips_bringup</name>
  <version>0.1.0</version>
  <description>Launch files, parameter files and the process supervisor that runs the whole loop.</description>
  <maintainer email="dev@example.com">ECLIPS developers</maintainer>
  <license>BSD-3-Clause</license>

  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-scipy</exec_depend>
  <exec_depend>rclpy</exec_depend>
  <exec_depend>ament_index_python</exec_depend>
  <!-- launch/loop.launch.py; the PyPI wheels of this workspace have no launch (README). -->
  <exec_depend>launch</exec_depend>
  <exec_depend>launch_ros</exec_depend>
  <exec_depend>eclips_msgs</exec_depend>
  <exec_depend>eclips_common</exec_depend>
  <exec_depend>eclips_disturbance</exec_depend>
  <exec_depend>eclips_wfs</exec_depend>
  <exec_depend>eclips_rtc</exec_depend>
  <exec_depend>eclips_dm</exec_depend>
  <exec_depend>eclips_analysis</exec_depend>
  <exec_depend>python3-matplotlib</exec_depend>
  <exec_depend>python3-tqdm</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
