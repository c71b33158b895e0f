"""Dense or block-sparse TSDF for a shelf compartment? KinectFusion on one simulated compartment scan
with the dense per-compartment volume (what compartments use) and with the block-sparse volume
bounded to the same box and lattice (what TUM folders use), alternating, in one process:

    python bench/volume_layout.py [--recording realistic_left_4-boxes] [--voxel-size 0.004] [--repeats 2]

Prints per system median ms a frame for integration (with block marking and, sparse, allocation)
and the model raycast, the volume's bytes, and the true ATE (both layouts hold the same TSDF, so the
ATE must agree); writes bench/results/volume-layout.md. Projection is not timed: the direct
projection runs over the dense layout only.
"""

from __future__ import annotations

import argparse
import platform
import statistics
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
import peers  # noqa: E402


def run(layout: str, compartment, frames, first, voxel: float) -> dict:
    from shelfscan.config import KinfuParams
    from shelfscan.recon.approaches.base import integrate
    from shelfscan.recon.approaches.kinfu import KinfuModel, compartment_volume
    from shelfscan.recon.tsdf.sparse import SparseTsdfVolume

    params = KinfuParams(voxel_size_m=voxel, icp_iterations=peers.ICP_ITERATIONS)
    dense = compartment_volume(compartment, params)
    volume = dense if layout == "dense" else SparseTsdfVolume.for_params(dense.T_M_V, dense.dims, params, bounded=True)
    model = KinfuModel(compartment, params, volume=volume)
    poses, timings = [], []
    for n, frame in enumerate(frames):
        pose, diag = integrate(model, frame, first if n == 0 else None)
        poses.append(pose)
        timings.append(diag)
    later = timings[1:]
    return {
        "poses": poses,
        "integrate": statistics.median(d["integrate_ms"] for d in later),
        "raycast": statistics.median(d["raycast_ms"] for d in later),
        "bytes": volume.nbytes,
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--recording", default="realistic_left_4-boxes")
    parser.add_argument("--voxel-size", type=float, default=0.004)
    parser.add_argument("--repeats", type=int, default=2, help="runs of each layout, alternating")
    parser.add_argument("--work", type=Path, default=Path(tempfile.gettempdir()) / "shelfscan-peers")
    args = parser.parse_args()
    import numpy as np

    from shelfscan.evaluation import metrics
    from shelfscan.io import tum

    recording = args.work / args.recording
    if not recording.with_suffix(".yaml").exists():
        from shelfscan.sim.datasets import simulate_dataset

        simulate_dataset(args.work, "thesis", only=[args.recording])
    compartment, frames, first = peers.load_sequence(recording, None)
    gt_stamps, gt_poses = tum.read_tum(recording.with_suffix(".gt.tum"))
    stamps = np.array([f.stamp_ns for f in frames])
    results = {"dense": [], "sparse": []}
    run("dense", compartment, frames[:3], first, args.voxel_size)  # numba compiles outside the timings
    run("sparse", compartment, frames[:3], first, args.voxel_size)
    for _ in range(args.repeats):
        for layout in results:
            results[layout].append(run(layout, compartment, frames, first, args.voxel_size))
            print(layout, {k: v for k, v in results[layout][-1].items() if k != "poses"}, file=sys.stderr)
    lines = [
        f"Dense vs block-sparse TSDF on `{args.recording}` (640x480, {args.voxel_size * 1e3:g} mm voxels, "
        f"{len(frames)} frames), {platform.machine()}, 2 cores, {args.repeats} runs each alternating "
        "(`python bench/volume_layout.py`). ms: median a frame (after the first), the median over runs.",
        "",
        "| layout | integrate ms | raycast ms | integrate + raycast ms | vs dense | volume MB | true ATE mm |",
        "|---|---:|---:|---:|---:|---:|---:|",
    ]
    base = None
    for layout, runs in results.items():
        integrate_ms = statistics.median(r["integrate"] for r in runs)
        raycast_ms = statistics.median(r["raycast"] for r in runs)
        both = integrate_ms + raycast_ms
        base = base or both
        ate = metrics.ate_true(stamps, np.array(runs[0]["poses"]), gt_stamps, gt_poses)
        lines.append(
            f"| {layout} | {integrate_ms:.2f} | {raycast_ms:.2f} | {both:.2f} | {both / base:.2f}x | "
            f"{runs[0]['bytes'] / 2**20:.0f} | {1e3 * ate:.2f} |"
        )
    text = "\n".join(lines)
    print(text)
    (Path(__file__).parent / "results" / "volume-layout.md").write_text(text + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
