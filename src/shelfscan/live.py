"""Live input without ROS: messages in arrival order -> SceneAggregator, as the ROS node receives them.

Offline replay reads the whole tf first; live, the tf that covers an image's stamp arrives a little
after the image. So an image waits here until tf has passed its stamp (where a model reads tf for
it) and its camera_info is known, or until it has waited long enough, and is then integrated (or
skipped and counted). When the node
falls behind (the oldest waiting image, with what integrating it costs, would pass max_latency_s),
it is skipped where a newer one is ready, so the newest waiting image never is: the node integrates
the newest images it can, and as it falls behind by the same share of each image, the skipped ones
spread evenly over the stream (the thesis's downsampling; counted as `behind`). A stamp far
behind the newest one of its own stream (tf, camera_info or images: a bag played again) clears
the tf history and the models. Streams are compared with themselves because a client library may
deliver a backlog of one topic ahead of another's (ROS 2's executors take a message per topic in
turn, so after a pause images run ahead of 100 Hz tf by seconds), and that is not time going back.
"""

from __future__ import annotations

import collections
import dataclasses
import time
from collections import Counter
from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from shelfscan.aggregator import SceneAggregator
from shelfscan.compartment import Compartment
from shelfscan.config import check_ranges
from shelfscan.errors import FrameError, LookupFailed, SkipReason
from shelfscan.frames import DepthFrame
from shelfscan.geometry import PinholeCamera
from shelfscan.io.messages import CameraInfoTrack, add_tf_message, frame_from_messages, stamp_ns
from shelfscan.tf import TfBuffer

S = 1_000_000_000
COSTS_KEPT = 20  # integrations whose cost the latency bound's estimate reads


@dataclass(frozen=True, kw_only=True)
class LiveParams:
    wait_for_tf_s: float = 0.5  # stamp time: give up once tf is this far past an image still not covered
    max_wait_wall_s: float = 2.0  # wall time: give up on an image however tf behaves
    time_jump_s: float = 1.0  # a stamp this far behind the newest one means time went backwards
    tf_cache_s: float = 30.0
    camera_info_kept: int = 300
    # receipt -> integrated: beyond this an image that a newer one follows is skipped (0: integrate
    # every image, however far behind)
    max_latency_s: float = 0.1
    settle_s: float = 0.5  # a map request waits at most this for the images received before it

    RANGES: ClassVar[dict[str, str]] = {
        "max_latency_s": "[0, 60]",
        "settle_s": "[0, 60]",
        "wait_for_tf_s": "[0, 60]",
        "max_wait_wall_s": "[0, 600]",
        "time_jump_s": "(0, 3600]",
        "tf_cache_s": "(0, 86400]",
        "camera_info_kept": "[1, 1000000]",
    }

    def __post_init__(self) -> None:
        check_ranges(self)


class LiveAggregator:
    def __init__(
        self,
        compartments: list[Compartment],
        approach: str,
        params,
        live: LiveParams = LiveParams(),
        on_problem=None,
        on_reset=None,
    ) -> None:
        self.live = live
        self.tf = TfBuffer(cache_ns=int(live.tf_cache_s * S))
        self.cameras = CameraInfoTrack(max_entries=live.camera_info_kept)
        self.aggregator = SceneAggregator(compartments, approach, params, self.tf)
        self.pending: collections.deque = collections.deque()  # (image msg, stamp, wall time received)
        self.newest_stamp_ns: dict[str, int] = {}  # per stream: tf, camera_info, image
        self.newest_tf_stamp_ns: int | None = None
        self.resets = 0
        self.last_reset = ""
        self.problems: Counter = Counter()  # SkipReason -> count, across all compartments
        self.handled = 0  # images integrated or skipped (a reset's waiting ones too), since the start
        self.behind = 0  # of them skipped to keep the latency bound
        self.costs_s: collections.deque = collections.deque(maxlen=COSTS_KEPT)  # the last integrations' wall s
        self.integrated_received: list[float] = []  # the last poll's integrated images: their receipt times
        # the oldest waiting image, decoded and prepared (each model's tf-free part of it) while it waits for tf
        self._prepared: tuple[object, DepthFrame] | None = None
        self._on_problem = on_problem or (lambda reason, message: None)  # a reason's first occurrence
        self._on_reset = on_reset or (lambda why: None)

    # --- events ------------------------------------------------------------------------------
    def _time(self, stream: str, stamp: int) -> None:
        newest = self.newest_stamp_ns.get(stream)
        if newest is not None and stamp < newest - int(self.live.time_jump_s * S):
            self.reset_all(f"time jumped back by {(newest - stamp) / S:.1f} s ({stream})")
            newest = None
        self.newest_stamp_ns[stream] = stamp if newest is None else max(newest, stamp)

    def on_tf(self, msg, *, static: bool) -> None:
        if not static and msg.transforms:
            stamp = max(stamp_ns(t.header) for t in msg.transforms)
            self._time("tf", stamp)
            self.newest_tf_stamp_ns = stamp if self.newest_tf_stamp_ns is None else max(self.newest_tf_stamp_ns, stamp)
        for refused in add_tf_message(self.tf, msg, static=static):
            self._problem(refused.reason, str(refused))

    def on_camera_info(self, msg) -> None:
        self._time("camera_info", stamp_ns(msg.header))
        try:
            self.cameras.add(msg)
        except FrameError as err:
            self._problem(err.reason, str(err))

    def on_image(self, msg, wall_s: float) -> None:
        stamp = stamp_ns(msg.header)
        self._time("image", stamp)
        self.pending.append((msg, stamp, wall_s))

    # --- processing --------------------------------------------------------------------------
    def _problem(self, reason: str, message: str) -> None:
        self.problems[reason] += 1
        if self.problems[reason] == 1:
            self._on_problem(reason, message)

    def _camera_known(self, stamp: int) -> bool:
        """Whether the camera_info for an image at stamp is settled: one at its stamp, or a later one."""
        return self.cameras.has(stamp) or (self.cameras.newest_stamp or -1) > stamp

    def _ready(self, msg, stamp: int, waited_s: float) -> bool:
        if waited_s > self.live.max_wait_wall_s:
            return True
        newest_tf = self.newest_tf_stamp_ns
        tf_given_up = newest_tf is not None and newest_tf - stamp > int(self.live.wait_for_tf_s * S)
        if not self._camera_known(stamp) and not tf_given_up:
            return False
        for frame_id, state in list(self.aggregator.states.items()):
            if not state.model.requires_pose_hint and not getattr(state.model, "wants_pose_hint", False):
                continue  # a tracking model past its first frame reads no tf: nothing to wait for
            try:
                self.tf.lookup(frame_id, msg.header.frame_id, stamp)
            except LookupFailed as err:
                # a disconnected tree may be one whose first dynamic transforms are still on their
                # way (delivered after the images): it waits as long as a late transform does
                if err.reason in (SkipReason.TF_AFTER_BUFFER, SkipReason.TF_DISCONNECTED) and not tf_given_up:
                    return False
        return True

    @property
    def cost_s(self) -> float:
        """What integrating an image costs: the upper quartile of the last integrations' wall time
        (an image started within max_latency_s less it mostly ends within the bound; one slow
        integration does not make the node skip for long). 0 before the first."""
        costs = list(self.costs_s)  # one copy under the GIL: the diagnostics thread reads it too
        return float(np.percentile(costs, 75)) if costs else 0.0

    def _behind(self, wall_s: float, received: float) -> bool:
        """Whether the image just taken (received at `received`) is to be skipped: a newer one is
        ready to take its place, and waiting and integrating it would pass the latency bound. (An
        image only waiting for its tf is not the node falling behind: nothing newer is ready.)"""
        bound = self.live.max_latency_s
        if bound <= 0 or not self.pending or wall_s - received + self.cost_s <= bound:
            return False
        msg, stamp, newer_received = self.pending[0]
        return self._ready(msg, stamp, wall_s - newer_received)

    def _prepare_head(self) -> None:
        """While the oldest image waits for tf, decode it and let the models derive what the image
        alone gives (KinectFusion's and Fused's filtered pyramid, DepthFrame.derived): its tracking
        then starts when its tf arrives. Once per image; a problem is left for its turn to report."""
        msg, stamp, _ = self.pending[0]
        if self._prepared is not None and self._prepared[0] is msg:
            return
        if not self._camera_known(stamp):
            return
        try:
            frame = dataclasses.replace(frame_from_messages(msg, self.cameras.at(stamp)), derived={})
        except FrameError:
            return
        self.aggregator.prepare(frame)
        self._prepared = (msg, frame)

    def _frame(self, msg, stamp: int) -> DepthFrame:
        """The image's frame: the one prepared while it waited, where its camera is still the one
        it has now."""
        camera = self.cameras.at(stamp)
        prepared, self._prepared = self._prepared, None
        if prepared is not None and prepared[0] is msg and prepared[1].camera == camera:
            return prepared[1]
        return frame_from_messages(msg, camera)

    def poll(self, wall_s: float, max_images: int | None = None) -> int:
        """Integrate the pending images that are ready, oldest first (at most max_images), skipping
        those the latency bound leaves behind; returns how many were handled. The oldest image,
        not yet ready, is prepared meanwhile (_prepare_head)."""
        handled = 0
        self.integrated_received = []
        while self.pending and (max_images is None or handled < max_images):
            msg, stamp, received = self.pending[0]
            if not self._ready(msg, stamp, wall_s - received):
                self._prepare_head()
                break
            self.pending.popleft()
            handled += 1
            if self._behind(wall_s, received):
                message = f"image at {stamp / S:.3f} s skipped: {wall_s - received:.3f} s behind its receipt"
                self.behind += 1
                self._problem(SkipReason.BEHIND, message)
                self.aggregator.skip_frame(SkipReason.BEHIND, message)
                continue
            start = time.perf_counter()
            try:
                frame = self._frame(msg, stamp)
            except FrameError as err:
                self._problem(err.reason, str(err))
                self.aggregator.skip_frame(err.reason, str(err))
                continue
            for failure in self.aggregator.process(frame):
                self._problem(failure.reason, str(failure))
            self.integrated_received.append(received)
            self.costs_s.append(time.perf_counter() - start)
        self.handled += handled
        return handled

    def reset_all(self, why: str) -> None:
        self._prepared = None
        for _, stamp, _ in self.pending:  # counted, never lost silently
            self.aggregator.skip_frame(SkipReason.RESET, f"image at {stamp / S:.3f} s waiting when {why}")
        self.handled += len(self.pending)
        self.tf.clear(keep_static=True)
        self.cameras.clear()
        self.pending.clear()
        self.aggregator.reset()
        self.newest_stamp_ns.clear()
        self.newest_tf_stamp_ns = None
        self.resets += 1
        self.last_reset = why
        self._on_reset(why)


def warm_up(approach: str, params) -> None:
    """Run the approach's kernels once on a throwaway model (a flat wall seen three times), so that
    numba compiles or loads them now and not on the first live image: meanwhile the client
    library's queues would overflow and drop tf (seen as a 0.6 s tf gap in a ROS 2 test)."""
    camera = PinholeCamera(32, 24, 30.0, 30.0, 15.5, 11.5)
    compartment = Compartment("warm_up", 0.4, 0.4, 0.3)
    tf = TfBuffer()
    # the camera 0.35 m in front of the compartment's centre, looking in (optical z = -y, y = -z)
    T_C_S = np.array([[-1.0, 0, 0, 0], [0, 0, -1, 0.35], [0, -1, 0, 0], [0, 0, 0, 1]])
    tf.set_transform("warm_up", "warm_up_camera", 0, T_C_S, static=True)
    if dataclasses.is_dataclass(params) and hasattr(params, "voxel_size_m"):
        params = dataclasses.replace(params, voxel_size_m=max(params.voxel_size_m, 0.01))
    aggregator = SceneAggregator([compartment], approach, params, tf)
    depth = np.full((camera.height, camera.width), 0.5, np.float32)
    depth[:, :8] = np.nan  # invalid pixels take their branches too
    for n in range(3):
        aggregator.process(DepthFrame(depth, camera, (n + 1) * S // 10, "warm_up_camera"))
    aggregator.snapshot("warm_up")
    aggregator.surface("warm_up")
