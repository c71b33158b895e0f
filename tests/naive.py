"""Slow, obviously-correct numpy twins of the numba kernels."""

from __future__ import annotations

import numpy as np


def integrate_points(depth, camera, T_C_S, grid, counts):
    d = depth.astype(np.float64)
    valid = np.isfinite(d) & (d > 0)
    v, u = np.nonzero(valid)
    z = d[v, u]
    pts = np.stack([z * (u - camera.cx) / camera.fx, z * (v - camera.cy) / camera.fy, z, np.ones_like(z)])
    p = (T_C_S @ pts)[:3].T
    idx = np.floor(p / grid.voxel_size_m).astype(np.int64) - np.array([grid.i_min, grid.j_min, grid.k_min])
    inside = np.all((idx >= 0) & (idx < np.array(grid.shape)), axis=1)
    for i, j, k in idx[inside]:
        if counts[i, j, k] < 65535:
            counts[i, j, k] += 1
    return int(inside.sum())


def project_first_hit(counts, min_hits, voxel):
    n_x, n_y, n_z = counts.shape
    D = np.empty((n_x, n_z), np.float32)
    for i in range(n_x):
        for k in range(n_z):
            occupied = np.nonzero(counts[i, :, k] >= min_hits)[0]
            j = occupied.max() if len(occupied) else -1
            D[i, k] = voxel * (n_y - 1 - j)
    return D
