import hashlib

import numpy as np
import pytest
import yaml
from rosbags.highlevel import AnyReader

from shelfscan import geometry
from shelfscan.compartment import load_compartments
from shelfscan.io import tum
from shelfscan.io.bag import typestore_for
from shelfscan.sim.datasets import DATASETS, recording_name, scene_from_yaml, simulate_recording
from shelfscan.sim.scene import ARRANGEMENTS, SceneParams, analytic_projection, build_scene
from shelfscan.sim.sensor import DepthNoiseParams, SensorParams, apply_depth_noise, render_depth

SMOKE = DATASETS["smoke"]


def test_thesis_dataset_has_the_28_recordings():
    names = {recording_name(*r) for r in DATASETS["thesis"].recordings}
    assert len(names) == 28
    assert "realistic_left_4-stacks" in names and "ideal_right_empty" in names


@pytest.mark.parametrize("arrangement, boxes", list(zip(ARRANGEMENTS, [0, 1, 2, 2, 4, 4, 8])))
def test_arrangements_have_their_boxes_inside_the_compartment(arrangement, boxes):
    p = SceneParams()
    scene = build_scene(arrangement, p, np.random.default_rng(0))
    assert len(scene.boxes) == boxes
    for box in scene.boxes:
        assert -p.width_m / 2 <= box.lo[0] < box.hi[0] <= p.width_m / 2
        assert -p.depth_m / 2 <= box.lo[1] < box.hi[1] <= p.depth_m / 2
        assert box.hi[2] <= p.height_m / 2


def test_analytic_projection_of_empty_compartment():
    p = SceneParams()
    scene = build_scene("empty", p, np.random.default_rng(0))
    D = analytic_projection(scene, 0.004)
    assert D.shape == (351, 91)
    interior = D[2:-2, 2:-2]
    # the back panel's face at y = -0.25 lies in voxel j_min: distance v * (j_max - j_min)
    np.testing.assert_allclose(interior, 0.004 * (62 - (-63)), atol=1e-6)
    assert (D[:, 0] == 0).all() and (D[-1, :] == 0).all()  # floor board and pillar reach the front


@pytest.mark.parametrize("fmt", ["ros1", "ros2", "ros2-sqlite3"])
def test_recording_roundtrips_through_anyreader(tmp_path, fmt):
    yaml_path = simulate_recording(tmp_path, SMOKE, "realistic", "left", "1-box", fmt=fmt)
    meta = yaml.safe_load(yaml_path.read_text())
    bag = tmp_path / meta["bag"]
    with AnyReader([bag], default_typestore=typestore_for(ros1=fmt == "ros1")) as reader:
        topics = {c.topic: c for c in reader.connections}
        assert set(topics) == {"/image_rect", "/camera_info", "/tf", "/tf_static"}
        assert topics["/image_rect"].msgcount == topics["/camera_info"].msgcount == meta["images"]
        stamps = []
        for conn, _, raw in reader.messages([topics["/image_rect"]]):
            msg = reader.deserialize(raw, conn.msgtype)
            stamps.append(msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec)
            assert (msg.encoding, msg.width, msg.height) == ("16UC1", 160, 120)
            assert msg.header.frame_id == "camera_depth_optical_frame"
    gt_stamps, gt_poses = tum.read_tum(tmp_path / meta["ground_truth"])
    np.testing.assert_array_equal(gt_stamps, stamps)
    assert load_compartments(yaml_path)[0].frame_id == "shelf_1_c2"
    assert scene_from_yaml(meta).boxes[0].lo == tuple(meta["scene"]["cuboids"][5]["min"])


def test_recordings_are_deterministic_for_a_seed(tmp_path):
    digests = []
    for n, seed in enumerate((7, 7, 8)):
        path = simulate_recording(tmp_path / str(n), SMOKE, "realistic", "right", "2-stacks", seed=seed)
        digests.append(hashlib.sha256(path.with_suffix(".bag").read_bytes()).hexdigest())
    assert digests[0] == digests[1] != digests[2]


@pytest.mark.parametrize("fmt", ["ros1", "ros2"])
def test_simulating_again_replaces_the_recording(tmp_path, fmt):
    first = simulate_recording(tmp_path, SMOKE, "realistic", "left", "1-box", fmt=fmt, seed=1)
    again = simulate_recording(tmp_path, SMOKE, "realistic", "left", "1-box", fmt=fmt, seed=2)
    assert first == again
    meta = yaml.safe_load(again.read_text())
    with AnyReader([tmp_path / meta["bag"]], default_typestore=typestore_for(ros1=fmt == "ros1")) as reader:
        assert sum(c.msgcount for c in reader.connections if c.topic == "/image_rect") == meta["images"]
    assert meta["seed"] == 2 and not list(tmp_path.glob("*.partial"))


def test_scan_runs_from_pillar_centre_to_pillar_centre(smoke_dir):
    meta = yaml.safe_load((smoke_dir / "ideal_left_2-boxes.yaml").read_text())
    _, poses = tum.read_tum(smoke_dir / meta["ground_truth"])
    centre = 0.70 + 0.025
    np.testing.assert_allclose(poses[0, 0, 3], -centre, atol=1e-9)
    assert poses[-1, 0, 3] == pytest.approx(centre, abs=0.3 / 10)  # last frame within one frame's travel
    # the optical axis looks into the shelf (-y of the compartment) and down
    z_axis = poses[0, :3, 2]
    assert z_axis[1] < -0.9 and z_axis[2] < -0.2
    # ideal and realistic scans of one arrangement share the scene (thesis §3.4 ground truth)
    other = yaml.safe_load((smoke_dir / "realistic_left_2-boxes.yaml").read_text())
    assert other["scene"]["cuboids"] == meta["scene"]["cuboids"]


def test_realistic_depth_noise_grows_with_distance():
    cam = SensorParams(width=64, height=48, fx=52.5, fy=52.5).camera
    rng = np.random.default_rng(0)
    lo, hi = np.array([[-5.0, -5, -0.1]]), np.array([[5.0, 5, 0.0]])  # a floor, seen from straight above
    look_down = np.diag([1.0, -1, -1])  # optical z along -z
    spread = []
    for distance in (0.6, 1.5):
        depth, cos_inc = render_depth(cam, geometry.transform(look_down, (0, 0, distance)), lo, hi, 4.0)
        np.testing.assert_allclose(depth[24, 32], distance, atol=1e-3)
        noisy = apply_depth_noise(depth, cos_inc, DepthNoiseParams(), rng)
        assert np.isnan(noisy).mean() < 0.02
        spread.append(np.nanstd(noisy - depth))
    assert spread[1] > 2 * spread[0] > 0
