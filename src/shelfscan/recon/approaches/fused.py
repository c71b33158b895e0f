"""The Fused approach: depth alignment that keeps the odometry where the shelf cannot constrain the pose.

Composition of KinectFusion's parts: each frame starts from the previous estimate moved by the tf
increment between the two image stamps and is tracked against the model with that increment as a
prior (tracking.prior: MAP ICP with solution remapping); the model frame M is re-anchored in the
compartment from every frame's tf pose and then by the compartment's own faces (recon.anchor).
"""

from __future__ import annotations

import time

import numpy as np

from shelfscan import geometry
from shelfscan.compartment import Compartment
from shelfscan.config import FusedParams
from shelfscan.errors import FrameSkipped, SkipReason
from shelfscan.frames import DepthFrame
from shelfscan.recon.anchor import TfAnchor, structure_offset
from shelfscan.recon.approaches.base import Tracked
from shelfscan.recon.approaches.kinfu import (
    FrameToModel,
    compartment_volume,
    tsdf_cloud,
    tsdf_mesh,
    tsdf_projection,
)
from shelfscan.recon.grid import VoxelGrid
from shelfscan.recon.tracking.prior import prior_information, track_with_prior, with_plane_motion


def _ms_since(start: float) -> float:
    return 1e3 * (time.perf_counter() - start)


class FusedModel:
    name = "fused"
    requires_pose_hint = True  # the increment of every frame comes from tf
    # its tracking also reads tf and the frame's time: same_path would have to compare those too
    bounded_params: tuple[str, ...] = ()

    def __init__(self, compartment: Compartment, params: FusedParams) -> None:
        self.compartment = compartment
        self.params = params
        self.grid = VoxelGrid.for_compartment(compartment, params.voxel_size_m)
        self.core = FrameToModel(compartment_volume(compartment, params), params)
        self.anchor = TfAnchor()
        self._hint_before: np.ndarray | None = None  # the last integrated frame's tf pose and stamp
        self._stamp_before: int | None = None
        self._anchor_cache: tuple[tuple, np.ndarray, dict] | None = None

    def reset(self) -> None:
        self.core.reset()
        self.anchor = TfAnchor()
        self._hint_before = self._stamp_before = None
        self._anchor_cache = None

    def track(self, frame: DepthFrame, T_C_S_hint: np.ndarray | None) -> Tracked:
        if T_C_S_hint is None:
            raise FrameSkipped("the Fused approach needs the tf pose of every image", reason=SkipReason.NO_POSE_HINT)
        core, p = self.core, self.params
        if not core.initialised:
            tracked = core.first(frame, T_C_S_hint)
            tracked.private = (T_C_S_hint, None)
            return tracked
        increment = geometry.inverse(self._hint_before) @ T_C_S_hint  # what tf says the sensor did
        T_prior = core.T_M_S @ increment
        distance = float(np.linalg.norm(increment[:3, 3]))
        dt_s = (frame.stamp_ns - self._stamp_before) / 1e9
        info = prior_information(distance, dt_s, p)
        if p.plane_motion_prior:
            T_prior, info = with_plane_motion(T_prior, info, dt_s, core.T_M_S, p)
        start = time.perf_counter()
        depth = core.depth(frame)
        levels = core.levels(depth, frame)
        timings = {"preprocess_ms": _ms_since(start)}
        start = time.perf_counter()
        T, stats, degenerate_xyz = track_with_prior(levels, core.model, T_prior, info, p)
        timings["track_ms"] = _ms_since(start)
        return Tracked(T, stats, timings, depth, private=(T_C_S_hint, degenerate_xyz))

    def prepare(self, frame: DepthFrame) -> None:
        self.core.prepare(frame)

    def commit(self, frame: DepthFrame, tracked: Tracked) -> dict:
        diagnostics = self.core.commit(frame, tracked)
        T_C_S_hint, degenerate_xyz = tracked.private
        if degenerate_xyz is not None:
            self.anchor.add_degenerate(degenerate_xyz)
        self._hint_before, self._stamp_before = T_C_S_hint, frame.stamp_ns
        self.anchor.add(frame.stamp_ns, np.asarray(T_C_S_hint, float), tracked.T_M_S)
        return diagnostics

    def _anchored(self) -> tuple[np.ndarray, dict]:
        """(T_C_M, what fixed it); computed once per integrated frame count and parameters (outputs
        ask three times)."""
        n = self.anchor.frames
        if self._anchor_cache is None or self._anchor_cache[0] != (n, self.params):
            p = self.params
            T = self.anchor.T_C_M(p.reanchor_max_trend_m) if p.reanchor else np.eye(4)
            info = {"frames": n}
            if p.structure_anchor and n:
                points, normals = self.core.volume.surface_points()
                offset, counts = structure_offset(
                    points @ T[:3, :3].T + T[:3, 3],
                    normals @ T[:3, :3].T,
                    self.compartment,
                    p.structure_window_m,
                    p.structure_min_points,
                    travel_axis=self.anchor.travel_axis,
                )
                # Along an axis the depth left to tf for part of the scan, the tracked poses there carry
                # tf's error of that moment, so the faces' offset (seen from a few frames, often only near
                # the pillars) fits those frames, and tf's mean the others: weight by the constrained share.
                weight = 1.0 - self.anchor.degenerate_share if p.structure_weight_by_constraint else np.ones(3)
                offset = offset * weight
                T = geometry.transform(None, offset) @ T
                info.update(
                    structure_offset_m=offset.tolist(),
                    structure_points=counts,
                    structure_weight=weight.tolist(),
                    travel_axis=self.anchor.travel_axis,
                )
            info["T_C_M"] = T.tolist()
            self._anchor_cache = ((n, self.params), T, info)
        return self._anchor_cache[1], self._anchor_cache[2]

    def T_C_M(self) -> np.ndarray:
        return self._anchored()[0]

    def projection(self) -> np.ndarray:
        D, observed = tsdf_projection(self.core, self.compartment, self.grid, self.T_C_M(), self.params)
        if self.params.structure_prior:  # (Alg. 3 over points reports every cell observed: no change)
            D = self._unobserved_as_empty(D, observed)
        return D.astype(np.float32)

    def _unobserved_as_empty(self, D: np.ndarray, observed: np.ndarray) -> np.ndarray:
        """A cell where the scan observed neither a surface nor free space (its lines met only unseen
        voxels, or the inside of a solid) shows the empty compartment, as the structure anchor assumes
        it: the projection's outermost rows and columns touch the boards and pillars (the grid's cells
        [i v, (i + 1) v) put the faces at -x_end, -z_end on their lower edges and x_end, z_end inside
        the last ones), which reach the front side: distance 0 there; the back panel elsewhere. The
        boards' and pillars' front faces are often out of every view (the larger half of the
        realistic projections' mismatch)."""
        ring = np.zeros(D.shape, bool)
        ring[[0, -1], :] = ring[:, [0, -1]] = True
        return np.where(ring & ~observed, 0.0, D)

    def cloud(self) -> tuple[np.ndarray, np.ndarray | None, dict]:
        return tsdf_cloud(self.core, self.T_C_M())

    def mesh(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return tsdf_mesh(self.core, self.T_C_M())

    def summary(self) -> dict:
        """Where the anchor put the model, and why."""
        return {"anchor": self._anchored()[1]}
