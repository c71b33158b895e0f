"""SceneAggregator: one model per compartment, fed by depth frames + tf; what every shell drives."""

from __future__ import annotations

import copy
import dataclasses
import threading
import time
from collections import Counter
from dataclasses import dataclass, field

import numpy as np

from shelfscan.config import AssistedParams, Compartment, FusedParams, KinfuParams
from shelfscan.errors import ConfigError, FrameSkipped
from shelfscan.io.images import DepthFrame
from shelfscan.recon.assisted import AssistedModel
from shelfscan.recon.fused import FusedModel
from shelfscan.recon.kinfu import KinfuModel
from shelfscan.tf import TfBuffer

# approach name -> (parameter record, model class). A new approach registers here and nowhere else.
# A model has: requires_pose_hint (whether integrate reads this frame's tf pose; else it gets None),
# integrate(frame, T_C_S_hint) -> (T_C_S, diagnostics) (may raise FrameSkipped), projection(),
# cloud() -> (points, normals | None, scalars), reset(), and optionally
# T_C_W(): a correction applied to every pose of the trajectory when it is written (a model that
# re-anchors its world frame in the compartment as it learns more). A model whose runs can share
# frames (a sweep's runs differing only in an iteration cap) also has: bounded_params (those
# parameters' names), same_path(stats, params), fork(params) and an on_tracked callback slot
# (KinfuModel documents them); without bounded_params every run is its own.
APPROACHES: dict[str, tuple[type, type]] = {
    "assisted": (AssistedParams, AssistedModel),
    "kinfu": (KinfuParams, KinfuModel),
    "fused": (FusedParams, FusedModel),
}


def approach_types(name: str) -> tuple[type, type]:
    try:
        return APPROACHES[name]
    except KeyError:
        raise ConfigError(f"approach: unknown '{name}' (available: {', '.join(APPROACHES)})") from None


def bounded_params(name: str) -> tuple[str, ...]:
    """The approach's parameters whose values its runs can share frames across (none: every run alone)."""
    return getattr(approach_types(name)[1], "bounded_params", ())


@dataclass
class CompartmentState:
    compartment: Compartment
    model: object
    stamps_ns: list[int] = field(default_factory=list)
    poses: list[np.ndarray] = field(default_factory=list)
    skipped: Counter = field(default_factory=Counter)
    skip_examples: dict[str, str] = field(default_factory=dict)
    integrate_s: list[float] = field(default_factory=list)
    diagnostics: list[dict] = field(default_factory=list)

    @property
    def frames_integrated(self) -> int:
        return len(self.stamps_ns)

    def skip(self, reason: str, message: str) -> None:
        self.skipped[reason] += 1
        self.skip_examples.setdefault(reason, message)

    def trajectory(self) -> tuple[np.ndarray, np.ndarray]:
        poses = np.asarray(self.poses).reshape(-1, 4, 4)
        if hasattr(self.model, "T_C_W"):
            poses = self.model.T_C_W() @ poses
        return np.asarray(self.stamps_ns, np.int64), poses


@dataclass(frozen=True)
class Snapshot:
    """A consistent view of one compartment, taken under the aggregator's lock."""

    frame_id: str
    projection: np.ndarray
    frames_integrated: int
    last_stamp_ns: int | None


class SceneAggregator:
    def __init__(self, compartments: list[Compartment], approach: str, params, tf: TfBuffer) -> None:
        params_type, model_type = approach_types(approach)
        if not isinstance(params, params_type):
            raise ConfigError(f"approach '{approach}' takes {params_type.__name__}, got {type(params).__name__}")
        self.approach = approach
        self.params = params
        self.tf = tf
        self.lock = threading.Lock()
        self._model_type = model_type
        self.frames_seen = 0
        self.states: dict[str, CompartmentState] = {}
        for compartment in compartments:
            self.add_compartment(compartment)

    def add_compartment(self, compartment: Compartment) -> None:
        with self.lock:
            if compartment.frame_id in self.states:
                raise ConfigError(f"compartment '{compartment.frame_id}' is already active")
            self.states[compartment.frame_id] = CompartmentState(compartment,
                                                                 self._model_type(compartment, self.params))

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

    def process(self, frame: DepthFrame) -> list[FrameSkipped]:
        """Integrate one frame into every compartment that can take it; returns why the others did not."""
        failures = []
        with self.lock:
            self.frames_seen += 1
            for frame_id, state in self.states.items():
                start = time.perf_counter()
                try:
                    # a tracking model after its first frame does without tf: nothing to look up
                    # (measured: 0.6 ms a frame of a 5 mm KinectFusion run went to the lookup)
                    T_C_S = self.tf.lookup(frame_id, frame.frame_id, frame.stamp_ns) \
                        if state.model.requires_pose_hint else None
                    pose, diagnostics = state.model.integrate(frame, T_C_S)
                except FrameSkipped as err:
                    state.skip(err.reason, str(err))
                    failures.append(err)
                    continue
                state.integrate_s.append(time.perf_counter() - start)
                state.stamps_ns.append(frame.stamp_ns)
                state.poses.append(pose)
                state.diagnostics.append(diagnostics)
        return failures

    def fork(self, params, *, frame_in_progress: bool = False) -> SceneAggregator:
        """An independent aggregator in this one's state whose models continue under params (which
        differ from this one's in the approach's bounded_params only). frame_in_progress: forked from
        within process (a model's on_tracked, before the frame changed the model; one compartment
        only): the twin stands before that frame, which it is to be given again."""
        if frame_in_progress and len(self.states) != 1:
            raise ValueError("forking within a frame needs a single compartment")
        twin = copy.copy(self)
        twin.params, twin.lock = params, threading.Lock()
        twin.frames_seen -= frame_in_progress
        twin.states = {
            frame_id: dataclasses.replace(
                state, model=state.model.fork(params), stamps_ns=list(state.stamps_ns), poses=list(state.poses),
                skipped=Counter(state.skipped), skip_examples=dict(state.skip_examples),
                integrate_s=list(state.integrate_s), diagnostics=list(state.diagnostics))
            for frame_id, state in self.states.items()}
        return twin

    def skip_frame(self, reason: str, message: str) -> None:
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
            return Snapshot(frame_id, state.model.projection(), state.frames_integrated,
                            state.stamps_ns[-1] if state.stamps_ns else None)
