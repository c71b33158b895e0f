"""KinectFusion kernels against their numpy twins (tests/naive.py), with NaN/zero depth and empty views."""

import dataclasses
import math

import numpy as np
import pytest

import naive
from shelfscan import geometry
from shelfscan.config import KinfuParams
from shelfscan.geometry import PinholeCamera
from shelfscan.recon.kernels import kinfu as k
from shelfscan.recon.kinfu import KinfuTracker, TsdfVolume
from shelfscan.sim.scene import SceneParams, build_scene
from shelfscan.sim.sensor import render_depth

CAM = PinholeCamera(40, 30, 38.0, 41.0, 19.3, 14.6)


def _noisy_depth(rng, shape=(30, 40), holes=0.2):
    depth = (0.8 + 0.1 * np.sin(np.arange(shape[1]) / 5)[None, :] + rng.normal(0, 0.005, shape)).astype(np.float32)
    depth[rng.random(shape) < holes] = np.nan
    depth[rng.random(shape) < 0.05] = 0.0
    depth[:, 25:] += 0.3  # a depth step the filters must not smear across
    return depth


@pytest.mark.parametrize("seed", range(3))
def test_bilateral_matches_naive(seed):
    depth = _noisy_depth(np.random.default_rng(seed))
    fast = k.bilateral_filter(depth, 7, 0.04, 4.5)
    # OpenCV tabulates the range weights and sums in float32; the twin evaluates exp() exactly
    np.testing.assert_allclose(fast, naive.bilateral_filter(depth, 7, 0.04, 4.5), rtol=0, atol=1e-5)
    assert np.isnan(fast[~(depth > 0)]).all()
    assert np.isnan(k.bilateral_filter(np.full((5, 6), np.nan, np.float32), 7, 0.04, 4.5)).all()


def test_bilateral_strips_equal_one_pass():
    """The filter splits rows into one strip per numba thread; the seams must not show."""
    import numba

    depth = _noisy_depth(np.random.default_rng(7), shape=(97, 50))
    before = numba.get_num_threads()
    try:
        numba.set_num_threads(1)
        whole = k.bilateral_filter(depth, 7, 0.04, 4.5)
        numba.set_num_threads(numba.config.NUMBA_NUM_THREADS)
        assert numba.get_num_threads() > 1, "needs two numba threads"
        split = k.bilateral_filter(depth, 7, 0.04, 4.5)
    finally:
        numba.set_num_threads(before)
    np.testing.assert_array_equal(split, whole)


@pytest.mark.parametrize("seed", range(3))
def test_pyramid_matches_naive(seed):
    depth = _noisy_depth(np.random.default_rng(seed), shape=(31, 40))
    np.testing.assert_allclose(k.pyramid_down(depth, 0.12), naive.pyramid_down(depth, 0.12), rtol=1e-6)
    assert np.isnan(k.pyramid_down(np.zeros((4, 4), np.float32), 0.12)).all()


@pytest.mark.parametrize("seed", range(3))
def test_vertex_normal_maps_match_naive(seed):
    depth = _noisy_depth(np.random.default_rng(seed))
    v1, n1 = k.vertex_normal_maps(depth, CAM.fx, CAM.fy, CAM.cx, CAM.cy)
    v2, n2 = naive.vertex_normal_maps(depth, CAM)
    np.testing.assert_allclose(v1, v2, rtol=1e-6)
    np.testing.assert_allclose(n1, n2, atol=1e-5)
    assert np.isfinite(n1[..., 0]).sum() > 100


def _scene_volume(voxel=0.01, frames=1, seed=0):
    """A small volume in front of a camera that looks at a box scene (compartment frame = world)."""
    scene = build_scene("2-stacks", SceneParams(), np.random.default_rng(seed))
    lo, hi, _ = scene.as_arrays()
    params = KinfuParams(voxel_size_m=voxel)
    volume = TsdfVolume(geometry.transform(None, (-0.4, -0.3, -0.25)), (80, 56, 48), params)
    R = np.array([[-1.0, 0, 0], [0, 0, -1], [0, -1, 0]]) @ geometry.from_euler(roll=-0.3)[:3, :3]
    poses = [geometry.transform(R, (-0.1 + 0.02 * n, 0.7, 0.12)) for n in range(frames)]
    depths = [render_depth(CAM, T, lo, hi, 4.0)[0].astype(np.float32) for T in poses]
    return volume, poses, depths


@pytest.mark.parametrize("behind_fraction", [1.0, 0.5])
def test_integrate_blocks_matches_naive(behind_fraction):
    volume, (T,), (depth,) = _scene_volume()
    depth[::3, ::2] = np.nan
    T_V_C = volume.T_V_W @ T
    behind = behind_fraction * volume.trunc
    marks = np.zeros_like(volume.blocks_seen)
    xz, yz = CAM.rays()
    assert k.mark_blocks(depth, xz, yz, T_V_C, volume.voxel, volume.trunc, behind, 1, marks) > 0
    blocks = np.argwhere(marks)
    a_t, a_w = volume.tsdf.copy(), np.zeros_like(volume.weight)
    b_t, b_w = volume.tsdf.copy(), np.zeros_like(volume.weight)
    for _ in range(3):  # repeated updates exercise the running mean and the weight cap
        k.integrate_blocks(depth, CAM.fx, CAM.fy, CAM.cx, CAM.cy, geometry.inverse(T_V_C), volume.voxel,
                           volume.trunc, behind, 2.0, blocks, a_t, a_w)
        naive.integrate_blocks(depth, CAM, geometry.inverse(T_V_C), volume.voxel, volume.trunc, 2, blocks, b_t, b_w,
                               trunc_behind=behind)
    np.testing.assert_array_equal(a_w, b_w)
    assert a_w.max() == 2 and np.count_nonzero(a_w) > 1000
    assert np.abs(a_t.astype(int) - b_t).max() <= 1  # rounding of the int16 mean
    seen = a_t != k.UNSEEN
    # nothing is more than trunc_behind behind the surface (values are sdf / trunc)
    assert a_t[seen].min() / k.TSDF_SCALE >= -behind_fraction - 1e-4


def test_marked_blocks_list_the_mask_in_memory_order():
    rng = np.random.default_rng(5)
    for shape, share in (((7, 5, 3), 0.3), ((4, 4, 4), 0.0), ((1, 6, 2), 1.0)):
        mask = (rng.random(shape) < share).astype(np.uint8)
        blocks = k.marked_blocks(mask)
        np.testing.assert_array_equal(blocks, np.argwhere(mask.T)[:, ::-1])  # x fastest, as the volume
        assert blocks.shape == (int(mask.sum()), 3) and blocks.dtype == np.int64


def test_carving_marks_match_naive():
    volume, (T,), (depth,) = _scene_volume()
    depth[::3, ::2] = np.nan
    T_V_C = volume.T_V_W @ T
    rng = np.random.default_rng(3)
    seen = (rng.random(volume.blocks_seen.shape) < 0.5).astype(np.uint8)
    xz, yz = CAM.rays()
    for stride in (1, 3):
        marks = np.zeros_like(seen)
        n = k.mark_seen_in_front(depth, xz, yz, T_V_C, volume.voxel, volume.trunc, stride, seen, marks)
        expected = naive.mark_seen_in_front(depth, CAM, T_V_C, volume.voxel, volume.trunc, stride, seen)
        np.testing.assert_array_equal(marks, expected)
        assert n == expected.sum() > 0
    marks = np.zeros_like(seen)  # no return, or nothing seen yet: nothing to carve
    assert k.mark_seen_in_front(np.full_like(depth, np.nan), xz, yz, T_V_C, volume.voxel, volume.trunc, 1,
                                seen, marks) == 0
    assert k.mark_seen_in_front(depth, xz, yz, T_V_C, volume.voxel, volume.trunc, 1, np.zeros_like(seen),
                                marks) == 0


@pytest.mark.parametrize("carving", [False, True])
def test_free_space_carving_removes_a_spurious_surface(carving):
    """A patch of flying pixels 0.25 m in front of the scene (beyond any later surface band) is
    integrated once, then the true depth three times: with carving its surface is gone, without it
    the raycast still hits it."""
    volume, (T,), (depth,) = _scene_volume()
    volume.params = KinfuParams(voxel_size_m=volume.voxel, free_space_carving=carving)
    volume.integrate(depth, CAM, T)
    spurious = depth.copy()
    patch = (slice(10, 20), slice(15, 25))
    spurious[patch] -= 0.25
    volume.integrate(spurious, CAM, T)
    for _ in range(3):
        volume.integrate(depth, CAM, T)
    seen, _, _ = volume.raycast(CAM, T)
    on_spurious = np.abs(seen[patch] - spurious[patch]) < volume.voxel  # (part of the patch lies outside the volume)
    if carving:
        assert not on_spurious.any()
        assert np.nanmedian(np.abs(seen[patch] - depth[patch])) < volume.voxel
    else:
        assert on_spurious.mean() > 0.2


def test_integrate_empty_view_touches_nothing():
    volume, (T,), (depth,) = _scene_volume()
    away = T @ geometry.from_euler(pitch=math.pi)  # turned round: the volume is behind the camera
    assert volume.integrate(depth, CAM, away) == 0 and volume.weight.sum() == 0
    assert volume.integrate(np.full_like(depth, np.nan), CAM, T) == 0


def test_raycast_matches_naive_and_input_depth():
    volume, (T,), (depth,) = _scene_volume()
    volume.integrate(depth, CAM, T)
    fast, vertices, normals = volume.raycast(CAM, T)
    slow = naive.raycast_depth(volume.T_V_W @ T, CAM, volume.tsdf, volume.voxel, 2.0,
                               0.1 * volume.voxel)
    both = np.isfinite(fast) & np.isfinite(slow)
    # Hit or no hit must agree, except at the image border and within 2 voxels of the volume's faces,
    # where the voxels along a ray are seen only in patches (their centres project off the image, or
    # interpolation runs out of the volume) and the twin's 0.1-voxel steps find valid samples the
    # kernel's truncation-sized steps do not.
    hit_V = (CAM.backproject(slow) @ (volume.T_V_W @ T)[:3, :3].T + (volume.T_V_W @ T)[:3, 3])
    size = np.array(volume.tsdf.shape) * volume.voxel
    inner = np.all((hit_V > 2 * volume.voxel) & (hit_V < size - 2 * volume.voxel), axis=-1)
    inner[:2], inner[-2:], inner[:, :2], inner[:, -2:] = False, False, False, False
    inner |= np.isfinite(fast) & ~np.isfinite(slow)
    # measured 97.8 %: the rest are rays through patchily seen voxels (one frame, a 40x30 camera)
    assert both.mean() > 0.6 and (np.isfinite(fast) == np.isfinite(slow))[inner].mean() > 0.97
    # where they disagree on a hit at the volume's border, the kernel's hit is the input surface
    only_fast = np.isfinite(fast) & ~np.isfinite(slow)
    np.testing.assert_allclose(fast[only_fast], depth[only_fast], atol=0.5 * volume.voxel)
    # the kernel brackets the crossing with trunc x step_factor steps and refines by regula falsi; the
    # twin steps 0.1 voxel with one linear interpolation, which errs by up to ~0.15 voxel where the
    # TSDF kinks (clipped at +-1 near box edges; there the kernel is the closer of the two to the input
    # depth); and a coarse step may step over a box edge's sliver of surface to the surface behind
    diff = np.abs(fast[both] - slow[both]) / volume.voxel
    assert np.median(diff) < 0.01 and np.percentile(diff, 95) < 0.05 and np.mean(diff > 0.2) < 0.01
    # vertices are the rays' points at that depth, in the world frame
    rays = CAM.backproject(fast)
    np.testing.assert_allclose(vertices[both], (rays[both] @ T[:3, :3].T + T[:3, 3]), atol=1e-5)
    assert np.all(np.abs(np.linalg.norm(normals[both], axis=-1) - 1) < 1e-5)
    # an empty view and an empty volume give nothing
    empty = TsdfVolume(volume.T_W_V, volume.tsdf.shape, volume.params)
    assert np.isnan(empty.raycast(CAM, T)[0]).all()


def test_surface_has_no_bias():
    """One noise-free image in, raycast out: the surface is where the depth said (< 0.1 voxel median)."""
    for voxel in (0.004, 0.01):
        volume, (T,), (depth,) = _scene_volume(voxel=voxel)
        if voxel == 0.004:
            volume = TsdfVolume(volume.T_W_V, (200, 140, 120), volume.params.__class__(voxel_size_m=voxel))
        volume.integrate(depth, CAM, T)
        cast, _, _ = volume.raycast(CAM, T)
        both = np.isfinite(cast) & np.isfinite(depth)
        error = cast[both] - depth[both]
        assert both.mean() > 0.7
        assert abs(np.median(error)) < 0.1 * voxel, (voxel, np.median(error))


@pytest.mark.parametrize("seed, huber", [(0, 0.0), (1, 0.0), (2, 0.002), (3, 0.0005)])
def test_icp_reduce_matches_naive(seed, huber):
    rng = np.random.default_rng(seed)
    volume, (T0, T1), (d0, d1) = _scene_volume(frames=2)
    volume.integrate(d0, CAM, T0)
    _, model_v, model_n = volume.raycast(CAM, T0)
    vertices, normals = k.vertex_normal_maps(d1, CAM.fx, CAM.fy, CAM.cx, CAM.cy)
    guess = T1 @ geometry.from_euler(rng.normal(0, 0.005, 3), roll=rng.normal(0, 0.01))
    T_P_W = geometry.inverse(T0)
    fast = k.icp_reduce(vertices, normals, guess, model_v, model_n, T_P_W, CAM.fx, CAM.fy, CAM.cx, CAM.cy,
                        0.1, math.cos(math.radians(30)), 8, huber)
    slow = naive.icp_reduce(vertices, normals, guess, model_v, model_n, T_P_W, CAM, 0.1,
                            math.cos(math.radians(30)), huber)
    assert fast[2] == slow[2] > 200
    np.testing.assert_allclose(fast[0], slow[0], rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(fast[1], slow[1], rtol=1e-6, atol=1e-9)
    assert fast[3] == pytest.approx(slow[3], rel=1e-6)
    # no model (empty view): no correspondences, a zero system
    empty = np.full_like(model_v, np.nan)
    A, b, n, sse = k.icp_reduce(vertices, normals, guess, empty, empty, T_P_W, CAM.fx, CAM.fy, CAM.cx, CAM.cy,
                                0.1, 0.8, 3)
    assert n == 0 and not A.any() and not b.any()


def test_surface_points_and_front_projection_of_a_plane():
    params = KinfuParams(voxel_size_m=0.01)
    volume = TsdfVolume(geometry.transform(None, (-0.3, -0.3, -0.3)), (60, 60, 60), params)
    # a wall at y = -0.123 (world), seen from y = +0.5 looking along -y
    lo, hi = np.array([[-1.0, -1.0, -1.0]]), np.array([[1.0, -0.123, 1.0]])
    R = np.array([[-1.0, 0, 0], [0, 0, -1], [0, -1, 0]])
    for x in (-0.05, 0.0, 0.05):
        T = geometry.transform(R, (x, 0.5, 0.0))
        volume.integrate(render_depth(CAM, T, lo, hi, 4.0)[0].astype(np.float32), CAM, T)
    points, normals = volume.surface_points()
    assert len(points) > 100
    np.testing.assert_allclose(points[:, 1], -0.123, atol=0.01 * 0.1)
    np.testing.assert_allclose(normals[:, 1], 1.0, atol=1e-3)  # out of the wall, towards the camera
    y_hit, observed = k.front_projection(volume.tsdf, volume.blocks_seen, volume.voxel, volume.trunc, volume.T_V_W,
                                         -10, -10, 20, 20, 0.25, -0.25, 0.01)
    seen = np.isfinite(y_hit)
    assert seen.mean() > 0.5
    np.testing.assert_allclose(y_hit[seen], -0.123, atol=0.001)
    assert observed[seen].all()  # a surface found is a cell observed
    # jumping over unseen blocks changes nothing: the same as marching every sample (all blocks "seen")
    every, observed_every = k.front_projection(volume.tsdf, np.ones_like(volume.blocks_seen), volume.voxel,
                                               volume.trunc, volume.T_V_W, -10, -10, 20, 20, 0.25, -0.25, 0.01)
    np.testing.assert_array_equal(y_hit, every)
    np.testing.assert_array_equal(observed, observed_every)
    assert volume.blocks_seen.mean() < 0.5  # there were unseen blocks to jump ...
    assert (k._group_mask(volume.blocks_seen) == 0).any()  # ... and whole unseen groups
    # cells whose lines never meet a seen voxel are reported unobserved: all of an empty volume
    empty = TsdfVolume(geometry.transform(None, (-0.3, -0.3, -0.3)), (60, 60, 60), params)
    y_none, observed_none = k.front_projection(empty.tsdf, empty.blocks_seen, empty.voxel, empty.trunc, empty.T_V_W,
                                               -10, -10, 20, 20, 0.25, -0.25, 0.01)
    assert np.isnan(y_none).all() and not observed_none.any()


def test_icp_stops_when_an_update_undoes_the_one_before():
    """Projective association can flip between two sets, the pose between two states one update
    apart: the level stops at the first update that undoes the one before, halfway between them."""
    params = KinfuParams(voxel_size_m=0.01, icp_iterations=(10,))
    tracker = KinfuTracker(TsdfVolume(np.eye(4), (8, 8, 8), params), params)
    no_points = np.full((CAM.height, CAM.width, 3), np.nan, np.float32)
    tracker.T_W_C, tracker._model = np.eye(4), [(CAM, no_points, no_points)]
    step = np.array([0.0, 0.0, 0.0, 1e-3, 0.0, 0.0])  # 1 mm along x, then back, ...

    def flipping(A, b, inliers, level, T):
        flipping.calls += 1
        return step if flipping.calls % 2 else -step

    for stop_on_cycle, iterations, x_m in [(True, 2, 0.5e-3), (False, 10, 0.0)]:
        tracker.params = dataclasses.replace(params, icp_stop_on_cycle=stop_on_cycle)
        flipping.calls = 0
        T, stats = tracker._icp([(CAM, no_points, no_points)], np.eye(4), flipping)
        assert stats["iterations"] == [iterations]
        np.testing.assert_allclose(T[:3, 3], [x_m, 0.0, 0.0], atol=1e-12)


def test_front_projection_skips_clear_stretches_without_changing_a_cell():
    """On an axis-aligned projection the march reads voxel columns instead of interpolating where
    every corner lies above `near`: the same cells as marching every sample, on a scene of boxes."""
    volume, poses, depths = _scene_volume(voxel=0.01, frames=4)
    for T, depth in zip(poses, depths):
        volume.integrate(depth, CAM, T)
    args = (volume.tsdf, volume.blocks_seen, volume.voxel, volume.trunc, volume.T_V_W, -35, -20, 70, 40, 0.3,
            -0.3, 0.01)
    fast, fast_observed = k.front_projection(*args)
    slow, slow_observed = k.front_projection(*args, skip_clear=False)
    assert np.isfinite(fast).mean() > 0.3
    np.testing.assert_array_equal(fast, slow)
    np.testing.assert_array_equal(fast_observed, slow_observed)
