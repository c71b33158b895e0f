"""Slow, obviously-correct numpy twins of the numba kernels."""

from __future__ import annotations

import numpy as np


def integrate_points(depth, camera, T_C_S, grid, counts, y_sums=None):
    """Alg. 1; y_sums (sub-voxel map): each counted point's y within its voxel, in voxels, added."""
    valid = np.isfinite(depth) & (depth > 0)
    points = camera.backproject(depth)[valid]  # thesis eq. 2.2
    p = points @ T_C_S[:3, :3].T + T_C_S[:3, 3]
    scaled = p / grid.voxel_size_m - np.array([grid.i_min, grid.j_min, grid.k_min])
    idx = np.floor(scaled).astype(np.int64)
    inside = np.all((idx >= 0) & (idx < np.array(grid.shape)), axis=1)
    for (i, j, k), y in zip(idx[inside], scaled[inside, 1]):
        if counts[i, j, k] < 65535:
            counts[i, j, k] += 1
            if y_sums is not None:
                y_sums[i, j, k] += y - j
    return int(inside.sum())


def project_first_hit(counts, min_hits, voxel, y_sums=None, j_min=0, front_y_m=0.0):
    """Alg. 2; sub-voxel (y_sums given): front_y_m - the mean y of the first occupied voxel's points."""
    n_x, n_y, n_z = counts.shape
    D = np.empty((n_x, n_z), np.float32)
    for i in range(n_x):
        for k in range(n_z):
            occupied = np.nonzero(counts[i, :, k] >= min_hits)[0]
            j = occupied.max() if len(occupied) else -1
            D[i, k] = voxel * (n_y - 1 - j)
            if y_sums is not None and j >= 0:
                D[i, k] = max(front_y_m - (j + j_min + y_sums[i, j, k] / counts[i, j, k]) * voxel, 0.0)
    return D


def render_depth(camera, T_W_S, lo, hi, max_range, yaw_rad=None):
    """Slab test of every pixel's ray against every box, vectorised; depth = ray parameter (z = 1).
    A box turned by yaw about its footprint's centre: the test runs on the ray turned back."""
    if yaw_rad is not None and np.any(yaw_rad):
        depths = []
        for b in range(len(lo)):
            c, s = np.cos(yaw_rad[b]), np.sin(yaw_rad[b])
            centre = np.array([(lo[b, 0] + hi[b, 0]) / 2, (lo[b, 1] + hi[b, 1]) / 2, 0.0])
            turn_back = np.array([[c, s, 0], [-s, c, 0], [0, 0, 1]])
            T = T_W_S.copy()
            T[:3, :3] = turn_back @ T_W_S[:3, :3]
            T[:3, 3] = turn_back @ (T_W_S[:3, 3] - centre) + centre
            depths.append(render_depth(camera, T, lo[b : b + 1], hi[b : b + 1], max_range))
        return np.fmin.reduce(depths)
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


# --- KinectFusion twins -----------------------------------------------------------------------

TSDF_SCALE = 32767.0
UNSEEN = -32768


def bilateral_filter(depth, kernel_size, sigma_depth, sigma_spatial):
    """OpenCV's definition: circular window of radius kernel_size // 2, border reflected without
    repeating the edge (BORDER_REFLECT_101), invalid pixels as depth 0; invalid output stays NaN."""
    h, w = depth.shape
    r = kernel_size // 2
    filled = np.where(depth > 0, depth, 0.0).astype(np.float64)
    padded = np.pad(filled, r, mode="reflect")  # numpy's "reflect" is OpenCV's REFLECT_101
    out = np.full_like(depth, np.nan)
    dv, du = np.mgrid[-r : r + 1, -r : r + 1]
    inside = du**2 + dv**2 <= r * r
    for v in range(h):
        for u in range(w):
            d0 = filled[v, u]
            if not d0 > 0:
                continue
            win = padded[v : v + 2 * r + 1, u : u + 2 * r + 1]
            wgt = np.exp(-(du**2 + dv**2) / (2 * sigma_spatial**2) - (win - d0) ** 2 / (2 * sigma_depth**2))
            wgt = np.where(inside, wgt, 0.0)
            out[v, u] = (wgt * win).sum() / wgt.sum()
    return out


def pyramid_down(depth, max_diff):
    h, w = depth.shape[0] // 2, depth.shape[1] // 2
    blocks = depth[: 2 * h, : 2 * w].reshape(h, 2, w, 2).transpose(0, 2, 1, 3).reshape(h, w, 4).astype(np.float64)
    valid = blocks > 0
    nearest = np.where(valid, blocks, np.inf).min(axis=-1, keepdims=True)
    keep = valid & (blocks - nearest <= max_diff)
    with np.errstate(invalid="ignore", divide="ignore"):
        return (np.where(keep, blocks, 0).sum(-1) / keep.sum(-1)).astype(depth.dtype)


def vertex_normal_maps(depth, camera):
    vertices = camera.backproject(depth).astype(np.float32)
    normals = np.full_like(vertices, np.nan)
    a = vertices[1:-1, 2:] - vertices[1:-1, :-2]
    b = vertices[2:, 1:-1] - vertices[:-2, 1:-1]
    n = np.cross(a.astype(np.float64), b.astype(np.float64))
    ok = (depth[1:-1, 1:-1] > 0) & np.isfinite(a).all(-1) & np.isfinite(b).all(-1)
    norm = np.linalg.norm(n, axis=-1, keepdims=True)
    n = n / np.where(norm > 0, norm, np.nan)
    flip = np.sum(n * vertices[1:-1, 1:-1], axis=-1, keepdims=True) > 0
    n = np.where(flip, -n, n)
    normals[1:-1, 1:-1] = np.where(ok[..., None], n, np.nan)
    return vertices, normals


def integrate_blocks(depth, camera, T_S_V, voxel, trunc, max_weight, blocks, tsdf, weight, block=8, trunc_behind=None):
    for bi, bj, bk in blocks:
        idx = np.stack(
            np.meshgrid(
                *[np.arange(b * block, min((b + 1) * block, n)) for b, n in zip((bi, bj, bk), tsdf.shape)],
                indexing="ij",
            ),
            -1,
        ).reshape(-1, 3)
        p = ((idx + 0.5) * voxel) @ T_S_V[:3, :3].T + T_S_V[:3, 3]
        front = p[:, 2] > 0
        with np.errstate(divide="ignore", invalid="ignore"):
            u = np.floor(camera.fx * p[:, 0] / p[:, 2] + camera.cx + 0.5)
            v = np.floor(camera.fy * p[:, 1] / p[:, 2] + camera.cy + 0.5)
        inside = front & (u >= 0) & (u < camera.width) & (v >= 0) & (v < camera.height)
        idx, p, u, v = idx[inside], p[inside], u[inside].astype(int), v[inside].astype(int)
        d = depth[v, u].astype(np.float64)
        sdf = d - p[:, 2]
        use = (d > 0) & (sdf >= -(trunc if trunc_behind is None else trunc_behind))
        idx, value = idx[use], np.minimum(1.0, sdf[use] / trunc)
        i, j, k = idx.T
        w_old = np.where(tsdf[i, j, k] == UNSEEN, 0, weight[i, j, k]).astype(np.float64)
        mean = (tsdf[i, j, k] / TSDF_SCALE * w_old + value) / (w_old + 1)
        tsdf[i, j, k] = np.round(mean * TSDF_SCALE).astype(np.int16)
        weight[i, j, k] = np.minimum(w_old + 1, max_weight).astype(np.uint8)


def trilinear(tsdf, p, voxel):
    """TSDF at points p (N, 3) of the volume frame, NaN where any of the 8 voxels is unseen."""
    g = p / voxel - 0.5
    i0 = np.floor(g).astype(int)
    f = g - i0
    out = np.zeros(len(p))
    bad = np.any((i0 < 0) | (i0 + 1 >= np.array(tsdf.shape)), axis=1)
    i0 = np.where(bad[:, None], 0, i0)
    for corner in np.ndindex(2, 2, 2):
        c = np.array(corner)
        idx = tuple((i0 + c).T)
        wgt = np.prod(np.where(c, f, 1 - f), axis=1)
        bad |= tsdf[idx] == UNSEEN
        out += wgt * tsdf[idx]
    return np.where(bad, np.nan, out / TSDF_SCALE)


def raycast_depth(T_V_S, camera, tsdf, voxel, max_range, step):
    """Fine fixed-step march of every ray to its first + -> - crossing; linear interpolation."""
    xz, yz = camera.rays()
    rays = np.stack(np.broadcast_arrays(xz[None, :], yz[:, None], 1.0), -1).reshape(-1, 3)
    dirs = rays @ T_V_S[:3, :3].T
    ts = np.arange(step, max_range, step)
    out = np.full(len(rays), np.nan)
    for n, d in enumerate(dirs):
        f = trilinear(tsdf, T_V_S[:3, 3] + ts[:, None] * d, voxel)
        cross = np.nonzero((f[:-1] > 0) & (f[1:] <= 0))[0]
        if len(cross):
            c = cross[0]
            out[n] = ts[c] + step * f[c] / (f[c] - f[c + 1])
    return out.reshape(camera.height, camera.width)


def icp_reduce(
    vertices,
    normals,
    T_M_S,
    model_vertices,
    model_normals,
    T_R_M,
    model_camera,
    dist,
    cos_angle,
    huber_delta=0.0,
    noise_weights=False,
):
    ok = np.isfinite(normals[..., 0])
    v, n = vertices[ok].astype(np.float64), normals[ok].astype(np.float64)
    z = v[:, 2]  # the frame point's depth, for the noise weights
    p = v @ T_M_S[:3, :3].T + T_M_S[:3, 3]
    rn = n @ T_M_S[:3, :3].T
    q = p @ T_R_M[:3, :3].T + T_R_M[:3, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        mu = np.floor(model_camera.fx * q[:, 0] / q[:, 2] + model_camera.cx + 0.5)
        mv = np.floor(model_camera.fy * q[:, 1] / q[:, 2] + model_camera.cy + 0.5)
    inside = (q[:, 2] > 0) & (mu >= 0) & (mu < model_camera.width) & (mv >= 0) & (mv < model_camera.height)
    p, rn, mu, mv, z = p[inside], rn[inside], mu[inside].astype(int), mv[inside].astype(int), z[inside]
    m, mn = model_vertices[mv, mu].astype(np.float64), model_normals[mv, mu].astype(np.float64)
    diff = m - p
    use = np.isfinite(mn[:, 0]) & (np.sum(diff**2, 1) <= dist**2) & (np.sum(rn * mn, 1) >= cos_angle)
    p, mn, diff, z = p[use], mn[use], diff[use], z[use]
    J = np.hstack([np.cross(p, mn), mn])
    r = np.sum(mn * diff, 1)
    w = np.ones_like(r) if huber_delta <= 0 else np.minimum(1.0, huber_delta / np.maximum(np.abs(r), 1e-300))
    if noise_weights:  # Nguyen et al. 2012: sigma_z = 1.2 mm + 1.9 mm (z - 0.4 m)^2 / m^2, relative to 1 m
        sigma = 0.0012 + 0.0019 * (z - 0.4) ** 2
        w = w * ((0.0012 + 0.0019 * 0.36) / sigma) ** 2
    return J.T @ (w[:, None] * J), J.T @ (w * r), len(r), float(r @ r)


def mark_seen_in_front(depth, camera, T_V_S, voxel, trunc, stride, blocks_seen, block=8):
    """Twin of the carving marks: every seen block a sampled ray meets at half-block steps before d - trunc."""
    marks = np.zeros_like(blocks_seen)
    x_over_z, y_over_z = camera.rays()
    step = 0.5 * block * voxel
    for v in range(0, depth.shape[0], stride):
        for u in range(0, depth.shape[1], stride):
            d = depth[v, u]
            if not d > 0:
                continue
            t = np.arange(1, int(np.ceil((d - trunc) / step)) + 1) * step
            t = t[t < d - trunc]
            ray = T_V_S[:3, :3] @ np.array([x_over_z[u], y_over_z[v], 1.0])
            idx = np.floor((T_V_S[:3, 3] + t[:, None] * ray) / (block * voxel)).astype(int)
            idx = idx[np.all((idx >= 0) & (idx < blocks_seen.shape), axis=1)]
            idx = idx[blocks_seen[idx[:, 0], idx[:, 1], idx[:, 2]] > 0]
            marks[idx[:, 0], idx[:, 1], idx[:, 2]] = 1
    return marks


def mark_band_blocks(depth, camera, T_V_S, voxel, trunc, trunc_behind, stride, shape, block=8):
    """Twin of the band marks: every block holding one of n_steps evenly spaced points of a sampled
    pixel's band [d - trunc, d + trunc_behind] (at most half a block apart), in front of the camera."""
    marks = np.zeros(shape, np.uint8)
    x_over_z, y_over_z = camera.rays()
    block_m = block * voxel
    n_steps = int(np.ceil((trunc + trunc_behind) / (0.5 * block_m))) + 1
    for v in range(0, depth.shape[0], stride):
        for u in range(0, depth.shape[1], stride):
            d = float(depth[v, u])
            if not d > 0:
                continue
            t = d - trunc + (trunc + trunc_behind) * np.arange(n_steps) / (n_steps - 1)
            t = t[t > 0]
            p = t[:, None] * np.array([x_over_z[u], y_over_z[v], 1.0]) @ T_V_S[:3, :3].T + T_V_S[:3, 3]
            idx = np.floor(p / block_m).astype(int)
            idx = idx[np.all((idx >= 0) & (idx < shape), axis=1)]
            marks[idx[:, 0], idx[:, 1], idx[:, 2]] = 1
    return marks


def trilinear_gradient(tsdf, p, voxel):
    """(ok, unit gradient) of the trilinear interpolant at points p (N, 3): the derivative inside
    the cell of 8 voxel centres around each point; not ok where one is unseen or outside. The kernel
    may divide by the voxel as a multiplication by its reciprocal (fastmath "arcp"): so does this,
    which picks the same cell for a point on a voxel centre's plane."""
    g = p * (1.0 / voxel) - 0.5
    i0 = np.floor(g).astype(int)
    f = g - i0
    ok = ~np.any((i0 < 0) | (i0 + 1 >= np.array(tsdf.shape)), axis=1)
    i0 = np.where(ok[:, None], i0, 0)
    grad = np.zeros((len(p), 3))
    for corner in np.ndindex(2, 2, 2):
        c = np.array(corner)
        value = tsdf[tuple((i0 + c).T)].astype(np.float64)
        ok &= value != UNSEEN
        weights = np.where(c, f, 1 - f)
        for axis in range(3):
            others = np.prod(np.delete(weights, axis, axis=1), axis=1)
            grad[:, axis] += (1.0 if c[axis] else -1.0) * others * value
    norm = np.linalg.norm(grad, axis=1)
    ok &= norm > 0
    return ok, grad / np.where(norm > 0, norm, 1.0)[:, None]


def surface_points(tsdf, voxel):
    """Zero crossings between neighbouring seen voxel centres along each axis (vectorised), with the
    interpolant's unit gradient; those whose gradient is undefined are left out. Unordered."""
    points = []
    f = tsdf.astype(np.float64) / TSDF_SCALE
    seen = tsdf != UNSEEN
    for axis in range(3):
        a = [slice(None)] * 3
        b = [slice(None)] * 3
        a[axis], b[axis] = slice(0, -1), slice(1, None)
        f0, f1 = f[tuple(a)], f[tuple(b)]
        cross = seen[tuple(a)] & seen[tuple(b)] & ((f0 > 0) != (f1 > 0)) & (f0 != f1)
        idx = np.argwhere(cross)
        s = f0[cross] / (f0[cross] - f1[cross])
        p = (idx + 0.5).astype(np.float64)
        p[:, axis] += s
        points.append(p * voxel)
    points = np.concatenate(points)
    ok, normals = trilinear_gradient(tsdf, points, voxel)
    return points[ok], normals[ok]


def front_projection(tsdf, voxel, trunc, T_V_C, grid, front_y_m=None):
    """Twin of the direct projection: each cell's five lines along -y (centre and 0.45 cell towards
    each side) marched at every half voxel from the front face with no skipping; a line's surface is
    its first + -> - crossing (linear between the samples), or where it first came within half a cell
    of a surface it never crossed for a whole cell. The cell's surface is its lines' front-most; D as
    v * (j_max - j) of the cell holding it (sub-voxel, front_y_m given: front_y_m - the mean y of
    the lines within half a voxel of the front-most), the fall-through where none. Also returns
    `observed`: whether any line met a surface or a seen voxel in front of one."""
    v = grid.voxel_size_m
    n_x, n_z = grid.projection_shape
    y_front, y_back = (grid.j_max + 1) * v, grid.j_min * v
    step = 0.5 * voxel
    near = 0.5 * v / trunc
    ys = y_front - step * np.arange(int(np.ceil((y_front - y_back) / step)) + 1)
    D = np.full((n_x, n_z), grid.fall_through_m)
    observed = np.zeros((n_x, n_z), bool)
    offsets = [(0.0, 0.0), (-0.45, 0.0), (0.45, 0.0), (0.0, -0.45), (0.0, 0.45)]
    for ii in range(n_x):
        for kk in range(n_z):
            best, lines = np.nan, []
            for ox, oz in offsets:
                x = (ii + grid.i_min + 0.5 + ox) * v
                z = (kk + grid.k_min + 0.5 + oz) * v
                p_C = np.stack([np.full_like(ys, x), ys, np.full_like(ys, z)], axis=1)
                f = trilinear(tsdf, p_C @ T_V_C[:3, :3].T + T_V_C[:3, 3], voxel)
                y_line, close = np.nan, np.nan
                for n in range(len(ys)):
                    if n and f[n - 1] > 0 and f[n] <= 0:
                        y_line = ys[n - 1] + (ys[n] - ys[n - 1]) * f[n - 1] / (f[n - 1] - f[n])
                        break
                    if np.isnan(close) and abs(f[n]) <= near:
                        close = ys[n]
                    if not np.isnan(close) and close - ys[n] > v:
                        y_line = close
                        break
                else:
                    y_line = close
                met = np.any(f[: n + 1] > 0) or not np.isnan(y_line)
                observed[ii, kk] |= bool(met)
                lines.append(y_line)
                if not np.isnan(y_line) and (np.isnan(best) or y_line > best):
                    best = y_line
            if not np.isnan(best) and front_y_m is not None:
                near_best = [y for y in lines if y >= best - 0.5 * voxel]
                D[ii, kk] = max(front_y_m - np.mean(near_best), 0.0)
            elif not np.isnan(best):
                D[ii, kk] = v * (grid.j_max - np.floor(best / v + 1e-9))
    return D, observed
