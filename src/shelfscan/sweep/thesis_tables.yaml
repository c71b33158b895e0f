# The thesis's published results (chapter 4) as data: parsed once from the thesis text; ATE in
# metres, mismatch as a share. ATE tables pair the Assisted (AA) and KinectFusion columns per
# axis value; mismatch tables are KinectFusion against the ideal Assisted projection.
# "realistic" = the thesis's real-world data, "ideal" = its synthetic (Gazebo) data.
# The sweep's thesis grid takes its axes from axis_values; the report reads the rest.
axis_values:
  voxel: [0.002, 0.003, 0.004, 0.005]
  iterations: [[5, 3, 2], [10, 6, 4], [15, 9, 6], [20, 12, 8]]
  downsample: [1, 2, 4, 8]
arrangement_rows:  # the thesis's row name: our arrangement
  "Empty": empty
  "1 box": 1-box
  "1 stack": 1-stack
  "2 boxes": 2-boxes
  "2 stacks": 2-stacks
  "4 boxes": 4-boxes
  "4 stacks": 4-stacks
figures:
  ate_bands_m: [0.05, 0.10]  # Fig. 4.4: usable < 5 cm, 5-10 cm, unusable > 10 cm
  kinfu_ate_band_shares: [0.071, 0.262, 0.667]  # §4: 127, 469 and 1196 of 1792 images
  kinfu_mismatch_mean: 0.2245  # Fig. 4.1
  kinfu_mismatch_std: 0.077
tables:
  "4.1":
    caption: "Average ATE ordered by the resolution, real-world data."
    axis: voxel
    data: realistic
    metric: ate
    columns: ["AA", "KinFu", "AA", "KinFu", "AA", "KinFu", "AA", "KinFu"]
    rows:
      "Empty": [0.002, 0.467, 0.003, 0.15, 0.002, 0.127, 0.01, 0.059]
      "1 box": [0.002, 0.489, 0.003, 0.117, 0.002, 0.127, 0.01, 0.089]
      "1 stack": [0.002, 0.467, 0.003, 0.095, 0.003, 0.097, 0.009, 0.125]
      "2 boxes": [0.002, 0.445, 0.003, 0.16, 0.003, 0.102, 0.003, 0.07]
      "2 stacks": [0.003, 0.075, 0.003, 0.231, 0.003, 0.118, 0.003, 0.072]
      "4 boxes": [0.003, 0.097, 0.002, 0.085, 0.003, 0.13, 0.003, 0.078]
      "4 stacks": [0.003, 0.118, 0.002, 0.08, 0.01, 0.048, 0.003, 0.1]
      "Average": [0.002, 0.308, 0.003, 0.131, 0.004, 0.107, 0.007, 0.085]
  "4.2":
    caption: "Average ATE ordered by the number of iterations, real-world data."
    axis: iterations
    data: realistic
    metric: ate
    columns: ["AA", "KinFu", "AA", "KinFu", "AA", "KinFu", "AA", "KinFu"]
    rows:
      "Empty": [0.001, 0.627, 0.001, 0.554, 0.001, 0.381, 0.012, 0.383]
      "1 box": [0.001, 0.602, 0.021, 0.374, 0.001, 0.378, 0.012, 0.397]
      "1 stack": [0.001, 0.541, 0.021, 0.399, 0.025, 0.425, 0.012, 0.364]
      "2 boxes": [0.001, 0.617, 0.019, 0.407, 0.023, 0.383, 0.022, 0.357]
      "2 stacks": [0.001, 0.506, 0.02, 0.371, 0.024, 0.403, 0.022, 0.348]
      "4 boxes": [0.001, 0.528, 0.001, 0.432, 0.025, 0.36, 0.021, 0.35]
      "4 stacks": [0.001, 0.547, 0.001, 0.394, 0.012, 0.41, 0.022, 0.346]
      "Average": [0.001, 0.567, 0.012, 0.419, 0.016, 0.391, 0.017, 0.364]
  "4.3":
    caption: "Average ATE ordered by the downsampling rate, real-world data."
    axis: downsample
    data: realistic
    metric: ate
    columns: ["AA", "KinFu", "AA", "KinFu", "AA", "KinFu", "AA", "KinFu"]
    rows:
      "Empty": [0.001, 0.464, 0.0, 0.829, 0.001, 0.601, 0.011, 0.272]
      "1 box": [0.001, 0.475, 0.02, 0.167, 0.0, 0.711, 0.004, 0.566]
      "1 stack": [0.0, 0.747, 0.019, 0.246, 0.024, 0.125, 0.001, 0.627]
      "2 boxes": [0.0, 0.699, 0.02, 0.371, 0.023, 0.16, 0.024, 0.109]
      "2 stacks": [0.001, 0.38, 0.022, 0.767, 0.023, 0.616, 0.024, 0.265]
      "4 boxes": [0.001, 0.175, 0.001, 0.111, 0.026, 0.671, 0.018, 0.503]
      "4 stacks": [0.001, 0.752, 0.001, 0.162, 0.03, 0.089, 0.021, 0.523]
      "Average": [0.001, 0.527, 0.012, 0.379, 0.018, 0.425, 0.015, 0.409]
  "4.4":
    caption: "Average ATE ordered by the resolution, synthetic data."
    axis: voxel
    data: ideal
    metric: ate
    columns: ["AA", "KinFu", "AA", "KinFu", "AA", "KinFu", "AA", "KinFu"]
    rows:
      "Empty": [0.001, 0.641, 0.001, 0.535, 0.001, 0.397, 0.012, 0.398]
      "1 box": [0.001, 0.61, 0.021, 0.355, 0.001, 0.378, 0.012, 0.346]
      "1 stack": [0.001, 0.608, 0.02, 0.391, 0.024, 0.394, 0.012, 0.418]
      "2 boxes": [0.001, 0.526, 0.02, 0.38, 0.023, 0.393, 0.023, 0.346]
      "2 stacks": [0.001, 0.528, 0.02, 0.425, 0.024, 0.385, 0.019, 0.353]
      "4 boxes": [0.001, 0.529, 0.001, 0.402, 0.026, 0.401, 0.021, 0.348]
      "4 stacks": [0.001, 0.544, 0.001, 0.408, 0.012, 0.391, 0.024, 0.354]
      "Average": [0.001, 0.569, 0.012, 0.414, 0.016, 0.391, 0.018, 0.366]
  "4.5":
    caption: "Average ATE ordered by the number of iterations, synthetic data."
    axis: iterations
    data: ideal
    metric: ate
    columns: ["AA", "KinFu", "AA", "KinFu", "AA", "KinFu", "AA", "KinFu"]
    rows:
      "Empty": [0.002, 0.467, 0.003, 0.097, 0.002, 0.092, 0.01, 0.082]
      "1 box": [0.002, 0.472, 0.003, 0.157, 0.002, 0.105, 0.01, 0.082]
      "1 stack": [0.002, 0.464, 0.003, 0.142, 0.003, 0.132, 0.01, 0.071]
      "2 boxes": [0.002, 0.465, 0.003, 0.162, 0.003, 0.109, 0.003, 0.103]
      "2 stacks": [0.003, 0.126, 0.003, 0.142, 0.003, 0.105, 0.003, 0.069]
      "4 boxes": [0.003, 0.112, 0.002, 0.12, 0.003, 0.101, 0.003, 0.075]
      "4 stacks": [0.003, 0.104, 0.002, 0.102, 0.01, 0.087, 0.003, 0.073]
      "Average": [0.002, 0.316, 0.003, 0.132, 0.004, 0.104, 0.006, 0.079]
  "4.6":
    caption: "Average ATE ordered by the downsampling rate, synthetic data."
    axis: downsample
    data: ideal
    metric: ate
    columns: ["AA", "KinFu", "AA", "KinFu", "AA", "KinFu", "AA", "KinFu"]
    rows:
      "Empty": [0.002, 0.415, 0.003, 0.154, 0.002, 0.103, 0.009, 0.076]
      "1 box": [0.002, 0.407, 0.003, 0.127, 0.002, 0.176, 0.01, 0.078]
      "1 stack": [0.002, 0.478, 0.003, 0.086, 0.003, 0.085, 0.01, 0.065]
      "2 boxes": [0.002, 0.567, 0.003, 0.102, 0.003, 0.111, 0.004, 0.082]
      "2 stacks": [0.003, 0.105, 0.002, 0.289, 0.003, 0.11, 0.003, 0.086]
      "4 boxes": [0.003, 0.092, 0.002, 0.071, 0.002, 0.141, 0.003, 0.068]
      "4 stacks": [0.002, 0.088, 0.002, 0.07, 0.01, 0.102, 0.004, 0.083]
      "Average": [0.002, 0.307, 0.003, 0.128, 0.004, 0.118, 0.006, 0.077]
  "4.7":
    caption: "Average pixel mismatch ratios ordered by the resolution."
    axis: voxel
    data: ideal
    metric: mismatch
    columns: ["KinFu", "KinFu", "KinFu", "KinFu"]
    rows:
      "Empty": [0.145, 0.198, 0.207, 0.268]
      "1 box": [0.145, 0.211, 0.216, 0.265]
      "1 stack": [0.15, 0.232, 0.23, 0.272]
      "2 boxes": [0.149, 0.246, 0.241, 0.245]
      "2 stacks": [0.177, 0.256, 0.249, 0.296]
      "4 boxes": [0.184, 0.177, 0.263, 0.314]
      "4 stacks": [0.192, 0.199, 0.237, 0.308]
      "Average": [0.163, 0.217, 0.235, 0.281]
  "4.8":
    caption: "Average pixel mismatch ratios ordered by the number of iterations."
    axis: iterations
    data: ideal
    metric: mismatch
    columns: ["KinFu", "KinFu", "KinFu", "KinFu"]
    rows:
      "Empty": [0.155, 0.179, 0.196, 0.26]
      "1 box": [0.147, 0.236, 0.195, 0.26]
      "1 stack": [0.141, 0.236, 0.263, 0.259]
      "2 boxes": [0.146, 0.236, 0.241, 0.298]
      "2 stacks": [0.197, 0.235, 0.239, 0.287]
      "4 boxes": [0.189, 0.209, 0.239, 0.29]
      "4 stacks": [0.186, 0.199, 0.263, 0.288]
      "Average": [0.166, 0.219, 0.234, 0.277]
  "4.9":
    caption: "Average pixel mismatch ratios ordered by the downsampling rate."
    axis: downsample
    data: ideal
    metric: mismatch
    columns: ["KinFu", "KinFu", "KinFu", "KinFu"]
    rows:
      "Empty": [0.134, 0.216, 0.223, 0.239]
      "1 box": [0.127, 0.195, 0.231, 0.333]
      "1 stack": [0.162, 0.229, 0.167, 0.308]
      "2 boxes": [0.166, 0.24, 0.178, 0.214]
      "2 stacks": [0.166, 0.281, 0.317, 0.26]
      "4 boxes": [0.155, 0.163, 0.321, 0.352]
      "4 stacks": [0.214, 0.183, 0.162, 0.338]
      "Average": [0.161, 0.215, 0.228, 0.292]
