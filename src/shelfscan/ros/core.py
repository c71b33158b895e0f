"""What the ROS 1 and ROS 2 nodes share, free of either client library: the message queue and its
integration thread over LiveAggregator, the services' logic, the diagnostics' values and the
projection's image layout. Each node is a shell that turns these into its own messages.

One worker thread applies every message in arrival order (tf, camera_info, images), all that are
queued before it integrates an image, and again before the next; the client library's callbacks
only queue. So the live layer always knows the newest image when it decides to skip one that the
latency bound leaves behind (LiveParams.max_latency_s). Services take the aggregator's lock, so a
reply is a consistent snapshot; a map request first waits (at most settle_s) until every image
received before it has been integrated or skipped. Images arriving meanwhile wait (up to
`queue_size` of them; beyond it the oldest are dropped and counted).
"""

from __future__ import annotations

import queue
import sys
import threading
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from shelfscan.aggregator import Snapshot
from shelfscan.compartment import Compartment, compartment_from_entry
from shelfscan.detection.boxes import BoxFace, detect_boxes
from shelfscan.errors import ShelfscanError, SkipReason
from shelfscan.live import LiveAggregator, warm_up
from shelfscan.recon.grid import VoxelGrid
from shelfscan.ros.settings import NodeSettings

NODE_NAME = "scene_aggregator"
ADD, REMOVE = 0, 1  # ManageCompartments' action constants (both interface definitions)
STREAM_IDLE_S = 0.5  # no image for this long: the stream has paused (a scan ended)


@dataclass(frozen=True)
class ImageLayout:
    """The fields of a sensor_msgs/Image, the same in ROS 1 and ROS 2."""

    height: int
    width: int
    encoding: str
    is_bigendian: int
    step: int
    data: bytes


def projection_image(D: np.ndarray) -> ImageLayout:
    """32FC1, metres, rows i' along x and columns j' along z (eq. 2.13), as projection.npy."""
    return ImageLayout(
        D.shape[0],
        D.shape[1],
        "32FC1",
        int(sys.byteorder == "big"),
        D.shape[1] * 4,
        np.ascontiguousarray(D, np.float32).tobytes(),
    )


def rgb_image(rgb: np.ndarray) -> ImageLayout:
    return ImageLayout(rgb.shape[0], rgb.shape[1], "rgb8", 0, rgb.shape[1] * 3, np.ascontiguousarray(rgb).tobytes())


@dataclass(frozen=True)
class CompartmentStatus:
    """One diagnostics entry: a compartment's counts, plus the node's common values."""

    frame_id: str
    warn: bool
    message: str
    values: list[tuple[str, str]]
    frames_integrated: int


class NodeCore:
    """The queue, the integration thread and the services' logic of a scene_aggregator node.

    log(level, text) with level one of "info", "warn", "error" is the client library's logger.
    """

    def __init__(self, settings: NodeSettings, log: Callable[[str, str], None]) -> None:
        self.settings = settings
        self.log = log
        warm_up(settings.approach, settings.parameters)  # before any message can queue up
        self.live = LiveAggregator(
            list(settings.compartments),
            settings.approach,
            settings.parameters,
            settings.live,
            on_problem=lambda reason, message: log(
                "warn", f"{NODE_NAME}: {message} ({reason}; logged once, counted in /diagnostics)"
            ),
            on_reset=lambda why: log("warn", f"{NODE_NAME}: models and tf history cleared: {why}"),
        )
        self.events: queue.Queue = queue.Queue(maxsize=settings.queue_size)
        self.received: Counter = Counter()
        self.dropped = 0
        self.lost: Counter = Counter()  # messages the transport dropped before the node took them
        self.latency_s: list[float] = []  # image received -> integrated, the newest ones
        self.last_image_s = -float("inf")  # when the newest image was received (monotonic)
        self._stop = threading.Event()
        self.resetting = threading.Event()
        self.worker = threading.Thread(target=self._work, name="integration", daemon=True)
        self.worker.start()

    @property
    def aggregator(self):
        return self.live.aggregator

    # --- input -------------------------------------------------------------------------------
    def enqueue(self, kind: str, msg) -> None:
        """kind: image, camera_info, tf or tf_static. Called from the client library's callbacks."""
        self.received[kind] += 1
        event = (kind, msg, time.monotonic())
        if kind == "image":
            self.last_image_s = event[2]
        if kind == "image":
            try:
                self.events.put_nowait(event)
            except queue.Full:
                self._count_dropped()
        else:
            self.events.put(event)  # tf and camera_info are small and must not be lost

    def _count_dropped(self) -> None:
        self.dropped += 1
        if self.dropped == 1:
            self.log(
                "warn",
                f"{NODE_NAME}: integration queue full ({self.settings.queue_size}): image dropped "
                f"({SkipReason.QUEUE_FULL}; logged once, counted in /diagnostics)",
            )

    def lost_messages(self, kind: str, count: int) -> None:
        """The client library reports messages of a topic lost in transport (ROS 2's message_lost)."""
        if count > 0:
            if not self.lost[kind]:
                self.log(
                    "warn", f"{NODE_NAME}: {kind} messages lost before the node took them (counted in /diagnostics)"
                )
            self.lost[kind] += count

    def _work(self) -> None:
        """Apply every queued message (cheap: tf into the buffer, images onto the pending list),
        then integrate what is ready, one image at a time with what arrived meanwhile applied in
        between: an image never waits for tf that has arrived but still stands in the queue behind
        it, and the newest image is known when an older one is skipped."""
        while not self._stop.is_set():
            try:
                batch = [self.events.get(timeout=0.05)]
            except queue.Empty:
                self._poll()
                continue
            self._apply_all(batch)
            self._poll()

    def _apply_all(self, batch: list) -> None:
        while len(batch) < self.settings.queue_size:
            try:
                batch.append(self.events.get_nowait())
            except queue.Empty:
                break
        for kind, msg, wall in batch:
            self._apply(kind, msg, wall)

    def _apply(self, kind: str, msg, wall: float) -> None:
        live = self.live
        try:
            if kind == "image":
                live.on_image(msg, wall)
                if len(live.pending) > self.settings.queue_size:  # integration is behind: drop the oldest
                    live.pending.popleft()
                    self._count_dropped()
            elif kind == "camera_info":
                live.on_camera_info(msg)
            else:
                live.on_tf(msg, static=kind == "tf_static")
        except Exception as err:  # noqa: BLE001 - one bad message must not stop the node
            self.log("error", f"{NODE_NAME}: {kind} message not used: {err}")

    def _poll(self) -> None:
        while not self._stop.is_set() and self.live.poll(time.monotonic(), max_images=1):
            now = time.monotonic()
            self.latency_s = (self.latency_s + [now - wall for wall in self.live.integrated_received])[-1000:]
            self._apply_all([])  # what arrived while it integrated

    def streaming(self, idle_s: float = STREAM_IDLE_S) -> bool:
        """Whether images are coming in (one within idle_s): the pictures and clouds for people,
        a projection each, wait until the stream pauses, so as not to stall integration."""
        return time.monotonic() - self.last_image_s < idle_s

    # --- the reply's wait --------------------------------------------------------------------
    @property
    def images_accounted(self) -> int:
        """Images received that are integrated, skipped or dropped (none still waiting)."""
        return self.live.handled + self.dropped

    def settle(self) -> bool:
        """Wait (at most settle_s) until every image received so far is integrated or skipped;
        whether it came to that."""
        target = self.received["image"]
        deadline = time.monotonic() + self.settings.live.settle_s
        while self.images_accounted < target:
            if time.monotonic() >= deadline or not self.worker.is_alive():
                return False
            time.sleep(0.002)
        return True

    def stream_counts(self, frame_id: str) -> dict[str, int]:
        """The reply's counts for one compartment since its last reset: images integrated, skipped
        (every reason) and skipped to keep the latency bound."""
        state = self.aggregator.states[frame_id]
        return {
            "integrated": state.frames_integrated,
            "skipped": int(sum(state.skipped.values())),
            "behind": int(state.skipped.get(SkipReason.BEHIND, 0)),
        }

    def shutdown(self) -> None:
        self._stop.set()
        self.worker.join(timeout=2.0)

    # --- services ----------------------------------------------------------------------------
    def compartment(self, frame_id: str) -> Compartment:
        return self.aggregator.states[frame_id].compartment

    def reset(self, frame_id: str) -> tuple[bool, str]:
        """Empty one compartment's model, or every model for an empty frame id."""
        self.resetting.set()
        try:
            self.aggregator.reset(frame_id.lstrip("/") or None)
        except ShelfscanError as err:
            return False, str(err)
        finally:
            self.resetting.clear()
        return True, ""

    def map_request(self, frame_id: str) -> tuple[Snapshot, dict[str, int], str]:
        """(snapshot, stream counts, message) for a map request: refused at once during a reset or
        for an unknown compartment (ShelfscanError); else once every image received before the
        request is integrated or skipped (at most settle_s: the message says when some still wait)."""
        frame_id = frame_id.lstrip("/")
        if self.resetting.is_set():
            raise ShelfscanError("a reset is in progress: ask again once it is done")
        if frame_id not in self.aggregator.states:
            raise ShelfscanError(
                f"compartment '{frame_id}' is not active (active: {', '.join(self.aggregator.states)})"
            )
        waiting = (
            ""
            if self.settle()
            else (
                f"{self.received['image'] - self.images_accounted} image(s) received before the request still "
                f"waiting after settle_s = {self.settings.live.settle_s} s"
            )
        )
        snapshot = self.aggregator.snapshot(frame_id)
        return snapshot, self.stream_counts(frame_id), waiting

    def manage(self, action: int, frame_id: str, size, articles=()) -> tuple[bool, str, list[str]]:
        """ADD a compartment of size [width, depth, height] m (with the articles it stores:
        [{name, size}, ...]), checked as a compartments file's entry, or REMOVE one."""
        agg = self.aggregator
        try:
            if action == ADD:
                entry = {"frame_id": frame_id, "size": [float(v) for v in size]}
                if articles:
                    entry["articles"] = list(articles)
                agg.add_compartment(compartment_from_entry(entry, "manage_compartments"))
            elif action == REMOVE:
                agg.remove_compartment(frame_id.lstrip("/"))
            else:
                raise ShelfscanError(f"action: {action} is neither ADD ({ADD}) nor REMOVE ({REMOVE})")
        except (ShelfscanError, ValueError, MemoryError) as err:  # an untrusted request never stops the node
            return False, str(err), list(agg.states)
        return True, "", list(agg.states)

    def detect(self, frame_id: str) -> tuple[Snapshot, dict[str, int], str, list[BoxFace]]:
        """The box faces of one compartment's map, as map_request gives it."""
        frame_id = frame_id.lstrip("/")
        snapshot, counts, message = self.map_request(frame_id)
        compartment = self.compartment(frame_id)
        grid = VoxelGrid.for_compartment(compartment, self.aggregator.params.voxel_size_m)
        front_map = self.aggregator.params.front_map
        faces = detect_boxes(snapshot.projection, grid, compartment, self.settings.detect, front_map=front_map)
        return snapshot, counts, message, faces

    def pick_point_C(self, frame_id: str, face: BoxFace) -> tuple[float, float, float]:
        """A face's pick point as a point of the compartment frame (y: the face's plane)."""
        x, z, distance = face.pick_point
        return x, self.compartment(frame_id).depth_m / 2 - distance, z

    # --- diagnostics -------------------------------------------------------------------------
    def status(self) -> list[CompartmentStatus]:
        """Per compartment: its counts and the node's (received, dropped, resets, problems, latency)."""
        common = [("received_" + k, str(v)) for k, v in sorted(self.received.items())]
        common += [
            ("dropped_queue_full", str(self.dropped)),
            ("resets", str(self.live.resets)),
            ("last_reset", self.live.last_reset),
            ("waiting", str(len(self.live.pending))),
            ("behind_since_start", str(self.live.behind)),  # skipped_behind: a compartment's, since its reset
            ("integration_ms", f"{self.live.cost_s * 1e3:.1f}"),
        ]
        if self.latency_s:
            latency_ms = np.asarray(self.latency_s) * 1e3
            common += [
                ("latency_ms_median", f"{np.median(latency_ms):.1f}"),
                ("latency_ms_p95", f"{np.percentile(latency_ms, 95):.1f}"),
                ("latency_ms_max", f"{latency_ms.max():.1f}"),
            ]
        common += [("lost_" + k, str(v)) for k, v in sorted(self.lost.items())]
        common += [("problem_" + k, str(v)) for k, v in sorted(self.live.problems.items())]
        out = []
        for frame_id, state in list(self.aggregator.states.items()):
            skipped = sum(state.skipped.values())
            values = [("images_integrated", str(state.frames_integrated))]
            values += [("skipped_" + k, str(v)) for k, v in sorted(state.skipped.items())]
            out.append(
                CompartmentStatus(
                    frame_id,
                    bool(skipped or self.dropped or self.lost),
                    f"{state.frames_integrated} integrated, {skipped} skipped",
                    values + common,
                    state.frames_integrated,
                )
            )
        return out


def articles_of(request) -> list[dict]:
    """A ManageCompartments request's articles (shelfscan_msgs/Article) as compartments-file entries."""
    return [{"name": a.name, "size": [a.width_m, a.depth_m, a.height_m]} for a in request.articles]
