"""Surface points of a TSDF: the zero crossings between neighbouring seen voxel centres, with unit
normals (the cloud a run writes, and the Fused anchor's view of the compartment's faces)."""

from __future__ import annotations

import numpy as np
from numba import njit

from shelfscan._numba import NJIT_OPTIONS
from shelfscan.recon import _checks
from shelfscan.recon.tsdf._sampling import TSDF_SCALE, UNSEEN, gradient


@njit(**NJIT_OPTIONS)
def _surface_points(tsdf, voxel):
    """Zero crossings between neighbouring seen voxel centres along x, y and z, with unit normals."""
    nx, ny, nz = tsdf.shape
    capacity = 1024
    points = np.empty((capacity, 3))
    normals = np.empty((capacity, 3))
    n = 0
    for i in range(nx):
        for j in range(ny):
            for k in range(nz):
                if tsdf[i, j, k] == UNSEEN:
                    continue
                f0 = tsdf[i, j, k] / TSDF_SCALE
                for a in range(3):
                    i1, j1, k1 = i + (a == 0), j + (a == 1), k + (a == 2)
                    if i1 >= nx or j1 >= ny or k1 >= nz or tsdf[i1, j1, k1] == UNSEEN:
                        continue
                    f1 = tsdf[i1, j1, k1] / TSDF_SCALE
                    if (f0 > 0.0) == (f1 > 0.0) or f0 == f1:
                        continue
                    s = f0 / (f0 - f1)
                    x = (i + 0.5 + s * (a == 0)) * voxel
                    y = (j + 0.5 + s * (a == 1)) * voxel
                    z = (k + 0.5 + s * (a == 2)) * voxel
                    ok, gx, gy, gz = gradient(tsdf, x, y, z, voxel)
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


def surface_points(*, tsdf: np.ndarray, voxel_size_m: float) -> tuple[np.ndarray, np.ndarray]:
    """((n, 3) points, (n, 3) unit normals) in the volume frame V, float64, along x, y and z in turn
    per voxel; a crossing whose cell touches an unseen voxel is left out."""
    _checks.array(tsdf, "tsdf", np.int16, 3)
    return _surface_points(tsdf, _checks.positive(voxel_size_m, "voxel_size_m"))
