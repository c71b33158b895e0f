"""Bags with bad values inside, made from a good one with rosbags' own reader and writer (ROS 1):
rewrite(src, dst, edit) copies every message, letting edit(topic, index_on_topic, msg) change it
(return the message, or None to drop it)."""

from __future__ import annotations

import dataclasses
from pathlib import Path

from rosbags.rosbag1 import Reader, Writer

from shelfscan.io.bag import typestore_for


def rewrite(src: Path, dst: Path, edit) -> Path:
    store = typestore_for(ros1=True)
    counts: dict[str, int] = {}
    with Reader(src) as reader, Writer(dst) as writer:
        connections = {}
        for c in reader.connections:
            latching = 1 if c.topic == "/tf_static" else None
            connections[c.id] = writer.add_connection(
                c.topic, c.msgtype, typestore=store, **({"latching": latching} if latching else {})
            )
        for connection, timestamp, raw in reader.messages():
            msg = store.deserialize_ros1(raw, connection.msgtype)
            n = counts.get(connection.topic, 0)
            counts[connection.topic] = n + 1
            msg = edit(connection.topic, n, msg)
            if msg is not None:
                writer.write(connections[connection.id], timestamp, store.serialize_ros1(msg, connection.msgtype))
    return dst


def replace(msg, **fields):
    """A copy of a (frozen) rosbags message with some fields replaced."""
    return dataclasses.replace(msg, **fields)


def with_transform(msg, index: int = 0, *, translation=None, rotation=None):
    """A TFMessage whose index-th transform has its translation (x, y, z) and/or rotation (x, y, z, w) set."""
    transforms = list(msg.transforms)
    ts = transforms[index]
    transform = ts.transform
    if translation is not None:
        transform = replace(
            transform, translation=replace(transform.translation, x=translation[0], y=translation[1], z=translation[2])
        )
    if rotation is not None:
        transform = replace(
            transform, rotation=replace(transform.rotation, x=rotation[0], y=rotation[1], z=rotation[2], w=rotation[3])
        )
    transforms[index] = replace(ts, transform=transform)
    return replace(msg, transforms=transforms)
