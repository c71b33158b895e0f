# ROS 2 parameters of the scene_aggregator: shelfscan node --ros-args --params-file examples/node_ros2.yaml
# The keys of examples/node.yaml; compartments are keyed by frame, articles by name (ROS 2 parameters hold no
# list of mappings).
scene_aggregator:
  ros__parameters:
    approach: fused
    parameters: {voxel_size_m: 0.004}
    compartments:
      rack_a_c3:
        size: [1.0, 0.45, 0.30]
        articles: {shoebox_m: {size: [0.18, 0.30, 0.12]}}   # keyed by name: what it stores
    live: {max_latency_s: 0.1, settle_s: 0.5}
    topics: {image: /image_rect, camera_info: /camera_info}
    queue_size: 1000
    publish_rate_hz: 1.0
    use_sim_time: false      # true: the node's clock follows /clock (shelfscan play publishes it)
