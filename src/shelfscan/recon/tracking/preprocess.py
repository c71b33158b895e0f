"""Depth preprocessing for tracking (KinectFusion §3.2): bilateral filter, pyramid, vertex and
normal maps per level. Public wrappers keyword-only over private kernels; numpy twins: tests/naive.py.

Depth images are float32 metres, NaN = no return. Pixel (u, v) centres sit at integer coordinates.
"""

from __future__ import annotations

import math
import weakref
from concurrent.futures import ThreadPoolExecutor

import cv2
import numba
import numpy as np
from numba import njit, prange

from shelfscan._numba import NJIT_PARALLEL_OPTIONS
from shelfscan.geometry import PinholeCamera
from shelfscan.recon import _checks


def level_camera(camera: PinholeCamera, level: int) -> PinholeCamera:
    """Intrinsics of pyramid level `level` (each halves the image; pixel centres stay consistent)."""
    s = 2**level
    return PinholeCamera(
        camera.width // s,
        camera.height // s,
        camera.fx / s,
        camera.fy / s,
        (camera.cx + 0.5) / s - 0.5,
        (camera.cy + 0.5) / s - 0.5,
    )


def strided_camera(camera: PinholeCamera, s: int) -> PinholeCamera:
    """Intrinsics of every s-th pixel of an image (pixel u' is pixel s u' of the original)."""
    return PinholeCamera(
        -(-camera.width // s), -(-camera.height // s), camera.fx / s, camera.fy / s, camera.cx / s, camera.cy / s
    )


class FrameBuffers:
    """What one tracker reuses frame after frame: per-frame arrays by name (fresh ones cost page
    faults every frame) and the bilateral filter's thread pool, whose threads end with the owner
    (close(), or when it is collected)."""

    def __init__(self) -> None:
        self._arrays: dict[tuple, np.ndarray] = {}
        self._pool: ThreadPoolExecutor | None = None
        self._pool_threads = 0
        self._finalizer = None

    def array(self, name: str, shape: tuple, dtype=np.float32) -> np.ndarray:
        key = (name, shape, np.dtype(dtype))
        if key not in self._arrays:
            self._arrays[key] = np.empty(shape, dtype)
        return self._arrays[key]

    def pool(self, n_threads: int) -> ThreadPoolExecutor:
        if self._pool is None or self._pool_threads != n_threads:
            self.close()
            self._pool, self._pool_threads = ThreadPoolExecutor(n_threads, thread_name_prefix="bilateral"), n_threads
            self._finalizer = weakref.finalize(self, self._pool.shutdown, wait=False)
        return self._pool

    def close(self) -> None:
        if self._finalizer is not None:
            self._finalizer()
        self._pool = self._finalizer = None


def bilateral_filter(
    *,
    depth_m: np.ndarray,
    kernel_size: int,
    sigma_depth_m: float,
    sigma_spatial_px: float,
    out: np.ndarray | None = None,
    scratch: np.ndarray | None = None,
    buffers: FrameBuffers | None = None,
) -> np.ndarray:
    """Edge-preserving smoothing for tracking (KinectFusion §3.2), as OpenCV's KinFu does it:
    cv2.bilateralFilter (circular window of radius kernel_size // 2, reflected border) over depth
    with 0 for no return. An invalid neighbour's range weight exp(-d0^2 / 2 sigma^2) is below 1e-8
    for any d0 > 0.25 m at the default sigma, so it takes no part; invalid pixels stay invalid.
    OpenCV's SIMD filter is faster than a numba loop of the same definition.
    out, scratch: float32 arrays of depth's shape to reuse; buffers: whose thread pool runs the
    strips where numba has more than one thread (else a pool for this call).
    """
    depth = _checks.depth_image(depth_m)
    if kernel_size < 1 or kernel_size % 2 == 0:
        raise ValueError(f"kernel_size must be odd and >= 1, got {kernel_size}")
    if out is None:
        out = np.empty(depth.shape, np.float32)
    if scratch is None:
        scratch = np.empty(depth.shape, np.float32)
    _zero_filled(depth, scratch)
    radius = int(kernel_size) // 2
    h = depth.shape[0]
    # OpenCV splits the rows among its own threads; where it has fewer than numba (a process that
    # set cv2.setNumThreads(1)), one strip per numba thread, each read with `radius` rows of its
    # neighbours so its output rows are exactly the whole image's
    opencv_threads = max(1, cv2.getNumThreads())
    n_strips = max(1, min(numba.get_num_threads() // opencv_threads, h // max(1, 4 * radius)))

    def strip(n):
        start, stop = n * h // n_strips, (n + 1) * h // n_strips
        lo, hi = max(0, start - radius), min(h, stop + radius)
        part = cv2.bilateralFilter(scratch[lo:hi], int(kernel_size), float(sigma_depth_m), float(sigma_spatial_px))
        out[start:stop] = part[start - lo : stop - lo]

    if n_strips == 1:
        cv2.bilateralFilter(scratch, int(kernel_size), float(sigma_depth_m), float(sigma_spatial_px), dst=out)
    elif buffers is not None:
        list(buffers.pool(n_strips).map(strip, range(n_strips)))
    else:
        with ThreadPoolExecutor(n_strips) as pool:
            list(pool.map(strip, range(n_strips)))
    _restore_invalid(depth, out)
    return out


@njit(**NJIT_PARALLEL_OPTIONS)
def _truncated_depth(depth, limit):
    """A copy of depth with NaN beyond limit (float32, compared as float32)."""
    out = np.empty_like(depth)
    for v in prange(depth.shape[0]):
        for u in range(depth.shape[1]):
            d = depth[v, u]
            out[v, u] = d if d <= limit else np.float32(np.nan)
    return out


def truncated_depth(*, depth_m: np.ndarray, limit_m: float) -> np.ndarray:
    """A new float32 image: depth_m with no return (NaN) beyond limit_m (a depth equal to it kept)."""
    _checks.depth_image(depth_m)
    return _truncated_depth(depth_m, np.float32(limit_m))


@njit(**NJIT_PARALLEL_OPTIONS)
def _zero_filled(depth, out):
    for v in prange(depth.shape[0]):
        for u in range(depth.shape[1]):
            d = depth[v, u]
            out[v, u] = d if d > 0.0 else np.float32(0.0)


@njit(**NJIT_PARALLEL_OPTIONS)
def _restore_invalid(depth, out):
    for v in prange(depth.shape[0]):
        for u in range(depth.shape[1]):
            if not (depth[v, u] > 0.0):
                out[v, u] = np.nan


@njit(**NJIT_PARALLEL_OPTIONS)
def _pyramid_down(depth, max_diff_m, out=None):
    """Half resolution: each 2x2 block -> mean of its valid depths within max_diff of the nearest one."""
    h, w = depth.shape[0] // 2, depth.shape[1] // 2
    if out is None:
        out = np.empty((h, w), depth.dtype)
    for v in prange(h):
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
def _vertex_normal_maps(depth, fx, fy, cx, cy, vertices=None, normals=None):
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
            if not (
                depth[v, u] > 0.0
                and depth[v, u - 1] > 0.0
                and depth[v, u + 1] > 0.0
                and depth[v - 1, u] > 0.0
                and depth[v + 1, u] > 0.0
            ):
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


def pyramid_down(*, depth_m: np.ndarray, max_diff_m: float, out: np.ndarray | None = None) -> np.ndarray:
    """Half resolution: each 2x2 block -> the mean of its valid depths within max_diff_m of the nearest."""
    _checks.depth_image(depth_m)
    return _pyramid_down(depth_m, float(max_diff_m), out)


def vertex_normal_maps(
    *, depth_m: np.ndarray, camera: PinholeCamera, vertices: np.ndarray | None = None, normals: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Back-projected points (eq. 2.2) and normals in the sensor frame, (h, w, 3) float32, NaN where missing."""
    _checks.depth_image(depth_m, camera)
    return _vertex_normal_maps(depth_m, camera.fx, camera.fy, camera.cx, camera.cy, vertices, normals)


def prepare_levels(
    depth_m: np.ndarray, camera: PinholeCamera, params, buffers: FrameBuffers, derived: dict | None = None
) -> list[tuple[PinholeCamera, np.ndarray, np.ndarray]]:
    """Bilateral filter, pyramid, vertex and normal maps per level (fine first), under a TSDF
    approach's parameter record.

    derived: the frame's memo (DepthFrame.derived) where it is replayed again: the maps are made
    once per frame and these parameters, read-only, and kept there (else in reused buffers)."""
    p = params
    key = (
        "kinfu_levels",
        p.depth_truncation_m,
        p.bilateral_kernel_size,
        p.bilateral_sigma_depth_m,
        p.bilateral_sigma_spatial_px,
        p.pyramid_levels,
    )
    if derived is not None and key in derived:
        return derived[key]
    buf = buffers.array
    shapes = [(depth_m.shape[0] >> level, depth_m.shape[1] >> level, 3) for level in range(p.pyramid_levels)]
    if derived is not None:
        # the kept maps of all levels in one allocation: above 4 MiB numpy asks for huge pages,
        # which the ICP passes over them then miss in the TLB less often
        kept = np.empty(2 * sum(math.prod(shape) for shape in shapes), np.float32)
        offsets = np.cumsum([0] + [math.prod(shape) for shape in shapes for _ in range(2)])
        maps = [kept[offsets[n] : offsets[n + 1]].reshape(shapes[n // 2]) for n in range(2 * len(shapes))]
    else:
        maps = [buf(f"{name}{level}", shape) for level, shape in enumerate(shapes) for name in ("vertices", "normals")]
    filtered = bilateral_filter(
        depth_m=depth_m,
        kernel_size=p.bilateral_kernel_size,
        sigma_depth_m=p.bilateral_sigma_depth_m,
        sigma_spatial_px=p.bilateral_sigma_spatial_px,
        out=buf("filtered", depth_m.shape),
        scratch=buf("zero_filled", depth_m.shape),
        buffers=buffers,
    )
    levels = []
    for level in range(p.pyramid_levels):
        if level:
            filtered = pyramid_down(
                depth_m=filtered, max_diff_m=3 * p.bilateral_sigma_depth_m, out=buf(f"depth{level}", shapes[level][:2])
            )
        cam = level_camera(camera, level)
        vertices, normals = vertex_normal_maps(
            depth_m=filtered, camera=cam, vertices=maps[2 * level], normals=maps[2 * level + 1]
        )
        levels.append((cam, vertices, normals))
    if derived is not None:
        for _, vertices, normals in levels:
            vertices.flags.writeable = normals.flags.writeable = False
        derived[key] = levels
    return levels
