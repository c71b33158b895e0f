"""What every approach's model is to the aggregator (one model per compartment).

A frame goes through a model in two steps, so that nothing has to call back up: track(frame, hint)
finds the frame's pose without changing the model (FrameSkipped: the frame is left out), and
commit(frame, tracked) integrates it at that pose. Between the two a caller may copy the model
(fork), as a sweep does for runs that would have tracked this frame differently.

Frames: C the compartment, S the sensor, M the model frame where the model's poses live (the
compartment frame itself for Assisted and KinectFusion; for Fused, where the first tf pose put it,
re-anchored in C by T_C_M as the scan goes on).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from shelfscan.compartment import Compartment
from shelfscan.frames import DepthFrame
from shelfscan.recon.grid import VoxelGrid


@dataclass
class Tracked:
    """A frame's pose, found by Model.track and not yet integrated."""

    T_M_S: np.ndarray
    stats: dict | None = None  # the tracker's statistics; None where the pose was given, not tracked
    timings_ms: dict = field(default_factory=dict)
    depth_m: np.ndarray | None = None  # the depth the model integrates (after its own preprocessing)
    private: Any = None  # what the model's commit needs besides
    track_s: float = 0.0  # the pose's lookup and tracking, as the aggregator timed them


class Model(Protocol):
    name: str
    compartment: Compartment | None  # None: a free volume (a TUM RGB-D folder), no projection
    grid: VoxelGrid | None
    params: Any
    # the parameters whose values the model's runs can share frames across (same_path, fork); ()
    # where every run is its own
    bounded_params: tuple[str, ...]

    @property
    def requires_pose_hint(self) -> bool:
        """Whether track reads this frame's pose from tf (else it is given None)."""

    def track(self, frame: DepthFrame, T_C_S_hint: np.ndarray | None) -> Tracked: ...

    # optional: prepare(frame) derives what the frame alone gives into frame.derived before its pose
    # is known (the live node, while the image waits for its tf); no model changes

    def commit(self, frame: DepthFrame, tracked: Tracked) -> dict:
        """Integrate the frame at tracked's pose; returns the frame's diagnostics."""

    def projection(self) -> np.ndarray:
        """Eq. 2.13's D[i', j'], float32 metres."""

    def cloud(self) -> tuple[np.ndarray, np.ndarray | None, dict]:
        """(points, normals or None, named per-point scalars), compartment frame."""

    def mesh(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(vertices, triangles as vertex indices, unit vertex normals out of the surface), compartment frame."""

    def T_C_M(self) -> np.ndarray:
        """Where the model frame sits in the compartment: applied to every pose of the trajectory."""

    def reset(self) -> None: ...

    def summary(self) -> dict:
        """Model-level diagnostics for summary.json ({} where none)."""


def integrate(model: Model, frame: DepthFrame, T_C_S_hint: np.ndarray | None) -> tuple[np.ndarray, dict]:
    """Track and commit one frame (what the aggregator does for each model): (T_M_S, diagnostics)."""
    tracked = model.track(frame, T_C_S_hint)
    return tracked.T_M_S, model.commit(frame, tracked)
