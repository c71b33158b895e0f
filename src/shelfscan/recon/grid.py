"""The compartment's voxel grid indices, thesis eq. 2.4-2.7, and the projection's shape, eq. 2.13."""

from __future__ import annotations

import math
from dataclasses import dataclass

from shelfscan.compartment import Compartment
from shelfscan.errors import ConfigError

# x / v is computed in floating point: 0.7 / 0.004 = 174.99999999999997. The thesis's floor() is
# meant on exact values, so a quotient this close to an integer counts as that integer.
_INDEX_EPS = 1e-9


def cell_index(x_m: float, voxel_size_m: float) -> int:
    """floor(x / v) of eq. 2.5-2.7, robust to the quotient's rounding."""
    return math.floor(x_m / voxel_size_m + _INDEX_EPS)


@dataclass(frozen=True)
class VoxelGrid:
    voxel_size_m: float
    i_min: int
    i_max: int
    j_min: int
    j_max: int
    k_min: int
    k_max: int

    @classmethod
    def for_compartment(cls, compartment: Compartment, voxel_size_m: float) -> VoxelGrid:
        x_end, y_end, z_end = compartment.half_extents_m
        v = voxel_size_m
        return cls(
            v,
            cell_index(-x_end, v),
            cell_index(x_end, v),
            cell_index(-y_end, v),
            cell_index(y_end, v),
            cell_index(-z_end, v),
            cell_index(z_end, v),
        )

    @property
    def shape(self) -> tuple[int, int, int]:
        """(n_x, n_y, n_z): voxel v_{i,j,k} is stored at [i - i_min, j - j_min, k - k_min]."""
        return (self.i_max - self.i_min + 1, self.j_max - self.j_min + 1, self.k_max - self.k_min + 1)

    @property
    def projection_shape(self) -> tuple[int, int]:
        """Eq. 2.13: D[i', j'] with i' = i - i_min along x and j' = k - k_min along z."""
        n_x, _, n_z = self.shape
        return (n_x, n_z)

    @property
    def fall_through_m(self) -> float:
        """What eq. 2.13 reports for a voxel row with no surface: Alg. 2's walk ends one voxel
        behind the back layer, v * (j_max - (j_min - 1)). The one definition every projection uses."""
        return self.voxel_size_m * (self.j_max - self.j_min + 1)

    @property
    def n_voxels(self) -> int:
        n_x, n_y, n_z = self.shape
        return n_x * n_y * n_z

    def check_memory(self, bytes_per_voxel: int, limit_bytes: int, what: str) -> None:
        """Refuse before allocating a grid larger than the configured limit."""
        need = self.n_voxels * bytes_per_voxel
        if need > limit_bytes:
            n_x, n_y, n_z = self.shape
            raise ConfigError(
                f"voxel_size_m={self.voxel_size_m}: the {what} grid would be {n_x}x{n_y}x{n_z} voxels = "
                f"{need / 2**30:.2f} GiB, above the limit of {limit_bytes / 2**30:.2f} GiB "
                "(use a larger voxel size or raise max_grid_bytes)"
            )
