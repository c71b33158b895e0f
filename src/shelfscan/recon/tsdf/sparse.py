"""The block-sparse TSDF volume: voxels exist only in the 8^3 blocks that a frame's truncation band
(or carving) reaches, as in Open3D's VoxelBlockGrid, InfiniTAM and voxblox. Blocks live in a pool
(tsdf[slot, k, j, i], x fastest inside a block, as in the dense volume); a block index grid over the
scene's bounding box of blocks maps (bi, bj, bk) to a slot (NO_BLOCK: none). The index costs 5 bytes
a block (1/300 of the block it points to), so unbounded, it grows with the scene at little cost,
while memory follows the surface seen, not the box around it. Bounded (a `bound_voxels` cube), it
never grows and what lies outside is not integrated.

Same voxel lattice, samplers and update rule as the dense volume (recon.tsdf._sampling, integrate,
raycast), so the same frames give the same TSDF (tests/test_sparse.py).
"""

from __future__ import annotations

import copy
import math

import numpy as np
from numba import njit, prange

from shelfscan import geometry
from shelfscan._numba import NJIT_FAST_OPTIONS, NJIT_FAST_PARALLEL_OPTIONS, NJIT_OPTIONS
from shelfscan.errors import ConfigError
from shelfscan.geometry import PinholeCamera
from shelfscan.recon import _checks
from shelfscan.recon.tsdf import integrate as _integrate
from shelfscan.recon.tsdf._sampling import BLOCK, GROUP, TSDF_SCALE, UNSEEN, cell_exit_grid
from shelfscan.recon.tsdf.raycast import REFINE_STEPS
from shelfscan.recon.tsdf.volume import BYTES_PER_VOXEL

NO_BLOCK = -1
BLOCK_BYTES = BLOCK**3 * BYTES_PER_VOXEL
INDEX_BYTES_PER_BLOCK = 5  # int32 slot + uint8 "allocated" mirror (the carving and the raycast's jumps read it)
# an unbounded index grows this much beyond what a frame needs (at least), so that it grows seldom
GROWTH_SLACK_M = 2.0
GROWTH_SAMPLE_STRIDE_PX = 8  # the depth pixels whose points decide the extent a frame needs
MESH_CHUNK_VOXELS = 64  # marching cubes runs over chunks of this edge (a dense copy of each)


# Kernels read the pool through its flat view (tsdf.reshape(-1)): voxel (li, lj, lk) of slot s at
# s * BLOCK^3 + (lk * BLOCK + lj) * BLOCK + li; one unsigned index, no wrap-around check
STRIDE_J, STRIDE_K, STRIDE_SLOT = BLOCK, BLOCK * BLOCK, BLOCK**3
LOCAL = BLOCK - 1  # i & LOCAL: the index inside a block (BLOCK is a power of two)
SHIFT = 3  # i >> SHIFT: the block (floor division by BLOCK, negative numbers included)
assert 1 << SHIFT == BLOCK


@njit(**NJIT_FAST_OPTIONS)
def _slot(index, bi, bj, bk):
    """The slot of block (bi, bj, bk); NO_BLOCK outside the index or where none is allocated."""
    if bi < 0 or bj < 0 or bk < 0 or bi >= index.shape[0] or bj >= index.shape[1] or bk >= index.shape[2]:
        return NO_BLOCK
    return index[np.uintp(bi), np.uintp(bj), np.uintp(bk)]


@njit(**NJIT_FAST_OPTIONS)
def _at(flat, slot, li, lj, lk):
    return flat[np.uintp(slot * STRIDE_SLOT + lk * STRIDE_K + lj * STRIDE_J + li)]


@njit(**NJIT_FAST_OPTIONS)
def _voxel(index, flat, i, j, k):
    """TSDF value of voxel (i, j, k); UNSEEN outside the index or in an unallocated block."""
    slot = _slot(index, i >> SHIFT, j >> SHIFT, k >> SHIFT)
    return UNSEEN if slot < 0 else _at(flat, slot, i & LOCAL, j & LOCAL, k & LOCAL)


@njit(**NJIT_FAST_OPTIONS, inline="always")
def _cell(index, flat, gx, gy, gz):
    """The trilinear cell around a point given in voxels: (ok, fractions, 8 corner values v_ijk);
    not ok if any corner is unseen. A cell inside one block takes one index look-up; one across
    block faces one a block it touches."""
    gx, gy, gz = gx - 0.5, gy - 0.5, gz - 0.5
    i, j, k = int(math.floor(gx)), int(math.floor(gy)), int(math.floor(gz))
    fx_, fy_, fz_ = gx - i, gy - j, gz - k
    li, lj, lk = i & LOCAL, j & LOCAL, k & LOCAL
    bi, bj, bk = i >> SHIFT, j >> SHIFT, k >> SHIFT
    s000 = _slot(index, bi, bj, bk)
    if s000 < 0:
        return False, 0.0, 0.0, 0.0, 0, 0, 0, 0, 0, 0, 0, 0
    if li != LOCAL and lj != LOCAL and lk != LOCAL:  # the cell lies inside one block
        base = np.uintp(s000 * STRIDE_SLOT + lk * STRIDE_K + lj * STRIDE_J + li)
        v000, v100 = flat[base], flat[base + 1]
        v010, v110 = flat[base + STRIDE_J], flat[base + STRIDE_J + 1]
        v001, v101 = flat[base + STRIDE_K], flat[base + STRIDE_K + 1]
        v011, v111 = flat[base + STRIDE_K + STRIDE_J], flat[base + STRIDE_K + STRIDE_J + 1]
    else:
        # the far corners' block and local index per axis: the next block where the cell crosses its face
        ci, cj, ck = li == LOCAL, lj == LOCAL, lk == LOCAL
        li1, lj1, lk1 = (li + 1) & LOCAL, (lj + 1) & LOCAL, (lk + 1) & LOCAL
        s100 = _slot(index, bi + 1, bj, bk) if ci else s000
        s010 = _slot(index, bi, bj + 1, bk) if cj else s000
        s001 = _slot(index, bi, bj, bk + 1) if ck else s000
        s110 = _slot(index, bi + 1, bj + 1, bk) if ci and cj else (s100 if ci else s010)
        s101 = _slot(index, bi + 1, bj, bk + 1) if ci and ck else (s100 if ci else s001)
        s011 = _slot(index, bi, bj + 1, bk + 1) if cj and ck else (s010 if cj else s001)
        if ci and cj and ck:
            s111 = _slot(index, bi + 1, bj + 1, bk + 1)
        elif ci and cj:
            s111 = s110
        elif ci and ck:
            s111 = s101
        elif cj and ck:
            s111 = s011
        else:
            s111 = s100 if ci else (s010 if cj else s001)
        if min(min(min(s100, s010), min(s001, s110)), min(min(s101, s011), s111)) < 0:
            return False, 0.0, 0.0, 0.0, 0, 0, 0, 0, 0, 0, 0, 0
        v000, v100 = _at(flat, s000, li, lj, lk), _at(flat, s100, li1, lj, lk)
        v010, v110 = _at(flat, s010, li, lj1, lk), _at(flat, s110, li1, lj1, lk)
        v001, v101 = _at(flat, s001, li, lj, lk1), _at(flat, s101, li1, lj, lk1)
        v011, v111 = _at(flat, s011, li, lj1, lk1), _at(flat, s111, li1, lj1, lk1)
    if min(min(min(v000, v001), min(v010, v011)), min(min(v100, v101), min(v110, v111))) == UNSEEN:
        return False, 0.0, 0.0, 0.0, 0, 0, 0, 0, 0, 0, 0, 0
    return True, fx_, fy_, fz_, v000, v001, v010, v011, v100, v101, v110, v111


@njit(**NJIT_FAST_OPTIONS, inline="always")
def _trilinear(index, flat, gx, gy, gz):
    """TSDF at a point given in voxels (NaN if a corner is unseen): _sampling.trilinear_grid's twin."""
    ok, fx_, fy_, fz_, v000, v001, v010, v011, v100, v101, v110, v111 = _cell(index, flat, gx, gy, gz)
    if not ok:
        return np.nan
    c00 = v000 * (1 - fx_) + v100 * fx_
    c01 = v001 * (1 - fx_) + v101 * fx_
    c10 = v010 * (1 - fx_) + v110 * fx_
    c11 = v011 * (1 - fx_) + v111 * fx_
    c0 = c00 * (1 - fy_) + c10 * fy_
    c1 = c01 * (1 - fy_) + c11 * fy_
    return (c0 * (1 - fz_) + c1 * fz_) / TSDF_SCALE


@njit(**NJIT_FAST_OPTIONS)
def _gradient(index, flat, x, y, z, voxel):
    """(ok, unit gradient of the trilinear cell at a point in metres): _sampling.gradient's twin."""
    ok, fx_, fy_, fz_, v000, v001, v010, v011, v100, v101, v110, v111 = _cell(
        index, flat, x / voxel, y / voxel, z / voxel
    )
    if not ok:
        return False, 0.0, 0.0, 0.0
    corners = (v000, v001, v010, v011, v100, v101, v110, v111)  # index 4 di + 2 dj + dk
    gx = gy = gz = 0.0
    for di in range(2):
        wx, dwx = (fx_, 1.0) if di else (1.0 - fx_, -1.0)
        for dj in range(2):
            wy, dwy = (fy_, 1.0) if dj else (1.0 - fy_, -1.0)
            for dk in range(2):
                wz, dwz = (fz_, 1.0) if dk else (1.0 - fz_, -1.0)
                value = np.float64(corners[4 * di + 2 * dj + dk])
                gx += dwx * wy * wz * value
                gy += wx * dwy * wz * value
                gz += wx * wy * dwz * value
    norm = math.sqrt(gx * gx + gy * gy + gz * gz)
    if not norm > 0.0:
        return False, 0.0, 0.0, 0.0
    return True, gx / norm, gy / norm, gz / norm


@njit(**NJIT_FAST_PARALLEL_OPTIONS)
def _integrate_pool(depth, fx, fy, cx, cy, T_S_V, voxel, trunc, trunc_behind, max_weight, blocks, slots, tsdf, weight):
    """integrate._integrate_blocks over pool blocks: block n = blocks[n] (index coordinates) lives at
    slots[n]. The same update rule, voxel for voxel."""
    h, w = depth.shape
    depth_flat = depth.ravel()
    per_block = np.zeros(blocks.shape[0], np.int64)
    for b in prange(blocks.shape[0]):
        pixel = np.empty(BLOCK, np.int64)
        z_cam = np.empty(BLOCK)
        updated = 0
        slot = slots[b]
        i0, j0, k0 = blocks[b, 0] * BLOCK, blocks[b, 1] * BLOCK, blocks[b, 2] * BLOCK
        for lk in range(BLOCK):
            z = (k0 + lk + 0.5) * voxel
            for lj in range(BLOCK):
                y = (j0 + lj + 0.5) * voxel
                bx = T_S_V[0, 2] * z + T_S_V[0, 1] * y + T_S_V[0, 3]
                by = T_S_V[1, 2] * z + T_S_V[1, 1] * y + T_S_V[1, 3]
                bz = T_S_V[2, 2] * z + T_S_V[2, 1] * y + T_S_V[2, 3]
                for n in range(BLOCK):
                    x = (i0 + n + 0.5) * voxel
                    pz = bz + T_S_V[2, 0] * x
                    u = math.floor(fx * (bx + T_S_V[0, 0] * x) / pz + cx + 0.5)
                    v = math.floor(fy * (by + T_S_V[1, 0] * x) / pz + cy + 0.5)
                    inside = (pz > 0.0) & (u >= 0.0) & (u < w) & (v >= 0.0) & (v < h)
                    pixel[n] = int(v) * w + int(u) if inside else -1
                    z_cam[n] = pz
                for n in range(BLOCK):
                    if pixel[n] < 0:
                        continue
                    d = depth_flat[pixel[n]]
                    if not (d > 0.0):
                        continue
                    sdf = d - z_cam[n]
                    if sdf < -trunc_behind:
                        continue
                    value = min(1.0, sdf / trunc)
                    old = tsdf[slot, lk, lj, n]
                    w_old = 0.0 if old == UNSEEN else np.float64(weight[slot, lk, lj, n])
                    mean = (old / TSDF_SCALE * w_old + value) / (w_old + 1.0)
                    tsdf[slot, lk, lj, n] = np.int16(round(mean * TSDF_SCALE))
                    weight[slot, lk, lj, n] = np.uint8(min(w_old + 1.0, max_weight))
                    updated += 1
        per_block[b] = updated
    return per_block.sum()


@njit(**NJIT_OPTIONS)
def _groups(allocated):
    nbx, nby, nbz = allocated.shape
    groups = np.zeros(((nbx + GROUP - 1) // GROUP, (nby + GROUP - 1) // GROUP, (nbz + GROUP - 1) // GROUP), np.uint8)
    for i in range(nbx):
        for j in range(nby):
            for k in range(nbz):
                if allocated[i, j, k]:
                    groups[i // GROUP, j // GROUP, k // GROUP] = 1
    return groups


@njit(**NJIT_FAST_PARALLEL_OPTIONS)
def _raycast(T_V_S, x_over_z, y_over_z, index, allocated, flat, voxel, trunc, step_factor, max_range_m):
    """raycast._raycast over the pool: the same march, jumps over unallocated blocks and groups,
    regula falsi and normals, reading voxels through the index."""
    h, w = y_over_z.shape[0], x_over_z.shape[0]
    nbx, nby, nbz = index.shape
    depth = np.full((h, w), np.nan, np.float32)
    vertices = np.full((h, w, 3), np.nan, np.float32)
    normals = np.full((h, w, 3), np.nan, np.float32)
    size = np.array([nbx * BLOCK * voxel, nby * BLOCK * voxel, nbz * BLOCK * voxel])
    step_min = trunc * step_factor
    ox, oy, oz = T_V_S[0, 3], T_V_S[1, 3], T_V_S[2, 3]
    origin = np.array([ox, oy, oz])
    inv_voxel = 1.0 / voxel
    gox, goy, goz = ox * inv_voxel, oy * inv_voxel, oz * inv_voxel
    group_mask = _groups(allocated)
    order = np.argsort(np.arange(h) % 8, kind="mergesort")
    for n in prange(h):
        v = order[n]
        direction = np.empty(3)
        for u in range(w):
            for a in range(3):
                direction[a] = T_V_S[a, 0] * x_over_z[u] + T_V_S[a, 1] * y_over_z[v] + T_V_S[a, 2]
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
                if allocated[bi, bj, bk] == 0:
                    cell, ci, cj, ck = BLOCK, bi, bj, bk
                    if group_mask[bi // GROUP, bj // GROUP, bk // GROUP] == 0:
                        cell, ci, cj, ck = GROUP * BLOCK, bi // GROUP, bj // GROUP, bk // GROUP
                    t_exit = min(t_far, cell_exit_grid(gox, goy, goz, inv_dx, inv_dy, inv_dz, ci, cj, ck, cell))
                    t = max(t_exit, t) + 1e-6
                    f_prev = np.nan
                    continue
                f = _trilinear(index, flat, gx, gy, gz)
                if not math.isnan(f) and not math.isnan(f_prev) and f_prev > 0.0 and f <= 0.0:
                    t_lo, f_lo, t_hi, f_hi = t_prev, f_prev, t, f
                    t_hit = t_lo + (t_hi - t_lo) * f_lo / (f_lo - f_hi)
                    for _ in range(REFINE_STEPS):
                        f_mid = _trilinear(index, flat, gox + t_hit * gdx, goy + t_hit * gdy, goz + t_hit * gdz)
                        if math.isnan(f_mid) or f_mid == 0.0:
                            break
                        if f_mid > 0.0:
                            t_lo, f_lo = t_hit, f_mid
                        else:
                            t_hi, f_hi = t_hit, f_mid
                        t_hit = t_lo + (t_hi - t_lo) * f_lo / (f_lo - f_hi)
                    hx, hy, hz = ox + t_hit * direction[0], oy + t_hit * direction[1], oz + t_hit * direction[2]
                    ok, ngx, ngy, ngz = _gradient(index, flat, hx, hy, hz, voxel)
                    if not ok:
                        ok, ngx, ngy, ngz = _gradient(
                            index,
                            flat,
                            ox + t_lo * direction[0],
                            oy + t_lo * direction[1],
                            oz + t_lo * direction[2],
                            voxel,
                        )
                    if not ok:
                        ok, ngx, ngy, ngz = _gradient(
                            index,
                            flat,
                            ox + t_hi * direction[0],
                            oy + t_hi * direction[1],
                            oz + t_hi * direction[2],
                            voxel,
                        )
                    if ok:
                        depth[v, u] = t_hit
                        vertices[v, u, 0], vertices[v, u, 1], vertices[v, u, 2] = hx, hy, hz
                        normals[v, u, 0], normals[v, u, 1], normals[v, u, 2] = ngx, ngy, ngz
                    break
                if not math.isnan(f) and f < 0.0 and (math.isnan(f_prev) or f_prev < 0.0):
                    f_prev, t_prev = f, t
                    t += step_min
                    continue
                if math.isnan(f) and not math.isnan(f_prev) and f_prev > 0.0 and t - t_prev > 0.25 * voxel:
                    t = t_prev + 0.5 * (t - t_prev)
                    continue
                f_prev, t_prev = f, t
                if not math.isnan(f) and f > 0.0:
                    t += max(step_min, 0.8 * f * trunc)
                else:
                    t += step_min
    return depth, vertices, normals


@njit(**NJIT_OPTIONS)
def _surface_points(index, coords, count, flat, voxel):
    """surface._surface_points over the allocated blocks (slot order, then x fastest)."""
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
                        other = _voxel(index, flat, i + (a == 0), j + (a == 1), k + (a == 2))
                        if other == UNSEEN:
                            continue
                        f1 = other / TSDF_SCALE
                        if (f0 > 0.0) == (f1 > 0.0) or f0 == f1:
                            continue
                        s = f0 / (f0 - f1)
                        x = (i + 0.5 + s * (a == 0)) * voxel
                        y = (j + 0.5 + s * (a == 1)) * voxel
                        z = (k + 0.5 + s * (a == 2)) * voxel
                        ok, gx, gy, gz = _gradient(index, flat, x, y, z, voxel)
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
def _dense_window(index, flat, lo, shape):
    """A dense copy (x first, UNSEEN where no block) of voxels [lo, lo + shape)."""
    out = np.empty((shape[0], shape[1], shape[2]), np.int16)
    for i in range(shape[0]):
        for j in range(shape[1]):
            for k in range(shape[2]):
                out[i, j, k] = _voxel(index, flat, lo[0] + i, lo[1] + j, lo[2] + k)
    return out


class SparseTsdfVolume:
    """A block-sparse TSDF whose frame V (the index grid's low corner) sits at T_M_V in the model
    frame M. Unbounded (bound_voxels None) the index grows, in whole blocks, wherever a frame's
    surface band or camera falls outside it; block memory is capped at max_grid_bytes."""

    def __init__(
        self,
        T_M_V: np.ndarray,
        *,
        voxel_size_m: float,
        truncation_m: float,
        truncation_behind_m: float,
        max_weight: int,
        raycast_step_factor: float,
        free_space_carving: bool,
        max_grid_bytes: int,
        start_voxels: tuple[int, int, int],
        bounded: bool,
    ) -> None:
        self.voxel = voxel_size_m
        self.trunc = truncation_m
        self.trunc_behind = truncation_behind_m
        self.max_weight = max_weight
        self.raycast_step_factor = raycast_step_factor
        self.free_space_carving = free_space_carving
        self.max_grid_bytes = max_grid_bytes
        self.bounded = bounded
        self.T_M_V = np.asarray(T_M_V, float)
        self.T_V_M = geometry.inverse(self.T_M_V)
        self.times_grown = 0
        self.budget_reached: str | None = None  # why blocks stopped being added, once they did
        index_shape = tuple(-(-int(n) // BLOCK) for n in start_voxels)
        index_bytes = int(np.prod(index_shape)) * INDEX_BYTES_PER_BLOCK
        if index_bytes + BLOCK_BYTES > max_grid_bytes:
            raise ConfigError(
                f"voxel_size_m={self.voxel}: the block index alone for {start_voxels[0]}x{start_voxels[1]}x"
                f"{start_voxels[2]} voxels is {index_bytes / 2**30:.2f} GiB, above max_grid_bytes "
                f"({max_grid_bytes / 2**30:.2f} GiB)"
            )
        self.index = np.full(index_shape, NO_BLOCK, np.int32)
        self.allocated = np.zeros(index_shape, np.uint8)
        self.count = 0  # blocks in use: slots [0, count)
        self.tsdf = np.empty((0, BLOCK, BLOCK, BLOCK), np.int16)
        self.weight = np.empty((0, BLOCK, BLOCK, BLOCK), np.uint8)
        self.coords = np.empty((0, 3), np.int64)  # each slot's block, in index coordinates
        self._updates = 0
        self._surface: tuple[int, np.ndarray, np.ndarray] | None = None

    @classmethod
    def for_params(cls, T_M_V: np.ndarray, start_voxels, params, *, bounded: bool) -> SparseTsdfVolume:
        """A volume under a TSDF approach's parameter record: bounded, to start_voxels for good."""
        return cls(
            T_M_V,
            voxel_size_m=params.voxel_size_m,
            truncation_m=params.truncation_distance_m,
            truncation_behind_m=params.truncation_behind_fraction * params.truncation_distance_m,
            max_weight=params.max_weight,
            raycast_step_factor=params.raycast_step_factor,
            free_space_carving=params.free_space_carving,
            max_grid_bytes=params.max_grid_bytes,
            start_voxels=tuple(start_voxels),
            bounded=bounded,
        )

    @property
    def dims(self) -> tuple[int, int, int]:
        """The index grid's extent in voxels."""
        return tuple(int(n) * BLOCK for n in self.index.shape)

    @property
    def nbytes(self) -> int:
        """Bytes of the blocks in use and of the index."""
        return self.count * BLOCK_BYTES + self.index.nbytes + self.allocated.nbytes

    def summary(self) -> dict:
        return {
            "layout": "block-sparse",
            "bounded": self.bounded,
            "blocks": self.count,
            "block_edge_voxels": BLOCK,
            "bytes": self.nbytes,
            "index_voxels": list(self.dims),
            "times_grown": self.times_grown,
            "budget_reached": self.budget_reached,
        }

    def copy(self) -> SparseTsdfVolume:
        twin = copy.copy(self)
        for name in ("index", "allocated", "tsdf", "weight", "coords"):
            setattr(twin, name, getattr(self, name).copy())
        return twin

    def reset(self) -> None:
        self.index.fill(NO_BLOCK)
        self.allocated.fill(0)
        self.count = 0
        self._updates += 1

    def dense(self) -> tuple[np.ndarray, np.ndarray]:
        """(tsdf, weight) as dense arrays over the index grid (tests and small volumes only)."""
        tsdf = _dense_window(self.index, self.tsdf.reshape(-1), np.zeros(3, np.int64), np.array(self.dims, np.int64))
        weight = np.zeros(self.dims, np.uint8)
        for slot in range(self.count):
            i, j, k = self.coords[slot] * BLOCK
            weight[i : i + BLOCK, j : j + BLOCK, k : k + BLOCK] = self.weight[slot].transpose(2, 1, 0)
        return tsdf, weight

    def _needed_blocks(self, depth_m: np.ndarray, camera: PinholeCamera, T_V_S: np.ndarray) -> np.ndarray | None:
        """(2, 3) block indices [lo, hi) that a frame's surface band and its camera span in V, from
        every GROWTH_SAMPLE_STRIDE_PX-th pixel (None: no depth)."""
        s = GROWTH_SAMPLE_STRIDE_PX
        x_over_z, y_over_z = camera.rays()
        z = depth_m[::s, ::s]
        valid = np.isfinite(z) & (z > 0)
        if not valid.any():
            return None
        columns, rows = np.broadcast_arrays(x_over_z[None, ::s], y_over_z[::s, None])
        z = z[valid].astype(np.float64)
        points = np.column_stack([columns[valid] * z, rows[valid] * z, z])
        points = np.vstack([points @ T_V_S[:3, :3].T + T_V_S[:3, 3], T_V_S[:3, 3]])
        block_m = BLOCK * self.voxel
        lo = np.floor((points.min(axis=0) - self.trunc) / block_m)
        hi = np.floor((points.max(axis=0) + self.trunc) / block_m) + 1
        return np.array([lo, hi], np.int64)

    def _grow_index(self, extent: np.ndarray) -> None:
        """Extend the index grid to cover extent (block indices [lo, hi)) with GROWTH_SLACK_M more;
        blocks stay in their slots, only their index coordinates move."""
        shape = np.array(self.index.shape)
        lo, hi = extent
        if (lo >= 0).all() and (hi <= shape).all():
            return
        slack = int(np.ceil(GROWTH_SLACK_M / (BLOCK * self.voxel)))
        new_lo = np.where(lo < 0, lo - slack, 0)
        new_hi = np.where(hi > shape, hi + slack, shape)
        new_shape = new_hi - new_lo
        index_bytes = int(np.prod(new_shape)) * INDEX_BYTES_PER_BLOCK
        if index_bytes + self.count * BLOCK_BYTES > self.max_grid_bytes:
            self._budget(f"the block index for the next extent ({index_bytes / 2**30:.2f} GiB)")
            return
        offset = -new_lo
        window = tuple(slice(int(o), int(o) + int(n)) for o, n in zip(offset, shape))
        index = np.full(tuple(int(n) for n in new_shape), NO_BLOCK, np.int32)
        index[window] = self.index
        allocated = np.zeros(index.shape, np.uint8)
        allocated[window] = self.allocated
        self.index, self.allocated = index, allocated
        self.coords[: self.count] += offset
        self.T_M_V = self.T_M_V @ geometry.transform(None, -offset * BLOCK * self.voxel)
        self.T_V_M = geometry.inverse(self.T_M_V)
        self.times_grown += 1

    def _budget(self, what: str) -> None:
        if self.budget_reached is None:
            self.budget_reached = (
                f"the volume stopped adding blocks at {self.count} blocks ({self.nbytes / 2**30:.2f} GiB): {what} "
                f"would pass max_grid_bytes ({self.max_grid_bytes / 2**30:.2f} GiB); what lies outside is not "
                "integrated"
            )

    def _allocate(self, blocks: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(blocks, slots) of the listed blocks, allocating those without a slot within the budget
        (the rest are dropped from the list; budget_reached says so)."""
        slots = self.index[blocks[:, 0], blocks[:, 1], blocks[:, 2]]
        new = np.flatnonzero(slots < 0)
        if new.size:
            room = (self.max_grid_bytes - self.nbytes) // BLOCK_BYTES
            if new.size > room:
                self._budget(f"{new.size} more blocks")
                new = new[: max(room, 0)]  # the others keep no slot and are left out below
            need = self.count + new.size
            if need > len(self.tsdf):
                self._reserve(need)
            fresh = np.arange(self.count, need, dtype=np.int32)
            chosen = blocks[new]
            self.index[chosen[:, 0], chosen[:, 1], chosen[:, 2]] = fresh
            self.allocated[chosen[:, 0], chosen[:, 1], chosen[:, 2]] = 1
            self.coords[self.count : need] = chosen
            self.tsdf[self.count : need] = UNSEEN
            self.weight[self.count : need] = 0
            self.count = need
            slots = self.index[blocks[:, 0], blocks[:, 1], blocks[:, 2]]
        taken = slots >= 0
        return np.ascontiguousarray(blocks[taken]), np.ascontiguousarray(slots[taken].astype(np.int64))

    def _reserve(self, blocks: int) -> None:
        """Pool capacity for at least `blocks` (grown by half again, as far as the budget allows)."""
        cap_budget = max(blocks, (self.max_grid_bytes - self.index.nbytes - self.allocated.nbytes) // BLOCK_BYTES)
        capacity = int(min(max(blocks, int(1.5 * len(self.tsdf)), 4096), cap_budget))
        for name, dtype in (("tsdf", np.int16), ("weight", np.uint8)):
            grown = np.empty((capacity, BLOCK, BLOCK, BLOCK), dtype)
            grown[: self.count] = getattr(self, name)[: self.count]
            setattr(self, name, grown)
        coords = np.empty((capacity, 3), np.int64)
        coords[: self.count] = self.coords[: self.count]
        self.coords = coords

    def integrate(self, depth_m: np.ndarray, camera: PinholeCamera, T_M_S: np.ndarray) -> int:
        """One depth image seen from T_M_S; returns how many voxels it updated."""
        self._updates += 1
        if not self.bounded:
            extent = self._needed_blocks(depth_m, camera, self.T_V_M @ T_M_S)
            if extent is not None:
                self._grow_index(extent)
        T_V_S = self.T_V_M @ T_M_S
        frame_blocks = np.zeros_like(self.allocated)
        stride = min(4, max(1, int(0.5 * BLOCK * self.voxel * camera.fx / 1.0)))
        _integrate.mark_band_blocks(
            depth_m=depth_m,
            camera=camera,
            T_V_S=T_V_S,
            voxel_size_m=self.voxel,
            truncation_m=self.trunc,
            truncation_behind_m=self.trunc_behind,
            stride=stride,
            block_mask=frame_blocks,
        )
        if self.free_space_carving:
            _integrate.mark_seen_in_front(
                depth_m=depth_m,
                camera=camera,
                T_V_S=T_V_S,
                voxel_size_m=self.voxel,
                truncation_m=self.trunc,
                stride=2 * stride,
                blocks_seen=self.allocated,
                block_mask=frame_blocks,
            )
        blocks, slots = self._allocate(_integrate.marked_blocks(block_mask=frame_blocks))
        return int(
            _integrate_pool(
                depth_m,
                camera.fx,
                camera.fy,
                camera.cx,
                camera.cy,
                geometry.inverse(T_V_S),
                self.voxel,
                self.trunc,
                self.trunc_behind,
                float(self.max_weight),
                blocks,
                slots,
                self.tsdf,
                self.weight,
            )
        )

    def raycast(self, camera: PinholeCamera, T_M_S: np.ndarray, max_range_m: float = 10.0):
        """(depth, vertices, normals) seen from T_M_S; vertices and normals in the model frame M."""
        if not 0.0 < self.raycast_step_factor <= 1.0:
            raise ValueError(f"step_factor must be in (0, 1], got {self.raycast_step_factor}")
        x_over_z, y_over_z = camera.rays()
        depth, vertices, normals = _raycast(
            _checks.transform(self.T_V_M @ T_M_S, "T_V_S"),
            x_over_z,
            y_over_z,
            self.index,
            self.allocated,
            self.tsdf.reshape(-1),
            self.voxel,
            self.trunc,
            float(self.raycast_step_factor),
            _checks.positive(max_range_m, "max_range_m"),
        )
        R, t = self.T_M_V[:3, :3].astype(np.float32), self.T_M_V[:3, 3].astype(np.float32)
        return depth, vertices @ R.T + t, normals @ R.T

    def surface_points(self) -> tuple[np.ndarray, np.ndarray]:
        """Zero crossings (model frame M) with unit normals out of the surface; cached per state."""
        if self._surface is None or self._surface[0] != self._updates:
            points, normals = _surface_points(self.index, self.coords, self.count, self.tsdf.reshape(-1), self.voxel)
            points = points @ self.T_M_V[:3, :3].T + self.T_M_V[:3, 3]
            normals = normals @ self.T_M_V[:3, :3].T
            points.flags.writeable = normals.flags.writeable = False
            self._surface = (self._updates, points, normals)
        return self._surface[1], self._surface[2]

    def surface_mesh(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(vertices, triangles, unit vertex normals), model frame M: marching cubes (scikit-image)
        chunk by chunk (MESH_CHUNK_VOXELS, a dense copy of each with two voxels around it), with the
        dense volume's rule: a cube with an unseen voxel within one voxel of a corner has no surface.
        Each cube belongs to one chunk; vertices on a chunk's faces appear in both chunks."""
        from scipy import ndimage
        from skimage.measure import marching_cubes

        all_vertices, all_triangles, all_normals, offset = [], [], [], 0
        c = MESH_CHUNK_VOXELS
        chunks = np.unique(self.coords[: self.count] * BLOCK // c, axis=0)
        v = self.voxel
        for chunk in chunks:
            lo = chunk * c
            # scikit-image takes a cube from its mask at the cube's high corner: this chunk's cubes have
            # it in [lo, lo + c), so they span voxels [lo - 1, lo + c), and the erosion needs one more
            window = _dense_window(self.index, self.tsdf.reshape(-1), lo - 2, np.full(3, c + 3, np.int64))
            seen_wide = window != UNSEEN
            mask = ndimage.binary_erosion(seen_wide, structure=np.ones((3, 3, 3), bool), border_value=0)[
                1:-1, 1:-1, 1:-1
            ]
            seen = seen_wide[1:-1, 1:-1, 1:-1]
            mask[0, :, :] = mask[:, 0, :] = mask[:, :, 0] = False  # those cubes are the chunk's below
            values = np.where(seen, window[1:-1, 1:-1, 1:-1] / np.float32(TSDF_SCALE), np.float32(1.0)).astype(
                np.float32
            )
            if not mask.any() or values[mask].min() > 0 or values[mask].max() < 0:
                continue
            try:
                vertices, triangles, normals, _ = marching_cubes(values, level=0.0, spacing=(v, v, v), mask=mask)
            except RuntimeError:  # scikit-image's "no surface found" in the masked cubes
                continue
            all_vertices.append(vertices + (lo - 0.5) * v)  # index 0 is voxel lo - 1, centre (lo - .5) v
            all_triangles.append(triangles.astype(np.int64) + offset)
            all_normals.append(normals)
            offset += len(vertices)
        if not all_vertices:
            return np.zeros((0, 3)), np.zeros((0, 3), np.int64), np.zeros((0, 3))
        vertices, triangles, normals = (np.concatenate(a) for a in (all_vertices, all_triangles, all_normals))
        R, t = self.T_M_V[:3, :3], self.T_M_V[:3, 3]
        normals = -normals @ R.T  # scikit-image's normals point into the solid
        normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
        return vertices @ R.T + t, triangles, normals
