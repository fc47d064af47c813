"""Reading an MCAP file that may be damaged: decompressing a chunk with its offset named when it
fails, walking every record of a file front to back
(:func:`walk`, the reader of files without a usable summary), checking the summary against the
footer's CRC, and finding the damage the mcap library's own readers report only as a
zstandard or struct error (:func:`find_damage`). Every failure is one :class:`McapError` (a
damaged chunk: :class:`ChunkError`, with its offset) that a caller turns into a one-line
:class:`pipeline.errors.PipelineError` naming the file.
"""

from __future__ import annotations

import io
import struct
import zlib
from pathlib import Path
from typing import Any, BinaryIO, Callable, Iterator, Mapping

import zstandard
from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.reader import SeekingReader
from mcap.records import Attachment, Channel, DataEnd, Footer, Header, Message, Metadata, Schema


MAGIC = b"\x89MCAP0\r\n"
FOOTER_BYTES = 29  # opcode 1, length 8, summary start 8, summary offset start 8, summary CRC 4
# No chunk of a file we read decompresses to more (the mcap library's record size limit too):
# a damaged size field must be an error, not an allocation of its value.
MAX_RECORD_BYTES = 4 << 30

# What parsing a damaged or cut-short MCAP file raises, in this module or in the mcap library's
# readers (which decompress chunks with zstandard and unpack fields with struct, unchecked).
PARSE_ERRORS = (McapError, EOFError, struct.error, ValueError, KeyError, IndexError, OverflowError, OSError,
                zstandard.ZstdError)


class ChunkError(McapError):
    """A damaged chunk: ``offset`` is where its record starts in the file."""

    def __init__(self, offset: int, what: str):
        super().__init__(f"chunk at offset {offset} {what}")
        self.offset = offset


def decompress_chunk(compression: str, payload: bytes, uncompressed_size: int, crc: int, offset: int) -> bytes:
    """A chunk's records, decompressed and checked against its size and CRC; a damaged chunk
    is a :class:`McapError` naming its offset in the file."""
    if uncompressed_size > MAX_RECORD_BYTES:
        raise ChunkError(offset, f"claims {uncompressed_size} bytes uncompressed (damaged header)")
    try:
        if compression == "zstd":
            records = zstandard.ZstdDecompressor().decompress(payload, max_output_size=uncompressed_size)
        elif compression == "":
            records = bytes(payload)
        elif compression == "lz4":
            import lz4.frame

            records = lz4.frame.decompress(payload)
        else:
            raise ChunkError(offset, f"has an unknown compression {compression!r}")
    except (zstandard.ZstdError, RuntimeError, MemoryError) as exc:  # lz4 raises RuntimeError
        raise ChunkError(offset, f"does not decompress ({first_line(exc)})") from None
    if len(records) != uncompressed_size or (crc and zlib.crc32(records) != crc):
        raise ChunkError(offset, "fails its CRC check")
    return records


def first_line(exc: BaseException) -> str:
    """An exception's message, its first line (its type when it has none)."""
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__


def split_chunk(body: bytes | memoryview, offset: int) -> tuple[str, bytes | memoryview, int, int]:
    """(compression, compressed payload, uncompressed size, CRC) of a chunk record's body."""
    try:
        _, _, usize, crc, clen = struct.unpack_from("<QQQII", body, 0)
        compression = bytes(body[32:32 + clen]).decode()
        (size,) = struct.unpack_from("<Q", body, 32 + clen)
    except (struct.error, UnicodeDecodeError):
        raise ChunkError(offset, "has a damaged header") from None
    payload = body[40 + clen:40 + clen + size]
    if len(payload) != size:
        raise ChunkError(offset, "is cut short")
    return compression, payload, usize, crc


# The records a front-to-back read parses, by opcode; the others (indexes, statistics, summary
# offsets: what the summary already says) are skipped.
_READERS: dict[int, Callable[[ReadDataStream, int], Any]] = {
    Opcode.HEADER: lambda s, n: Header.read(s), Opcode.FOOTER: lambda s, n: Footer.read(s),
    Opcode.SCHEMA: lambda s, n: Schema.read(s), Opcode.CHANNEL: lambda s, n: Channel.read(s),
    Opcode.MESSAGE: lambda s, n: Message.read(s, n), Opcode.ATTACHMENT: lambda s, n: Attachment.read(s),
    Opcode.METADATA: lambda s, n: Metadata.read(s), Opcode.DATA_END: lambda s, n: DataEnd.read(s),
}


def _parse_record(op: int, body: bytes | memoryview, where: str) -> Any:
    reader = _READERS.get(op)
    if reader is None:
        return None
    if op == Opcode.MESSAGE and len(body) < 22:
        raise McapError(f"{where}: message record of {len(body)} bytes (cut short)")
    try:
        return reader(ReadDataStream(io.BytesIO(body)), len(body))
    except (McapError, EOFError, struct.error, ValueError) as exc:  # UnicodeDecodeError is a ValueError
        raise McapError(f"{where}: damaged record ({type(exc).__name__}: {first_line(exc)})") from None


def walk(data: bytes | memoryview, start: int = len(MAGIC)) -> Iterator[tuple[int, Any]]:
    """``(offset, record)`` for every record of an MCAP file's bytes from ``start`` to its footer,
    in file order; a chunk's records (schemas, channels, messages) come with the chunk's offset,
    once it is decompressed and its size and CRC checked, and a data section's CRC is checked
    when the file has one. The first damage raises :class:`McapError` naming its offset."""
    view = memoryview(data)
    pos, n = start, len(view)
    defined: dict[tuple[int, int], bytes] = {}
    while pos < n:
        op = view[pos]
        (length,) = struct.unpack_from("<Q", view, pos + 1) if pos + 9 <= n else (n,)
        end = pos + 9 + length
        if end > n:
            raise EOFError(f"the file ends at byte {n}, inside the record at offset {pos} (cut short?)")
        body = view[pos + 9:end]
        if op == Opcode.CHUNK:
            compression, payload, usize, crc = split_chunk(body, pos)
            for record in _chunk_records(decompress_chunk(compression, payload, usize, crc, pos), pos, defined):
                yield pos, record
        else:
            wrong = _one_definition(defined, op, bytes(body)) if op in (Opcode.SCHEMA, Opcode.CHANNEL) else ""
            if wrong:
                raise McapError(f"the record at offset {pos} {wrong}")
            record = _parse_record(op, body, f"record at offset {pos}")
            if isinstance(record, DataEnd) and record.data_section_crc and zlib.crc32(view[:pos]) != record.data_section_crc:
                raise McapError(f"data section fails its CRC check (data end record at offset {pos})")
            if record is not None:
                yield pos, record
            if isinstance(record, Footer):
                return
        pos = end
    raise EOFError(f"the file ends at byte {n} without a footer (cut short?)")


def _chunk_records(records: bytes, offset: int, defined: dict[tuple[int, int], bytes]) -> Iterator[Any]:
    view, pos, n = memoryview(records), 0, len(records)
    while pos < n:
        if pos + 9 > n:
            raise ChunkError(offset, f"holds a record cut short (at {pos} of its {n} bytes)")
        op = view[pos]
        (length,) = struct.unpack_from("<Q", view, pos + 1)
        if pos + 9 + length > n:
            raise ChunkError(offset, f"holds a record cut short (at {pos} of its {n} bytes)")
        wrong = _one_definition(defined, op, bytes(view[pos + 9:pos + 9 + length])) \
            if op in (Opcode.SCHEMA, Opcode.CHANNEL) else ""
        if wrong:
            raise ChunkError(offset, wrong)
        if op in (Opcode.SCHEMA, Opcode.CHANNEL, Opcode.MESSAGE):
            try:
                yield _parse_record(op, view[pos + 9:pos + 9 + length], "record")
            except ChunkError:
                raise
            except McapError as exc:
                raise ChunkError(offset, f"holds a damaged {exc}") from None
        pos += 9 + length


# What a summary section holds (and its summary offset records): anything else between the
# summary's start and the footer is another file's records (two files joined end to end).
SUMMARY_OPS = frozenset({Opcode.SCHEMA, Opcode.CHANNEL, Opcode.CHUNK_INDEX, Opcode.ATTACHMENT_INDEX,
                         Opcode.METADATA_INDEX, Opcode.STATISTICS, Opcode.SUMMARY_OFFSET})


def _one_definition(defined: dict[tuple[int, int], bytes], op: int, body: bytes) -> str:
    """A schema or channel id means one thing in a file: a writer may repeat its record (in the
    summary, in each chunk), never give the id a second meaning, which a reader would take as
    the last one and file one topic's messages under another's name or schema. What is wrong,
    or "" when nothing is."""
    if len(body) < 2:
        return ""  # cut short: the record's reader says so
    key = (op, int.from_bytes(body[:2], "little"))
    if defined.setdefault(key, body) != body:
        return f"gives {'schema' if op == Opcode.SCHEMA else 'channel'} id {key[1]} a second, different definition"
    return ""


def check_summary_records(stream: BinaryIO, summary_start: int, footer_at: int) -> None:
    """The summary section runs, record after record, from ``summary_start`` to the footer and
    holds only summary records, each schema and channel id defined once: reading record heads
    only (a few bytes each), and the schema and channel records."""
    pos = summary_start
    defined: dict[tuple[int, int], bytes] = {}
    # A summary is small (kilobytes for an hour's session): read at once, else head by head.
    whole = footer_at - summary_start <= 16 << 20
    if whole:
        stream.seek(summary_start)
        section = stream.read(footer_at - summary_start)
    while pos < footer_at:
        if whole:
            head = section[pos - summary_start:pos - summary_start + 9]
        else:
            stream.seek(pos)
            head = stream.read(9)
        if len(head) < 9:
            break
        op, length = struct.unpack("<BQ", head)
        if op in (Opcode.SCHEMA, Opcode.CHANNEL):
            if whole:
                body = bytes(section[pos - summary_start + 9:pos - summary_start + 9 + length])
            else:
                body = stream.read(length)
            wrong = _one_definition(defined, op, body)
            if wrong:
                raise McapError(f"the summary section's record at offset {pos} {wrong}")
        if op not in SUMMARY_OPS:
            raise McapError(f"the summary section (offset {summary_start}) holds a record of opcode {op:#x} at "
                            f"offset {pos}: not a summary record (data appended to the file, or two files joined?)")
        pos += 9 + length
    if pos != footer_at:
        raise McapError(f"the summary section (offset {summary_start}) does not end at the footer (offset "
                        f"{footer_at}): its records run to offset {pos}")


def footer_end(data: bytes | memoryview, start: int) -> int:
    """Where the footer after ``start`` (the end of the data end record) ends, walking record
    heads; -1 when there is none (the file is cut short)."""
    view = memoryview(data)
    pos, n = start, len(view)
    while pos + 9 <= n:
        op = view[pos]
        (length,) = struct.unpack_from("<Q", view, pos + 1)
        if op == Opcode.FOOTER:
            return pos + 9 + length
        pos += 9 + length
    return -1


def check_summary_crc(stream: BinaryIO) -> None:
    """Refuse a summary section that fails the footer's CRC (a damaged chunk index would send
    reads to the wrong place; a damaged count would be shown as it is)."""
    size = stream.seek(0, io.SEEK_END)
    at = size - len(MAGIC) - FOOTER_BYTES
    if at < len(MAGIC):
        raise McapError("no footer")
    stream.seek(at)
    footer = stream.read(FOOTER_BYTES)
    op, length, summary_start, _, crc = struct.unpack("<BQQQI", footer)
    if op != Opcode.FOOTER or length != FOOTER_BYTES - 9:
        raise McapError("no footer")
    if not summary_start:
        return
    if not len(MAGIC) <= summary_start <= at:
        raise McapError(f"footer points at a summary section at offset {summary_start}, outside the file")
    check_summary_records(stream, summary_start, at)
    if not crc:
        return
    stream.seek(summary_start)
    summary = stream.read(at - summary_start)
    if zlib.crc32(footer[:-4], zlib.crc32(summary)) != crc:
        raise McapError(f"summary section (offset {summary_start}) fails its CRC check")


def find_damage(stream: BinaryIO) -> str | None:
    """What is wrong with a file's chunks, the first damaged one by its offset (and the topics
    whose messages it holds, when the summary says), or None when every chunk reads: to name
    the damage the mcap library's readers report only as a zstandard or struct error."""
    stream.seek(0)
    data = stream.read()
    topics: dict[int, str] = {}
    try:
        for _, record in walk(data):
            if isinstance(record, Channel):
                topics[record.id] = record.topic
    except ChunkError as exc:
        held = _chunk_topics(stream, exc.offset, topics)
        return first_line(exc) + (f" (messages of {', '.join(held)})" if held else "")
    except PARSE_ERRORS as exc:
        return first_line(exc)
    return None


def _chunk_topics(stream: BinaryIO, offset: int, topics: Mapping[int, str]) -> list[str]:
    """The topics of a chunk's messages, from the summary's chunk index (none when unreadable)."""
    try:
        stream.seek(0)
        summary = SeekingReader(stream).get_summary()
    except PARSE_ERRORS:
        return []
    if summary is None:
        return []
    for c in summary.chunk_indexes:
        if c.chunk_start_offset == offset:
            names = {**{cid: ch.topic for cid, ch in summary.channels.items()}, **topics}
            return sorted(names[cid] for cid in c.message_index_offsets if cid in names)
    return []
