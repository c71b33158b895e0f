"""`shelfscan evaluate`: score a reconstruction run against a simulated recording's truth."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from shelfscan.config import load_yaml
from shelfscan.errors import InputError
from shelfscan.evaluation import metrics
from shelfscan.io import outputs, tum
from shelfscan.sim.datasets import scene_from_yaml
from shelfscan.sim.scene import analytic_projection, edge_mask


def _load_run(folder: Path) -> tuple[dict, np.ndarray, np.ndarray, np.ndarray]:
    summary_path = folder / "summary.json"
    try:
        summary = json.loads(summary_path.read_text())
    except (OSError, json.JSONDecodeError) as err:
        raise InputError(f"{summary_path}: cannot read the run summary ({err})") from err
    try:
        D = np.load(folder / "projection.npy")
    except (OSError, ValueError) as err:
        raise InputError(f"{folder / 'projection.npy'}: cannot read ({err})") from err
    stamps, poses = tum.read_tum(folder / "trajectory.tum")
    return summary, D, stamps, poses


def run_folders(run_dir: Path) -> list[Path]:
    """A run directory holds one folder per compartment (or is itself one)."""
    if (run_dir / "summary.json").exists():
        return [run_dir]
    folders = sorted(p.parent for p in run_dir.glob("*/summary.json"))
    if not folders:
        raise InputError(f"{run_dir}: no summary.json here or in a sub-folder; is this a reconstruct --out folder?")
    return folders


def evaluate_run(run_dir: Path | str, recording_yaml: Path | str, reference: Path | str | None = None) -> dict:
    run_dir, recording_yaml = Path(run_dir), Path(recording_yaml)
    meta = load_yaml(recording_yaml)
    if not isinstance(meta, dict) or "scene" not in meta or "localisation_estimates" not in meta:
        raise InputError(f"{recording_yaml}: not a shelfscan recording description (no 'scene'/'localisation_estimates')")
    gt_stamps, gt_poses = tum.read_tum(recording_yaml.parent / meta["ground_truth"])
    scene = scene_from_yaml(meta)
    est = meta["localisation_estimates"]
    ref_D = None
    if reference is not None:
        try:
            ref_D = np.load(reference)
        except (OSError, ValueError) as err:
            raise InputError(f"{reference}: cannot read the reference projection ({err})") from err
    results = {}
    for folder in run_folders(run_dir):
        summary, D, stamps, poses = _load_run(folder)
        frame_id = summary["compartment"]["frame_id"]
        if frame_id != scene.params.frame_id:
            continue
        voxel = float(summary["parameters"]["voxel_size_m"])
        D_true = analytic_projection(scene, voxel)
        if D_true.shape != D.shape:
            raise InputError(f"{folder / 'projection.npy'}: shape {D.shape}, the recording's compartment gives {D_true.shape}")
        edges = edge_mask(scene, voxel)
        entry = {
            "frames_integrated": int(len(stamps)),
            "voxel_size_m": voxel,
            "ate_thesis_m": metrics.ate_thesis(stamps, poses, tum.parse_stamp(est["start"]["stamp"]),
                                               est["start"]["position"], tum.parse_stamp(est["end"]["stamp"]),
                                               est["end"]["position"]) if len(stamps) else float("nan"),
            "ate_true_m": metrics.ate_true(stamps, poses, gt_stamps, gt_poses),
            "mismatch_analytic": metrics.mismatch_ratio(D, D_true),
            "within_voxel_analytic_interior": metrics.within_ratio(D, D_true, voxel, exclude=edges),
            "travel_estimated_m": metrics.travel_length(poses),
            "travel_true_m": metrics.true_travel(stamps, gt_stamps, gt_poses),
        }
        if ref_D is not None:
            if ref_D.shape != D.shape:
                raise InputError(f"{reference}: shape {ref_D.shape} differs from the run's {D.shape}")
            entry["mismatch_reference"] = metrics.mismatch_ratio(D, ref_D)
        results[frame_id] = entry
        outputs.write_json(folder / "metrics.json", entry)
    if not results:
        raise InputError(f"{run_dir}: no compartment '{scene.params.frame_id}' of {recording_yaml.name} in this run")
    outputs.write_json(run_dir / "metrics.json", results)
    return results
