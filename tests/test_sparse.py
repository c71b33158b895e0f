"""The block-sparse TSDF volume (recon/tsdf/sparse.py) against the dense volume on the same voxel
lattice and against the numpy twins (tests/naive.py): integration, carving, growth, raycast, surface
points, mesh; NaN/zero depth, empty views, the bound and the block budget."""

import math

import numpy as np
import pytest
from scipy.spatial import cKDTree

from shelfscan import geometry
from shelfscan.config import KinfuParams
from shelfscan.geometry import PinholeCamera
from shelfscan.recon.tsdf._sampling import BLOCK, UNSEEN
from shelfscan.recon.tsdf.sparse import BLOCK_BYTES, SparseTsdfVolume
from shelfscan.recon.tsdf.volume import TsdfVolume
from shelfscan.sim.scene import SceneParams, build_scene
from shelfscan.sim.sensor import render_depth

import naive

CAM = PinholeCamera(64, 48, 60.0, 62.0, 31.3, 23.6)
VOXEL = 0.01
DENSE_BLOCKS = 30  # the dense twin: a 2.4 m cube, larger than anything the frames reach
# both lattices share the origin of the dense one; the sparse index starts as a small cube inside it
START_SHIFT_BLOCKS = 12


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


def _pair(params=None):
    """(dense, sparse) volumes on one lattice; M is turned against V, so both rotate their outputs."""
    params = params or KinfuParams(voxel_size_m=VOXEL)
    T_M_V = geometry.transform(geometry.from_euler(yaw=0.3)[:3, :3], (-1.2, -1.2, -1.2))
    dense = TsdfVolume.for_params(T_M_V, (DENSE_BLOCKS * BLOCK,) * 3, params)
    shift = geometry.transform(None, (START_SHIFT_BLOCKS * BLOCK * VOXEL,) * 3)
    sparse = SparseTsdfVolume.for_params(T_M_V @ shift, (2 * BLOCK,) * 3, params, bounded=False)
    return dense, sparse


def _overlap(dense, sparse):
    """(dense slice, sparse slice): where the two lattices' boxes overlap (the sparse index grows
    with slack beyond the dense box)."""
    offset = np.rint((dense.T_V_M @ sparse.T_M_V)[:3, 3] / VOXEL).astype(int)  # sparse (0,0,0) in dense voxels
    assert (offset % BLOCK == 0).all()
    lo = np.maximum(offset, 0)
    hi = np.minimum(offset + np.array(sparse.dims), np.array(dense.dims))
    return tuple(slice(a, b) for a, b in zip(lo, hi)), tuple(slice(a, b) for a, b in zip(lo - offset, hi - offset))


@pytest.fixture(scope="module")
def integrated():
    dense, sparse = _pair()
    poses, depths = _frames()
    for T, depth in zip(poses, depths):
        assert dense.integrate(depth, CAM, T) == sparse.integrate(depth, CAM, T) > 0
    return dense, sparse, poses


def test_the_same_frames_give_the_same_tsdf_in_fewer_bytes(integrated):
    dense, sparse, _ = integrated
    assert sparse.times_grown >= 1  # it started as a 16^3 cube and grew to the frames' extent
    tsdf, weight = sparse.dense()
    in_dense, in_sparse = _overlap(dense, sparse)
    np.testing.assert_array_equal(tsdf[in_sparse], dense.tsdf[in_dense])
    np.testing.assert_array_equal(weight[in_sparse], dense.weight[in_dense])
    # every block the dense volume saw is allocated, and no other
    assert sparse.count == int(dense.blocks_seen.sum())
    assert (dense.weight > 0).sum() == (weight > 0).sum()
    assert sparse.nbytes < 0.2 * dense.nbytes


def test_integration_matches_naive_with_holes_and_zero_depth():
    """One frame into an unbounded volume, against the numpy twin over the same blocks."""
    params = KinfuParams(voxel_size_m=VOXEL)
    sparse = SparseTsdfVolume.for_params(np.eye(4), (4 * BLOCK,) * 3, params, bounded=False)
    (T,), (depth,) = _frames(n=1)
    for _ in range(3):  # the running mean and the weight cap
        sparse.integrate(depth, CAM, T)
    tsdf, weight = sparse.dense()
    blocks = sparse.coords[: sparse.count]
    b_t = np.full(sparse.dims, UNSEEN, np.int16)
    b_w = np.zeros(sparse.dims, np.uint8)
    T_S_V = geometry.inverse(sparse.T_V_M @ T)
    for _ in range(3):
        naive.integrate_blocks(depth, CAM, T_S_V, VOXEL, sparse.trunc, params.max_weight, blocks, b_t, b_w)
    np.testing.assert_array_equal(weight, b_w)
    assert weight.max() == 3 and np.count_nonzero(weight) > 1000
    assert np.abs(tsdf.astype(int) - b_t).max() <= 1  # rounding of the int16 mean


def test_raycast_equals_the_dense_volumes(integrated):
    dense, sparse, poses = integrated
    for T in (poses[1], poses[-1] @ geometry.transform(geometry.from_euler(yaw=0.2)[:3, :3], (0.05, 0, 0))):
        a, b = dense.raycast(CAM, T), sparse.raycast(CAM, T)
        np.testing.assert_array_equal(np.isfinite(a[0]), np.isfinite(b[0]))
        assert np.isfinite(a[0]).mean() > 0.5
        np.testing.assert_allclose(a[0], b[0], atol=1e-5, equal_nan=True)  # depth
        np.testing.assert_allclose(a[1], b[1], atol=1e-5, equal_nan=True)  # vertices
        # normals: the two volumes' frames V differ by whole blocks, so a hit point's coordinates round
        # differently, and a hit on a box edge can fall into the neighbouring cell, whose gradient differs
        off = np.abs(a[2] - b[2]).max(axis=-1) > 1e-5
        assert off.sum() <= max(1, 0.001 * off.size), off.sum()


def test_surface_points_match_naive_and_the_dense_volumes(integrated):
    dense, sparse, _ = integrated
    points, normals = sparse.surface_points()
    tsdf, _ = sparse.dense()
    slow_points, slow_normals = naive.surface_points(tsdf, VOXEL)
    assert len(points) == len(slow_points) > 1000
    to_M = sparse.T_M_V
    slow_points, slow_normals = slow_points @ to_M[:3, :3].T + to_M[:3, 3], slow_normals @ to_M[:3, :3].T
    order, slow_order = np.lexsort(np.round(points, 9).T), np.lexsort(np.round(slow_points, 9).T)
    np.testing.assert_allclose(points[order], slow_points[slow_order], atol=1e-9)
    np.testing.assert_allclose(normals[order], slow_normals[slow_order], atol=1e-9)
    # against the dense volume, whose frame V lies whole blocks away: a crossing sits on voxel centres
    # in two axes, where the gradient's cell is floor(coordinate / voxel - 0.5), and that rounds
    # differently in the two frames, so a crossing next to unseen voxels is kept in one and not the other
    d_points, _ = dense.surface_points()
    keys = {tuple(p) for p in np.round(points, 7)}
    d_keys = {tuple(p) for p in np.round(d_points, 7)}
    assert len(keys & d_keys) >= 0.98 * max(len(keys), len(d_keys))


def test_the_mesh_has_the_dense_volumes_triangles(integrated):
    dense, sparse, _ = integrated
    vertices, triangles, normals = sparse.surface_mesh()
    d_vertices, d_triangles, _ = dense.surface_mesh()
    assert len(triangles) == len(d_triangles) > 1000
    assert triangles.min() >= 0 and triangles.max() < len(vertices)
    np.testing.assert_allclose(np.linalg.norm(normals, axis=1), 1.0, atol=1e-6)

    # each triangle of one is a triangle of the other (centroids within rounding)
    ours, theirs = (v[t].mean(axis=1) for v, t in ((vertices, triangles), (d_vertices, d_triangles)))
    assert cKDTree(theirs).query(ours)[0].max() < 1e-6
    assert cKDTree(ours).query(theirs)[0].max() < 1e-6


def test_an_empty_view_allocates_nothing_and_gives_nothing():
    params = KinfuParams(voxel_size_m=VOXEL)
    sparse = SparseTsdfVolume.for_params(np.eye(4), (4 * BLOCK,) * 3, params, bounded=False)
    (T,), (depth,) = _frames(n=1)
    assert sparse.integrate(np.full_like(depth, np.nan), CAM, T) == 0
    assert sparse.integrate(np.zeros_like(depth), CAM, T) == 0
    assert sparse.count == 0 and sparse.times_grown == 0
    assert np.isnan(sparse.raycast(CAM, T)[0]).all()
    assert len(sparse.surface_points()[0]) == 0 and len(sparse.surface_mesh()[1]) == 0
    # a bounded volume with the scene in it, seen by a camera turned round: its band lies outside
    box = SparseTsdfVolume.for_params(geometry.transform(None, (-0.64, -0.64, -0.64)), (128,) * 3, params, bounded=True)
    assert box.integrate(depth, CAM, T) > 0
    count, tsdf = box.count, box.tsdf[: box.count].copy()
    assert box.integrate(depth, CAM, T @ geometry.from_euler(pitch=math.pi)) == 0
    assert box.count == count and (box.tsdf[:count] == tsdf).all()


def test_a_bound_never_grows_and_holds_the_unbounded_volumes_voxels_inside_it():
    params = KinfuParams(voxel_size_m=VOXEL)
    poses, depths = _frames(n=2)
    bounded = SparseTsdfVolume.for_params(np.eye(4), (4 * BLOCK,) * 3, params, bounded=True)
    free = SparseTsdfVolume.for_params(np.eye(4), (4 * BLOCK,) * 3, params, bounded=False)
    for T, depth in zip(poses, depths):
        assert bounded.integrate(depth, CAM, T) > 0 and free.integrate(depth, CAM, T) > 0
    assert bounded.index.shape == (4, 4, 4) and bounded.times_grown == 0 and free.times_grown >= 1
    assert 0 < bounded.count < free.count  # the scene leaves the 0.32 m cube
    offset = np.rint(free.T_V_M[:3, 3] / VOXEL).astype(int)  # the bounded cube's corner in free's voxels
    window = tuple(slice(o, o + n) for o, n in zip(offset, bounded.dims))
    inside, _ = bounded.dense()
    np.testing.assert_array_equal(inside, free.dense()[0][window])


def test_the_block_budget_stops_allocation_and_says_so():
    (T,), (depth,) = _frames(n=1)
    budget = 40 * BLOCK_BYTES
    params = KinfuParams(voxel_size_m=VOXEL, max_grid_bytes=budget)
    sparse = SparseTsdfVolume.for_params(np.eye(4), (2 * BLOCK,) * 3, params, bounded=False)
    assert sparse.integrate(depth, CAM, T) > 0  # what fits is integrated
    assert sparse.budget_reached and "max_grid_bytes" in sparse.budget_reached
    assert sparse.nbytes <= budget and sparse.count > 0
    assert sparse.summary()["budget_reached"] == sparse.budget_reached


def test_copy_is_independent_and_reset_empties(integrated):
    _, sparse, poses = integrated
    twin = sparse.copy()
    twin.tsdf[0, 0, 0, 0] = 7
    twin.reset()
    assert twin.count == 0 and (twin.index < 0).all() and np.isnan(twin.raycast(CAM, poses[0])[0]).all()
    assert sparse.count > 0 and sparse.tsdf[0, 0, 0, 0] != 7
