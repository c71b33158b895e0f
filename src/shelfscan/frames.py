"""The depth frame every stage passes on: a ground-floor record, so that readers (io/) and models
(recon/) share it without the models importing a reader."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from shelfscan.geometry import PinholeCamera


@dataclass(frozen=True)
class DepthFrame:
    depth_m: np.ndarray  # (H, W) float32, NaN where there is no valid return
    camera: PinholeCamera
    stamp_ns: int
    frame_id: str
    # What approaches derive from this image alone (KinectFusion's filtered pyramid), kept with a
    # frame that is replayed again (replay.RecordingCache); None: the frame is used once.
    derived: dict | None = field(default=None, compare=False, repr=False)
