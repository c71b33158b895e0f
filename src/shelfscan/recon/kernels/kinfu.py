"""Kernels of the KinectFusion approach (Newcombe et al., ISMAR 2011), NaN-aware: numba, and
OpenCV's bilateral filter.

Conventions: a volume voxel (i, j, k) has its centre at ((i + .5) v, (j + .5) v, (k + .5) v) in
the volume frame V, and that same point is used by integration, interpolation and raycasting, so the
surface is not shifted by half a voxel anywhere. TSDF values are stored as int16 (value / 32767 is
the signed distance in units of the truncation distance; UNSEEN marks a voxel never updated),
weights as uint8: 3 bytes a voxel; the kernels take any memory order (TsdfVolume keeps x fastest).
Depth images are float32 metres, NaN = no return. Pixel (u, v) centres sit at integer coordinates.
"""

from __future__ import annotations

import math
from concurrent.futures import ThreadPoolExecutor

import cv2
import numba
import numpy as np
from numba import njit, prange

from shelfscan._numba import NJIT_FAST_OPTIONS, NJIT_FAST_PARALLEL_OPTIONS, NJIT_OPTIONS, NJIT_PARALLEL_OPTIONS

TSDF_SCALE = 32767.0
UNSEEN = -32768  # TSDF value of a voxel never updated: interpolation needs no weight look-up
BLOCK = 8  # voxels per block edge: the unit of allocation-free empty-space bookkeeping
GROUP = 4  # blocks per group edge: the raycast crosses an unseen group in one jump
REFINE_STEPS = 4  # regula falsi steps after the march brackets a zero crossing


# --- depth preprocessing ------------------------------------------------------------------------

def bilateral_filter(depth, kernel_size, sigma_depth_m, sigma_spatial_px, out=None, scratch=None):
    """Edge-preserving smoothing for tracking (KinectFusion §3.2), as OpenCV's KinFu does it:
    cv2.bilateralFilter (circular window of radius kernel_size // 2, reflected border) over depth
    with 0 for no return. An invalid neighbour's range weight exp(-d0^2 / 2 sigma^2) is below 1e-8
    for any d0 > 0.25 m at the default sigma, so it takes no part; invalid pixels stay invalid.
    OpenCV's SIMD filter is ~12x faster here than a numba loop of the same definition.
    out, scratch: float32 arrays of depth's shape to reuse (a frame loop then allocates nothing).
    """
    if out is None:
        out = np.empty(depth.shape, np.float32)
    if scratch is None:
        scratch = np.empty(depth.shape, np.float32)
    _zero_filled(depth, scratch)
    radius = int(kernel_size) // 2
    h = depth.shape[0]
    # OpenCV runs this filter on one thread: split the rows into one strip per numba thread, each
    # read with `radius` rows of its neighbours so its output rows are exactly the whole image's
    n_strips = max(1, min(numba.get_num_threads(), h // max(1, 4 * radius)))

    def strip(n):
        start, stop = n * h // n_strips, (n + 1) * h // n_strips
        lo, hi = max(0, start - radius), min(h, stop + radius)
        part = cv2.bilateralFilter(scratch[lo:hi], int(kernel_size), float(sigma_depth_m), float(sigma_spatial_px))
        out[start:stop] = part[start - lo:stop - lo]

    if n_strips == 1:
        cv2.bilateralFilter(scratch, int(kernel_size), float(sigma_depth_m), float(sigma_spatial_px), dst=out)
    else:
        list(_strip_pool(n_strips).map(strip, range(n_strips)))
    _restore_invalid(depth, out)
    return out


_POOLS: dict[int, ThreadPoolExecutor] = {}


def _strip_pool(n_threads: int) -> ThreadPoolExecutor:
    if n_threads not in _POOLS:
        _POOLS[n_threads] = ThreadPoolExecutor(n_threads, thread_name_prefix="bilateral")
    return _POOLS[n_threads]


@njit(**NJIT_OPTIONS)
def _zero_filled(depth, out):
    for v in range(depth.shape[0]):
        for u in range(depth.shape[1]):
            d = depth[v, u]
            out[v, u] = d if d > 0.0 else np.float32(0.0)


@njit(**NJIT_OPTIONS)
def _restore_invalid(depth, out):
    for v in range(depth.shape[0]):
        for u in range(depth.shape[1]):
            if not (depth[v, u] > 0.0):
                out[v, u] = np.nan


@njit(**NJIT_OPTIONS)
def pyramid_down(depth, max_diff_m, out=None):
    """Half resolution: each 2x2 block -> mean of its valid depths within max_diff of the nearest one."""
    h, w = depth.shape[0] // 2, depth.shape[1] // 2
    if out is None:
        out = np.empty((h, w), depth.dtype)
    for v in range(h):
        for u in range(w):
            nearest = np.inf
            for dv in range(2):
                for du in range(2):
                    d = depth[2 * v + dv, 2 * u + du]
                    if d > 0.0 and d < nearest:
                        nearest = d
            if nearest == np.inf:
                out[v, u] = np.nan
                continue
            total = 0.0
            n = 0
            for dv in range(2):
                for du in range(2):
                    d = depth[2 * v + dv, 2 * u + du]
                    if d > 0.0 and d - nearest <= max_diff_m:
                        total += d
                        n += 1
            out[v, u] = total / n
    return out


@njit(**NJIT_PARALLEL_OPTIONS)
def vertex_normal_maps(depth, fx, fy, cx, cy, vertices=None, normals=None):
    """Back-projected points (eq. 2.2) and normals from neighbour differences, camera frame.

    A normal needs all four neighbours; it is oriented towards the camera. Missing -> NaN.
    vertices, normals: (h, w, 3) float32 arrays to fill instead of new ones.
    """
    h, w = depth.shape
    # every element is written once below (NaN where missing): no separate fill pass
    if vertices is None:
        vertices = np.empty((h, w, 3), np.float32)
    if normals is None:
        normals = np.empty((h, w, 3), np.float32)
    for v in prange(h):
        for u in range(w):
            d = depth[v, u]
            if d > 0.0:
                vertices[v, u, 0] = d * (u - cx) / fx
                vertices[v, u, 1] = d * (v - cy) / fy
                vertices[v, u, 2] = d
            else:
                vertices[v, u, 0] = vertices[v, u, 1] = vertices[v, u, 2] = np.nan
    for v in prange(h):
        for u in range(w):
            normals[v, u, 0] = normals[v, u, 1] = normals[v, u, 2] = np.nan
            if v == 0 or v == h - 1 or u == 0 or u == w - 1:
                continue
            if not (depth[v, u] > 0.0 and depth[v, u - 1] > 0.0 and depth[v, u + 1] > 0.0
                    and depth[v - 1, u] > 0.0 and depth[v + 1, u] > 0.0):
                continue
            ax = vertices[v, u + 1, 0] - vertices[v, u - 1, 0]
            ay = vertices[v, u + 1, 1] - vertices[v, u - 1, 1]
            az = vertices[v, u + 1, 2] - vertices[v, u - 1, 2]
            bx = vertices[v + 1, u, 0] - vertices[v - 1, u, 0]
            by = vertices[v + 1, u, 1] - vertices[v - 1, u, 1]
            bz = vertices[v + 1, u, 2] - vertices[v - 1, u, 2]
            nx = ay * bz - az * by
            ny = az * bx - ax * bz
            nz = ax * by - ay * bx
            norm = math.sqrt(nx * nx + ny * ny + nz * nz)
            if norm == 0.0:
                continue
            if nx * vertices[v, u, 0] + ny * vertices[v, u, 1] + nz * vertices[v, u, 2] > 0.0:
                norm = -norm
            normals[v, u, 0] = nx / norm
            normals[v, u, 1] = ny / norm
            normals[v, u, 2] = nz / norm
    return vertices, normals


# --- TSDF volume ----------------------------------------------------------------------------------

@njit(**NJIT_OPTIONS)
def _block_of(px, py, pz, block_m, shape):
    """(inside, bi, bj, bk): the block holding a volume-frame point, and whether the grid has it."""
    bi, bj, bk = int(math.floor(px / block_m)), int(math.floor(py / block_m)), int(math.floor(pz / block_m))
    return 0 <= bi < shape[0] and 0 <= bj < shape[1] and 0 <= bk < shape[2], bi, bj, bk


@njit(**NJIT_OPTIONS)
def mark_blocks(depth, x_over_z, y_over_z, T_V_C, voxel, trunc, trunc_behind, stride, block_mask):
    """Set block_mask for every block the band [d - trunc, d + trunc_behind] of a sampled pixel crosses."""
    h, w = depth.shape
    block_m = BLOCK * voxel
    n_steps = int(math.ceil((trunc + trunc_behind) / (0.5 * block_m))) + 1
    marked = 0
    for v in range(0, h, stride):
        for u in range(0, w, stride):
            d = depth[v, u]
            if not (d > 0.0):
                continue
            rx, ry = x_over_z[u], y_over_z[v]
            for s in range(n_steps):
                t = d - trunc + (trunc + trunc_behind) * s / (n_steps - 1)
                if t <= 0.0:
                    continue
                cx_, cy_, cz_ = t * rx, t * ry, t
                px = T_V_C[0, 0] * cx_ + T_V_C[0, 1] * cy_ + T_V_C[0, 2] * cz_ + T_V_C[0, 3]
                py = T_V_C[1, 0] * cx_ + T_V_C[1, 1] * cy_ + T_V_C[1, 2] * cz_ + T_V_C[1, 3]
                pz = T_V_C[2, 0] * cx_ + T_V_C[2, 1] * cy_ + T_V_C[2, 2] * cz_ + T_V_C[2, 3]
                inside, bi, bj, bk = _block_of(px, py, pz, block_m, block_mask.shape)
                if inside and block_mask[bi, bj, bk] == 0:
                    block_mask[bi, bj, bk] = 1
                    marked += 1
    return marked


@njit(**NJIT_OPTIONS)
def mark_seen_in_front(depth, x_over_z, y_over_z, T_V_C, voxel, trunc, stride, blocks_seen, block_mask):
    """Free-space carving: set block_mask for every already-seen block a sampled pixel's ray crosses
    in front of its band [d - trunc, ...]. Integration then averages +1 into their voxels, so a
    surface that is not there (a flying pixel's, or one integrated at a wrong pose) fades as a dense
    volume's would; without this such blocks are never revisited. Returns the blocks newly marked."""
    h, w = depth.shape
    block_m = BLOCK * voxel
    step = 0.5 * block_m
    ox, oy, oz = T_V_C[0, 3], T_V_C[1, 3], T_V_C[2, 3]
    marked = 0
    for v in range(0, h, stride):
        for u in range(0, w, stride):
            d = depth[v, u]
            if not (d > 0.0):
                continue
            rx, ry = x_over_z[u], y_over_z[v]
            dx = T_V_C[0, 0] * rx + T_V_C[0, 1] * ry + T_V_C[0, 2]
            dy = T_V_C[1, 0] * rx + T_V_C[1, 1] * ry + T_V_C[1, 2]
            dz = T_V_C[2, 0] * rx + T_V_C[2, 1] * ry + T_V_C[2, 2]
            t = step
            while t < d - trunc:
                inside, bi, bj, bk = _block_of(ox + t * dx, oy + t * dy, oz + t * dz, block_m, block_mask.shape)
                t += step
                if inside and blocks_seen[bi, bj, bk] and block_mask[bi, bj, bk] == 0:
                    block_mask[bi, bj, bk] = 1
                    marked += 1
    return marked


@njit(**NJIT_OPTIONS)
def marked_blocks(block_mask):
    """(n, 3) indices (i, j, k) of the marked blocks in the volume's memory order (i fastest), as
    np.argwhere(block_mask.T)[:, ::-1] lists them (measured: 0.86 -> 0.41 ms on a 2 mm volume)."""
    nbx, nby, nbz = block_mask.shape
    n = 0
    for k in range(nbz):
        for j in range(nby):
            for i in range(nbx):
                n += block_mask[i, j, k] != 0
    blocks = np.empty((n, 3), np.int64)
    n = 0
    for k in range(nbz):
        for j in range(nby):
            for i in range(nbx):
                if block_mask[i, j, k] != 0:
                    blocks[n, 0], blocks[n, 1], blocks[n, 2] = i, j, k
                    n += 1
    return blocks


@njit(**NJIT_FAST_PARALLEL_OPTIONS)
def integrate_blocks(depth, fx, fy, cx, cy, T_C_V, voxel, trunc, trunc_behind, max_weight, blocks, tsdf, weight):
    """Projective TSDF update (KinectFusion eq. 6-11) of every voxel of the listed blocks.

    sdf = D(pixel) - z (projective distance along the optical axis), nearest pixel, in units of
    `trunc` (clipped at 1 in front); voxels more than `trunc_behind` behind the surface are left
    alone (KinectFusion: trunc_behind = trunc); the running weighted mean is capped at max_weight.
    Each block row in two passes: the pixels its voxels project to, branch-free (LLVM vectorises
    the divisions), then the updates (measured: 1.2x faster than one loop, same values).
    """
    h, w = depth.shape
    nx, ny, nz = tsdf.shape
    depth_flat = depth.ravel()  # one index to check, not two (measured: 52 -> 48 ms a 2 mm frame)
    per_block = np.zeros(blocks.shape[0], np.int64)
    for b in prange(blocks.shape[0]):  # blocks are disjoint: no two threads touch one voxel
        pixel = np.empty(BLOCK, np.int64)  # v w + u; -1: off the image or behind the camera
        z_cam = np.empty(BLOCK)
        updated = 0
        i0, j0, k0 = blocks[b, 0] * BLOCK, blocks[b, 1] * BLOCK, blocks[b, 2] * BLOCK
        n_row = min(BLOCK, nx - i0)
        # i innermost: the volume is stored with x fastest
        for k in range(k0, min(k0 + BLOCK, nz)):
            z = (k + 0.5) * voxel
            for j in range(j0, min(j0 + BLOCK, ny)):
                y = (j + 0.5) * voxel
                bx = T_C_V[0, 2] * z + T_C_V[0, 1] * y + T_C_V[0, 3]
                by = T_C_V[1, 2] * z + T_C_V[1, 1] * y + T_C_V[1, 3]
                bz = T_C_V[2, 2] * z + T_C_V[2, 1] * y + T_C_V[2, 3]
                for n in range(n_row):
                    x = (i0 + n + 0.5) * voxel
                    pz = bz + T_C_V[2, 0] * x
                    u = math.floor(fx * (bx + T_C_V[0, 0] * x) / pz + cx + 0.5)
                    v = math.floor(fy * (by + T_C_V[1, 0] * x) / pz + cy + 0.5)
                    inside = (pz > 0.0) & (u >= 0.0) & (u < w) & (v >= 0.0) & (v < h)
                    pixel[n] = int(v) * w + int(u) if inside else -1
                    z_cam[n] = pz
                for n in range(n_row):
                    if pixel[n] < 0:
                        continue
                    d = depth_flat[pixel[n]]
                    if not (d > 0.0):
                        continue
                    sdf = d - z_cam[n]
                    if sdf < -trunc_behind:
                        continue
                    # unsigned: the block lists are in the volume, so no negative-index wrap-around
                    ui, uj, uk = np.uintp(i0 + n), np.uintp(j), np.uintp(k)
                    value = min(1.0, sdf / trunc)
                    w_old = 0.0 if tsdf[ui, uj, uk] == UNSEEN else np.float64(weight[ui, uj, uk])
                    mean = (tsdf[ui, uj, uk] / TSDF_SCALE * w_old + value) / (w_old + 1.0)
                    tsdf[ui, uj, uk] = np.int16(round(mean * TSDF_SCALE))
                    weight[ui, uj, uk] = np.uint8(min(w_old + 1.0, max_weight))
                    updated += 1
        per_block[b] = updated
    return per_block.sum()


@njit(**NJIT_FAST_OPTIONS)
def _cell(tsdf, x, y, z, voxel):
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
def _trilinear(tsdf, x, y, z, voxel):
    """TSDF at a point of the volume frame from the 8 surrounding voxel centres; NaN if any unseen."""
    return _trilinear_grid(tsdf, x / voxel, y / voxel, z / voxel)


@njit(**NJIT_FAST_OPTIONS)
def _trilinear_grid(tsdf, x, y, z):
    """_trilinear at a point given in voxels (x / voxel ...): the raycast marches in these units.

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
def _gradient(tsdf, x, y, z, voxel):
    """(ok, unit gradient of the trilinear interpolant at the point): the cell's own derivative."""
    ok, i, j, k, fx_, fy_, fz_ = _cell(tsdf, x, y, z, voxel)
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
def _cell_exit(ox, oy, oz, dx, dy, dz, ci, cj, ck, cell_m):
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
def _cell_exit_grid(ox, oy, oz, inv_dx, inv_dy, inv_dz, ci, cj, ck, cell):
    """_cell_exit in voxels, from the direction's reciprocals (0 for a zero component): the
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
def _group_mask(block_mask):
    """Groups of GROUP^3 blocks, marked when any of their blocks is."""
    nbx, nby, nbz = block_mask.shape
    group_mask = np.zeros(((nbx + GROUP - 1) // GROUP, (nby + GROUP - 1) // GROUP, (nbz + GROUP - 1) // GROUP),
                          np.uint8)
    for i in range(nbx):
        for j in range(nby):
            for k in range(nbz):
                if block_mask[i, j, k]:
                    group_mask[i // GROUP, j // GROUP, k // GROUP] = 1
    return group_mask


@njit(**NJIT_FAST_PARALLEL_OPTIONS)
def raycast(T_V_C, x_over_z, y_over_z, tsdf, block_mask, voxel, trunc, step_factor, max_range_m):
    """March each pixel's ray to the first + -> - zero crossing of the TSDF (KinectFusion §3.5).

    Returns depth (along the optical axis), and vertices and normals in the volume frame. The step
    inside the truncation band is trunc * step_factor; unseen blocks are crossed in one jump. The
    march goes in voxels (o / voxel + t d / voxel): its samples and jumps divide nothing
    (measured: 8-10 % faster, the same maps).
    """
    h, w = y_over_z.shape[0], x_over_z.shape[0]
    nx, ny, nz = tsdf.shape
    nbx, nby, nbz = block_mask.shape
    depth = np.full((h, w), np.nan, np.float32)
    vertices = np.full((h, w, 3), np.nan, np.float32)
    normals = np.full((h, w, 3), np.nan, np.float32)
    size = np.array([nx * voxel, ny * voxel, nz * voxel])
    step_min = trunc * step_factor
    ox, oy, oz = T_V_C[0, 3], T_V_C[1, 3], T_V_C[2, 3]
    origin = np.array([ox, oy, oz])
    inv_voxel = 1.0 / voxel
    gox, goy, goz = ox * inv_voxel, oy * inv_voxel, oz * inv_voxel  # the origin in voxels
    group_mask = _group_mask(block_mask)  # empty space is crossed a group at a time
    # rows in interleaved order: a static split of prange then gives every thread rows from the
    # whole image (rays hitting the near floor are cheap, those reaching the back panel are not)
    order = np.argsort(np.arange(h) % 8, kind="mergesort")
    for n in prange(h):
        v = order[n]
        direction = np.empty(3)
        for u in range(w):
            for a in range(3):
                direction[a] = T_V_C[a, 0] * x_over_z[u] + T_V_C[a, 1] * y_over_z[v] + T_V_C[a, 2]
            # clip the ray to the volume box (parametrised by depth t)
            t_near, t_far = 0.0, max_range_m
            for a in range(3):
                if direction[a] == 0.0:
                    if origin[a] < 0.0 or origin[a] > size[a]:
                        t_near, t_far = 1.0, 0.0
                    continue
                t1 = (0.0 - origin[a]) / direction[a]
                t2 = (size[a] - origin[a]) / direction[a]
                if t1 > t2:
                    t1, t2 = t2, t1
                t_near = max(t_near, t1)
                t_far = min(t_far, t2)
            if t_near >= t_far:
                continue
            # the direction in voxels per metre of depth, and its reciprocals for the jumps
            gdx, gdy, gdz = direction[0] * inv_voxel, direction[1] * inv_voxel, direction[2] * inv_voxel
            inv_dx = 1.0 / gdx if gdx != 0.0 else 0.0
            inv_dy = 1.0 / gdy if gdy != 0.0 else 0.0
            inv_dz = 1.0 / gdz if gdz != 0.0 else 0.0
            t = t_near + 1e-6
            f_prev = np.nan
            t_prev = t
            while t < t_far:
                gx, gy, gz = gox + t * gdx, goy + t * gdy, goz + t * gdz
                bi, bj, bk = int(gx * (1.0 / BLOCK)), int(gy * (1.0 / BLOCK)), int(gz * (1.0 / BLOCK))
                if bi >= nbx or bj >= nby or bk >= nbz:
                    break
                if block_mask[bi, bj, bk] == 0:
                    # jump to where the ray leaves this block, or its whole group if that is unseen
                    cell, ci, cj, ck = BLOCK, bi, bj, bk
                    if group_mask[bi // GROUP, bj // GROUP, bk // GROUP] == 0:
                        cell, ci, cj, ck = GROUP * BLOCK, bi // GROUP, bj // GROUP, bk // GROUP
                    t_exit = min(t_far, _cell_exit_grid(gox, goy, goz, inv_dx, inv_dy, inv_dz, ci, cj, ck, cell))
                    t = max(t_exit, t) + 1e-6
                    f_prev = np.nan
                    continue
                f = _trilinear_grid(tsdf, gx, gy, gz)
                if not math.isnan(f) and not math.isnan(f_prev) and f_prev > 0.0 and f <= 0.0:
                    # regula falsi inside the bracket: the TSDF is not linear over a long step
                    t_lo, f_lo, t_hi, f_hi = t_prev, f_prev, t, f
                    t_hit = t_lo + (t_hi - t_lo) * f_lo / (f_lo - f_hi)
                    for _ in range(REFINE_STEPS):
                        f_mid = _trilinear_grid(tsdf, gox + t_hit * gdx, goy + t_hit * gdy, goz + t_hit * gdz)
                        if math.isnan(f_mid) or f_mid == 0.0:
                            break
                        if f_mid > 0.0:
                            t_lo, f_lo = t_hit, f_mid
                        else:
                            t_hi, f_hi = t_hit, f_mid
                        t_hit = t_lo + (t_hi - t_lo) * f_lo / (f_lo - f_hi)
                    hx, hy, hz = ox + t_hit * direction[0], oy + t_hit * direction[1], oz + t_hit * direction[2]
                    ok, ngx, ngy, ngz = _gradient(tsdf, hx, hy, hz, voxel)
                    if not ok:  # the hit's cell touches an unseen voxel: use the seen bracket ends
                        ok, ngx, ngy, ngz = _gradient(tsdf, ox + t_lo * direction[0], oy + t_lo * direction[1],
                                                      oz + t_lo * direction[2], voxel)
                    if not ok:
                        ok, ngx, ngy, ngz = _gradient(tsdf, ox + t_hi * direction[0], oy + t_hi * direction[1],
                                                      oz + t_hi * direction[2], voxel)
                    if ok:
                        depth[v, u] = t_hit
                        vertices[v, u, 0], vertices[v, u, 1], vertices[v, u, 2] = hx, hy, hz
                        normals[v, u, 0], normals[v, u, 1], normals[v, u, 2] = ngx, ngy, ngz
                    break
                if not math.isnan(f) and f < 0.0 and (math.isnan(f_prev) or f_prev < 0.0):
                    f_prev, t_prev = f, t  # behind a surface seen from elsewhere: no crossing here
                    t += step_min
                    continue
                if math.isnan(f) and not math.isnan(f_prev) and f_prev > 0.0 and t - t_prev > 0.25 * voxel:
                    # an unseen sliver right behind a surface: step back towards the positive sample
                    # rather than lose the bracket
                    t = t_prev + 0.5 * (t - t_prev)
                    continue
                f_prev, t_prev = f, t
                if not math.isnan(f) and f > 0.0:
                    t += max(step_min, 0.8 * f * trunc)
                else:
                    t += step_min
    return depth, vertices, normals


# --- tracking ---------------------------------------------------------------------------------

@njit(**NJIT_PARALLEL_OPTIONS)
def icp_reduce(vertices, normals, T_W_C, model_vertices, model_normals, T_P_W, fx, fy, cx, cy,
               dist_thresh, cos_angle_thresh, n_chunks, huber_delta=0.0):
    """Point-to-plane normal equations of projective frame-to-model ICP (KinectFusion §3.4).

    vertices/normals: current frame, camera frame; T_W_C: its pose estimate. model_*: raycast of the
    model from the previous pose, in the world frame W; T_P_W maps W into that previous camera.
    Returns (A 6x6, b 6, inliers, sum of squared residuals) for the update [omega, tau] applied as
    T_W_C <- exp(xi) T_W_C, with residual n . (q - p). huber_delta > 0 weights each residual by
    min(1, delta / |r|) (Huber); sse stays unweighted. Rows are split into n_chunks chunks, each
    with its own partial sums (no shared accumulators between threads), added up at the end.

    Two passes a chunk: the branchy association writes each inlier's Jacobian row, residual and
    weight to a buffer, and a straight loop over it sums the products, which LLVM vectorises
    (measured: 1.3x faster than one fused loop on 120 captured calls, same sums to 1e-14).
    """
    h, w = vertices.shape[0], vertices.shape[1]
    n_chunks = max(1, min(h, n_chunks))
    partial = np.zeros((n_chunks, 29))  # 21 upper-triangle A, 6 b, inliers, sse
    for c in prange(n_chunks):
        row_start, row_stop = c * h // n_chunks, (c + 1) * h // n_chunks
        # one small buffer a chunk: it stays in cache (one shared full-image buffer was slower)
        rows = np.empty((8, (row_stop - row_start) * w))
        n = _icp_associate(vertices, normals, T_W_C, model_vertices, model_normals, T_P_W, fx, fy, cx, cy,
                           dist_thresh, cos_angle_thresh, huber_delta, row_start, row_stop, rows)
        _icp_accumulate(rows, n, partial[c])
    total = partial.sum(axis=0)
    A = np.zeros((6, 6))
    n = 0
    for a in range(6):
        for c in range(a, 6):
            A[a, c] = total[n]
            A[c, a] = total[n]
            n += 1
    return A, total[21:27].copy(), int(total[27]), total[28]


@njit(**NJIT_FAST_OPTIONS)
def _icp_associate(vertices, normals, T_W_C, model_vertices, model_normals, T_P_W, fx, fy, cx, cy,
                   dist_thresh, cos_angle_thresh, huber_delta, row_start, row_stop, rows):
    """Write each inlier's Jacobian [p x n, n], residual and weight as a column of rows; returns the count."""
    w = vertices.shape[1]
    T_P_C = T_P_W @ T_W_C
    mh, mw = model_vertices.shape[0], model_vertices.shape[1]
    n = 0
    for v in range(row_start, row_stop):
        for u in range(w):
            if math.isnan(normals[v, u, 0]):
                continue
            cx_, cy_, cz_ = vertices[v, u, 0], vertices[v, u, 1], vertices[v, u, 2]
            # association first, straight from the camera frame; the world point only for a match
            qz = T_P_C[2, 0] * cx_ + T_P_C[2, 1] * cy_ + T_P_C[2, 2] * cz_ + T_P_C[2, 3]
            if qz <= 0.0:
                continue
            qx = T_P_C[0, 0] * cx_ + T_P_C[0, 1] * cy_ + T_P_C[0, 2] * cz_ + T_P_C[0, 3]
            qy = T_P_C[1, 0] * cx_ + T_P_C[1, 1] * cy_ + T_P_C[1, 2] * cz_ + T_P_C[1, 3]
            inv_qz = 1.0 / qz
            mu = int(math.floor(fx * qx * inv_qz + cx + 0.5))
            mv = int(math.floor(fy * qy * inv_qz + cy + 0.5))
            if mu < 0 or mu >= mw or mv < 0 or mv >= mh or math.isnan(model_normals[mv, mu, 0]):
                continue
            px = T_W_C[0, 0] * cx_ + T_W_C[0, 1] * cy_ + T_W_C[0, 2] * cz_ + T_W_C[0, 3]
            py = T_W_C[1, 0] * cx_ + T_W_C[1, 1] * cy_ + T_W_C[1, 2] * cz_ + T_W_C[1, 3]
            pz = T_W_C[2, 0] * cx_ + T_W_C[2, 1] * cy_ + T_W_C[2, 2] * cz_ + T_W_C[2, 3]
            mx, my, mz = model_vertices[mv, mu, 0], model_vertices[mv, mu, 1], model_vertices[mv, mu, 2]
            dx, dy, dz = mx - px, my - py, mz - pz
            if dx * dx + dy * dy + dz * dz > dist_thresh * dist_thresh:
                continue
            nx, ny, nz = model_normals[mv, mu, 0], model_normals[mv, mu, 1], model_normals[mv, mu, 2]
            sx, sy, sz = normals[v, u, 0], normals[v, u, 1], normals[v, u, 2]
            rnx = T_W_C[0, 0] * sx + T_W_C[0, 1] * sy + T_W_C[0, 2] * sz
            rny = T_W_C[1, 0] * sx + T_W_C[1, 1] * sy + T_W_C[1, 2] * sz
            rnz = T_W_C[2, 0] * sx + T_W_C[2, 1] * sy + T_W_C[2, 2] * sz
            if rnx * nx + rny * ny + rnz * nz < cos_angle_thresh:
                continue
            r = nx * dx + ny * dy + nz * dz
            weight = 1.0
            if huber_delta > 0.0 and abs(r) > huber_delta:
                weight = huber_delta / abs(r)
            rows[0, n] = py * nz - pz * ny
            rows[1, n] = pz * nx - px * nz
            rows[2, n] = px * ny - py * nx
            rows[3, n] = nx
            rows[4, n] = ny
            rows[5, n] = nz
            rows[6, n] = r
            rows[7, n] = weight
            n += 1
    return n


@njit(**NJIT_FAST_OPTIONS)
def _icp_accumulate(rows, n, out):
    """out[:29] += the upper triangle of sum w J J^T, sum w J r, the count and sum r^2 of rows[:, :n]."""
    # scalar accumulators: LLVM keeps them in registers (sums into `out` went through memory)
    a00 = a01 = a02 = a03 = a04 = a05 = a11 = a12 = a13 = a14 = a15 = 0.0
    a22 = a23 = a24 = a25 = a33 = a34 = a35 = a44 = a45 = a55 = 0.0
    b0 = b1 = b2 = b3 = b4 = b5 = sse = 0.0
    J0, J1, J2, J3, J4, J5, R, W = rows[0], rows[1], rows[2], rows[3], rows[4], rows[5], rows[6], rows[7]
    for m in range(n):
        j0, j1, j2, j3, j4, j5, r = J0[m], J1[m], J2[m], J3[m], J4[m], J5[m], R[m]
        w0, w1, w2, w3, w4, w5 = W[m] * j0, W[m] * j1, W[m] * j2, W[m] * j3, W[m] * j4, W[m] * j5
        a00 += w0 * j0
        a01 += w0 * j1
        a02 += w0 * j2
        a03 += w0 * j3
        a04 += w0 * j4
        a05 += w0 * j5
        a11 += w1 * j1
        a12 += w1 * j2
        a13 += w1 * j3
        a14 += w1 * j4
        a15 += w1 * j5
        a22 += w2 * j2
        a23 += w2 * j3
        a24 += w2 * j4
        a25 += w2 * j5
        a33 += w3 * j3
        a34 += w3 * j4
        a35 += w3 * j5
        a44 += w4 * j4
        a45 += w4 * j5
        a55 += w5 * j5
        b0 += w0 * r
        b1 += w1 * r
        b2 += w2 * r
        b3 += w3 * r
        b4 += w4 * r
        b5 += w5 * r
        sse += r * r
    k = 0
    for value in (a00, a01, a02, a03, a04, a05, a11, a12, a13, a14, a15, a22, a23, a24, a25, a33, a34, a35,
                  a44, a45, a55, b0, b1, b2, b3, b4, b5, float(n), sse):
        out[k] += value
        k += 1


# --- surface output ---------------------------------------------------------------------------

@njit(**NJIT_OPTIONS)
def extract_surface_points(tsdf, voxel):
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
                    ok, gx, gy, gz = _gradient(tsdf, x, y, z, voxel)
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


@njit(**NJIT_OPTIONS)
def _seen_below(block_mask):
    """Per block, the j of the nearest seen block below it in its column (same i and k), -1 if none."""
    nbx, nby, nbz = block_mask.shape
    below = np.empty(block_mask.shape, np.int32)
    for k in range(nbz):
        for i in range(nbx):
            last = -1
            for j in range(nby):
                below[i, j, k] = last
                if block_mask[i, j, k]:
                    last = j
    return below


@njit(**NJIT_OPTIONS)
def _march_front(tsdf, block_mask, group_mask, seen_below, voxel, near, T_V_P, x, z, y_front_m, step, n_steps,
                 cell_m, axis_aligned=False):
    """(y of the first surface on the line (x, z) marched from y_front along -y, or NaN; whether the
    march met a surface or free space — a seen voxel in front of any surface — before it stopped).

    Every sample inside an unseen block is NaN (all its voxels are unseen), so the march jumps to
    the first sample of its step grid beyond the block, or beyond its group where no block of the
    group is seen: the same samples, the same answer. Inside a seen block it looks up no block
    until a step before the march leaves it. axis_aligned (T_V_P a translation, so the line runs
    along the volume's -y in one column of blocks, and its 8 interpolation corners lie in 4 fixed
    voxel columns): from an unseen block it jumps to the next seen one below (seen_below); after a
    sample above `near`, the samples whose corners all lie above it change nothing but f_prev, so
    the march reads those columns' minimum voxel by voxel and interpolates again only at the last
    such sample: the same answer from a fraction of the reads."""
    f_prev = np.nan
    y_prev = y_front_m
    y_close = np.nan
    seen = False
    block_m = BLOCK * voxel
    # the line in the volume frame: p(s) = start - s * step * direction
    dx, dy, dz = T_V_P[0, 1], T_V_P[1, 1], T_V_P[2, 1]
    s = 0
    s_in_seen = -1  # samples up to this one lie in the seen block the march is in: no look-up
    while s < n_steps:
        y = y_front_m - s * step
        px = T_V_P[0, 0] * x + T_V_P[0, 1] * y + T_V_P[0, 2] * z + T_V_P[0, 3]
        py = T_V_P[1, 0] * x + T_V_P[1, 1] * y + T_V_P[1, 2] * z + T_V_P[1, 3]
        pz = T_V_P[2, 0] * x + T_V_P[2, 1] * y + T_V_P[2, 2] * z + T_V_P[2, 3]
        if s > s_in_seen:
            bi, bj, bk = int(math.floor(px / block_m)), int(math.floor(py / block_m)), int(math.floor(pz / block_m))
            if 0 <= bi < block_mask.shape[0] and 0 <= bj < block_mask.shape[1] and 0 <= bk < block_mask.shape[2]:
                if block_mask[bi, bj, bk] != 0:
                    # a step short of where the march leaves this seen block: certainly still inside
                    s_in_seen = s + int(math.floor(_cell_exit(px, py, pz, -dx, -dy, -dz, bi, bj, bk, block_m)
                                                   / step)) - 1
                else:
                    # metres along the march (direction -d) until the point leaves this block or group
                    gi, gj, gk = bi // GROUP, bj // GROUP, bk // GROUP
                    if axis_aligned:  # every block down to the next seen one in the column is unseen
                        left = py - (seen_below[bi, bj, bk] + 1) * block_m
                    elif group_mask[gi, gj, gk] == 0:
                        left = _cell_exit(px, py, pz, -dx, -dy, -dz, gi, gj, gk, GROUP * block_m)
                    else:
                        left = _cell_exit(px, py, pz, -dx, -dy, -dz, bi, bj, bk, block_m)
                    skip = max(1, int(math.floor(left / step)))
                    if not math.isnan(y_close) and y_close - (y_front_m - (s + skip - 1) * step) > cell_m:
                        return y_close, True  # the stepping march would have stopped in here
                    f_prev, y_prev = np.nan, y_front_m - (s + skip - 1) * step
                    s += skip
                    continue
        f = _trilinear(tsdf, px, py, pz, voxel)
        if not math.isnan(f) and not math.isnan(f_prev) and f_prev > 0.0 and f <= 0.0:
            return y_prev + (y - y_prev) * f_prev / (f_prev - f), True
        if not math.isnan(f) and abs(f) <= near and math.isnan(y_close):
            y_close = y
        if not math.isnan(y_close) and y_close - y > cell_m:
            return y_close, True  # close to a surface for a whole cell, never through it
        seen = seen or f > 0.0  # (NaN > 0 is False)
        f_prev, y_prev = f, y
        s += 1
        if axis_aligned and f > near and math.isnan(y_close):
            last = _last_clear_sample(tsdf, voxel, near, T_V_P, x, z, y_front_m, step, n_steps, s, px, py, pz)
            if last > s:  # samples s .. last - 1 change nothing (no crossing, nothing near, seen already):
                s = last  # the loop takes up the last of them, whose value is the next f_prev
    return y_close, seen or not math.isnan(y_close)


@njit(**NJIT_OPTIONS)
def _line_j(T_V_P, x, z, y, voxel):
    """The lower interpolation corner's j of an axis-aligned line's sample at y, as _trilinear finds it."""
    py = T_V_P[1, 0] * x + T_V_P[1, 1] * y + T_V_P[1, 2] * z + T_V_P[1, 3]
    return int(math.floor(py / voxel - 0.5))


@njit(**NJIT_OPTIONS)
def _last_clear_sample(tsdf, voxel, near, T_V_P, x, z, y_front_m, step, n_steps, s_next, px, py, pz):
    """On an axis-aligned line whose sample at (px, py, pz) interpolated above `near`: the last
    sample index from s_next on whose 8 corners all lie above near (with one TSDF unit of margin
    for rounding), so that it and every sample before it interpolate above near; < s_next if none."""
    threshold = near * TSDF_SCALE + 1.0
    i, k = int(math.floor(px / voxel - 0.5)), int(math.floor(pz / voxel - 0.5))
    j_now = int(math.floor(py / voxel - 0.5))
    j = j_now + 1  # the corners' voxel rows, downwards from the sample's upper one
    while j >= 0 and min(min(tsdf[i, j, k], tsdf[i + 1, j, k]),
                         min(tsdf[i, j, k + 1], tsdf[i + 1, j, k + 1])) > threshold:
        j -= 1
    j_clear = j + 1  # a sample is clear when its lower corner row is j_clear or above (its upper one is then too)
    if j_clear > j_now:
        return -1
    # the rows fall as the samples go: find the last sample whose lower row is still >= j_clear
    last = s_next
    if _line_j(T_V_P, x, z, y_front_m - last * step, voxel) < j_clear:
        return -1
    stride = 8
    while stride:
        while last + stride < n_steps and _line_j(T_V_P, x, z, y_front_m - (last + stride) * step, voxel) >= j_clear:
            last += stride
        stride //= 2
    return last


@njit(**NJIT_PARALLEL_OPTIONS)
def front_projection(tsdf, block_mask, voxel, trunc, T_V_P, i_min, k_min, n_x, n_z, y_front_m, y_back_m, cell_m,
                     skip_clear=True):
    """Orthographic projection of the TSDF from the compartment's front side (the direct method).

    Each projection cell (i', j') is the column x in [(i' + i_min) c, (i' + i_min + 1) c), z likewise,
    of the compartment frame P (T_V_P maps it into the volume). Five lines along -y sample it (its
    centre and 0.45 c towards each side in x and z); on each, the surface is where it first crosses
    + -> -, or where it first comes within half a cell of a surface it never crosses (a board lying
    on the cell's face, as the floor does at z = -z_end). The front-most of the five is the cell's
    first surface, as Alg. 2 counts a voxel that holds any surface point. Returns its y (NaN: none)
    and whether any of the five lines met a surface or free space (False: the scan never observed the
    cell, or saw only the inside of a solid there).
    """
    y_hit = np.full((n_x, n_z), np.nan)
    observed = np.zeros((n_x, n_z), np.bool_)
    step = 0.5 * voxel
    near = 0.5 * cell_m / trunc  # half a cell, in TSDF units
    n_steps = int(math.ceil((y_front_m - y_back_m) / step)) + 1
    group_mask = _group_mask(block_mask)
    offsets = np.array([[0.0, 0.0], [-0.45, 0.0], [0.45, 0.0], [0.0, -0.45], [0.0, 0.45]])
    # T_V_P a pure translation (KinectFusion's compartment frame is its world frame): lines skip
    # their clear stretches and unseen blocks (_march_front; skip_clear=False only to test that it
    # changes nothing)
    axis_aligned = skip_clear
    for a in range(3):
        for b in range(3):
            axis_aligned = axis_aligned and T_V_P[a, b] == (1.0 if a == b else 0.0)
    seen_below = _seen_below(block_mask) if axis_aligned else np.zeros((0, 0, 0), np.int32)
    for ii in prange(n_x):
        for kk in range(n_z):
            best = np.nan
            for o in range(offsets.shape[0]):
                x = (ii + i_min + 0.5 + offsets[o, 0]) * cell_m
                z = (kk + k_min + 0.5 + offsets[o, 1]) * cell_m
                y, seen = _march_front(tsdf, block_mask, group_mask, seen_below, voxel, near, T_V_P, x, z,
                                       y_front_m, step, n_steps, cell_m, axis_aligned)
                observed[ii, kk] = observed[ii, kk] or seen
                if not math.isnan(y) and (math.isnan(best) or y > best):
                    best = y
            y_hit[ii, kk] = best
    return y_hit, observed
