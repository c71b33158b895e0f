"""The dense TSDF volume: arrays and the operations over them (integrate, raycast, surface), over
a fixed box (a compartment and its margin). Scenes without a box (TUM folders) use the block-sparse
volume (recon.tsdf.sparse), which shares this volume's lattice, samplers and update rule."""

from __future__ import annotations

import copy

import numpy as np

from shelfscan import geometry
from shelfscan.errors import ConfigError
from shelfscan.geometry import PinholeCamera
from shelfscan.recon import memory
from shelfscan.recon.tsdf import integrate as _integrate
from shelfscan.recon.tsdf import raycast as _raycast
from shelfscan.recon.tsdf import surface as _surface
from shelfscan.recon.tsdf._sampling import BLOCK, TSDF_SCALE, UNSEEN

BYTES_PER_VOXEL = 3  # int16 TSDF + uint8 weight


class TsdfVolume:
    """A dense TSDF of dims voxels whose frame V sits at T_M_V in the model frame M (where the
    tracker's poses live)."""

    def __init__(
        self,
        T_M_V: np.ndarray,
        dims: tuple[int, int, int],
        *,
        voxel_size_m: float,
        truncation_m: float,
        truncation_behind_m: float,
        max_weight: int,
        raycast_step_factor: float,
        free_space_carving: bool,
        max_grid_bytes: int,
    ) -> None:
        self.voxel = voxel_size_m
        self.trunc = truncation_m
        self.trunc_behind = truncation_behind_m
        self.max_weight = max_weight
        self.raycast_step_factor = raycast_step_factor
        self.free_space_carving = free_space_carving
        self.T_M_V = np.asarray(T_M_V, float)
        self.T_V_M = geometry.inverse(self.T_M_V)
        self.max_grid_bytes = max_grid_bytes
        # whole blocks: every block then holds BLOCK^3 voxels (no partial blocks at the far faces)
        dims = tuple(-(-int(n) // BLOCK) * BLOCK for n in dims)
        self.dims = dims
        need = int(np.prod(dims)) * BYTES_PER_VOXEL
        if need > max_grid_bytes:
            raise ConfigError(
                f"voxel_size_m={self.voxel}: the TSDF volume would be {dims[0]}x{dims[1]}x{dims[2]} voxels = "
                f"{need / 2**30:.2f} GiB, above the limit of {max_grid_bytes / 2**30:.2f} GiB "
                "(use a larger voxel size or raise max_grid_bytes)"
            )
        # x varies fastest in memory (Fortran order): the raycast's cells and steps then share cache
        # lines more often than with z fastest
        self.tsdf, self.weight = self._new_arrays()
        self.tsdf.fill(UNSEEN)
        self.weight.fill(0)
        self.blocks_seen = np.zeros(tuple(n // BLOCK for n in dims), np.uint8)
        self._updates = 0  # integrations and resets so far: what the surface cache is valid for
        self._surface: tuple[int, np.ndarray, np.ndarray] | None = None

    @classmethod
    def for_params(cls, T_M_V: np.ndarray, dims: tuple[int, int, int], params) -> TsdfVolume:
        """A volume under a TSDF approach's parameter record (KinfuParams, FusedParams)."""
        return cls(
            T_M_V,
            dims,
            voxel_size_m=params.voxel_size_m,
            truncation_m=params.truncation_distance_m,
            truncation_behind_m=params.truncation_behind_fraction * params.truncation_distance_m,
            max_weight=params.max_weight,
            raycast_step_factor=params.raycast_step_factor,
            free_space_carving=params.free_space_carving,
            max_grid_bytes=params.max_grid_bytes,
        )

    @property
    def nbytes(self) -> int:
        return self.tsdf.nbytes + self.weight.nbytes + self.blocks_seen.nbytes

    def summary(self) -> dict | None:
        """What summary.json tells of the volume: nothing for a compartment's fixed box."""
        return None

    def _new_arrays(self) -> tuple[np.ndarray, np.ndarray]:
        """TSDF and weight arrays of dims, x fastest, contents undefined (memory.VOLUMES: reused
        memory where the process keeps it)."""
        return (memory.VOLUMES.empty(self.dims[::-1], np.int16).T, memory.VOLUMES.empty(self.dims[::-1], np.uint8).T)

    def copy(self) -> TsdfVolume:
        """An independent copy of this volume's state (same layout)."""
        twin = copy.copy(self)
        twin.tsdf, twin.weight = twin._new_arrays()
        np.copyto(twin.tsdf, self.tsdf)
        np.copyto(twin.weight, self.weight)
        twin.blocks_seen = self.blocks_seen.copy()
        return twin

    def reset(self) -> None:
        self.tsdf[:] = UNSEEN
        self.weight[:] = 0
        self.blocks_seen[:] = 0
        self._updates += 1

    def integrate(self, depth_m: np.ndarray, camera: PinholeCamera, T_M_S: np.ndarray) -> int:
        """One depth image seen from T_M_S; returns how many voxels it updated."""
        self._updates += 1
        T_V_S = self.T_V_M @ T_M_S
        frame_blocks = np.zeros_like(self.blocks_seen)
        # a pixel every ~half a block at 1 m is enough to find every block the band crosses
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
                blocks_seen=self.blocks_seen,
                block_mask=frame_blocks,
            )
        # blocks in memory order (x fastest, as the volume): neighbouring blocks share cache lines
        blocks = _integrate.marked_blocks(block_mask=frame_blocks)
        self.blocks_seen |= frame_blocks
        return _integrate.integrate_blocks(
            depth_m=depth_m,
            camera=camera,
            T_S_V=geometry.inverse(T_V_S),
            voxel_size_m=self.voxel,
            truncation_m=self.trunc,
            truncation_behind_m=self.trunc_behind,
            max_weight=float(self.max_weight),
            blocks=blocks,
            tsdf=self.tsdf,
            weight=self.weight,
        )

    def raycast(self, camera: PinholeCamera, T_M_S: np.ndarray, max_range_m: float = 10.0):
        """(depth, vertices, normals) seen from T_M_S; vertices and normals in the model frame M."""
        depth, vertices, normals = _raycast.raycast(
            T_V_S=self.T_V_M @ T_M_S,
            camera=camera,
            tsdf=self.tsdf,
            block_mask=self.blocks_seen,
            voxel_size_m=self.voxel,
            truncation_m=self.trunc,
            step_factor=self.raycast_step_factor,
            max_range_m=max_range_m,
        )
        t = self.T_M_V[:3, 3].astype(np.float32)
        if (self.T_M_V[:3, :3] == np.eye(3)).all():  # a volume not turned in M needs no rotation
            return depth, vertices + t, normals
        R = self.T_M_V[:3, :3].astype(np.float32)
        return depth, vertices @ R.T + t, normals @ R.T

    def surface_mesh(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(vertices, triangles, unit vertex normals), model frame M: marching cubes (scikit-image)
        at the TSDF's zero level over the seen voxels, normals out of the surface (towards free
        space, where the TSDF is positive)."""
        from scipy import ndimage
        from skimage.measure import marching_cubes

        empty = (np.zeros((0, 3)), np.zeros((0, 3), np.int64), np.zeros((0, 3)))
        seen = self.tsdf != UNSEEN
        if not seen.any():
            return empty
        # only the box of seen voxels, one voxel of margin
        lo = np.maximum(np.argwhere(seen).min(axis=0) - 1, 0)
        hi = np.minimum(np.argwhere(seen).max(axis=0) + 2, seen.shape)
        window = tuple(slice(a, b) for a, b in zip(lo, hi, strict=True))
        seen = seen[window]
        values = np.where(seen, self.tsdf[window] / np.float32(TSDF_SCALE), np.float32(1.0)).astype(np.float32)
        # a cube with an unseen corner has no surface: next to never-updated voxels there is none
        mask = ndimage.binary_erosion(seen, structure=np.ones((3, 3, 3), bool), border_value=0)
        if min(values.shape) < 2 or not mask.any() or values[mask].min() > 0 or values[mask].max() < 0:
            return empty
        v = self.voxel
        vertices, triangles, normals, _ = marching_cubes(values, level=0.0, spacing=(v, v, v), mask=mask)
        vertices = vertices + (lo + 0.5) * v  # voxel (i, j, k) has its centre at (i + .5) v in V
        R, t = self.T_M_V[:3, :3], self.T_M_V[:3, 3]
        # scikit-image's normals point down the gradient, into the solid (its faces are wound out)
        normals = -normals @ R.T
        normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
        return vertices @ R.T + t, triangles.astype(np.int64), normals

    def surface_points(self) -> tuple[np.ndarray, np.ndarray]:
        """Zero crossings (model frame M) with unit normals pointing out of the surface; extracted
        once per state of the volume (the Fused anchor and the cloud both ask; read-only arrays)."""
        if self._surface is None or self._surface[0] != self._updates:
            points, normals = _surface.surface_points(tsdf=self.tsdf, voxel_size_m=self.voxel)
            points = points @ self.T_M_V[:3, :3].T + self.T_M_V[:3, 3]
            normals = normals @ self.T_M_V[:3, :3].T
            points.flags.writeable = normals.flags.writeable = False
            self._surface = (self._updates, points, normals)
        return self._surface[1], self._surface[2]
