"""Where a snapshot's messages are.

A recording of this layout is read through its summary: :class:`IndexedSource` reads and
decompresses a channel's own chunks when asked for (a time window: the chunks it overlaps).
A file without a usable summary (a live journal, possibly cut short by a killed writer) or with
channels sharing chunks (an earlier version's layout) is read front to back once
(:func:`read_stream`), its messages kept in memory (:class:`MemorySource`). Reading a stream
with ``recover`` keeps every record before the damage: the complete chunks of a killed writer,
whichever writer made them (this project's :class:`pipeline.store.mcap_io.FileWriter` or the mcap
library's), with their JSON or protobuf messages.
"""

from __future__ import annotations

import struct

from dataclasses import dataclass, field
from pathlib import Path
from typing import BinaryIO, Protocol

import numpy as np
from mcap.opcode import Opcode
from mcap.records import Channel as McapChannel
from mcap.records import Attachment, DataEnd, Footer, Message, Metadata, Schema

from pipeline.errors import PipelineError
from pipeline.store.mcap_io import MAGIC, PARSE_ERRORS, FileReader
from pipeline.store.mcap_scan import FOOTER_BYTES, first_line, footer_end, walk
from pipeline.recording.digests import MessageData
from pipeline.recording.layout import JOURNAL_META, PROVENANCE_PREFIX, Entry

# What a damaged or cut-short MCAP file raises while it is parsed.
READ_ERRORS = PARSE_ERRORS


class MessageSource(Protocol):
    """A snapshot's messages, by channel id."""

    layout: str

    def messages(self, channel_id: int, start_ns: int | None = None,
                 end_ns: int | None = None) -> tuple[np.ndarray, MessageData]: ...

    def close(self) -> None: ...


class MemorySource:
    """Every message in memory: a file read from front to back (a live journal, possibly cut
    short, or an MCAP without a usable summary)."""

    layout = "stream"

    def __init__(self, messages: dict[int, tuple[list[int], list[bytes]]]):
        self._messages = messages

    def messages(self, channel_id: int, start_ns: int | None = None,
                 end_ns: int | None = None) -> tuple[np.ndarray, MessageData]:
        times, data = self._messages.get(channel_id, ([], []))
        t = np.asarray(times, dtype=np.int64)
        lo = 0 if start_ns is None else int(np.searchsorted(t, start_ns, side="left"))
        hi = len(t) if end_ns is None else int(np.searchsorted(t, end_ns, side="left"))
        return t[lo:hi], data[lo:hi]

    def close(self) -> None:
        pass


class IndexedSource:
    """Chunks read on demand through the summary's chunk indexes."""

    layout = "indexed"

    def __init__(self, reader: FileReader, stream: BinaryIO):
        self.reader, self.stream = reader, stream

    def messages(self, channel_id: int, start_ns: int | None = None,
                 end_ns: int | None = None) -> tuple[np.ndarray, MessageData]:
        return self.reader.messages(channel_id, start_ns, end_ns)

    def close(self) -> None:
        self.stream.close()


def indexed_entries(path: Path, reader: FileReader) -> dict[str, Entry] | None:
    """The channels of a file read through its summary, or None when its channels share chunks
    (an earlier version's layout: read whole)."""
    if any(len(c.channels) > 1 for c in reader.chunks):
        return None
    entries: dict[str, Entry] = {}
    for cid, ch in sorted(reader.channels.items()):
        schema = reader.schemas.get(ch.schema_id)
        if schema is None:
            raise PipelineError(f"{path}: channel {ch.topic} refers to a missing schema")
        if ch.topic in entries:
            raise PipelineError(f"{path}: channel {ch.topic} appears twice")
        start_ns, end_ns = reader.span(cid) or (None, None)
        entries[ch.topic] = Entry(ch.topic, cid, schema, ch.message_encoding, dict(ch.metadata),
                                  reader.counts.get(cid, 0), start_ns, end_ns)
    return entries


@dataclass
class Stream:
    """What a front-to-back read of a file found."""

    entries: dict[str, Entry] = field(default_factory=dict)
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    attachments: dict[str, Attachment] = field(default_factory=dict)
    messages: dict[int, tuple[list[int], list[bytes]]] = field(default_factory=dict)
    truncated: str = ""  # why the file ends early ("" for a complete one)


def read_stream(path: Path, data: bytes, recover: bool = False) -> Stream:
    """Every record of an MCAP file's bytes, in file order (chunks decompressed, their CRCs
    checked). ``recover``: a file that ends early or is damaged gives the records before the
    damage, with :attr:`Stream.truncated` saying why; else it is a :class:`PipelineError` naming
    the file and where the damage is (a damaged chunk: its offset)."""
    found = Stream()
    schemas_by_id: dict[int, Schema] = {}
    by_id: dict[int, Entry] = {}
    saw_footer = False
    damage = cut = ""
    try:
        for at, record in walk(data):
            if isinstance(record, Schema):
                schemas_by_id[record.id] = record
            elif isinstance(record, McapChannel):
                if record.id in by_id:
                    continue  # repeated in the summary section
                schema = schemas_by_id.get(record.schema_id)
                if schema is None:
                    raise PipelineError(f"{path}: channel {record.topic} refers to a missing schema")
                if record.topic in found.entries:
                    raise PipelineError(f"{path}: channel {record.topic} appears twice")
                e = Entry(record.topic, record.id, schema, record.message_encoding, dict(record.metadata), 0,
                          None, None)
                found.entries[record.topic] = by_id[record.id] = e
                found.messages[record.id] = ([], [])
            elif isinstance(record, Message):
                if record.channel_id not in by_id:
                    raise PipelineError(f"{path}: message for unknown channel id {record.channel_id}")
                times, datas = found.messages[record.channel_id]
                times.append(record.log_time)
                datas.append(bytes(record.data))
            elif isinstance(record, Metadata):
                found.metadata[record.name] = dict(record.metadata)
            elif isinstance(record, Attachment):
                found.attachments[record.name] = record
            elif isinstance(record, DataEnd):
                # The summary after it repeats what was read (it is read when it passes its CRC):
                # a damaged one is passed over, the footer only looked for.
                saw_footer = _ends_with_footer(data)
                end = footer_end(data, at + 9 + struct.unpack_from("<Q", data, at + 1)[0])
                if saw_footer and end != len(data) - len(MAGIC):
                    damage = (f"{len(data) - len(MAGIC) - end} bytes after the file's end (its footer ends at offset {end}; data appended "
                              "to the file, or two files joined?)")
                break
            elif isinstance(record, Footer):
                saw_footer = True
    except PipelineError:
        raise
    except EOFError as exc:  # the file ends inside a record, or before its footer: cut short
        cut = first_line(exc)
    except READ_ERRORS as exc:
        damage = first_line(exc)
    if damage:
        why = damage
    elif not data.endswith(MAGIC):
        why = "no closing magic; interrupted write?"
    elif cut or not saw_footer:
        why = "no footer"
    else:
        return _counted(found, by_id)
    if not recover:
        kind = "corrupt or truncated MCAP file" if damage else "truncated MCAP file"
        raise PipelineError(f"{path}: {kind} ({why}){_hint(path, found)}")
    found.truncated = f"{damage}; the records before it kept" if damage else cut or why
    return _counted(found, by_id)


def _ends_with_footer(data: bytes) -> bool:
    at = len(data) - len(MAGIC) - FOOTER_BYTES
    return at >= len(MAGIC) and data[at] == Opcode.FOOTER and data.endswith(MAGIC)


def _counted(found: Stream, by_id: dict[int, Entry]) -> Stream:
    for cid, e in by_id.items():
        times = found.messages[cid][0]
        e.count = len(times)
        e.start_ns, e.end_ns = (times[0], times[-1]) if times else (None, None)
    return found


def _hint(path: Path, found: Stream) -> str:
    """What to do about a damaged file: an unfinished live recording (the stage that finishes one
    is also called ``live``) keeps what came before the damage."""
    if JOURNAL_META in found.metadata and PROVENANCE_PREFIX + JOURNAL_META not in found.metadata:
        return f"; `pipeline recover {path}` keeps the chunks before the damage"
    return ""
