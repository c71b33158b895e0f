# A box front face found in a compartment's map (shelfscan's detection/boxes.py), compartment frame, m.
float64 x_min_m
float64 x_max_m
float64 z_min_m
float64 z_max_m
float64 distance_m               # from the compartment's front side back to the face
geometry_msgs/Point pick_point   # the face's centre: x, z as above, y = front side - distance
float64 confidence               # 0..1: share of its rectangle seen x planarity
string article                   # the compartment's article this face matched ("" where none did)
string split                     # how it was parted from its region: none, depth, outline, article
