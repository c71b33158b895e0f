"""The occupancy kernels (Alg. 1 and 2) against their numpy twins, on small inputs with NaN/zero/negative/inf depth."""

import numpy as np
import pytest

from shelfscan import geometry
from shelfscan.compartment import Compartment
from shelfscan.geometry import PinholeCamera
from shelfscan.recon.grid import VoxelGrid
from shelfscan.recon.occupancy import integrate_points
from shelfscan.recon.projection import project_first_hit

import naive

CAMERA = PinholeCamera(12, 9, 10.0, 11.0, 5.5, 4.0)
GRID = VoxelGrid.for_compartment(Compartment("c", 0.4, 0.3, 0.2), 0.02)
# sensor 0.5 m in front of the compartment, looking along -y (optical z = -y_C, x = -x_C, y = -z_C)
T_C_S = geometry.transform(np.array([[-1.0, 0, 0], [0, 0, -1], [0, -1, 0]]), (0.01, 0.5, 0.013))


def _depth(rng, bad_share=0.3):
    depth = rng.uniform(0.3, 0.9, (CAMERA.height, CAMERA.width)).astype(np.float32)
    bad = rng.random(depth.shape) < bad_share
    depth[bad] = rng.choice(np.array([np.nan, 0.0, -0.4, np.inf], np.float32), bad.sum())
    return depth


@pytest.mark.parametrize("seed", range(5))
def test_integrate_matches_naive(seed):
    rng = np.random.default_rng(seed)
    depth = _depth(rng)
    a = np.zeros(GRID.shape, np.uint16)
    b = np.zeros(GRID.shape, np.uint16)
    n_fast = integrate_points(depth_m=depth, camera=CAMERA, T_C_S=T_C_S, grid=GRID, counts=a)
    n_slow = naive.integrate_points(depth, CAMERA, T_C_S, GRID, b)
    assert n_fast == n_slow > 0
    np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize("seed", range(3))
def test_integrate_points_on_voxel_borders(seed):
    # Points exactly on voxel faces (in exact arithmetic): floating point may put such a point in either
    # neighbouring voxel, but in no other. One pixel at a time, so the kernel's voxel is readable.
    rng = np.random.default_rng(seed)
    one_pixel = PinholeCamera(1, 1, 10.0, 10.0, 0.0, 0.0)  # the ray is the optical axis
    for _ in range(40):
        face = rng.integers(GRID.j_min + 1, GRID.j_max, endpoint=True) * GRID.voxel_size_m
        T = T_C_S.copy()
        T[:3, 3] = rng.integers(-5, 5, 3) * GRID.voxel_size_m
        T[1, 3] = 0.5
        depth = np.full((1, 1), 0.5 - face, np.float32)  # optical axis = -y_C: lands at y = face
        counts = np.zeros(GRID.shape, np.uint16)
        assert integrate_points(depth_m=depth, camera=one_pixel, T_C_S=T, grid=GRID, counts=counts) == 1
        got = np.argwhere(counts)[0] + (GRID.i_min, GRID.j_min, GRID.k_min)
        p = T[:3, :3] @ np.array([0.0, 0.0, float(depth[0, 0])]) + T[:3, 3]
        q = p / GRID.voxel_size_m
        for axis in range(3):
            assert got[axis] in {np.floor(q[axis] - 1e-6), np.floor(q[axis] + 1e-6)}


def test_integrate_invalid_only_and_empty_view():
    counts = np.zeros(GRID.shape, np.uint16)
    invalid = np.array([np.nan, 0, -1, np.inf], np.float32)[np.arange(CAMERA.width * CAMERA.height) % 4]
    assert (
        integrate_points(
            depth_m=invalid.reshape(CAMERA.height, CAMERA.width), camera=CAMERA, T_C_S=T_C_S, grid=GRID, counts=counts
        )
        == 0
    )
    # a sensor 5 m away: every point falls outside the compartment
    depth = np.full((CAMERA.height, CAMERA.width), 0.6, np.float32)
    far = geometry.transform(None, (0, 5.0, 0)) @ T_C_S
    assert (
        integrate_points(depth_m=depth, camera=CAMERA, T_C_S=far, grid=GRID, counts=counts)
        == naive.integrate_points(depth, CAMERA, far, GRID, counts)
        == 0
    )
    assert counts.sum() == 0


def test_integrate_saturates_instead_of_wrapping():
    counts = np.full(GRID.shape, 65535, np.uint16)
    depth = np.full((CAMERA.height, CAMERA.width), 0.6, np.float32)
    integrate_points(depth_m=depth, camera=CAMERA, T_C_S=T_C_S, grid=GRID, counts=counts)
    assert counts.min() == 65535


def test_integrate_rejects_wrong_inputs():
    counts = np.zeros(GRID.shape, np.uint16)
    with pytest.raises(TypeError, match="float32"):
        integrate_points(depth_m=np.zeros((9, 12)), camera=CAMERA, T_C_S=T_C_S, grid=GRID, counts=counts)
    with pytest.raises(ValueError, match="camera"):
        integrate_points(depth_m=np.zeros((8, 12), np.float32), camera=CAMERA, T_C_S=T_C_S, grid=GRID, counts=counts)
    with pytest.raises(TypeError, match="uint16"):
        integrate_points(
            depth_m=np.zeros((9, 12), np.float32), camera=CAMERA, T_C_S=T_C_S, grid=GRID, counts=counts.astype(np.int32)
        )


@pytest.mark.parametrize("min_hits", [1, 2, 5])
@pytest.mark.parametrize("seed", range(3))
def test_projection_matches_naive(seed, min_hits):
    rng = np.random.default_rng(seed)
    counts = (rng.random(GRID.shape) < 0.05).astype(np.uint16) * rng.integers(1, 7, GRID.shape).astype(np.uint16)
    counts[3] = 0  # a whole slice of empty rows
    np.testing.assert_array_equal(
        project_first_hit(counts=counts, min_hits=min_hits, grid=GRID), naive.project_first_hit(counts, min_hits, 0.02)
    )


def test_projection_of_empty_grid_is_alg2_fallthrough():
    counts = np.zeros(GRID.shape, np.uint16)
    D = project_first_hit(counts=counts, min_hits=1, grid=GRID)
    assert D.shape == GRID.projection_shape
    # Alg. 2's loop ends below j_min: v * (j_max - j_min + 1), the grid's one fall-through value
    np.testing.assert_allclose(D, 0.02 * (GRID.j_max - GRID.j_min + 1))
    assert D[0, 0] == np.float32(GRID.fall_through_m)


def test_projection_front_layer_is_zero_distance():
    counts = np.zeros(GRID.shape, np.uint16)
    counts[:, -1, :] = 1
    counts[:, 0, :] = 1
    np.testing.assert_array_equal(project_first_hit(counts=counts, min_hits=1, grid=GRID), 0.0)


def test_renderer_matches_naive():
    from shelfscan.sim.scene import SceneParams, build_scene
    from shelfscan.sim.sensor import render_depth

    scene = build_scene("4-stacks", SceneParams(), np.random.default_rng(0))
    lo, hi, _ = scene.as_arrays()
    camera = PinholeCamera(16, 12, 13.0, 14.0, 7.5, 5.5)
    rng = np.random.default_rng(4)
    for x in (-0.7, -0.1, 0.45):
        T = T_C_S.copy()
        T[:3, 3] = (x, 0.7, 0.12 + rng.normal(0, 0.01))
        depth, cos_incidence = render_depth(camera, T, lo, hi, 4.0)
        np.testing.assert_allclose(depth, naive.render_depth(camera, T, lo, hi, 4.0), rtol=1e-12)
        seen = np.isfinite(depth)
        assert seen.mean() > 0.5 and (cos_incidence[seen] > 0).all() and (cos_incidence[seen] <= 1).all()
    # boxes turned about their vertical axes (the detection arrangement "rotated")
    turned = build_scene("rotated", SceneParams(), np.random.default_rng(1))
    lo, hi, _ = turned.as_arrays()
    assert np.count_nonzero(turned.yaw_rad()) == 3
    for x in (-0.45, 0.0, 0.45):
        T = T_C_S.copy()
        T[:3, 3] = (x, 0.7, 0.0)
        depth, _ = render_depth(camera, T, lo, hi, 4.0, turned.yaw_rad())
        np.testing.assert_allclose(depth, naive.render_depth(camera, T, lo, hi, 4.0, turned.yaw_rad()), rtol=1e-9)
    lo, hi, _ = scene.as_arrays()
    # an empty view: looking away from the shelf sees nothing within range
    away = T_C_S.copy()
    away[:3, :3] = -away[:3, :3] @ np.diag([1.0, -1, 1])
    away[:3, 3] = (0, 0.7, 0.1)
    depth, _ = render_depth(camera, away, lo, hi, 4.0)
    assert np.isnan(depth).all() and np.isnan(naive.render_depth(camera, away, lo, hi, 4.0)).all()
