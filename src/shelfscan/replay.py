"""Offline replay: a recording (bag or TUM RGB-D folder) -> SceneAggregator. run.run_recording
drives it for every shell; the sweep's groups share frames through checkpoints (replay's share_with,
resume)."""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from shelfscan import geometry
from shelfscan.aggregator import SceneAggregator
from shelfscan.compartment import Compartment
from shelfscan.config import ReplayOptions, params_to_dict
from shelfscan.errors import FATAL_IF_FIRST, ConfigError, FrameError, FrameSkipped, InputError, TrackingLost
from shelfscan.io.bag import BagRecording
from shelfscan.io.messages import CameraInfoTrack
from shelfscan.io.tum_rgbd import TUM_REGION, TumSequence
from shelfscan.recon.approaches import APPROACHES
from shelfscan.recon.approaches import approach as find_approach
from shelfscan.recon.approaches.kinfu import KinfuModel
from shelfscan.recon.tsdf.volume import TsdfVolume
from shelfscan.tf import TfBuffer
from shelfscan.tf.drift import DriftingTf


@dataclass
class ReplayResult:
    aggregator: SceneAggregator
    recording: Path
    images_in_recording: int
    read_s: float
    error: InputError | None = None  # a recording damaged part-way: outputs hold what came before
    source: dict = dataclasses.field(default_factory=lambda: {"format": "bag"})  # what summary.json says of it
    checkpoints: list[Checkpoint] = dataclasses.field(default_factory=list)  # one per share_with, if shared
    shared: dict | None = None  # resumed from a checkpoint: the frames and seconds it took from another run
    messages_rejected: dict = dataclasses.field(default_factory=dict)  # reason -> count (tf, camera_info)
    messages_rejected_examples: dict = dataclasses.field(default_factory=dict)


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
    rejected: dict = dataclasses.field(default_factory=dict)  # refused messages of the first pass, by reason
    rejected_examples: dict = dataclasses.field(default_factory=dict)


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
        return _ReadRecording(
            tf, cameras, bag.image_count, items, stopped, bag.damage, dict(bag.rejected), dict(bag.rejected_examples)
        )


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
    """Follows a replay's single model for the runs in share_with (its parameters, differing only in
    the approach's bounded_params) and forks each one's aggregator at the first frame that run would
    have tracked differently (model.same_path), between that frame's track and commit; the rest at the end."""

    def __init__(self, aggregator: SceneAggregator, share_with, recording, path, options, start: float) -> None:
        (state,) = aggregator.states.values()
        self.aggregator, self.model = aggregator, state.model
        self.pending = dict(enumerate(share_with))
        self.checkpoints: list[Checkpoint | None] = [None] * len(share_with)
        self._context = (recording, path, options)
        self.start, self.position = start, 0

    def _fork(self, index: int, frame_in_progress: bool) -> None:
        params = self.pending.pop(index)
        shared_s = time.perf_counter() - self.start
        self.checkpoints[index] = Checkpoint(
            self.aggregator.fork(params, frame_in_progress=frame_in_progress), *self._context, self.position, shared_s
        )

    def process(self, frame) -> None:
        """The frame through the aggregator, forking first the runs that would track it otherwise."""
        tracked = self.aggregator.track(frame)
        (result,) = tracked.values()
        if isinstance(result, TrackingLost) or not isinstance(result, FrameSkipped) and result.stats is not None:
            for index, params in list(self.pending.items()):
                if not self.model.same_path(result.stats, params):
                    self._fork(index, frame_in_progress=True)
        self.aggregator.commit(frame, tracked)

    def finish(self) -> list[Checkpoint]:
        for index in list(self.pending):
            self._fork(index, frame_in_progress=False)
        return self.checkpoints


def can_share(compartments: list[Compartment], approach: str, params, other) -> bool:
    """Whether a replay under params can make a checkpoint (share its frames) for a run under other."""
    bounded = find_approach(approach).bounded_params
    if not bounded or len(compartments) != 1 or type(params) is not type(other):
        return False
    mine, theirs = params_to_dict(params), params_to_dict(other)
    return {name for name in mine if mine[name] != theirs[name]} <= set(bounded)


def replay(
    path: Path | str,
    compartments: list[Compartment],
    approach: str,
    params,
    options: ReplayOptions = ReplayOptions(),
    cache: RecordingCache | None = None,
    share_with: tuple = (),
    observe=None,
) -> ReplayResult:
    """Replay a recording through a SceneAggregator. cache: keep the recording in memory for the
    next replay of it (same result; the sweep's workers pass one). observe(frames read, frames
    expected, the DepthFrame just processed or None, the aggregator): called before the first frame
    and after each (progress.FrameProgress, viz.RerunLog).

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
        result = _replay(
            recording,
            _frames(recording, options.downsample),
            path,
            compartments,
            approach,
            params,
            options,
            share_with=share_with,
            start=start,
            observe=observe,
        )
    else:
        with BagRecording(path, options.topics) as bag:
            tf = TfBuffer()
            cameras = bag.read_tf_and_camera_info(tf)
            # the images are read as they are integrated
            result = _replay(
                _ReadRecording(tf, cameras, bag.image_count, [], None, bag.damage, bag.rejected, bag.rejected_examples),
                bag.frames(cameras, downsample=options.downsample),
                path,
                compartments,
                approach,
                params,
                options,
                observe=observe,
            )
    result.read_s = time.perf_counter() - start
    return result


def resume(checkpoint: Checkpoint) -> ReplayResult:
    """Finish the run a Checkpoint stands for: the result its replay on its own would have given."""
    start = time.perf_counter()
    recording, options = checkpoint.recording, checkpoint.options
    result = _replay(
        recording,
        _frames(recording, options.downsample, checkpoint.position),
        checkpoint.path,
        None,
        None,
        None,
        options,
        aggregator=checkpoint.aggregator,
    )
    result.read_s = checkpoint.shared_s + time.perf_counter() - start
    result.shared = {"frames": checkpoint.position, "seconds": checkpoint.shared_s}
    return result


def _replay(
    recording: _ReadRecording,
    frames,
    path: Path,
    compartments,
    approach: str,
    params,
    options: ReplayOptions,
    *,
    aggregator: SceneAggregator | None = None,
    share_with: tuple = (),
    start: float = 0.0,
    images: str | None = "topic",
    observe=None,
) -> ReplayResult:
    """images: how a fatal frame error names where the images come from ("topic": the bag's image
    topic; None: the error names its file itself)."""
    if aggregator is None:
        tf = recording.tf
        view = DriftingTf(tf, options.tf_drift_z_m_per_s) if options.tf_drift_z_m_per_s else tf
        aggregator = SceneAggregator(compartments, approach, params, view)
    result = ReplayResult(
        aggregator,
        path,
        recording.image_count,
        0.0,
        messages_rejected=dict(recording.rejected),
        messages_rejected_examples=dict(recording.rejected_examples),
    )
    sharing = _PrefixSharing(aggregator, share_with, recording, path, options, start) if share_with else None
    expected = len(range(0, recording.image_count, options.downsample))
    if observe is not None:
        observe(0, expected, None, aggregator)
    try:
        for n, item in enumerate(frames, 1):
            if isinstance(item, FrameError):
                if aggregator.frames_integrated == 0 and item.reason in FATAL_IF_FIRST:
                    where = f"{path}: {options.topics.image}: " if images == "topic" else ""
                    raise InputError(f"{where}{item}") from item
                aggregator.skip_frame(item.reason, str(item))
            elif sharing:
                sharing.process(item)
            else:
                aggregator.process(item)
            if sharing:
                sharing.position += 1
            if observe is not None:
                observe(n, expected, None if isinstance(item, FrameError) else item, aggregator)
    except InputError as err:
        result.error = err
    result.error = result.error or recording.damage
    if result.error is None and aggregator.frames_seen < expected:
        # the index promised more images than the data held: damage the reader passed over in silence
        result.error = InputError(
            f"{path}: {options.topics.image}: read {aggregator.frames_seen} of the {expected} images its index "
            f"lists; {expected - aggregator.frames_seen} lost to damaged or missing data"
        )
    if result.error is not None and aggregator.frames_integrated == 0:
        raise result.error
    if sharing:
        result.checkpoints = sharing.finish()
    return result


def replay_tum(
    folder: Path | str,
    approach: str,
    params,
    *,
    volume_size_m: float | None,
    intrinsics=None,
    options: ReplayOptions = ReplayOptions(),
    observe=None,
) -> ReplayResult:
    """KinectFusion on a TUM RGB-D folder through a SceneAggregator: one model (TUM_REGION), starting
    at the first image read that has a ground-truth pose, from that pose (the images before it are
    skipped and counted as before_ground_truth; without ground truth: the first image, at the
    identity); poses in the ground truth's frame. Its volume is block-sparse (blocks only where
    depth lands): bounded to a cube of `volume_size_m` in front of the first camera, or (None)
    unbounded, its block index starting as a cube of UNBOUNDED_START_M there and growing wherever
    the camera looks; its blocks up to max_grid_bytes."""
    if not find_approach(approach).first_pose_only:
        usable = ", ".join(name for name, entry in APPROACHES.items() if entry.first_pose_only)
        raise ConfigError(
            f"--approach {approach}: needs tf for every image, and a TUM RGB-D folder has none "
            f"(use --approach {usable})"
        )
    start = time.perf_counter()
    sequence = TumSequence.open(folder, intrinsics)
    # the trajectory starts at the first true pose, so that scores without alignment mean something
    start_index = sequence.first_truth_index(options.downsample) or 0
    first = sequence.ground_truth_at(sequence.entries[start_index][0])
    T_W_S0 = np.eye(4) if first is None else first
    edge_m = UNBOUNDED_START_M if volume_size_m is None else volume_size_m
    n = int(math.ceil(edge_m / params.voxel_size_m))
    T_W_V = T_W_S0 @ geometry.transform(None, (-edge_m / 2, -edge_m / 2, 0.0))
    volume = TsdfVolume.for_params(T_W_V, (n, n, n), params, grow=volume_size_m is None)
    model = KinfuModel(None, params, volume=volume)
    aggregator = SceneAggregator([], approach, params, _FirstPose(T_W_S0), models={TUM_REGION: model})
    source = {
        "format": "tum_rgbd",
        "intrinsics": list(sequence.intrinsics),
        "volume_size_m": volume_size_m,
        "start": "first ground-truth pose" if first is not None else "identity",
        "start_image": start_index + 1,  # 1-based, as depth.txt lists them
        "images_before_ground_truth": start_index,
    }
    recording = _ReadRecording(None, None, len(sequence.entries), [], None, None)
    result = _replay(
        recording,
        sequence.frames(options.downsample, start_index),
        Path(folder),
        None,
        None,
        None,
        options,
        aggregator=aggregator,
        images=None,
        observe=observe,
    )
    result.source = source
    result.read_s = time.perf_counter() - start
    return result


UNBOUNDED_START_M = 2.0  # an unbounded TUM volume's first block index, a cube in front of the first camera


class _FirstPose:
    """A TUM folder's pose source: the first ground-truth pose, the only one KinectFusion reads."""

    per_frame = False  # no pose for any later frame (a lost model recovers without)

    def __init__(self, T_W_S0: np.ndarray) -> None:
        self.T_W_S0 = T_W_S0

    def lookup(self, target: str, source: str, stamp_ns: int) -> np.ndarray:
        return self.T_W_S0
