<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>flapping_flight</name>
  <version>0.1.0</version>
  <description>
    Flight stack (MARG fusion, delayed-mocap position fusion, robust adaptive control, residual
    RL escape policy) and 10 kHz MuJoCo simulator for a 12 g two-motor flapping-wing robot.
  </description>
  <maintainer email="flapping-flight@example.org">flapping_flight developers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>ament_index_python</exec_depend>
  <exec_depend>builtin_interfaces</exec_depend>
  <exec_depend>rcl_interfaces</exec_depend>
  <exec_depend>rosgraph_msgs</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>std_srvs</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>nav_msgs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>service_msgs</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-scipy</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <exec_depend>python3-matplotlib</exec_depend>
  <exec_depend>python3-numba</exec_depend>
  <exec_depend>python3-tqdm</exec_depend>
  <exec_depend>python3-serial</exec_depend>
  <exec_depend>python3-zstandard</exec_depend>
  <!-- pip-only (no rosdep key on Ubuntu 24.04; `pip install -r requirements.lock`):
       mujoco, torch==2.13.0, mcap, mcap-ros2-support, stable-baselines3, gymnasium, pymavlink -->

  <test_depend>ament_flake8</test_depend>
  <test_depend>ament_pep257</test_depend>
  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
