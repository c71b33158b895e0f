"""scene_aggregator: the ROS 1 node (thesis §2.1, §2.3), a thin shell over LiveAggregator.

One worker thread applies every message in arrival order (tf, camera_info, images); rospy's
callbacks only queue. Services take the aggregator's lock, so a reply is a consistent snapshot and
images arriving meanwhile wait in the queue (or are dropped and counted when it is full).
"""

from __future__ import annotations

import queue
import sys
import threading
import time
from collections import Counter

import numpy as np

from shelfscan.compartment import Compartment
from shelfscan.config import params_to_dict
from shelfscan.errors import ShelfscanError, SkipReason
from shelfscan.io.outputs import colour_image
from shelfscan.live import LiveAggregator
from shelfscan.ros.settings import NodeSettings, load_settings

NODE_NAME = "scene_aggregator"


class SceneAggregatorNode:
    def __init__(self, settings: NodeSettings) -> None:
        import rospy
        from diagnostic_msgs.msg import DiagnosticArray
        from sensor_msgs.msg import CameraInfo, Image
        from shelfscan_msgs.srv import ManageCompartments, ReqAggSceneData, ResetCompartment
        from tf2_msgs.msg import TFMessage

        self.rospy = rospy
        self.settings = settings
        self.live = LiveAggregator(
            list(settings.compartments),
            settings.approach,
            settings.parameters,
            settings.live,
            on_problem=self._report_problem,
            on_reset=self._report_reset,
        )
        self.events: queue.Queue = queue.Queue(maxsize=settings.queue_size)
        self.received: Counter = Counter()
        self.dropped = 0
        self._stop = threading.Event()
        self._image_pubs: dict[str, object] = {}
        self._published_counts: dict[str, int] = {}
        self._Image = Image
        t = settings.topics
        rospy.Subscriber(t.tf, TFMessage, self._enqueue, callback_args="tf", queue_size=1000)
        rospy.Subscriber(t.tf_static, TFMessage, self._enqueue, callback_args="tf_static", queue_size=100)
        rospy.Subscriber(t.camera_info, CameraInfo, self._enqueue, callback_args="camera_info", queue_size=100)
        rospy.Subscriber(t.image, Image, self._enqueue, callback_args="image", queue_size=100, buff_size=2**25)
        self.diagnostics_pub = rospy.Publisher("/diagnostics", DiagnosticArray, queue_size=10)
        rospy.Service("req_agg_scene_data", ReqAggSceneData, self._serve_projection)
        rospy.Service("~reset_compartment", ResetCompartment, self._serve_reset)
        rospy.Service("~manage_compartments", ManageCompartments, self._serve_manage)
        self.worker = threading.Thread(target=self._work, name="integration", daemon=True)
        self.worker.start()
        if settings.publish_rate_hz > 0:
            rospy.Timer(rospy.Duration(1.0 / settings.publish_rate_hz), self._publish_status)
        rospy.loginfo(
            "%s: %s approach, %d compartment(s): %s; parameters %s",
            NODE_NAME,
            settings.approach,
            len(settings.compartments),
            ", ".join(c.frame_id for c in settings.compartments),
            params_to_dict(settings.parameters),
        )

    # --- input -------------------------------------------------------------------------------
    def _enqueue(self, msg, kind: str) -> None:
        self.received[kind] += 1
        event = (kind, msg, time.monotonic())
        if kind == "image":
            try:
                self.events.put_nowait(event)
            except queue.Full:
                self.dropped += 1
                self._report_problem(
                    SkipReason.QUEUE_FULL, f"integration queue full ({self.settings.queue_size}): image dropped"
                )
        else:
            self.events.put(event)  # tf and camera_info are small and must not be lost

    def _work(self) -> None:
        live = self.live
        while not self._stop.is_set():
            try:
                kind, msg, wall = self.events.get(timeout=0.05)
            except queue.Empty:
                live.poll(time.monotonic())
                continue
            try:
                if kind == "image":
                    live.on_image(msg, wall)
                elif kind == "camera_info":
                    live.on_camera_info(msg)
                else:
                    live.on_tf(msg, static=kind == "tf_static")
                live.poll(time.monotonic())
            except Exception as err:  # one bad message must not stop the node
                self.rospy.logerr("%s: %s message not used: %s", NODE_NAME, kind, err)

    def _report_problem(self, reason: SkipReason, message: str) -> None:
        self.rospy.logwarn("%s: %s (%s; logged once, counted in /diagnostics)", NODE_NAME, message, reason)

    def _report_reset(self, why: str) -> None:
        self.rospy.logwarn("%s: models and tf history cleared: %s", NODE_NAME, why)

    # --- services ----------------------------------------------------------------------------
    def _serve_projection(self, request):
        from shelfscan_msgs.srv import ReqAggSceneDataResponse

        response = ReqAggSceneDataResponse()
        frame_id = request.compartment_frame_id.lstrip("/")
        try:
            snapshot = self.live.aggregator.snapshot(frame_id)
        except ShelfscanError as err:
            response.success, response.message = False, str(err)
            return response
        state_compartment = self._compartment(frame_id)
        D = snapshot.projection
        image = response.projection
        image.header.frame_id = frame_id
        if snapshot.last_stamp_ns is not None:
            image.header.stamp = self.rospy.Time(nsecs=snapshot.last_stamp_ns)
            response.last_image_stamp = image.header.stamp
        image.height, image.width = D.shape  # rows i' along x, columns j' along z (eq. 2.13)
        image.encoding = "32FC1"
        image.is_bigendian = int(sys.byteorder == "big")
        image.step = D.shape[1] * 4
        image.data = np.ascontiguousarray(D, dtype=np.float32).tobytes()
        response.voxel_size_m = float(self.live.aggregator.params.voxel_size_m)
        c = state_compartment
        response.compartment_size_m.x, response.compartment_size_m.y, response.compartment_size_m.z = (
            c.width_m,
            c.depth_m,
            c.height_m,
        )
        response.images_integrated = snapshot.frames_integrated
        response.resets = self.live.resets
        response.success, response.message = True, ""
        self._publish_picture(frame_id, D, snapshot.frames_integrated)
        return response

    def _compartment(self, frame_id: str) -> Compartment:
        return self.live.aggregator.states[frame_id].compartment

    def _serve_reset(self, request):
        from shelfscan_msgs.srv import ResetCompartmentResponse

        try:
            self.live.aggregator.reset(request.compartment_frame_id.lstrip("/") or None)
        except ShelfscanError as err:
            return ResetCompartmentResponse(success=False, message=str(err))
        return ResetCompartmentResponse(success=True, message="")

    def _serve_manage(self, request):
        from shelfscan_msgs.srv import ManageCompartmentsRequest, ManageCompartmentsResponse

        agg = self.live.aggregator
        try:
            if request.action == ManageCompartmentsRequest.ADD:
                if len(request.size) != 3 or min(request.size) <= 0:
                    raise ShelfscanError(
                        f"size: expected [width, depth, height] > 0 in metres, got {list(request.size)}"
                    )
                agg.add_compartment(Compartment(request.frame_id.lstrip("/"), *map(float, request.size)))
            elif request.action == ManageCompartmentsRequest.REMOVE:
                agg.remove_compartment(request.frame_id.lstrip("/"))
            else:
                raise ShelfscanError(f"action: {request.action} is neither ADD (0) nor REMOVE (1)")
        except ShelfscanError as err:
            return ManageCompartmentsResponse(success=False, message=str(err), active_compartments=list(agg.states))
        return ManageCompartmentsResponse(success=True, message="", active_compartments=list(agg.states))

    # --- output for people -------------------------------------------------------------------
    def _publish_picture(self, frame_id: str, D: np.ndarray, count: int) -> None:
        pub = self._image_pubs.get(frame_id)
        if pub is None:
            name = "~projection/" + frame_id.replace("/", "_")
            pub = self._image_pubs[frame_id] = self.rospy.Publisher(name, self._Image, queue_size=1, latch=True)
        rgb = colour_image(D, self._compartment(frame_id).depth_m)
        msg = self._Image(
            height=rgb.shape[0],
            width=rgb.shape[1],
            encoding="rgb8",
            is_bigendian=0,
            step=rgb.shape[1] * 3,
            data=rgb.tobytes(),
        )
        msg.header.frame_id = frame_id
        msg.header.stamp = self.rospy.Time.now()
        pub.publish(msg)
        self._published_counts[frame_id] = count

    def _publish_status(self, _event=None) -> None:
        from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue

        agg = self.live.aggregator
        array = DiagnosticArray()
        array.header.stamp = self.rospy.Time.now()
        common = [KeyValue("received_" + k, str(v)) for k, v in sorted(self.received.items())]
        common += [
            KeyValue("dropped_queue_full", str(self.dropped)),
            KeyValue("resets", str(self.live.resets)),
            KeyValue("last_reset", self.live.last_reset),
            KeyValue("waiting", str(len(self.live.pending))),
        ]
        common += [KeyValue("problem_" + k, str(v)) for k, v in sorted(self.live.problems.items())]
        for frame_id, state in list(agg.states.items()):
            skipped = sum(state.skipped.values())
            level = DiagnosticStatus.WARN if (skipped or self.dropped) else DiagnosticStatus.OK
            values = [KeyValue("images_integrated", str(state.frames_integrated))]
            values += [KeyValue("skipped_" + k, str(v)) for k, v in sorted(state.skipped.items())]
            array.status.append(
                DiagnosticStatus(
                    level=level,
                    name=f"{NODE_NAME}: {frame_id}",
                    message=f"{state.frames_integrated} integrated, {skipped} skipped",
                    hardware_id=frame_id,
                    values=values + common,
                )
            )
            if self._published_counts.get(frame_id) != state.frames_integrated:
                self._publish_picture(frame_id, agg.snapshot(frame_id).projection, state.frames_integrated)
        self.diagnostics_pub.publish(array)

    def shutdown(self) -> None:
        self._stop.set()
        self.worker.join(timeout=2.0)


def run_node(config_path=None) -> int:
    try:
        import rospy
    except ImportError as err:
        raise ShelfscanError("the ROS 1 Python packages are not importable (rospy); see README 'ROS node'") from err
    try:
        import shelfscan_msgs.srv  # noqa: F401
    except ImportError as err:
        raise ShelfscanError("the shelfscan_msgs service module is not generated; run `make ros`") from err
    rospy.init_node(NODE_NAME)
    settings = load_settings(config_path, rospy.get_param("~", {}))
    if not settings.compartments:
        raise ShelfscanError("no compartments: give them in --config FILE.yaml or the ~compartments parameter")
    node = SceneAggregatorNode(settings)
    rospy.on_shutdown(node.shutdown)
    rospy.spin()
    return 0
