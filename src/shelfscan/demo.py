"""`make demo`: the product on its small built-in data. Simulate the smoke set; reconstruct one scan
with Fused into every output a user gets (projection, mesh, cloud, trajectory plot, boxes); sweep
the three approaches over the set; print their scores side by side; write the report."""

from __future__ import annotations

import sys
from collections import defaultdict
from pathlib import Path

import numpy as np

from shelfscan.compartment import load_compartments
from shelfscan.config import make_params
from shelfscan.recon.approaches import APPROACHES, approach
from shelfscan.sim.datasets import DATASETS, recording_name, simulate_dataset

# The smoke sensor (160x120) sees the back panel at ~7 mm per pixel: 1 cm voxels keep every voxel row hit.
DEMO_VOXEL_SIZE_M = 0.01
DEMO_RECORDING = "realistic_left_2-boxes"  # the scan reconstructed with every output
DEMO_APPROACH = "fused"
DEMO_GRID = f"""downsample: [1]
tf_drift_z_m_per_s: [0.0, 0.02]  # Fig. 4.7: undisturbed tf, and tf drifting up at 2 cm/s
approaches:
  assisted: {{voxel_size_m: [{DEMO_VOXEL_SIZE_M}], update: [binary, hits]}}
  kinfu: {{voxel_size_m: [{DEMO_VOXEL_SIZE_M}], icp_iterations: [[10, 6, 4]]}}
  fused: {{voxel_size_m: [{DEMO_VOXEL_SIZE_M}]}}
"""


def _one_scan(data: Path, out: Path) -> None:
    """One reconstruction with every output, scored, and its boxes."""
    from shelfscan.evaluation.evaluate import evaluate_run
    from shelfscan.progress import FrameProgress
    from shelfscan.run import detect_run, run_recording

    yaml_path = data / f"{DEMO_RECORDING}.yaml"
    params = make_params(approach(DEMO_APPROACH).params_type, {"voxel_size_m": DEMO_VOXEL_SIZE_M}, "demo")
    bar = FrameProgress(f"reconstruct ({DEMO_APPROACH})")
    try:
        run_recording(
            data / f"{DEMO_RECORDING}.bag",
            approach=DEMO_APPROACH,
            params=params,
            compartments=load_compartments(yaml_path),
            out_dir=out,
            observe=bar,
        )
    finally:
        bar.close()
    scores = evaluate_run(out, yaml_path)  # metrics.json and trajectory.png
    boxes = detect_run(out)
    for frame_id, m in scores.items():
        print(
            f"{DEMO_APPROACH} on {DEMO_RECORDING}: {m['frames_integrated']} frames, true ATE "
            f"{1e3 * m['ate_true_m']:.1f} mm, mismatch {100 * m['mismatch_analytic']:.1f} %, "
            f"{len(boxes.get(frame_id, []))} boxes, pick success {100 * m['pick_success']:.0f} %"
        )
        files = sorted(p.name for p in (out / frame_id).iterdir())
        print(f"  {out / frame_id}: {', '.join(files)}")


def _label(row: dict) -> str:
    update = row["params"].get("update")
    return row["approach"] + (f" ({update})" if update else "")


def score_table(rows: list[dict]) -> list[dict]:
    """The sweep's undisturbed runs, one line per approach: means over the recordings."""
    groups = defaultdict(list)
    for row in rows:
        if row["status"] == "ok" and not row.get("tf_drift_z_m_per_s"):
            groups[_label(row)].append(row)
    order = list(APPROACHES)
    table = []
    for label in sorted(groups, key=lambda name: (order.index(name.split(" ")[0]), name)):
        group = groups[label]

        def mean(field, group=group):
            values = [r[field] for r in group if r.get(field) is not None]
            return float(np.mean(values)) if values else float("nan")

        table.append(
            {
                "approach": label,
                "runs": len(group),
                "true_ATE_mm": 1e3 * mean("ate_true_m"),
                "mismatch_%": 100 * mean("mismatch_analytic"),
                "pick_success_%": 100 * mean("pick_success"),
                "with_articles_%": 100 * mean("pick_success_articles"),
                "box_recall_%": 100 * mean("box_recall"),
            }
        )
    return table


def run_demo(out_dir: Path) -> list[dict]:
    import json

    from shelfscan.report.build import build_report
    from shelfscan.report.table import print_table
    from shelfscan.sweep.runner import run_sweep
    from shelfscan.sweep.store import Store

    data = out_dir / "data"
    if not all((data / f"{recording_name(*r)}.yaml").exists() for r in DATASETS["smoke"].recordings):
        simulate_dataset(data, "smoke")
        print(f"simulated the smoke set ({len(DATASETS['smoke'].recordings)} scans) in {data}")
    _one_scan(data, out_dir / "run")

    # the testing framework: every approach over the smoke set, into a store, then the report
    grid = out_dir / "demo-grid.yaml"
    grid.write_text(DEMO_GRID)
    result = run_sweep(data, out_dir / "results.sqlite", grid)
    rows = Store(out_dir / "results.sqlite").rows()
    for row in rows:
        row["params"] = json.loads(row["params_json"])
    table = score_table(rows)
    print(
        f"sweep: {result.ran} runs ({result.failed} failed), {result.skipped_done} already done; "
        f"mean scores over the {len(DATASETS['smoke'].recordings)} smoke scans at {DEMO_VOXEL_SIZE_M * 1e3:g} mm:"
    )
    print_table(
        table,
        ["approach", "runs", "true_ATE_mm", "mismatch_%", "pick_success_%", "with_articles_%", "box_recall_%"],
        out=sys.stdout,
    )
    print(f"report: {build_report(out_dir / 'results.sqlite', out_dir / 'report')}")
    return table
