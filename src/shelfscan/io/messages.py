"""ROS message fields -> shelfscan records, for rosbags' messages (bags) and rospy's (live) alike."""

from __future__ import annotations

import numpy as np

from shelfscan.errors import FrameError, SkipReason
from shelfscan.frames import DepthFrame
from shelfscan.geometry import PinholeCamera
from shelfscan.io.images import camera_from_info, decode_depth, require_depth
from shelfscan.tf import TfBuffer
from shelfscan.tf.buffer import BadTransform


def stamp_ns(header) -> int:
    """Header stamp in ns; rosbags' messages carry sec/nanosec, rospy's secs/nsecs."""
    stamp = header.stamp
    if hasattr(stamp, "nanosec"):
        return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)
    return int(stamp.secs) * 1_000_000_000 + int(stamp.nsecs)


def add_tf_message(buffer: TfBuffer, msg, *, static: bool) -> list[BadTransform]:
    """Every transform of a TFMessage into the buffer; returns the ones refused (BadTransform: a
    non-finite or huge translation, an invalid quaternion), which the buffer never holds."""
    refused = []
    for ts in msg.transforms:
        t, r = ts.transform.translation, ts.transform.rotation
        try:
            buffer.set_transform_quat(
                ts.header.frame_id,
                ts.child_frame_id,
                stamp_ns(ts.header),
                (t.x, t.y, t.z),
                (r.x, r.y, r.z, r.w),
                static=static,
            )
        except BadTransform as err:
            refused.append(err)
    return refused


def frame_from_messages(image, camera: PinholeCamera) -> DepthFrame:
    """An Image message + the matching intrinsics -> DepthFrame (raises FrameError)."""
    if (image.width, image.height) != (camera.width, camera.height):
        raise FrameError(
            f"image is {image.width}x{image.height} but its camera_info says {camera.width}x{camera.height}",
            reason=SkipReason.SIZE_MISMATCH,
        )
    depth = decode_depth(
        encoding=image.encoding,
        height=image.height,
        width=image.width,
        step=image.step,
        is_bigendian=bool(image.is_bigendian),
        data=image.data,
    )
    stamp = stamp_ns(image.header)
    require_depth(depth, f"image at {stamp / 1e9:.3f} s")
    return DepthFrame(depth, camera, stamp, image.header.frame_id.lstrip("/"))


class CameraInfoTrack:
    """Intrinsics by stamp: the camera_info with the image's stamp, else the latest one before it."""

    def __init__(self, max_entries: int | None = None) -> None:
        """max_entries: keep only the newest ones (live use); None keeps every one (offline)."""
        self._by_stamp: dict[int, PinholeCamera] = {}
        self._stamps: np.ndarray | None = None
        self.max_entries = max_entries

    def add(self, msg) -> None:
        """Keep one camera_info. An unusable one is kept too, as the FrameError it gave (raised here
        as well): the images it pairs with are skipped under its reason, the others go on."""
        # ROS 1 names the matrices K and P, ROS 2 k and p.
        K = msg.k if hasattr(msg, "k") else msg.K
        P = msg.p if hasattr(msg, "p") else msg.P
        stamp = stamp_ns(msg.header)
        try:
            self._by_stamp[stamp] = camera_from_info(width=msg.width, height=msg.height, K=K, P=P)
        except FrameError as err:
            self._by_stamp[stamp] = FrameError(f"{err} (camera_info at {stamp / 1e9:.3f} s)", reason=err.reason)
            raise self._by_stamp[stamp] from err
        finally:
            self._stamps = None
        if self.max_entries is not None and len(self._by_stamp) > self.max_entries:
            del self._by_stamp[min(self._by_stamp)]

    def clear(self) -> None:
        self._by_stamp.clear()
        self._stamps = None

    def has(self, stamp: int) -> bool:
        return stamp in self._by_stamp

    @property
    def newest_stamp(self) -> int | None:
        return max(self._by_stamp) if self._by_stamp else None

    def __len__(self) -> int:
        return len(self._by_stamp)

    def at(self, stamp: int) -> PinholeCamera:
        """The intrinsics for an image at stamp; FrameError where there are none, or they are unusable."""
        if stamp in self._by_stamp:
            found = self._by_stamp[stamp]
        else:
            if self._stamps is None:
                self._stamps = np.array(sorted(self._by_stamp), dtype=np.int64)
            i = int(np.searchsorted(self._stamps, stamp, side="right")) - 1
            if i < 0:
                raise FrameError(
                    f"no camera_info at or before image stamp {stamp / 1e9:.3f} s", reason=SkipReason.NO_CAMERA_INFO
                )
            found = self._by_stamp[int(self._stamps[i])]
        if isinstance(found, FrameError):
            raise FrameError(str(found), reason=found.reason)
        return found
