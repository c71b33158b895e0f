"""The block-sparse TSDF volume (recon/tsdf/volume.py) as a whole: its integration against a numpy
twin of the whole pipeline (band marks, carving, updates) over one dense array; growth that moves
blocks and never changes them; the bound; the block budget; raycast, surface points and mesh over
the pool against dense references; NaN/zero depth and empty views; copy and reset."""

import math

import numpy as np
import pytest
from scipy import ndimage
from scipy.spatial import cKDTree
from skimage.measure import marching_cubes

from shelfscan import geometry
from shelfscan.config import KinfuParams
from shelfscan.geometry import PinholeCamera
from shelfscan.recon.tsdf._sampling import BLOCK, TSDF_SCALE, UNSEEN
from shelfscan.recon.tsdf.volume import BLOCK_BYTES, TsdfVolume
from shelfscan.sim.scene import SceneParams, build_scene
from shelfscan.sim.sensor import render_depth

import naive

CAM = PinholeCamera(64, 48, 60.0, 62.0, 31.3, 23.6)
VOXEL = 0.01
LARGE_BLOCKS = 30  # a 2.4 m cube: larger than anything the frames reach
START_SHIFT_BLOCKS = 12  # a growing volume's first index, a 16^3-voxel cube this far inside the large one


def _frames(n=4, seed=0):
    """Depth images of a box scene (NaN holes, zero pixels) from poses that pan along it."""
    scene = build_scene("4-stacks", SceneParams(), np.random.default_rng(seed))
    lo, hi, _ = scene.as_arrays()
    R = np.array([[-1.0, 0, 0], [0, 0, -1], [0, -1, 0]]) @ geometry.from_euler(roll=-0.3)[:3, :3]
    poses = [geometry.transform(R, (-0.2 + 0.1 * k, 0.7, 0.12)) for k in range(n)]
    depths = []
    for k, T in enumerate(poses):
        depth = render_depth(CAM, T, lo, hi, 2.0)[0].astype(np.float32)
        depth[k::5, ::3] = np.nan
        depth[::7, k::4] = 0.0
        depths.append(depth)
    return poses, depths


# M is turned against V, so raycast, surface and mesh rotate their outputs
T_M_LARGE = geometry.transform(geometry.from_euler(yaw=0.3)[:3, :3], (-1.2, -1.2, -1.2))


@pytest.fixture(scope="module")
def pair():
    """(large, grown): a bounded volume holding everything, and a growing one on the same lattice
    that started as a small cube inside it; the same frames integrated into both."""
    params = KinfuParams(voxel_size_m=VOXEL)
    large = TsdfVolume.for_params(T_M_LARGE, (LARGE_BLOCKS * BLOCK,) * 3, params)
    shift = geometry.transform(None, (START_SHIFT_BLOCKS * BLOCK * VOXEL,) * 3)
    grown = TsdfVolume.for_params(T_M_LARGE @ shift, (2 * BLOCK,) * 3, params, grow=True)
    poses, depths = _frames()
    for T, depth in zip(poses, depths):
        assert large.integrate(depth, CAM, T) == grown.integrate(depth, CAM, T) > 0
    return large, grown, poses, depths


def test_integration_matches_the_numpy_twin_of_the_whole_pipeline(pair):
    """Band marks, carving of seen blocks, and the running mean, frame by frame, in numpy over one
    dense array in the large volume's frame: the same voxels, the same values (to int16 rounding)."""
    large, _, poses, depths = pair
    tsdf = np.full(large.dims, UNSEEN, np.int16)
    weight = np.zeros(large.dims, np.uint8)
    seen = np.zeros(large.index.shape, np.uint8)
    stride = min(4, max(1, int(0.5 * BLOCK * VOXEL * CAM.fx)))  # the volume's band sampling
    for T, depth in zip(poses, depths):
        T_V_S = large.T_V_M @ T
        marks = naive.mark_band_blocks(depth, CAM, T_V_S, VOXEL, large.trunc, large.trunc_behind, stride, seen.shape)
        marks |= naive.mark_seen_in_front(depth, CAM, T_V_S, VOXEL, large.trunc, 2 * stride, seen)
        seen |= marks
        blocks = np.argwhere(marks)
        naive.integrate_blocks(
            depth, CAM, geometry.inverse(T_V_S), VOXEL, large.trunc, large.max_weight, blocks, tsdf, weight
        )
    np.testing.assert_array_equal(large.allocated, seen)
    fast_tsdf, fast_weight = large.dense()
    np.testing.assert_array_equal(fast_weight, weight)
    assert np.abs(fast_tsdf.astype(int) - tsdf).max() <= 1 and fast_weight.max() == len(poses)
    assert large.count == int(seen.sum()) and large.nbytes < 0.2 * np.prod(large.dims) * 3  # sparse


def _overlap(large, grown):
    """(large's slice, grown's slice) where the two lattices' boxes overlap (the growing index
    extends with slack beyond the large box)."""
    offset = np.rint((large.T_V_M @ grown.T_M_V)[:3, 3] / VOXEL).astype(int)  # grown's corner in large's voxels
    assert (offset % BLOCK == 0).all()
    lo = np.maximum(offset, 0)
    hi = np.minimum(offset + np.array(grown.dims), np.array(large.dims))
    return tuple(slice(a, b) for a, b in zip(lo, hi)), tuple(slice(a, b) for a, b in zip(lo - offset, hi - offset))


def test_growth_moves_blocks_and_never_changes_them(pair):
    large, grown, _, _ = pair
    assert grown.times_grown >= 1 and grown.summary()["grows"]
    in_large, in_grown = _overlap(large, grown)
    for a, b in zip(grown.dense(), large.dense()):
        np.testing.assert_array_equal(a[in_grown], b[in_large])
    assert grown.count == large.count  # and no block of the grown one outside the large box


def test_raycast_is_the_same_after_growth(pair):
    large, grown, poses, _ = pair
    for T in (poses[1], poses[-1] @ geometry.transform(geometry.from_euler(yaw=0.2)[:3, :3], (0.05, 0, 0))):
        a, b = large.raycast(CAM, T), grown.raycast(CAM, T)
        np.testing.assert_array_equal(np.isfinite(a[0]), np.isfinite(b[0]))
        assert np.isfinite(a[0]).mean() > 0.5
        np.testing.assert_allclose(a[0], b[0], atol=1e-5, equal_nan=True)  # depth
        np.testing.assert_allclose(a[1], b[1], atol=1e-5, equal_nan=True)  # vertices, model frame
        # normals: the two frames V lie whole blocks apart, so a hit's coordinates round differently
        # there, and a hit on a box edge can fall into the neighbouring cell, whose gradient differs
        off = np.abs(a[2] - b[2]).max(axis=-1) > 1e-5
        assert off.sum() <= max(1, 0.001 * off.size), off.sum()


def test_surface_points_match_naive(pair):
    _, grown, _, _ = pair
    points, normals = grown.surface_points()
    slow_points, slow_normals = naive.surface_points(grown.dense()[0], VOXEL)
    assert len(points) == len(slow_points) > 1000
    R, t = grown.T_M_V[:3, :3], grown.T_M_V[:3, 3]
    slow_points, slow_normals = slow_points @ R.T + t, slow_normals @ R.T
    order, slow_order = np.lexsort(np.round(points, 9).T), np.lexsort(np.round(slow_points, 9).T)
    np.testing.assert_allclose(points[order], slow_points[slow_order], atol=1e-9)
    np.testing.assert_allclose(normals[order], slow_normals[slow_order], atol=1e-9)


def _whole_mesh(volume):
    """The reference: marching cubes over the whole dense TSDF at once, a cube taken only where every
    voxel within one voxel of it is seen (the volume's rule)."""
    tsdf, _ = volume.dense()
    seen = tsdf != UNSEEN
    mask = ndimage.binary_erosion(seen, structure=np.ones((3, 3, 3), bool), border_value=0)
    values = np.where(seen, tsdf / np.float32(TSDF_SCALE), np.float32(1.0)).astype(np.float32)
    vertices, triangles, _, _ = marching_cubes(values, level=0.0, spacing=(VOXEL,) * 3, mask=mask)
    vertices = (vertices + 0.5 * VOXEL) @ volume.T_M_V[:3, :3].T + volume.T_M_V[:3, 3]
    return vertices, triangles


def test_the_chunked_mesh_has_the_whole_volumes_triangles(pair):
    _, grown, _, _ = pair
    vertices, triangles, normals = grown.surface_mesh()
    ref_vertices, ref_triangles = _whole_mesh(grown)
    assert len(triangles) == len(ref_triangles) > 1000
    assert triangles.min() >= 0 and triangles.max() < len(vertices)
    np.testing.assert_allclose(np.linalg.norm(normals, axis=1), 1.0, atol=1e-6)
    # each triangle of one is a triangle of the other (centroids within rounding)
    ours, theirs = (v[t].mean(axis=1) for v, t in ((vertices, triangles), (ref_vertices, ref_triangles)))
    assert cKDTree(theirs).query(ours)[0].max() < 1e-6
    assert cKDTree(ours).query(theirs)[0].max() < 1e-6


def test_an_empty_view_allocates_nothing_and_gives_nothing():
    params = KinfuParams(voxel_size_m=VOXEL)
    volume = TsdfVolume.for_params(np.eye(4), (4 * BLOCK,) * 3, params, grow=True)
    (T,), (depth,) = _frames(n=1)
    assert volume.integrate(np.full_like(depth, np.nan), CAM, T) == 0
    assert volume.integrate(np.zeros_like(depth), CAM, T) == 0
    assert volume.count == 0 and volume.times_grown == 0
    assert np.isnan(volume.raycast(CAM, T)[0]).all()
    assert len(volume.surface_points()[0]) == 0 and len(volume.surface_mesh()[1]) == 0
    # a bounded volume with the scene in it, seen by a camera turned round: its band lies outside
    box = TsdfVolume.for_params(geometry.transform(None, (-0.64, -0.64, -0.64)), (128,) * 3, params)
    assert box.integrate(depth, CAM, T) > 0
    count, tsdf = box.count, box.tsdf[: box.count].copy()
    assert box.integrate(depth, CAM, T @ geometry.from_euler(pitch=math.pi)) == 0
    assert box.count == count and (box.tsdf[:count] == tsdf).all()


def test_a_bound_never_grows_and_holds_the_growing_volumes_voxels_inside_it():
    params = KinfuParams(voxel_size_m=VOXEL)
    poses, depths = _frames(n=2)
    bounded = TsdfVolume.for_params(np.eye(4), (4 * BLOCK,) * 3, params)
    free = TsdfVolume.for_params(np.eye(4), (4 * BLOCK,) * 3, params, grow=True)
    for T, depth in zip(poses, depths):
        assert bounded.integrate(depth, CAM, T) > 0 and free.integrate(depth, CAM, T) > 0
    assert bounded.index.shape == (4, 4, 4) and bounded.times_grown == 0 and free.times_grown >= 1
    assert 0 < bounded.count < free.count  # the scene leaves the 0.32 m cube
    offset = np.rint(free.T_V_M[:3, 3] / VOXEL).astype(int)  # the bounded cube's corner in free's voxels
    window = tuple(slice(o, o + n) for o, n in zip(offset, bounded.dims))
    np.testing.assert_array_equal(bounded.dense()[0], free.dense()[0][window])


def test_the_block_budget_stops_allocation_and_says_so():
    (T,), (depth,) = _frames(n=1)
    budget = 40 * BLOCK_BYTES
    params = KinfuParams(voxel_size_m=VOXEL, max_grid_bytes=budget)
    volume = TsdfVolume.for_params(np.eye(4), (2 * BLOCK,) * 3, params, grow=True)
    assert volume.integrate(depth, CAM, T) > 0  # what fits is integrated
    assert volume.budget_reached and "max_grid_bytes" in volume.budget_reached
    assert volume.nbytes <= budget and volume.count > 0
    assert volume.summary()["budget_reached"] == volume.budget_reached


def test_copy_is_independent_and_reset_empties(pair):
    _, grown, poses, depths = pair
    twin = grown.copy()
    np.testing.assert_array_equal(twin.dense()[0], grown.dense()[0])
    twin.integrate(depths[0], CAM, poses[0])
    assert (twin.dense()[1] != grown.dense()[1]).any()  # the twin's weights moved on, the original's not
    twin.reset()
    assert twin.count == 0 and (twin.index < 0).all() and np.isnan(twin.raycast(CAM, poses[0])[0]).all()
    assert grown.count > 0 and np.isfinite(grown.raycast(CAM, poses[0])[0]).any()
