"""Box detection speed per compartment map (the issue's budget: 5 ms at 4 mm).

Maps: the analytic projection of every thesis and picking arrangement (seeded scenes), with 1 mm
depth noise and 2 % of cells unobserved, at 4 mm and 2 mm. Baseline in the same run: one
scipy.ndimage.label of the same map's non-background cells (the least any segmentation does).
Prints median ms per map and the ratio; writes bench/results/detect.md.
"""

from __future__ import annotations

import os
import platform
import statistics
import sys
import time
from pathlib import Path

import numpy as np
from scipy import ndimage

from shelfscan.config import FrontMap
from shelfscan.detection.boxes import detect_boxes
from shelfscan.recon.grid import VoxelGrid
from shelfscan.sim.scene import ARRANGEMENTS, PICKING_ARRANGEMENTS, SceneParams, analytic_projection, build_scene

REPEATS = 20


def _median_ms(fn) -> float:
    fn()  # first call outside the timing (imports, caches)
    times = []
    for _ in range(REPEATS):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return statistics.median(times) * 1e3


def main() -> int:
    rng = np.random.default_rng(0)
    lines = [
        "# Box detection: ms per compartment map",
        "",
        f"Machine: {platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}; "
        "command: `make bench-detect` (bench/detect.py). Median of "
        f"{REPEATS} runs per map (the analytic sub-voxel map of each arrangement with 1 mm noise and 2 % "
        "dropped cells, the scene's articles given); baseline: scipy.ndimage.label of the same map, same run.",
        "",
        "| voxel | maps | detect ms (median over maps) | detect ms (max) | label ms (median) | ratio |",
        "|---|---:|---:|---:|---:|---:|",
    ]
    for voxel in (0.004, 0.002):
        detect_ms, label_ms = [], []
        for arrangement in ARRANGEMENTS + PICKING_ARRANGEMENTS:
            scene = build_scene(arrangement, SceneParams(), np.random.default_rng(1))
            compartment = scene.compartment  # with its articles: the detector parts regions by them
            grid = VoxelGrid.for_compartment(compartment, voxel)
            D = analytic_projection(scene, voxel, FrontMap.SUBVOXEL)
            D += rng.normal(0, 0.001, grid.projection_shape).astype(np.float32)
            D[rng.random(D.shape) < 0.02] = grid.fall_through_m
            detect_ms.append(_median_ms(lambda D=D, grid=grid, c=compartment: detect_boxes(D, grid, c)))
            label_ms.append(_median_ms(lambda D=D, c=compartment: ndimage.label(D < c.depth_m - 0.03)))
        row = (
            f"| {voxel * 1e3:g} mm | {len(detect_ms)} | {statistics.median(detect_ms):.2f} | {max(detect_ms):.2f} | "
            f"{statistics.median(label_ms):.2f} | {statistics.median(detect_ms) / statistics.median(label_ms):.1f} |"
        )
        lines.append(row)
        print(row, flush=True)
    text = "\n".join(lines) + "\n"
    (Path(__file__).parent / "results" / "detect.md").write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
