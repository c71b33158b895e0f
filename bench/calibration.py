"""Calibration check of the simulator: Assisted scores on every recording of a data set.

    python bench/calibration.py [--dataset thesis|smoke] [--voxel-size 0.004] [--work DIR]

Simulates the data set (reused if present in --work), replays each recording with the Assisted
approach (`binary` and `hits` updates) and prints per-recording ATE (thesis definition and true),
mismatch and interior agreement, plus the realistic averages to compare with thesis Table 4.1
(Assisted on the robot: 2-10 mm). Writes bench/results/calibration-<dataset>.md.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import numpy as np

from shelfscan.compartment import load_compartments
from shelfscan.config import AssistedParams, ReplayOptions, UpdateRule
from shelfscan.evaluation.evaluate import evaluate_run
from shelfscan.replay import replay
from shelfscan.run import write_outputs
from shelfscan.sim.datasets import DATASETS, recording_name, simulate_dataset


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--dataset", choices=sorted(DATASETS), default="thesis")
    parser.add_argument("--voxel-size", type=float, default=AssistedParams().voxel_size_m)
    parser.add_argument("--work", type=Path, default=Path(tempfile.gettempdir()) / "shelfscan-calibration")
    args = parser.parse_args()
    data = args.work / args.dataset
    spec = DATASETS[args.dataset]
    names = [recording_name(*r) for r in spec.recordings]
    if not all((data / f"{n}.yaml").exists() for n in names):
        simulate_dataset(data, args.dataset, progress=lambda n: print(f"simulated {n}", file=sys.stderr))
    lines = [
        f"Assisted approach on `{args.dataset}`, {args.voxel_size * 1e3:g} mm voxels "
        f"(`python bench/calibration.py --dataset {args.dataset}`)",
        "",
        "| recording | update | ATE thesis mm | ATE true mm | mismatch % | within 1 voxel (interior) % |",
        "|---|---|---:|---:|---:|---:|",
    ]
    realistic = {u: [] for u in UpdateRule}
    for name in names:
        for update in UpdateRule:
            params = AssistedParams(voxel_size_m=args.voxel_size, update=update)
            run_dir = args.work / "runs" / args.dataset / f"{name}-{update.value}"
            write_outputs(
                replay(data / f"{name}.bag", load_compartments(data / f"{name}.yaml"), "assisted", params),
                run_dir,
                ReplayOptions(),
            )
            m = evaluate_run(run_dir, data / f"{name}.yaml")[spec.scene.frame_id]
            lines.append(
                f"| {name} | {update.value} | {1e3 * m['ate_thesis_m']:.2f} | {1e3 * m['ate_true_m']:.2f} | "
                f"{100 * m['mismatch_analytic']:.1f} | {100 * m['within_voxel_analytic_interior']:.1f} |"
            )
            if name.startswith("realistic"):
                realistic[update].append(m)
            print(lines[-1], file=sys.stderr)
    lines.append("")
    for update, rows in realistic.items():
        if rows:
            ate = np.array([r["ate_thesis_m"] for r in rows]) * 1e3
            true = np.array([r["ate_true_m"] for r in rows]) * 1e3
            mis = np.array([r["mismatch_analytic"] for r in rows]) * 100
            lines.append(
                f"Realistic, {update.value}: ATE (thesis def.) mean {ate.mean():.2f} mm "
                f"[{ate.min():.2f}, {ate.max():.2f}], true ATE mean {true.mean():.2f} mm, "
                f"mismatch mean {mis.mean():.1f} %  (thesis Table 4.1 AA: 2-10 mm)"
            )
    text = "\n".join(lines)
    print(text)
    out = Path(__file__).parent / "results" / f"calibration-{args.dataset}.md"
    out.write_text(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
