<?xml version="1.0"?>
<package format="2">
  <name>shelfscan_ros</name>
  <version>0.1.0</version>
  <description>rosrun entry point of shelfscan's scene_aggregator node.</description>
  <maintainer email="dev@shelfscan.invalid">shelfscan developers</maintainer>
  <license>MIT</license>
  <buildtool_depend>catkin</buildtool_depend>
  <exec_depend>shelfscan_msgs</exec_depend>
  <exec_depend>rospy</exec_depend>
</package>
