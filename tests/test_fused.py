"""The Fused approach end to end on small simulated scans."""

import json

import numpy as np
import yaml

from conftest import run_cli
from shelfscan.config import FusedParams, KinfuParams, load_compartments
from shelfscan.evaluation import metrics
from shelfscan.pipeline import replay
from shelfscan.sim.datasets import DATASETS, simulate_recording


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
    proc = run_cli("reconstruct", smoke_dir / f"{name}.bag", "--compartments", smoke_dir / f"{name}.yaml",
                   "--approach", "fused", "--voxel-size", "0.01", "--set", "huber_delta_m=0.005",
                   "--out", tmp_path, check_rc=0)
    assert "shelf_1_c2" in proc.stdout
    summary = json.loads((tmp_path / "shelf_1_c2" / "summary.json").read_text())
    assert summary["approach"] == "fused" and summary["parameters"]["huber_delta_m"] == 0.005
    assert summary["frames"]["integrated"] == 49
    D = np.load(tmp_path / "shelf_1_c2" / "projection.npy")
    assert D.shape == (141, 37)
