"""The occupancy grid's integration, thesis Alg. 1: a depth image's points mark the voxels they fall
into (hit counts), and, for the sub-voxel map, add their y within the voxel to its sum (a running
sum, so the map needs no second pass over the points). Public wrapper keyword-only over a private
@njit loop; numpy twin: tests/naive.py."""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from shelfscan._numba import NJIT_OPTIONS
from shelfscan.geometry import PinholeCamera
from shelfscan.recon import _checks
from shelfscan.recon.grid import VoxelGrid

COUNT_MAX = np.iinfo(np.uint16).max


@njit(**NJIT_OPTIONS)
def _integrate_points(depth, x_over_z, y_over_z, T, voxel, i_min, j_min, k_min, counts, y_sums):
    # Alg. 1: back-project (eq. 2.2), transform to the compartment, floor(p / v), update the voxel.
    # p / v - index_min = d * (R ray) / v + (t / v - index_min): scale and offset are folded into the
    # transform once, and the row's part of R ray once per row, leaving 3 fused multiply-adds a pixel.
    height, width = depth.shape
    n_x, n_y, n_z = counts.shape
    with_sums = y_sums.size > 0
    s = 1.0 / voxel
    a0, a1, a2 = T[0, 0] * s, T[1, 0] * s, T[2, 0] * s
    c0, c1, c2 = T[0, 3] * s - i_min, T[1, 3] * s - j_min, T[2, 3] * s - k_min
    inside = 0
    for v in range(height):
        yz = y_over_z[v]
        b0 = (T[0, 1] * yz + T[0, 2]) * s
        b1 = (T[1, 1] * yz + T[1, 2]) * s
        b2 = (T[2, 1] * yz + T[2, 2]) * s
        for u in range(width):
            d = np.float64(depth[v, u])
            if not (d > 0.0 and d < np.inf):  # NaN, zero, negative and inf are no return
                continue
            xz = x_over_z[u]
            i = math.floor(d * (xz * a0 + b0) + c0)
            y = d * (xz * a1 + b1) + c1
            j = math.floor(y)
            k = math.floor(d * (xz * a2 + b2) + c2)
            if 0 <= i < n_x and 0 <= j < n_y and 0 <= k < n_z:
                count = counts[i, j, k]
                if count < COUNT_MAX:  # the sum stops with the count: their ratio stays the mean
                    counts[i, j, k] = count + 1
                    if with_sums:
                        y_sums[i, j, k] += y - j
                inside += 1
    return inside


def integrate_points(
    *,
    depth_m: np.ndarray,
    camera: PinholeCamera,
    T_C_S: np.ndarray,
    grid: VoxelGrid,
    counts: np.ndarray,
    y_sums: np.ndarray | None = None,
) -> int:
    """Add one depth image's points to the hit counts (and their y within their voxel, in voxels, to
    y_sums where given); returns how many points fell inside the grid."""
    _checks.depth_image(depth_m, camera)
    if counts.dtype != np.uint16 or counts.shape != grid.shape:
        raise TypeError(f"counts must be uint16 of shape {grid.shape}, got {counts.dtype} {counts.shape}")
    if y_sums is None:
        y_sums = np.zeros((0, 0, 0), np.float32)
    else:
        _checks.array(y_sums, "y_sums", np.float32, 3, grid.shape)
    T = _checks.transform(T_C_S, "T_C_S")
    x_over_z, y_over_z = camera.rays()
    return _integrate_points(
        depth_m, x_over_z, y_over_z, T, grid.voxel_size_m, grid.i_min, grid.j_min, grid.k_min, counts, y_sums
    )
