"""The handheld room (sim/handheld.py) and KinectFusion on it: a TUM RGB-D folder whose camera turns
+-60 deg and walks out of any box in front of its first view; the volume that grows; recovery."""

import numpy as np
import pytest

from shelfscan.config import KinfuParams
from shelfscan.io import tum
from shelfscan.io.tum_rgbd import TumSequence
from shelfscan.run import TumOptions, run_recording
from shelfscan.sim.handheld import HandheldParams, pose, room, simulate_handheld
from shelfscan.sim.sensor import SensorParams, render_depth

VOXEL = 0.02


@pytest.fixture(scope="module")
def walking(tmp_path_factory):
    """8 s at 15 Hz, walking 0.2 m/s, noise-free: 120 frames."""
    folder = tmp_path_factory.mktemp("hh") / "walk"
    return simulate_handheld(folder, params=HandheldParams(duration_s=8.0, rate_hz=15.0), noise=None)


@pytest.fixture(scope="module")
def swinging(tmp_path_factory):
    """8 s at 15 Hz standing, the heading swinging +-60 deg every 4 s: up to 94 deg/s, 6 deg a frame."""
    folder = tmp_path_factory.mktemp("hh") / "swing"
    params = HandheldParams(duration_s=8.0, rate_hz=15.0, walk_m_per_s=0.0, swing_period_s=4.0)
    return simulate_handheld(folder, params=params, noise=None)


@pytest.fixture(scope="module")
def standing(tmp_path_factory):
    """12 s at 15 Hz standing, turning +-60 deg: the view leaves a 3 m cube and comes back."""
    folder = tmp_path_factory.mktemp("hh") / "stand"
    return simulate_handheld(folder, params=HandheldParams(duration_s=12.0, rate_hz=15.0, walk_m_per_s=0.0), noise=None)


def _run(folder, volume_size_m=None, **params):
    run = run_recording(
        folder,
        approach="kinfu",
        params=KinfuParams(voxel_size_m=VOXEL, **params),
        tum_options=TumOptions(volume_size_m=volume_size_m),
    )
    (state,) = run.replay.aggregator.states.values()
    stamps, poses = state.trajectory()
    truth_stamps, truth = tum.read_tum(folder / "groundtruth.txt")
    error = np.linalg.norm(poses[:, :3, 3] - truth[np.searchsorted(truth_stamps, stamps)][:, :3, 3], axis=1)
    (summary,) = run.summaries.values()
    return summary, float(np.sqrt(np.mean(error**2)))


def test_the_folder_reads_back_as_rendered_at_its_ground_truth(walking):
    sequence = TumSequence.open(walking)
    frames = list(sequence.frames())
    assert len(frames) == len(sequence.entries) == 120 and len(sequence.gt_stamps_ns) == 120
    cuboids = room()
    lo, hi = np.array([c.lo for c in cuboids]), np.array([c.hi for c in cuboids])
    yaw = np.radians([c.yaw_deg for c in cuboids])
    for n in (0, 37, 119):
        T_W_S = sequence.ground_truth_at(frames[n].stamp_ns)
        np.testing.assert_allclose(T_W_S, pose(n / 15.0, HandheldParams(duration_s=8.0, rate_hz=15.0)), atol=1e-8)
        expected, _ = render_depth(SensorParams().camera, T_W_S, lo, hi, HandheldParams().max_range_m, yaw)
        seen = np.isfinite(expected)
        assert seen.mean() > 0.9
        np.testing.assert_allclose(frames[n].depth_m[seen], expected[seen], atol=1.01 / 5000 / 2 + 1e-9)


def test_the_volume_grows_with_the_walk_and_every_frame_is_tracked(walking):
    summary, ate = _run(walking)
    volume = summary["model"]["volume"]
    assert summary["frames"]["integrated"] >= 0.97 * 120 and ate < 0.03, (summary["frames"], ate)
    assert volume["times_grown"] >= 1 and volume["budget_reached"] is None
    bounded, _ = _run(walking, volume_size_m=3.0)  # the walk leaves the cube: tracking is lost there
    assert bounded["frames"]["integrated"] < summary["frames"]["integrated"] - 10


def test_with_a_bound_the_view_leaves_the_tracker_recovers_when_it_returns(standing):
    """Where the view leaves the 3 m cube, frames are lost (ICP started from the last pose, 4 deg
    off a frame); recovery takes the pose up again where it returns, verified, and stays on the true
    path; plain tracking (no recovery) goes on from wherever its ICP ends, off the path (measured:
    1.2 cm against 11 cm). Started from the predicted rotation (the default) no frame is lost here."""
    recovering, ate = _run(standing, volume_size_m=3.0, predict_rotation=False)
    plain, plain_ate = _run(standing, volume_size_m=3.0, recover=False, predict_rotation=False)
    assert recovering["frames"]["integrated"] >= 0.95 * 180, recovering["frames"]
    assert recovering["model"]["recovered"] >= 1 and recovering["model"]["longest_loss_frames"] <= 3
    assert ate < 0.03 and plain_ate > 3 * ate, (ate, plain_ate)
    default, default_ate = _run(standing, volume_size_m=3.0)
    assert default["frames"]["integrated"] == 180 and default_ate < 0.03, (default["frames"], default_ate)


def test_tracking_from_the_predicted_rotation_keeps_up_with_a_fast_swing(swinging):
    """Started from the last pose, ICP is 6 deg off every frame and loses frames; started from the
    rotation the last two frames predict, it tracks every frame, nearer the truth (measured: 94 of
    120 integrated at ATE 13 mm, against 120 at 6.6 mm)."""
    predicted, predicted_ate = _run(swinging)
    last_pose, last_pose_ate = _run(swinging, predict_rotation=False)
    assert predicted["frames"]["integrated"] == 120 and last_pose["frames"]["integrated"] < 110
    assert predicted_ate < 0.01 and predicted_ate < 0.75 * last_pose_ate, (predicted_ate, last_pose_ate)
