"""The Fused approach end to end on small simulated scans."""

import json

import numpy as np
import yaml

from shelfscan.compartment import Compartment, load_compartments
from shelfscan.config import FusedParams, KinfuParams
from shelfscan.evaluation import metrics
from shelfscan.replay import replay
from shelfscan.sim.datasets import DATASETS, simulate_recording

from conftest import run_cli


def _travel_ratio(tmp_path, approach, params, arrangement="empty"):
    y = simulate_recording(tmp_path, DATASETS["smoke"], "realistic", "left", arrangement)
    result = replay(tmp_path / f"{y.stem}.bag", load_compartments(y), approach, params)
    state = result.aggregator.states["shelf_1_c2"]
    _, poses = state.trajectory()
    return metrics.travel_length(poses) / yaml.safe_load(y.read_text())["true_travel_m"], state


def test_empty_compartment_keeps_its_length(tmp_path):
    fused, state = _travel_ratio(tmp_path / "f", "fused", FusedParams(voxel_size_m=0.01))
    kinfu, _ = _travel_ratio(tmp_path / "k", "kinfu", KinfuParams(voxel_size_m=0.01))
    assert kinfu < 0.9  # KinectFusion compresses the empty compartment ...
    assert abs(fused - 1) < 0.01  # ... Fused keeps the odometry's length along the shelf
    assert state.frames_integrated == 49 and not state.skipped


def test_diagnostics_say_what_depth_constrained(tmp_path):
    _, state = _travel_ratio(tmp_path, "fused", FusedParams(voxel_size_m=0.01), arrangement="2-boxes")
    frames = [d for d in state.diagnostics if "constrained" in d]
    assert len(frames) == 48  # every frame after the first
    for d in frames:
        assert len(d["eigenvalues"]) == 6 and set(d["constrained"]) <= {0, 1}
        assert d["prior_correction_mm"] >= 0 and d["prior_correction_deg"] >= 0
    # the depth pins the pose across the shelf and vertically in every frame
    assert all(d["constrained"][4] and d["constrained"][5] for d in frames)


def test_fused_needs_tf_for_every_frame(smoke_dir, tmp_path):
    name = "ideal_left_2-boxes"
    proc = run_cli(
        "reconstruct",
        smoke_dir / f"{name}.bag",
        "--compartments",
        smoke_dir / f"{name}.yaml",
        "--approach",
        "fused",
        "--voxel-size",
        "0.01",
        "--set",
        "huber_delta_m=0.005",
        "--out",
        tmp_path,
        check_rc=0,
    )
    assert "shelf_1_c2" in proc.stdout
    summary = json.loads((tmp_path / "shelf_1_c2" / "summary.json").read_text())
    assert summary["approach"] == "fused" and summary["parameters"]["huber_delta_m"] == 0.005
    assert summary["frames"]["integrated"] == 49
    D = np.load(tmp_path / "shelf_1_c2" / "projection.npy")
    assert D.shape == (141, 37)


def test_anchor_is_the_least_squares_fit_of_tracked_to_tf_poses():
    from scipy.spatial.transform import Rotation

    from shelfscan import geometry
    from shelfscan.recon.anchor import TfAnchor

    rng = np.random.default_rng(3)
    trend = FusedParams().reanchor_max_trend_m
    anchor = TfAnchor()
    assert np.array_equal(anchor.T_C_M(trend), np.eye(4))
    T_C_M_true = geometry.transform(Rotation.from_rotvec([0.002, -0.001, 0.003]).as_matrix(), [0.004, -0.003, 0.001])
    hints, tracked = [], []
    for n in range(60):  # a scan along x, tf off by a few mm of zero-mean noise per frame
        T_M = geometry.transform(
            Rotation.from_rotvec(rng.normal(0, 0.01, 3)).as_matrix(), [-0.7 + 0.02 * n, 0.45, 0.15]
        )
        noise = geometry.transform(Rotation.from_rotvec(rng.normal(0, 0.0005, 3)).as_matrix(), rng.normal(0, 0.0025, 3))
        hints.append(noise @ T_C_M_true @ T_M)
        tracked.append(T_M)
        anchor.add(int(n * 33e6), hints[-1], T_M)
    T = anchor.T_C_M(trend)
    # the same estimator written out: scipy's rotation mean, then the mean translation residual
    R = Rotation.from_matrix(np.array([h[:3, :3] @ t[:3, :3].T for h, t in zip(hints, tracked)])).mean().as_matrix()
    t = np.mean([h[:3, 3] - R @ w[:3, 3] for h, w in zip(hints, tracked)], axis=0)
    np.testing.assert_allclose(T[:3, :3], R, atol=1e-12)
    np.testing.assert_allclose(T[:3, 3], t, atol=1e-12)
    # and it recovers the true offset to about the noise / sqrt(frames)
    assert np.linalg.norm(T[:3, 3] - T_C_M_true[:3, 3]) < 3 * 0.0025 * np.sqrt(3 / 60)
    # a tf drifting up at 2 cm/s (4 cm over the 2 s): z keeps the first frame's offset, x and y still average
    drifting = TfAnchor()
    for n, (h, w) in enumerate(zip(hints, tracked)):
        up = geometry.transform(None, [0.0, 0.0, 0.02 * n * 0.033])
        drifting.add(int(n * 33e6), up @ h, w)
    D = drifting.T_C_M(trend)
    np.testing.assert_allclose(D[:2, 3], T[:2, 3], atol=1e-3)  # the drift's lever arm through R only
    assert abs(D[2, 3] - T_C_M_true[2, 3]) < 3 * 2 * 0.0025 / np.sqrt(60)  # the trend line's intercept
    assert abs(T[2, 3] - T_C_M_true[2, 3]) < 3 * 0.0025 / np.sqrt(60)  # (the undrifted anchor, for scale)
    one = TfAnchor()  # a single frame: no fit yet
    one.add(0, hints[0], tracked[0])
    assert np.array_equal(one.T_C_M(trend), np.eye(4))
    # re-anchoring off: the model frame stays where the first tf pose put it
    from shelfscan.recon.approaches.fused import FusedModel

    off = FusedModel(
        Compartment("c", 0.4, 0.3, 0.2), FusedParams(voxel_size_m=0.02, reanchor=False, structure_anchor=False)
    )
    off.anchor.add(0, hints[0], tracked[0])
    off.anchor.add(33_000_000, hints[1], tracked[1])
    assert np.array_equal(off.T_C_M(), np.eye(4))


def test_reanchoring_moves_trajectory_projection_and_cloud_together(tmp_path):
    """Written outputs all use the anchor: trajectory, projection and cloud agree with each other."""
    _, state = _travel_ratio(tmp_path, "fused", FusedParams(voxel_size_m=0.01), arrangement="2-boxes")
    model = state.model
    T = model.T_C_M()
    assert not np.allclose(T, np.eye(4))  # realistic tf: the anchor moved
    _, poses = state.trajectory()
    np.testing.assert_allclose(poses[-1], T @ model.core.T_M_S, atol=1e-12)
    points, _, _ = model.cloud()
    raw, _ = model.core.volume.surface_points()
    np.testing.assert_allclose(points, raw @ T[:3, :3].T + T[:3, 3], atol=1e-9)


def _face_points(compartment, offset, rng, n=400):
    """Points on the compartment's faces moved by `offset` (a model placed that far off), normals facing
    in, plus distractors: box faces inside the compartment and a face just outside the window."""
    from shelfscan.recon.anchor import compartment_faces

    points, normals = [], []
    w, d, h = compartment.half_extents_m
    for axis, coord, sign in compartment_faces(compartment):
        p = rng.uniform([-w, -d, -h], [w, d, h], (n, 3))
        p[:, axis] = coord
        nrm = np.zeros((n, 3))
        nrm[:, axis] = sign
        points.append(p + offset + rng.normal(0, 0.0005, (n, 3)))
        normals.append(nrm)
    box = rng.uniform([-0.3, -0.1, -h], [0.3, 0.1, 0.0], (n, 3))  # box fronts: +y normals, far from the back
    box[:, 1] = 0.1
    points.append(box)
    normals.append(np.tile([0.0, 1.0, 0.0], (n, 1)))
    side = rng.uniform([-w, -d, -h], [w, d, h], (n, 3))  # a box side 3 cm in from a pillar: outside the window
    side[:, 0] = -w + 0.03
    points.append(side)
    normals.append(np.tile([1.0, 0.0, 0.0], (n, 1)))
    return np.concatenate(points), np.concatenate(normals)


def test_structure_offset_puts_the_model_faces_on_the_compartment():
    from shelfscan.recon.anchor import structure_offset

    compartment = Compartment("shelf_1_c2", 1.4, 0.5, 0.36)  # the thesis compartment
    rng = np.random.default_rng(0)
    offset = np.array([0.004, -0.003, 0.002])
    points, normals = _face_points(compartment, offset, rng)
    found, counts = structure_offset(points, normals, compartment, 0.015, 200)
    np.testing.assert_allclose(found, -offset, atol=2e-4)
    assert min(counts) >= 400
    # an axis with too few votes (no pillar in view) keeps the tf anchor's value
    no_pillars = np.abs(normals[:, 0]) < 0.5
    found, counts = structure_offset(points[no_pillars], normals[no_pillars], compartment, 0.015, 200)
    assert found[0] == 0.0 and counts[0] == 0
    np.testing.assert_allclose(found[1:], -offset[1:], atol=2e-4)
    # the two pillars seen 4 mm apart (by different stretches of a scan along x), one by three times
    # the points: along the travel axis the faces count alike, across it all votes do
    left = normals[:, 0] > 0.5
    right = np.concatenate([points[normals[:, 0] < -0.5] + [0.004, 0, 0]] * 3)
    skewed = (
        np.concatenate([points[left], right]),
        np.concatenate([normals[left], np.tile([-1.0, 0, 0], (len(right), 1))]),
    )
    found, _ = structure_offset(*skewed, compartment, 0.015, 200, travel_axis=0)
    assert abs(found[0] - (-offset[0] - 0.002)) < 2e-4
    found, _ = structure_offset(*skewed, compartment, 0.015, 200, travel_axis=2)
    assert abs(found[0] - (-offset[0] - 0.004)) < 5e-4  # within the majority face's noise
    # nothing seen: no correction
    found, counts = structure_offset(np.zeros((0, 3)), np.zeros((0, 3)), compartment, 0.015, 200)
    assert not found.any() and counts == [0, 0, 0]


def test_structure_anchor_moves_every_output_and_is_reported(tmp_path):
    """With the structure anchor the trajectory, projection and cloud still agree, and summary.json
    says how far the compartment's faces moved the model."""
    y = simulate_recording(tmp_path, DATASETS["smoke"], "realistic", "left", "2-boxes")
    runs = {}
    for on in (False, True):
        out = tmp_path / f"out-{on}"
        assert (
            run_cli(
                "reconstruct",
                str(tmp_path / f"{y.stem}.bag"),
                "--compartments",
                str(y),
                "--approach",
                "fused",
                "--voxel-size",
                "0.01",
                "--set",
                f"structure_anchor={str(on).lower()}",
                "--out",
                str(out),
            ).returncode
            == 0
        )
        runs[on] = json.loads((out / "shelf_1_c2" / "summary.json").read_text())["model"]["anchor"]
    assert "structure_offset_m" not in runs[False]
    offset = np.array(runs[True]["structure_offset_m"])
    assert 0 < np.abs(offset).max() < 0.01 and min(runs[True]["structure_points"]) >= 200
    T_off, T_on = np.array(runs[False]["T_C_M"]), np.array(runs[True]["T_C_M"])
    np.testing.assert_allclose(T_on[:3, 3], T_off[:3, 3] + offset, atol=1e-12)


def test_structure_prior_fills_only_unobserved_wall_cells(tmp_path):
    """A cell the scan never observed shows the empty compartment: distance 0 in the outermost rows
    and columns (boards and pillars), the back panel elsewhere; observed cells keep what was seen."""
    import dataclasses

    from shelfscan.recon.approaches.fused import FusedModel

    compartment = Compartment("shelf_1_c2", 1.4, 0.5, 0.36)
    blank = FusedModel(compartment, FusedParams(voxel_size_m=0.01))  # nothing integrated: nothing observed
    D = blank.projection()
    ring = np.zeros(D.shape, bool)
    ring[[0, -1], :] = ring[:, [0, -1]] = True
    assert (D[ring] == 0).all() and (D[~ring] == D.max()).all() and D.max() > 0.5
    blank.params = dataclasses.replace(blank.params, structure_prior=False)
    assert (blank.projection() == D.max()).all()  # without the prior: the fall-through everywhere

    _, state = _travel_ratio(tmp_path, "fused", FusedParams(voxel_size_m=0.01), arrangement="2-boxes")
    model = state.model
    with_prior = model.projection()
    model.params = dataclasses.replace(model.params, structure_prior=False)
    without = model.projection()
    changed = with_prior != without
    assert not (changed & ~ring).any() and (with_prior[changed] == 0).all()


def test_structure_anchor_weighs_each_axis_by_what_the_depth_constrained(tmp_path):
    """In an empty compartment the depth cannot see motion along the shelf between the pillars: that
    axis is degenerate there, and the faces' offset along it gets the constrained share of weight;
    across the shelf and vertically the depth constrains every frame and the faces decide."""
    import dataclasses

    shares = {}
    for arrangement in ("empty", "4-boxes"):
        _, state = _travel_ratio(tmp_path / arrangement, "fused", FusedParams(voxel_size_m=0.01), arrangement)
        anchor = state.model.anchor
        per_frame = np.array([d["degenerate_xyz"] for d in state.diagnostics if "degenerate_xyz" in d])
        assert len(per_frame) == 48 and ((per_frame >= 0) & (per_frame <= 1 + 1e-9)).all()
        np.testing.assert_allclose(anchor.degenerate_share, per_frame.mean(axis=0), atol=1e-3)
        shares[arrangement] = anchor.degenerate_share
        info = state.model.summary()["anchor"]
        np.testing.assert_allclose(info["structure_weight"], 1 - anchor.degenerate_share)
        # the reported offset is the weighted one: unweighted, it is the faces' offset alone
        state.model.params = dataclasses.replace(state.model.params, structure_weight_by_constraint=False)
        raw = state.model.summary()["anchor"]
        np.testing.assert_allclose(
            info["structure_offset_m"], np.array(raw["structure_offset_m"]) * info["structure_weight"], atol=1e-12
        )
    # the smoke compartment is narrow: its pillars leave x to tf in a quarter of the frames
    assert shares["empty"][0] > 0.1 and shares["4-boxes"][0] < 0.05
    assert (shares["empty"][1:] < 0.05).all()


def test_plane_motion_prior_pulls_turns_and_cross_shelf_motion_towards_none(tmp_path):
    """The optional motion model (the sensor moves in the shelf's vertical plane): fused with the tf
    prior, a turn and a motion across the shelf (y) that tf reports shrink by the information
    share of the model; along the shelf (x) and vertically (z) tf's motion stays."""
    from scipy.spatial.transform import Rotation

    from shelfscan import geometry
    from shelfscan.recon.tracking.prior import prior_information, with_plane_motion

    params = FusedParams(voxel_size_m=0.01, plane_motion_prior=True)
    T_before = geometry.transform(None, (0.1, 0.7, 0.15))
    step = geometry.transform(Rotation.from_euler("z", 0.2, degrees=True).as_matrix(), (0.01, 0.002, 0.001))
    T_prior = T_before @ step
    dt = 1 / 30
    info_tf = prior_information(0.01, dt, params)
    T, info = with_plane_motion(T_prior, info_tf, dt, T_before, params)
    share_r = (info[0, 0] - info_tf[0, 0]) / info[0, 0]
    share_y = (info[4, 4] - info_tf[4, 4]) / info[4, 4]
    assert 0 < share_r < 1 and 0 < share_y < 1
    turn = Rotation.from_matrix(T[:3, :3] @ T_before[:3, :3].T).as_rotvec()
    turn_tf = Rotation.from_matrix(T_prior[:3, :3] @ T_before[:3, :3].T).as_rotvec()
    np.testing.assert_allclose(turn, (1 - share_r) * turn_tf, atol=1e-9)
    np.testing.assert_allclose(T[1, 3] - 0.7, (1 - share_y) * (T_prior[1, 3] - 0.7), atol=1e-12)
    np.testing.assert_allclose(T[[0, 2], 3], T_prior[[0, 2], 3], atol=1e-12)
    np.testing.assert_allclose(info[[3, 5], [3, 5]], info_tf[[3, 5], [3, 5]])
    # and a scan runs with it
    fused, state = _travel_ratio(tmp_path, "fused", params)
    assert abs(fused - 1) < 0.01 and state.frames_integrated == 49
