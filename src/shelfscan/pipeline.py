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
    checkpoints: list[Checkpoint] = dataclasses.field(default_factory=list)  # one per share_with, if shared
    shared: dict | None = None  # resumed from a checkpoint: the frames and seconds it took from another run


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


def _frames(recording: _ReadRecording, downsample: int, first: int = 0):
    """Every downsample-th image message's item, as BagRecording.frames gives them, from the first-th on."""
    yield from recording.items[::downsample][first:]
    if recording.stopped is not None:
        raise recording.stopped


@dataclass
class Checkpoint:
    """A run that shared the frames of another's replay up to here: its aggregator, forked at the
    first frame it would have taken differently (or after the last), and where to go on (resume)."""

    aggregator: SceneAggregator
    recording: _ReadRecording
    path: Path
    options: ReplayOptions
    position: int  # frames (after downsampling) taken from the other run; the next to give it
    shared_s: float  # what the other run's replay had cost up to the fork


class _PrefixSharing:
    """Watches a replay's single model for the runs in share_with (its parameters, differing only in
    the approach's bounded_params) and forks each one's aggregator at the first frame that run would
    have tracked differently (model.same_path); the rest at the end."""

    def __init__(self, aggregator: SceneAggregator, share_with, recording, path, options, start: float) -> None:
        (state,) = aggregator.states.values()
        self.aggregator, self.model = aggregator, state.model
        self.pending = dict(enumerate(share_with))
        self.checkpoints: list[Checkpoint | None] = [None] * len(share_with)
        self._context = (recording, path, options)
        self.start, self.position = start, 0
        self.model.on_tracked = self._tracked

    def _fork(self, index: int, frame_in_progress: bool) -> None:
        params = self.pending.pop(index)
        shared_s = time.perf_counter() - self.start
        self.checkpoints[index] = Checkpoint(self.aggregator.fork(params, frame_in_progress=frame_in_progress),
                                             *self._context, self.position, shared_s)

    def _tracked(self, stats: dict | None) -> None:
        for index, params in list(self.pending.items()):
            if not self.model.same_path(stats, params):
                self._fork(index, frame_in_progress=True)

    def finish(self) -> list[Checkpoint]:
        for index in list(self.pending):
            self._fork(index, frame_in_progress=False)
        self.model.on_tracked = None
        return self.checkpoints


def can_share(compartments: list[Compartment], approach: str, params, other) -> bool:
    """Whether a replay under params can make a checkpoint (share its frames) for a run under other."""
    from shelfscan.aggregator import bounded_params

    bounded = bounded_params(approach)
    if not bounded or len(compartments) != 1 or type(params) is not type(other):
        return False
    mine, theirs = params_to_dict(params), params_to_dict(other)
    return {name for name in mine if mine[name] != theirs[name]} <= set(bounded)


def replay(path: Path | str, compartments: list[Compartment], approach: str, params,
           options: ReplayOptions = ReplayOptions(), cache: RecordingCache | None = None,
           share_with: tuple = ()) -> ReplayResult:
    """Replay a recording through a SceneAggregator. cache: keep the recording in memory for the
    next replay of it (same result; the sweep's workers pass one).

    share_with: parameters of runs that differ from this one in the approach's bounded_params only
    (can_share): result.checkpoints holds one Checkpoint for each, from which resume() finishes that
    run, as if replayed on its own, without computing the frames it shares with this one again."""
    path = Path(path)
    start = time.perf_counter()
    if share_with:
        if not all(can_share(compartments, approach, params, other) for other in share_with):
            raise ValueError(f"{approach}: these runs cannot share frames")
        cache = cache or RecordingCache()
    if cache is not None:
        recording = cache.get(path, options.topics)
        result = _replay(recording, _frames(recording, options.downsample), path, compartments, approach, params,
                         options, share_with=share_with, start=start)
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


def resume(checkpoint: Checkpoint) -> ReplayResult:
    """Finish the run a Checkpoint stands for: the result its replay on its own would have given."""
    start = time.perf_counter()
    recording, options = checkpoint.recording, checkpoint.options
    result = _replay(recording, _frames(recording, options.downsample, checkpoint.position), checkpoint.path,
                     None, None, None, options, aggregator=checkpoint.aggregator)
    result.read_s = checkpoint.shared_s + time.perf_counter() - start
    result.shared = {"frames": checkpoint.position, "seconds": checkpoint.shared_s}
    return result


def _replay(recording: _ReadRecording, frames, path: Path, compartments, approach: str, params,
            options: ReplayOptions, *, aggregator: SceneAggregator | None = None, share_with: tuple = (),
            start: float = 0.0) -> ReplayResult:
    if aggregator is None:
        tf = recording.tf
        view = DriftingTf(tf, options.tf_drift_z_m_per_s) if options.tf_drift_z_m_per_s else tf
        aggregator = SceneAggregator(compartments, approach, params, view)
    result = ReplayResult(aggregator, path, recording.image_count, 0.0)
    sharing = _PrefixSharing(aggregator, share_with, recording, path, options, start) if share_with else None
    try:
        for item in frames:
            if isinstance(item, FrameError):
                if aggregator.frames_integrated == 0 and item.reason in FATAL_IF_FIRST:
                    raise InputError(f"{path}: {options.topics.image}: {item}") from item
                aggregator.skip_frame(item.reason, str(item))
            else:
                aggregator.process(item)
            if sharing:
                sharing.position += 1
    except InputError as err:
        result.error = err
    result.error = result.error or recording.damage
    if result.error is not None and aggregator.frames_integrated == 0:
        raise result.error
    if sharing:
        result.checkpoints = sharing.finish()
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
        if result.shared:
            summary["shared_prefix"] = result.shared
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
