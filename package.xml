<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>a2si_ros</name>
  <version>0.1.0</version>
  <description>Live camera-to-map localization with A2SI image-to-point-cloud registration.</description>
  <maintainer email="maintainers@a2si.invalid">a2si maintainers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>std_srvs</exec_depend>
  <exec_depend>rcl_interfaces</exec_depend>
  <exec_depend>builtin_interfaces</exec_depend>
  <!-- /tf and /tf_static (tf2 itself is not used: the node keeps its own transform tree) -->
  <exec_depend>tf2_msgs</exec_depend>
  <!-- rclpy.lifecycle: the node is a managed node -->
  <exec_depend>lifecycle_msgs</exec_depend>
  <!-- /clock on bag replay (bags/replay.py) -->
  <exec_depend>rosgraph_msgs</exec_depend>
  <!-- `ros2 launch a2si_ros register_node.launch.xml` (XML launch: launch_xml, no Python
       launch file); rviz2 is left out on purpose: headless robots need not pull Qt for it. -->
  <exec_depend>ros2launch</exec_depend>
  <exec_depend>launch_ros</exec_depend>
  <exec_depend>launch_xml</exec_depend>
  <!-- Python dependencies (requirements.txt) by their rosdep keys (ros/rosdistro
       rosdep/python.yaml). Where Ubuntu noble (Jazzy) has no package, the *-pip key:
       python3-open3d is null on noble, so python3-open3d-pip; tensorboard and rosbags are
       pip-only. The ALIKED weights wheel (requirements-weights.txt) has no key. -->
  <exec_depend>python3-torch</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-scipy</exec_depend>
  <exec_depend>python3-opencv</exec_depend>
  <exec_depend>python3-open3d-pip</exec_depend>
  <exec_depend>python3-tqdm</exec_depend>
  <exec_depend>python3-matplotlib</exec_depend>
  <exec_depend>python3-tensorboard-pip</exec_depend>
  <exec_depend>python3-rosbags-pip</exec_depend>

  <test_depend>python3-pytest</test_depend>
  <test_depend>python3-hypothesis</test_depend>
  <test_depend>python3-yaml</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
