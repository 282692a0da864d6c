<?xml version="1.0"?>
<!-- register_node with its documented parameters (config/register_node.yaml):
       ros2 launch a2si_ros register_node.launch.xml mode:=map map_cloud:=/my_map
     Topic arguments remap the node's default (relative) topic names; a remap matches whole
     names, so with image_transport: compressed set image_topic in the params file. -->
<launch>
  <arg name="params_file" default="$(find-pkg-share a2si_ros)/config/register_node.yaml"
       description="register_node parameters (YAML, key register_node.ros__parameters)"/>
  <arg name="mode" default="fragment"
       description="fragment (image + camera_info + local cloud) or map (latched map + prior)">
    <choice value="fragment"/>
    <choice value="map"/>
  </arg>
  <arg name="use_sim_time" default="false"
       description="take the node clock from /clock (bag replay, simulation)"/>
  <arg name="autostart" default="true"
       description="configure and activate at start-up; false: wait for a lifecycle manager"/>
  <arg name="publish_tf" default="false"
       description="broadcast map -> odom (or map -> base_link) on /tf"/>
  <arg name="image" default="image" description="sensor_msgs/Image input"/>
  <arg name="camera_info" default="camera_info" description="sensor_msgs/CameraInfo input"/>
  <arg name="cloud" default="cloud" description="fragment mode: local sensor_msgs/PointCloud2"/>
  <arg name="map_cloud" default="map_cloud"
       description="map mode: latched (transient-local) map sensor_msgs/PointCloud2"/>

  <node pkg="a2si_ros" exec="register_node" name="register_node" output="screen">
    <!-- the file first: the launch arguments below override what it sets -->
    <param from="$(var params_file)"/>
    <param name="mode" value="$(var mode)"/>
    <param name="use_sim_time" value="$(var use_sim_time)"/>
    <param name="autostart" value="$(var autostart)"/>
    <param name="publish_tf" value="$(var publish_tf)"/>
    <remap from="image" to="$(var image)"/>
    <remap from="camera_info" to="$(var camera_info)"/>
    <remap from="cloud" to="$(var cloud)"/>
    <remap from="map_cloud" to="$(var map_cloud)"/>
  </node>
</launch>
