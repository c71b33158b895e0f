"""Every error kind shelfscan raises on purpose, and every reason a frame is skipped, named once.

The CLI turns a ShelfscanError into one line and exit 2. A FrameError or FrameSkipped carries a
SkipReason: the key under which the frame is counted in summary.json, /diagnostics and the store.
"""

from __future__ import annotations

import enum


class SkipReason(enum.StrEnum):
    """Why a frame was left out (for every compartment, or for one model)."""

    # the image or its camera_info (io)
    BROKEN_IMAGE = "broken_image"
    BEFORE_GROUND_TRUTH = "before_ground_truth"  # a TUM folder's images before its first true pose
    UNSUPPORTED_ENCODING = "unsupported_encoding"
    SIZE_MISMATCH = "size_mismatch"
    BAD_CAMERA_INFO = "bad_camera_info"
    NO_CAMERA_INFO = "no_camera_info"
    NO_DEPTH = "no_depth"  # every pixel is no return: nothing to integrate or track
    # the sensor's pose in a compartment (tf); BAD_TF counts the tf messages refused, not frames
    BAD_TF = "bad_tf"
    TF_BEFORE_BUFFER = "tf_before_buffer"
    TF_AFTER_BUFFER = "tf_after_buffer"
    TF_GAP = "tf_gap"
    TF_LOOP = "tf_loop"
    TF_UNKNOWN_FRAME = "tf_unknown_frame"
    TF_DISCONNECTED = "tf_disconnected"
    # the approach (recon)
    NO_INITIAL_POSE = "no_initial_pose"
    NO_POSE_HINT = "no_pose_hint"
    TRACKING_ILL_CONDITIONED = "tracking_ill_conditioned"
    TRACKING_TOO_FEW_CORRESPONDENCES = "tracking_too_few_correspondences"
    TRACKING_JUMP = "tracking_jump"
    # the live node only
    QUEUE_FULL = "queue_full"
    BEHIND = "behind"  # thinned to keep the latency bound (LiveParams.max_latency_s)
    RESET = "reset"  # waiting when time jumped back and the models were cleared


# Before anything was integrated these mean the recording itself is wrong (fatal, exit 2);
# later they are one bad frame among good ones (skipped and counted).
FATAL_IF_FIRST = frozenset({SkipReason.UNSUPPORTED_ENCODING, SkipReason.SIZE_MISMATCH, SkipReason.BAD_CAMERA_INFO})


class ShelfscanError(Exception):
    """Root of all expected errors (bad input, bad configuration)."""


class InputError(ShelfscanError):
    """A file or a field inside it is missing, malformed or inconsistent."""


class ConfigError(ShelfscanError):
    """A parameter or configuration file value is invalid."""


class FrameError(InputError):
    """One message cannot be used (broken image, size disagreeing with camera_info, ...).

    Fatal when it happens before anything was integrated (the recording is wrong, FATAL_IF_FIRST),
    counted and skipped afterwards (one frame is wrong).
    """

    def __init__(self, message: str, *, reason: SkipReason) -> None:
        super().__init__(message)
        self.reason = SkipReason(reason)


class FrameSkipped(ShelfscanError):
    """One frame is left out for one model. Per-frame, never fatal."""

    def __init__(self, message: str, *, reason: SkipReason) -> None:
        super().__init__(message)
        self.reason = SkipReason(reason)


class LookupFailed(FrameSkipped):
    """A transform cannot be looked up (outside the buffer, gap, disconnected tree)."""


class TrackingLost(FrameSkipped):
    """Tracking could not give a trustworthy pose; the frame is not integrated. stats: the
    tracker's per-level statistics up to where it gave up, where known."""

    def __init__(self, message: str, *, reason: SkipReason, stats: dict | None = None) -> None:
        super().__init__(message, reason=reason)
        self.stats = stats
