"""Eq. 2.13's front-side map D[i', j'] from a model: Alg. 2 over occupancy counts, Alg. 3 over
surface points, and the direct orthographic march through a TSDF. Every method reports a cell with
no surface as the grid's fall-through distance (VoxelGrid.fall_through_m), and a cell holding a
surface either as the thesis does, quantised to the voxel holding it, v * (j_max - j), or sub-voxel
(front_y_m given): the distance front_y_m - y from the compartment's front side back to where the
surface is (the mean of the points in the first occupied voxel; the TSDF's interpolated zero
crossing), at least 0. Frames: C the compartment, V a TSDF volume. Public functions keyword-only
over private @njit loops; numpy twins: tests/naive.py."""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

from shelfscan._numba import NJIT_OPTIONS, NJIT_PARALLEL_OPTIONS
from shelfscan.recon import _checks
from shelfscan.recon.grid import VoxelGrid
from shelfscan.recon.tsdf._sampling import BLOCK, GROUP, TSDF_SCALE, cell_exit, groups_seen, trilinear

# --- Alg. 2: occupancy counts ---------------------------------------------------------------------


@njit(**NJIT_OPTIONS)
def _project_first_hit(counts, min_hits, voxel, fall_through_m, y_sums, j_min, front_y_m):
    # Alg. 2: from the front layer (j_max) walk back along y to the first occupied voxel. All rows k
    # of one i walk together, so memory is read along its contiguous k axis. y_sums (sub-voxel; empty
    # for the quantised map): per voxel the sum of its points' y within it, in voxels.
    n_x, n_y, n_z = counts.shape
    subvoxel = y_sums.size > 0
    D = np.empty((n_x, n_z), np.float32)
    first = np.empty(n_z, np.int64)
    for i in range(n_x):
        first[:] = -1
        remaining = n_z
        for j in range(n_y - 1, -1, -1):
            for k in range(n_z):
                if first[k] < 0 and counts[i, j, k] >= min_hits:
                    first[k] = j
                    remaining -= 1
            if remaining == 0:
                break
        for k in range(n_z):
            j = first[k]
            if j < 0:
                D[i, k] = fall_through_m
            elif subvoxel:
                y = (j + j_min + y_sums[i, j, k] / counts[i, j, k]) * voxel
                D[i, k] = max(front_y_m - y, 0.0)
            else:
                D[i, k] = voxel * (n_y - 1 - j)
    return D


def project_first_hit(
    *,
    counts: np.ndarray,
    min_hits: int,
    grid: VoxelGrid,
    y_sums: np.ndarray | None = None,
    front_y_m: float | None = None,
) -> np.ndarray:
    """Eq. 2.13 by Alg. 2: D[i', j'] = v * (j_max - j) of the front-most voxel with >= min_hits
    points; a row with no occupied voxel ends below j_min, as Alg. 2's loop does (the fall-through).
    Sub-voxel (y_sums, the per-voxel sums of the points' y within their voxel in voxels, and the
    front side's y given): front_y_m - the mean y of that voxel's points."""
    _checks.array(counts, "counts", np.uint16, 3, grid.shape)
    if min_hits < 1:
        raise ValueError(f"min_hits must be >= 1, got {min_hits}")
    if (y_sums is None) != (front_y_m is None):
        raise ValueError("a sub-voxel map needs both y_sums and front_y_m")
    if y_sums is None:
        y_sums, front_y_m = np.zeros((0, 0, 0), np.float32), 0.0
    else:
        _checks.array(y_sums, "y_sums", np.float32, 3, grid.shape)
    return _project_first_hit(
        counts,
        int(min_hits),
        float(grid.voxel_size_m),
        float(grid.fall_through_m),
        y_sums,
        int(grid.j_min),
        float(front_y_m),
    )


# --- Alg. 3: surface points -----------------------------------------------------------------------


def project_points(*, points_C: np.ndarray, grid: VoxelGrid, front_y_m: float | None = None) -> np.ndarray:
    """Thesis Alg. 3: start from the fall-through, keep each cell's smallest j_max v - p_y over the
    points (compartment frame) inside the grid (sub-voxel: front_y_m - p_y, at least 0)."""
    v = grid.voxel_size_m
    n_x, n_z = grid.projection_shape
    D = np.full((n_x, n_z), grid.fall_through_m, np.float32)
    if len(points_C):
        i = np.floor(points_C[:, 0] / v).astype(np.int64) - grid.i_min
        j = np.floor(points_C[:, 1] / v).astype(np.int64)
        kk = np.floor(points_C[:, 2] / v).astype(np.int64) - grid.k_min
        inside = (i >= 0) & (i < n_x) & (kk >= 0) & (kk < n_z) & (j >= grid.j_min) & (j <= grid.j_max)
        front = grid.j_max * v if front_y_m is None else front_y_m
        d = (front - points_C[inside, 1]).astype(np.float32)
        if front_y_m is not None:
            d = np.maximum(d, 0.0)
        np.minimum.at(D, (i[inside], kk[inside]), d)
    return D


# --- the direct projection of a TSDF ------------------------------------------------------------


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
def _march_front(
    tsdf,
    block_mask,
    group_mask,
    seen_below,
    voxel,
    near,
    T_V_C,
    x,
    z,
    y_front_m,
    step,
    n_steps,
    cell_m,
    axis_aligned=False,
):
    """(y of the first surface on the line (x, z) marched from y_front along -y, or NaN; whether the
    march met a surface or free space — a seen voxel in front of any surface — before it stopped).

    Every sample inside an unseen block is NaN (all its voxels are unseen), so the march jumps to
    the first sample of its step grid beyond the block, or beyond its group where no block of the
    group is seen: the same samples, the same answer. Inside a seen block it looks up no block
    until a step before the march leaves it. axis_aligned (T_V_C a translation, so the line runs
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
    dx, dy, dz = T_V_C[0, 1], T_V_C[1, 1], T_V_C[2, 1]
    s = 0
    s_in_seen = -1  # samples up to this one lie in the seen block the march is in: no look-up
    while s < n_steps:
        y = y_front_m - s * step
        px = T_V_C[0, 0] * x + T_V_C[0, 1] * y + T_V_C[0, 2] * z + T_V_C[0, 3]
        py = T_V_C[1, 0] * x + T_V_C[1, 1] * y + T_V_C[1, 2] * z + T_V_C[1, 3]
        pz = T_V_C[2, 0] * x + T_V_C[2, 1] * y + T_V_C[2, 2] * z + T_V_C[2, 3]
        if s > s_in_seen:
            bi, bj, bk = int(math.floor(px / block_m)), int(math.floor(py / block_m)), int(math.floor(pz / block_m))
            if 0 <= bi < block_mask.shape[0] and 0 <= bj < block_mask.shape[1] and 0 <= bk < block_mask.shape[2]:
                if block_mask[bi, bj, bk] != 0:
                    # a step short of where the march leaves this seen block: certainly still inside
                    s_in_seen = (
                        s + int(math.floor(cell_exit(px, py, pz, -dx, -dy, -dz, bi, bj, bk, block_m) / step)) - 1
                    )
                else:
                    # metres along the march (direction -d) until the point leaves this block or group
                    gi, gj, gk = bi // GROUP, bj // GROUP, bk // GROUP
                    if axis_aligned:  # every block down to the next seen one in the column is unseen
                        left = py - (seen_below[bi, bj, bk] + 1) * block_m
                    elif group_mask[gi, gj, gk] == 0:
                        left = cell_exit(px, py, pz, -dx, -dy, -dz, gi, gj, gk, GROUP * block_m)
                    else:
                        left = cell_exit(px, py, pz, -dx, -dy, -dz, bi, bj, bk, block_m)
                    skip = max(1, int(math.floor(left / step)))
                    if not math.isnan(y_close) and y_close - (y_front_m - (s + skip - 1) * step) > cell_m:
                        return y_close, True  # the stepping march would have stopped in here
                    f_prev, y_prev = np.nan, y_front_m - (s + skip - 1) * step
                    s += skip
                    continue
        f = trilinear(tsdf, px, py, pz, voxel)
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
            last = _last_clear_sample(tsdf, voxel, near, T_V_C, x, z, y_front_m, step, n_steps, s, px, py, pz)
            if last > s:  # samples s .. last - 1 change nothing (no crossing, nothing near, seen already):
                s = last  # the loop takes up the last of them, whose value is the next f_prev
    return y_close, seen or not math.isnan(y_close)


@njit(**NJIT_OPTIONS)
def _line_j(T_V_C, x, z, y, voxel):
    """The lower interpolation corner's j of an axis-aligned line's sample at y, as trilinear finds it."""
    py = T_V_C[1, 0] * x + T_V_C[1, 1] * y + T_V_C[1, 2] * z + T_V_C[1, 3]
    return int(math.floor(py / voxel - 0.5))


@njit(**NJIT_OPTIONS)
def _last_clear_sample(tsdf, voxel, near, T_V_C, x, z, y_front_m, step, n_steps, s_next, px, py, pz):
    """On an axis-aligned line whose sample at (px, py, pz) interpolated above `near`: the last
    sample index from s_next on whose 8 corners all lie above near (with one TSDF unit of margin
    for rounding), so that it and every sample before it interpolate above near; < s_next if none."""
    threshold = near * TSDF_SCALE + 1.0
    i, k = int(math.floor(px / voxel - 0.5)), int(math.floor(pz / voxel - 0.5))
    j_now = int(math.floor(py / voxel - 0.5))
    j = j_now + 1  # the corners' voxel rows, downwards from the sample's upper one
    while (
        j >= 0 and min(min(tsdf[i, j, k], tsdf[i + 1, j, k]), min(tsdf[i, j, k + 1], tsdf[i + 1, j, k + 1])) > threshold
    ):
        j -= 1
    j_clear = j + 1  # a sample is clear when its lower corner row is j_clear or above (its upper one is then too)
    if j_clear > j_now:
        return -1
    # the rows fall as the samples go: find the last sample whose lower row is still >= j_clear
    last = s_next
    if _line_j(T_V_C, x, z, y_front_m - last * step, voxel) < j_clear:
        return -1
    stride = 8
    while stride:
        while last + stride < n_steps and _line_j(T_V_C, x, z, y_front_m - (last + stride) * step, voxel) >= j_clear:
            last += stride
        stride //= 2
    return last


@njit(**NJIT_PARALLEL_OPTIONS)
def _front_projection(
    tsdf, block_mask, voxel, trunc, T_V_C, i_min, k_min, n_x, n_z, y_front_m, y_back_m, cell_m, skip_clear=True
):
    """Orthographic projection of the TSDF from the compartment's front side (the direct method).

    Each projection cell (i', j') is the column x in [(i' + i_min) c, (i' + i_min + 1) c), z likewise,
    of the compartment frame P (T_V_C maps it into the volume). Five lines along -y sample it (its
    centre and 0.45 c towards each side in x and z); on each, the surface is where it first crosses
    + -> -, or where it first comes within half a cell of a surface it never crosses (a board lying
    on the cell's face, as the floor does at z = -z_end). The front-most of the five is the cell's
    first surface, as Alg. 2 counts a voxel that holds any surface point. Returns its y (NaN: none),
    the mean y of the lines within half a voxel of it (the sub-voxel map's surface: one line's zero
    crossing is the front-most of five noisy ones), and whether any of the five lines met a surface
    or free space (False: the scan never observed the cell, or saw only the inside of a solid there).
    """
    y_hit = np.full((n_x, n_z), np.nan)
    y_mean = np.full((n_x, n_z), np.nan)
    ys = np.empty((n_x, 5))
    observed = np.zeros((n_x, n_z), np.bool_)
    step = 0.5 * voxel
    near = 0.5 * cell_m / trunc  # half a cell, in TSDF units
    n_steps = int(math.ceil((y_front_m - y_back_m) / step)) + 1
    group_mask = groups_seen(block_mask)
    offsets = np.array([[0.0, 0.0], [-0.45, 0.0], [0.45, 0.0], [0.0, -0.45], [0.0, 0.45]])
    # T_V_C a pure translation (KinectFusion's compartment frame is its world frame): lines skip
    # their clear stretches and unseen blocks (_march_front; skip_clear=False only to test that it
    # changes nothing)
    axis_aligned = skip_clear
    for a in range(3):
        for b in range(3):
            axis_aligned = axis_aligned and T_V_C[a, b] == (1.0 if a == b else 0.0)
    seen_below = _seen_below(block_mask) if axis_aligned else np.zeros((0, 0, 0), np.int32)
    for ii in prange(n_x):
        for kk in range(n_z):
            best = np.nan
            for o in range(offsets.shape[0]):
                x = (ii + i_min + 0.5 + offsets[o, 0]) * cell_m
                z = (kk + k_min + 0.5 + offsets[o, 1]) * cell_m
                y, seen = _march_front(
                    tsdf,
                    block_mask,
                    group_mask,
                    seen_below,
                    voxel,
                    near,
                    T_V_C,
                    x,
                    z,
                    y_front_m,
                    step,
                    n_steps,
                    cell_m,
                    axis_aligned,
                )
                observed[ii, kk] = observed[ii, kk] or seen
                ys[ii, o] = y
                if not math.isnan(y) and (math.isnan(best) or y > best):
                    best = y
            y_hit[ii, kk] = best
            if not math.isnan(best):
                total, n = 0.0, 0
                for o in range(offsets.shape[0]):
                    if ys[ii, o] >= best - 0.5 * voxel:  # (NaN compares False)
                        total += ys[ii, o]
                        n += 1
                y_mean[ii, kk] = total / n
    return y_hit, y_mean, observed


def direct_projection(
    *,
    tsdf: np.ndarray,
    block_mask: np.ndarray,
    voxel_size_m: float,
    truncation_m: float,
    T_V_C: np.ndarray,
    grid: VoxelGrid,
    skip_clear: bool = True,
    front_y_m: float | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """(D, observed): eq. 2.13 of a TSDF volume (T_V_C: volume <- compartment) by the direct
    orthographic march (_front_projection), D as float64 with the fall-through where no line met a
    surface (quantised, or sub-voxel from the front side at front_y_m); observed: whether the scan
    met a surface or free space in the cell."""
    _checks.array(tsdf, "tsdf", np.int16, 3)
    _checks.array(block_mask, "block_mask", np.uint8, 3)
    v = grid.voxel_size_m
    n_x, n_z = grid.projection_shape
    y_hit, y_mean, observed = _front_projection(
        tsdf,
        block_mask,
        _checks.positive(voxel_size_m, "voxel_size_m"),
        _checks.positive(truncation_m, "truncation_m"),
        _checks.transform(T_V_C, "T_V_C"),
        grid.i_min,
        grid.k_min,
        n_x,
        n_z,
        (grid.j_max + 1) * v,
        grid.j_min * v,
        v,
        bool(skip_clear),
    )
    if front_y_m is not None:
        return np.where(np.isnan(y_mean), grid.fall_through_m, np.maximum(front_y_m - y_mean, 0.0)), observed
    # the cell holding the surface, as Alg. 2 reports it: v * (j_max - j); a surface on the front
    # face itself (y = (j_max + 1) v, where the march starts) belongs to the front layer
    j = np.minimum(np.floor(y_hit / v + 1e-9), grid.j_max)
    return np.where(np.isnan(y_hit), grid.fall_through_m, v * (grid.j_max - j)), observed
