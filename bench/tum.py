"""KinectFusion on TUM RGB-D folders: shelfscan beside Open3D's VoxelBlockGrid pipeline and OpenCV's
dense TSDF (the `peers` extra), one run, each system in its own process (its peak memory its own).

    python bench/tum.py [--voxel-size 0.01] [--handheld-s 20]
    python bench/tum.py --ablation [--handheld-s 8]   # shelfscan alone, one setting changed at a time


Sequences: the real TUM fr1/xyz sample beside the repository (`../shared/data/tum_fr1_xyz_head37`,
where present) and the simulated handheld room (`shelfscan simulate --dataset handheld`, made in
--work). shelfscan runs the TUM interface's defaults (`reconstruct TUM_DIR --voxel-size V`: a growing
volume, recovery); Open3D a VoxelBlockGrid (unbounded, hashed blocks) with point-to-plane odometry
against its raycast depth; OpenCV a dense 3 m cube in front of the first camera (it has no
unbounded volume), frame-to-model depth odometry. All start from the first ground-truth pose, with
truncation 7 voxels, max weight 64, ICP 10-5-4 and depth up to 3 m. Prints frames tracked and
recovered, true ATE (no alignment; metrics.ate_true, which equals evo_ape, tested), median ms per
frame by stage and peak RSS; writes bench/results/tum.md. --ablation: shelfscan's true ATE with one
setting changed at a time (ABLATION), on the same sequences; writes bench/results/tum-ablation.md.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import platform
import resource
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
import peers  # noqa: E402

SYSTEMS = peers.SYSTEMS
TUM_SAMPLE = Path(__file__).resolve().parent.parent.parent / "shared" / "data" / "tum_fr1_xyz_head37"
OPENCV_CUBE_M = 3.0
# what may keep KinectFusion behind an unbounded peer on real data (issue #18), one change at a time
ABLATION = {
    "defaults": {},
    "truncation 5 voxels": {"truncation_voxels": 5.0},
    "truncation 10 voxels": {"truncation_voxels": 10.0},
    "max weight 255": {"max_weight": 255},
    "max weight 16": {"max_weight": 16},
    "no bilateral filter": {"bilateral_kernel_size": 1},
    "model raycast every pixel (stride 1)": {"model_stride": 1},
    "model raycast stride 2": {"model_stride": 2},
    "ICP distance 0.05 m": {"icp_distance_threshold_m": 0.05},
    "ICP distance 0.2 m": {"icp_distance_threshold_m": 0.2},
    "ICP iterations 20-10-8": {"icp_iterations": (20, 10, 8)},
    "depth kept to 4 m": {"depth_truncation_m": 4.0},
    "depth kept to 2 m": {"depth_truncation_m": 2.0},
}


def _frames(folder: Path):
    from shelfscan.frames import DepthFrame
    from shelfscan.io.tum_rgbd import TumSequence

    sequence = TumSequence.open(folder)
    frames = [f for f in sequence.frames() if isinstance(f, DepthFrame)]
    first = sequence.ground_truth_at(frames[0].stamp_ns)
    return frames, np.eye(4) if first is None else first


def run_shelfscan(folder: Path, voxel: float, **overrides) -> tuple[np.ndarray, np.ndarray, list[dict], dict]:
    from shelfscan.config import KinfuParams
    from shelfscan.run import run_recording

    start = time.perf_counter()
    run = run_recording(folder, approach="kinfu", params=KinfuParams(voxel_size_m=voxel, **overrides))
    wall_ms = 1e3 * (time.perf_counter() - start)
    (state,) = run.replay.aggregator.states.values()
    stamps, poses = state.trajectory()
    timings = [
        {
            "track": d.get("preprocess_ms", 0.0) + d.get("track_ms", 0.0),
            "integrate": d.get("integrate_ms", 0.0),
            "raycast": d.get("raycast_ms", 0.0),
            "total": d.get("preprocess_ms", 0.0) + d.get("track_ms", 0.0) + d["integrate_ms"] + d["raycast_ms"],
        }
        for d in state.diagnostics
    ]
    (summary,) = run.summaries.values()
    extra = {
        "read": summary["frames"]["read"],
        "lost": sum(summary["frames"]["skipped"].values()),
        "recovered": summary["model"].get("recovered", 0),
        "wall_ms_per_frame": wall_ms / max(summary["frames"]["read"], 1),
    }
    return stamps, poses, timings, extra


def run_peer(system: str, folder: Path, voxel: float):
    from shelfscan.config import KinfuParams

    frames, first = _frames(folder)
    # the same depth range as shelfscan's (Open3D takes it as an argument too; OpenCV has no such setting)
    depth_max_m = KinfuParams().depth_truncation_m
    frames = [dataclasses.replace(f, depth_m=np.where(f.depth_m <= depth_max_m, f.depth_m, np.nan)) for f in frames]
    if system == "opencv":
        n = int(np.ceil(OPENCV_CUBE_M / voxel))
        T_W_V = first @ np.array(
            [[1, 0, 0, -OPENCV_CUBE_M / 2], [0, 1, 0, -OPENCV_CUBE_M / 2], [0, 0, 1, 0], [0, 0, 0, 1]], float
        )
        poses, timings = peers.run_opencv(None, frames, first, voxel, box=([n, n, n], T_W_V))
    else:
        poses, timings = peers.run_open3d(None, frames, first, voxel, block_count=200_000)
    stamps = np.array([f.stamp_ns for f in frames])
    lost = sum(bool(t.get("lost")) for t in timings)
    extra = {"read": len(frames), "lost": lost if system == "opencv" else None, "recovered": None}
    return stamps, np.array(poses), timings, extra


def worker(system: str, folder: Path, voxel: float, out: Path) -> None:
    from shelfscan.evaluation import metrics
    from shelfscan.io import tum

    if system == "shelfscan":
        stamps, poses, timings, extra = run_shelfscan(folder, voxel)
    else:
        stamps, poses, timings, extra = run_peer(system, folder, voxel)
    gt_stamps, gt_poses = tum.read_tum(folder / "groundtruth.txt")
    later = timings[1:] or timings  # frame 0 has no tracking and pays one-off costs
    out.write_text(
        json.dumps(
            {
                "system": system,
                "tracked": len(stamps) - (extra["lost"] or 0) if system != "shelfscan" else len(stamps),
                **extra,
                "ms": {k: statistics.median(t[k] for t in later) for k in ("track", "integrate", "raycast", "total")},
                "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
                "ate_m": metrics.ate_true(stamps, poses, gt_stamps, gt_poses),
            }
        )
    )


def ablation(sequences, voxel: float) -> list[str]:
    from shelfscan.evaluation import metrics
    from shelfscan.io import tum

    header = "| setting | " + " | ".join(f"{title}: ATE m | lost" for title, _ in sequences) + " |"
    lines = [header, "|---|" + "---:|---:|" * len(sequences)]
    for name, overrides in ABLATION.items():
        cells = []
        for _title, folder in sequences:
            stamps, poses, _timings, extra = run_shelfscan(folder, voxel, **overrides)
            gt_stamps, gt_poses = tum.read_tum(folder / "groundtruth.txt")
            cells.append(f"{metrics.ate_true(stamps, poses, gt_stamps, gt_poses):.4f} | {extra['lost']}")
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
        print(lines[-1], file=sys.stderr)
    return lines


def _write_result(name: str, lines: list[str]) -> int:
    text = "\n".join(lines)
    print(text)
    (Path(__file__).parent / "results" / name).write_text(text + "\n")
    return 0


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--voxel-size", type=float, default=0.01)
    parser.add_argument("--handheld-s", type=float, default=20.0, help="length of the simulated sequence")
    parser.add_argument("--work", type=Path, default=Path(tempfile.gettempdir()) / "shelfscan-tum")
    parser.add_argument("--ablation", action="store_true", help="shelfscan alone, one setting changed at a time")
    parser.add_argument("--worker", choices=SYSTEMS, help=argparse.SUPPRESS)
    parser.add_argument("--folder", type=Path, help=argparse.SUPPRESS)
    parser.add_argument("--result", type=Path, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.worker:
        worker(args.worker, args.folder, args.voxel_size, args.result)
        return 0
    from shelfscan.sim.handheld import HandheldParams, simulate_handheld

    handheld = args.work / f"handheld_room_{args.handheld_s:g}s"
    if not (handheld / "depth.txt").exists():
        simulate_handheld(handheld, params=HandheldParams(duration_s=args.handheld_s))
    sequences = [("TUM fr1/xyz, first 37 frames (real)", TUM_SAMPLE)] if TUM_SAMPLE.exists() else []
    sequences.append((f"simulated handheld room, {args.handheld_s:g} s", handheld))
    if args.ablation:
        lines = [
            f"shelfscan's KinectFusion on TUM RGB-D folders at {args.voxel_size * 1e3:g} mm voxels, the TUM "
            "interface's defaults but for one setting a row (`python bench/tum.py --ablation`). ATE: true, no "
            "alignment, m; lost: frames neither tracked nor recovered.",
            "",
            *ablation(sequences, args.voxel_size),
        ]
        return _write_result("tum-ablation.md", lines)
    lines = [
        f"KinectFusion on TUM RGB-D folders at {args.voxel_size * 1e3:g} mm voxels, {platform.machine()}, "
        "2 cores, one run (`make bench-tum`, bench/tum.py). ATE: true, no alignment, m.",
        "",
    ]
    for title, folder in sequences:
        worker_args = ["--folder", str(folder), "--voxel-size", str(args.voxel_size)]
        rows = peers.run_workers(__file__, args.work, worker_args, label=f"{title}: ")
        done = [r for r in rows if "ms" in r]
        open3d = next((r for r in done if r["system"] == "open3d"), None)
        lines += [
            f"**{title}**",
            "",
            "| system | frames | tracked | recovered | ATE m | vs Open3D ATE | track ms | integrate ms | "
            "raycast ms | total ms | speed vs Open3D | peak RSS MB |",
            "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
        ]
        for r in rows:
            if "ms" not in r:
                lines.append(f"| {r['system']} | failed: {r['error']} |")
                continue
            ms = r["ms"]
            ate_ratio = f"{r['ate_m'] / open3d['ate_m']:.2f}x" if open3d else "-"
            speed = f"{open3d['ms']['total'] / ms['total']:.2f}x" if open3d else "-"
            recovered = "-" if r["recovered"] is None else r["recovered"]
            tracked = r["tracked"] if r["system"] != "open3d" else "(not reported)"
            lines.append(
                f"| {r['system']} | {r['read']} | {tracked} | {recovered} | {r['ate_m']:.4f} | {ate_ratio} | "
                f"{ms['track']:.1f} | {ms['integrate']:.1f} | {ms['raycast']:.1f} | {ms['total']:.1f} | {speed} | "
                f"{r['peak_rss_mb']:.0f} |"
            )
        lines.append("")
    lines += [
        "shelfscan's track column includes its bilateral filter, pyramid and normals; its lost frames are",
        "neither tracked nor integrated. OpenCV integrates a frame whose odometry fails at the last pose;",
        "Open3D's odometry reports no failure. Medians over the frames after the first.",
    ]
    return _write_result("tum.md", lines)


if __name__ == "__main__":
    sys.exit(main())
