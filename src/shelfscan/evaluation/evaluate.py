"""Scoring a run against a simulated recording's truth: in memory (score, what run_recording and
the sweep call) or from a run's folder (evaluate_run, what `shelfscan evaluate` calls)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from shelfscan.config import DetectParams, FrontMap
from shelfscan.detection.boxes import detect_boxes
from shelfscan.errors import InputError
from shelfscan.evaluation import metrics
from shelfscan.evaluation.boxes import score_detection
from shelfscan.files import load_yaml
from shelfscan.io import outputs, tum
from shelfscan.io.tum_rgbd import TUM_REGION, is_tum_folder
from shelfscan.recon.grid import VoxelGrid
from shelfscan.sim.datasets import scene_from_yaml
from shelfscan.sim.scene import Scene, analytic_projection, box_front_cells, edge_mask


@dataclass(frozen=True)
class Truth:
    """What a simulated recording's NAME.yaml and NAME.gt.tum know: the scene, the true trajectory
    and the localisation's start and end estimates (the thesis's ATE reference)."""

    path: Path
    scene: Scene
    gt_stamps_ns: np.ndarray
    gt_poses: np.ndarray
    estimates: dict
    bag: str | None = None  # the recording's bag (file or folder name), which a run's summary names

    @classmethod
    def load(cls, recording_yaml: Path | str) -> Truth:
        recording_yaml = Path(recording_yaml)
        meta = load_yaml(recording_yaml)
        required = ("scene", "localisation_estimates", "ground_truth")
        missing = [key for key in required if not isinstance(meta, dict) or key not in meta]
        if missing:
            raise InputError(f"{recording_yaml}: not a shelfscan recording description (no '{missing[0]}')")
        estimates = meta["localisation_estimates"]
        try:
            scene = scene_from_yaml(meta)
            for end in ("start", "end"):
                tum.parse_stamp(str(estimates[end]["stamp"]))
                if len(estimates[end]["position"]) != 3:
                    raise ValueError(f"localisation_estimates.{end}.position: expected x, y, z")
        except (KeyError, TypeError, ValueError, IndexError) as err:
            raise InputError(
                f"{recording_yaml}: scene or localisation estimates malformed ({type(err).__name__}: {err})"
            ) from None
        gt_stamps, gt_poses = tum.read_tum(recording_yaml.parent / str(meta["ground_truth"]))
        return cls(recording_yaml, scene, gt_stamps, gt_poses, estimates, meta.get("bag"))

    @property
    def frame_id(self) -> str:
        return self.scene.params.frame_id


def score(
    truth: Truth,
    D: np.ndarray,
    stamps_ns: np.ndarray,
    poses: np.ndarray,
    voxel_size_m: float,
    reference: np.ndarray | None = None,
    where: str = "projection",
    front_map: FrontMap = FrontMap.SUBVOXEL,
) -> dict:
    """The thesis's scores (§3.4) and ours of one compartment's projection (of the kind front_map
    names, scored against the analytic map of that kind) and trajectory."""
    exact = analytic_projection(truth.scene, voxel_size_m, FrontMap.SUBVOXEL)  # the true distances
    D_true = exact if front_map is FrontMap.SUBVOXEL else analytic_projection(truth.scene, voxel_size_m, front_map)
    edges = edge_mask(truth.scene, voxel_size_m)
    if D_true.shape != D.shape:
        raise InputError(f"{where}: shape {D.shape}, the recording's compartment gives {D_true.shape}")
    est = truth.estimates
    entry = {
        "frames_integrated": int(len(stamps_ns)),
        "voxel_size_m": voxel_size_m,
        "ate_thesis_m": metrics.ate_thesis(
            stamps_ns,
            poses,
            tum.parse_stamp(est["start"]["stamp"]),
            est["start"]["position"],
            tum.parse_stamp(est["end"]["stamp"]),
            est["end"]["position"],
        )
        if len(stamps_ns)
        else float("nan"),
        "ate_true_m": metrics.ate_true(stamps_ns, poses, truth.gt_stamps_ns, truth.gt_poses),
        "ate_aligned_m": metrics.ate_aligned(stamps_ns, poses, truth.gt_stamps_ns, truth.gt_poses),
        "front_map": str(front_map),
        "mismatch_analytic": metrics.mismatch_ratio(D, D_true),
        # where the map puts the box fronts against their true distances (either kind of map)
        **metrics.map_error_mm(D, exact, exclude=edges | ~box_front_cells(truth.scene, voxel_size_m)),
        "within_voxel_analytic_interior": metrics.within_ratio(D, D_true, voxel_size_m, exclude=edges),
        "travel_estimated_m": metrics.travel_length(poses),
        "travel_true_m": metrics.true_travel(stamps_ns, truth.gt_stamps_ns, truth.gt_poses),
    }
    entry.update(box_scores(truth, D, voxel_size_m, front_map=front_map))
    if reference is not None:
        if reference.shape != D.shape:
            raise InputError(f"reference projection: shape {reference.shape} differs from the run's {D.shape}")
        entry["mismatch_reference"] = metrics.mismatch_ratio(D, reference)
    return entry


def box_scores(
    truth: Truth,
    D: np.ndarray,
    voxel_size_m: float,
    params: DetectParams = DetectParams(),
    *,
    front_map: FrontMap = FrontMap.SUBVOXEL,
) -> dict:
    """The reference detector on the map, scored against the scene's visible faces, from the map
    alone and with the compartment's articles: the sweep's columns (box_precision, box_recall,
    pick_success, region_*; *_articles) and the whole records ("boxes", "boxes_articles")."""
    compartment = truth.scene.compartment
    grid = VoxelGrid.for_compartment(compartment, voxel_size_m)
    out = {}
    for suffix, articles in (("", ()), ("_articles", compartment.articles)):
        faces_found = detect_boxes(D, grid, compartment, params, front_map=front_map, articles=articles)
        scores = score_detection(faces_found, truth.scene, voxel_size_m, params)
        faces, regions = scores["faces"], scores["regions"]
        out.update(
            {
                f"box_precision{suffix}": faces["precision"],
                f"box_recall{suffix}": faces["recall"],
                f"pick_success{suffix}": faces["pick_success"],
                f"region_recall{suffix}": regions["recall"],
                f"region_pick_success{suffix}": regions["pick_success"],
                f"boxes{suffix}": scores,
            }
        )
    return out


def load_reference(path: Path | str | None) -> np.ndarray | None:
    if path is None:
        return None
    try:
        return np.load(path)
    except (OSError, ValueError) as err:
        raise InputError(f"{path}: cannot read the reference projection ({err})") from err


def _load_run(folder: Path) -> tuple[dict, np.ndarray, np.ndarray, np.ndarray]:
    summary = outputs.read_json(folder / "summary.json")
    try:
        D = np.load(folder / "projection.npy")
    except (OSError, ValueError) as err:
        raise InputError(f"{folder / 'projection.npy'}: cannot read ({err})") from err
    stamps, poses = tum.read_tum(folder / "trajectory.tum")
    return summary, D, stamps, poses


def plot_trajectory(path: Path, truth: Truth, stamps: np.ndarray, poses: np.ndarray, entry: dict) -> None:
    """trajectory.png: the estimate against the truth at the estimate's stamps (those the truth has)."""
    i, j = tum.associate(stamps, truth.gt_stamps_ns)
    if not len(i):
        return
    outputs.save_trajectory_png(
        path,
        stamps[i],
        poses[i, :3, 3],
        truth.gt_poses[j, :3, 3],
        title=f"{truth.path.stem}: true ATE {entry['ate_true_m'] * 1e3:.1f} mm over {len(i)} images",
    )


def run_front_map(summary: dict, where: Path) -> FrontMap:
    """The kind of map a run wrote (runs from before the sub-voxel map have no field: quantised)."""
    value = (summary.get("parameters") or {}).get("front_map", FrontMap.QUANTISED.value)
    try:
        return FrontMap(value)
    except ValueError:
        raise InputError(f"{where}: parameters.front_map: {value!r} is none of {[m.value for m in FrontMap]}") from None


def run_folders(run_dir: Path) -> list[Path]:
    """A run directory holds one folder per compartment (or is itself one)."""
    if (run_dir / "summary.json").exists():
        return [run_dir]
    folders = sorted(p.parent for p in run_dir.glob("*/summary.json"))
    if not folders:
        raise InputError(f"{run_dir}: no summary.json here or in a sub-folder; is this a reconstruct --out folder?")
    return folders


def tum_scores(folder: Path, stamps_ns: np.ndarray, poses: np.ndarray) -> dict | None:
    """A trajectory against a TUM RGB-D folder's groundtruth.txt (metrics.trajectory_scores; None
    where the folder has none)."""
    if not (folder / "groundtruth.txt").exists():
        return None
    gt_stamps, gt_poses = tum.read_tum(folder / "groundtruth.txt")
    return metrics.trajectory_scores(stamps_ns, poses, gt_stamps, gt_poses)


def evaluate_run(run_dir: Path | str, recording_yaml: Path | str, reference: Path | str | None = None) -> dict:
    """Score a run's folder against a simulated recording's NAME.yaml (or a TUM RGB-D folder's
    ground truth: its trajectory alone); writes metrics.json per compartment and for the run."""
    run_dir = Path(run_dir)
    if is_tum_folder(Path(recording_yaml)):
        folder = Path(recording_yaml)
        entry = tum_scores(folder, *tum.read_tum(run_dir / "trajectory.tum"))
        if entry is None:
            raise InputError(f"{folder}: no groundtruth.txt to score against")
        outputs.write_json(run_dir / "metrics.json", entry)
        return {TUM_REGION: entry}
    truth = Truth.load(recording_yaml)
    ref_D = load_reference(reference)
    results = {}
    for folder in run_folders(run_dir):
        summary, D, stamps, poses = _load_run(folder)
        compartment = summary.get("compartment") or {}
        if compartment.get("frame_id") != truth.frame_id:
            continue
        made_from = Path(str(summary.get("recording", ""))).name
        if truth.bag is not None and made_from != Path(str(truth.bag)).name:
            raise InputError(
                f"{folder / 'summary.json'}: the run was made from {made_from}, not from "
                f"{truth.bag} that {truth.path.name} describes"
            )
        entry = score(
            truth,
            D,
            stamps,
            poses,
            float(summary["parameters"]["voxel_size_m"]),
            ref_D,
            where=str(folder / "projection.npy"),
            front_map=run_front_map(summary, folder / "summary.json"),
        )
        results[truth.frame_id] = entry
        outputs.write_json(folder / "metrics.json", entry)
        plot_trajectory(folder / "trajectory.png", truth, stamps, poses, entry)
    if not results:
        raise InputError(f"{run_dir}: no compartment '{truth.frame_id}' of {truth.path.name} in this run")
    outputs.write_json(run_dir / "metrics.json", results)
    return results
