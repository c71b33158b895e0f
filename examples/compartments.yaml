# reconstruct BAG --compartments examples/compartments.yaml: the tf frames whose front-side maps to build.
# Each frame: origin at the compartment's centre, z up, y towards the robot; size = width (x), depth (y), height (z) in m.
compartments:
  - {frame_id: shelf_1_c2, size: [1.40, 0.50, 0.36]}
