"""The sub-voxel front map: the Assisted running sums and the TSDF march against their numpy twins
(NaN/zero depth, empty views), and every approach against analytic planes at sub-voxel offsets."""

import numpy as np
import pytest

from shelfscan import geometry
from shelfscan.compartment import Compartment
from shelfscan.config import AssistedParams, FrontMap, KinfuParams
from shelfscan.frames import DepthFrame
from shelfscan.geometry import PinholeCamera
from shelfscan.recon.approaches.assisted import AssistedModel
from shelfscan.recon.approaches.base import Tracked
from shelfscan.recon.approaches.kinfu import KinfuModel
from shelfscan.recon.grid import VoxelGrid
from shelfscan.recon.occupancy import integrate_points
from shelfscan.recon.projection import direct_projection, project_first_hit
from shelfscan.sim.scene import Cuboid, Scene, SceneParams, analytic_projection
from shelfscan.sim.sensor import render_depth

import naive
from test_kernels import CAMERA, GRID, T_C_S, _depth
from test_tsdf import CAM, scene_volume

FRONT_Y_M = 0.15  # GRID's compartment is 0.3 deep


@pytest.mark.parametrize("seed", range(4))
def test_running_sums_and_subvoxel_alg2_match_naive(seed):
    rng = np.random.default_rng(seed)
    counts_fast, counts_slow = np.zeros(GRID.shape, np.uint16), np.zeros(GRID.shape, np.uint16)
    sums_fast, sums_slow = np.zeros(GRID.shape, np.float32), np.zeros(GRID.shape, np.float32)
    for _ in range(3):  # sums accumulate over frames
        depth = _depth(rng)
        n_fast = integrate_points(
            depth_m=depth, camera=CAMERA, T_C_S=T_C_S, grid=GRID, counts=counts_fast, y_sums=sums_fast
        )
        n_slow = naive.integrate_points(depth, CAMERA, T_C_S, GRID, counts_slow, sums_slow)
        assert n_fast == n_slow > 0
    np.testing.assert_array_equal(counts_fast, counts_slow)
    np.testing.assert_allclose(sums_fast, sums_slow, atol=1e-5)
    assert ((sums_fast >= 0) & (sums_fast <= counts_fast)).all()  # each point's y lies within its voxel
    for min_hits in (1, 2):
        fast = project_first_hit(
            counts=counts_fast, min_hits=min_hits, grid=GRID, y_sums=sums_fast, front_y_m=FRONT_Y_M
        )
        slow = naive.project_first_hit(counts_slow, min_hits, GRID.voxel_size_m, sums_slow, GRID.j_min, FRONT_Y_M)
        np.testing.assert_allclose(fast, slow, atol=1e-6)
        quantised = project_first_hit(counts=counts_fast, min_hits=min_hits, grid=GRID)
        hit = quantised < GRID.fall_through_m
        assert hit.any() or min_hits > 1
        # the sub-voxel distance lies within the voxel the quantised map names (its reference is j_max v)
        offset = FRONT_Y_M - GRID.j_max * GRID.voxel_size_m
        assert np.all(fast[hit] <= quantised[hit] + offset + 1e-6)
        assert np.all(fast[hit] >= np.maximum(quantised[hit] + offset - GRID.voxel_size_m, 0.0) - 1e-6)
        np.testing.assert_array_equal(fast[~hit], quantised[~hit])  # the fall-through either way


def test_running_sums_of_an_empty_view_and_invalid_depth_stay_zero():
    counts, sums = np.zeros(GRID.shape, np.uint16), np.zeros(GRID.shape, np.float32)
    invalid = np.array([np.nan, 0, -1, np.inf], np.float32)[np.arange(CAMERA.width * CAMERA.height) % 4]
    depth = invalid.reshape(CAMERA.height, CAMERA.width)
    assert integrate_points(depth_m=depth, camera=CAMERA, T_C_S=T_C_S, grid=GRID, counts=counts, y_sums=sums) == 0
    far = geometry.transform(None, (0, 5.0, 0)) @ T_C_S  # every point outside the grid
    depth = np.full((CAMERA.height, CAMERA.width), 0.6, np.float32)
    assert integrate_points(depth_m=depth, camera=CAMERA, T_C_S=far, grid=GRID, counts=counts, y_sums=sums) == 0
    assert counts.sum() == 0 and sums.sum() == 0
    D = project_first_hit(counts=counts, min_hits=1, grid=GRID, y_sums=sums, front_y_m=FRONT_Y_M)
    np.testing.assert_array_equal(D, np.float32(GRID.fall_through_m))


def test_running_sums_refuse_a_wrong_array_and_half_a_request():
    counts = np.zeros(GRID.shape, np.uint16)
    depth = np.full((CAMERA.height, CAMERA.width), 0.6, np.float32)
    with pytest.raises(TypeError, match="y_sums"):
        integrate_points(
            depth_m=depth, camera=CAMERA, T_C_S=T_C_S, grid=GRID, counts=counts, y_sums=np.zeros(GRID.shape)
        )
    with pytest.raises(ValueError, match="both"):
        project_first_hit(counts=counts, min_hits=1, grid=GRID, y_sums=np.zeros(GRID.shape, np.float32))


def test_subvoxel_direct_projection_matches_naive():
    volume, poses, depths = scene_volume(voxel=0.01, frames=4)
    for n, (T, depth) in enumerate(zip(poses, depths)):
        depth = depth.copy()
        depth[n::5, ::2] = np.nan
        volume.integrate(depth, CAM, T)
    grid = VoxelGrid(0.01, -22, 17, -30, 29, -20, 29)
    front_y_m = 0.297
    kwargs = dict(
        tsdf=volume.dense_tsdf(),
        block_mask=volume.allocated,
        voxel_size_m=volume.voxel,
        truncation_m=volume.trunc,
        T_V_C=volume.T_V_M,
        grid=grid,
    )
    fast, fast_observed = direct_projection(**kwargs, front_y_m=front_y_m)
    slow, slow_observed = naive.front_projection(
        volume.dense_tsdf(), volume.voxel, volume.trunc, volume.T_V_M, grid, front_y_m
    )
    assert (fast < grid.fall_through_m).mean() > 0.3
    np.testing.assert_allclose(fast, slow, atol=1e-9)
    np.testing.assert_array_equal(fast_observed, slow_observed)
    quantised, _ = direct_projection(**kwargs)
    np.testing.assert_array_equal(fast == grid.fall_through_m, quantised == grid.fall_through_m)


# --- analytic planes at sub-voxel offsets -----------------------------------------------------------

COMPARTMENT = Compartment("c", 0.40, 0.30, 0.24)
VOXEL_M = 0.004
# looking along -y from 0.5 m in front of the compartment's centre (optical z = -y_C)
R_LOOK = np.array([[-1.0, 0, 0], [0, 0, -1], [0, -1, 0]])
SENSOR = PinholeCamera(160, 120, 131.25, 131.25, 79.5, 59.5)


def _wall_scene(distance_m: float) -> Scene:
    """A wall filling the compartment's middle, its front `distance_m` behind the front side."""
    y_front = COMPARTMENT.depth_m / 2 - distance_m
    wall = Cuboid((-0.15, -0.14, -0.10), (0.15, y_front, 0.10), "box")
    params = SceneParams(width_m=COMPARTMENT.width_m, depth_m=COMPARTMENT.depth_m, height_m=COMPARTMENT.height_m)
    return Scene(params, "wall", (wall,))


@pytest.mark.parametrize("distance_m", [0.0513, 0.0537, 0.0561, 0.0589])
def test_every_subvoxel_map_finds_a_plane_between_voxel_faces(distance_m):
    """A wall at four offsets inside one 4 mm voxel: the sub-voxel maps find its distance to a tenth
    of a voxel, the quantised map one value for all four; the analytic sub-voxel map is exact."""
    scene = _wall_scene(distance_m)
    inner = np.zeros(VoxelGrid.for_compartment(COMPARTMENT, VOXEL_M).projection_shape, bool)
    inner[20:-20, 15:-15] = True  # the wall's middle, away from its edges
    D_true = analytic_projection(scene, VOXEL_M, front_map=FrontMap.SUBVOXEL)
    np.testing.assert_allclose(D_true[inner], distance_m, atol=1e-6)
    quantised_true = analytic_projection(scene, VOXEL_M)
    assert np.unique(quantised_true[inner]).size == 1
    for make in (
        lambda fm: AssistedModel(COMPARTMENT, AssistedParams(voxel_size_m=VOXEL_M, update="binary", front_map=fm)),
        lambda fm: KinfuModel(COMPARTMENT, KinfuParams(voxel_size_m=VOXEL_M, front_map=fm)),
    ):
        model = make(FrontMap.SUBVOXEL)
        _scan_given_poses(model, scene)
        D = model.projection()
        np.testing.assert_allclose(D[inner], distance_m, atol=0.1 * VOXEL_M)
        quantised = make(FrontMap.QUANTISED)
        _scan_given_poses(quantised, scene)
        np.testing.assert_array_equal(quantised.projection()[inner], quantised_true[inner])


def _scan_given_poses(model, scene: Scene) -> None:
    """Integrate seven views at their true poses (no tracking: the map alone is under test)."""
    lo, hi, _ = scene.as_arrays()
    for n, x in enumerate(np.linspace(-0.03, 0.03, 7)):
        T = geometry.transform(R_LOOK, (x, 0.55, 0.0))
        depth = render_depth(SENSOR, T, lo, hi, 4.0)[0].astype(np.float32)
        if isinstance(model, AssistedModel):
            model.commit(DepthFrame(depth, SENSOR, n, "s"), Tracked(T))
        else:
            model.core.volume.integrate(depth, SENSOR, T)
