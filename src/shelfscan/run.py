"""One run of an approach over a recording: replay, outputs, scores. The CLI, the demo and the
sweep all run a recording through run_recording; summary.json has one schema (README, "Outputs")."""

from __future__ import annotations

import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import ClassVar

import numpy as np

from shelfscan import code_version
from shelfscan.compartment import Compartment, compartment_from_entry
from shelfscan.config import DetectParams, ReplayOptions, check_ranges, params_to_dict
from shelfscan.detection.boxes import BoxFace, detect_boxes
from shelfscan.errors import ConfigError, InputError
from shelfscan.evaluation.evaluate import Truth, plot_trajectory, score, tum_scores
from shelfscan.files import writable_folder
from shelfscan.io import outputs, tum
from shelfscan.io.tum_rgbd import TUM_REGION, is_tum_folder
from shelfscan.recon.grid import VoxelGrid
from shelfscan.replay import Checkpoint, RecordingCache, ReplayResult, replay, replay_tum, resume

# reconstruct's approach where none is named: Fused for bags (the most accurate where tf gives a
# prior: bench/results/fused-thesis.md), KinectFusion for TUM folders (they have no tf to follow)
DEFAULT_APPROACH = {"bag": "fused", "tum": "kinfu"}
# a TUM folder's parameters where the user sets none: its Kinect's depth noise grows with z^2 over
# scenes 0.5-4 m deep, and weighting ICP by it lowers both ATEs on every real sequence, as does
# averaging each voxel over up to 255 views (a handheld camera returns to what it saw)
# (bench/results/tum-ablation.md); a shelf scan at 0.45-1 m lost accuracy with the weights (same file)
TUM_PARAM_DEFAULTS = {"icp_noise_weights": True, "max_weight": 255}


@dataclass(frozen=True, kw_only=True)
class OutputOptions:
    """What a run writes besides trajectory.tum, projection.npy and summary.json."""

    annotated_png: bool = True  # projection.png with axes, title and colour bar (else the bare image)
    cloud: bool = True  # cloud.ply (sweeps write none: extracting a fine model's surface is costly, nothing scores it)
    mesh: bool = True  # mesh.ply (as cloud.ply: not in sweeps)
    trajectory_png: bool = True  # trajectory.png where the run is scored (not in sweeps: a figure a run)


@dataclass(frozen=True, kw_only=True)
class TumOptions:
    """A TUM RGB-D folder's volume and camera (it has no compartments and no camera_info)."""

    # None: a volume that grows wherever the camera looks (up to the approach's max_grid_bytes);
    # a number: a cube of that edge in front of the first camera, which the scene may leave
    volume_size_m: float | None = None
    intrinsics: tuple[float, float, float, float] | None = None  # None: the benchmark's defaults

    RANGES: ClassVar[dict[str, str]] = {"volume_size_m": "(0, 100]"}

    def __post_init__(self) -> None:
        if self.volume_size_m is not None:
            check_ranges(self)


@dataclass
class RunResult:
    replay: ReplayResult
    summaries: dict[str, dict] = field(default_factory=dict)  # per compartment: summary.json's content
    scores: dict[str, dict] = field(default_factory=dict)  # per compartment: metrics.json's (with truth)
    projections: dict[str, np.ndarray] = field(default_factory=dict)

    @property
    def error(self):
        return self.replay.error


def run_recording(
    recording: Path | str | None,
    *,
    approach: str,
    params,
    compartments: list[Compartment] | None = None,
    options: ReplayOptions = ReplayOptions(),
    out_dir: Path | str | None = None,
    truth: Path | str | Truth | None = None,
    reference: np.ndarray | None = None,
    output: OutputOptions = OutputOptions(),
    tum_options: TumOptions = TumOptions(),
    cache: RecordingCache | None = None,
    share_with: tuple = (),
    checkpoint: Checkpoint | None = None,
    observe=None,
) -> RunResult:
    """Replay a bag (with its compartments) or a TUM RGB-D folder, write the outputs to out_dir
    (None: nothing written) and score each compartment against truth (a simulated recording's
    NAME.yaml; None: no scores). cache, share_with: as replay's; checkpoint: finish that run
    instead (recording and compartments are the checkpoint's). observe: as replay's. A recording
    damaged part-way still writes what it read; its error is RunResult.error."""
    if out_dir is not None:
        writable_folder(out_dir, "--out")  # before any work: nothing computed is lost to it
    if truth is not None and not isinstance(truth, Truth):
        truth = Truth.load(truth)  # a bad description fails before the replay
    if checkpoint is not None:
        result = resume(checkpoint)
    elif is_tum_folder(Path(recording)):
        result = replay_tum(
            recording,
            approach,
            params,
            volume_size_m=tum_options.volume_size_m,
            intrinsics=tum_options.intrinsics,
            options=options,
            observe=observe,
        )
    else:
        if not compartments:
            raise ConfigError("--compartments: required for a bag (only a TUM RGB-D folder does without)")
        result = replay(
            recording, compartments, approach, params, options, cache=cache, share_with=share_with, observe=observe
        )
    if result.error is None and result.aggregator.frames_integrated == 0:
        result.error = nothing_integrated(result)
    run = RunResult(result)
    run.summaries, run.projections = _outputs(result, out_dir, options, output)
    if checkpoint is None and is_tum_folder(Path(recording)):
        _score_tum(run, Path(recording), out_dir)
    if truth is not None:
        state = result.aggregator.states.get(truth.frame_id)
        if state is not None:
            stamps, poses = state.trajectory()
            entry = score(
                truth,
                run.projections[truth.frame_id],
                stamps,
                poses,
                params.voxel_size_m,
                reference,
                front_map=params.front_map,
            )
            run.scores[truth.frame_id] = entry
            if out_dir is not None:
                folder = Path(out_dir) / truth.frame_id
                outputs.write_json(folder / "metrics.json", entry)
                if output.trajectory_png:
                    plot_trajectory(folder / "trajectory.png", truth, stamps, poses, entry)
                outputs.write_json(Path(out_dir) / "metrics.json", run.scores)
    return run


def _score_tum(run: RunResult, folder: Path, out_dir: Path | str | None) -> None:
    """A TUM folder's trajectory against its groundtruth.txt, where it has one (metrics.json)."""
    entry = tum_scores(folder, *run.replay.aggregator.states[TUM_REGION].trajectory())
    if entry is None:
        return
    run.scores[TUM_REGION] = entry
    if out_dir is not None:
        outputs.write_json(Path(out_dir) / "metrics.json", entry)


def nothing_integrated(result: ReplayResult) -> InputError:
    """Why a run integrated no image in any compartment: its commonest skip reason, with an example,
    and the messages refused (a failed run, exit 2)."""
    skipped, examples = Counter(), {}
    for state in result.aggregator.states.values():
        skipped.update(state.skipped)
        for reason, message in state.skip_examples.items():
            examples.setdefault(reason, message)
    why = "no image was read"
    if skipped:
        reason, count = skipped.most_common(1)[0]
        why = f"{count} of {result.aggregator.frames_seen} images skipped as {reason} (e.g. {examples[reason]})"
    refused = "".join(
        f"; {n} message(s) refused as {reason} (e.g. {result.messages_rejected_examples[reason]})"
        for reason, n in result.messages_rejected.items()
    )
    return InputError(f"{result.recording}: nothing integrated: {why}{refused}")


def write_outputs(
    result: ReplayResult, out_dir: Path | str | None, options: ReplayOptions, output: OutputOptions = OutputOptions()
) -> dict[str, dict]:
    """Per compartment: trajectory.tum, projection.npy/.png, cloud.ply and summary.json in
    out_dir/FRAME_ID (a TUM folder's one volume: in out_dir; None: nothing written). Returns the
    summaries."""
    return _outputs(result, out_dir, options, output)[0]


def _outputs(
    result: ReplayResult, out_dir: Path | str | None, options: ReplayOptions, output: OutputOptions
) -> tuple[dict[str, dict], dict[str, np.ndarray | None]]:
    """write_outputs, also returning the projections (None for a volume that is not a compartment)."""
    summaries, projections = {}, {}
    for frame_id, state in result.aggregator.states.items():
        stamps, poses = state.trajectory()
        start = time.perf_counter()
        D = state.model.projection() if state.compartment is not None else None
        projection_s = time.perf_counter() - start
        summary = _summary(result, state, D, projection_s, options)
        if out_dir is not None:
            folder = Path(out_dir) / frame_id if state.compartment is not None else Path(out_dir)
            _write(folder, state, stamps, poses, D, summary, result, output)
        summaries[frame_id], projections[frame_id] = summary, D
    return summaries, projections


def _write(folder: Path, state, stamps, poses, D, summary: dict, result: ReplayResult, output: OutputOptions) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    tum.write_tum(folder / "trajectory.tum", stamps, poses)
    if D is not None:
        np.save(folder / "projection.npy", D)
        outputs.save_projection_png(
            folder / "projection.png",
            D,
            state.compartment,
            title=f"{result.recording.name} · {state.compartment.frame_id} · {result.aggregator.approach}",
            annotated=output.annotated_png,
        )
    if output.cloud:
        points, normals, scalars = state.model.cloud()
        outputs.write_ply(folder / "cloud.ply", points, normals=normals, scalars=scalars)
    if output.mesh:
        vertices, triangles, vertex_normals = state.model.mesh()
        outputs.write_ply(folder / "mesh.ply", vertices, normals=vertex_normals, triangles=triangles)
    outputs.write_json(folder / "summary.json", summary)


def _stats_ms(seconds: list[float]) -> dict:
    if not seconds:
        return {"count": 0}
    ms = np.asarray(seconds) * 1e3
    return {
        "count": len(ms),
        "median": float(np.median(ms)),
        "mean": float(ms.mean()),
        "max": float(ms.max()),
        "total": float(ms.sum()),
    }


def _summary(result: ReplayResult, state, D: np.ndarray | None, projection_s: float, options: ReplayOptions) -> dict:
    """summary.json: every field is documented in the README's "Outputs" section."""
    agg = result.aggregator
    grid = state.model.grid
    return {
        "recording": str(result.recording),
        "source": result.source,
        "compartment": state.compartment.to_yaml_entry() if state.compartment is not None else None,
        "approach": agg.approach,
        "parameters": params_to_dict(agg.params),
        "replay": params_to_dict(options),
        "code_version": code_version(),
        "frames": {
            "in_recording": result.images_in_recording,
            "read": agg.frames_seen,
            "integrated": state.frames_integrated,
            "skipped": dict(state.skipped),
            "skip_examples": state.skip_examples,
        },
        "grid": None if grid is None else {"shape": list(grid.shape), "projection_shape": list(D.shape)},
        "timings_ms": {
            "integrate": _stats_ms(state.integrate_s),
            "projection": projection_s * 1e3,
            "replay_total": result.read_s * 1e3,
        },
        "messages_rejected": {"counts": dict(result.messages_rejected), "examples": result.messages_rejected_examples},
        "error": str(result.error) if result.error else None,
        "model": state.model.summary(),
        "shared_prefix": result.shared,
        "per_frame": [{"stamp_ns": s, **d} for s, d in zip(state.stamps_ns, state.diagnostics)],
    }


def detect_run(run_dir: Path | str, params: DetectParams = DetectParams()) -> dict[str, list[BoxFace]]:
    """The reference box detector on each compartment folder of a `reconstruct --out` folder:
    boxes.json beside its projection.npy. Returns the faces per compartment."""
    from shelfscan.evaluation.evaluate import run_folders, run_front_map

    found = {}
    for folder in run_folders(Path(run_dir)):
        summary = outputs.read_json(folder / "summary.json")
        compartment_entry = summary.get("compartment")
        if not compartment_entry:
            continue  # a TUM folder's volume is no compartment
        compartment = compartment_from_entry(compartment_entry, f"{folder / 'summary.json'}: compartment")
        try:
            voxel_size_m = float(summary["parameters"]["voxel_size_m"])
        except (KeyError, TypeError, ValueError) as err:
            raise InputError(f"{folder / 'summary.json'}: no compartment or voxel size ({err})") from None
        try:
            D = np.load(folder / "projection.npy")
        except (OSError, ValueError) as err:
            raise InputError(f"{folder / 'projection.npy'}: cannot read ({err})") from err
        grid = VoxelGrid.for_compartment(compartment, voxel_size_m)
        front_map = run_front_map(summary, folder / "summary.json")
        faces = detect_boxes(D, grid, compartment, params, front_map=front_map)
        outputs.write_json(
            folder / "boxes.json",
            {
                "compartment": compartment.to_yaml_entry(),
                "voxel_size_m": voxel_size_m,
                "front_map": str(front_map),
                "detector": params_to_dict(params),
                "boxes": [face.to_json() for face in faces],
            },
        )
        found[compartment.frame_id] = faces
    if not found:
        raise InputError(f"{run_dir}: no compartment's projection here")
    return found
