"""Boxes picked one by one: the sub-voxel map against the thesis's quantised one, and detection with
and without the compartment's articles, on the thesis's 28 scans and the stored-article arrangements
(flush-stack, offset-stack, mixed-articles, full-row; ideal and realistic, 640x480 at 30 Hz).

Each recording is reconstructed once per approach (Fused 4 mm, Assisted hits 4 mm); its model is
projected both ways (each projection timed, median of 5) and each map scored against the true
distances (the sub-voxel analytic map; metrics.map_error_mm: RMS and 95th percentile over the box
fronts' cells off the solids' edges that show the same surface, within 10 mm, and the share that
shows another)
and against the analytic map of its own kind. Pick success per face: from the map alone and with the articles; "fronts
apart" counts the faces whose front lies >= 2 mm from every touching face's (the map alone should part
them), "flush" the touching faces < 0.5 mm apart (reported as one region, never guessed).
Writes bench/results/articles.md.

    python bench/articles.py [--work DIR] [--only NAME ...] [--approaches fused assisted]
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from shelfscan.compartment import load_compartments
from shelfscan.config import FrontMap, UpdateRule
from shelfscan.detection.boxes import BoxFace, detect_boxes
from shelfscan.evaluation import metrics
from shelfscan.evaluation.boxes import pickable_faces, score_detection, true_faces
from shelfscan.evaluation.evaluate import Truth
from shelfscan.recon.approaches import approach
from shelfscan.recon.grid import VoxelGrid
from shelfscan.run import run_recording
from shelfscan.sim.datasets import DATASETS, ensure_recordings, recording_name
from shelfscan.sim.scene import analytic_projection, box_front_cells, edge_mask

HERE = Path(__file__).parent
ARTICLE_ARRANGEMENTS = ("flush-stack", "offset-stack", "mixed-articles", "full-row")
VOXEL_M = 0.004


def _touching(a: BoxFace, b: BoxFace, gap_m: float = 0.003) -> bool:
    return (
        a.x_min_m <= b.x_max_m + gap_m
        and b.x_min_m <= a.x_max_m + gap_m
        and a.z_min_m <= b.z_max_m + gap_m
        and b.z_min_m <= a.z_max_m + gap_m
    )


def front_separation_m(faces: list[BoxFace]) -> np.ndarray:
    """Per face: the smallest depth difference to a face it touches (inf where it touches none)."""
    out = np.full(len(faces), np.inf)
    for n, f in enumerate(faces):
        for m, g in enumerate(faces):
            if n != m and _touching(f, g):
                out[n] = min(out[n], abs(f.distance_m - g.distance_m))
    return out


def _median_ms(fn, repeats: int = 5) -> tuple[float, np.ndarray]:
    times, out = [], None
    for _ in range(repeats):
        start = time.perf_counter()
        out = fn()
        times.append((time.perf_counter() - start) * 1e3)
    return statistics.median(times), out


def _projections(model) -> dict:
    """{front_map: (ms, D)} of one model, both ways."""
    out = {}
    for front_map in (FrontMap.QUANTISED, FrontMap.SUBVOXEL):
        if model.name == "assisted":
            twin = dataclasses.replace(model.params, front_map=front_map)
            saved = (model.params, model.y_sums)
            model.params = twin
            if front_map is FrontMap.QUANTISED:
                model.y_sums = None  # the quantised map reads the counts only
            out[front_map] = _median_ms(model.projection)
            model.params, model.y_sums = saved
        else:
            saved = model.params
            model.params = dataclasses.replace(saved, front_map=front_map)
            out[front_map] = _median_ms(model.projection)
            model.params = saved
    return out


def score_maps(truth: Truth, maps: dict) -> list[dict]:
    scene = truth.scene
    compartment = scene.compartment
    grid = VoxelGrid.for_compartment(compartment, VOXEL_M)
    edges = edge_mask(scene, VOXEL_M) | ~box_front_cells(scene, VOXEL_M)  # box fronts off their edges
    exact = analytic_projection(scene, VOXEL_M, FrontMap.SUBVOXEL)
    faces_true = true_faces(scene, VOXEL_M)
    separation = front_separation_m(faces_true)
    rows = []
    for front_map, (ms, D) in maps.items():
        row = {"front_map": str(front_map), "projection_ms": ms, "true_faces": len(faces_true)}
        row.update(metrics.map_error_mm(D, exact, exclude=edges))
        row["own_error_rms_mm"] = metrics.map_error_mm(
            D, analytic_projection(scene, VOXEL_M, front_map), exclude=edges
        )["map_error_rms_mm"]
        for suffix, articles in (("alone", ()), ("articles", compartment.articles)):
            found = detect_boxes(D, grid, compartment, front_map=front_map, articles=articles)
            pickable = pickable_faces(found, faces_true)
            row[f"pickable_{suffix}"] = int(pickable.sum())
            row[f"detected_{suffix}"] = len(found)
            row[f"matched_{suffix}"] = int(sum(1 for f in found if any(f.iou(t) >= 0.5 for t in faces_true)))
            row[f"apart_{suffix}"] = (int(pickable[separation >= 0.002].sum()), int((separation >= 0.002).sum()))
            if suffix == "alone":  # regions: touching faces at one depth merged, on both sides (the map alone)
                regions = score_detection(found, scene, VOXEL_M)["regions"]
                row["regions_pickable"], row["regions"] = regions["pickable"], regions["true"]
        # the flush faces (< 0.5 mm from a touching one): from the map alone, one region or parted
        flush = separation < 0.0005
        row["flush_faces"] = int(flush.sum())
        row["flush_guessed"] = 0
        if flush.any():
            found = detect_boxes(D, grid, compartment, front_map=front_map, articles=())
            row["flush_guessed"] = int(pickable_faces(found, faces_true)[flush].sum())
        rows.append(row)
    return rows


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--work", type=Path, default=Path(tempfile.gettempdir()) / "shelfscan-calibration")
    parser.add_argument("--only", nargs="+", default=None)
    parser.add_argument("--approaches", nargs="+", default=["fused", "assisted"])
    args = parser.parse_args()
    wanted = {
        "thesis": [recording_name(*r) for r in DATASETS["thesis"].recordings],
        "picking": [recording_name(m, "left", a) for m in ("ideal", "realistic") for a in ARTICLE_ARRANGEMENTS],
    }
    sets = {
        set_name: ensure_recordings(args.work / set_name, set_name, names)
        for set_name, names in ((k, [n for n in v if not args.only or n in args.only]) for k, v in wanted.items())
        if names
    }
    results = []
    for set_name, names in sets.items():
        folder = args.work / set_name
        for name in names:
            truth = Truth.load(folder / f"{name}.yaml")
            for approach_name in args.approaches:
                values = {"voxel_size_m": VOXEL_M}
                if approach_name == "assisted":
                    values["update"] = UpdateRule.HITS
                params = approach(approach_name).params_type(**values)
                run = run_recording(
                    folder / f"{name}.bag",
                    approach=approach_name,
                    params=params,
                    compartments=load_compartments(folder / f"{name}.yaml"),
                )
                model = run.replay.aggregator.states[truth.frame_id].model
                for row in score_maps(truth, _projections(model)):
                    mode = name.split("_")[0]
                    results.append({"set": f"{set_name}, {mode}", "recording": name, "approach": approach_name, **row})
                    r = results[-1]
                    print(
                        f"{name:34s} {approach_name:8s} {r['front_map']:9s} rms {r['map_error_rms_mm']:.2f} mm "
                        f"picks {r['pickable_alone']}/{r['true_faces']} alone, "
                        f"{r['pickable_articles']}/{r['true_faces']} articles, {r['projection_ms']:.1f} ms",
                        flush=True,
                    )
    text = tabulate(results)
    (HERE / "results" / "articles.md").write_text(text)
    print(text)
    return 0


def _mean(values) -> float:
    """The mean over the recordings that have box fronts (an empty compartment has none: NaN)."""
    values = [v for v in values if np.isfinite(v)]
    return statistics.fmean(values) if values else float("nan")


def tabulate(results: list[dict]) -> str:
    lines = [
        "# Boxes picked one by one: the sub-voxel map and the articles",
        "",
        f"Machine: {platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}; command: "
        "`make bench-articles` (bench/articles.py). 4 mm; Assisted with the hits update. Pick success per face: "
        "the detected pick point within 10 mm of the true face's in x, z and depth. Precision: detections "
        "matching a true face at IoU >= 0.5. Map error: |D - true distance| (the sub-voxel analytic map) over the "
        "box fronts' cells off the solids' edges within 10 mm of it (the same surface; 'other surface': the "
        "share beyond); "
        "'vs own kind': against the analytic map of the map's own kind (the quantised map against eq. 2.13 on "
        "the true solids). Map errors are means over the recordings with box fronts (not the empty ones).",
        "",
        "| set | approach | map | runs | faces | picked, map alone | regions picked, map alone | picked, articles "
        "| precision, articles "
        "| fronts >= 2 mm apart, map alone | flush faces parted, map alone | map error RMS mm | p95 mm "
        "| other surface | RMS vs own kind mm | projection ms |",
        "|---|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    groups: dict[tuple, list] = {}
    for r in results:
        groups.setdefault((r["set"], r["approach"], r["front_map"]), []).append(r)
    for (set_name, approach_name, front_map), rows in sorted(groups.items()):
        faces = sum(r["true_faces"] for r in rows)
        alone = sum(r["pickable_alone"] for r in rows)
        arts = sum(r["pickable_articles"] for r in rows)
        detected = sum(r["detected_articles"] for r in rows)
        matched = sum(r["matched_articles"] for r in rows)
        apart = sum(r["apart_alone"][0] for r in rows), sum(r["apart_alone"][1] for r in rows)
        flush = sum(r["flush_guessed"] for r in rows), sum(r["flush_faces"] for r in rows)
        lines.append(
            f"| {set_name} | {approach_name} | {front_map} | {len(rows)} | {faces} | {100 * alone / faces:.1f} % "
            f"| {100 * sum(r['regions_pickable'] for r in rows) / max(sum(r['regions'] for r in rows), 1):.1f} % "
            f"| {100 * arts / faces:.1f} % | {100 * matched / max(detected, 1):.1f} % "
            f"| {apart[0]}/{apart[1]} ({100 * apart[0] / max(apart[1], 1):.1f} %) | {flush[0]}/{flush[1]} "
            f"| {_mean(r['map_error_rms_mm'] for r in rows):.2f} "
            f"| {_mean(r['map_error_p95_mm'] for r in rows):.2f} "
            f"| {100 * _mean(r['map_error_gross'] for r in rows):.2f} % "
            f"| {_mean(r['own_error_rms_mm'] for r in rows):.2f} "
            f"| {statistics.median(r['projection_ms'] for r in rows):.1f} |"
        )
    lines += ["", "Per recording (realistic only, sub-voxel map, picked with articles / faces):", ""]
    for r in results:
        if r["front_map"] == "subvoxel" and r["recording"].startswith("realistic"):
            lines.append(
                f"- {r['recording']} {r['approach']}: {r['pickable_articles']}/{r['true_faces']} "
                f"(map alone {r['pickable_alone']}), RMS {r['map_error_rms_mm']:.2f} mm"
            )
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    sys.exit(main())
