"""`make demo`: simulate the smoke set, run the Assisted approach on every recording, score it."""

from __future__ import annotations

import sys
from pathlib import Path

from shelfscan.compartment import load_compartments
from shelfscan.config import AssistedParams, ReplayOptions, UpdateRule
from shelfscan.sim.datasets import DATASETS, recording_name, simulate_dataset

# The smoke sensor (160x120) sees the back panel at ~7 mm per pixel: 1 cm voxels keep every voxel row hit.
DEMO_VOXEL_SIZE_M = 0.01
DEMO_GRID = f"""downsample: [1]
tf_drift_z_m_per_s: [0.0, 0.02]  # Fig. 4.7: undisturbed tf, and tf drifting up at 2 cm/s
approaches:
  assisted: {{voxel_size_m: [{DEMO_VOXEL_SIZE_M}], update: [hits]}}
  kinfu: {{voxel_size_m: [{DEMO_VOXEL_SIZE_M}], icp_iterations: [[10, 6, 4]]}}
  fused: {{voxel_size_m: [{DEMO_VOXEL_SIZE_M}]}}
"""


def run_demo(out_dir: Path) -> list[dict]:
    from shelfscan.report.table import print_table
    from shelfscan.run import run_recording

    data = out_dir / "data"
    if not all((data / f"{recording_name(*r)}.yaml").exists() for r in DATASETS["smoke"].recordings):
        simulate_dataset(data, "smoke")
    rows = []
    for mode, direction, arrangement in DATASETS["smoke"].recordings:
        name = recording_name(mode, direction, arrangement)
        yaml_path = data / f"{name}.yaml"
        compartments = load_compartments(yaml_path)
        update = UpdateRule.HITS if mode == "realistic" else UpdateRule.BINARY
        params = AssistedParams(voxel_size_m=DEMO_VOXEL_SIZE_M, update=update)
        options = ReplayOptions()
        run = run_recording(
            data / f"{name}.bag",
            approach="assisted",
            params=params,
            compartments=compartments,
            options=options,
            out_dir=out_dir / "runs" / name,
            truth=yaml_path,
        )
        for m in run.scores.values():
            rows.append(
                {
                    "recording": name,
                    "update": update.value,
                    "frames": m["frames_integrated"],
                    "ATE_thesis_mm": 1e3 * m["ate_thesis_m"],
                    "ATE_true_mm": 1e3 * m["ate_true_m"],
                    "mismatch_%": 100 * m["mismatch_analytic"],
                    "within_1_voxel_%": 100 * m["within_voxel_analytic_interior"],
                }
            )
    print(
        f"Assisted approach on the smoke set, {DEMO_VOXEL_SIZE_M * 1000:.0f} mm voxels "
        f"(projections in {out_dir / 'runs'}):"
    )
    print_table(
        rows,
        ["recording", "update", "frames", "ATE_thesis_mm", "ATE_true_mm", "mismatch_%", "within_1_voxel_%"],
        out=sys.stdout,
    )
    # the testing framework: every approach over the smoke set, into a store, then the report
    from shelfscan.report.build import build_report
    from shelfscan.sweep.runner import run_sweep

    grid = out_dir / "demo-grid.yaml"
    grid.write_text(DEMO_GRID)
    result = run_sweep(data, out_dir / "results.sqlite", grid)
    print(
        f"sweep: {result.ran} runs ({result.failed} failed), {result.skipped_done} already done; "
        f"report in {build_report(out_dir / 'results.sqlite', out_dir / 'report')}"
    )
    return rows
