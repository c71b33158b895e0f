"""Numba kernels of the Assisted approach. Public wrappers check inputs; private @njit loops do the work."""

from __future__ import annotations

import numpy as np
from numba import njit

from shelfscan._numba import NJIT_OPTIONS
from shelfscan.geometry import PinholeCamera
from shelfscan.recon.grid import VoxelGrid

COUNT_MAX = np.iinfo(np.uint16).max


@njit(**NJIT_OPTIONS)
def _integrate_points(depth, fx, fy, cx, cy, T, voxel, i_min, j_min, k_min, counts):
    # Alg. 1: back-project (eq. 2.2), transform to the compartment, floor(p / v), update the voxel.
    height, width = depth.shape
    n_x, n_y, n_z = counts.shape
    r00, r01, r02, tx = T[0, 0], T[0, 1], T[0, 2], T[0, 3]
    r10, r11, r12, ty = T[1, 0], T[1, 1], T[1, 2], T[1, 3]
    r20, r21, r22, tz = T[2, 0], T[2, 1], T[2, 2], T[2, 3]
    inv_voxel = 1.0 / voxel
    inside = 0
    for v in range(height):
        y_over_z = (v - cy) / fy
        for u in range(width):
            d = depth[v, u]
            if not (d > 0.0) or d == np.inf:  # NaN, zero, negative and inf are no return
                continue
            x = d * (u - cx) / fx
            y = d * y_over_z
            z = np.float64(d)
            px = r00 * x + r01 * y + r02 * z + tx
            py = r10 * x + r11 * y + r12 * z + ty
            pz = r20 * x + r21 * y + r22 * z + tz
            i = int(np.floor(px * inv_voxel)) - i_min
            j = int(np.floor(py * inv_voxel)) - j_min
            k = int(np.floor(pz * inv_voxel)) - k_min
            if 0 <= i < n_x and 0 <= j < n_y and 0 <= k < n_z:
                if counts[i, j, k] < COUNT_MAX:
                    counts[i, j, k] += 1
                inside += 1
    return inside


def integrate_points(depth_m: np.ndarray, camera: PinholeCamera, T_C_S: np.ndarray, grid: VoxelGrid,
                     counts: np.ndarray) -> int:
    """Add one depth image's points to the hit counts; returns how many points fell inside the grid."""
    if depth_m.dtype != np.float32 or depth_m.ndim != 2:
        raise TypeError(f"depth_m must be a 2-D float32 array, got {depth_m.dtype} {depth_m.shape}")
    if depth_m.shape != (camera.height, camera.width):
        raise ValueError(f"depth is {depth_m.shape[::-1]} but the camera is {camera.width}x{camera.height}")
    if counts.dtype != np.uint16 or counts.shape != grid.shape:
        raise TypeError(f"counts must be uint16 of shape {grid.shape}, got {counts.dtype} {counts.shape}")
    T = np.ascontiguousarray(T_C_S, dtype=np.float64)
    if T.shape != (4, 4):
        raise ValueError(f"T_C_S must be 4x4, got {T.shape}")
    return _integrate_points(depth_m, camera.fx, camera.fy, camera.cx, camera.cy, T, grid.voxel_size_m,
                             grid.i_min, grid.j_min, grid.k_min, counts)


@njit(**NJIT_OPTIONS)
def _project_first_hit(counts, min_hits, voxel):
    # Alg. 2: from the front layer (j_max) walk back along y to the first occupied voxel.
    n_x, n_y, n_z = counts.shape
    D = np.empty((n_x, n_z), np.float32)
    for i in range(n_x):
        for k in range(n_z):
            j = n_y - 1
            while j >= 0 and counts[i, j, k] < min_hits:
                j -= 1
            D[i, k] = voxel * (n_y - 1 - j)
    return D


def project_first_hit(counts: np.ndarray, min_hits: int, voxel_size_m: float) -> np.ndarray:
    """Eq. 2.13 by Alg. 2: D[i', j'] = v * (j_max - j) of the front-most voxel with >= min_hits points.

    A row with no occupied voxel ends below j_min, as Alg. 2's loop does: v * (j_max - j_min + 1).
    """
    if counts.ndim != 3:
        raise ValueError(f"counts must be 3-D, got shape {counts.shape}")
    if min_hits < 1:
        raise ValueError(f"min_hits must be >= 1, got {min_hits}")
    return _project_first_hit(counts, int(min_hits), float(voxel_size_m))
