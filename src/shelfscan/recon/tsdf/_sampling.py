"""The TSDF volume's voxel layout and the samplers shared by integration, raycast, surface
extraction and projection (numba, internal to recon.tsdf and recon.projection).

A volume voxel (i, j, k) has its centre at ((i + .5) v, (j + .5) v, (k + .5) v) in the volume
frame V, and that same point is used by integration, interpolation and raycasting, so the surface
is not shifted by half a voxel anywhere. TSDF values are stored as int16 (value / TSDF_SCALE is the
signed distance in units of the truncation distance; UNSEEN marks a voxel never updated), weights as
uint8: 3 bytes a voxel; the kernels take any memory order (TsdfVolume keeps x fastest).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from shelfscan._numba import NJIT_FAST_OPTIONS, NJIT_OPTIONS

TSDF_SCALE = 32767.0
UNSEEN = -32768  # TSDF value of a voxel never updated: interpolation needs no weight look-up
BLOCK = 8  # voxels per block edge: the unit of allocation-free empty-space bookkeeping
GROUP = 4  # blocks per group edge: the raycast crosses an unseen group in one jump


@njit(**NJIT_OPTIONS)
def block_of(px, py, pz, block_m, shape):
    """(inside, bi, bj, bk): the block holding a volume-frame point, and whether the grid has it."""
    bi, bj, bk = int(math.floor(px / block_m)), int(math.floor(py / block_m)), int(math.floor(pz / block_m))
    return 0 <= bi < shape[0] and 0 <= bj < shape[1] and 0 <= bk < shape[2], bi, bj, bk


@njit(**NJIT_FAST_OPTIONS)
def cell_corners(tsdf, x, y, z, voxel):
    """The 8 voxel centres around a point: (ok, i, j, k, fractions); not ok outside or if any is unseen."""
    nx, ny, nz = tsdf.shape
    gx, gy, gz = x / voxel - 0.5, y / voxel - 0.5, z / voxel - 0.5
    i, j, k = int(math.floor(gx)), int(math.floor(gy)), int(math.floor(gz))
    if i < 0 or j < 0 or k < 0 or i + 1 >= nx or j + 1 >= ny or k + 1 >= nz:
        return False, i, j, k, 0.0, 0.0, 0.0
    for di in range(2):
        for dj in range(2):
            for dk in range(2):
                if tsdf[i + di, j + dj, k + dk] == UNSEEN:
                    return False, i, j, k, 0.0, 0.0, 0.0
    return True, i, j, k, gx - i, gy - j, gz - k


@njit(**NJIT_FAST_OPTIONS)
def trilinear(tsdf, x, y, z, voxel):
    """TSDF at a point of the volume frame from the 8 surrounding voxel centres; NaN if any unseen."""
    return trilinear_grid(tsdf, x / voxel, y / voxel, z / voxel)


@njit(**NJIT_FAST_OPTIONS)
def trilinear_grid(tsdf, x, y, z):
    """trilinear at a point given in voxels (x / voxel ...): the raycast marches in these units.

    Reads each corner once (the raycast's inner loop spends its time here)."""
    nx, ny, nz = tsdf.shape
    gx, gy, gz = x - 0.5, y - 0.5, z - 0.5
    i, j, k = int(math.floor(gx)), int(math.floor(gy)), int(math.floor(gz))
    if i < 0 or j < 0 or k < 0 or i + 1 >= nx or j + 1 >= ny or k + 1 >= nz:
        return np.nan
    v000, v001 = tsdf[i, j, k], tsdf[i, j, k + 1]
    v010, v011 = tsdf[i, j + 1, k], tsdf[i, j + 1, k + 1]
    v100, v101 = tsdf[i + 1, j, k], tsdf[i + 1, j, k + 1]
    v110, v111 = tsdf[i + 1, j + 1, k], tsdf[i + 1, j + 1, k + 1]
    if min(min(min(v000, v001), min(v010, v011)), min(min(v100, v101), min(v110, v111))) == UNSEEN:
        return np.nan  # UNSEEN is the smallest int16: one comparison for all eight
    fx_, fy_, fz_ = gx - i, gy - j, gz - k
    c00 = v000 * (1 - fx_) + v100 * fx_
    c01 = v001 * (1 - fx_) + v101 * fx_
    c10 = v010 * (1 - fx_) + v110 * fx_
    c11 = v011 * (1 - fx_) + v111 * fx_
    c0 = c00 * (1 - fy_) + c10 * fy_
    c1 = c01 * (1 - fy_) + c11 * fy_
    return (c0 * (1 - fz_) + c1 * fz_) / TSDF_SCALE


@njit(**NJIT_FAST_OPTIONS)
def gradient(tsdf, x, y, z, voxel):
    """(ok, unit gradient of the trilinear interpolant at the point): the cell's own derivative."""
    ok, i, j, k, fx_, fy_, fz_ = cell_corners(tsdf, x, y, z, voxel)
    if not ok:
        return False, 0.0, 0.0, 0.0
    gx = gy = gz = 0.0
    for di in range(2):
        wx, dwx = (fx_, 1.0) if di else (1.0 - fx_, -1.0)
        for dj in range(2):
            wy, dwy = (fy_, 1.0) if dj else (1.0 - fy_, -1.0)
            for dk in range(2):
                wz, dwz = (fz_, 1.0) if dk else (1.0 - fz_, -1.0)
                value = np.float64(tsdf[i + di, j + dj, k + dk])
                gx += dwx * wy * wz * value
                gy += wx * dwy * wz * value
                gz += wx * wy * dwz * value
    norm = math.sqrt(gx * gx + gy * gy + gz * gz)
    if not norm > 0.0:
        return False, 0.0, 0.0, 0.0
    return True, gx / norm, gy / norm, gz / norm


@njit(**NJIT_FAST_OPTIONS)
def cell_exit(ox, oy, oz, dx, dy, dz, ci, cj, ck, cell_m):
    """Parameter t at which o + t d leaves the axis-aligned cell (ci, cj, ck) of edge cell_m
    (from the origin o: an exit behind o is negative); 1e30 if d is zero."""
    t_exit = 1e30
    if dx != 0.0:
        t_exit = min(t_exit, ((ci + (dx > 0.0)) * cell_m - ox) / dx)
    if dy != 0.0:
        t_exit = min(t_exit, ((cj + (dy > 0.0)) * cell_m - oy) / dy)
    if dz != 0.0:
        t_exit = min(t_exit, ((ck + (dz > 0.0)) * cell_m - oz) / dz)
    return t_exit


@njit(**NJIT_FAST_OPTIONS)
def cell_exit_grid(ox, oy, oz, inv_dx, inv_dy, inv_dz, ci, cj, ck, cell):
    """cell_exit in voxels, from the direction's reciprocals (0 for a zero component): the
    raycast's jumps then divide nothing."""
    t_exit = 1e30
    if inv_dx != 0.0:
        t_exit = min(t_exit, ((ci + (inv_dx > 0.0)) * cell - ox) * inv_dx)
    if inv_dy != 0.0:
        t_exit = min(t_exit, ((cj + (inv_dy > 0.0)) * cell - oy) * inv_dy)
    if inv_dz != 0.0:
        t_exit = min(t_exit, ((ck + (inv_dz > 0.0)) * cell - oz) * inv_dz)
    return t_exit


@njit(**NJIT_OPTIONS)
def groups_seen(block_mask):
    """Groups of GROUP^3 blocks, marked when any of their blocks is."""
    nbx, nby, nbz = block_mask.shape
    group_mask = np.zeros(
        ((nbx + GROUP - 1) // GROUP, (nby + GROUP - 1) // GROUP, (nbz + GROUP - 1) // GROUP), np.uint8
    )
    for i in range(nbx):
        for j in range(nby):
            for k in range(nbz):
                if block_mask[i, j, k]:
                    group_mask[i // GROUP, j // GROUP, k // GROUP] = 1
    return group_mask
