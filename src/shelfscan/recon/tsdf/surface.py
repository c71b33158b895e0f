"""Surface points of a TSDF: the zero crossings between neighbouring seen voxel centres, with unit
normals (the cloud a run writes, and the Fused anchor's view of the compartment's faces)."""

from __future__ import annotations

import numpy as np
from numba import njit

from shelfscan._numba import NJIT_OPTIONS
from shelfscan.recon import _checks
from shelfscan.recon.tsdf._sampling import (
    BLOCK,
    STRIDE_J,
    STRIDE_K,
    STRIDE_SLOT,
    TSDF_SCALE,
    UNSEEN,
    pool_gradient,
    pool_voxel,
)


@njit(**NJIT_OPTIONS)
def _surface_points(index, coords, count, flat, voxel):
    """Zero crossings between neighbouring seen voxel centres along x, y and z, with unit normals, over
    the allocated blocks (slot order, then x fastest)."""
    capacity = 1024
    points = np.empty((capacity, 3))
    normals = np.empty((capacity, 3))
    n = 0
    for slot in range(count):
        i0, j0, k0 = coords[slot, 0] * BLOCK, coords[slot, 1] * BLOCK, coords[slot, 2] * BLOCK
        for lk in range(BLOCK):
            for lj in range(BLOCK):
                for li in range(BLOCK):
                    value = flat[slot * STRIDE_SLOT + lk * STRIDE_K + lj * STRIDE_J + li]
                    if value == UNSEEN:
                        continue
                    f0 = value / TSDF_SCALE
                    i, j, k = i0 + li, j0 + lj, k0 + lk
                    for a in range(3):
                        other = pool_voxel(index, flat, i + (a == 0), j + (a == 1), k + (a == 2))
                        if other == UNSEEN:
                            continue
                        f1 = other / TSDF_SCALE
                        if (f0 > 0.0) == (f1 > 0.0) or f0 == f1:
                            continue
                        s = f0 / (f0 - f1)
                        x = (i + 0.5 + s * (a == 0)) * voxel
                        y = (j + 0.5 + s * (a == 1)) * voxel
                        z = (k + 0.5 + s * (a == 2)) * voxel
                        ok, gx, gy, gz = pool_gradient(index, flat, x, y, z, voxel)
                        if not ok:
                            continue
                        if n == capacity:
                            capacity *= 2
                            grown = np.empty((capacity, 3))
                            grown[:n] = points[:n]
                            points = grown
                            grown = np.empty((capacity, 3))
                            grown[:n] = normals[:n]
                            normals = grown
                        points[n, 0], points[n, 1], points[n, 2] = x, y, z
                        normals[n, 0], normals[n, 1], normals[n, 2] = gx, gy, gz
                        n += 1
    return points[:n].copy(), normals[:n].copy()


def surface_points(
    *, index: np.ndarray, coords: np.ndarray, count: int, tsdf: np.ndarray, voxel_size_m: float
) -> tuple[np.ndarray, np.ndarray]:
    """((n, 3) points, (n, 3) unit normals) in the volume frame V, float64, of a block pool's first
    `count` slots (coords: each slot's block), along x, y and z in turn per voxel; a crossing whose
    cell touches an unseen voxel is left out."""
    _checks.array(index, "index", np.int32, 3)
    _checks.array(tsdf, "tsdf", np.int16, 4)
    _checks.array(coords, "coords", np.int64, 2)
    if not 0 <= count <= min(len(coords), len(tsdf)):
        raise ValueError(f"count must lie in [0, {min(len(coords), len(tsdf))}], got {count}")
    return _surface_points(index, coords, int(count), tsdf.reshape(-1), _checks.positive(voxel_size_m, "voxel_size_m"))
