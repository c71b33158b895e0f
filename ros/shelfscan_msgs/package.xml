<?xml version="1.0"?>
<package format="2">
  <name>shelfscan_msgs</name>
  <version>0.1.0</version>
  <description>Service definitions of shelfscan's scene_aggregator node.</description>
  <maintainer email="dev@shelfscan.invalid">shelfscan developers</maintainer>
  <license>MIT</license>
  <buildtool_depend>catkin</buildtool_depend>
  <build_depend>message_generation</build_depend>
  <depend>sensor_msgs</depend>
  <depend>geometry_msgs</depend>
  <exec_depend>message_runtime</exec_depend>
</package>
