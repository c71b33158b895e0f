"""shelfscan's KinectFusion beside OpenCV 5's and Open3D 0.20's public parts, one sequence, one run.

    python bench/peers.py [--recording realistic_left_4-boxes] [--voxel-size 0.004] [--frames N]

Each system runs in its own process (so its peak memory is its own) on the same simulated 640x480
recording, starting from the first true pose, with KinFu's parameters (truncation 7 voxels, max
weight 64, raycast step 0.25, ICP 10-5-4 fine -> coarse). Prints median ms per frame (integrate,
raycast, track, total), peak RSS, true ATE and travel ratio; writes bench/results/peers.md.
OpenCV is a core dependency (shelfscan's bilateral filter is cv2's), Open3D the optional `peers`
extra (open3d-cpu); a missing one is listed as such. Known quirks handled as ../shared/docs/peers.md
describes: OpenCV gets float32 metres and
(L, L) iteration counts, and its pose is moved +1 voxel along the volume's z when integrating (its
surface otherwise sits a voxel too near); Open3D integrates depth into a VoxelBlockGrid and tracks
point-to-plane against the raycast depth, criteria listed coarsest first.
"""

from __future__ import annotations

import argparse
import json
import platform
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

SYSTEMS = ("shelfscan", "opencv", "open3d")
ICP_ITERATIONS = (10, 5, 4)  # fine -> coarse


def load_sequence(recording: Path, limit: int | None):
    from shelfscan.compartment import load_compartments
    from shelfscan.frames import DepthFrame
    from shelfscan.io.bag import BagRecording
    from shelfscan.tf import TfBuffer

    compartment = load_compartments(recording.with_suffix(".yaml"))[0]
    tf = TfBuffer()
    with BagRecording(recording.with_suffix(".bag")) as bag:
        cameras = bag.read_tf_and_camera_info(tf)
        frames = [f for f in bag.frames(cameras) if isinstance(f, DepthFrame)]
    frames = frames[:limit] if limit else frames
    first = tf.lookup(compartment.frame_id, frames[0].frame_id, frames[0].stamp_ns)
    return compartment, frames, first


def run_shelfscan(compartment, frames, first, voxel):
    from shelfscan.config import KinfuParams
    from shelfscan.recon.approaches.base import integrate
    from shelfscan.recon.approaches.kinfu import KinfuModel

    model = KinfuModel(compartment, KinfuParams(voxel_size_m=voxel, icp_iterations=ICP_ITERATIONS))
    poses, timings = [], []
    for n, frame in enumerate(frames):
        start = time.perf_counter()
        pose, diag = integrate(model, frame, first if n == 0 else None)
        total = 1e3 * (time.perf_counter() - start)
        poses.append(pose)
        timings.append(
            {
                "integrate": diag["integrate_ms"],
                "raycast": diag["raycast_ms"],
                "track": diag.get("track_ms", 0.0) + diag.get("preprocess_ms", 0.0),
                "total": total,
            }
        )
    return poses, timings


def _volume_box(compartment, voxel, margin=0.10):
    dims = [
        int(np.ceil((s + 2 * margin) / voxel)) for s in (compartment.width_m, compartment.depth_m, compartment.height_m)
    ]
    T_C_V = np.eye(4)
    T_C_V[:3, 3] = [
        -compartment.width_m / 2 - margin,
        -compartment.depth_m / 2 - margin,
        -compartment.height_m / 2 - margin,
    ]
    return dims, T_C_V


def run_opencv(compartment, frames, first, voxel, box=None):
    """box: (dims, T_C_V) of OpenCV's dense volume (default: the compartment's, with margin)."""
    import cv2

    cam = frames[0].camera
    K = np.array([[cam.fx, 0, cam.cx], [0, cam.fy, cam.cy], [0, 0, 1]], np.float32)
    dims, T_C_V = box or _volume_box(compartment, voxel)
    settings = cv2.VolumeSettings(cv2.VolumeType_TSDF)
    settings.setVoxelSize(voxel)
    settings.setVolumeResolution(np.array(dims, np.int32))
    settings.setVolumePose(T_C_V.astype(np.float32))
    settings.setCameraIntegrateIntrinsics(K)
    settings.setCameraRaycastIntrinsics(K)
    settings.setIntegrateWidth(cam.width)
    settings.setIntegrateHeight(cam.height)
    settings.setRaycastWidth(cam.width)
    settings.setRaycastHeight(cam.height)
    settings.setTsdfTruncateDistance(7 * voxel)
    settings.setMaxWeight(64)
    settings.setRaycastStepFactor(0.25)
    settings.setDepthFactor(1.0)
    volume = cv2.Volume(cv2.VolumeType_TSDF, settings)
    odo_settings = cv2.OdometrySettings()
    odo_settings.setCameraMatrix(K)
    counts = np.zeros((3, 3), np.int32)
    counts[:, 0] = ICP_ITERATIONS  # (L, L) with the counts in column 0, or it sets garbage
    odo_settings.setIterCounts(counts)
    odometry = cv2.Odometry(cv2.OdometryType_DEPTH, odo_settings, cv2.OdometryAlgoType_COMMON)
    bias_fix = np.eye(4)
    bias_fix[:3, 3] = T_C_V[:3, :3] @ np.array([0.0, 0.0, voxel])  # +1 voxel along the volume's z

    def integrate(depth, pose):
        volume.integrate(depth, (bias_fix @ pose).astype(np.float32))

    poses, timings, pose, model = [], [], first.copy(), None
    for frame in frames:
        depth = np.nan_to_num(frame.depth_m, nan=0.0).astype(np.float32)  # metres, never > 10
        start = time.perf_counter()
        track, ok = 0.0, True
        if model is not None:
            current = cv2.OdometryFrame(depth=depth)
            odometry.prepareFrames(current, model)
            ok, Rt = odometry.compute(current, model)
            if ok:
                pose = pose @ Rt
            track = 1e3 * (time.perf_counter() - start)
        t0 = time.perf_counter()
        integrate(depth, pose)
        t1 = time.perf_counter()
        points, _ = volume.raycast(pose.astype(np.float32))
        model = cv2.OdometryFrame(depth=np.ascontiguousarray(points[..., 2]))
        t2 = time.perf_counter()
        poses.append(pose.copy())
        timings.append(
            {
                "integrate": 1e3 * (t1 - t0),
                "raycast": 1e3 * (t2 - t1),
                "track": track,
                "total": 1e3 * (t2 - start),
                "lost": not ok,
            }
        )
    return poses, timings


def run_open3d(compartment, frames, first, voxel, block_count=40000, depth_max_m=3.0):
    import open3d as o3d
    import open3d.core as o3c

    device = o3c.Device("CPU:0")
    cam = frames[0].camera
    K = o3c.Tensor(np.array([[cam.fx, 0, cam.cx], [0, cam.fy, cam.cy], [0, 0, 1]]), o3c.float64)
    grid = o3d.t.geometry.VoxelBlockGrid(
        attr_names=("tsdf", "weight"),
        attr_dtypes=(o3c.float32, o3c.float32),
        attr_channels=((1), (1)),
        voxel_size=voxel,
        block_resolution=8,
        block_count=block_count,
        device=device,
    )
    odo = o3d.t.pipelines.odometry
    criteria = [odo.OdometryConvergenceCriteria(n) for n in reversed(ICP_ITERATIONS)]  # coarsest first
    colour = o3d.t.geometry.Image(o3c.Tensor(np.zeros((cam.height, cam.width, 3), np.float32)))
    poses, timings, pose, model_depth = [], [], first.copy(), None
    for frame in frames:
        depth_np = np.nan_to_num(frame.depth_m, nan=0.0).astype(np.float32)
        depth = o3d.t.geometry.Image(o3c.Tensor(depth_np))
        start = time.perf_counter()
        track = 0.0
        if model_depth is not None:
            result = odo.rgbd_odometry_multi_scale(
                o3d.t.geometry.RGBDImage(colour, depth),
                o3d.t.geometry.RGBDImage(colour, model_depth),
                K,
                o3c.Tensor(np.eye(4)),
                1.0,
                depth_max_m,
                criteria,
                odo.Method.PointToPlane,
            )
            pose = pose @ result.transformation.numpy()
            track = 1e3 * (time.perf_counter() - start)
        extrinsic = o3c.Tensor(np.linalg.inv(pose))
        t0 = time.perf_counter()
        blocks = grid.compute_unique_block_coordinates(depth, K, extrinsic, 1.0, depth_max_m)
        grid.integrate(blocks, depth, K, extrinsic, 1.0, depth_max_m)
        t1 = time.perf_counter()
        rendered = grid.ray_cast(blocks, K, extrinsic, cam.width, cam.height, ["depth"], 1.0, 0.1, depth_max_m, 1.0)
        model_depth = o3d.t.geometry.Image(rendered["depth"])
        t2 = time.perf_counter()
        poses.append(pose.copy())
        timings.append(
            {"integrate": 1e3 * (t1 - t0), "raycast": 1e3 * (t2 - t1), "track": track, "total": 1e3 * (t2 - start)}
        )
    return poses, timings


def worker(system: str, recording: Path, voxel: float, limit: int | None, out: Path) -> None:
    from shelfscan.evaluation import metrics
    from shelfscan.io import tum

    compartment, frames, first = load_sequence(recording, limit)
    poses, timings = {"shelfscan": run_shelfscan, "opencv": run_opencv, "open3d": run_open3d}[system](
        compartment, frames, first, voxel
    )
    stamps = np.array([f.stamp_ns for f in frames])
    poses = np.array(poses)
    gt_stamps, gt_poses = tum.read_tum(recording.with_suffix(".gt.tum"))
    i, j = tum.associate(stamps, gt_stamps)
    later = timings[1:]  # frame 0 has no tracking and pays one-off costs
    out.write_text(
        json.dumps(
            {
                "system": system,
                "frames": len(frames),
                "ms": {k: statistics.median(t[k] for t in later) for k in ("integrate", "raycast", "track", "total")},
                "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
                "ate_true_m": metrics.ate_true(stamps, poses, gt_stamps, gt_poses),
                "travel_ratio": metrics.travel_length(poses[i]) / metrics.travel_length(gt_poses[j]),
            }
        )
    )


def run_workers(script: str, work: Path, worker_args: list[str], label: str = "", systems=None) -> list[dict]:
    """Each system in its own process (`script --worker SYSTEM ... --result FILE`), so that its
    peak memory is its own: the result records with their "label", or {"system", "label", "error"}
    for one that failed. systems: (label, system, extra worker arguments) each; default SYSTEMS."""
    rows = []
    for name, system, extra in systems or [(system, system, []) for system in SYSTEMS]:
        result = work / f"{system}.json"
        result.unlink(missing_ok=True)
        cmd = [sys.executable, script, "--worker", system, *worker_args, *extra, "--result", str(result)]
        proc = subprocess.run(cmd, capture_output=True, text=True)
        if proc.returncode or not result.exists():
            last = (proc.stderr.strip().splitlines() or ["?"])[-1]
            rows.append({"system": system, "label": name, "error": last})
            print(f"{label}{name}: failed: {last}", file=sys.stderr)
            continue
        rows.append({"label": name, **json.loads(result.read_text())})
        print(f"{label}{name}: done", file=sys.stderr)
    return rows


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--recording", default="realistic_left_4-boxes")
    parser.add_argument("--voxel-size", type=float, default=0.004)
    parser.add_argument("--frames", type=int, help="only the first N frames")
    parser.add_argument("--work", type=Path, default=Path(tempfile.gettempdir()) / "shelfscan-peers")
    parser.add_argument("--worker", choices=SYSTEMS, help=argparse.SUPPRESS)
    parser.add_argument("--result", type=Path, help=argparse.SUPPRESS)
    args = parser.parse_args()
    recording = args.work / args.recording
    if args.worker:
        worker(args.worker, recording, args.voxel_size, args.frames, args.result)
        return 0
    if not recording.with_suffix(".yaml").exists():
        from shelfscan.sim.datasets import simulate_dataset

        simulate_dataset(args.work, "thesis", only=[args.recording])
    worker_args = ["--recording", args.recording, "--voxel-size", str(args.voxel_size), "--work", str(args.work)]
    if args.frames:
        worker_args += ["--frames", str(args.frames)]
    rows = run_workers(__file__, args.work, worker_args)
    done = [r for r in rows if "ms" in r]
    fastest_peer = min((r["ms"]["total"] for r in done if r["system"] != "shelfscan"), default=None)
    lines = [
        f"KinectFusion on `{args.recording}` (640x480, {args.voxel_size * 1e3:g} mm voxels), "
        f"{platform.machine()}, 2 cores, one run (`make bench-peers`).",
        "",
        "| system | frames | integrate ms | raycast ms | track ms | total ms | vs fastest peer | "
        "peak RSS MB | true ATE mm | travel ratio |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        if "ms" not in r:
            lines.append(f"| {r['system']} | failed: {r['error']} |")
            continue
        ms = r["ms"]
        ratio = f"{fastest_peer / ms['total']:.2f}x" if fastest_peer else "-"
        lines.append(
            f"| {r['system']} | {r['frames']} | {ms['integrate']:.1f} | {ms['raycast']:.1f} | "
            f"{ms['track']:.1f} | {ms['total']:.1f} | {ratio} | {r['peak_rss_mb']:.0f} | "
            f"{1e3 * r['ate_true_m']:.2f} | {r['travel_ratio']:.3f} |"
        )
    lines += [
        "",
        "shelfscan's track column includes its bilateral filter, pyramid and normals (the peers "
        "do theirs inside odometry); 'vs fastest peer' = the fastest peer's total / this total.",
    ]
    text = "\n".join(lines)
    print(text)
    (Path(__file__).parent / "results" / "peers.md").write_text(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
