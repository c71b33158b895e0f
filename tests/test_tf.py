import numpy as np
import pytest
from scipy.spatial.transform import Rotation, Slerp

from shelfscan import geometry
from shelfscan.errors import LookupFailed
from shelfscan.tf import TfBuffer
from shelfscan.tf.buffer import BadTransform

S = 1_000_000_000


def _random_T(rng):
    return geometry.transform(Rotation.random(random_state=rng.integers(1 << 30)).as_matrix(), rng.normal(size=3))


def test_lookup_through_common_ancestor():
    rng = np.random.default_rng(1)
    T_map_odom, T_odom_base, T_base_cam, T_map_shelf, T_shelf_comp = (_random_T(rng) for _ in range(5))
    tf = TfBuffer(max_gap_ns=3 * S)
    tf.set_transform("map", "shelf", 0, T_map_shelf, static=True)
    tf.set_transform("/shelf", "comp", 0, T_shelf_comp, static=True)  # leading slash is ignored, as in tf2
    tf.set_transform("base", "cam", 0, T_base_cam, static=True)
    for t in (0, 2 * S):
        tf.set_transform("map", "odom", t, T_map_odom, static=False)
        tf.set_transform("odom", "base", t, T_odom_base, static=False)
    expected = geometry.inverse(T_map_shelf @ T_shelf_comp) @ T_map_odom @ T_odom_base @ T_base_cam
    np.testing.assert_allclose(tf.lookup("comp", "cam", S), expected, atol=1e-12)
    np.testing.assert_allclose(tf.lookup("cam", "comp", S), geometry.inverse(expected), atol=1e-12)
    np.testing.assert_allclose(tf.lookup("cam", "cam", S), np.eye(4), atol=1e-12)


def test_interpolation_is_linear_and_slerp():
    rng = np.random.default_rng(2)
    T0, T1 = _random_T(rng), _random_T(rng)
    tf = TfBuffer(max_gap_ns=10 * S)
    tf.set_transform("a", "b", 3 * S, T1, static=False)  # arrives out of order
    tf.set_transform("a", "b", 1 * S, T0, static=False)
    got = tf.lookup("a", "b", int(1.25 * S))
    slerp = Slerp([0, 1], Rotation.from_matrix([T0[:3, :3], T1[:3, :3]]))
    np.testing.assert_allclose(got[:3, :3], slerp([0.125]).as_matrix()[0], atol=1e-9)
    np.testing.assert_allclose(got[:3, 3], 0.875 * T0[:3, 3] + 0.125 * T1[:3, 3], atol=1e-12)
    np.testing.assert_allclose(tf.lookup("a", "b", 3 * S), T1, atol=1e-12)  # exact sample, end of buffer


@pytest.mark.parametrize(
    "stamp, reason", [(0, "tf_before_buffer"), (5 * S, "tf_after_buffer"), (int(2.5 * S), "tf_gap")]
)
def test_lookup_refuses_to_guess(stamp, reason):
    tf = TfBuffer(max_gap_ns=S // 2)
    for t in (1 * S, 1.2 * S, 2 * S, 2.2 * S, 3 * S):  # 0.8 s holes after 1.2 s and 2.2 s: wider than 0.5 s
        tf.set_transform("a", "b", int(t), np.eye(4), static=False)
    with pytest.raises(LookupFailed) as info:
        tf.lookup("a", "b", stamp)
    assert info.value.reason == reason


def test_unknown_and_disconnected_frames():
    tf = TfBuffer()
    tf.set_transform("a", "b", 0, np.eye(4), static=True)
    tf.set_transform("c", "d", 0, np.eye(4), static=True)
    with pytest.raises(LookupFailed) as info:
        tf.lookup("a", "zz", 0)
    assert info.value.reason == "tf_unknown_frame"
    with pytest.raises(LookupFailed) as info:
        tf.lookup("b", "d", 0)
    assert info.value.reason == "tf_disconnected"


def test_static_links_hold_at_any_time_and_clear_empties():
    tf = TfBuffer()
    T = geometry.from_euler((1, 2, 3), yaw=0.4)
    tf.set_transform("a", "b", 5 * S, T, static=True)
    tf.set_transform("b", "c", 5 * S, T, static=False)
    np.testing.assert_allclose(tf.lookup("a", "b", 0), T)
    np.testing.assert_allclose(tf.lookup("a", "b", 10**6 * S), T)
    tf.clear(keep_static=True)  # a time jump: dynamic history goes, the static tree stays
    np.testing.assert_allclose(tf.lookup("a", "b", 0), T)
    with pytest.raises(LookupFailed):
        tf.lookup("a", "c", 5 * S)
    tf.clear()
    with pytest.raises(LookupFailed):
        tf.lookup("a", "b", 0)


def test_cache_keeps_only_recent_history():
    tf = TfBuffer(cache_ns=2 * S)
    for n in range(1000):  # 100 s at 10 Hz
        tf.set_transform("a", "b", n * S // 10, geometry.transform(None, (n, 0, 0)), static=False)
    np.testing.assert_allclose(tf.lookup("a", "b", int(99.85 * S))[0, 3], 998.5)
    with pytest.raises(LookupFailed) as info:
        tf.lookup("a", "b", 50 * S)
    assert info.value.reason == "tf_before_buffer"


def test_quaternion_samples_match_matrix_samples():
    """tf messages carry quaternions: set_transform_quat keeps them as they come (normalised; either
    sign of a quaternion is the same rotation) and looks up as set_transform of the matrix does."""
    rng = np.random.default_rng(7)
    T0, T1, T_static = _random_T(rng), _random_T(rng), _random_T(rng)
    by_matrix, by_quat = TfBuffer(max_gap_ns=10 * S), TfBuffer(max_gap_ns=10 * S)
    for stamp, T, sign in ((0, T0, 1.0), (2 * S, T1, -1.0)):
        by_matrix.set_transform("a", "b", stamp, T, static=False)
        t, q = geometry.to_quat(T)
        by_quat.set_transform_quat("a", "b", stamp, t, sign * 3.0 * q, static=False)
    by_matrix.set_transform("b", "c", 0, T_static, static=True)
    by_quat.set_transform_quat("b", "c", 0, *geometry.to_quat(T_static), static=True)
    for stamp in (0, S // 3, S, 2 * S):
        np.testing.assert_allclose(by_quat.lookup("a", "c", stamp), by_matrix.lookup("a", "c", stamp), atol=1e-12)

    # what the buffer refuses, it never holds: a lookup through it fails as if it never came
    nan, inf = float("nan"), float("inf")
    for t, q, what in [
        ((0, 0, 0), (0, 0, 0, 0), "quaternion"),
        ((0, 0, 0), (nan, 0, 0, 1), "quaternion"),
        ((0, 0, 0), (inf, 0, 0, 1), "quaternion"),
        ((nan, 0, 0), (0, 0, 0, 1), "translation"),
        ((0, -inf, 0), (0, 0, 0, 1), "translation"),
        ((1e7, 0, 0), (0, 0, 0, 1), "translation"),
    ]:
        with pytest.raises(BadTransform, match=f"tf a -> d at 0.000 s: {what}"):
            by_quat.set_transform_quat("a", "d", 0, t, q, static=False)
    assert "d" not in by_quat.frames
