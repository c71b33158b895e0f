"""Issue #6 over the whole thesis grid: Fused beside Assisted (hits) at every voxel size and
downsampling rate, on all 28 recordings.

    python bench/fused_whole_grid.py [--work DIR] [--db FILE] [--workers N]

Runs the grid bench/fused_whole_grid.yaml (896 runs) into a store (default WORK/whole.sqlite;
finished runs are kept, so a second call only reports), simulating the thesis data set into
WORK/thesis if missing. Prints, and writes to bench/results/fused-whole-grid.md, per setting:
realistic: mean true ATE of both and their ratio, the worst single recording's ratio, mean
mismatch against the analytic projection, the travel error of the empty recordings, and the
recordings where Fused is more than 10 % worse than Assisted; ideal: mean true ATE of both, the
largest excess of Fused over Assisted on one recording (against one voxel), mismatch and the empty
recordings' travel error.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import numpy as np

from shelfscan.sim.datasets import ensure_recordings
from shelfscan.sweep.runner import run_sweep
from shelfscan.sweep.store import Store

GRID = Path(__file__).parent / "fused_whole_grid.yaml"
WORSE_BY = 1.1  # issue #6: on no recording worse than Assisted by more than 10 %


def _settings(rows: list[dict], mode: str):
    """{(voxel, downsample): {recording: (assisted row, fused row)}} of the mode's recordings, both ok;
    and the failed runs per setting."""
    by: dict[tuple, dict] = {}
    for r in rows:
        if r["mode"] == mode:
            by.setdefault((r["param_voxel_size_m"], r["downsample"]), {}).setdefault(r["recording"], {})[
                r["approach"]
            ] = r
    for setting in sorted(by):
        runs = by[setting]
        failed = sum(r["status"] != "ok" for v in runs.values() for r in v.values())
        ok = {
            name: (v["assisted"], v["fused"])
            for name, v in runs.items()
            if v.get("assisted", {}).get("status") == "ok" and v.get("fused", {}).get("status") == "ok"
        }
        if ok:
            yield setting, ok, failed


def _travel_error(row: dict) -> float:
    return 100 * abs(row["travel_estimated_m"] / row["travel_true_m"] - 1)


def _empty_travel(ok: dict) -> str:
    return ", ".join(f"{_travel_error(ok[n][1]):.2f}" for n in sorted(ok) if n.endswith("_empty"))


def summarise_ideal(rows: list[dict]) -> list[str]:
    lines = [
        "| voxel mm | downsample | Assisted ATE mm | Fused ATE mm | largest excess over Assisted mm | "
        "Fused mismatch % | Assisted hits mismatch % | empty travel err % (left, right) | failed | "
        "recordings beyond one voxel |",
        "|---:|---:|---:|---:|---:|---:|---:|---:|---:|---|",
    ]
    for (voxel, ds), ok, failed in _settings(rows, "ideal"):
        A = 1e3 * np.mean([a["ate_true_m"] for a, _ in ok.values()])
        F = 1e3 * np.mean([f["ate_true_m"] for _, f in ok.values()])
        excess = {n: f["ate_true_m"] - a["ate_true_m"] for n, (a, f) in ok.items()}
        beyond = [f"{n} (+{1e3 * e:.2f} mm)" for n, e in sorted(excess.items()) if e > voxel]
        mismatch = 100 * np.mean([f["mismatch_analytic"] for _, f in ok.values()])
        assisted_mismatch = 100 * np.mean([a["mismatch_analytic"] for a, _ in ok.values()])
        lines.append(
            f"| {voxel * 1e3:g} | {ds} | {A:.2f} | {F:.2f} | {1e3 * max(excess.values()):.2f} | "
            f"{mismatch:.2f} | {assisted_mismatch:.2f} | {_empty_travel(ok)} | {failed} | "
            f"{', '.join(beyond) or '-'} |"
        )
    return lines


def summarise(rows: list[dict]) -> list[str]:
    lines = [
        "| voxel mm | downsample | Assisted ATE mm | Fused ATE mm | ratio | worst recording ratio | "
        "Fused mismatch % | Assisted hits mismatch % | empty travel err % (left, right) | failed | "
        f"recordings > {WORSE_BY}x Assisted |",
        "|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---|",
    ]
    means = []
    for (voxel, ds), ok, failed in _settings(rows, "realistic"):
        A = 1e3 * np.mean([a["ate_true_m"] for a, _ in ok.values()])
        F = 1e3 * np.mean([f["ate_true_m"] for _, f in ok.values()])
        worst = max(f["ate_true_m"] / a["ate_true_m"] for a, f in ok.values())
        mismatch = 100 * np.mean([f["mismatch_analytic"] for _, f in ok.values()])
        assisted_mismatch = 100 * np.mean([a["mismatch_analytic"] for a, _ in ok.values()])
        empty = _empty_travel(ok)
        worse = [
            f"{n} ({1e3 * f['ate_true_m']:.2f} vs {1e3 * a['ate_true_m']:.2f} mm)"
            for n, (a, f) in sorted(ok.items())
            if f["ate_true_m"] > WORSE_BY * a["ate_true_m"]
        ]
        means.append((A, F, mismatch))
        lines.append(
            f"| {voxel * 1e3:g} | {ds} | {A:.2f} | {F:.2f} | {F / A:.2f} | {worst:.2f} | {mismatch:.2f} | "
            f"{assisted_mismatch:.2f} | {empty} | {failed} | {', '.join(worse) or '-'} |"
        )
    m = np.array(means)
    lines += [
        "",
        f"Over all {len(m)} settings: mean Assisted true ATE {m[:, 0].mean():.2f} mm, Fused "
        f"{m[:, 1].mean():.2f} mm ({m[:, 1].mean() / m[:, 0].mean():.2f}x), Fused mismatch {m[:, 2].mean():.2f} %.",
    ]
    return lines


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--work", type=Path, default=Path(tempfile.gettempdir()) / "shelfscan-calibration")
    parser.add_argument("--db", type=Path, help="the results store (default WORK/whole.sqlite)")
    parser.add_argument("--workers", type=int)
    args = parser.parse_args()
    data = args.work / "thesis"
    ensure_recordings(data, "thesis")
    db = args.db or args.work / "whole.sqlite"
    result = run_sweep(data, db, GRID, workers=args.workers)
    rows = Store(db).rows()
    lines = (
        [
            f"Fused beside Assisted (hits) over the thesis grid's voxel sizes and downsampling rates, all 28 "
            f"recordings (`python bench/fused_whole_grid.py`, grid bench/{GRID.name}; last call: {result.ran} "
            f"runs, {result.failed} failed, {result.wall_s:.0f} s on this machine). Means over the recordings "
            "per setting; 'worst recording ratio' is the largest Fused/Assisted true ATE of one recording.",
            "",
            "**realistic** (14 recordings)",
            "",
        ]
        + summarise(rows)
        + ["", "**ideal** (14 recordings)", ""]
        + summarise_ideal(rows)
    )
    print("\n".join(lines))
    (Path(__file__).parent / "results" / "fused-whole-grid.md").write_text("\n".join(lines) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
