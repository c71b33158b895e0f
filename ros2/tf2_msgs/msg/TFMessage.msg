# The definition of upstream tf2_msgs/msg/TFMessage (geometry2, Jazzy), which no PyPI wheel carries;
# the same definition gives the same type hash, so it talks to any ROS 2 tf publisher.
geometry_msgs/TransformStamped[] transforms
