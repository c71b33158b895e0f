"""Reading recordings (ROS 1 .bag, ROS 2 sqlite3/mcap folders) through rosbags' AnyReader."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np
from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

from shelfscan import geometry
from shelfscan.config import Topics
from shelfscan.errors import FrameError, InputError
from shelfscan.geometry import PinholeCamera
from shelfscan.io.images import DepthFrame, camera_from_info, decode_depth
from shelfscan.tf import TfBuffer

IMAGE_TYPE = "sensor_msgs/msg/Image"
CAMERA_INFO_TYPE = "sensor_msgs/msg/CameraInfo"
TF_TYPE = "tf2_msgs/msg/TFMessage"


def typestore_for(*, ros1: bool):
    """rosbags' Noetic store lacks tf2_msgs; register it with its canonical definition (same md5 as ROS)."""
    if not ros1:
        return get_typestore(Stores.ROS2_HUMBLE)
    store = get_typestore(Stores.ROS1_NOETIC)
    store.register(get_types_from_msg("geometry_msgs/TransformStamped[] transforms", TF_TYPE))
    return store


def stamp_ns(header) -> int:
    return int(header.stamp.sec) * 1_000_000_000 + int(header.stamp.nanosec)


def transform_msg_to_matrix(tf) -> np.ndarray:
    t, r = tf.translation, tf.rotation
    return geometry.from_quat((t.x, t.y, t.z), (r.x, r.y, r.z, r.w))


def add_tf_message(buffer: TfBuffer, msg, *, static: bool) -> int:
    for ts in msg.transforms:
        buffer.set_transform(ts.header.frame_id, ts.child_frame_id, stamp_ns(ts.header),
                             transform_msg_to_matrix(ts.transform), static=static)
    return len(msg.transforms)


def frame_from_messages(image, camera: PinholeCamera) -> DepthFrame:
    """An Image message + the matching intrinsics -> DepthFrame (raises FrameError)."""
    if (image.width, image.height) != (camera.width, camera.height):
        raise FrameError(
            f"image is {image.width}x{image.height} but its camera_info says {camera.width}x{camera.height}",
            reason="size_mismatch",
        )
    depth = decode_depth(encoding=image.encoding, height=image.height, width=image.width, step=image.step,
                         is_bigendian=bool(image.is_bigendian), data=image.data)
    return DepthFrame(depth, camera, stamp_ns(image.header), image.header.frame_id.lstrip("/"))


class CameraInfoTrack:
    """Intrinsics by stamp: the camera_info with the image's stamp, else the latest one before it."""

    def __init__(self) -> None:
        self._by_stamp: dict[int, PinholeCamera] = {}
        self._stamps: np.ndarray | None = None

    def add(self, msg) -> None:
        # ROS 1 names the matrices K and P, ROS 2 k and p.
        K = msg.k if hasattr(msg, "k") else msg.K
        P = msg.p if hasattr(msg, "p") else msg.P
        self._by_stamp[stamp_ns(msg.header)] = camera_from_info(width=msg.width, height=msg.height, K=K, P=P)
        self._stamps = None

    def __len__(self) -> int:
        return len(self._by_stamp)

    def at(self, stamp: int) -> PinholeCamera:
        if stamp in self._by_stamp:
            return self._by_stamp[stamp]
        if self._stamps is None:
            self._stamps = np.array(sorted(self._by_stamp), dtype=np.int64)
        i = int(np.searchsorted(self._stamps, stamp, side="right")) - 1
        if i < 0:
            raise FrameError(f"no camera_info at or before image stamp {stamp / 1e9:.3f} s", reason="no_camera_info")
        return self._by_stamp[int(self._stamps[i])]


class BagRecording:
    """A recording opened for replay. Use as a context manager."""

    def __init__(self, path: Path | str, topics: Topics = Topics()) -> None:
        self.path = Path(path)
        self.topics = topics
        self._reader: AnyReader | None = None
        self.damage: InputError | None = None  # set when the first pass met a damaged part

    def __enter__(self) -> "BagRecording":
        if not self.path.exists():
            raise InputError(f"{self.path}: no such bag file or folder")
        try:
            store = typestore_for(ros1=self.path.suffix == ".bag")
            self._reader = AnyReader([self.path], default_typestore=store)
            self._reader.open()
        except Exception as err:  # rosbags raises many types for damaged files; all mean "unreadable"
            raise InputError(f"{self.path}: not a readable bag ({_describe(err)})") from err
        self._check_topics()
        return self

    def __exit__(self, *exc) -> None:
        if self._reader is not None:
            self._reader.close()

    def _connections(self, topic: str, msgtype: str):
        return [c for c in self._reader.connections if c.topic == topic and c.msgtype == msgtype]

    def _check_topics(self) -> None:
        available = sorted({f"{c.topic} ({c.msgtype})" for c in self._reader.connections})
        listing = ", ".join(available) or "none"
        required = [(self.topics.image, IMAGE_TYPE), (self.topics.camera_info, CAMERA_INFO_TYPE)]
        for topic, msgtype in required:
            if not self._connections(topic, msgtype):
                raise InputError(f"{self.path}: no topic '{topic}' of type {msgtype}; the bag has: {listing}")
        if not (self._connections(self.topics.tf, TF_TYPE) or self._connections(self.topics.tf_static, TF_TYPE)):
            raise InputError(
                f"{self.path}: neither '{self.topics.tf}' nor '{self.topics.tf_static}' ({TF_TYPE}) is recorded; "
                f"the bag has: {listing}"
            )

    def _messages(self, connections) -> Iterator[tuple[object, object]]:
        """(connection, message) in recorded order; damage inside the bag becomes one InputError."""
        iterator = self._reader.messages(connections=connections)
        count = 0
        while True:
            try:
                connection, _, rawdata = next(iterator)
                msg = self._reader.deserialize(rawdata, connection.msgtype)
            except StopIteration:
                return
            except Exception as err:  # damaged chunk/record: keep what was read, report where it broke
                raise InputError(f"{self.path}: corrupt or truncated after {count} messages ({_describe(err)})") from err
            count += 1
            yield connection, msg

    @property
    def image_count(self) -> int:
        return sum(c.msgcount for c in self._connections(self.topics.image, IMAGE_TYPE))

    def read_tf_and_camera_info(self, buffer: TfBuffer) -> CameraInfoTrack:
        """First pass: the whole tf tree into `buffer` and every camera_info (both small)."""
        tf = self._connections(self.topics.tf, TF_TYPE)
        tf_static = self._connections(self.topics.tf_static, TF_TYPE)
        info = self._connections(self.topics.camera_info, CAMERA_INFO_TYPE)
        static_ids = {c.id for c in tf_static}
        track = CameraInfoTrack()
        try:
            for connection, msg in self._messages(tf + tf_static + info):
                if connection.msgtype == CAMERA_INFO_TYPE:
                    track.add(msg)
                else:
                    add_tf_message(buffer, msg, static=connection.id in static_ids)
        except InputError as err:
            # Damage part-way: the images before it can still be integrated with the tf read so far.
            self.damage = err
        return track

    def frames(self, cameras: CameraInfoTrack, *, downsample: int = 1) -> Iterator[DepthFrame | FrameError]:
        """Second pass: every `downsample`-th image as a DepthFrame, or the FrameError that stops it."""
        for n, (_, msg) in enumerate(self._messages(self._connections(self.topics.image, IMAGE_TYPE))):
            if n % downsample:
                continue
            try:
                yield frame_from_messages(msg, cameras.at(stamp_ns(msg.header)))
            except FrameError as err:
                yield err


def _describe(err: Exception) -> str:
    text = str(err).strip().splitlines()
    return f"{type(err).__name__}: {text[0]}" if text else type(err).__name__
