"""Pick success on the detection arrangements (sim PICKING_ARRANGEMENTS, 640x480 at 30 Hz, ideal and
realistic): every approach at each voxel size, the reference detector on each map, scored per face
and per region. Writes bench/results/picking.md.

    python bench/picking.py [--voxels 0.004 0.005] [--approaches assisted kinfu fused]
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
from pathlib import Path

from shelfscan.compartment import load_compartments
from shelfscan.config import UpdateRule
from shelfscan.recon.approaches import approach
from shelfscan.run import run_recording
from shelfscan.sim.datasets import DATASETS, ensure_recordings, recording_name

OUT = Path(__file__).resolve().parent / "out" / "picking"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--voxels", type=float, nargs="+", default=[0.004, 0.005])
    parser.add_argument("--approaches", nargs="+", default=["assisted", "kinfu", "fused"])
    args = parser.parse_args()
    names = ensure_recordings(OUT, "picking")
    rows = []
    for name in names:
        for approach_name in args.approaches:
            for voxel in args.voxels:
                values = {"voxel_size_m": voxel}
                if approach_name == "assisted":
                    values["update"] = UpdateRule.HITS
                params = approach(approach_name).params_type(**values)
                result = run_recording(
                    OUT / f"{name}.bag",
                    approach=approach_name,
                    params=params,
                    compartments=load_compartments(OUT / f"{name}.yaml"),
                    truth=OUT / f"{name}.yaml",
                )
                scores = next(iter(result.scores.values()))
                rows.append((name, approach_name, voxel, scores))
                print(
                    f"{name:28s} {approach_name:8s} {voxel * 1e3:g} mm  ATE {scores['ate_true_m']:.3f} m  "
                    f"faces {scores['pick_success']:.2f}  regions {scores['region_pick_success']:.2f}",
                    flush=True,
                )
    lines = [
        "# Pick success on the detection arrangements",
        "",
        f"Machine: {platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}; "
        "command: `make bench-picking` (bench/picking.py). Recordings: "
        + ", ".join(recording_name(*r) for r in DATASETS["picking"].recordings)
        + ". Assisted with the hits update.",
        "",
        "| approach | voxel | box recall | box precision | pick success (faces) | pick success (regions) |",
        "|---|---|---:|---:|---:|---:|",
    ]
    for approach_name in args.approaches:
        for voxel in args.voxels:
            group = [s for _, a, v, s in rows if a == approach_name and v == voxel]
            mean = lambda key: statistics.mean(s[key] for s in group)  # noqa: E731
            lines.append(
                f"| {approach_name} | {voxel * 1e3:g} mm | {mean('box_recall'):.2f} | {mean('box_precision'):.2f} | "
                f"{mean('pick_success'):.2f} | {mean('region_pick_success'):.2f} |"
            )
    lines += [
        "",
        "| recording | approach | voxel | ATE true m | pick success (faces) | (regions) |",
        "|---|---|---|---:|---:|---:|",
    ]
    for name, approach_name, voxel, s in rows:
        lines.append(
            f"| {name} | {approach_name} | {voxel * 1e3:g} mm | {s['ate_true_m']:.3f} | {s['pick_success']:.2f} | "
            f"{s['region_pick_success']:.2f} |"
        )
    text = "\n".join(lines) + "\n"
    (Path(__file__).parent / "results" / "picking.md").write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
