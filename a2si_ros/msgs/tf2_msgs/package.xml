<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<!-- Only TFMessage of ros2/geometry2's tf2_msgs (BSD-3-Clause), built by ./run setup where
     no ROS install provides it (tf2_msgs is not on PyPI). Same definition, so the same type
     name and type hash on the wire as the real package. -->
<package format="3">
  <name>tf2_msgs</name>
  <version>0.36.4</version>
  <description>tf2_msgs/msg/TFMessage only, for pip-installed ROS 2 Jazzy.</description>
  <maintainer email="maintainers@a2si.invalid">a2si maintainers</maintainer>
  <license>BSD-3-Clause</license>
  <buildtool_depend>ament_cmake</buildtool_depend>
  <buildtool_depend>rosidl_default_generators</buildtool_depend>
  <depend>geometry_msgs</depend>
  <exec_depend>rosidl_default_runtime</exec_depend>
  <member_of_group>rosidl_interface_packages</member_of_group>
  <export>
    <build_type>ament_cmake</build_type>
  </export>
</package>
