"""Reading recordings (ROS 1 .bag, ROS 2 sqlite3/mcap folders) through rosbags' AnyReader."""

from __future__ import annotations

from collections import Counter
from collections.abc import Iterator, Sequence
from pathlib import Path

from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

from shelfscan.config import Topics
from shelfscan.errors import FrameError, InputError, SkipReason
from shelfscan.frames import DepthFrame
from shelfscan.io.messages import CameraInfoTrack, add_tf_message, frame_from_messages, stamp_ns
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


class BagRecording:
    """A recording opened for replay. Use as a context manager."""

    def __init__(self, path: Path | str, topics: Topics = Topics(), *, require_topics: bool = True) -> None:
        """require_topics: refuse a bag without depth images, camera_info and tf (for replay; a
        player publishes any bag)."""
        self.path = Path(path)
        self.topics = topics
        self.require_topics = require_topics
        self._reader: AnyReader | None = None
        self.damage: InputError | None = None  # set when the first pass met a damaged part
        # messages of the first pass that were refused (a bad tf transform, an unusable camera_info)
        self.rejected: Counter = Counter()
        self.rejected_examples: dict[str, str] = {}
        self._images_listed: int | None = None  # a bag read forward: the images its metadata lists

    def __enter__(self) -> BagRecording:
        if not self.path.exists():
            raise InputError(f"{self.path}: no such bag file or folder")
        # `rosbag record` stopped short leaves NAME.bag.active, a ROS 1 bag without its index
        unclosed = self.path.name.endswith(".bag.active")
        ros1 = self.path.suffix == ".bag" or unclosed
        store = typestore_for(ros1=ros1)
        try:
            if unclosed:
                raise ValueError("an unclosed recording (.bag.active) has no index")
            self._reader = AnyReader([self.path], default_typestore=store)
            self._reader.open()
        except Exception as err:  # rosbags raises many types for damaged files; all mean "unreadable"
            self._reader = self._forward_reader(store, err, ros1=ros1)
        if self.require_topics:
            self._check_topics()
        return self

    def _forward_reader(self, store, err: Exception, *, ros1: bool):
        """A ROS 1 bag or a ROS 2 bag (one mcap or sqlite3 file) rosbags cannot open (its index or
        its end is missing or damaged: a recording cut short) is read forward instead (io/forward.py),
        and what it holds is used; the damage is kept as the recording's error. Anything else is
        unreadable."""
        from shelfscan.io.forward import ForwardMcapReader, ForwardRos1Reader, ForwardSqliteReader

        if self.path.is_file() and ros1:
            reader = ForwardRos1Reader(self.path, store)
        else:
            files = sorted(self.path.glob("*.mcap")) + sorted(self.path.glob("*.db3")) if self.path.is_dir() else []
            if len(files) != 1:
                raise InputError(f"{self.path}: not a readable bag ({_describe(err)})") from err
            reader = (ForwardMcapReader if files[0].suffix == ".mcap" else ForwardSqliteReader)(files[0], store)
        try:
            reader.open()
        except Exception as forward_err:
            reader.close()
            raise InputError(f"{self.path}: not a readable bag ({_describe(err)})") from forward_err
        if not reader.connections:
            reader.close()
            raise InputError(f"{self.path}: not a readable bag ({_describe(err)}; no channel read forward)") from err
        images = sum(c.msgcount for c in reader.connections if c.topic == self.topics.image)
        listed = self._listed_in_metadata(self.topics.image)
        of = ""
        if listed is not None and listed >= images:
            of, self._images_listed = f" of the {listed} its metadata.yaml lists", listed
        self.damage = InputError(
            f"{self.path}: the bag's index or end is missing or damaged ({_describe(err)}); read "
            f"forward, {images} images{of} recovered, any after them lost"
        )
        return reader

    def _listed_in_metadata(self, topic: str) -> int | None:
        """The message count a ROS 2 bag's metadata.yaml gives for topic (None where it says nothing)."""
        from shelfscan.files import load_yaml

        try:
            info = load_yaml(self.path / "metadata.yaml")["rosbag2_bagfile_information"]
            counts = {t["topic_metadata"]["name"]: int(t["message_count"]) for t in info["topics_with_message_count"]}
        except (InputError, KeyError, TypeError, ValueError):
            return None
        return counts.get(topic)

    def __exit__(self, *exc) -> None:
        if self._reader is not None:
            self._reader.close()

    @property
    def connections(self) -> list:
        """rosbags' connections: topic, msgtype, msgcount of each."""
        return list(self._reader.connections)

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

    def _messages(self, connections) -> Iterator[tuple[object, int, object]]:
        """(connection, record time ns, message) in recorded order; damage inside the bag becomes one
        InputError."""
        iterator = self._reader.messages(connections=connections)
        count = 0
        while True:
            try:
                connection, record_ns, rawdata = next(iterator)
                msg = self._reader.deserialize(rawdata, connection.msgtype)
            except StopIteration:
                return
            except Exception as err:  # damaged chunk/record: keep what was read, report where it broke
                raise InputError(
                    f"{self.path}: corrupt or truncated after {count} messages ({_describe(err)})"
                ) from err
            count += 1
            yield connection, record_ns, msg

    def recorded(self, topics: Sequence[str] = ()) -> Iterator[tuple[object, int, object]]:
        """(connection, record time ns, message) of these topics (every topic where none are given),
        in recorded order: what a player publishes."""
        wanted = set(topics)
        yield from self._messages([c for c in self._reader.connections if not wanted or c.topic in wanted])

    def _refuse(self, reason: SkipReason, message: str) -> None:
        self.rejected[reason] += 1
        self.rejected_examples.setdefault(reason, f"{self.path}: {message}")

    @property
    def image_count(self) -> int:
        """The image messages the recording holds (a bag read forward: those its metadata lists)."""
        if self._images_listed is not None:
            return self._images_listed
        return sum(c.msgcount for c in self._connections(self.topics.image, IMAGE_TYPE))

    def read_tf_and_camera_info(self, buffer: TfBuffer) -> CameraInfoTrack:
        """First pass: the whole tf tree into `buffer` and every camera_info (both small)."""
        tf = self._connections(self.topics.tf, TF_TYPE)
        tf_static = self._connections(self.topics.tf_static, TF_TYPE)
        info = self._connections(self.topics.camera_info, CAMERA_INFO_TYPE)
        static_ids = {c.id for c in tf_static}
        track = CameraInfoTrack()
        try:
            for connection, _, msg in self._messages(tf + tf_static + info):
                if connection.msgtype == CAMERA_INFO_TYPE:
                    try:
                        track.add(msg)
                    except FrameError as err:  # its images are skipped under its reason; the pass goes on
                        self._refuse(err.reason, f"{connection.topic}: {err}")
                else:
                    for refused in add_tf_message(buffer, msg, static=connection.id in static_ids):
                        self._refuse(refused.reason, f"{connection.topic}: {refused}")
        except InputError as err:
            # Damage part-way: the images before it can still be integrated with the tf read so far.
            self.damage = err
        return track

    def frames(self, cameras: CameraInfoTrack, *, downsample: int = 1) -> Iterator[DepthFrame | FrameError]:
        """Second pass: every `downsample`-th image as a DepthFrame, or the FrameError that stops it."""
        for n, (_, _, msg) in enumerate(self._messages(self._connections(self.topics.image, IMAGE_TYPE))):
            if n % downsample:
                continue
            try:
                yield frame_from_messages(msg, cameras.at(stamp_ns(msg.header)))
            except FrameError as err:
                yield err


def _describe(err: Exception) -> str:
    text = str(err).strip().splitlines()
    return f"{type(err).__name__}: {text[0]}" if text else type(err).__name__
