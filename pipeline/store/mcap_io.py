"""MCAP at the record level, for recordings of a whole therapy session.

A recording keeps every chunk to the messages of **one channel**, so that

- reading a channel, or a time window of it, reads and decompresses only that channel's chunks
  (found through the summary's chunk indexes: their channel and time range);
- a stage's new channels go into the recording while the chunks already there are copied byte
  for byte (:meth:`FileWriter.copy_chunk`): nothing is decompressed or recompressed again;
- a chunk of fixed-size messages (the protobuf frames of :mod:`pipeline.store.encoding`) is built and
  parsed as one numpy record array, without a Python loop per message.

Files written by other tools (one chunk holding many channels, JSON messages of varying length)
are read too, record by record. The layout follows the MCAP specification (mcap.dev/spec); the
summary records are serialised with the reference library's record classes. A damaged file is
one :class:`McapError` naming where (:mod:`pipeline.store.mcap_scan`: a chunk that does not
decompress or fails its CRC by its offset, a summary that fails the footer's CRC).
"""

from __future__ import annotations

import io
import struct
import zlib
from dataclasses import dataclass, field
from typing import Any, BinaryIO, Mapping, Sequence, TypeAlias

import numpy as np
import zstandard
from mcap.data_stream import RecordBuilder
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.reader import SeekingReader
from mcap.records import Channel as McapChannel
from mcap.records import (Attachment, AttachmentIndex, ChunkIndex, DataEnd, Header, Metadata, MetadataIndex, Schema,
                          Statistics, SummaryOffset)
from mcap.stream_reader import StreamReader

from pipeline.store.mcap_scan import (MAGIC, MAX_RECORD_BYTES, PARSE_ERRORS, ChunkError, check_summary_crc, decompress_chunk, split_chunk)

__all__ = ["CHUNK_BYTES", "MAGIC", "MESSAGE_HEAD", "PARSE_ERRORS", "ChunkRef", "FileReader", "FileWriter", "MessageData",
           "parse_messages"]

CHUNK_BYTES = 4 << 20  # uncompressed bytes per chunk: large enough for zstd, small for a window read
MESSAGE_HEAD = 31  # opcode 1, length 8, channel 2, sequence 4, log time 8, publish time 8
# One channel's messages: a uint8 array (n, size) when they are all one size, else bytes each.
MessageData: TypeAlias = np.ndarray | list[bytes]


def _message_dtype(size: int) -> np.dtype:
    return np.dtype([("op", "u1"), ("len", "<u8"), ("channel", "<u2"), ("seq", "<u4"), ("log", "<u8"),
                     ("pub", "<u8"), ("data", "u1", (size,))])


def _record(record: Any) -> bytes:
    builder = RecordBuilder()
    record.write(builder)
    return builder.end()


@dataclass
class ChunkRef:
    """Where one chunk is, from the summary's chunk index."""

    index: ChunkIndex
    channels: tuple[int, ...]  # the channels with messages in it (from its message indexes)

    @property
    def start_ns(self) -> int:
        return self.index.message_start_time

    @property
    def end_ns(self) -> int:
        return self.index.message_end_time


class FileReader:
    """An MCAP file opened through its summary: schemas, channels, chunk indexes, metadata,
    attachment indexes (an attachment's bytes are read when asked for)."""

    def __init__(self, stream: BinaryIO):
        self.stream = stream
        check_summary_crc(stream)
        stream.seek(0)
        reader = SeekingReader(stream, validate_crcs=True)
        summary = reader.get_summary()
        if summary is None:
            raise McapError("no summary section")
        self.schemas: dict[int, Schema] = dict(summary.schemas)
        self.channels: dict[int, McapChannel] = dict(summary.channels)
        self.statistics: Statistics | None = summary.statistics
        self.chunks = [ChunkRef(c, tuple(sorted(c.message_index_offsets))) for c in summary.chunk_indexes]
        self.chunks.sort(key=lambda c: (c.start_ns, c.index.chunk_start_offset))
        self.metadata: dict[str, dict[str, str]] = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
        self.attachments: dict[str, AttachmentIndex] = {a.name: a for a in summary.attachment_indexes}
        counts = dict(summary.statistics.channel_message_counts) if summary.statistics else {}
        if self.chunks and not all(c.channels for c in self.chunks):
            raise McapError("chunk indexes without message indexes")
        if any(cid not in counts for cid in self.channels):
            raise McapError("statistics without per-channel message counts")
        self.counts = counts
        self._spans: dict[int, tuple[int, int]] = {}
        for c in self.chunks:
            if len(c.channels) == 1:
                lo, hi = self._spans.get(c.channels[0], (c.start_ns, c.end_ns))
                self._spans[c.channels[0]] = (min(lo, c.start_ns), max(hi, c.end_ns))

    def chunks_of(self, channel_id: int, start_ns: int | None = None, end_ns: int | None = None) -> list[ChunkRef]:
        """The chunks holding messages of the channel in ``[start_ns, end_ns)``, in time order."""
        return [c for c in self.chunks if channel_id in c.channels
                and (start_ns is None or c.end_ns >= start_ns) and (end_ns is None or c.start_ns < end_ns)]

    def span(self, channel_id: int) -> tuple[int, int] | None:
        """First and last message time of a channel, when its chunks are its own (else None:
        the chunk's span covers other channels too)."""
        if any(len(c.channels) > 1 and channel_id in c.channels for c in self.chunks):
            return None
        return self._spans.get(channel_id)

    def attachment(self, name: str) -> Attachment:
        """The attachment called ``name`` (its CRC checked)."""
        index = self.attachments[name]
        self.stream.seek(index.offset)
        raw = self.stream.read(index.length)
        record = next(iter(StreamReader(io.BytesIO(raw), skip_magic=True, validate_crcs=True).records), None)
        if not isinstance(record, Attachment) or record.name != name:
            raise McapError(f"attachment index of {name!r} points at no such attachment (offset {index.offset})")
        return record

    def raw_chunk(self, ref: ChunkRef) -> bytes:
        """The chunk record and its message index records, as stored."""
        self.stream.seek(ref.index.chunk_start_offset)
        return self.stream.read(ref.index.chunk_length + ref.index.message_index_length)

    def checked_chunk(self, ref: ChunkRef) -> bytes:
        """:meth:`raw_chunk`, once its records decompress to its size and CRC: a damaged chunk
        is a :class:`ChunkError`, never copied on into another file as if it were sound."""
        raw = self.raw_chunk(ref)
        at = ref.index.chunk_start_offset
        if len(raw) < 9 or raw[0] != Opcode.CHUNK:
            raise ChunkError(at, "is not where the chunk index says (no chunk record there)")
        (length,) = struct.unpack_from("<Q", raw, 1)
        body = memoryview(raw)[9:9 + length]
        compression, payload, usize, crc = split_chunk(body, at)
        _agrees(ref, length, body, compression, len(payload), usize)
        for cid, offset in ref.index.message_index_offsets.items():
            i = offset - at
            if not (0 <= i <= len(raw) - 11 and raw[i] == Opcode.MESSAGE_INDEX
                    and struct.unpack_from("<H", raw, i + 9)[0] == cid):
                raise ChunkError(at, f"has no message index of channel {cid} at offset {offset}, where the chunk "
                                     "index says")
        decompress_chunk(compression, payload, usize, crc, at)
        return raw

    def messages(self, channel_id: int, start_ns: int | None = None,
                 end_ns: int | None = None) -> tuple[np.ndarray, MessageData]:
        """Times and data of one channel's messages in ``[start_ns, end_ns)``, in file order:
        ``(int64 array, uint8 array (n, size))`` when every message has the same size, else
        ``(int64 array, list of bytes)``."""
        parts = [self._chunk_messages(ref, channel_id) for ref in self.chunks_of(channel_id, start_ns, end_ns)]
        if not parts:
            return np.zeros(0, np.int64), np.zeros((0, 0), np.uint8)
        times = np.concatenate([p[0] for p in parts])
        arrays = [p[1] for p in parts if isinstance(p[1], np.ndarray)]
        data: MessageData
        if len(arrays) == len(parts) and len({a.shape[1] for a in arrays}) == 1:
            data = np.concatenate(arrays)
        else:
            data = [bytes(row) for p in parts for row in p[1]]
        keep = np.ones(len(times), bool)
        if start_ns is not None:
            keep &= times >= start_ns
        if end_ns is not None:
            keep &= times < end_ns
        if not keep.all():
            times = times[keep]
            data = data[keep] if isinstance(data, np.ndarray) else [d for d, k in zip(data, keep) if k]
        return times, data

    def _chunk_messages(self, ref: ChunkRef, channel_id: int) -> tuple[np.ndarray, MessageData]:
        idx = ref.index
        at = idx.chunk_start_offset
        self.stream.seek(at)
        head = self.stream.read(9)
        if len(head) < 9 or head[0] != Opcode.CHUNK:
            raise ChunkError(at, "is not where the chunk index says (no chunk record there)")
        (length,) = struct.unpack_from("<Q", head, 1)
        if length > MAX_RECORD_BYTES:
            raise ChunkError(at, f"claims {length} bytes (damaged header)")
        body = self.stream.read(length)
        compression, payload, usize, crc = split_chunk(body, at)
        _agrees(ref, length, body, compression, len(payload), usize)
        try:
            return parse_messages(decompress_chunk(compression, payload, usize, crc, at), channel_id)
        except ChunkError:
            raise
        except McapError as exc:
            raise ChunkError(at, str(exc)) from None


def _agrees(ref: ChunkRef, length: int, body: bytes | memoryview, compression: str, compressed: int,
            usize: int) -> None:
    """The chunk record found where the chunk index points is the one it indexes: the same
    length, time span, compression and sizes (a chunk of the same size put in another's place
    passes its own CRC)."""
    idx, at = ref.index, ref.index.chunk_start_offset
    start, end = struct.unpack_from("<QQ", body, 0)
    if (9 + length, start, end, compression, compressed, usize) != (
            idx.chunk_length, idx.message_start_time, idx.message_end_time, idx.compression, idx.compressed_size,
            idx.uncompressed_size):
        raise ChunkError(at, f"is not the chunk its index describes (messages {start}..{end} ns, {compressed} bytes; "
                             f"the index says {idx.message_start_time}..{idx.message_end_time} ns, "
                             f"{idx.compressed_size} bytes)")


def parse_messages(records: bytes, channel_id: int) -> tuple[np.ndarray, MessageData]:
    """The messages of one channel in a chunk's records: a record array when the chunk is only
    fixed-size messages of that channel, else record by record."""
    if len(records) >= MESSAGE_HEAD and records[0] == Opcode.MESSAGE:
        (length,) = struct.unpack_from("<Q", records, 1)
        step = 9 + length
        if len(records) % step == 0:
            rows = np.frombuffer(records, _message_dtype(length - 22))
            if ((rows["op"] == Opcode.MESSAGE).all() and (rows["len"] == length).all()
                    and (rows["channel"] == channel_id).all()):
                return rows["log"].astype(np.int64), rows["data"]
    times: list[int] = []
    data: list[bytes] = []
    view, pos, n = memoryview(records), 0, len(records)
    while pos < n:
        if pos + 9 > n:
            raise McapError("holds a record cut short")
        op = records[pos]
        (length,) = struct.unpack_from("<Q", records, pos + 1)
        if pos + 9 + length > n:
            raise McapError("holds a record cut short")
        if op == Opcode.MESSAGE:
            cid, _, log_time = struct.unpack_from("<HIQ", records, pos + 9)
            if cid == channel_id:
                times.append(log_time)
                data.append(bytes(view[pos + 31:pos + 9 + length]))
        pos += 9 + length
    return np.asarray(times, np.int64), data


@dataclass
class FileWriter:
    """Writes an MCAP file front to back: header, schema and channel records, chunks (built
    here, or copied from another file), attachments, metadata, then the summary and footer."""

    out: BinaryIO
    profile: str
    library: str = "shoulder-strain-pipeline"
    schemas: dict[int, Schema] = field(default_factory=dict)
    channels: dict[int, McapChannel] = field(default_factory=dict)
    chunk_indexes: list[ChunkIndex] = field(default_factory=list)
    metadata_indexes: list[MetadataIndex] = field(default_factory=list)
    attachment_indexes: list[AttachmentIndex] = field(default_factory=list)
    counts: dict[int, int] = field(default_factory=dict)
    span: list[int] = field(default_factory=lambda: [0, 0])

    def __post_init__(self) -> None:
        self.out.write(MAGIC)
        self.out.write(_record(Header(profile=self.profile, library=self.library)))
        self._compressors: dict[int, zstandard.ZstdCompressor] = {}

    def add_schema(self, schema_id: int, name: str, encoding: str, data: bytes) -> None:
        schema = Schema(id=schema_id, name=name, encoding=encoding, data=data)
        self.schemas[schema_id] = schema
        self.out.write(_record(schema))

    def add_channel(self, channel_id: int, topic: str, message_encoding: str, schema_id: int,
                    metadata: Mapping[str, str]) -> None:
        channel = McapChannel(id=channel_id, topic=topic, message_encoding=message_encoding, schema_id=schema_id,
                              metadata=dict(metadata))
        self.channels[channel_id] = channel
        self.counts.setdefault(channel_id, 0)
        self.out.write(_record(channel))

    def write_messages(self, channel_id: int, times: np.ndarray, data: MessageData, sequence0: int = 0, level: int = 3,
                       chunk_bytes: int | None = None) -> None:
        """Chunks of one channel's messages (about ``chunk_bytes`` uncompressed each, default
        :data:`CHUNK_BYTES`), zstd at ``level``: ``data`` a uint8 array (n, size) of fixed-size
        messages, or a list of bytes."""
        n = len(times)
        size = chunk_bytes or CHUNK_BYTES
        if isinstance(data, np.ndarray):
            per_chunk = max(1, size // (MESSAGE_HEAD + data.shape[1]))
        else:
            per_chunk = max(1, size // (MESSAGE_HEAD + max(1, sum(map(len, data)) // max(1, n))))
        for a in range(0, n, per_chunk):
            b = min(n, a + per_chunk)
            self._chunk(channel_id, times[a:b], data[a:b], sequence0 + a, level)

    def _chunk(self, channel_id: int, times: np.ndarray, data: MessageData, sequence0: int, level: int) -> None:
        times = np.asarray(times, np.int64)
        n = len(times)
        if isinstance(data, np.ndarray):
            rows = np.empty(n, _message_dtype(data.shape[1]))
            rows["op"], rows["len"], rows["channel"] = Opcode.MESSAGE, 22 + data.shape[1], channel_id
            rows["seq"] = np.arange(sequence0, sequence0 + n, dtype=np.uint32)
            rows["log"] = rows["pub"] = times
            rows["data"] = data
            records = rows.tobytes()
            offsets = np.arange(n, dtype=np.uint64) * rows.itemsize
        else:
            parts: list[bytes] = []
            offsets, pos = np.empty(n, np.uint64), 0
            for i, (t, d) in enumerate(zip(times.tolist(), data)):
                head = struct.pack("<BQHIQQ", Opcode.MESSAGE, 22 + len(d), channel_id, sequence0 + i, t, t)
                parts += (head, d)
                offsets[i] = pos
                pos += len(head) + len(d)
            records = b"".join(parts)
        if level not in self._compressors:
            self._compressors[level] = zstandard.ZstdCompressor(level=level)
        compressed = self._compressors[level].compress(records)
        start, end = int(times.min()), int(times.max())
        chunk_head = struct.pack("<BQQQQI", Opcode.CHUNK, 40 + 4 + len(compressed), start, end, len(records),
                                 zlib.crc32(records))
        chunk = chunk_head + struct.pack("<I", 4) + b"zstd" + struct.pack("<Q", len(compressed))
        index_entries = np.empty((n, 2), "<u8")
        index_entries[:, 0], index_entries[:, 1] = times, offsets
        entries = index_entries.tobytes()
        message_index = struct.pack("<BQHI", Opcode.MESSAGE_INDEX, 6 + len(entries), channel_id, len(entries)) + entries
        offset = self.out.tell()
        self.out.write(chunk)
        self.out.write(compressed)
        self.out.write(message_index)
        chunk_length = len(chunk) + len(compressed)
        self._index(ChunkIndex(
            message_start_time=start, message_end_time=end, chunk_start_offset=offset, chunk_length=chunk_length,
            message_index_offsets={channel_id: offset + chunk_length}, message_index_length=len(message_index),
            compression="zstd", compressed_size=len(compressed), uncompressed_size=len(records)), {channel_id: n})

    def copy_chunk(self, raw: bytes, ref: ChunkRef) -> None:
        """Add a chunk as another file stored it (:meth:`FileReader.raw_chunk`), byte for byte
        (its messages are counted with :meth:`add_count`)."""
        old = ref.index
        offset = self.out.tell()
        self.out.write(raw)
        shift = offset - old.chunk_start_offset
        self._index(ChunkIndex(
            message_start_time=old.message_start_time, message_end_time=old.message_end_time,
            chunk_start_offset=offset, chunk_length=old.chunk_length,
            message_index_offsets={cid: o + shift for cid, o in old.message_index_offsets.items()},
            message_index_length=old.message_index_length, compression=old.compression,
            compressed_size=old.compressed_size, uncompressed_size=old.uncompressed_size), {})

    def add_count(self, channel_id: int, n: int) -> None:
        self.counts[channel_id] = self.counts.get(channel_id, 0) + n

    def _index(self, index: ChunkIndex, counts: Mapping[int, int]) -> None:
        if not self.chunk_indexes:
            self.span = [index.message_start_time, index.message_end_time]
        else:
            self.span = [min(self.span[0], index.message_start_time), max(self.span[1], index.message_end_time)]
        self.chunk_indexes.append(index)
        for cid, n in counts.items():
            self.counts[cid] = self.counts.get(cid, 0) + n

    def add_attachment(self, name: str, media_type: str, data: bytes, log_time_ns: int = 0) -> None:
        """A file kept in the recording (``log_time_ns``: when it was added; also its create time)."""
        record = _record(Attachment(create_time=log_time_ns, log_time=log_time_ns, name=name, media_type=media_type,
                                    data=data))
        self.attachment_indexes.append(AttachmentIndex(
            offset=self.out.tell(), length=len(record), log_time=log_time_ns, create_time=log_time_ns,
            data_size=len(data), name=name, media_type=media_type))
        self.out.write(record)

    def add_metadata(self, name: str, metadata: Mapping[str, str]) -> None:
        data = _record(Metadata(name=name, metadata=dict(metadata)))
        self.metadata_indexes.append(MetadataIndex(offset=self.out.tell(), length=len(data), name=name))
        self.out.write(data)

    def finish(self) -> None:
        self.out.write(_record(DataEnd(data_section_crc=0)))
        summary_start = self.out.tell()
        groups: list[tuple[int, bytes]] = []
        stats = Statistics(
            message_count=sum(self.counts.values()), schema_count=len(self.schemas), channel_count=len(self.channels),
            attachment_count=len(self.attachment_indexes), metadata_count=len(self.metadata_indexes), chunk_count=len(self.chunk_indexes),
            message_start_time=self.span[0], message_end_time=self.span[1], channel_message_counts=dict(self.counts))
        sections: tuple[tuple[int, Sequence[Any]], ...] = (
            (Opcode.SCHEMA, list(self.schemas.values())), (Opcode.CHANNEL, list(self.channels.values())),
            (Opcode.STATISTICS, [stats]), (Opcode.CHUNK_INDEX, self.chunk_indexes),
            (Opcode.ATTACHMENT_INDEX, self.attachment_indexes), (Opcode.METADATA_INDEX, self.metadata_indexes))
        for opcode, records in sections:
            data = b"".join(_record(r) for r in records)
            if data:
                groups.append((opcode, data))
        summary = io.BytesIO()
        starts = []
        for group_opcode, group in groups:
            starts.append((group_opcode, summary_start + summary.tell(), len(group)))
            summary.write(group)
        offsets_start = summary_start + summary.tell()
        for opcode, start, length in starts:
            summary.write(_record(SummaryOffset(group_opcode=opcode, group_start=start, group_length=length)))
        footer_head = struct.pack("<BQQQ", Opcode.FOOTER, 20, summary_start, offsets_start)
        crc = zlib.crc32(footer_head, zlib.crc32(summary.getvalue()))
        self.out.write(summary.getvalue())
        self.out.write(footer_head + struct.pack("<I", crc))
        self.out.write(MAGIC)

