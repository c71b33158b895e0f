"""Reading a ROS 2 mcap file forward, record by record, with the mcap library: for a file whose
end (summary, footer, end magic) is missing or damaged, which rosbags' indexed reader refuses. It
offers what BagRecording uses of rosbags' AnyReader: connections, messages(), deserialize()."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from mcap.records import Channel, Message, Schema
from mcap.stream_reader import StreamReader


@dataclass(frozen=True)
class ForwardConnection:
    id: int
    topic: str
    msgtype: str
    msgcount: int  # the messages found before the file ended


class ForwardMcapReader:
    def __init__(self, path: Path, typestore) -> None:
        self.path = Path(path)
        self.typestore = typestore
        self.connections: list[ForwardConnection] = []
        self.stopped: Exception | None = None  # why the forward read ended early (None: the whole file)

    def open(self) -> None:
        """One pass over the file for its channels and message counts."""
        schemas, channels, counts = {}, {}, {}
        for record in self._records():
            if isinstance(record, Schema):
                schemas[record.id] = record.name
            elif isinstance(record, Channel):
                channels[record.id] = record
            elif isinstance(record, Message):
                counts[record.channel_id] = counts.get(record.channel_id, 0) + 1
        self.connections = [
            ForwardConnection(c.id, c.topic, schemas.get(c.schema_id, ""), counts.get(c.id, 0))
            for c in channels.values()
        ]

    def close(self) -> None:
        pass

    def _records(self):
        self.stopped = None
        with open(self.path, "rb") as fh:
            try:
                yield from StreamReader(fh, record_size_limit=1 << 30).records
            except Exception as err:  # the end of what can be read: every record before it is whole
                self.stopped = err

    def messages(self, connections):
        wanted = {c.id: c for c in connections}
        for record in self._records():
            if isinstance(record, Message) and record.channel_id in wanted:
                yield wanted[record.channel_id], record.log_time, record.data

    def deserialize(self, rawdata: bytes, msgtype: str):
        return self.typestore.deserialize_cdr(rawdata, msgtype)
