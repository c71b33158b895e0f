"""Reading a bag forward, record by record, where rosbags' indexed readers refuse it (a recording cut
short: a ROS 1 bag without its index, an mcap file without its summary and footer, an sqlite3
database without its last pages). Each reader
offers what BagRecording uses of rosbags' AnyReader: connections, messages(), deserialize(); and
`stopped`, why the pass ended before the file's end (None: it read the whole file)."""

from __future__ import annotations

from dataclasses import dataclass
from io import BytesIO
from pathlib import Path

import apsw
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
        """The file's records in order, up to the end of its last whole top-level record; then what
        an uncompressed chunk the end cuts holds whole (the mcap library reads a short record without
        complaint, so the records' own lengths decide what is whole)."""
        self.stopped = None
        with open(self.path, "rb") as fh:
            whole_end = _end_of_whole_records(fh, len(MCAP_MAGIC))
            fh.seek(0)
            try:
                for record in StreamReader(fh, record_size_limit=1 << 30).records:
                    if fh.tell() > whole_end:
                        break  # a record (or a chunk's records) the end of the file cuts
                    yield record
            except Exception as err:  # the end of what can be read
                self.stopped = err
            if fh.seek(0, 2) > whole_end + len(MCAP_MAGIC):  # more than the closing magic: a cut record
                self.stopped = self.stopped or ValueError(f"a record cut by the end of the file at byte {whole_end}")
                yield from _cut_chunk_records(fh, whole_end)

    def messages(self, connections):
        wanted = {c.id: c for c in connections}
        for record in self._records():
            if isinstance(record, Message) and record.channel_id in wanted:
                yield wanted[record.channel_id], record.log_time, record.data

    def deserialize(self, rawdata: bytes, msgtype: str):
        return self.typestore.deserialize_cdr(rawdata, msgtype)


MCAP_MAGIC = b"\x89MCAP0\r\n"


def _end_of_whole_records(fh, start: int) -> int:
    """Where the last whole record from `start` on ends (mcap framing: opcode u8, length u64)."""
    size = fh.seek(0, 2)
    pos = start
    while pos + 9 <= size:
        fh.seek(pos + 1)
        end = pos + 9 + int.from_bytes(fh.read(8), "little")
        if end > size:
            break
        pos = end
    return pos


def _cut_chunk_records(fh, pos: int):
    """The whole records inside an uncompressed chunk record at pos that the file's end cuts
    (nothing from a compressed one: its data decompresses only whole)."""
    from mcap.data_stream import ReadDataStream
    from mcap.opcode import Opcode

    fh.seek(pos)
    stream = ReadDataStream(fh)
    try:
        if stream.read1() != Opcode.CHUNK:
            return
        for _ in range(4):  # the record's length, the first and last message time, the uncompressed size
            stream.read8()
        stream.read4()  # the uncompressed data's CRC
        if stream.read_prefixed_string():  # compression
            return
        stream.read8()  # the records' length (beyond the file's end)
        records = BytesIO(fh.read())
        whole = _end_of_whole_records(records, 0)
        yield from StreamReader(BytesIO(records.getbuffer()[:whole]), skip_magic=True).records
    except Exception:  # what stands before the damage has been given
        return


class ForwardRos1Reader:
    """A ROS 1 bag read forward, chunk by chunk, with rosbags' own record readers: for a bag whose
    index is missing (a recording cut short, an unclosed .bag.active, index_pos 0) or damaged, which
    rosbags' indexed reader refuses (as `rosbag reindex` would rebuild it). What a chunk cut by the
    end of the file holds is read up to the cut where it is uncompressed (rosbag record's default),
    lost whole where it is compressed. Types come from the message definitions the bag's
    connection records carry, the default store's where one carries none."""

    def __init__(self, path: Path, typestore) -> None:
        self.path = Path(path)
        self.default_typestore = typestore
        self.typestore = typestore
        self.connections: list[ForwardConnection] = []
        self.stopped: Exception | None = None

    def open(self) -> None:
        """One pass over the file for its connections (from the chunks) and message counts."""
        from rosbags.typesys import Stores, get_types_from_msg, get_typestore

        found: dict[int, tuple[str, str, str]] = {}
        counts: dict[int, int] = {}
        for kind, conn, payload in self._records():
            if kind == "connection":
                found.setdefault(conn, payload)
            else:
                counts[conn] = counts.get(conn, 0) + 1
        types = dict(self.default_typestore.fielddefs)
        for _topic, msgtype, definition in found.values():
            if definition:
                types.update(get_types_from_msg(definition, msgtype))
        self.typestore = get_typestore(Stores.EMPTY)
        self.typestore.register(types)
        self.connections = [
            ForwardConnection(conn, topic, msgtype, counts.get(conn, 0))
            for conn, (topic, msgtype, _definition) in sorted(found.items())
        ]

    def close(self) -> None:
        pass

    def _records(self):
        """("connection", conn id, (topic, msgtype, definition)) and ("message", conn id, (time ns,
        raw data)) in file order, up to the first record that cannot be read whole (also inside an
        uncompressed chunk the file's end cuts)."""
        from rosbags.rosbag1.reader import Header, RecordType, decompressors, normalize, read_bytes, read_uint32
        from rosbags.typesys.msg import normalize_msgtype

        self.stopped = None
        with open(self.path, "rb") as fh:
            try:
                if not fh.readline().startswith(b"#ROSBAG V2.0"):
                    raise ValueError("not a ROS 1 bag (version 2.0)")
                Header.read(fh, RecordType.BAGHEADER)
                read_bytes(fh, read_uint32(fh))  # the header's padding
                while fh.peek(1):
                    header = Header.read(fh)
                    if header.get_uint8("op") != RecordType.CHUNK:
                        read_bytes(fh, read_uint32(fh))
                        continue  # index data, and the index section's copies of the connections
                    compression = header.get_string("compression")
                    size = read_uint32(fh)
                    raw = fh.read(size)
                    if len(raw) < size and compression != "none":
                        raise ValueError(f"a {compression} chunk is cut by the end of the file")
                    # an uncompressed chunk cut short still holds whole records before the cut
                    raw = decompressors[compression](raw)
                    chunk = BytesIO(raw)
                    while chunk.tell() < len(raw):
                        inner = Header.read(chunk)
                        inner_data = read_bytes(chunk, read_uint32(chunk))
                        inner_op = inner.get_uint8("op")
                        if inner_op == RecordType.CONNECTION:
                            # a connection's data is itself a header (rosbags reads it so)
                            info = Header.read(BytesIO(len(inner_data).to_bytes(4, "little") + inner_data))
                            definition = info.get_string("message_definition") if "message_definition" in info else ""
                            yield (
                                "connection",
                                inner.get_uint32("conn"),
                                (
                                    normalize(inner.get_string("topic")),
                                    normalize_msgtype(info.get_string("type")),
                                    definition,
                                ),
                            )
                        elif inner_op == RecordType.MSGDATA:
                            yield "message", inner.get_uint32("conn"), (inner.get_time("time"), inner_data)
            except Exception as err:  # the end of what can be read: every record before it is whole
                self.stopped = err

    def messages(self, connections):
        wanted = {c.id: c for c in connections}
        for kind, conn, payload in self._records():
            if kind == "message" and conn in wanted:
                yield wanted[conn], payload[0], payload[1]

    def deserialize(self, rawdata: bytes, msgtype: str):
        return self.typestore.deserialize_ros1(rawdata, msgtype)


class ForwardSqliteReader:
    """A ROS 2 sqlite3 bag read forward, row by row in recorded order, with SQLite (apsw, which
    rosbags reads it with): for a database cut short, which SQLite calls malformed as a whole and
    rosbags refuses. The file is read as if it had the length its header declares (the pages past
    the cut read as zeros, never written), so every row whose pages lie before the cut is read; the
    pass ends at the first row that cannot be."""

    def __init__(self, path: Path, typestore) -> None:
        self.path = Path(path)
        self.typestore = typestore
        self.connections: list[ForwardConnection] = []
        self.stopped: Exception | None = None
        self._db = None
        self._vfs = None

    def open(self) -> None:
        with open(self.path, "rb") as fh:
            header = fh.read(100)
        if len(header) < 100 or not header.startswith(b"SQLite format 3\x00"):
            raise ValueError("not an SQLite database")
        page_size = int.from_bytes(header[16:18], "big")
        declared = (65536 if page_size == 1 else page_size) * int.from_bytes(header[28:32], "big")
        self._vfs = _PaddedVfs(f"shelfscan-padded-{id(self)}", declared)
        self._db = apsw.Connection(
            f"file:{self.path}?immutable=1", flags=apsw.SQLITE_OPEN_READONLY | apsw.SQLITE_OPEN_URI, vfs=self._vfs.name
        )
        topics = {tid: (name, msgtype) for tid, name, msgtype in self._db.execute("SELECT id, name, type FROM topics")}
        counts: dict[int, int] = {}
        for topic_id, _stamp, _data in self._rows():
            counts[topic_id] = counts.get(topic_id, 0) + 1
        self.connections = [
            ForwardConnection(tid, name, msgtype, counts.get(tid, 0)) for tid, (name, msgtype) in sorted(topics.items())
        ]

    def close(self) -> None:
        if self._db is not None:
            self._db.close()
            self._db = None
        if self._vfs is not None:
            self._vfs.unregister()
            self._vfs = None

    def _rows(self):
        """(topic id, timestamp ns, data) by row id from the first (rosbag2 numbers rows 1, 2, ... as
        it records them), up to the first row that cannot be read."""
        self.stopped = None
        row_id = 1
        while True:
            try:
                row = self._db.execute(
                    "SELECT topic_id, timestamp, data FROM messages WHERE id = ?", (row_id,)
                ).fetchone()
            except Exception as err:  # the pages past the cut
                self.stopped = err
                return
            if row is None:
                return
            yield row
            row_id += 1

    def messages(self, connections):
        wanted = {c.id: c for c in connections}
        for topic_id, stamp_ns, data in self._rows():
            if topic_id in wanted:
                yield wanted[topic_id], stamp_ns, data

    def deserialize(self, rawdata: bytes, msgtype: str):
        return self.typestore.deserialize_cdr(rawdata, msgtype)


class _PaddedFile(apsw.VFSFile):
    def __init__(self, name, flags, declared_size: int) -> None:
        super().__init__("", name, flags)
        self.declared_size = declared_size

    def xFileSize(self) -> int:
        return max(super().xFileSize(), self.declared_size)

    def xRead(self, amount: int, offset: int) -> bytes:
        real = super().xFileSize()
        if offset + amount <= real:
            return super().xRead(amount, offset)
        head = super().xRead(real - offset, offset) if offset < real else b""
        return head + bytes(amount - len(head))


class _PaddedVfs(apsw.VFS):
    """An SQLite VFS that reads files as if they were declared_size bytes long (zeros past their end)."""

    def __init__(self, name: str, declared_size: int) -> None:
        self.name, self.declared_size = name, declared_size
        super().__init__(name, "")

    def xOpen(self, name, flags):
        return _PaddedFile(name, flags, self.declared_size)
