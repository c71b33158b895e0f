# An article a compartment stores (what the warehouse management system knows): an upright box, m.
string name
float64 width_m    # along the compartment's x
float64 depth_m    # along y
float64 height_m   # along z
