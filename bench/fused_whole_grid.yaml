# Issue #6 over the thesis grid's voxel sizes and downsampling rates, all 28 recordings:
#   python bench/fused_whole_grid.py   (or: shelfscan sweep DATASET --db FILE --grid bench/fused_whole_grid.yaml)
downsample: [1, 2, 4, 8]
recordings: all
approaches:
  assisted: {voxel_size_m: [0.002, 0.003, 0.004, 0.005], update: [hits]}
  fused: {voxel_size_m: [0.002, 0.003, 0.004, 0.005]}
