"""Assisted approach speed: numba kernels vs plain numpy implementations of the same steps, same run.

Prints median ms per 640x480 frame (integration, Alg. 1) and per projection (Alg. 2) at 4 mm and
2 mm voxels, and the numpy/numba ratio; writes the table to bench/results/assisted.md.
Kernels are single-threaded, so this is one core's speed.
"""

from __future__ import annotations

import os
import platform
import statistics
import sys
import time
from pathlib import Path

import numpy as np

from shelfscan.config import AssistedParams
from shelfscan.frames import DepthFrame
from shelfscan.recon.approaches.assisted import AssistedModel
from shelfscan.recon.occupancy import integrate_points
from shelfscan.recon.projection import project_first_hit
from shelfscan.sim.datasets import RECORD_EPOCH_S
from shelfscan.sim.robot import RobotErrorParams, RobotParams, RobotRun
from shelfscan.sim.scene import SceneParams, build_scene
from shelfscan.sim.sensor import SensorParams, render_depth

REPEATS = 40
FRAMES = 30


def numpy_integrate(depth, camera, T, grid, counts):
    valid = np.isfinite(depth) & (depth > 0)
    v, u = np.nonzero(valid)
    z = depth[v, u].astype(np.float64)
    p = np.stack([z * (u - camera.cx) / camera.fx, z * (v - camera.cy) / camera.fy, z], axis=1)
    p = p @ T[:3, :3].T + T[:3, 3]
    idx = np.floor(p / grid.voxel_size_m).astype(np.int64) - np.array([grid.i_min, grid.j_min, grid.k_min])
    inside = np.all((idx >= 0) & (idx < np.array(grid.shape)), axis=1)
    flat = np.ravel_multi_index(idx[inside].T, grid.shape)
    np.add.at(counts.reshape(-1), flat, 1)


def numpy_project(counts, min_hits, voxel):
    occupied = counts >= min_hits
    n_y = counts.shape[1]
    first_from_front = np.argmax(occupied[:, ::-1, :], axis=1)
    any_hit = occupied.any(axis=1)
    j = np.where(any_hit, n_y - 1 - first_from_front, -1)
    return (voxel * (n_y - 1 - j)).astype(np.float32)


def median_ms(fn, repeats=REPEATS) -> float:
    fn()  # warm-up (and JIT compile)
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return 1e3 * statistics.median(times)


def per_frame_ms(fn, frames, rounds=3) -> float:
    """Median over every frame of `rounds` passes through the sequence (first pass warms up)."""
    times = []
    for round_ in range(rounds + 1):
        for frame, T in frames:
            start = time.perf_counter()
            fn(frame, T)
            if round_:
                times.append(time.perf_counter() - start)
    return 1e3 * statistics.median(times)


def main() -> int:
    scene_params = SceneParams()
    scene = build_scene("4-stacks", scene_params, np.random.default_rng(0))
    sensor = SensorParams()
    run = RobotRun(
        RobotParams(),
        RobotErrorParams.ideal(),
        x_start_m=-0.725,
        x_end_m=0.725,
        front_y_m=scene_params.depth_m / 2,
        t0_s=RECORD_EPOCH_S,
        rng=np.random.default_rng(0),
    )
    lo, hi, _ = scene.as_arrays()
    # a stretch of the real scan: distinct frames, so caches see what a replay gives them
    frames = []
    for t in np.linspace(0.5, 4.3, FRAMES):
        T = run.T_comp_optical_true(RECORD_EPOCH_S + t)
        depth, _ = render_depth(sensor.camera, T, lo, hi, sensor.max_range_m)
        frames.append((DepthFrame(depth.astype(np.float32), sensor.camera, 0, "optical"), T))
    rows = []
    for voxel in (0.004, 0.002):
        model = AssistedModel(scene_params.compartment, AssistedParams(voxel_size_m=voxel))
        grid = model.grid
        # both implementations must agree before they are timed
        a, b = np.zeros_like(model.counts), np.zeros_like(model.counts)
        for frame, T in frames:
            integrate_points(depth_m=frame.depth_m, camera=frame.camera, T_C_S=T, grid=grid, counts=a)
            numpy_integrate(frame.depth_m, frame.camera, T, grid, b)
        # they may differ only for points on a voxel face, which floating point puts on either side
        moved = int(np.abs(a.astype(np.int64) - b).sum())
        assert moved <= 1e-4 * a.sum(), f"numba and numpy disagree on {moved} points"
        print(
            f"{voxel * 1e3:.0f} mm: {moved} of {int(a.sum())} points on voxel faces fell to the other side",
            file=sys.stderr,
        )
        assert np.array_equal(project_first_hit(counts=a, min_hits=1, grid=grid), numpy_project(a, 1, voxel))
        fast = per_frame_ms(
            lambda f, T: integrate_points(depth_m=f.depth_m, camera=f.camera, T_C_S=T, grid=grid, counts=model.counts),
            frames,
        )
        slow = per_frame_ms(lambda f, T: numpy_integrate(f.depth_m, f.camera, T, grid, model.counts), frames)
        rows.append((f"integrate 640x480 frame, {voxel * 1e3:.0f} mm", fast, slow))
        fast = median_ms(lambda: project_first_hit(counts=a, min_hits=1, grid=grid))
        slow = median_ms(lambda: numpy_project(a, 1, voxel), REPEATS // 4)
        rows.append((f"projection {grid.shape[0]}x{grid.shape[2]} (Alg. 2), {voxel * 1e3:.0f} mm", fast, slow))
    lines = [
        f"Machine: {platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}; "
        f"integration: median over {FRAMES} distinct frames x 3 passes; projection: median of {REPEATS} "
        f"runs (numpy {REPEATS // 4}). Kernels single-threaded.",
        "",
        "| step | numba ms | numpy ms | numpy / numba |",
        "|---|---:|---:|---:|",
    ]
    lines += [f"| {name} | {fast:.2f} | {slow:.2f} | {slow / fast:.1f}x |" for name, fast, slow in rows]
    text = "\n".join(lines)
    print(text)
    out = Path(__file__).parent / "results" / "assisted.md"
    out.parent.mkdir(exist_ok=True)
    out.write_text(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
