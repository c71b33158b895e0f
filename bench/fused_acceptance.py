"""Issue #6's acceptance runs: Fused beside both Assisted update rules on all 28 thesis recordings,
and every approach under an artificial tf drift (Fig. 4.7).

    python bench/fused_acceptance.py [--work DIR] [--db FILE] [--workers N]

Runs the built-in sweep grids `fused` (4 mm, no downsampling) and `drift` into one store (default
WORK/fused.sqlite; finished runs are kept, so a second call only reports), simulating the thesis
data set into WORK/thesis if missing. Prints per recording the true ATE of Assisted and Fused, the
mismatch against the analytic projection of Assisted (binary, hits) and Fused, and Fused's travel
ratio; the means and the acceptance checks; then mean true ATE per approach and drift rate.
Writes bench/results/fused-thesis.md.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import numpy as np

from shelfscan.sim.datasets import ensure_recordings
from shelfscan.sweep.grid import GRIDS
from shelfscan.sweep.runner import run_sweep
from shelfscan.sweep.store import Store


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--work", type=Path, default=Path(tempfile.gettempdir()) / "shelfscan-calibration")
    parser.add_argument("--db", type=Path, help="the results store (default WORK/fused.sqlite)")
    parser.add_argument("--workers", type=int)
    args = parser.parse_args()
    data = args.work / "thesis"
    names = ensure_recordings(data, "thesis")
    db = args.db or args.work / "fused.sqlite"
    run_sweep(data, db, "fused", workers=args.workers)
    run_sweep(data, db, "drift", workers=args.workers)
    rows = Store(db).rows()
    runs = {}
    for row in rows:
        if row["status"] == "ok" and not row.get("tf_drift_z_m_per_s"):
            variant = row["approach"] + (f" {row['param_update']}" if row["approach"] == "assisted" else "")
            runs.setdefault(row["recording"], {})[variant] = row
    lines = [
        "Fused beside Assisted on the 28 thesis recordings, 4 mm, no downsampling "
        "(`python bench/fused_acceptance.py`, grid `fused`).",
        "",
    ]
    for mode in ("realistic", "ideal"):
        lines += [
            f"**{mode}**",
            "",
            "| recording | Assisted true ATE mm | Fused true ATE mm | mismatch % Assisted binary "
            "| Assisted hits | Fused | Fused travel ratio |",
            "|---|---:|---:|---:|---:|---:|---:|",
        ]
        wanted = {"assisted binary", "assisted hits", "fused"}
        picked = [(name, runs[name]) for name in names if name.startswith(mode) and wanted <= set(runs.get(name, {}))]
        for name, r in picked:
            a, h, f = r["assisted binary"], r["assisted hits"], r["fused"]
            lines.append(
                f"| {name} | {1e3 * a['ate_true_m']:.2f} | {1e3 * f['ate_true_m']:.2f} | "
                f"{100 * a['mismatch_analytic']:.2f} | {100 * h['mismatch_analytic']:.2f} | "
                f"{100 * f['mismatch_analytic']:.2f} | {f['travel_estimated_m'] / f['travel_true_m']:.4f} |"
            )
        if not picked:
            continue
        mean = lambda key, variant: np.mean([r[variant][key] for _, r in picked])  # noqa: E731
        worse = [n for n, r in picked if r["fused"]["ate_true_m"] > 1.1 * r["assisted binary"]["ate_true_m"]]
        excess = max(r["fused"]["ate_true_m"] - r["assisted binary"]["ate_true_m"] for _, r in picked)
        travel = max(abs(r["fused"]["travel_estimated_m"] / r["fused"]["travel_true_m"] - 1) for _, r in picked)
        check = (
            f"recordings where Fused's ATE exceeds Assisted's by > 10 %: {len(worse)}"
            f"{' (' + ', '.join(worse) + ')' if worse else ''}"
            if mode == "realistic"
            else f"largest excess of Fused's ATE over Assisted's {1e3 * excess:.2f} mm (one voxel: 4 mm)"
        )
        lines += [
            "",
            f"Mean true ATE: Assisted {1e3 * mean('ate_true_m', 'assisted binary'):.2f} mm, Fused "
            f"{1e3 * mean('ate_true_m', 'fused'):.2f} mm; mean mismatch: "
            f"Assisted binary {100 * mean('mismatch_analytic', 'assisted binary'):.2f} %, hits "
            f"{100 * mean('mismatch_analytic', 'assisted hits'):.2f} %, Fused "
            f"{100 * mean('mismatch_analytic', 'fused'):.2f} %; {check}; worst Fused "
            f"travel error {100 * travel:.2f} %.",
            "",
        ]
    drift = {}
    for row in rows:
        if (
            row["status"] == "ok"
            and row["recording"] in GRIDS["drift"]["recordings"]
            and row["param_voxel_size_m"] == 0.004
        ):
            if row["approach"] == "assisted" and row["param_update"] != "binary":
                continue
            drift.setdefault(row["approach"], {}).setdefault(row.get("tf_drift_z_m_per_s") or 0.0, {})[
                row["recording"]
            ] = row
    rates = sorted({rate for by_rate in drift.values() for rate in by_rate})
    lines += [
        f"**tf drift in z (Fig. 4.7)**: mean true ATE mm over {', '.join(GRIDS['drift']['recordings'])}",
        "",
        "| approach | " + " | ".join(f"{1e3 * r:g} mm/s" for r in rates) + " |",
        "|---|" + "---:|" * len(rates),
    ]
    for approach, by_rate in drift.items():
        cells = [
            f"{1e3 * np.mean([r['ate_true_m'] for r in by_rate[rate].values()]):.1f}" if rate in by_rate else "–"
            for rate in rates
        ]
        lines.append(f"| {approach} | " + " | ".join(cells) + " |")
    text = "\n".join(lines)
    print(text)
    (Path(__file__).parent / "results" / "fused-thesis.md").write_text(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
