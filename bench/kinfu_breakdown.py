"""Where a KinectFusion frame's time goes: every kernel timed per frame on one simulated scan.

    python bench/kinfu_breakdown.py [--recording realistic_left_4-boxes] [--voxel-size 0.004] [--approach kinfu|fused]
                                    [--set NAME=VALUE ...]

Wraps each numba/OpenCV kernel the tracker calls with a timer (the kernels themselves are
unchanged), runs the scan from its first true pose, and prints the median total per frame, each
kernel's mean ms per frame (compilation excluded: the scan runs twice, the first to warm up), the
ICP iterations per level and the true ATE. Same recording and parameters as `make bench-peers`.
--approach fused: the Fused approach at its defaults instead, given every image's tf pose.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path

import numpy as np
import yaml

sys.path.insert(0, str(Path(__file__).parent))
from peers import ICP_ITERATIONS, load_sequence  # noqa: E402

# (module, function): each stage's public kernel wrappers, looked up by their callers at call time
KERNELS = (
    ("shelfscan.recon.tracking.preprocess", "bilateral_filter"),
    ("shelfscan.recon.tracking.preprocess", "pyramid_down"),
    ("shelfscan.recon.tracking.preprocess", "vertex_normal_maps"),
    ("shelfscan.recon.tracking.icp", "icp_normal_equations"),
    ("shelfscan.recon.tsdf.raycast", "raycast"),
    ("shelfscan.recon.tsdf.integrate", "mark_band_blocks"),
    ("shelfscan.recon.tsdf.integrate", "mark_seen_in_front"),
    ("shelfscan.recon.tsdf.integrate", "integrate_blocks"),
)


def tf_poses(recording: Path, compartment, frames) -> list:
    """Every frame's tf pose in the compartment (what Fused is given)."""
    from shelfscan.io.bag import BagRecording
    from shelfscan.tf import TfBuffer

    tf = TfBuffer()
    with BagRecording(recording.with_suffix(".bag")) as bag:
        bag.read_tf_and_camera_info(tf)
    return [tf.lookup(compartment.frame_id, f.frame_id, f.stamp_ns) for f in frames]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--recording", default="realistic_left_4-boxes")
    parser.add_argument("--voxel-size", type=float, default=0.004)
    parser.add_argument("--approach", choices=("kinfu", "fused"), default="kinfu")
    parser.add_argument("--set", action="append", default=[], metavar="NAME=VALUE")
    parser.add_argument("--work", type=Path, default=Path(tempfile.gettempdir()) / "shelfscan-peers")
    args = parser.parse_args()

    import importlib

    from shelfscan.config import FusedParams, KinfuParams, make_params
    from shelfscan.evaluation.metrics import ate_true
    from shelfscan.io import tum
    from shelfscan.recon.approaches.base import integrate
    from shelfscan.recon.approaches.fused import FusedModel
    from shelfscan.recon.approaches.kinfu import KinfuModel

    recording = args.work / args.recording
    if not recording.with_suffix(".yaml").exists():
        from shelfscan.sim.datasets import simulate_dataset

        simulate_dataset(args.work, "thesis", only=[args.recording])
    fused = args.approach == "fused"
    values = {"voxel_size_m": args.voxel_size, **({} if fused else {"icp_iterations": ICP_ITERATIONS})}
    for item in args.set:
        name, _, text = item.partition("=")
        values[name] = yaml.safe_load(text)
    params = make_params(FusedParams if fused else KinfuParams, values, "--set")
    Model = FusedModel if fused else KinfuModel
    compartment, frames, first = load_sequence(recording, None)
    hints = tf_poses(recording, compartment, frames) if fused else [first] + [None] * (len(frames) - 1)

    spent = defaultdict(float)
    for module_name, name in KERNELS:
        module = importlib.import_module(module_name)
        kernel = getattr(module, name, None)
        if kernel is None:  # an older commit's (bench/ab_commits.py) may lack it
            continue

        def timed(*a, _kernel=kernel, _name=name, **kw):
            start = time.perf_counter()
            result = _kernel(*a, **kw)
            spent[_name] += time.perf_counter() - start
            return result

        setattr(module, name, timed)

    for _run in ("warm-up", "measured"):
        spent.clear()
        model = Model(compartment, params)
        totals, poses, diagnostics = [], [], []
        for frame, hint in zip(frames, hints):
            start = time.perf_counter()
            pose, diag = integrate(model, frame, hint)
            totals.append(time.perf_counter() - start)
            poses.append(pose)
            diagnostics.append(diag)
    gt_stamps, gt_poses = tum.read_tum(recording.with_suffix(".gt.tum"))
    stamps = np.array([f.stamp_ns for f in frames])
    n = len(frames)
    poses = np.array(poses) if not fused else np.array([model.T_C_M() @ pose for pose in poses])
    print(f"{args.approach}, {args.recording}, {args.voxel_size * 1e3:g} mm, {n} frames; parameters {values}")
    print(
        f"median total {1e3 * statistics.median(totals):.1f} ms per frame "
        f"(sum of kernels {1e3 * sum(spent.values()) / n:.1f} ms, the rest is Python)"
    )
    for _, name in KERNELS:
        print(f"  {name:20s} {1e3 * spent[name] / n:6.2f} ms per frame")
    tracked = [d["iterations"] for d in diagnostics[1:] if "iterations" in d]
    per_level = np.mean(tracked, axis=0)[::-1]  # stored coarse first
    print("ICP iterations per frame, fine -> coarse:", " / ".join(f"{x:.2f}" for x in per_level))
    print(f"true ATE {1e3 * ate_true(stamps, poses, gt_stamps, gt_poses):.2f} mm")
    return 0


if __name__ == "__main__":
    sys.exit(main())
