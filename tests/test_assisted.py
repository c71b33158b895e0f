"""End to end: simulated and foreign recordings -> Assisted projection, against the analytic truth."""

import json

import numpy as np
import pytest
import yaml
from rosbags.rosbag1 import Writer

from shelfscan import geometry
from shelfscan.compartment import Compartment, load_compartments
from shelfscan.config import AssistedParams, ReplayOptions, Topics, UpdateRule
from shelfscan.evaluation import metrics
from shelfscan.evaluation.evaluate import evaluate_run
from shelfscan.io import tum
from shelfscan.io.bag import typestore_for
from shelfscan.replay import replay
from shelfscan.run import write_outputs
from shelfscan.sim.datasets import DATASETS, simulate_recording
from shelfscan.sim.scene import SceneParams, analytic_projection, build_scene, edge_mask
from shelfscan.sim.sensor import render_depth

# "Within one voxel on >= 99.5 % of cells" excludes, by rule, the cells within one voxel of a
# solid's x/z edge or of the grid border (scene.edge_mask): there a sub-millimetre change flips the
# true answer between neighbouring voxels (z_end = 0.18 m is a multiple of every thesis voxel size).
WITHIN_VOXEL_SHARE = 0.995


def _run(bag, yaml_path, out, **params):
    options = ReplayOptions(downsample=params.pop("downsample", 1))
    params.setdefault("update", UpdateRule.BINARY)  # the thesis's Alg. 1, which its numbers describe
    result = replay(bag, load_compartments(yaml_path), "assisted", AssistedParams(**params), options)
    write_outputs(result, out, options)
    return result, evaluate_run(out, yaml_path)["shelf_1_c2"]


@pytest.mark.parametrize("voxel", [0.004, 0.002])
def test_ideal_projection_matches_analytic_truth(thesis_pair, tmp_path, voxel):
    name = "ideal_left_4-stacks"
    _, m = _run(thesis_pair / f"{name}.bag", thesis_pair / f"{name}.yaml", tmp_path, voxel_size_m=voxel)
    assert m["frames_integrated"] == 146
    assert m["within_voxel_analytic_interior"] >= WITHIN_VOXEL_SHARE
    assert m["ate_true_m"] < 1e-4
    assert m["travel_estimated_m"] == pytest.approx(m["travel_true_m"], abs=1e-4)


def test_downsampled_travel_is_measured_over_the_same_frames(thesis_pair, tmp_path):
    """Every 8th image ends the run up to 7 images before the recording does: the true travel it is
    scored against is the truth's over the frames the run integrated, not the recording's."""
    name = "ideal_left_4-stacks"
    _, m = _run(thesis_pair / f"{name}.bag", thesis_pair / f"{name}.yaml", tmp_path, voxel_size_m=0.004, downsample=8)
    assert m["frames_integrated"] == 19
    assert m["travel_estimated_m"] == pytest.approx(m["travel_true_m"], abs=1e-4)
    whole_recording = yaml.safe_load((thesis_pair / f"{name}.yaml").read_text())["true_travel_m"]
    assert m["travel_true_m"] < whole_recording - 0.005  # the last image kept is the 145th of 146


def test_realistic_errors_are_visibly_larger(thesis_pair, tmp_path):
    scores = {}
    for mode in ("ideal", "realistic"):
        name = f"{mode}_left_4-stacks"
        _, scores[mode] = _run(thesis_pair / f"{name}.bag", thesis_pair / f"{name}.yaml", tmp_path / mode)
    ideal, real = scores["ideal"], scores["realistic"]
    # calibrated to the thesis's Table 4.1 (Assisted on the robot: 2-10 mm)
    assert 0.002 <= real["ate_thesis_m"] <= 0.010
    assert real["ate_true_m"] > 10 * max(ideal["ate_true_m"], 1e-4)
    assert real["mismatch_analytic"] > 5 * ideal["mismatch_analytic"]
    assert real["within_voxel_analytic_interior"] < ideal["within_voxel_analytic_interior"] - 0.1


def test_hit_counting_beats_f1_on_noisy_data(thesis_pair, tmp_path):
    name = "realistic_left_4-stacks"
    bag, meta = thesis_pair / f"{name}.bag", thesis_pair / f"{name}.yaml"
    _, binary = _run(bag, meta, tmp_path / "b")
    _, hits = _run(bag, meta, tmp_path / "h", update=UpdateRule.HITS, min_hits=3)
    assert hits["mismatch_analytic"] < binary["mismatch_analytic"] / 3


@pytest.mark.parametrize("fmt", ["ros2", "ros2-sqlite3"])
def test_ros2_bags_give_the_same_projection(tmp_path, fmt):
    spec = DATASETS["smoke"]
    results = {}
    for f in ("ros1", fmt):
        yaml_path = simulate_recording(tmp_path / f, spec, "realistic", "right", "2-boxes", fmt=f)
        bag = tmp_path / f / yaml.safe_load(yaml_path.read_text())["bag"]
        results[f] = replay(bag, load_compartments(yaml_path), "assisted", AssistedParams(voxel_size_m=0.01))
    a, b = (r.aggregator.states["shelf_1_c2"] for r in results.values())
    assert a.frames_integrated == b.frames_integrated == 49
    np.testing.assert_array_equal(a.model.projection(), b.model.projection())


def test_downsampling_keeps_every_nth_image(smoke_dir, tmp_path):
    name = "ideal_left_2-boxes"
    result, m = _run(smoke_dir / f"{name}.bag", smoke_dir / f"{name}.yaml", tmp_path, voxel_size_m=0.01, downsample=4)
    stamps, _ = result.aggregator.states["shelf_1_c2"].trajectory()
    gt_stamps, _ = tum.read_tum(smoke_dir / f"{name}.gt.tum")
    np.testing.assert_array_equal(stamps, gt_stamps[::4])


def test_several_compartments_each_get_their_own_model(smoke_dir, tmp_path):
    name = "ideal_left_2-boxes"
    single = replay(
        smoke_dir / f"{name}.bag",
        load_compartments(smoke_dir / f"{name}.yaml"),
        "assisted",
        AssistedParams(voxel_size_m=0.01),
    )
    # the shelf frame itself is a second, larger "compartment" one board lower
    both = [*load_compartments(smoke_dir / f"{name}.yaml"), Compartment("shelf_1", 2.0, 0.6, 2.0)]
    result = replay(smoke_dir / f"{name}.bag", both, "assisted", AssistedParams(voxel_size_m=0.01))
    summaries = write_outputs(result, tmp_path, ReplayOptions())
    assert set(summaries) == {"shelf_1_c2", "shelf_1"}
    np.testing.assert_array_equal(
        result.aggregator.states["shelf_1_c2"].model.projection(),
        single.aggregator.states["shelf_1_c2"].model.projection(),
    )
    for frame_id in summaries:
        for artefact in ("trajectory.tum", "projection.npy", "projection.png", "cloud.ply", "summary.json"):
            assert (tmp_path / frame_id / artefact).stat().st_size > 0
    # the shelf frame sits 1.05 m below the compartment centre: poses differ by exactly that
    _, p_c = result.aggregator.states["shelf_1_c2"].trajectory()
    _, p_s = result.aggregator.states["shelf_1"].trajectory()
    np.testing.assert_allclose(p_s[:, 2, 3] - p_c[:, 2, 3], 1.05, atol=1e-9)


# --- a bag from another tool --------------------------------------------------------------------


def _write_foreign_bag(path, scene, *, tf_gap_s=None):
    """Other frame names, 32FC1 with NaN holes, fx != fy, tf at 10 Hz, images at 15 Hz, written with
    rosbags directly (not shelfscan's writer)."""
    store = typestore_for(ros1=True)
    T = store.types
    rng = np.random.default_rng(5)
    width, height, fx, fy = 320, 240, 470.0, 520.0
    cx, cy = 161.3, 118.7
    R_C_O = np.array([[-1.0, 0, 0], [0, 0, -1], [0, -1, 0]]) @ geometry.from_euler(roll=-0.35)[:3, :3]
    T_world_rack = geometry.from_euler((10.0, -3.0, 0.5), yaw=-1.2)
    T_rack_comp = geometry.transform(None, (0.3, 0.0, 0.8))

    def pose(t):  # sensor in the compartment frame: 0.3 m/s along x, 0.42 m in front, 0.12 m up
        return geometry.transform(R_C_O, (-0.62 + 0.3 * t, 0.25 + 0.42, 0.12))

    def header(t, frame, seq=0):
        sec, nsec = divmod(int(round((500.0 + t) * 1e9)), 10**9)
        return T["std_msgs/msg/Header"](
            seq=seq, stamp=T["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec), frame_id=frame
        )

    def tf_msg(t, links):
        out = []
        for parent, child, M in links:
            tr, q = geometry.to_quat(M)
            out.append(
                T["geometry_msgs/msg/TransformStamped"](
                    header=header(t, parent),
                    child_frame_id=child,
                    transform=T["geometry_msgs/msg/Transform"](
                        translation=T["geometry_msgs/msg/Vector3"](x=tr[0], y=tr[1], z=tr[2]),
                        rotation=T["geometry_msgs/msg/Quaternion"](x=q[0], y=q[1], z=q[2], w=q[3]),
                    ),
                )
            )
        return store.serialize_ros1(T["tf2_msgs/msg/TFMessage"](transforms=out), "tf2_msgs/msg/TFMessage")

    cam = geometry.PinholeCamera(width, height, fx, fy, cx, cy)
    lo, hi, _ = scene.as_arrays()
    duration = 1.24 / 0.3
    ns = lambda t: int(round((500.0 + t) * 1e9))  # noqa: E731
    image_times = np.arange(0, duration, 1 / 15)
    with Writer(path) as w:
        c_img = w.add_connection("/kinect/depth", "sensor_msgs/msg/Image", typestore=store)
        c_info = w.add_connection("/kinect/info", "sensor_msgs/msg/CameraInfo", typestore=store)
        c_tf = w.add_connection("/tf", "tf2_msgs/msg/TFMessage", typestore=store)
        c_st = w.add_connection("/tf_static", "tf2_msgs/msg/TFMessage", typestore=store, latching=1)
        w.write(c_st, ns(0), tf_msg(0, [("world", "rack", T_world_rack), ("rack", "rack_b_c1", T_rack_comp)]))
        events = [(t, "tf") for t in np.arange(0, duration + 0.1, 0.1)]
        events += [(t, "img") for t in image_times]
        for t, kind in sorted(events):
            if kind == "tf":
                if tf_gap_s and tf_gap_s[0] < t < tf_gap_s[1]:
                    continue
                T_world_cam = T_world_rack @ T_rack_comp @ pose(t)
                w.write(c_tf, ns(t), tf_msg(t, [("world", "kinect_optical", T_world_cam)]))
                continue
            depth, _ = render_depth(cam, pose(t), lo, hi, 4.0)
            depth = depth.astype(np.float32)
            depth[rng.random(depth.shape) < 0.05] = np.nan
            img = T["sensor_msgs/msg/Image"](
                header=header(t, "kinect_optical"),
                height=height,
                width=width,
                encoding="32FC1",
                is_bigendian=0,
                step=width * 4,
                data=depth.view(np.uint8).reshape(-1),
            )
            info = T["sensor_msgs/msg/CameraInfo"](
                header=header(t, "kinect_optical"),
                height=height,
                width=width,
                distortion_model="plumb_bob",
                D=np.zeros(5),
                K=np.array([fx, 0, cx, 0, fy, cy, 0, 0, 1.0]),
                R=np.eye(3).reshape(-1),
                P=np.array([fx, 0, cx, 0, 0, fy, cy, 0, 0, 0, 1, 0.0]),
                binning_x=0,
                binning_y=0,
                roi=T["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False),
            )
            w.write(c_img, ns(t), store.serialize_ros1(img, "sensor_msgs/msg/Image"))
            w.write(c_info, ns(t), store.serialize_ros1(info, "sensor_msgs/msg/CameraInfo"))
    return len(image_times)


def _foreign_scene():
    return build_scene("2-stacks", SceneParams(frame_id="rack_b_c1"), np.random.default_rng(11))


def test_foreign_bag_projection_is_as_correct_as_the_simulators(tmp_path):
    scene = _foreign_scene()
    bag = tmp_path / "foreign.bag"
    n_images = _write_foreign_bag(bag, scene)
    (tmp_path / "c.yaml").write_text("compartments:\n  - frame_id: rack_b_c1\n    size: [1.4, 0.5, 0.36]\n")
    options = ReplayOptions(topics=Topics(image="/kinect/depth", camera_info="/kinect/info"))
    result = replay(bag, load_compartments(tmp_path / "c.yaml"), "assisted", AssistedParams(), options)
    state = result.aggregator.states["rack_b_c1"]
    assert state.frames_integrated == n_images and not state.skipped
    D, D_true = state.model.projection(), analytic_projection(scene, 0.004)
    assert metrics.within_ratio(D, D_true, 0.004, exclude=edge_mask(scene, 0.004)) >= WITHIN_VOXEL_SHARE


def test_tf_gap_skips_and_counts_frames(tmp_path):
    scene = _foreign_scene()
    bag = tmp_path / "gap.bag"
    n_images = _write_foreign_bag(bag, scene, tf_gap_s=(1.05, 1.95))
    (tmp_path / "c.yaml").write_text("compartments:\n  - frame_id: rack_b_c1\n    size: [1.4, 0.5, 0.36]\n")
    options = ReplayOptions(topics=Topics(image="/kinect/depth", camera_info="/kinect/info"))
    result = replay(bag, load_compartments(tmp_path / "c.yaml"), "assisted", AssistedParams(), options)
    summary = write_outputs(result, tmp_path / "out", options)["rack_b_c1"]
    # tf samples at 1.0 s and 2.0 s are 1 s apart, beyond the 0.5 s the buffer interpolates across:
    # the 14 images at 16/15 ... 29/15 s fall into the gap
    skipped = summary["frames"]["skipped"]
    assert skipped == {"tf_gap": 14}
    assert summary["frames"]["integrated"] + 14 == summary["frames"]["read"] == n_images
    assert json.loads((tmp_path / "out" / "rack_b_c1" / "summary.json").read_text())["frames"]["skipped"] == skipped
