"""Property-based tests (hypothesis) of the tf buffer and the compartments and grid parsers."""

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from shelfscan import geometry
from shelfscan.compartment import parse_compartments
from shelfscan.errors import ConfigError, InputError, LookupFailed
from shelfscan.sweep.grid import expand
from shelfscan.tf import TfBuffer
from shelfscan.tf.buffer import BadTransform

S = 1_000_000_000
finite = st.floats(-100.0, 100.0, allow_nan=False)
anything = st.floats(allow_nan=True, allow_infinity=True)
unit_quaternion = st.tuples(*[st.floats(-1, 1, allow_nan=False)] * 4).filter(lambda q: 0.1 < np.linalg.norm(q))
SETTINGS = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])


@SETTINGS
@given(
    t0=st.tuples(finite, finite, finite),
    t1=st.tuples(finite, finite, finite),
    q0=unit_quaternion,
    q1=unit_quaternion,
    alpha=st.floats(0.0, 1.0),
)
def test_interpolation_lies_between_the_samples(t0, t1, q0, q1, alpha):
    tf = TfBuffer(max_gap_ns=10 * S)
    tf.set_transform_quat("a", "b", 0, t0, q0, static=False)
    tf.set_transform_quat("a", "b", S, t1, q1, static=False)
    T = tf.lookup("a", "b", int(alpha * S))
    np.testing.assert_allclose(T[:3, 3], (1 - alpha) * np.array(t0) + alpha * np.array(t1), atol=1e-6)
    np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-9)  # a rotation
    # the rotation turns no more than the samples' relative angle from either end
    R0, R1 = Rotation.from_quat(q0), Rotation.from_quat(q1)
    total = (R0.inv() * R1).magnitude()
    R = Rotation.from_matrix(T[:3, :3])
    assert (R0.inv() * R).magnitude() <= total + 1e-6 and (R1.inv() * R).magnitude() <= total + 1e-6


@SETTINGS
@given(
    links=st.lists(st.tuples(st.tuples(finite, finite, finite), unit_quaternion), min_size=1, max_size=5),
    stamp=st.integers(0, 10 * S),
)
def test_a_chain_is_the_product_of_its_links_and_inverts(links, stamp):
    tf = TfBuffer()
    product = np.eye(4)
    for n, (t, q) in enumerate(links):
        tf.set_transform_quat(f"f{n}", f"f{n + 1}", 0, t, q, static=True)
        product = product @ geometry.from_quat(t, q)
    top, bottom = "f0", f"f{len(links)}"
    np.testing.assert_allclose(tf.lookup(top, bottom, stamp), product, atol=1e-6)
    np.testing.assert_allclose(tf.lookup(bottom, top, stamp), geometry.inverse(product), atol=1e-6)


@SETTINGS
@given(t=st.tuples(anything, anything, anything), q=st.tuples(anything, anything, anything, anything))
def test_any_values_are_held_as_a_finite_pose_or_refused(t, q):
    tf = TfBuffer()
    try:
        tf.set_transform_quat("a", "b", 0, t, q, static=True)
    except BadTransform as err:
        assert "tf a -> b" in str(err)
        with pytest.raises(LookupFailed):
            tf.lookup("a", "b", 0)
        return
    T = tf.lookup("a", "b", 0)
    assert np.isfinite(T).all()
    np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-9)


sizes = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.integers(-5, 5),
    st.text(max_size=6),
    st.none(),
    st.lists(st.floats(), max_size=2),
)


@SETTINGS
@given(frame_id=st.one_of(st.text(max_size=8), st.integers(), st.none()), size=st.lists(sizes, min_size=0, max_size=4))
def test_the_compartments_parser_accepts_or_names_the_field(frame_id, size):
    data = {"compartments": [{"frame_id": frame_id, "size": size}]}
    try:
        (c,) = parse_compartments(data, "c.yaml")
    except InputError as err:
        assert str(err).startswith("c.yaml: compartments[0]")
        return
    assert isinstance(c.frame_id, str) and c.frame_id
    assert all(math.isfinite(v) and v > 0 for v in (c.width_m, c.depth_m, c.height_m))


axis_values = st.one_of(
    st.floats(allow_nan=True),
    st.integers(-3, 10),
    st.text(max_size=4),
    st.none(),
    st.lists(st.one_of(st.floats(allow_nan=True), st.integers(-3, 10), st.text(max_size=3)), max_size=3),
)


@SETTINGS
@given(downsample=axis_values, voxel=axis_values)
def test_the_grid_parser_expands_or_names_the_axis(downsample, voxel):
    grid = {"downsample": downsample, "approaches": {"assisted": {"voxel_size_m": voxel}}}
    try:
        runs = expand(grid, ["r"])
    except ConfigError as err:
        assert str(err).startswith("grid: ") or "voxel_size_m" in str(err) or "downsample" in str(err), str(err)
        return
    assert len(runs) == len(downsample) * len(voxel)
    assert all(run.downsample >= 1 and 0 < run.make_params().voxel_size_m <= 1 for run in runs)
