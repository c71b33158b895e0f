"""KinectFusion end to end: real TUM depth, simulated shelves, tracking failures, memory."""

import json
import os
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest

from shelfscan.aggregator import SceneAggregator
from shelfscan.compartment import Compartment, load_compartments
from shelfscan.config import KinfuParams, ProjectionMethod
from shelfscan.evaluation import metrics
from shelfscan.frames import DepthFrame
from shelfscan.io.bag import BagRecording
from shelfscan.recon.approaches.kinfu import KinfuModel
from shelfscan.replay import replay
from shelfscan.sim.datasets import scene_from_yaml
from shelfscan.sim.scene import analytic_projection, edge_mask
from shelfscan.tf import TfBuffer

from conftest import message_lines, run_cli

# shared/ sits beside the checkout (as in CI); SHELFSCAN_SHARED points elsewhere
TUM = (
    Path(os.environ.get("SHELFSCAN_SHARED", Path(__file__).resolve().parents[2] / "shared"))
    / "data"
    / "tum_fr1_xyz_head37"
)
# Published KinectFusion-style depth-only trackers reach about 2 cm ATE on the whole fr1/xyz
# sequence (Whelan et al., Kintinuous, 2012: 0.017 m); 37 frames of it should not do worse.
# Standing still at the first pose scores 0.25 m, so the bound shows real tracking.
TUM_ATE_BOUND_M = 0.02


@pytest.mark.skipif(not TUM.exists() and not os.environ.get("CI"), reason="shared TUM data not present")
def test_tum_fr1_xyz_head37_tracks_every_frame(tmp_path):
    assert TUM.exists(), f"{TUM}: the shared TUM data must be beside the checkout in CI"
    run_cli(
        "reconstruct",
        TUM,
        "--approach",
        "kinfu",
        "--voxel-size",
        "0.01",
        "--volume-size",
        "3.0",
        "--out",
        tmp_path,
        check_rc=0,
    )
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["frames"]["integrated"] == 37 and not summary["frames"]["skipped"]
    home = tmp_path / "home"
    home.mkdir()
    subprocess.run(
        [
            str(Path(sys.executable).with_name("evo_ape")),
            "tum",
            str(TUM / "groundtruth.txt"),
            str(tmp_path / "trajectory.tum"),
            "--save_results",
            str(tmp_path / "ape.zip"),
        ],
        check=True,
        capture_output=True,
        env={**os.environ, "HOME": str(home)},
    )
    with zipfile.ZipFile(tmp_path / "ape.zip") as z:
        stats = json.loads(z.read("stats.json"))
    assert stats["rmse"] < TUM_ATE_BOUND_M


def _kinfu(bag, yaml_path, **params):
    result = replay(bag, load_compartments(yaml_path), "kinfu", KinfuParams(**params))
    return result.aggregator.states["shelf_1_c2"]


def test_ideal_boxes_true_ate_within_2mm_at_4mm(thesis_pair):
    name = "ideal_left_4-stacks"
    state = _kinfu(thesis_pair / f"{name}.bag", thesis_pair / f"{name}.yaml", voxel_size_m=0.004)
    from shelfscan.io import tum

    gt_stamps, gt_poses = tum.read_tum(thesis_pair / f"{name}.gt.tum")
    stamps, poses = state.trajectory()
    assert state.frames_integrated == 146
    assert metrics.ate_true(stamps, poses, gt_stamps, gt_poses) <= 0.002


def test_empty_compartment_is_compressed_and_boxes_are_not(tmp_path):
    """The thesis's Fig. 4.8a: with only planes parallel to the motion in view, ICP cannot see motion
    along the shelf and the travel shrinks; boxes give it something to hold on to."""
    from shelfscan.sim.datasets import DATASETS, simulate_recording

    ratios = {}
    for arrangement in ("empty", "4-boxes"):
        y = simulate_recording(tmp_path, DATASETS["smoke"], "realistic", "left", arrangement)
        state = _kinfu(tmp_path / f"{y.stem}.bag", y, voxel_size_m=0.01)
        _, poses = state.trajectory()
        import yaml

        ratios[arrangement] = metrics.travel_length(poses) / yaml.safe_load(y.read_text())["true_travel_m"]
    assert ratios["empty"] < 0.9
    assert abs(ratios["4-boxes"] - 1) < 0.03


@pytest.mark.parametrize("method", list(ProjectionMethod))
def test_both_projection_methods_match_the_analytic_truth(smoke_dir, method):
    import yaml

    name = "ideal_left_2-boxes"
    state = _kinfu(smoke_dir / f"{name}.bag", smoke_dir / f"{name}.yaml", voxel_size_m=0.01, projection=method)
    scene = scene_from_yaml(yaml.safe_load((smoke_dir / f"{name}.yaml").read_text()))
    D, D_true = state.model.projection(), analytic_projection(scene, 0.01)
    assert D.shape == D_true.shape and D.dtype == np.float32
    assert metrics.within_ratio(D, D_true, 0.01, exclude=edge_mask(scene, 0.01)) > 0.9
    assert metrics.mismatch_ratio(D, D_true) < 0.15


def _smoke_frames(smoke_dir, name="ideal_left_2-boxes"):
    """(compartments, tf buffer filled from the bag, every frame) of a smoke recording."""
    tf = TfBuffer()
    with BagRecording(smoke_dir / f"{name}.bag") as bag:
        cameras = bag.read_tf_and_camera_info(tf)
        frames = list(bag.frames(cameras))
    return load_compartments(smoke_dir / f"{name}.yaml"), tf, frames


def test_tracking_failure_is_counted_and_the_run_goes_on(smoke_dir):
    compartments, tf, frames = _smoke_frames(smoke_dir)
    agg = SceneAggregator(compartments, "kinfu", KinfuParams(voxel_size_m=0.01), tf)
    for n, frame in enumerate(frames):
        if n == 10:  # a blinded sensor: nothing to match
            frame = DepthFrame(np.full_like(frame.depth_m, np.nan), frame.camera, frame.stamp_ns, frame.frame_id)
        agg.process(frame)
    state = agg.states["shelf_1_c2"]
    assert state.skipped == {"tracking_too_few_correspondences": 1}
    assert state.frames_integrated == len(frames) - 1
    assert frames[10].stamp_ns not in state.stamps_ns


def _occluded(frames, lo=20, hi=28):
    """The frames with those from lo to hi blinded by a surface 0.3 m in front of the camera (a
    person walking past) while the robot moves on (3 cm a frame on the smoke set)."""
    return [
        DepthFrame(np.full_like(f.depth_m, 0.3), f.camera, f.stamp_ns, f.frame_id) if lo <= n < hi else f
        for n, f in enumerate(frames)
    ]


class _FirstPoseOnly:
    """A pose source with no pose for any later frame (a TUM folder's)."""

    per_frame = False

    def __init__(self, tf) -> None:
        self.tf = tf

    def lookup(self, *args):
        return self.tf.lookup(*args)


def test_recovery_after_an_occlusion_starts_from_tf_and_takes_only_verified_poses(smoke_dir):
    from shelfscan.io import tum

    name = "realistic_left_2-boxes"
    compartments, tf, frames = _smoke_frames(smoke_dir, name)
    truth_stamps, truth = tum.read_tum(smoke_dir / f"{name}.gt.tum")
    error, states = {}, {}
    for recover in (False, True):
        agg = SceneAggregator(compartments, "kinfu", KinfuParams(voxel_size_m=0.01, recover=recover), tf)
        for frame in _occluded(frames):
            agg.process(frame)
        state = states[recover] = agg.states["shelf_1_c2"]
        stamps, poses = state.trajectory()
        true = truth[np.searchsorted(truth_stamps, stamps)]
        error[recover] = np.linalg.norm(poses[:, :3, 3] - true[:, :3, 3], axis=1)
    # plain tracking resumed after the loss, 10+ cm off (the shelf cannot fix x); the recovery
    # started from tf's pose: every integrated pose within 2 cm of the truth
    assert error[False].max() > 0.10 and error[True].max() < 0.02, (error[False].max(), error[True].max())
    state = states[True]
    assert state.frames_integrated == len(frames) - 8 and sum(state.skipped.values()) == 8
    summary = state.model.summary()
    assert {k: summary[k] for k in ("recovered", "longest_loss_frames")} == {"recovered": 1, "longest_loss_frames": 8}
    assert not summary["volume"]["grows"] and summary["volume"]["blocks"] > 0  # the compartment's bounded volume
    recovery = [d["recovery"] for d in state.diagnostics if "recovery" in d]
    assert recovery == [{"frames_lost": 8, "start": "tf"}]
    # however long the loss, the widened search stays within the parameters' ranges
    from shelfscan.errors import TrackingLost
    from shelfscan.recon.tracking.icp import recover_kinfu

    core = state.model.core
    try:
        recover_kinfu(core.levels(core.depth(frames[30]), frames[30]), core.model, None, 100_000, state.model.params)
    except TrackingLost:
        pass
    # without a pose for later frames (a TUM folder) the search starts from the last good pose
    agg = SceneAggregator(compartments, "kinfu", KinfuParams(voxel_size_m=0.01), _FirstPoseOnly(tf))
    for frame in _occluded(frames, 20, 21):
        agg.process(frame)
    state = agg.states["shelf_1_c2"]
    assert [d["recovery"]["start"] for d in state.diagnostics if "recovery" in d] == ["last pose"]
    assert state.model.summary()["recovered"] == 1


def test_kinfu_needs_tf_for_the_first_frame_only(smoke_dir):
    compartments, tf, frames = _smoke_frames(smoke_dir)
    agg = SceneAggregator(compartments, "kinfu", KinfuParams(voxel_size_m=0.01), tf)
    agg.process(frames[0])
    tf.clear(keep_static=True)  # tf gone after the first frame: tracking carries on
    for frame in frames[1:]:
        agg.process(frame)
    assert agg.states["shelf_1_c2"].frames_integrated == len(frames)


def test_a_whole_scan_at_2mm_fits_300MB(thesis_pair):
    """The thesis compartment (1.40 x 0.50 x 0.36 m and its margin) scanned whole at 2 mm: the blocks
    and index, with the projection's dense copy of the TSDF beside them, within 300 MB; and the
    blocks fewer than a dense volume of the box would be."""
    name = "ideal_left_4-stacks"
    state = _kinfu(thesis_pair / f"{name}.bag", thesis_pair / f"{name}.yaml", voxel_size_m=0.002)
    volume = state.model.core.volume
    assert state.frames_integrated == 146 and volume.count > 0
    assert volume.nbytes + volume.dense_tsdf().nbytes <= 300 * 1024**2, (volume.nbytes, volume.dims)
    assert volume.nbytes < 0.8 * 3 * np.prod(volume.dims)


def test_cli_kinfu_with_parameters(smoke_dir, tmp_path):
    name = "ideal_left_2-boxes"
    run_cli(
        "reconstruct",
        smoke_dir / f"{name}.bag",
        "--compartments",
        smoke_dir / f"{name}.yaml",
        "--approach",
        "kinfu",
        "--voxel-size",
        "0.01",
        "--set",
        "icp_iterations=5,3,2",
        "--set",
        "projection=points",
        "--out",
        tmp_path,
        check_rc=0,
    )
    summary = json.loads((tmp_path / "shelf_1_c2" / "summary.json").read_text())
    assert summary["parameters"]["icp_iterations"] == [5, 3, 2]
    assert summary["parameters"]["projection"] == "points"
    assert summary["frames"]["integrated"] == 49
    frame = summary["per_frame"][5]
    assert len(frame["inliers"]) == 3 and frame["track_ms"] > 0 and len(frame["eigenvalues"]) == 6
    proc = run_cli(
        "reconstruct",
        smoke_dir / f"{name}.bag",
        "--compartments",
        smoke_dir / f"{name}.yaml",
        "--approach",
        "kinfu",
        "--set",
        "icp_iteration=5",
        "--out",
        tmp_path,
    )
    assert proc.returncode == 2 and "icp_iteration: unknown field" in proc.stderr
    # YAML reads 3e-4 as a string: still a number; a word is refused in one line naming the field
    run_cli(
        "reconstruct",
        smoke_dir / f"{name}.bag",
        "--compartments",
        smoke_dir / f"{name}.yaml",
        "--approach",
        "kinfu",
        "--voxel-size",
        "0.01",
        "--set",
        "icp_convergence=3e-4",
        "--out",
        tmp_path,
        check_rc=0,
    )
    assert json.loads((tmp_path / "shelf_1_c2" / "summary.json").read_text())["parameters"]["icp_convergence"] == 3e-4
    proc = run_cli(
        "reconstruct",
        smoke_dir / f"{name}.bag",
        "--compartments",
        smoke_dir / f"{name}.yaml",
        "--approach",
        "kinfu",
        "--set",
        "max_weight=lots",
        "--out",
        tmp_path,
    )
    assert proc.returncode == 2 and "max_weight: expected a number, got 'lots'" in proc.stderr
    assert "Traceback" not in proc.stderr and len(message_lines(proc.stderr)) == 1


def test_replay_from_a_recording_cache_equals_streaming_it(smoke_dir):
    """The sweep's workers replay a recording from memory (RecordingCache): the same trajectory and
    projection as streaming the bag, for every approach and downsampling; KinectFusion's later runs
    take the preprocessed levels its first run left with the frames instead of making them again."""
    from shelfscan.config import AssistedParams, FusedParams, ReplayOptions
    from shelfscan.replay import RecordingCache

    name = "realistic_left_2-boxes"
    bag, compartments = smoke_dir / f"{name}.bag", load_compartments(smoke_dir / f"{name}.yaml")
    cache = RecordingCache()
    runs = [
        ("kinfu", KinfuParams(voxel_size_m=0.01), 1),
        ("kinfu", KinfuParams(voxel_size_m=0.02), 2),
        ("fused", FusedParams(voxel_size_m=0.01), 1),
        ("assisted", AssistedParams(voxel_size_m=0.01), 3),
    ]
    levels_made = None
    for approach, params, downsample in runs:
        options = ReplayOptions(downsample=downsample)
        streamed = replay(bag, compartments, approach, params, options).aggregator.states["shelf_1_c2"]
        cached = replay(bag, compartments, approach, params, options, cache=cache).aggregator.states["shelf_1_c2"]
        assert cached.frames_integrated == streamed.frames_integrated > 3
        for a, b in zip(cached.trajectory(), streamed.trajectory()):
            np.testing.assert_array_equal(a, b)
        np.testing.assert_array_equal(cached.model.projection(), streamed.model.projection())
        memo = [id(v) for item in cache.get(bag, options.topics).items for v in item.derived.values()]
        if levels_made is None:
            levels_made = memo  # every image after the first was tracked, so preprocessed, once
            assert len(levels_made) == cached.frames_integrated - 1
        else:
            assert memo == levels_made  # ... and never again: same parameters, same levels
    frames = [item for item in cache.get(bag, ReplayOptions().topics).items]
    assert not any(f.depth_m.flags.writeable for f in frames)  # shared by the runs: nobody writes into it


def test_same_path_holds_while_no_level_needs_more_than_the_other_cap():
    """A run under other ICP caps tracks a frame alike where every level ICP reached stopped within
    those caps, or ran to its own cap and the other's is the same; never where the counts are unknown."""
    model = KinfuModel(Compartment("c", 0.4, 0.3, 0.2), KinfuParams(voxel_size_m=0.02, icp_iterations=(10, 6, 4)))

    def same(iterations, capped, caps):
        return model.same_path(
            {"iterations": iterations, "capped": capped}, KinfuParams(voxel_size_m=0.02, icp_iterations=caps)
        )

    stopped = [False, False, False]
    # iterations run coarse to fine, caps fine to coarse
    assert same([3, 5, 2], stopped, (2, 5, 3)) and same([3, 5, 2], stopped, (9, 6, 3))
    assert not same([3, 5, 2], stopped, (2, 5, 2)) and not same([3, 5, 2], stopped, (1, 5, 3))
    assert same([4, 2, 2], [True, False, False], (5, 3, 4))  # ran to cap 4 at the coarsest: so does (5, 3, 4)
    assert not same([4, 2, 2], [True, False, False], (5, 3, 5))  # would have gone on
    assert same([2, 1], [False, False], (1, 1, 2))  # gave up at the middle level: the finest never ran
    assert not same([2, 1], [False, False], (1, 0, 2))
    assert not model.same_path(None, KinfuParams(voxel_size_m=0.02, icp_iterations=(10, 6, 4)))
    assert not model.same_path({}, KinfuParams(voxel_size_m=0.02, icp_iterations=(10, 6, 4)))
    assert not same([1, 1], stopped[:2], (10, 6))  # another pyramid


def test_a_forked_model_is_independent():
    model = KinfuModel(Compartment("c", 0.4, 0.3, 0.2), KinfuParams(voxel_size_m=0.02))
    twin = model.fork(KinfuParams(voxel_size_m=0.02, icp_iterations=(5, 3, 2)))
    volume, copy = model.core.volume, twin.core.volume
    copy.index[0, 0, 0] = 0
    copy.allocated[0, 0, 0] = 1
    assert volume.index[0, 0, 0] < 0 and volume.allocated[0, 0, 0] == 0
    assert twin.params.icp_iterations == twin.core.params.icp_iterations == (5, 3, 2)
    assert model.params.icp_iterations != (5, 3, 2)


def test_the_array_pool_reuses_only_arrays_nothing_else_holds():
    from shelfscan.recon.memory import ArrayPool

    def address(array):
        return array.__array_interface__["data"][0]

    pool = ArrayPool(max_free_bytes=3 * 800)
    a = pool.empty((10, 20), np.float32)
    a_address, view = address(a), a.T
    b = pool.empty((10, 20), np.float32)
    assert address(b) != a_address  # a is held
    del a
    c = pool.empty((10, 20), np.float32)
    assert address(c) not in (a_address, address(b))  # a is still held through a view
    del view
    d = pool.empty((10, 20), np.float32)
    assert address(d) == a_address and d.shape == (10, 20) and d.flags.c_contiguous
    assert pool.empty((10, 20), np.int16).nbytes == 400  # another dtype: a new array
    del b, c, d
    assert pool.free_bytes == 3 * 800 + 400
    pool.empty((5,), np.int16)  # the oldest free ones make room: within the limit once this is free
    assert pool.free_bytes <= 3 * 800
    off = ArrayPool()
    kept = off.empty((4,), np.uint8)
    assert off.free_bytes == 0 and kept.shape == (4,)  # off: plain np.empty, nothing kept


def test_freed_heap_memory_is_kept_for_the_next_frame_also_under_dasks_trim_setting():
    """Dask's workers set MALLOC_TRIM_THRESHOLD_=65536: each freed 1 MiB array then goes back to the
    system and its successor faults every page in again; memory.keep_freed_heap_memory (which the
    sweep's workers call) keeps it. Counted in a fresh process with that setting."""
    import subprocess
    import sys

    script = (
        "import resource, numpy as np\n"
        "from shelfscan.recon import memory\n"
        "def faults():\n"
        "    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt\n"
        "    for _ in range(100):\n"
        "        np.empty(2**20, np.uint8).fill(1)\n"
        "    return resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before\n"
        "trimmed = faults()\n"
        "assert memory.keep_freed_heap_memory()\n"
        "faults()\n"  # the first allocation after the change may still fault
        "print(trimmed, faults())\n"
    )
    env = {**os.environ, "MALLOC_TRIM_THRESHOLD_": "65536"}
    out = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True, text=True, check=True)
    trimmed, kept = map(int, out.stdout.split())
    assert trimmed > 100 * 200 and kept < trimmed / 20, (trimmed, kept)


def test_tum_folder_refuses_an_approach_that_needs_tf_and_a_bad_downsample(tmp_path):
    """--approach fused on a TUM folder used to run KinectFusion and label it fused; --downsample 0
    used to become 1. Both are one-line errors now, before anything is read."""
    folder = tmp_path / "tum"
    folder.mkdir()
    (folder / "depth.txt").write_text("1305031102.160407 depth/1305031102.160407.png\n")
    for approach in ("fused", "assisted"):
        proc = run_cli("reconstruct", folder, "--approach", approach, "--out", tmp_path / approach, check_rc=2)
        assert proc.stderr.count("\n") == 1 and f"--approach {approach}" in proc.stderr
        assert "kinfu" in proc.stderr and not (tmp_path / approach).exists()
    proc = run_cli(
        "reconstruct", folder, "--approach", "kinfu", "--downsample", "0", "--out", tmp_path / "d", check_rc=2
    )
    assert "downsample" in proc.stderr and proc.stderr.count("\n") == 1


def test_the_predicted_pose_turns_on_at_the_last_rotation_rate():
    """A sensor turning at a constant rate about a tilted axis while it moves: the prediction has the
    next frame's rotation (the interval ratio scaling it, capped at 3) at the last position; without
    two frames, or with a stamp not after the last, the last pose."""
    from scipy.spatial.transform import Rotation

    from shelfscan.geometry import transform
    from shelfscan.recon.approaches.kinfu import MAX_PREDICTION_RATIO, FrameToModel

    axis = np.array([0.2, 1.0, 0.3]) / np.linalg.norm([0.2, 1.0, 0.3])

    def pose(t_s):
        return transform(Rotation.from_rotvec(axis * np.radians(40.0) * t_s).as_matrix(), (0.3 * t_s, 0.1, 1.0))

    core = FrameToModel.__new__(FrameToModel)  # the pose bookkeeping only: no volume
    core.before, core.stamp_ns, core.T_M_S = None, int(1e9), pose(1.0)
    np.testing.assert_array_equal(core.predicted_pose(int(1.1e9)), pose(1.0))  # one frame: no motion known
    core.before = (int(0.9e9), pose(0.9))
    for later_s in (1.1, 1.25):
        predicted = core.predicted_pose(int(later_s * 1e9))
        np.testing.assert_allclose(predicted[:3, :3], pose(later_s)[:3, :3], atol=1e-9)
        np.testing.assert_allclose(predicted[:3, 3], pose(1.0)[:3, 3], atol=1e-12)  # translation not predicted
    capped = core.predicted_pose(int(3e9))  # a gap of 20 intervals: turned on by 3 only
    np.testing.assert_allclose(capped[:3, :3], pose(1.0 + 0.1 * MAX_PREDICTION_RATIO)[:3, :3], atol=1e-9)
    for not_after in (int(1e9), int(0.95e9)):
        np.testing.assert_array_equal(core.predicted_pose(not_after), pose(1.0))
