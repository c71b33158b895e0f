"""`shelfscan play BAG`: a ROS 1 or ROS 2 bag, read with rosbags, published into a ROS 2 graph at
recorded speed, with /clock (rosbag2's `ros2 bag play` is not on PyPI).

Each message keeps its recorded gap to the first one (scaled by the rate); /clock carries the record
time of the message about to go out; /tf_static is reliable and transient-local, so a node that
starts later still gets it while the player lingers. Messages are converted field by field into the
ROS 2 type of the same name (ROS 1's CameraInfo K, P... are ROS 2's k, p...; ROS 1's header seq has
no ROS 2 field and is dropped).
"""

from __future__ import annotations

import array
import importlib
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar

import numpy as np

from shelfscan.config import check_ranges
from shelfscan.errors import InputError, ShelfscanError
from shelfscan.io.bag import BagRecording
from shelfscan.ros.node2 import time_msg

_TYPECODES = {
    "boolean": "B",
    "octet": "B",
    "uint8": "B",
    "int8": "b",
    "uint16": "H",
    "int16": "h",
    "uint32": "I",
    "int32": "i",
    "uint64": "Q",
    "int64": "q",
    "float": "f",
    "double": "d",
}
_DTYPES = {"boolean": np.bool_, "octet": np.uint8, "float": np.float32, "double": np.float64}


@dataclass(frozen=True, kw_only=True)
class PlayOptions:
    rate: float = 1.0
    clock: bool = True
    wait_subscribers: int = 0
    linger_s: float = 0.5
    topics: tuple[str, ...] = ()
    best_effort: bool = False  # publish everything but tf best-effort, as many camera drivers do
    wait_limit_s: ClassVar[float] = 30.0

    RANGES: ClassVar[dict[str, str]] = {"rate": "(0, 1000]", "wait_subscribers": "[0, 1000]", "linger_s": "[0, 86400]"}

    def __post_init__(self) -> None:
        check_ranges(self)


def ros2_type(msgtype: str):
    """'sensor_msgs/msg/Image' -> the rclpy message class (ImportError where this venv has none)."""
    package, _, name = msgtype.split("/")
    return getattr(importlib.import_module(f"{package}.msg"), name)


def _field(obj, name: str):
    """A rosbags message's field by its ROS 2 name: the same name, or ROS 1's capitalised one."""
    if hasattr(obj, name):
        return getattr(obj, name)
    for candidate in getattr(type(obj), "__dataclass_fields__", {}):
        if candidate.lower() == name:
            return getattr(obj, candidate)
    return None


def _convert(value, slot):
    from rosidl_parser.definition import AbstractNestedType, BasicType, NamespacedType

    if isinstance(slot, NamespacedType):
        return to_ros2(value, ros2_type("/".join([*slot.namespaces, slot.name])))
    if isinstance(slot, AbstractNestedType):
        inner = slot.value_type
        if isinstance(inner, NamespacedType):
            cls = ros2_type("/".join([*inner.namespaces, inner.name]))
            return [to_ros2(v, cls) for v in value]
        if isinstance(inner, BasicType):
            values = np.asarray(value)
            if type(slot).__name__ == "Array":  # fixed size: rclpy keeps a numpy array
                return values.astype(_DTYPES.get(inner.typename, np.dtype(inner.typename)))
            code = _TYPECODES.get(inner.typename)
            if code is not None:
                return array.array(code, values.astype(np.dtype(code)).tobytes())
        return list(value)
    if isinstance(value, np.generic):
        return value.item()
    return value


def to_ros2(obj, cls):
    """A rosbags message (ROS 1 or ROS 2) as an instance of the rclpy class cls."""
    out = cls()
    for (name, _), slot in zip(cls.get_fields_and_field_types().items(), cls.SLOT_TYPES, strict=True):
        value = _field(obj, name)
        if value is not None:
            setattr(out, name, _convert(value, slot))
    return out


def play(bag: Path | str, options: PlayOptions = PlayOptions(), ros_args: list[str] | None = None) -> int:
    """Publish the bag's messages; returns how many were published."""
    try:
        import rclpy
    except ImportError as err:
        raise ShelfscanError(
            "rclpy is not importable: run the ROS 2 venv's shelfscan (make ros2; README 'ROS 2')"
        ) from err
    with BagRecording(bag, require_topics=False) as recording:
        unknown = sorted(set(options.topics) - {c.topic for c in recording.connections})
        if unknown:
            listing = ", ".join(sorted({c.topic for c in recording.connections}))
            raise InputError(f"{bag}: no topic '{unknown[0]}' (--topics); the bag has: {listing}")
        connections = [c for c in recording.connections if not options.topics or c.topic in options.topics]
        types = {}
        for c in connections:
            try:
                types[c.topic] = ros2_type(c.msgtype)
            except (ImportError, AttributeError, ValueError):
                print(f"shelfscan play: {c.topic} ({c.msgtype}): no such ROS 2 type here, not played", file=sys.stderr)
        if not types:
            raise InputError(f"{bag}: none of its topics has a ROS 2 message type in this venv")
        rclpy.init(args=["shelfscan", *(ros_args or [])])
        node = rclpy.create_node("shelfscan_play")
        try:
            return _publish(node, recording, types, options)
        finally:
            node.destroy_node()
            rclpy.try_shutdown()


def _publish(node, recording, types: dict, options: PlayOptions) -> int:
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    from rosgraph_msgs.msg import Clock

    reliable = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)
    sensor = QoSProfile(depth=100, reliability=ReliabilityPolicy.BEST_EFFORT) if options.best_effort else reliable
    latched = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)
    pubs = {
        topic: node.create_publisher(cls, topic, _qos(cls, topic, latched, reliable, sensor))
        for topic, cls in types.items()
    }
    clock = node.create_publisher(Clock, "/clock", 10) if options.clock else None
    deadline = time.monotonic() + options.wait_limit_s
    while options.wait_subscribers and time.monotonic() < deadline:
        if all(p.get_subscription_count() >= options.wait_subscribers for p in pubs.values()):
            break
        time.sleep(0.05)
    count = 0
    start_wall = first_ns = None
    for connection, record_ns, msg in recording.recorded(list(types)):
        if start_wall is None:
            start_wall, first_ns = time.monotonic(), record_ns
        delay = start_wall + (record_ns - first_ns) / 1e9 / options.rate - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        if clock is not None:
            clock.publish(Clock(clock=time_msg(record_ns)))
        pubs[connection.topic].publish(to_ros2(msg, types[connection.topic]))
        count += 1
    time.sleep(options.linger_s)
    return count


def _qos(cls, topic: str, latched, reliable, sensor):
    if cls.__name__ == "TFMessage":
        return latched if topic.endswith("tf_static") else reliable
    return sensor
