"""scene_aggregator: the ROS 1 node (thesis §2.1, §2.3), a thin shell over ros.core.NodeCore."""

from __future__ import annotations

import dataclasses
import time

import numpy as np

from shelfscan.config import params_to_dict
from shelfscan.errors import ShelfscanError
from shelfscan.io.outputs import colour_image
from shelfscan.ros.core import NODE_NAME, ImageLayout, NodeCore, articles_of, projection_image, rgb_image
from shelfscan.ros.settings import NodeSettings, load_settings


class SceneAggregatorNode:
    def __init__(self, settings: NodeSettings) -> None:
        import rospy
        from diagnostic_msgs.msg import DiagnosticArray
        from sensor_msgs.msg import CameraInfo, Image
        from shelfscan_msgs.srv import DetectBoxes, ManageCompartments, ReqAggSceneData, ResetCompartment
        from tf2_msgs.msg import TFMessage

        self.rospy = rospy
        self.settings = settings
        logs = {"info": rospy.loginfo, "warn": rospy.logwarn, "error": rospy.logerr}
        self.core = NodeCore(settings, lambda level, text: logs[level](text))
        self._image_pubs: dict[str, object] = {}
        self._published_counts: dict[str, int] = {}
        self._Image = Image
        t = settings.topics
        enqueue = lambda msg, kind: self.core.enqueue(kind, msg)  # noqa: E731
        rospy.Subscriber(t.tf, TFMessage, enqueue, callback_args="tf", queue_size=1000)
        rospy.Subscriber(t.tf_static, TFMessage, enqueue, callback_args="tf_static", queue_size=100)
        rospy.Subscriber(t.camera_info, CameraInfo, enqueue, callback_args="camera_info", queue_size=100)
        rospy.Subscriber(t.image, Image, enqueue, callback_args="image", queue_size=100, buff_size=2**25)
        self.diagnostics_pub = rospy.Publisher("/diagnostics", DiagnosticArray, queue_size=10)
        rospy.Service("req_agg_scene_data", ReqAggSceneData, self._serve_projection)
        rospy.Service("~reset_compartment", ResetCompartment, self._serve_reset)
        rospy.Service("~manage_compartments", ManageCompartments, self._serve_manage)
        rospy.Service("~detect_boxes", DetectBoxes, self._serve_detect)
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

    # --- services ----------------------------------------------------------------------------
    def _serve_projection(self, request):
        from shelfscan_msgs.srv import ReqAggSceneDataResponse

        response = ReqAggSceneDataResponse()
        frame_id = request.compartment_frame_id.lstrip("/")
        try:
            snapshot, counts, message = self.core.map_request(frame_id)
        except ShelfscanError as err:
            response.success, response.message = False, str(err)
            return response
        response.images_skipped, response.images_skipped_behind = counts["skipped"], counts["behind"]
        image = response.projection
        _fill_image(image, projection_image(snapshot.projection))
        image.header.frame_id = frame_id
        if snapshot.last_stamp_ns is not None:
            image.header.stamp = self.rospy.Time(nsecs=snapshot.last_stamp_ns)
            response.last_image_stamp = image.header.stamp
        response.voxel_size_m = float(self.core.aggregator.params.voxel_size_m)
        c = self.core.compartment(frame_id)
        size = response.compartment_size_m
        size.x, size.y, size.z = c.width_m, c.depth_m, c.height_m
        response.images_integrated = snapshot.frames_integrated
        response.resets = self.core.live.resets
        response.success, response.message = True, message
        self._publish_picture(frame_id, snapshot.projection, snapshot.frames_integrated)
        return response

    def _serve_reset(self, request):
        from shelfscan_msgs.srv import ResetCompartmentResponse

        success, message = self.core.reset(request.compartment_frame_id)
        return ResetCompartmentResponse(success=success, message=message)

    def _serve_manage(self, request):
        from shelfscan_msgs.srv import ManageCompartmentsResponse

        success, message, active = self.core.manage(
            request.action, request.frame_id, request.size, articles_of(request)
        )
        return ManageCompartmentsResponse(success=success, message=message, active_compartments=active)

    def _serve_detect(self, request):
        from geometry_msgs.msg import Point
        from shelfscan_msgs.msg import BoxFace
        from shelfscan_msgs.srv import DetectBoxesResponse

        frame_id = request.compartment_frame_id.lstrip("/")
        try:
            snapshot, counts, message, faces = self.core.detect(frame_id)
        except ShelfscanError as err:
            return DetectBoxesResponse(success=False, message=str(err))
        response = DetectBoxesResponse(
            success=True,
            message=message,
            images_integrated=snapshot.frames_integrated,
            images_skipped=counts["skipped"],
            images_skipped_behind=counts["behind"],
        )
        if snapshot.last_stamp_ns is not None:
            response.last_image_stamp = self.rospy.Time(nsecs=snapshot.last_stamp_ns)
        for face in faces:
            box = BoxFace(**{k: v for k, v in face.to_json().items() if k != "pick_point_m"})
            box.pick_point = Point(*self.core.pick_point_C(frame_id, face))
            response.boxes.append(box)
        return response

    # --- output for people -------------------------------------------------------------------
    def _publish_picture(self, frame_id: str, D: np.ndarray, count: int) -> None:
        pub = self._image_pubs.get(frame_id)
        if pub is None:
            name = "~projection/" + frame_id.replace("/", "_")
            pub = self._image_pubs[frame_id] = self.rospy.Publisher(name, self._Image, queue_size=1, latch=True)
        msg = self._Image()
        _fill_image(msg, rgb_image(colour_image(D, self.core.compartment(frame_id).depth_m)))
        msg.header.frame_id = frame_id
        msg.header.stamp = self.rospy.Time.now()
        pub.publish(msg)
        self._published_counts[frame_id] = count

    def _publish_status(self, _event=None) -> None:
        from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue

        array = DiagnosticArray()
        array.header.stamp = self.rospy.Time.now()
        for entry in self.core.status():
            array.status.append(
                DiagnosticStatus(
                    level=DiagnosticStatus.WARN if entry.warn else DiagnosticStatus.OK,
                    name=f"{NODE_NAME}: {entry.frame_id}",
                    message=entry.message,
                    hardware_id=entry.frame_id,
                    values=[KeyValue(k, v) for k, v in entry.values],
                )
            )
            # a projection for people each: made when the stream pauses, never stalling integration
            if self._published_counts.get(entry.frame_id) != entry.frames_integrated and not self.core.streaming():
                snapshot = self.core.aggregator.snapshot(entry.frame_id)
                self._publish_picture(entry.frame_id, snapshot.projection, snapshot.frames_integrated)
        self.diagnostics_pub.publish(array)

    def shutdown(self) -> None:
        self.core.shutdown()


def _fill_image(msg, layout: ImageLayout) -> None:
    for name, value in dataclasses.asdict(layout).items():
        setattr(msg, name, value)


def _wait_for_master(poll_s: float = 0.5) -> int:
    """Wait for the ROS master (rospy.init_node would, but a signal then ends it in a traceback);
    SIGINT or SIGTERM meanwhile: one line, and the exit status 128 + the signal's number (else 0)."""
    import os
    import signal
    import sys

    import rosgraph

    got: list[int] = []
    previous = {
        sig: signal.signal(sig, lambda signum, _frame: got.append(signum)) for sig in (signal.SIGINT, signal.SIGTERM)
    }
    uri = os.environ.get("ROS_MASTER_URI", "http://localhost:11311")
    try:
        said = False
        while not got and not rosgraph.is_master_online():
            if not said:
                print(f"{NODE_NAME}: waiting for the ROS master at {uri}", file=sys.stderr, flush=True)
                said = True
            time.sleep(poll_s)
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    if got:
        name = signal.Signals(got[0]).name
        print(f"{NODE_NAME}: stopped by {name} while waiting for the ROS master at {uri}", file=sys.stderr)
        return 128 + got[0]
    return 0


def run_node(config_path=None) -> int:
    try:
        import rospy
    except ImportError as err:
        raise ShelfscanError("the ROS 1 Python packages are not importable (rospy); see README 'ROS node'") from err
    try:
        import shelfscan_msgs.srv  # noqa: F401
    except ImportError as err:
        raise ShelfscanError("the shelfscan_msgs service module is not generated; run `make ros`") from err
    stopped = _wait_for_master()
    if stopped:
        return stopped
    rospy.init_node(NODE_NAME)
    settings = load_settings(config_path, rospy.get_param("~", {}))
    if not settings.compartments:
        raise ShelfscanError("no compartments: give them in --config FILE.yaml or the ~compartments parameter")
    node = SceneAggregatorNode(settings)
    rospy.on_shutdown(node.shutdown)
    rospy.spin()
    return 0
