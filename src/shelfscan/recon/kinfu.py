"""The KinectFusion approach: TSDF volume, bilateral filter, pyramid ICP, raycasting (Alg. 3 + direct)."""

from __future__ import annotations

import copy
import math
import time

import numpy as np
from scipy.spatial.transform import Rotation

from shelfscan import geometry
from shelfscan.config import Compartment, KinfuParams, ProjectionMethod
from shelfscan.errors import ConfigError, FrameSkipped
from shelfscan.geometry import PinholeCamera
from shelfscan.io.images import DepthFrame
from shelfscan.recon import memory
from shelfscan.recon.grid import VoxelGrid
from shelfscan.recon.kernels import kinfu as k

BYTES_PER_VOXEL = 3  # int16 TSDF + uint8 weight
ICP_CHUNKS = 16  # row chunks of the ICP reduction, each with its own partial sums


def level_camera(camera: PinholeCamera, level: int) -> PinholeCamera:
    """Intrinsics of pyramid level `level` (each halves the image; pixel centres stay consistent)."""
    s = 2 ** level
    return PinholeCamera(camera.width // s, camera.height // s, camera.fx / s, camera.fy / s,
                         (camera.cx + 0.5) / s - 0.5, (camera.cy + 0.5) / s - 0.5)


def _strided(camera: PinholeCamera, s: int) -> PinholeCamera:
    """Intrinsics of every s-th pixel of an image (pixel u' is pixel s u' of the original)."""
    return PinholeCamera(-(-camera.width // s), -(-camera.height // s), camera.fx / s, camera.fy / s,
                         camera.cx / s, camera.cy / s)


class TsdfVolume:
    """A dense TSDF of dims voxels whose frame V sits at T_W_V in the world frame W."""

    def __init__(self, T_W_V: np.ndarray, dims: tuple[int, int, int], params: KinfuParams) -> None:
        self.params = params
        self.voxel = params.voxel_size_m
        self.trunc = params.truncation_distance_m
        self.trunc_behind = params.truncation_behind_fraction * self.trunc
        self.T_W_V = np.asarray(T_W_V, float)
        self.T_V_W = geometry.inverse(self.T_W_V)
        # whole blocks: every block then holds BLOCK^3 voxels (no partial blocks at the far faces)
        dims = tuple(-(-int(n) // k.BLOCK) * k.BLOCK for n in dims)
        self.dims = dims
        need = int(np.prod(dims)) * BYTES_PER_VOXEL
        if need > params.max_grid_bytes:
            raise ConfigError(
                f"voxel_size_m={self.voxel}: the TSDF volume would be {dims[0]}x{dims[1]}x{dims[2]} voxels = "
                f"{need / 2**30:.2f} GiB, above the limit of {params.max_grid_bytes / 2**30:.2f} GiB "
                "(use a larger voxel size or raise max_grid_bytes)")
        # x varies fastest in memory (Fortran order): the raycast's cells and steps then share cache
        # lines more often than with z fastest (measured: raycast 7.7 -> 6.3 ms a frame)
        self.tsdf, self.weight = self._new_arrays()
        self.tsdf.fill(k.UNSEEN)
        self.weight.fill(0)
        self.blocks_seen = np.zeros(tuple(n // k.BLOCK for n in dims), np.uint8)
        self._updates = 0  # integrations and resets so far: what the surface cache is valid for
        self._surface: tuple[int, np.ndarray, np.ndarray] | None = None

    @property
    def nbytes(self) -> int:
        return self.tsdf.nbytes + self.weight.nbytes + self.blocks_seen.nbytes

    def _new_arrays(self) -> tuple[np.ndarray, np.ndarray]:
        """TSDF and weight arrays of dims, x fastest, contents undefined (memory.VOLUMES: reused
        memory where the process keeps it)."""
        return (memory.VOLUMES.empty(self.dims[::-1], np.int16).T, memory.VOLUMES.empty(self.dims[::-1], np.uint8).T)

    def copy(self, params: KinfuParams) -> TsdfVolume:
        """An independent copy of this volume's state (same layout), continuing under params, which
        may differ from this volume's in what the volume does not read (ICP's iteration caps)."""
        twin = copy.copy(self)
        twin.params = params
        twin.tsdf, twin.weight = twin._new_arrays()
        np.copyto(twin.tsdf, self.tsdf)
        np.copyto(twin.weight, self.weight)
        twin.blocks_seen = self.blocks_seen.copy()
        return twin

    def reset(self) -> None:
        self.tsdf[:] = k.UNSEEN
        self.weight[:] = 0
        self.blocks_seen[:] = 0
        self._updates += 1

    def integrate(self, depth: np.ndarray, camera: PinholeCamera, T_W_C: np.ndarray) -> int:
        self._updates += 1
        T_V_C = self.T_V_W @ T_W_C
        x_over_z, y_over_z = camera.rays()
        frame_blocks = np.zeros_like(self.blocks_seen)
        # a pixel every ~half a block at 1 m is enough to find every block the band crosses
        stride = max(1, int(0.5 * k.BLOCK * self.voxel * camera.fx / 1.0))
        k.mark_blocks(depth, x_over_z, y_over_z, T_V_C, self.voxel, self.trunc, self.trunc_behind, min(stride, 4),
                      frame_blocks)
        if self.params.free_space_carving:
            k.mark_seen_in_front(depth, x_over_z, y_over_z, T_V_C, self.voxel, self.trunc, 2 * min(stride, 4),
                                 self.blocks_seen, frame_blocks)
        # blocks in memory order (x fastest, as the volume): neighbouring blocks share cache lines
        # (measured: 2 mm integration 64 -> 51 ms a frame against np.argwhere's z-fastest order)
        blocks = k.marked_blocks(frame_blocks)
        self.blocks_seen |= frame_blocks
        return k.integrate_blocks(depth, camera.fx, camera.fy, camera.cx, camera.cy, geometry.inverse(T_V_C),
                                  self.voxel, self.trunc, self.trunc_behind, float(self.params.max_weight), blocks,
                                  self.tsdf, self.weight)

    def raycast(self, camera: PinholeCamera, T_W_C: np.ndarray, max_range_m: float = 10.0):
        """(depth, vertices, normals) seen from T_W_C; vertices and normals in the world frame."""
        x_over_z, y_over_z = camera.rays()
        depth, vertices, normals = k.raycast(self.T_V_W @ T_W_C, x_over_z, y_over_z, self.tsdf, self.blocks_seen,
                                             self.voxel, self.trunc, self.params.raycast_step_factor, max_range_m)
        t = self.T_W_V[:3, 3].astype(np.float32)
        if (self.T_W_V[:3, :3] == np.eye(3)).all():  # KinectFusion's volume is not turned in the world
            return depth, vertices + t, normals
        R = self.T_W_V[:3, :3].astype(np.float32)
        return depth, vertices @ R.T + t, normals @ R.T

    def surface_points(self) -> tuple[np.ndarray, np.ndarray]:
        """Zero crossings (world frame) with unit normals pointing out of the surface; extracted once
        per state of the volume (the Fused anchor and the cloud both ask; read-only arrays)."""
        if self._surface is None or self._surface[0] != self._updates:
            points, normals = k.extract_surface_points(self.tsdf, self.voxel)
            points = points @ self.T_W_V[:3, :3].T + self.T_W_V[:3, 3]
            normals = normals @ self.T_W_V[:3, :3].T
            points.flags.writeable = normals.flags.writeable = False
            self._surface = (self._updates, points, normals)
        return self._surface[1], self._surface[2]


class TrackingLost(FrameSkipped):
    """ICP could not give a trustworthy pose; the frame is not integrated. stats: the ICP's
    per-level statistics up to where it gave up (as _icp returns them), where known."""

    stats: dict | None = None


def _exp(xi: np.ndarray) -> np.ndarray:
    return geometry.transform(Rotation.from_rotvec(xi[:3]).as_matrix(), xi[3:])


class KinfuTracker:
    """Frame-to-model tracking + integration on one TSDF volume (Newcombe et al. 2011)."""

    def __init__(self, volume: TsdfVolume, params: KinfuParams) -> None:
        self.volume = volume
        self.params = params
        self.T_W_C: np.ndarray | None = None
        self._model = None  # per level: (camera, vertices, normals) raycast at T_W_C
        # called with each frame's ICP statistics (None if unknown) before the frame changes anything:
        # where a sweep forks the runs that would have tracked this frame differently (KinfuModel.fork)
        self.on_tracked = None
        # per-frame maps reused frame after frame: fresh ones cost ~2 k page faults and ~3 ms a
        # 640x480 frame (measured: 320 k minor faults over a 146-frame scan, 2.8 k when reused)
        self._buffers: dict[tuple, np.ndarray] = {}

    def fork(self, params: KinfuParams) -> KinfuTracker:
        """An independent tracker in this one's state, continuing under params (other ICP caps)."""
        twin = copy.copy(self)
        twin.params, twin.volume = params, self.volume.copy(params)
        twin._buffers, twin.on_tracked = {}, None
        return twin  # T_W_C and the model maps are replaced frame by frame, never written: shared

    def _buffer(self, name: str, shape: tuple, dtype=np.float32) -> np.ndarray:
        key = (name, shape, np.dtype(dtype))
        if key not in self._buffers:
            self._buffers[key] = np.empty(shape, dtype)
        return self._buffers[key]

    @property
    def initialised(self) -> bool:
        return self.T_W_C is not None

    def reset(self) -> None:
        self.volume.reset()
        self.T_W_C = None
        self._model = None

    def _prepare(self, depth: np.ndarray, camera: PinholeCamera, derived: dict | None = None):
        """Bilateral filter, pyramid, vertex and normal maps per level (fine first).

        derived: the frame's memo (DepthFrame.derived) where it is replayed again: the maps are made
        once per frame and these parameters, read-only, and kept there (else in reused buffers)."""
        p = self.params
        key = ("kinfu_levels", p.depth_truncation_m, p.bilateral_kernel_size, p.bilateral_sigma_depth_m,
               p.bilateral_sigma_spatial_px, p.pyramid_levels)
        if derived is not None and key in derived:
            return derived[key]
        buf = self._buffer
        shapes = [(depth.shape[0] >> level, depth.shape[1] >> level, 3) for level in range(p.pyramid_levels)]
        if derived is not None:
            # the kept maps of all levels in one allocation: above 4 MiB numpy asks for huge pages,
            # which the ICP passes over them then miss in the TLB less often
            kept = np.empty(2 * sum(math.prod(shape) for shape in shapes), np.float32)
            offsets = np.cumsum([0] + [math.prod(shape) for shape in shapes for _ in range(2)])
            maps = [kept[offsets[n]:offsets[n + 1]].reshape(shapes[n // 2]) for n in range(2 * len(shapes))]
        else:
            maps = [buf(f"{name}{level}", shape) for level, shape in enumerate(shapes)
                    for name in ("vertices", "normals")]
        filtered = k.bilateral_filter(depth, p.bilateral_kernel_size, p.bilateral_sigma_depth_m,
                                      p.bilateral_sigma_spatial_px, buf("filtered", depth.shape),
                                      buf("zero_filled", depth.shape))
        levels = []
        for level in range(p.pyramid_levels):
            if level:
                filtered = k.pyramid_down(filtered, 3 * p.bilateral_sigma_depth_m,
                                          buf(f"depth{level}", shapes[level][:2]))
            cam = level_camera(camera, level)
            vertices, normals = k.vertex_normal_maps(filtered, cam.fx, cam.fy, cam.cx, cam.cy, maps[2 * level],
                                                     maps[2 * level + 1])
            levels.append((cam, vertices, normals))
        if derived is not None:
            for _, vertices, normals in levels:
                vertices.flags.writeable = normals.flags.writeable = False
            derived[key] = levels
        return levels

    def _render_model(self, camera: PinholeCamera) -> None:
        """One raycast at every `model_stride`-th pixel; coarser levels take every 2^l-th pixel of it,
        each with the intrinsics of its subsampling (not those of the block-averaged frame pyramid)."""
        stride = self.params.model_stride
        _, vertices, normals = self.volume.raycast(_strided(camera, stride), self.T_W_C)
        self._model = []
        for level in range(self.params.pyramid_levels):
            s = 2 ** level
            m = s * stride
            self._model.append((_strided(camera, m), vertices[::s, ::s], normals[::s, ::s]))

    def _icp(self, levels, T: np.ndarray, solve, huber_delta: float = 0.0) -> tuple[np.ndarray, dict]:
        """Projective ICP against the model, coarse to fine. solve(A, b, inliers, level, T) returns the
        update xi, or None to leave the level; iterations also stop once an update is negligible or
        undoes the one before (KinfuParams.icp_stop_on_cycle). stats["capped"]: per level (coarse
        first, as every list in stats), whether it ran to its iteration cap (no stop before it)."""
        p = self.params
        T_P_W = geometry.inverse(self.T_W_C)
        cos_angle = math.cos(math.radians(p.icp_angle_threshold_deg))
        stats = {"inliers": [], "rmse_m": [], "iterations": [], "capped": []}
        for level in reversed(range(p.pyramid_levels)):
            cam, vertices, normals = levels[level]
            model_cam, model_vertices, model_normals = self._model[level]
            inliers, sse, done, capped = 0, 0.0, 0, False
            xi_before = None
            try:
                for _ in range(p.icp_iterations[level]):
                    A, b, inliers, sse = k.icp_reduce(vertices, normals, T, model_vertices, model_normals, T_P_W,
                                                      model_cam.fx, model_cam.fy, model_cam.cx, model_cam.cy,
                                                      p.icp_distance_threshold_m, cos_angle, ICP_CHUNKS, huber_delta)
                    done += 1
                    xi = solve(A, b, inliers, level, T)
                    if xi is None:
                        break
                    undoes_last = xi_before is not None and np.abs(xi + xi_before).max() < p.icp_convergence
                    if p.icp_stop_on_cycle and undoes_last:
                        T = _exp(0.5 * xi) @ T  # halfway between the two states it flips between
                        break
                    T = _exp(xi) @ T
                    if np.abs(xi).max() < p.icp_convergence:
                        break
                    xi_before = xi
                else:
                    capped = True
            except TrackingLost as err:  # solve gave up in iteration `done` of this level
                stats["iterations"].append(done)
                stats["capped"].append(False)
                err.stats = stats
                raise
            stats["inliers"].append(int(inliers))
            stats["rmse_m"].append(math.sqrt(sse / inliers) if inliers else float("nan"))
            stats["iterations"].append(done)
            stats["capped"].append(capped)
        return T, stats

    def _track(self, levels) -> tuple[np.ndarray, dict]:
        p = self.params
        eigenvalues = []

        def solve(A, b, inliers, level, T):
            if inliers < 6:
                return None
            eigenvalues[:] = np.linalg.eigvalsh(A)
            if not eigenvalues[0] > p.min_eigenvalue_ratio * eigenvalues[-1]:
                if level == 0:
                    raise TrackingLost(f"ICP system singular at the finest level (eigenvalues "
                                       f"{eigenvalues[0]:.3g} ... {eigenvalues[-1]:.3g})",
                                       reason="tracking_ill_conditioned")
                return None  # a coarse level that cannot constrain every direction hands over to the finer
            return np.linalg.solve(A, b)

        T, stats = self._icp(levels, self.T_W_C.copy(), solve)
        try:
            self._check(levels, stats, self.T_W_C, T, need_inliers=True, what="ICP jumped")
        except TrackingLost as err:
            err.stats = stats
            raise
        stats["eigenvalues"] = [float(e) for e in eigenvalues]
        return T, stats

    def _check(self, levels, stats, T_from, T, *, need_inliers: bool, what: str) -> float:
        """Tracking failure: too few correspondences at the finest level, or an implausible jump
        from T_from; returns the rotation of that step in degrees."""
        p = self.params
        inliers = stats["inliers"][-1]
        normals = levels[0][2]
        # counting the pixels with a normal costs a pass over the image: only when it can matter
        if need_inliers and inliers < max(6, p.min_inlier_fraction * normals.shape[0] * normals.shape[1]):
            with_normal = int(np.count_nonzero(~np.isnan(normals[..., 0])))
            if inliers < max(6, p.min_inlier_fraction * with_normal):
                raise TrackingLost(f"ICP found {inliers} correspondences for {with_normal} pixels",
                                   reason="tracking_too_few_correspondences")
        step = geometry.inverse(T_from) @ T
        moved = float(np.linalg.norm(step[:3, 3]))
        turned = float(np.degrees(Rotation.from_matrix(step[:3, :3]).magnitude()))
        if moved > p.max_jump_m or turned > p.max_jump_deg:
            raise TrackingLost(f"{what} {moved:.3f} m / {turned:.1f} deg in one frame", reason="tracking_jump")
        return turned

    def process(self, depth: np.ndarray, camera: PinholeCamera, T_W_C_first: np.ndarray | None, tracker=None,
                derived: dict | None = None):
        """Track (after the first frame) and integrate one depth image; returns (T_W_C, diagnostics).

        tracker: levels -> (T_W_C, stats), replacing KinectFusion's own ICP (the Fused approach's).
        derived: the frame's memo of preprocessing (DepthFrame.derived), or None."""
        p = self.params
        if p.depth_truncation_m > 0:
            depth = np.where(depth <= p.depth_truncation_m, depth, np.nan).astype(np.float32)
        timings = {}
        start = time.perf_counter()
        if not self.initialised:
            if T_W_C_first is None:
                raise FrameSkipped("the first image needs a pose", reason="no_initial_pose")
            T, stats = np.asarray(T_W_C_first, float), {}
        else:
            levels = self._prepare(depth, camera, derived)
            timings["preprocess_ms"] = 1e3 * (time.perf_counter() - start)
            start = time.perf_counter()
            try:
                T, stats = (tracker or self._track)(levels)  # TrackingLost: pose and model stay as they were
            except TrackingLost as err:
                self.on_tracked and self.on_tracked(err.stats)
                raise
            timings["track_ms"] = 1e3 * (time.perf_counter() - start)
            self.on_tracked and self.on_tracked(stats)
        start = time.perf_counter()
        updated = self.volume.integrate(depth, camera, T)
        timings["integrate_ms"] = 1e3 * (time.perf_counter() - start)
        self.T_W_C = T
        start = time.perf_counter()
        self._render_model(camera)
        timings["raycast_ms"] = 1e3 * (time.perf_counter() - start)
        return T, {**stats, "voxels_updated": int(updated), **timings}


class KinfuModel:
    """One compartment reconstructed by KinectFusion; the world frame is the compartment frame."""

    name = "kinfu"
    # parameters that only cap how long a step may iterate: runs differing in nothing else compute
    # the same frames until one of them tracks a frame differently (same_path), and fork there
    bounded_params: tuple[str, ...] = ("icp_iterations",)

    def __init__(self, compartment: Compartment, params: KinfuParams) -> None:
        self.compartment = compartment
        self.params = params
        self.grid = VoxelGrid.for_compartment(compartment, params.voxel_size_m)
        m = params.volume_margin_m
        x_end, y_end, z_end = compartment.half_extents_m
        dims = [math.ceil((2 * e + 2 * m) / params.voxel_size_m) for e in (x_end, y_end, z_end)]
        T_C_V = geometry.transform(None, (-x_end - m, -y_end - m, -z_end - m))
        self.tracker = KinfuTracker(TsdfVolume(T_C_V, dims, params), params)

    @property
    def requires_pose_hint(self) -> bool:
        return not self.tracker.initialised  # tf gives the first pose only (§2.2.2)

    def reset(self) -> None:
        self.tracker.reset()

    def same_path(self, stats: dict | None, params: KinfuParams) -> bool:
        """Whether a run under params (differing from this one's in bounded_params only) would have
        tracked the frame whose ICP statistics are `stats` exactly as this run did: at each level ICP
        reached, it stopped before params' cap, or ran to a cap equal to params'. Unknown statistics
        (None, or without the levels' counts) never are."""
        caps = params.icp_iterations
        if stats is None or "capped" not in stats or len(caps) != len(self.params.icp_iterations):
            return False
        levels = reversed(range(len(caps)))  # the statistics run coarse to fine
        return all(done == caps[level] if capped else done <= caps[level]
                   for level, done, capped in zip(levels, stats["iterations"], stats["capped"]))

    def fork(self, params: KinfuParams) -> KinfuModel:
        """An independent model in this one's state, continuing under params (bounded_params only)."""
        twin = copy.copy(self)
        twin.params, twin.tracker = params, self.tracker.fork(params)
        return twin

    @property
    def on_tracked(self):
        return self.tracker.on_tracked

    @on_tracked.setter
    def on_tracked(self, callback) -> None:
        self.tracker.on_tracked = callback

    def integrate(self, frame: DepthFrame, T_C_S_hint: np.ndarray | None):
        return self.tracker.process(frame.depth_m, frame.camera, T_C_S_hint, derived=frame.derived)

    def T_C_W(self) -> np.ndarray:
        """Where the tracker's world frame sits in the compartment frame: the same frame here (the
        first tf pose anchors it); the Fused approach re-anchors it from every frame's tf."""
        return np.eye(4)

    def projection(self) -> np.ndarray:
        g = self.grid
        v = g.voxel_size_m
        n_x, n_z = g.projection_shape
        fall_through = np.float32(v * (g.j_max - g.j_min + 1))
        if self.params.projection is ProjectionMethod.POINTS:
            return project_points(self.cloud()[0], g)
        vol = self.tracker.volume
        y_front = (g.j_max + 1) * v
        y_back = g.j_min * v
        T_V_C = vol.T_V_W @ geometry.inverse(self.T_C_W())
        y_hit, observed = k.front_projection(vol.tsdf, vol.blocks_seen, vol.voxel, vol.trunc, T_V_C, g.i_min, g.k_min,
                                             n_x, n_z, y_front, y_back, v)
        # the cell holding the surface, as Alg. 2 reports it: v * (j_max - j)
        j = np.floor(y_hit / v + 1e-9)
        D = np.where(np.isnan(y_hit), fall_through, v * (g.j_max - j))
        return self._unobserved_prior(D, observed).astype(np.float32)

    def _unobserved_prior(self, D: np.ndarray, observed: np.ndarray) -> np.ndarray:
        """What a cell the scan never observed shows: nothing up to the back (the fall-through)."""
        return D

    def cloud(self) -> tuple[np.ndarray, np.ndarray | None, dict]:
        points, normals = self.tracker.volume.surface_points()
        T = self.T_C_W()
        return points @ T[:3, :3].T + T[:3, 3], normals @ T[:3, :3].T, {}


def project_points(points: np.ndarray, grid: VoxelGrid) -> np.ndarray:
    """Thesis Alg. 3: start from the back side, keep each cell's smallest j_max v - p_y."""
    v = grid.voxel_size_m
    n_x, n_z = grid.projection_shape
    D = np.full((n_x, n_z), v * (grid.j_max - grid.j_min), np.float32)
    if len(points):
        i = np.floor(points[:, 0] / v).astype(np.int64) - grid.i_min
        j = np.floor(points[:, 1] / v).astype(np.int64)
        kk = np.floor(points[:, 2] / v).astype(np.int64) - grid.k_min
        inside = (i >= 0) & (i < n_x) & (kk >= 0) & (kk < n_z) & (j >= grid.j_min) & (j <= grid.j_max)
        d = (grid.j_max * v - points[inside, 1]).astype(np.float32)
        np.minimum.at(D, (i[inside], kk[inside]), d)
    return D
