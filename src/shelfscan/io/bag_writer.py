"""Writing recordings through rosbags: ROS 1 .bag, or ROS 2 bags (mcap or sqlite3)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from rosbags.rosbag1 import Writer as Writer1
from rosbags.rosbag2 import StoragePlugin
from rosbags.rosbag2 import Writer as Writer2

from shelfscan import geometry
from shelfscan.config import Topics
from shelfscan.geometry import PinholeCamera
from shelfscan.io.bag import CAMERA_INFO_TYPE, IMAGE_TYPE, TF_TYPE, typestore_for
from shelfscan.io.images import encode_depth

FORMATS = ("ros1", "ros2", "ros2-sqlite3")


def bag_path(stem: Path, fmt: str) -> Path:
    """ROS 1 bags are files NAME.bag, ROS 2 bags folders NAME/ (mcap or sqlite3 inside)."""
    return stem.with_name(stem.name + ".bag") if fmt == "ros1" else stem


class RecordingWriter:
    def __init__(self, path: Path | str, fmt: str = "ros1", topics: Topics = Topics()) -> None:
        if fmt not in FORMATS:
            raise ValueError(f"format must be one of {FORMATS}, got {fmt!r}")
        self.path = Path(path)
        self.ros1 = fmt == "ros1"
        self.topics = topics
        self.typestore = typestore_for(ros1=self.ros1)
        if self.ros1:
            self._writer = Writer1(self.path)
        else:
            plugin = StoragePlugin.MCAP if fmt == "ros2" else StoragePlugin.SQLITE3
            self._writer = Writer2(self.path, version=9, storage_plugin=plugin)
        self._conns = {}
        self._seq = 0

    def __enter__(self) -> RecordingWriter:
        self._writer.open()
        for key, topic, msgtype in (
            ("image", self.topics.image, IMAGE_TYPE),
            ("info", self.topics.camera_info, CAMERA_INFO_TYPE),
            ("tf", self.topics.tf, TF_TYPE),
            ("tf_static", self.topics.tf_static, TF_TYPE),
        ):
            kwargs = {"latching": 1} if (self.ros1 and key == "tf_static") else {}
            self._conns[key] = self._writer.add_connection(topic, msgtype, typestore=self.typestore, **kwargs)
        return self

    def __exit__(self, *exc) -> None:
        self._writer.close()

    def _t(self, name: str):
        return self.typestore.types[name]

    def _header(self, stamp_ns: int, frame_id: str):
        sec, nsec = divmod(int(stamp_ns), 1_000_000_000)
        stamp = self._t("builtin_interfaces/msg/Time")(sec=sec, nanosec=nsec)
        if self.ros1:
            self._seq += 1
            return self._t("std_msgs/msg/Header")(seq=self._seq, stamp=stamp, frame_id=frame_id)
        return self._t("std_msgs/msg/Header")(stamp=stamp, frame_id=frame_id)

    def _write(self, key: str, stamp_ns: int, msg, msgtype: str) -> None:
        data = self.typestore.serialize_ros1(msg, msgtype) if self.ros1 else self.typestore.serialize_cdr(msg, msgtype)
        self._writer.write(self._conns[key], int(stamp_ns), data)

    def write_depth(
        self,
        stamp_ns: int,
        frame_id: str,
        depth_m: np.ndarray,
        *,
        encoding: str = "16UC1",
        is_bigendian: bool = False,
        row_padding: int = 0,
        record_ns: int | None = None,
    ) -> None:
        data, step = encode_depth(depth_m, encoding, is_bigendian=is_bigendian, row_padding=row_padding)
        h, w = depth_m.shape
        msg = self._t(IMAGE_TYPE)(
            header=self._header(stamp_ns, frame_id),
            height=h,
            width=w,
            encoding=encoding,
            is_bigendian=int(is_bigendian),
            step=step,
            data=data,
        )
        self._write("image", stamp_ns if record_ns is None else record_ns, msg, IMAGE_TYPE)

    def write_camera_info(
        self, stamp_ns: int, frame_id: str, camera: PinholeCamera, *, record_ns: int | None = None
    ) -> None:
        K = np.array([camera.fx, 0, camera.cx, 0, camera.fy, camera.cy, 0, 0, 1], float)
        P = np.array([camera.fx, 0, camera.cx, 0, 0, camera.fy, camera.cy, 0, 0, 0, 1, 0], float)
        roi = self._t("sensor_msgs/msg/RegionOfInterest")(x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)
        names = ("D", "K", "R", "P") if self.ros1 else ("d", "k", "r", "p")
        matrices = dict(zip(names, (np.zeros(5), K, np.eye(3).reshape(-1), P)))
        msg = self._t(CAMERA_INFO_TYPE)(
            header=self._header(stamp_ns, frame_id),
            height=camera.height,
            width=camera.width,
            distortion_model="plumb_bob",
            binning_x=0,
            binning_y=0,
            roi=roi,
            **matrices,
        )
        self._write("info", stamp_ns if record_ns is None else record_ns, msg, CAMERA_INFO_TYPE)

    def write_tf(self, stamp_ns: int, links: list[tuple[str, str, np.ndarray]], *, static: bool = False) -> None:
        """links: (parent, child, T_parent_child) all stamped `stamp_ns`."""
        transforms = []
        for parent, child, T in links:
            t, q = geometry.to_quat(T)
            vec = self._t("geometry_msgs/msg/Vector3")(x=t[0], y=t[1], z=t[2])
            quat = self._t("geometry_msgs/msg/Quaternion")(x=q[0], y=q[1], z=q[2], w=q[3])
            transforms.append(
                self._t("geometry_msgs/msg/TransformStamped")(
                    header=self._header(stamp_ns, parent),
                    child_frame_id=child,
                    transform=self._t("geometry_msgs/msg/Transform")(translation=vec, rotation=quat),
                )
            )
        self._write("tf_static" if static else "tf", stamp_ns, self._t(TF_TYPE)(transforms=transforms), TF_TYPE)
