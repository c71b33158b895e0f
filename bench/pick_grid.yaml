# Issue #21's pick-success comparison beside bench/fused_whole_grid.yaml (Fused and Assisted-hits):
# the thesis's Assisted (binary update) at its four voxel sizes and KinectFusion at 4 and 5 mm with its
# default ICP caps, each at the thesis's four downsampling rates, all 28 recordings. Run both grids
# into one store and `shelfscan report` it:
#   shelfscan sweep DATASET --db pick.sqlite --grid bench/fused_whole_grid.yaml
#   shelfscan sweep DATASET --db pick.sqlite --grid bench/pick_grid.yaml
downsample: [1, 2, 4, 8]
recordings: all
approaches:
  assisted: {voxel_size_m: [0.002, 0.003, 0.004, 0.005], update: [binary]}
  kinfu: {voxel_size_m: [0.004, 0.005]}
