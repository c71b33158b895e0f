"""SceneAggregator: one model per compartment, fed by depth frames and a pose source (tf); what
every shell drives (offline replay, the live node, the sweep)."""

from __future__ import annotations

import copy
import dataclasses
import threading
import time
from collections import Counter
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from shelfscan.compartment import Compartment
from shelfscan.errors import ConfigError, FrameSkipped, LookupFailed, SkipReason
from shelfscan.frames import DepthFrame
from shelfscan.recon.approaches import approach as find_approach
from shelfscan.recon.approaches.base import Model, Tracked


class PoseSource(Protocol):
    """Where the sensor was: a TfBuffer, a DriftingTf, or a TUM folder's first ground-truth pose."""

    def lookup(self, target: str, source: str, stamp_ns: int) -> np.ndarray:
        """T_target_source at stamp_ns; raises LookupFailed."""


@dataclass
class CompartmentState:
    compartment: Compartment | None  # None: a free volume (TUM RGB-D folder)
    model: Model
    stamps_ns: list[int] = field(default_factory=list)
    poses: list[np.ndarray] = field(default_factory=list)  # T_M_S, the model frame's
    skipped: Counter = field(default_factory=Counter)
    skip_examples: dict[str, str] = field(default_factory=dict)
    integrate_s: list[float] = field(default_factory=list)
    diagnostics: list[dict] = field(default_factory=list)

    @property
    def frames_integrated(self) -> int:
        return len(self.stamps_ns)

    def skip(self, reason: SkipReason, message: str) -> None:
        self.skipped[reason] += 1
        self.skip_examples.setdefault(reason, message)

    def trajectory(self) -> tuple[np.ndarray, np.ndarray]:
        """(stamps, T_C_S poses): the model's poses placed in the compartment by its T_C_M."""
        poses = np.asarray(self.poses).reshape(-1, 4, 4)
        return np.asarray(self.stamps_ns, np.int64), self.model.T_C_M() @ poses


@dataclass(frozen=True)
class Snapshot:
    """A consistent view of one compartment, taken under the aggregator's lock."""

    frame_id: str
    projection: np.ndarray
    frames_integrated: int
    last_stamp_ns: int | None


class SceneAggregator:
    """models: frame_id -> model, for a region that is not a compartment (a TUM folder's volume);
    by default one model of the approach per compartment."""

    def __init__(
        self,
        compartments: list[Compartment],
        approach: str,
        params,
        poses: PoseSource,
        *,
        models: dict[str, Model] | None = None,
    ) -> None:
        entry = find_approach(approach)
        if type(params) is not entry.params_type:
            raise ConfigError(f"approach '{approach}' takes {entry.params_type.__name__}, got {type(params).__name__}")
        self.approach = approach
        self.params = params
        self.poses = poses
        self.lock = threading.Lock()
        self._model_type = entry.model_type
        self.frames_seen = 0
        self.states: dict[str, CompartmentState] = {}
        for compartment in compartments:
            self.add_compartment(compartment)
        for frame_id, model in (models or {}).items():
            self.states[frame_id] = CompartmentState(model.compartment, model)

    def add_compartment(self, compartment: Compartment) -> None:
        with self.lock:
            if compartment.frame_id in self.states:
                raise ConfigError(f"compartment '{compartment.frame_id}' is already active")
            self.states[compartment.frame_id] = CompartmentState(
                compartment, self._model_type(compartment, self.params)
            )

    def remove_compartment(self, frame_id: str) -> None:
        with self.lock:
            if self.states.pop(frame_id, None) is None:
                raise ConfigError(f"compartment '{frame_id}' is not active")

    def reset(self, frame_id: str | None = None) -> None:
        """Empty one compartment's model (or every one): a fresh start, same parameters."""
        with self.lock:
            if frame_id is not None and frame_id not in self.states:
                raise ConfigError(f"compartment '{frame_id}' is not active")
            for fid, state in self.states.items():
                if frame_id is None or fid == frame_id:
                    state.model.reset()
                    self.states[fid] = CompartmentState(state.compartment, state.model)

    def prepare(self, frame: DepthFrame) -> None:
        """Let each model derive what the frame alone gives (into frame.derived: a model's optional
        prepare) before its pose is known; no model changes."""
        for state in list(self.states.values()):
            prepare = getattr(state.model, "prepare", None)
            if prepare is not None:
                prepare(frame)

    def process(self, frame: DepthFrame) -> list[FrameSkipped]:
        """Integrate one frame into every compartment that can take it; returns why the others did not."""
        return self.commit(frame, self.track(frame))

    def track(self, frame: DepthFrame) -> dict[str, Tracked | FrameSkipped]:
        """Step one of process: each model's pose for the frame (or why it cannot take it), with
        no model changed yet; the frame counts as seen."""
        results = {}
        with self.lock:
            self.frames_seen += 1
            for frame_id, state in self.states.items():
                start = time.perf_counter()
                try:
                    # a tracking model after its first frame does without tf: nothing to look up
                    T_C_S = (
                        self.poses.lookup(frame_id, frame.frame_id, frame.stamp_ns)
                        if state.model.requires_pose_hint
                        else self._optional_pose(state.model, frame_id, frame)
                    )
                    tracked = state.model.track(frame, T_C_S)
                    tracked.track_s = time.perf_counter() - start
                    results[frame_id] = tracked
                except FrameSkipped as err:
                    results[frame_id] = err
        return results

    def _optional_pose(self, model, frame_id: str, frame: DepthFrame) -> np.ndarray | None:
        """tf's pose for a model that can use one (a lost KinectFusion's recovery start), where the pose
        source has one per frame and the lookup succeeds; else None."""
        if not getattr(model, "wants_pose_hint", False) or not getattr(self.poses, "per_frame", True):
            return None
        try:
            return self.poses.lookup(frame_id, frame.frame_id, frame.stamp_ns)
        except LookupFailed:
            return None

    def commit(self, frame: DepthFrame, tracked: dict[str, Tracked | FrameSkipped]) -> list[FrameSkipped]:
        """Step two of process: integrate the frame at the poses track found."""
        failures = []
        with self.lock:
            for frame_id, result in tracked.items():
                state = self.states[frame_id]
                if isinstance(result, FrameSkipped):
                    state.skip(result.reason, str(result))
                    failures.append(result)
                    if hasattr(state.model, "skipped"):  # models that keep count of their losses
                        state.model.skipped(result)
                    continue
                start = time.perf_counter()
                diagnostics = state.model.commit(frame, result)
                state.integrate_s.append(result.track_s + time.perf_counter() - start)
                state.stamps_ns.append(frame.stamp_ns)
                state.poses.append(result.T_M_S)
                state.diagnostics.append(diagnostics)
        return failures

    def fork(self, params, *, frame_in_progress: bool = False) -> SceneAggregator:
        """An independent aggregator in this one's state whose models continue under params (which
        differ from this one's in the approach's bounded_params only). frame_in_progress: forked
        between track and commit: the twin stands before that frame, which it is to be given again."""
        twin = copy.copy(self)
        twin.params, twin.lock = params, threading.Lock()
        twin.frames_seen -= frame_in_progress
        twin.states = {
            frame_id: dataclasses.replace(
                state,
                model=state.model.fork(params),
                stamps_ns=list(state.stamps_ns),
                poses=list(state.poses),
                skipped=Counter(state.skipped),
                skip_examples=dict(state.skip_examples),
                integrate_s=list(state.integrate_s),
                diagnostics=list(state.diagnostics),
            )
            for frame_id, state in self.states.items()
        }
        return twin

    def skip_frame(self, reason: SkipReason, message: str) -> None:
        """A frame that could not be decoded counts as skipped for every compartment."""
        with self.lock:
            self.frames_seen += 1
            for state in self.states.values():
                state.skip(reason, message)

    @property
    def frames_integrated(self) -> int:
        return max((s.frames_integrated for s in self.states.values()), default=0)

    def snapshot(self, frame_id: str) -> Snapshot:
        with self.lock:
            state = self.states.get(frame_id)
            if state is None:
                raise ConfigError(f"compartment '{frame_id}' is not active (active: {', '.join(self.states)})")
            return Snapshot(
                frame_id,
                state.model.projection(),
                state.frames_integrated,
                state.stamps_ns[-1] if state.stamps_ns else None,
            )

    def surface(self, frame_id: str) -> tuple[np.ndarray, np.ndarray | None, int]:
        """One compartment model's surface points and normals (compartment frame) and the image
        count they hold, taken under the lock like a snapshot."""
        with self.lock:
            state = self.states.get(frame_id)
            if state is None:
                raise ConfigError(f"compartment '{frame_id}' is not active (active: {', '.join(self.states)})")
            points, normals, _ = state.model.cloud()
            return points, normals, state.frames_integrated
