"""Slow, obviously-correct numpy twins of the numba kernels."""

from __future__ import annotations

import numpy as np


def integrate_points(depth, camera, T_C_S, grid, counts):
    valid = np.isfinite(depth) & (depth > 0)
    points = camera.backproject(depth)[valid]  # thesis eq. 2.2
    p = points @ T_C_S[:3, :3].T + T_C_S[:3, 3]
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


def render_depth(camera, T_W_S, lo, hi, max_range):
    """Slab test of every pixel's ray against every box, vectorised; depth = ray parameter (z = 1)."""
    x_over_z, y_over_z = camera.rays()
    rays = np.stack(np.broadcast_arrays(x_over_z[None, :], y_over_z[:, None], 1.0), axis=-1)  # (H, W, 3)
    dirs = rays @ T_W_S[:3, :3].T
    origin = T_W_S[:3, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        t1 = (lo[None, None] - origin) / dirs[:, :, None]  # (H, W, boxes, 3)
        t2 = (hi[None, None] - origin) / dirs[:, :, None]
    parallel = dirs[:, :, None] == 0
    outside = (origin < lo) | (origin > hi)  # (boxes, 3)
    t_lo = np.where(parallel, -np.inf, np.minimum(t1, t2))
    t_hi = np.where(parallel, np.where(outside[None, None], -np.inf, np.inf), np.maximum(t1, t2))
    near, far = t_lo.max(axis=-1), t_hi.min(axis=-1)
    hit = (near <= far) & (near > 0) & (near < max_range)
    near = np.where(hit, near, np.inf).min(axis=-1)
    return np.where(np.isfinite(near), near, np.nan)
