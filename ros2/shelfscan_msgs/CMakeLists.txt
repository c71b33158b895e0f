# Built by ros2/setup.sh against the ROS 2 venv's wheels (or by colcon in a ROS 2 workspace).
cmake_minimum_required(VERSION 3.16)
project(shelfscan_msgs)
find_package(ament_cmake REQUIRED)
find_package(rosidl_default_generators REQUIRED)
find_package(builtin_interfaces REQUIRED)
find_package(geometry_msgs REQUIRED)
find_package(sensor_msgs REQUIRED)
rosidl_generate_interfaces(${PROJECT_NAME}
  "msg/BoxFace.msg" "msg/Article.msg"
  "srv/ReqAggSceneData.srv" "srv/ResetCompartment.srv" "srv/ManageCompartments.srv" "srv/DetectBoxes.srv"
  DEPENDENCIES builtin_interfaces geometry_msgs sensor_msgs)
ament_export_dependencies(rosidl_default_runtime)
ament_package()
