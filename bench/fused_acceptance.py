"""Issue #6's acceptance runs: Fused beside both Assisted update rules on all 28 thesis recordings.

    python bench/fused_acceptance.py [--work DIR] [--workers N]

Runs the built-in sweep grid `fused` (4 mm, no downsampling) into WORK/fused.sqlite (finished runs
are kept, so a second call only reports), simulating the thesis data set into WORK/thesis if
missing. Prints per recording the true ATE of Assisted and Fused, the mismatch against the analytic
projection of Assisted (binary, hits) and Fused, and Fused's travel ratio; then the means and the
acceptance checks. Writes bench/results/fused-thesis.md.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import numpy as np

from shelfscan.sim.datasets import DATASETS, recording_name, simulate_dataset
from shelfscan.sweep.runner import run_sweep
from shelfscan.sweep.store import Store


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--work", type=Path, default=Path(tempfile.gettempdir()) / "shelfscan-calibration")
    parser.add_argument("--workers", type=int)
    args = parser.parse_args()
    data = args.work / "thesis"
    names = [recording_name(*r) for r in DATASETS["thesis"].recordings]
    missing = [n for n in names if not (data / f"{n}.yaml").exists()]
    if missing:
        simulate_dataset(data, "thesis", only=missing)
    db = args.work / "fused.sqlite"
    run_sweep(data, db, "fused", workers=args.workers)
    runs = {}
    for row in Store(db).rows():
        if row["status"] == "ok" and not row.get("tf_drift_z_m_per_s"):
            variant = row["approach"] + (f" {row['param_update']}" if row["approach"] == "assisted" else "")
            runs.setdefault(row["recording"], {})[variant] = row
    lines = ["Fused beside Assisted on the 28 thesis recordings, 4 mm, no downsampling "
             "(`python bench/fused_acceptance.py`, grid `fused`).", ""]
    for mode in ("realistic", "ideal"):
        lines += [f"**{mode}**", "", "| recording | Assisted true ATE mm | Fused true ATE mm | mismatch % Assisted binary "
                  "| Assisted hits | Fused | Fused travel ratio |", "|---|---:|---:|---:|---:|---:|---:|"]
        picked = [(name, runs[name]) for name in names if name.startswith(mode) and len(runs.get(name, {})) == 3]
        for name, r in picked:
            a, h, f = r["assisted binary"], r["assisted hits"], r["fused"]
            lines.append(f"| {name} | {1e3 * a['ate_true_m']:.2f} | {1e3 * f['ate_true_m']:.2f} | "
                         f"{100 * a['mismatch_analytic']:.2f} | {100 * h['mismatch_analytic']:.2f} | "
                         f"{100 * f['mismatch_analytic']:.2f} | {f['travel_estimated_m'] / f['travel_true_m']:.4f} |")
        if not picked:
            continue
        mean = lambda key, variant: np.mean([r[variant][key] for _, r in picked])  # noqa: E731
        worse = [n for n, r in picked if r["fused"]["ate_true_m"] > 1.1 * r["assisted binary"]["ate_true_m"]]
        travel = max(abs(r["fused"]["travel_estimated_m"] / r["fused"]["travel_true_m"] - 1) for _, r in picked)
        lines += ["", f"Mean true ATE: Assisted {1e3 * mean('ate_true_m', 'assisted binary'):.2f} mm, Fused "
                  f"{1e3 * mean('ate_true_m', 'fused'):.2f} mm (ratio "
                  f"{mean('ate_true_m', 'fused') / mean('ate_true_m', 'assisted binary'):.2f}); mean mismatch: "
                  f"Assisted binary {100 * mean('mismatch_analytic', 'assisted binary'):.2f} %, hits "
                  f"{100 * mean('mismatch_analytic', 'assisted hits'):.2f} %, Fused "
                  f"{100 * mean('mismatch_analytic', 'fused'):.2f} %; recordings where Fused's ATE exceeds "
                  f"Assisted's by > 10 %: {len(worse)}{' (' + ', '.join(worse) + ')' if worse else ''}; worst Fused "
                  f"travel error {100 * travel:.2f} %.", ""]
    text = "\n".join(lines)
    print(text)
    (Path(__file__).parent / "results" / "fused-thesis.md").write_text(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
