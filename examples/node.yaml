# The scene_aggregator's settings (ROS 1: --config FILE or ~parameters; ROS 2: the `config` parameter).
approach: fused                                      # fused, assisted or kinfu
parameters: {voxel_size_m: 0.004}                    # `shelfscan params fused` lists every one
compartments:                                        # the --compartments format
  - frame_id: rack_a_c3
    size: [1.0, 0.45, 0.30]                          # width (x), depth (y), height (z), m
    articles: [{name: shoebox_m, size: [0.18, 0.30, 0.12]}]  # optional: what it stores (parts stacks)
topics: {image: /image_rect, camera_info: /camera_info, tf: /tf, tf_static: /tf_static}
live: {wait_for_tf_s: 0.5, max_wait_wall_s: 2.0, time_jump_s: 1.0, tf_cache_s: 30.0,
       max_latency_s: 0.1, settle_s: 0.5}     # the latency bound (0: every image), a map request's wait
queue_size: 1000        # images waiting for integration; beyond it they are dropped and counted
publish_rate_hz: 1.0    # diagnostics, projection pictures (and, on ROS 2, surface clouds)
