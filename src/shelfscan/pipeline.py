"""Offline replay: a recording -> SceneAggregator -> per-compartment outputs. The CLI and sweep call this."""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from shelfscan import code_version
from shelfscan.aggregator import SceneAggregator
from shelfscan.config import Compartment, ReplayOptions, params_to_dict
from shelfscan.errors import FrameError, InputError
from shelfscan.io import outputs, tum
from shelfscan.io.bag import BagRecording
from shelfscan.io.messages import CameraInfoTrack
from shelfscan.tf import TfBuffer
from shelfscan.tf.drift import DriftingTf

# Before anything was integrated these mean the recording itself is wrong (fatal, exit 2);
# later they are one bad frame among good ones (skipped and counted).
FATAL_IF_FIRST = {"unsupported_encoding", "size_mismatch", "bad_camera_info"}


@dataclass
class ReplayResult:
    aggregator: SceneAggregator
    recording: Path
    images_in_recording: int
    read_s: float
    error: InputError | None = None  # a recording damaged part-way: outputs hold what came before


@dataclass
class _ReadRecording:
    """All that replay reads from a recording: the tf tree, camera_info, and each image message's
    DepthFrame (or the FrameError it gave), in recorded order."""

    tf: TfBuffer
    cameras: CameraInfoTrack
    image_count: int
    items: list
    stopped: InputError | None  # damage that ended the image pass (the images before it are in items)
    damage: InputError | None  # damage met by the first (tf) pass


class RecordingCache:
    """The recording replayed last, kept in memory for replaying it again, as a sweep's worker does
    with each recording's ~80 runs in a row: its images are decoded once, and each DepthFrame keeps
    what approaches derive from it alone (DepthFrame.derived: KinectFusion's filtered pyramid with
    its vertex and normal maps), so its 64 KinectFusion runs preprocess each image once. Holds one
    recording: ~1.6 GB for 150 640x480 images with their pyramids. One thread at a time."""

    def __init__(self) -> None:
        self._key: tuple | None = None
        self._recording: _ReadRecording | None = None

    def get(self, path: Path, topics) -> _ReadRecording:
        stat = path.stat() if path.exists() else None
        key = (str(path.resolve()), stat and (stat.st_size, stat.st_mtime_ns), topics)
        if self._key != key:
            self._key, self._recording = None, None  # the old recording goes before the new one is read
            self._recording, self._key = _read_whole(path, topics), key
        return self._recording


def _read_whole(path: Path, topics) -> _ReadRecording:
    with BagRecording(path, topics) as bag:
        tf = TfBuffer()
        cameras = bag.read_tf_and_camera_info(tf)
        items, stopped = [], None
        try:
            for item in bag.frames(cameras):
                if not isinstance(item, FrameError):
                    item.depth_m.flags.writeable = False  # shared by every run that replays it
                    item = dataclasses.replace(item, derived={})
                items.append(item)
        except InputError as err:
            stopped = err
        return _ReadRecording(tf, cameras, bag.image_count, items, stopped, bag.damage)


def _frames(recording: _ReadRecording, downsample: int):
    """Every downsample-th image message's item, as BagRecording.frames gives them."""
    yield from recording.items[::downsample]
    if recording.stopped is not None:
        raise recording.stopped


def replay(path: Path | str, compartments: list[Compartment], approach: str, params,
           options: ReplayOptions = ReplayOptions(), cache: RecordingCache | None = None) -> ReplayResult:
    """Replay a recording through a SceneAggregator. cache: keep the recording in memory for the
    next replay of it (same result; the sweep's workers pass one)."""
    path = Path(path)
    start = time.perf_counter()
    if cache is not None:
        recording = cache.get(path, options.topics)
        result = _replay(recording, _frames(recording, options.downsample), path, compartments, approach, params,
                         options)
    else:
        with BagRecording(path, options.topics) as bag:
            tf = TfBuffer()
            cameras = bag.read_tf_and_camera_info(tf)
            # the images are read as they are integrated
            result = _replay(_ReadRecording(tf, cameras, bag.image_count, [], None, bag.damage),
                             bag.frames(cameras, downsample=options.downsample), path, compartments, approach,
                             params, options)
    result.read_s = time.perf_counter() - start
    return result


def _replay(recording: _ReadRecording, frames, path: Path, compartments, approach: str, params,
            options: ReplayOptions) -> ReplayResult:
    tf = recording.tf
    view = DriftingTf(tf, options.tf_drift_z_m_per_s) if options.tf_drift_z_m_per_s else tf
    aggregator = SceneAggregator(compartments, approach, params, view)
    result = ReplayResult(aggregator, path, recording.image_count, 0.0)
    try:
        for item in frames:
            if isinstance(item, FrameError):
                if aggregator.frames_integrated == 0 and item.reason in FATAL_IF_FIRST:
                    raise InputError(f"{path}: {options.topics.image}: {item}") from item
                aggregator.skip_frame(item.reason, str(item))
            else:
                aggregator.process(item)
    except InputError as err:
        result.error = err
    result.error = result.error or recording.damage
    if result.error is not None and aggregator.frames_integrated == 0:
        raise result.error
    return result


def _stats_ms(seconds: list[float]) -> dict:
    if not seconds:
        return {"count": 0}
    ms = np.asarray(seconds) * 1e3
    return {"count": len(ms), "median": float(np.median(ms)), "mean": float(ms.mean()), "max": float(ms.max()),
            "total": float(ms.sum())}


def write_outputs(result: ReplayResult, out_dir: Path | str, options: ReplayOptions, *,
                  annotated_png: bool = True, cloud: bool = True) -> dict[str, dict]:
    """Per compartment: trajectory.tum, projection.npy/.png, cloud.ply, summary.json. Returns the summaries.
    Sweeps write the bare projection picture (annotated_png=False) and no cloud (cloud=False: at 2 mm
    extracting it took 0.85 s of a 7 s run, and nothing scores it)."""
    out_dir = Path(out_dir)
    summaries = {}
    agg = result.aggregator
    for frame_id, state in agg.states.items():
        folder = out_dir / frame_id
        folder.mkdir(parents=True, exist_ok=True)
        stamps, poses = state.trajectory()
        tum.write_tum(folder / "trajectory.tum", stamps, poses)
        start = time.perf_counter()
        D = state.model.projection()
        projection_s = time.perf_counter() - start
        np.save(folder / "projection.npy", D)
        outputs.save_projection_png(folder / "projection.png", D, state.compartment,
                                    title=f"{result.recording.name} · {frame_id} · {agg.approach}",
                                    annotated=annotated_png)
        if cloud:
            points, normals, scalars = state.model.cloud()
            outputs.write_ply(folder / "cloud.ply", points, normals=normals, scalars=scalars)
        summary = {
            "recording": str(result.recording),
            "compartment": state.compartment.to_yaml_entry(),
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
            "grid": {"shape": list(state.model.grid.shape), "projection_shape": list(D.shape)},
            "timings_ms": {"integrate": _stats_ms(state.integrate_s), "projection": projection_s * 1e3,
                           "replay_total": result.read_s * 1e3},
            "error": str(result.error) if result.error else None,
            "per_frame": [{"stamp_ns": s, **d} for s, d in zip(state.stamps_ns, state.diagnostics)],
        }
        if hasattr(state.model, "summary"):
            summary["model"] = state.model.summary()
        outputs.write_json(folder / "summary.json", summary)
        summaries[frame_id] = summary
    return summaries


@dataclass
class TumResult:
    tracker: object  # KinfuTracker
    sequence: object  # TumSequence
    stamps_ns: np.ndarray
    poses: np.ndarray  # (N, 4, 4) in the ground truth's frame
    skipped: dict
    skip_examples: dict
    diagnostics: list


def replay_tum(folder: Path | str, params, *, volume_size_m: float, intrinsics=None,
               options: ReplayOptions = ReplayOptions()) -> TumResult:
    """KinectFusion on a TUM RGB-D folder: a cube of `volume_size_m` in front of the first camera,
    starting from the first ground-truth pose (identity without ground truth), poses in the
    ground truth's frame."""
    from collections import Counter

    from shelfscan import geometry
    from shelfscan.errors import FrameSkipped
    from shelfscan.io.tum_rgbd import TumSequence
    from shelfscan.recon.kinfu import KinfuTracker, TsdfVolume

    sequence = TumSequence.open(folder, intrinsics)
    first = sequence.ground_truth_at(sequence.entries[0][0])
    T_W_C0 = np.eye(4) if first is None else first
    n = int(math.ceil(volume_size_m / params.voxel_size_m))
    T_W_V = T_W_C0 @ geometry.transform(None, (-volume_size_m / 2, -volume_size_m / 2, 0.0))
    tracker = KinfuTracker(TsdfVolume(T_W_V, (n, n, n), params), params)
    stamps, poses, diagnostics, skipped, examples = [], [], [], Counter(), {}
    for item in sequence.frames(options.downsample):
        if isinstance(item, FrameError):
            skipped[item.reason] += 1
            examples.setdefault(item.reason, str(item))
            continue
        try:
            T, diag = tracker.process(item.depth_m, item.camera, None if tracker.initialised else T_W_C0)
        except FrameSkipped as err:
            skipped[err.reason] += 1
            examples.setdefault(err.reason, str(err))
            continue
        stamps.append(item.stamp_ns)
        poses.append(T)
        diagnostics.append(diag)
    return TumResult(tracker, sequence, np.array(stamps, np.int64), np.array(poses).reshape(-1, 4, 4),
                     dict(skipped), examples, diagnostics)
