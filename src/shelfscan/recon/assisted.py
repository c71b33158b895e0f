"""The Assisted approach: tf poses + occupancy voxels (thesis Alg. 1 and 2)."""

from __future__ import annotations

import numpy as np

from shelfscan.config import AssistedParams, Compartment, UpdateRule
from shelfscan.io.images import DepthFrame
from shelfscan.recon.grid import VoxelGrid
from shelfscan.recon.kernels.assisted import integrate_points, project_first_hit


class AssistedModel:
    """One compartment's occupancy model. The pose hint from tf is taken as the pose."""

    name = "assisted"

    def __init__(self, compartment: Compartment, params: AssistedParams) -> None:
        self.compartment = compartment
        self.params = params
        self.grid = VoxelGrid.for_compartment(compartment, params.voxel_size_m)
        self.grid.check_memory(np.dtype(np.uint16).itemsize, params.max_grid_bytes, "Assisted hit-count")
        self.counts = np.zeros(self.grid.shape, np.uint16)

    requires_pose_hint = True  # every pose comes from tf

    @property
    def min_hits(self) -> int:
        # f = 1 (thesis §2.2.3): a single point marks its voxel occupied.
        return 1 if self.params.update is UpdateRule.BINARY else self.params.min_hits

    def reset(self) -> None:
        self.counts[:] = 0

    def integrate(self, frame: DepthFrame, T_C_S_hint: np.ndarray) -> tuple[np.ndarray, dict]:
        """Integrate one frame; returns the pose used and per-frame diagnostics."""
        inside = integrate_points(frame.depth_m, frame.camera, T_C_S_hint, self.grid, self.counts)
        return T_C_S_hint, {"points_in_grid": inside}

    def projection(self) -> np.ndarray:
        return project_first_hit(self.counts, self.min_hits, self.grid.voxel_size_m)

    def cloud(self) -> tuple[np.ndarray, np.ndarray | None, dict]:
        """Centres of the occupied voxels in the compartment frame, with their hit counts."""
        idx = np.argwhere(self.counts >= self.min_hits)
        g = self.grid
        offset = np.array([g.i_min, g.j_min, g.k_min])
        centres = (idx + offset + 0.5) * g.voxel_size_m
        return centres, None, {"hits": self.counts[tuple(idx.T)].astype(np.float32)}
