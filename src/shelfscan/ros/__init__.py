"""The ROS 1 shell: the scene_aggregator node. Imports rospy only when the node starts."""
