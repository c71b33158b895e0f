# source ros/env.sh — makes `rosrun shelfscan_ros scene_aggregator` and `rosservice call` find
# shelfscan's packages and generated service module (after `make ros` or `make test`).
_shelfscan_root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
export ROS_PACKAGE_PATH="$_shelfscan_root/ros${ROS_PACKAGE_PATH:+:$ROS_PACKAGE_PATH}"
export PYTHONPATH="$_shelfscan_root/build/ros/python${PYTHONPATH:+:$PYTHONPATH}"
unset _shelfscan_root
