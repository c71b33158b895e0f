"""The Assisted approach: tf poses + occupancy voxels (thesis Alg. 1 and 2)."""

from __future__ import annotations

import numpy as np

from shelfscan import geometry
from shelfscan.compartment import Compartment
from shelfscan.config import AssistedParams, FrontMap, UpdateRule
from shelfscan.frames import DepthFrame
from shelfscan.recon.approaches.base import Tracked
from shelfscan.recon.grid import VoxelGrid
from shelfscan.recon.occupancy import integrate_points
from shelfscan.recon.projection import project_first_hit


class AssistedModel:
    """One compartment's occupancy model. The pose hint from tf is taken as the pose (M = C)."""

    name = "assisted"
    requires_pose_hint = True  # every pose comes from tf
    bounded_params: tuple[str, ...] = ()

    def __init__(self, compartment: Compartment, params: AssistedParams) -> None:
        self.compartment = compartment
        self.params = params
        self.grid = VoxelGrid.for_compartment(compartment, params.voxel_size_m)
        subvoxel = params.front_map is FrontMap.SUBVOXEL
        # uint16 hit counts, and for the sub-voxel map a float32 sum of the points' y per voxel
        self.grid.check_memory(2 + 4 * subvoxel, params.max_grid_bytes, "Assisted hit-count")
        self.counts = np.zeros(self.grid.shape, np.uint16)
        self.y_sums = np.zeros(self.grid.shape, np.float32) if subvoxel else None

    @property
    def min_hits(self) -> int:
        # f = 1 (thesis §2.2.3): a single point marks its voxel occupied.
        return 1 if self.params.update is UpdateRule.BINARY else self.params.min_hits

    def reset(self) -> None:
        self.counts[:] = 0
        if self.y_sums is not None:
            self.y_sums[:] = 0

    def track(self, frame: DepthFrame, T_C_S_hint: np.ndarray) -> Tracked:
        return Tracked(T_C_S_hint)

    def commit(self, frame: DepthFrame, tracked: Tracked) -> dict:
        inside = integrate_points(
            depth_m=frame.depth_m,
            camera=frame.camera,
            T_C_S=tracked.T_M_S,
            grid=self.grid,
            counts=self.counts,
            y_sums=self.y_sums,
        )
        return {"points_in_grid": inside}

    def projection(self) -> np.ndarray:
        return project_first_hit(
            counts=self.counts,
            min_hits=self.min_hits,
            grid=self.grid,
            y_sums=self.y_sums,
            front_y_m=None if self.y_sums is None else self.compartment.depth_m / 2,
        )

    def cloud(self) -> tuple[np.ndarray, np.ndarray | None, dict]:
        """Centres of the occupied voxels in the compartment frame, with their hit counts."""
        idx = np.argwhere(self.counts >= self.min_hits)
        g = self.grid
        offset = np.array([g.i_min, g.j_min, g.k_min])
        centres = (idx + offset + 0.5) * g.voxel_size_m
        return centres, None, {"hits": self.counts[tuple(idx.T)].astype(np.float32)}

    def mesh(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The surface of the occupied voxels (compartment frame): marching cubes at the half level
        of the occupancy, a blocky surface on the voxels' faces' midpoints."""
        from skimage.measure import marching_cubes

        occupied = np.pad((self.counts >= self.min_hits).astype(np.float32), 1)
        if not occupied.any():
            return np.zeros((0, 3)), np.zeros((0, 3), np.int64), np.zeros((0, 3))
        g = self.grid
        v = g.voxel_size_m
        # the occupancy rises into the solid: "ascent" winds the faces out of it (right-hand rule)
        vertices, triangles, _, _ = marching_cubes(occupied, level=0.5, spacing=(v, v, v), gradient_direction="ascent")
        # padded index n is voxel (i_min + n - 1), whose centre lies at (i + .5) v
        vertices = vertices + (np.array([g.i_min, g.j_min, g.k_min]) - 1 + 0.5) * v
        triangles = triangles.astype(np.int64)
        # a binary volume's gradient vanishes at some vertices: normals from the faces instead
        return vertices, triangles, geometry.vertex_normals(vertices, triangles)

    def T_C_M(self) -> np.ndarray:
        return np.eye(4)

    def summary(self) -> dict:
        return {}
