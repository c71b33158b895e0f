"""Pick success over the thesis's 28 scans: bench/fused_whole_grid.yaml (Fused, Assisted-hits) and
bench/pick_grid.yaml (Assisted-binary, KinectFusion at 4 and 5 mm) swept into one store, then
tabulated by approach, voxel size and downsampling, and by the thesis's ATE < 5 cm class. Writes
bench/results/pick-grid.md; `shelfscan report STORE --out DIR` shows the same beside the thesis.

    python bench/pick_grid.py [--db STORE] [--work DIR] [--tabulate-only | --rescore]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sqlite3
import sys
import tempfile
import time
from pathlib import Path

from shelfscan.sim.datasets import ensure_recordings
from shelfscan.sweep.runner import run_sweep

HERE = Path(__file__).parent
GRIDS = (HERE / "fused_whole_grid.yaml", HERE / "pick_grid.yaml")


def _approach_label(approach: str, params: dict) -> str:
    return f"{approach} ({params['update']})" if approach == "assisted" else approach


def tabulate(db: Path) -> str:
    with sqlite3.connect(db) as con:
        rows = con.execute(
            "SELECT approach, params_json, downsample, pick_success, region_pick_success, box_recall, "
            "box_precision, ate_true_m, pick_success_articles FROM runs "
            "WHERE status = 'ok' AND pick_success IS NOT NULL"
        ).fetchall()
    groups: dict[tuple, list] = {}
    for approach, params_json, downsample, *scores in rows:
        params = json.loads(params_json)
        key = (
            f"{_approach_label(approach, params)}, {params.get('front_map', 'quantised')}",
            params["voxel_size_m"],
            downsample,
        )
        groups.setdefault(key, []).append(scores)
    lines = [
        "| approach, map | voxel | downsampling | runs | pick success, faces | pick success, regions | recall "
        "| precision | pick success, faces, with articles |",
        "|---|---|---|---:|---:|---:|---:|---:|---:|",
    ]
    for (label, voxel, downsample), scores in sorted(groups.items()):
        means = [sum(s[n] for s in scores) / len(scores) for n in range(4)]
        with_articles = [s[5] for s in scores if s[5] is not None]
        articles = f"{100 * sum(with_articles) / len(with_articles):.1f} %" if with_articles else "–"
        lines.append(
            f"| {label} | {voxel * 1e3:g} mm | 1 in {downsample} | {len(scores)} | "
            + " | ".join(f"{100 * m:.1f} %" for m in means)
            + f" | {articles} |"
        )
    lines += ["", "| approach | runs | mean pick success | mean pick success, regions |", "|---|---:|---:|---:|"]
    by_approach: dict[str, list] = {}
    for (label, _, _), scores in groups.items():
        by_approach.setdefault(label, []).extend(scores)
    for label, scores in sorted(by_approach.items()):
        lines.append(
            f"| {label} | {len(scores)} | {100 * sum(s[0] for s in scores) / len(scores):.1f} % | "
            f"{100 * sum(s[1] for s in scores) / len(scores):.1f} % |"
        )
    lines += ["", "| true ATE class | runs | mean pick success | runs picking every box |", "|---|---:|---:|---:|"]
    all_scores = [s for scores in groups.values() for s in scores if s[4] is not None]  # s[4]: true ATE
    for name, test in (("< 5 cm", lambda a: a < 0.05), (">= 5 cm", lambda a: a >= 0.05)):
        members = [s for s in all_scores if test(s[4])]
        if members:
            lines.append(
                f"| {name} | {len(members)} | {100 * sum(s[0] for s in members) / len(members):.1f} % | "
                f"{100 * sum(s[0] >= 1.0 for s in members) / len(members):.1f} % |"
            )
    return "\n".join(lines)


def rescore(db: Path, data: Path) -> int:
    """Run today's detector again on every run's stored projection (STORE.artefacts/KEY/FRAME/
    projection.npy) and rewrite the store's detection columns: a detector change needs no new
    reconstructions. Returns the runs rescored."""
    import numpy as np

    from shelfscan.config import FrontMap
    from shelfscan.evaluation.evaluate import Truth, box_scores

    truths: dict[str, Truth] = {}
    artefacts = db.with_suffix(".artefacts")
    with sqlite3.connect(db) as con:
        runs = con.execute("SELECT key, recording, params_json FROM runs WHERE status = 'ok'").fetchall()
        for key, recording, params_json in runs:
            truth = truths.setdefault(recording, Truth.load(data / f"{recording}.yaml"))
            D = np.load(artefacts / key / truth.frame_id / "projection.npy")
            params = json.loads(params_json)
            front_map = FrontMap(params.get("front_map", FrontMap.QUANTISED.value))
            scores = box_scores(truth, D, params["voxel_size_m"], front_map=front_map)
            columns = ("box_precision", "box_recall", "pick_success", "region_recall", "region_pick_success")
            columns += tuple(
                f"{c}_articles" for c in ("box_precision", "box_recall", "pick_success", "region_pick_success")
            )
            con.execute(
                f"UPDATE runs SET {', '.join(f'{c} = ?' for c in columns)} WHERE key = ?",
                (*(scores[c] for c in columns), key),
            )
    return len(runs)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--work", type=Path, default=Path(tempfile.gettempdir()) / "shelfscan-calibration")
    parser.add_argument("--db", type=Path, default=Path(tempfile.gettempdir()) / "shelfscan-pick-grid.sqlite")
    parser.add_argument("--tabulate-only", action="store_true", help="only tabulate an existing store")
    parser.add_argument(
        "--rescore", action="store_true", help="run the detector again on the store's projections, then tabulate"
    )
    args = parser.parse_args()
    seconds = None
    if args.rescore:
        print(f"rescored {rescore(args.db, (args.work / 'thesis').resolve())} runs", file=sys.stderr)
    elif not args.tabulate_only:
        data = (args.work / "thesis").resolve()
        ensure_recordings(data, "thesis")
        start = time.perf_counter()
        for grid in GRIDS:
            run_sweep(data, args.db, grid, dask_local=2)
        seconds = time.perf_counter() - start
    table = tabulate(args.db)
    took = f" Swept in {seconds / 60:.1f} min on 2 Dask workers." if seconds else ""
    text = (
        "# Pick success over the thesis's 28 scans\n\n"
        f"Machine: {platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}; command: "
        "`make bench-pick-grid` (bench/pick_grid.py: bench/fused_whole_grid.yaml and bench/pick_grid.yaml into "
        f"one store).{took} Pick success: true faces whose detected pick point lies within 10 mm in x, z and "
        "depth (regions: touching same-depth faces merged, as the map cannot part them).\n\n" + table + "\n"
    )
    (HERE / "results" / "pick-grid.md").write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
