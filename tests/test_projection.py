"""The direct projection of a TSDF (and its numpy twin), and the one fall-through value."""

import numpy as np

from shelfscan import geometry
from shelfscan.compartment import Compartment
from shelfscan.config import KinfuParams
from shelfscan.recon import projection
from shelfscan.recon.grid import VoxelGrid
from shelfscan.recon.tsdf._sampling import groups_seen
from shelfscan.recon.tsdf.volume import TsdfVolume
from shelfscan.sim.sensor import render_depth

import naive
from test_tsdf import CAM, scene_volume

# cells [-0.10, 0.10) in x and z, y from the front face 0.25 down to -0.25, 1 cm
PLANE_GRID = VoxelGrid(0.01, -10, 9, -25, 24, -10, 9)


def _direct(volume, grid, block_mask=None, **kwargs):
    return projection.direct_projection(
        tsdf=volume.dense_tsdf(),
        block_mask=volume.allocated if block_mask is None else block_mask,
        voxel_size_m=volume.voxel,
        truncation_m=volume.trunc,
        T_V_C=volume.T_V_M,
        grid=grid,
        **kwargs,
    )


def _wall_volume():
    volume = TsdfVolume.for_params(
        geometry.transform(None, (-0.3, -0.3, -0.3)), (60, 60, 60), KinfuParams(voxel_size_m=0.01)
    )
    # a wall at y = -0.123, seen from y = +0.5 looking along -y
    lo, hi = np.array([[-1.0, -1.0, -1.0]]), np.array([[1.0, -0.123, 1.0]])
    R = np.array([[-1.0, 0, 0], [0, 0, -1], [0, -1, 0]])
    for x in (-0.05, 0.0, 0.05):
        T = geometry.transform(R, (x, 0.5, 0.0))
        volume.integrate(render_depth(CAM, T, lo, hi, 4.0)[0].astype(np.float32), CAM, T)
    return volume


def test_surface_points_and_direct_projection_of_a_plane():
    volume = _wall_volume()
    points, normals = volume.surface_points()
    assert len(points) > 100
    np.testing.assert_allclose(points[:, 1], -0.123, atol=0.01 * 0.1)
    np.testing.assert_allclose(normals[:, 1], 1.0, atol=1e-3)  # out of the wall, towards the camera
    D, observed = _direct(volume, PLANE_GRID)
    seen = D < PLANE_GRID.fall_through_m
    assert seen.mean() > 0.5
    # the wall lies in the cell j = floor(-0.123 / 0.01) = -13: D = v (j_max - j) = 0.37
    np.testing.assert_allclose(D[seen], 0.37, atol=1e-9)
    assert observed[seen].all()  # a surface found is a cell observed
    # the march's own answer is the wall's y to a tenth of a voxel
    y_hit, _, _ = projection._front_projection(
        volume.dense_tsdf(),
        volume.allocated,
        volume.voxel,
        volume.trunc,
        volume.T_V_M,
        -10,
        -10,
        20,
        20,
        0.25,
        -0.25,
        0.01,
        True,
    )
    np.testing.assert_allclose(y_hit[seen], -0.123, atol=0.001)
    # jumping over unseen blocks changes nothing: the same as marching every sample (all blocks "seen")
    every, observed_every = _direct(volume, PLANE_GRID, block_mask=np.ones_like(volume.allocated))
    np.testing.assert_array_equal(D, every)
    np.testing.assert_array_equal(observed, observed_every)
    assert volume.allocated.mean() < 0.5  # there were unseen blocks to jump ...
    assert (groups_seen(volume.allocated) == 0).any()  # ... and whole unseen groups
    # cells whose lines never meet a seen voxel are reported unobserved: all of an empty volume
    empty = TsdfVolume.for_params(
        geometry.transform(None, (-0.3, -0.3, -0.3)), (60, 60, 60), KinfuParams(voxel_size_m=0.01)
    )
    D_none, observed_none = _direct(empty, PLANE_GRID)
    assert (D_none == PLANE_GRID.fall_through_m).all() and not observed_none.any()


def test_direct_projection_matches_naive():
    """Every cell and its observed flag as the twin's sample-by-sample march finds them, on a scene
    of boxes seen from four poses with holes in the depth."""
    volume, poses, depths = scene_volume(voxel=0.01, frames=4)
    for n, (T, depth) in enumerate(zip(poses, depths)):
        depth = depth.copy()
        depth[n::5, ::2] = np.nan
        volume.integrate(depth, CAM, T)
    grid = VoxelGrid(0.01, -22, 17, -30, 29, -20, 29)  # its top rows lie above the volume: unobserved
    fast, fast_observed = _direct(volume, grid)
    slow, slow_observed = naive.front_projection(volume.dense_tsdf(), volume.voxel, volume.trunc, volume.T_V_M, grid)
    assert (fast < grid.fall_through_m).mean() > 0.3 and not fast_observed.all()
    np.testing.assert_allclose(fast, slow, atol=1e-9)
    np.testing.assert_array_equal(fast_observed, slow_observed)


def test_direct_projection_skips_clear_stretches_without_changing_a_cell():
    """On an axis-aligned projection the march reads voxel columns instead of interpolating where
    every corner lies above `near`: the same cells as marching every sample, on a scene of boxes."""
    volume, poses, depths = scene_volume(voxel=0.01, frames=4)
    for T, depth in zip(poses, depths):
        volume.integrate(depth, CAM, T)
    grid = VoxelGrid(0.01, -35, 34, -30, 29, -20, 19)
    fast, fast_observed = _direct(volume, grid)
    slow, slow_observed = _direct(volume, grid, skip_clear=False)
    assert (fast < grid.fall_through_m).mean() > 0.3
    np.testing.assert_array_equal(fast, slow)
    np.testing.assert_array_equal(fast_observed, slow_observed)


def test_every_projection_reports_the_grid_fall_through():
    grid = VoxelGrid.for_compartment(Compartment("c", 0.4, 0.3, 0.2), 0.02)
    counts = np.zeros(grid.shape, np.uint16)
    alg2 = projection.project_first_hit(counts=counts, min_hits=1, grid=grid)
    alg3 = projection.project_points(points_C=np.zeros((0, 3)), grid=grid)
    empty = TsdfVolume.for_params(
        geometry.transform(None, (-0.3, -0.3, -0.3)), (60, 60, 60), KinfuParams(voxel_size_m=0.02)
    )
    direct, _ = _direct(empty, grid)
    assert grid.fall_through_m == 0.02 * (grid.j_max - grid.j_min + 1)
    for D in (alg2, alg3, direct):
        np.testing.assert_array_equal(D.astype(np.float32), np.float32(grid.fall_through_m))
