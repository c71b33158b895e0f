"""The KinectFusion approach (Newcombe et al., ISMAR 2011): frame-to-model tracking and TSDF
integration; tf gives the first pose only (§2.2.2), and after lost frames the start of the recovery
search where the recording has tf. Its model frame M is the compartment frame."""

from __future__ import annotations

import copy
import math
import time

import numpy as np

from shelfscan import geometry
from shelfscan.compartment import Compartment
from shelfscan.config import FrontMap, KinfuParams, ProjectionMethod
from shelfscan.errors import FrameSkipped, SkipReason, TrackingLost
from shelfscan.frames import DepthFrame
from shelfscan.geometry import PinholeCamera
from shelfscan.recon.approaches.base import Tracked
from shelfscan.recon.grid import VoxelGrid
from shelfscan.recon.projection import direct_projection, project_points
from shelfscan.recon.tracking import so3
from shelfscan.recon.tracking.icp import ModelView, recover_kinfu, track_kinfu
from shelfscan.recon.tracking.preprocess import FrameBuffers, prepare_levels, strided_camera, truncated_depth
from shelfscan.recon.tsdf.volume import TsdfVolume

# a prediction spans at most this many of the last frame intervals (a gap in the stream: the motion
# before it says little about the motion across it)
MAX_PREDICTION_RATIO = 3.0


def _ms_since(start: float) -> float:
    return 1e3 * (time.perf_counter() - start)


class FrameToModel:
    """KinectFusion's state over one TSDF volume: the last pose T_M_S and the model raycast there,
    which the next frame is tracked against. Shared by the KinectFusion and Fused models, whose
    tracking differs (tracking.icp.track_kinfu, tracking.prior.track_with_prior)."""

    def __init__(self, volume: TsdfVolume, params) -> None:
        self.volume = volume
        self.params = params
        self.T_M_S: np.ndarray | None = None
        self.stamp_ns: int | None = None  # the last integrated frame's
        self.before: tuple[int, np.ndarray] | None = None  # (stamp, pose) of the one integrated before it
        self.model: ModelView | None = None
        self.buffers = FrameBuffers()

    @property
    def initialised(self) -> bool:
        return self.T_M_S is not None

    def reset(self) -> None:
        self.volume.reset()
        self.T_M_S = None
        self.stamp_ns = self.before = None
        self.model = None

    def predicted_pose(self, stamp_ns: int) -> np.ndarray:
        """The pose at stamp_ns if the sensor goes on turning as between the last two integrated
        frames (that rotation, about the sensor, scaled by the ratio of the intervals, at most
        MAX_PREDICTION_RATIO), at the last position; the last pose where there is no such motion."""
        if self.before is None:
            return self.T_M_S
        stamp_before, T_before = self.before
        interval_ns, since_ns = self.stamp_ns - stamp_before, stamp_ns - self.stamp_ns
        if interval_ns <= 0 or since_ns <= 0:
            return self.T_M_S
        ratio = min(since_ns / interval_ns, MAX_PREDICTION_RATIO)
        step = geometry.inverse(T_before) @ self.T_M_S  # T_before @ step = the last pose
        rotation = so3.matrix_from_rotvec(ratio * so3.rotvec_from_matrix(step[:3, :3]))
        return self.T_M_S @ geometry.transform(rotation, np.zeros(3))

    def fork(self, params) -> FrameToModel:
        """An independent copy in this one's state, continuing under params (other ICP caps)."""
        twin = copy.copy(self)
        twin.params, twin.volume, twin.buffers = params, self.volume.copy(), FrameBuffers()
        return twin  # the pose and the model maps are replaced frame by frame, never written: shared

    def depth(self, frame: DepthFrame) -> np.ndarray:
        """The frame's depth as the model takes it (beyond depth_truncation_m dropped)."""
        limit = self.params.depth_truncation_m
        if limit > 0:
            return truncated_depth(depth_m=frame.depth_m, limit_m=limit)
        return frame.depth_m

    def levels(self, depth_m: np.ndarray, frame: DepthFrame):
        return prepare_levels(depth_m, frame.camera, self.params, self.buffers, frame.derived)

    def prepare(self, frame: DepthFrame) -> None:
        """The frame's filtered pyramid, kept in frame.derived for its tracking (a frame without
        that memo is left alone)."""
        if frame.derived is not None:
            self.levels(self.depth(frame), frame)

    def first(self, frame: DepthFrame, T_M_S: np.ndarray | None) -> Tracked:
        """The first frame: its pose is given (tf), not tracked."""
        if T_M_S is None:
            raise FrameSkipped("the first image needs a pose", reason=SkipReason.NO_INITIAL_POSE)
        return Tracked(np.asarray(T_M_S, float), None, {}, self.depth(frame))

    def commit(self, frame: DepthFrame, tracked: Tracked) -> dict:
        timings = dict(tracked.timings_ms)
        start = time.perf_counter()
        updated = self.volume.integrate(tracked.depth_m, frame.camera, tracked.T_M_S)
        timings["integrate_ms"] = _ms_since(start)
        if self.T_M_S is not None:  # stamp_ns is set with it
            self.before = (self.stamp_ns, self.T_M_S)
        self.T_M_S, self.stamp_ns = tracked.T_M_S, frame.stamp_ns
        start = time.perf_counter()
        self._render_model(frame.camera)
        timings["raycast_ms"] = _ms_since(start)
        return {**(tracked.stats or {}), "voxels_updated": int(updated), **timings}

    def _render_model(self, camera: PinholeCamera) -> None:
        """One raycast at every `model_stride`-th pixel; coarser levels take every 2^l-th pixel of it,
        each with the intrinsics of its subsampling (not those of the block-averaged frame pyramid)."""
        stride = self.params.model_stride
        _, vertices, normals = self.volume.raycast(
            strided_camera(camera, stride), self.T_M_S, max_range_m=self.params.model_range_m
        )
        levels = []
        for level in range(self.params.pyramid_levels):
            s = 2**level
            levels.append((strided_camera(camera, s * stride), vertices[::s, ::s], normals[::s, ::s]))
        self.model = ModelView(levels, self.T_M_S)


def compartment_volume(compartment: Compartment, params) -> TsdfVolume:
    """A TSDF volume over the compartment and volume_margin_m around it (its boards, back panel and
    pillars), in the compartment frame."""
    m = params.volume_margin_m
    x_end, y_end, z_end = compartment.half_extents_m
    dims = [math.ceil((2 * e + 2 * m) / params.voxel_size_m) for e in (x_end, y_end, z_end)]
    T_C_V = geometry.transform(None, (-x_end - m, -y_end - m, -z_end - m))
    return TsdfVolume.for_params(T_C_V, dims, params)


def tsdf_projection(
    core: FrameToModel, compartment: Compartment, grid: VoxelGrid, T_C_M: np.ndarray, params
) -> tuple[np.ndarray, np.ndarray]:
    """(D, observed) of a TSDF model whose frame M sits at T_C_M, by params.projection, as
    params.front_map says."""
    front_y_m = compartment.depth_m / 2 if params.front_map is FrontMap.SUBVOXEL else None
    if params.projection is ProjectionMethod.POINTS:
        points, _ = core.volume.surface_points()
        points_C = points @ T_C_M[:3, :3].T + T_C_M[:3, 3]
        D = project_points(points_C=points_C, grid=grid, front_y_m=front_y_m)
        return D, np.ones(D.shape, bool)
    vol = core.volume
    return direct_projection(
        tsdf=vol.dense_tsdf(),
        block_mask=vol.allocated,
        voxel_size_m=vol.voxel,
        truncation_m=vol.trunc,
        T_V_C=vol.T_V_M @ geometry.inverse(T_C_M),
        grid=grid,
        front_y_m=front_y_m,
    )


def tsdf_cloud(core: FrameToModel, T_C_M: np.ndarray) -> tuple[np.ndarray, np.ndarray, dict]:
    points, normals = core.volume.surface_points()
    return points @ T_C_M[:3, :3].T + T_C_M[:3, 3], normals @ T_C_M[:3, :3].T, {}


def tsdf_mesh(core: FrameToModel, T_C_M: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    vertices, triangles, normals = core.volume.surface_mesh()
    return vertices @ T_C_M[:3, :3].T + T_C_M[:3, 3], triangles, normals @ T_C_M[:3, :3].T


class KinfuModel:
    """One compartment (or a free volume: compartment None) reconstructed by KinectFusion."""

    name = "kinfu"
    # parameters that only cap how long a step may iterate: runs differing in nothing else compute
    # the same frames until one of them tracks a frame differently (same_path), and fork there
    bounded_params: tuple[str, ...] = ("icp_iterations",)

    def __init__(self, compartment: Compartment | None, params: KinfuParams, volume: TsdfVolume | None = None) -> None:
        self.compartment = compartment
        self.params = params
        self.grid = None if compartment is None else VoxelGrid.for_compartment(compartment, params.voxel_size_m)
        if volume is None:
            volume = compartment_volume(compartment, params)
        self.core = FrameToModel(volume, params)
        self._losses()

    def _losses(self) -> None:
        self.frames_lost = 0  # lost in a row, up to the last frame
        self.recovered = 0  # frames that ended a loss
        self.longest_loss = 0

    @property
    def requires_pose_hint(self) -> bool:
        return not self.core.initialised  # tf gives the first pose only (§2.2.2)

    @property
    def wants_pose_hint(self) -> bool:
        """A lost model takes tf's pose, where there is one, as the start of its recovery search."""
        return self.core.initialised and self.frames_lost > 0 and self.params.recover

    def reset(self) -> None:
        self.core.reset()
        self._losses()

    def track(self, frame: DepthFrame, T_C_S_hint: np.ndarray | None) -> Tracked:
        core = self.core
        if not core.initialised:
            return core.first(frame, T_C_S_hint)
        start = time.perf_counter()
        depth = core.depth(frame)
        levels = core.levels(depth, frame)
        timings = {"preprocess_ms": _ms_since(start)}
        start = time.perf_counter()
        # TrackingLost: nothing changed (skipped() counts the loss)
        if self.frames_lost and self.params.recover:
            T, stats = recover_kinfu(levels, core.model, T_C_S_hint, self.frames_lost, self.params)
        else:
            start_pose = core.predicted_pose(frame.stamp_ns) if self.params.predict_rotation else None
            T, stats = track_kinfu(levels, core.model, self.params, start_pose)
        timings["track_ms"] = _ms_since(start)
        return Tracked(T, stats, timings, depth)

    def prepare(self, frame: DepthFrame) -> None:
        self.core.prepare(frame)

    def commit(self, frame: DepthFrame, tracked: Tracked) -> dict:
        if self.frames_lost:
            self.recovered += 1
            self.frames_lost = 0
        return self.core.commit(frame, tracked)

    def skipped(self, reason: FrameSkipped) -> None:
        """The aggregator's word that a frame was not taken: a tracking loss starts or goes on."""
        if isinstance(reason, TrackingLost) and self.core.initialised:
            self.frames_lost += 1
            self.longest_loss = max(self.longest_loss, self.frames_lost)

    def same_path(self, stats: dict | None, params: KinfuParams) -> bool:
        """Whether a run under params (differing from this one's in bounded_params only) would have
        tracked the frame whose ICP statistics are `stats` exactly as this run did: at each level ICP
        reached, it stopped before params' cap, or ran to a cap equal to params'. Unknown statistics
        (None, or without the levels' counts) never are."""
        caps = params.icp_iterations
        if stats is None or "capped" not in stats or len(caps) != len(self.params.icp_iterations):
            return False
        if self.frames_lost:  # a recovery's search runs other caps: never shared
            return False
        levels = reversed(range(len(caps)))  # the statistics run coarse to fine
        return all(
            done == caps[level] if capped else done <= caps[level]
            for level, done, capped in zip(levels, stats["iterations"], stats["capped"])
        )

    def fork(self, params: KinfuParams) -> KinfuModel:
        """An independent model in this one's state, continuing under params (bounded_params only)."""
        twin = copy.copy(self)
        twin.params, twin.core = params, self.core.fork(params)
        return twin

    def T_C_M(self) -> np.ndarray:
        return np.eye(4)  # the first tf pose anchors the model in the compartment for good

    def projection(self) -> np.ndarray:
        D, _ = tsdf_projection(self.core, self.compartment, self.grid, self.T_C_M(), self.params)
        return D.astype(np.float32)

    def cloud(self) -> tuple[np.ndarray, np.ndarray | None, dict]:
        return tsdf_cloud(self.core, self.T_C_M())

    def mesh(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return tsdf_mesh(self.core, self.T_C_M())

    def summary(self) -> dict:
        return {
            "recovered": self.recovered,
            "longest_loss_frames": self.longest_loss,
            "volume": self.core.volume.summary(),
        }
