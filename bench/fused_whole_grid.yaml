# Issue #6 over the thesis grid's voxel sizes and downsampling rates, realistic recordings only:
#   python bench/fused_whole_grid.py   (or: shelfscan sweep DATASET --db FILE --grid bench/fused_whole_grid.yaml)
downsample: [1, 2, 4, 8]
recordings: [realistic_left_empty, realistic_left_1-box, realistic_left_1-stack, realistic_left_2-boxes,
             realistic_left_2-stacks, realistic_left_4-boxes, realistic_left_4-stacks, realistic_right_empty,
             realistic_right_1-box, realistic_right_1-stack, realistic_right_2-boxes, realistic_right_2-stacks,
             realistic_right_4-boxes, realistic_right_4-stacks]
approaches:
  assisted: {voxel_size_m: [0.002, 0.003, 0.004, 0.005], update: [hits]}
  fused: {voxel_size_m: [0.002, 0.003, 0.004, 0.005]}
