# For catkin workspaces; shelfscan's Makefile generates the Python module with genpy directly.
cmake_minimum_required(VERSION 3.0.2)
project(shelfscan_msgs)
find_package(catkin REQUIRED COMPONENTS message_generation sensor_msgs geometry_msgs)
add_message_files(FILES BoxFace.msg Article.msg)
add_service_files(FILES ReqAggSceneData.srv ResetCompartment.srv ManageCompartments.srv DetectBoxes.srv)
generate_messages(DEPENDENCIES sensor_msgs geometry_msgs)
catkin_package(CATKIN_DEPENDS message_runtime sensor_msgs geometry_msgs)
