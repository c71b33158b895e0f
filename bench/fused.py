"""Fused beside Assisted and KinectFusion, and the ablation of its parts, on realistic scans.

    python bench/fused.py [--only NAME ...] [--voxel-size 0.004] [--work DIR]

Variants: assisted (hits), kinfu, fused without prior (starts from the tf increment, plain ICP),
fused with the prior but neither degeneracy handling nor re-anchoring, fused without re-anchoring
(anchored at the first tf pose), fused without the structure anchor (tf re-anchoring only), fused
whose structure anchor ignores what the depth constrained (unweighted), fused whose degeneracy test
is the Hessian's eigenvalues alone (no facing-surface rule), fused with the optional motion model
(the sensor moves in the shelf's vertical plane), fused with KinectFusion's full
truncation band behind the surface, fused without the structure prior for
unobserved cells, and full fused. Per recording: true ATE, travel ratio, mismatch against the
analytic projection, median ms per frame; then the means. Simulates the thesis data set's
realistic recordings into --work if missing. Writes bench/results/fused-ablation.md.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
from pathlib import Path

import numpy as np

from shelfscan.compartment import load_compartments
from shelfscan.config import AssistedParams, FusedParams, KinfuParams, ReplayOptions, UpdateRule
from shelfscan.evaluation.evaluate import evaluate_run
from shelfscan.replay import replay
from shelfscan.run import write_outputs
from shelfscan.sim.datasets import DATASETS, ensure_recordings, recording_name


def variants(voxel: float) -> dict:
    return {
        "assisted": ("assisted", AssistedParams(voxel_size_m=voxel, update=UpdateRule.HITS)),
        "kinfu": ("kinfu", KinfuParams(voxel_size_m=voxel)),
        "fused, no prior": (
            "fused",
            FusedParams(
                voxel_size_m=voxel, use_prior=False, degeneracy_handling=False, reanchor=False, structure_anchor=False
            ),
        ),
        "fused, prior only": (
            "fused",
            FusedParams(voxel_size_m=voxel, degeneracy_handling=False, reanchor=False, structure_anchor=False),
        ),
        "fused, no re-anchoring": ("fused", FusedParams(voxel_size_m=voxel, reanchor=False, structure_anchor=False)),
        "fused, no structure anchor": ("fused", FusedParams(voxel_size_m=voxel, structure_anchor=False)),
        "fused, structure anchor unweighted": (
            "fused",
            FusedParams(voxel_size_m=voxel, structure_weight_by_constraint=False),
        ),
        "fused, eigenvalues alone find degeneracy": ("fused", FusedParams(voxel_size_m=voxel, facing_min_fraction=0.0)),
        "fused + plane motion model": ("fused", FusedParams(voxel_size_m=voxel, plane_motion_prior=True)),
        "fused, full band behind": ("fused", FusedParams(voxel_size_m=voxel, truncation_behind_fraction=1.0)),
        "fused, no structure prior": ("fused", FusedParams(voxel_size_m=voxel, structure_prior=False)),
        "fused": ("fused", FusedParams(voxel_size_m=voxel)),
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--only", nargs="+", metavar="NAME")
    parser.add_argument("--voxel-size", type=float, default=0.004)
    parser.add_argument("--work", type=Path, default=Path(tempfile.gettempdir()) / "shelfscan-calibration")
    args = parser.parse_args()
    data = args.work / "thesis"
    names = ensure_recordings(
        data, "thesis", args.only or [recording_name(*r) for r in DATASETS["thesis"].recordings if r[0] == "realistic"]
    )
    table = {label: [] for label in variants(args.voxel_size)}
    lines = [
        f"Realistic scans, {args.voxel_size * 1e3:g} mm voxels (`python bench/fused.py`)",
        "",
        "| recording | variant | true ATE mm | travel ratio | mismatch % | ms/frame |",
        "|---|---|---:|---:|---:|---:|",
    ]
    for name in names:
        for label, (approach, params) in variants(args.voxel_size).items():
            result = replay(data / f"{name}.bag", load_compartments(data / f"{name}.yaml"), approach, params)
            run_dir = args.work / "fused-runs" / f"{name}-{label.replace(' ', '_').replace(',', '')}"
            write_outputs(result, run_dir, ReplayOptions())
            m = evaluate_run(run_dir, data / f"{name}.yaml")["shelf_1_c2"]
            state = result.aggregator.states["shelf_1_c2"]
            ms = statistics.median(state.integrate_s) * 1e3 if state.integrate_s else float("nan")
            row = {
                "ate": m["ate_true_m"] * 1e3,
                "travel": m["travel_estimated_m"] / m["travel_true_m"],
                "mismatch": m["mismatch_analytic"] * 100,
                "ms": ms,
            }
            table[label].append(row)
            lines.append(
                f"| {name} | {label} | {row['ate']:.2f} | {row['travel']:.4f} | {row['mismatch']:.2f} | "
                f"{row['ms']:.0f} |"
            )
            print(lines[-1], file=sys.stderr, flush=True)
    lines += [
        "",
        "| variant | mean true ATE mm | worst travel error % | mean mismatch % | median ms/frame |",
        "|---|---:|---:|---:|---:|",
    ]
    for label, rows in table.items():
        lines.append(
            f"| {label} | {np.mean([r['ate'] for r in rows]):.2f} | "
            f"{100 * max(abs(r['travel'] - 1) for r in rows):.2f} | "
            f"{np.mean([r['mismatch'] for r in rows]):.2f} | {np.median([r['ms'] for r in rows]):.0f} |"
        )
    text = "\n".join(lines)
    print(text)
    (Path(__file__).parent / "results" / "fused-ablation.md").write_text(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
