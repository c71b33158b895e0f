"""scene_aggregator: the ROS 2 node, the ROS 1 node's behaviour and interface over rclpy, a thin
shell over ros.core.NodeCore.

QoS as ROS 2 users expect: depth images and camera_info with their publishers' reliability
(reliable where all are, else best-effort, which accepts both; or as `sensor_reliability` says);
/tf reliable; /tf_static reliable and transient-local (a static transform published before the node
starts arrives); the projection images and surface clouds reliable and transient-local (a late rviz2
or Foxglove sees the last one, like a latched ROS 1 topic). Parameters are ROS 2 parameters (`--ros-args --params-file
node.yaml`; settings.from_ros2_parameters); use_sim_time makes the node's clock follow /clock.
"""

from __future__ import annotations

import array
import dataclasses
import threading
from collections.abc import Sequence

import numpy as np

from shelfscan.config import params_to_dict
from shelfscan.errors import ShelfscanError
from shelfscan.io.outputs import colour_image
from shelfscan.ros.core import NODE_NAME, ImageLayout, NodeCore, articles_of, projection_image, rgb_image
from shelfscan.ros.settings import NodeSettings, from_ros2_parameters, load_settings

S = 1_000_000_000


def time_msg(stamp_ns: int):
    from builtin_interfaces.msg import Time

    return Time(sec=stamp_ns // S, nanosec=stamp_ns % S)


def _image_msg(layout: ImageLayout):
    from sensor_msgs.msg import Image

    fields = dataclasses.asdict(layout)
    fields["data"] = array.array("B", layout.data)  # rclpy's fast path for uint8[]
    return Image(**fields)


def cloud_msg(points: np.ndarray, normals: np.ndarray | None):
    """sensor_msgs/PointCloud2 of float32 x, y, z (and normal_x, normal_y, normal_z), unorganised."""
    from sensor_msgs.msg import PointCloud2, PointField

    names = ["x", "y", "z"] + (["normal_x", "normal_y", "normal_z"] if normals is not None else [])
    columns = [points] + ([normals] if normals is not None else [])
    data = np.hstack(columns).astype(np.float32) if len(points) else np.zeros((0, len(names)), np.float32)
    return PointCloud2(
        height=1,
        width=len(points),
        fields=[PointField(name=n, offset=4 * i, datatype=PointField.FLOAT32, count=1) for i, n in enumerate(names)],
        is_bigendian=False,
        point_step=4 * len(names),
        row_step=4 * len(names) * len(points),
        data=array.array("B", np.ascontiguousarray(data).tobytes()),
        is_dense=True,
    )


def _plain(value):
    """rclpy gives array parameters as array.array or lists; the settings parser wants lists."""
    if isinstance(value, Sequence | array.array) and not isinstance(value, str):
        return list(value)
    return value


class SceneAggregatorNode2:
    """node: services, parameters, outputs; input_node: the subscriptions, spun by an executor of
    their own so that a service call never holds up the input (rclpy's multi-threaded executor
    was tried: its per-callback cost let 100 Hz tf fall 0.1-3 s behind the images)."""

    def __init__(self, node, input_node, settings: NodeSettings) -> None:
        from diagnostic_msgs.msg import DiagnosticArray
        from rclpy.clock import Clock, ClockType
        from rclpy.event_handler import SubscriptionEventCallbacks
        from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
        from sensor_msgs.msg import CameraInfo, Image, PointCloud2
        from shelfscan_msgs.srv import DetectBoxes, ManageCompartments, ReqAggSceneData, ResetCompartment
        from tf2_msgs.msg import TFMessage

        self.node = node
        self.settings = settings
        logger = node.get_logger()
        logs = {"info": logger.info, "warn": logger.warning, "error": logger.error}
        self.core = NodeCore(settings, lambda level, text: logs[level](text))
        # tf comes at 100 Hz and more, and rclpy's executor falls behind in bursts: a shallow reader
        # history drops samples of even a reliable topic (seen with depth 100)
        tf = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
        tf_static = QoSProfile(
            depth=100, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL
        )
        self.latched = QoSProfile(
            depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL
        )
        self.input_node = input_node
        self._qos = (QoSProfile, ReliabilityPolicy, SubscriptionEventCallbacks)
        t = settings.topics
        self._subscribe(t.tf, TFMessage, "tf", tf)
        self._subscribe(t.tf_static, TFMessage, "tf_static", tf_static)
        # depth images and camera_info: subscribed once a publisher shows, with its reliability
        # (settings.sensor_reliability "auto", as rosbag2 records): reliable where every publisher
        # is (a best-effort 640x480 stream lost half its images to fragments on loopback), else
        # best-effort, which accepts both; a best-effort publisher joining later turns a reliable
        # subscription best-effort
        self._sensors = {"camera_info": (t.camera_info, CameraInfo), "image": (t.image, Image)}
        self._sensor_subs: dict[str, tuple[object, bool]] = {}
        steady = Clock(clock_type=ClockType.STEADY_TIME)
        self._adapt_sensor_qos()
        input_node.create_timer(0.1, self._adapt_sensor_qos, clock=steady)
        self._Image, self._PointCloud2 = Image, PointCloud2
        self._pubs: dict[tuple[str, str], object] = {}
        self._published_counts: dict[str, int] = {}
        self.diagnostics_pub = node.create_publisher(DiagnosticArray, "/diagnostics", 10)
        node.create_service(ReqAggSceneData, "req_agg_scene_data", self._serve_projection)
        node.create_service(ResetCompartment, "~/reset_compartment", self._serve_reset)
        node.create_service(ManageCompartments, "~/manage_compartments", self._serve_manage)
        node.create_service(DetectBoxes, "~/detect_boxes", self._serve_detect)
        if settings.publish_rate_hz > 0:
            # a steady timer: diagnostics keep coming while a played bag's /clock stands still
            node.create_timer(1.0 / settings.publish_rate_hz, self._publish_status, clock=steady)
        logger.info(
            f"{NODE_NAME}: {settings.approach} approach, {len(settings.compartments)} compartment(s): "
            f"{', '.join(c.frame_id for c in settings.compartments)}; parameters {params_to_dict(settings.parameters)}"
        )

    def _subscribe(self, topic, msg_type, kind, qos):
        # messages DDS dropped before the node took them are counted too (lost_KIND)
        _, _, SubscriptionEventCallbacks = self._qos
        events = SubscriptionEventCallbacks(
            message_lost=lambda status: self.core.lost_messages(kind, status.total_count_change)
        )
        return self.input_node.create_subscription(
            msg_type, topic, lambda msg: self.core.enqueue(kind, msg), qos, event_callbacks=events
        )

    def _adapt_sensor_qos(self) -> None:
        QoSProfile, ReliabilityPolicy, _ = self._qos
        choice = self.settings.sensor_reliability
        for kind, (topic, msg_type) in self._sensors.items():
            current = self._sensor_subs.get(kind)
            if choice == "auto":
                offered = [i.qos_profile.reliability for i in self.input_node.get_publishers_info_by_topic(topic)]
                if not offered:
                    continue
                reliable = all(r == ReliabilityPolicy.RELIABLE for r in offered)
                if current is not None and (reliable or not current[1]):
                    continue  # still reliable as every publisher is, or best-effort (takes them all)
            elif current is None:
                reliable = choice == "reliable"
            else:
                continue
            if current is not None:
                self.input_node.destroy_subscription(current[0])
            policy = ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT
            self._sensor_subs[kind] = (
                self._subscribe(topic, msg_type, kind, QoSProfile(depth=100, reliability=policy)),
                reliable,
            )
            self.node.get_logger().info(f"{NODE_NAME}: {topic} subscribed {'reliable' if reliable else 'best-effort'}")

    # --- services ----------------------------------------------------------------------------
    def _serve_projection(self, request, response):
        frame_id = request.compartment_frame_id.lstrip("/")
        try:
            snapshot, counts, message = self.core.map_request(frame_id)
        except ShelfscanError as err:
            response.success, response.message = False, str(err)
            return response
        response.images_skipped, response.images_skipped_behind = counts["skipped"], counts["behind"]
        response.projection = _image_msg(projection_image(snapshot.projection))
        response.projection.header.frame_id = frame_id
        if snapshot.last_stamp_ns is not None:
            response.last_image_stamp = time_msg(snapshot.last_stamp_ns)
            response.projection.header.stamp = response.last_image_stamp
        response.voxel_size_m = float(self.core.aggregator.params.voxel_size_m)
        c = self.core.compartment(frame_id)
        size = response.compartment_size_m
        size.x, size.y, size.z = c.width_m, c.depth_m, c.height_m
        response.images_integrated = snapshot.frames_integrated
        response.resets = self.core.live.resets
        response.success, response.message = True, message
        return response

    def _serve_reset(self, request, response):
        response.success, response.message = self.core.reset(request.compartment_frame_id)
        return response

    def _serve_manage(self, request, response):
        response.success, response.message, response.active_compartments = self.core.manage(
            request.action, request.frame_id, request.size, articles_of(request)
        )
        return response

    def _serve_detect(self, request, response):
        from geometry_msgs.msg import Point
        from shelfscan_msgs.msg import BoxFace

        frame_id = request.compartment_frame_id.lstrip("/")
        try:
            snapshot, counts, message, faces = self.core.detect(frame_id)
        except ShelfscanError as err:
            response.success, response.message = False, str(err)
            return response
        response.success, response.message = True, message
        response.images_integrated = snapshot.frames_integrated
        response.images_skipped, response.images_skipped_behind = counts["skipped"], counts["behind"]
        if snapshot.last_stamp_ns is not None:
            response.last_image_stamp = time_msg(snapshot.last_stamp_ns)
        for face in faces:
            x, y, z = self.core.pick_point_C(frame_id, face)
            box = BoxFace(**{k: v for k, v in face.to_json().items() if k != "pick_point_m"})
            box.pick_point = Point(x=x, y=y, z=z)
            response.boxes.append(box)
        return response

    # --- output for people -------------------------------------------------------------------
    def _publisher(self, what: str, frame_id: str, msg_type):
        key = (what, frame_id)
        if key not in self._pubs:
            self._pubs[key] = self.node.create_publisher(
                msg_type, f"~/{what}/{frame_id.replace('/', '_')}", self.latched
            )
        return self._pubs[key]

    def _publish_model(self, frame_id: str) -> None:
        """The colour-mapped projection and the surface cloud, each a consistent snapshot."""
        snapshot = self.core.aggregator.snapshot(frame_id)
        picture = _image_msg(rgb_image(colour_image(snapshot.projection, self.core.compartment(frame_id).depth_m)))
        picture.header.frame_id = frame_id
        picture.header.stamp = self.node.get_clock().now().to_msg()
        self._publisher("projection", frame_id, self._Image).publish(picture)
        points, normals, _ = self.core.aggregator.surface(frame_id)
        cloud = cloud_msg(points, normals)
        cloud.header = picture.header
        self._publisher("cloud", frame_id, self._PointCloud2).publish(cloud)
        self._published_counts[frame_id] = snapshot.frames_integrated

    def _publish_status(self) -> None:
        from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue

        array_msg = DiagnosticArray()
        array_msg.header.stamp = self.node.get_clock().now().to_msg()
        for entry in self.core.status():
            array_msg.status.append(
                DiagnosticStatus(
                    level=DiagnosticStatus.WARN if entry.warn else DiagnosticStatus.OK,
                    name=f"{NODE_NAME}: {entry.frame_id}",
                    message=entry.message,
                    hardware_id=entry.frame_id,
                    values=[KeyValue(key=k, value=v) for k, v in entry.values],
                )
            )
            # a projection for people each: made when the stream pauses, never stalling integration
            if self._published_counts.get(entry.frame_id) != entry.frames_integrated and not self.core.streaming():
                try:
                    self._publish_model(entry.frame_id)
                except ShelfscanError:  # removed meanwhile
                    pass
        self.diagnostics_pub.publish(array_msg)

    def shutdown(self) -> None:
        self.core.shutdown()


def _spin(executor) -> None:
    from rclpy.executors import ExternalShutdownException

    try:
        executor.spin()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass


def run_node2(config_path=None, ros_args: list[str] | None = None) -> int:
    try:
        import rclpy
        from rclpy.executors import SingleThreadedExecutor
    except ImportError as err:
        raise ShelfscanError(
            "rclpy is not importable: run the ROS 2 venv's shelfscan (make ros2; README 'ROS 2')"
        ) from err
    try:
        import shelfscan_msgs.srv  # noqa: F401
        import tf2_msgs.msg  # noqa: F401
    except ImportError as err:
        raise ShelfscanError(f"{err.name} is not generated in this venv; run `make ros2`") from err
    rclpy.init(args=["shelfscan", *(ros_args or [])])
    node = rclpy.create_node(
        NODE_NAME, allow_undeclared_parameters=True, automatically_declare_parameters_from_overrides=True
    )
    input_node = rclpy.create_node(NODE_NAME + "_input")
    aggregator = None
    executors = []
    try:
        flat = {name: _plain(p.value) for name, p in node.get_parameters_by_prefix("").items()}
        config_param, ros_params = from_ros2_parameters(flat)
        settings = load_settings(config_path or config_param, ros_params)
        if not settings.compartments:
            raise ShelfscanError(
                "no compartments: give them in --config FILE.yaml or the compartments parameter (README 'ROS 2')"
            )
        aggregator = SceneAggregatorNode2(node, input_node, settings)
        executors = [SingleThreadedExecutor(), SingleThreadedExecutor()]
        executors[0].add_node(node)
        executors[1].add_node(input_node)
        threading.Thread(target=_spin, args=(executors[1],), name="ros2-input", daemon=True).start()
        _spin(executors[0])
    finally:
        for executor in executors:
            executor.shutdown(timeout_sec=2.0)
        if aggregator is not None:
            aggregator.shutdown()
        input_node.destroy_node()
        node.destroy_node()
        rclpy.try_shutdown()
    return 0
