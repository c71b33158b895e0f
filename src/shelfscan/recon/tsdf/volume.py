"""The TSDF volume, block-sparse: voxels exist only in the 8^3 blocks that a frame's truncation band
(or carving) reaches, as in Open3D's VoxelBlockGrid, InfiniTAM and voxblox. Blocks live in a pool;
a block index grid over the scene's bounding box of blocks maps a block to its slot
(recon.tsdf._sampling). The index costs 5 bytes a block (1/300 of the block it points to), so a
growing volume (a TUM folder's: grow=True) extends it with the scene at little cost, while memory
follows the surface seen, not the box around it. A bounded one (a compartment and its margin, or
`--volume-size`) never grows and integrates nothing outside its box."""

from __future__ import annotations

import copy

import numpy as np

from shelfscan import geometry
from shelfscan.config import RAYCAST_RANGE_M
from shelfscan.errors import ConfigError
from shelfscan.geometry import PinholeCamera
from shelfscan.recon import memory
from shelfscan.recon.tsdf import integrate as _integrate
from shelfscan.recon.tsdf import raycast as _raycast
from shelfscan.recon.tsdf import surface as _surface
from shelfscan.recon.tsdf._sampling import BLOCK, NO_BLOCK, TSDF_SCALE, UNSEEN, pool_scatter, pool_window

BYTES_PER_VOXEL = 3  # int16 TSDF + uint8 weight
BLOCK_BYTES = BLOCK**3 * BYTES_PER_VOXEL
INDEX_BYTES_PER_BLOCK = 5  # int32 slot + uint8 "allocated" mirror (the carving and the raycast's jumps read it)
# a growing volume's index extends this much beyond what a frame needs (at least), so that it grows seldom
GROWTH_SLACK_M = 2.0
GROWTH_SAMPLE_STRIDE_PX = 8  # the depth pixels whose points decide the extent a frame needs
MESH_CHUNK_VOXELS = 64  # marching cubes runs over chunks of this edge (a dense copy of each)
MIN_POOL_BLOCKS = 4096  # the pool's first capacity


class TsdfVolume:
    """A block-sparse TSDF whose frame V (the block index's low corner) sits at T_M_V in the model
    frame M (where the tracker's poses live). Its index starts over dims voxels (rounded up to whole
    blocks); growing (grow=True), it extends in whole blocks wherever a frame's surface band or
    camera falls outside. Blocks and index together stay within max_grid_bytes."""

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
        dims: tuple[int, int, int],
        grow: bool = False,
    ) -> None:
        self.voxel = voxel_size_m
        self.trunc = truncation_m
        self.trunc_behind = truncation_behind_m
        self.max_weight = max_weight
        self.raycast_step_factor = raycast_step_factor
        self.free_space_carving = free_space_carving
        self.max_grid_bytes = max_grid_bytes
        self.grow = grow
        self.T_M_V = np.asarray(T_M_V, float)
        self.T_V_M = geometry.inverse(self.T_M_V)
        self.times_grown = 0
        self.budget_reached: str | None = None  # why blocks stopped being added, once they did
        index_shape = tuple(-(-int(n) // BLOCK) for n in dims)
        index_bytes = int(np.prod(index_shape)) * INDEX_BYTES_PER_BLOCK
        if index_bytes + BLOCK_BYTES > max_grid_bytes:
            raise ConfigError(
                f"voxel_size_m={self.voxel}: the block index alone for {dims[0]}x{dims[1]}x"
                f"{dims[2]} voxels is {index_bytes / 2**30:.2f} GiB, above max_grid_bytes "
                f"({max_grid_bytes / 2**30:.2f} GiB)"
            )
        # block grids x fastest (Fortran order), as the blocks are listed for integration
        self.index = np.full(index_shape, NO_BLOCK, np.int32, order="F")
        self.allocated = np.zeros(index_shape, np.uint8, order="F")
        self.count = 0  # blocks in use: slots [0, count)
        self.tsdf, self.weight = self._new_pool(0)
        self.coords = np.empty((0, 3), np.int64)  # each slot's block, in index coordinates
        self._updates = 0
        self._surface: tuple[int, np.ndarray, np.ndarray] | None = None

    @classmethod
    def for_params(cls, T_M_V: np.ndarray, dims: tuple[int, int, int], params, *, grow: bool = False) -> TsdfVolume:
        """A volume under a TSDF approach's parameter record (KinfuParams, FusedParams)."""
        return cls(
            T_M_V,
            voxel_size_m=params.voxel_size_m,
            truncation_m=params.truncation_distance_m,
            truncation_behind_m=params.truncation_behind_fraction * params.truncation_distance_m,
            max_weight=params.max_weight,
            raycast_step_factor=params.raycast_step_factor,
            free_space_carving=params.free_space_carving,
            max_grid_bytes=params.max_grid_bytes,
            dims=tuple(dims),
            grow=grow,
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
        """What summary.json tells of the volume (model.volume)."""
        return {
            "layout": "block-sparse",
            "grows": self.grow,
            "blocks": self.count,
            "block_edge_voxels": BLOCK,
            "bytes": self.nbytes,
            "index_voxels": list(self.dims),
            "times_grown": self.times_grown,
            "budget_reached": self.budget_reached,
        }

    def copy(self) -> TsdfVolume:
        """An independent copy of this volume's state (a sweep's fork)."""
        twin = copy.copy(self)
        for name in ("index", "allocated", "coords"):
            setattr(twin, name, getattr(self, name).copy(order="K"))
        twin.tsdf, twin.weight = self._new_pool(len(self.tsdf))
        np.copyto(twin.tsdf[: self.count], self.tsdf[: self.count])
        np.copyto(twin.weight[: self.count], self.weight[: self.count])
        return twin

    @staticmethod
    def _new_pool(capacity: int) -> tuple[np.ndarray, np.ndarray]:
        """(tsdf, weight) pool arrays, contents undefined (memory.VOLUMES: reused memory where the
        process keeps it: a sweep's runs and forks grow pools of the same capacities)."""
        shape = (capacity, BLOCK, BLOCK, BLOCK)
        return memory.VOLUMES.empty(shape, np.int16), memory.VOLUMES.empty(shape, np.uint8)

    def reset(self) -> None:
        self.index.fill(NO_BLOCK)
        self.allocated.fill(0)
        self.count = 0
        self._updates += 1

    def dense_tsdf(self) -> np.ndarray:
        """The TSDF as a dense array over the index's box, x fastest in memory (memory.VOLUMES: reused
        memory where the process keeps it): the direct projection's input."""
        tsdf = memory.VOLUMES.empty(self.dims[::-1], np.int16).T
        tsdf.fill(UNSEEN)
        pool_scatter(self.coords, self.count, self.tsdf, tsdf)
        return tsdf

    def dense(self) -> tuple[np.ndarray, np.ndarray]:
        """(tsdf, weight) as dense arrays over the index's box (dense_tsdf; the tests' view)."""
        weight = memory.VOLUMES.empty(self.dims[::-1], np.uint8).T
        weight.fill(0)
        pool_scatter(self.coords, self.count, self.weight, weight)
        return self.dense_tsdf(), weight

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
        index = np.full(tuple(int(n) for n in new_shape), NO_BLOCK, np.int32, order="F")
        index[window] = self.index
        allocated = np.zeros(index.shape, np.uint8, order="F")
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
        capacity = int(min(max(blocks, int(1.5 * len(self.tsdf)), MIN_POOL_BLOCKS), cap_budget))
        tsdf, weight = self._new_pool(capacity)
        tsdf[: self.count] = self.tsdf[: self.count]
        weight[: self.count] = self.weight[: self.count]
        self.tsdf, self.weight = tsdf, weight
        coords = np.empty((capacity, 3), np.int64)
        coords[: self.count] = self.coords[: self.count]
        self.coords = coords

    def integrate(self, depth_m: np.ndarray, camera: PinholeCamera, T_M_S: np.ndarray) -> int:
        """One depth image seen from T_M_S; returns how many voxels it updated."""
        self._updates += 1
        if self.grow:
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
            _integrate.integrate_blocks(
                depth_m=depth_m,
                camera=camera,
                T_S_V=geometry.inverse(T_V_S),
                voxel_size_m=self.voxel,
                truncation_m=self.trunc,
                truncation_behind_m=self.trunc_behind,
                max_weight=float(self.max_weight),
                blocks=blocks,
                slots=slots,
                tsdf=self.tsdf,
                weight=self.weight,
            )
        )

    def raycast(self, camera: PinholeCamera, T_M_S: np.ndarray, max_range_m: float = RAYCAST_RANGE_M):
        """(depth, vertices, normals) seen from T_M_S; vertices and normals in the model frame M."""
        depth, vertices, normals = _raycast.raycast(
            T_V_S=self.T_V_M @ T_M_S,
            camera=camera,
            index=self.index,
            allocated=self.allocated,
            tsdf=self.tsdf,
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

    def surface_points(self) -> tuple[np.ndarray, np.ndarray]:
        """Zero crossings (model frame M) with unit normals out of the surface; cached per state."""
        if self._surface is None or self._surface[0] != self._updates:
            points, normals = _surface.surface_points(
                index=self.index, coords=self.coords, count=self.count, tsdf=self.tsdf, voxel_size_m=self.voxel
            )
            points = points @ self.T_M_V[:3, :3].T + self.T_M_V[:3, 3]
            normals = normals @ self.T_M_V[:3, :3].T
            points.flags.writeable = normals.flags.writeable = False
            self._surface = (self._updates, points, normals)
        return self._surface[1], self._surface[2]

    def surface_mesh(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(vertices, triangles, unit vertex normals), model frame M: marching cubes (scikit-image)
        chunk by chunk (MESH_CHUNK_VOXELS, a dense copy of each with two voxels around it); a cube
        with an unseen voxel within one voxel of a corner has no surface (next to never-updated
        voxels there is none). Each cube belongs to one chunk; vertices on a chunk's faces appear in
        both chunks."""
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
            window = pool_window(self.index, self.tsdf.reshape(-1), lo - 2, np.full(3, c + 3, np.int64))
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
