"""The recording store: one MCAP file per recording, the source of truth.

A recording holds typed channels (see :mod:`pipeline.channel`) and metadata records:

- ``recording``: what the recording is (dataset, trial, task, model file and digest, ...);
- ``provenance/<stage>``: for every stage that wrote channels, its name, code version,
  parameters and their digest, and the digests of the channels it read and wrote;
- ``channel_digests``: every channel's digest, computed once, when the channel is written.

Channels are *raw* (written by an ingest or a live source; never rewritten) or *derived*
(written by a stage; replaced as a whole when that stage is recomputed).

Layout, for a session of an hour: each chunk holds one channel's messages
(:mod:`pipeline.mcap_io`), numeric messages are protobuf frames (:mod:`pipeline.encoding`), so
opening a recording reads its summary only, and reading a channel (or a time window of it) reads
that channel's chunks only. A stage's output goes in through :func:`stage_writer`, window by
window: its chunks are compressed once, into a spool file; on commit a new file is assembled from
the chunks already there (copied byte for byte, never recompressed), the spooled ones and the new
summary, fsynced and renamed over the old one, under an exclusive lock. A reader or a crash
(even in the middle of a windowed stage) only ever sees the old or the new recording.

Recordings of earlier versions (JSON messages, all channels in shared chunks) open as they are;
the first stage that writes to one moves its channels into their own chunks, their messages
unchanged.
"""

from __future__ import annotations

import contextlib
import fcntl
from collections import Counter
import hashlib
import io
import json
import os
import struct
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator, Mapping, Sequence

import numpy as np
import pandas as pd
from mcap.exceptions import McapError
from mcap.records import Channel as McapChannel
from mcap.records import Footer, Message, Metadata, Schema
from mcap.stream_reader import StreamReader

from . import encoding
from .channel import Channel, _quantise, _spec, digest_bytes
from .errors import PipelineError
from .provenance import Provenance  # noqa: F401  (re-exported: what a commit records)
from . import mcap_io
from .mcap_io import MAGIC, ChunkRef, FileReader, FileWriter

# How many times each topic was decoded in this process (whole or a window): one `pipeline run`
# decodes each channel once (tests count it).
DECODES: Counter = Counter()

# zstd, measured on a 160 s session at 100 Hz: float64 frames compress alike at levels 3 and 9
# (their low mantissa bits are noise); strain maps (integers) take 13.4 MB in 16 MB chunks at
# level 9 against 15.5 MB in 4 MB chunks at level 6 and 17.1 MB at level 3 (1.0 s of zstd).
ZSTD_LEVEL = 3
GRID_ZSTD_LEVEL = 9
GRID_CHUNK_BYTES = 16 << 20

PROFILE = "shoulder-strain-pipeline"
RECORDING_META = "recording"
PROVENANCE_PREFIX = "provenance/"
DIGESTS_META = "channel_digests"
# What a recording adds to each channel's attributes: which stage wrote it, raw or derived.
OWNER_ATTRS = ("stage", "role")
_DIGEST_V2 = "2:"  # digests of this layout: header, then each message (time, size, bytes)


def own_attrs(attrs) -> dict[str, str]:
    """A channel's attributes as its producer gave them (without :data:`OWNER_ATTRS`)."""
    return {k: v for k, v in attrs.items() if k not in OWNER_ATTRS}


@dataclass(frozen=True)
class ChannelInfo:
    """What a recording knows about a channel without decoding its messages."""

    topic: str
    schema: str
    count: int
    start_ns: int | None
    end_ns: int | None
    metadata: Mapping[str, str]
    digest: str

    @property
    def stage(self) -> str:
        """The stage (or ingest source) that produced the channel."""
        return self.metadata.get("stage", "")

    @property
    def raw(self) -> bool:
        return self.metadata.get("role", "raw") != "derived"

    @property
    def names(self) -> list[str]:
        return json.loads(self.metadata.get("names", "[]"))


# --- digests -------------------------------------------------------------------------------


def _header(topic: str, schema: Schema, message_encoding: str, metadata: Mapping[str, str]) -> bytes:
    return json.dumps([topic, schema.name, schema.encoding, message_encoding, dict(metadata)], sort_keys=True).encode()


class _BodyDigest:
    """The running digest of a channel's messages, in order: chunking does not change it."""

    def __init__(self):
        self.times, self.data = hashlib.sha256(), hashlib.sha256()

    def update(self, times: np.ndarray, data) -> None:
        self.times.update(np.ascontiguousarray(times, dtype="<i8"))
        if isinstance(data, np.ndarray):  # fixed-size messages (their size is in the schema)
            self.data.update(np.ascontiguousarray(data))
        else:
            for d in data:
                self.data.update(struct.pack("<Q", len(d)))
                self.data.update(d)

    def channel_digest(self, header: bytes, schema_data: bytes) -> str:
        return _DIGEST_V2 + digest_bytes(header, schema_data, self.times.digest(), self.data.digest())


def _legacy_digest(topic: str, schema: Schema, metadata: Mapping[str, str], times, messages) -> str:
    """The digest recordings of earlier versions stored (and still carry for their channels)."""
    packed = np.asarray(times, dtype="<i8").tobytes()
    header = json.dumps([topic, schema.name, dict(metadata)], sort_keys=True).encode()
    return digest_bytes(header, bytes(schema.data), packed, *(bytes(m) for m in messages))


# --- where the messages are ----------------------------------------------------------------


@dataclass
class _Entry:
    topic: str
    channel_id: int
    schema: Schema
    message_encoding: str
    metadata: dict[str, str]
    count: int
    start_ns: int | None
    end_ns: int | None


class _MemorySource:
    """Every message in memory: a file read from front to back (a live journal, possibly cut
    short, or an MCAP without a usable summary)."""

    layout = "stream"

    def __init__(self, messages: dict[int, tuple[list[int], list[bytes]]]):
        self._messages = messages

    def messages(self, channel_id: int, start_ns=None, end_ns=None):
        times, data = self._messages.get(channel_id, ([], []))
        t = np.asarray(times, dtype=np.int64)
        lo = 0 if start_ns is None else int(np.searchsorted(t, start_ns, side="left"))
        hi = len(t) if end_ns is None else int(np.searchsorted(t, end_ns, side="left"))
        return t[lo:hi], data[lo:hi]

    def close(self) -> None:
        pass


class _IndexedSource:
    """Chunks read on demand through the summary's chunk indexes."""

    layout = "indexed"

    def __init__(self, reader: FileReader, stream):
        self.reader, self.stream = reader, stream

    def messages(self, channel_id: int, start_ns=None, end_ns=None):
        return self.reader.messages(channel_id, start_ns, end_ns)

    def close(self) -> None:
        self.stream.close()


class Recording:
    """An immutable snapshot of one recording file.

    Open with :meth:`Recording.open`; read channels with :meth:`read` (numpy) or
    :meth:`dataframe` (pandas). To add channels use :func:`append` or :func:`stage_writer`,
    which write a new snapshot and return it. The snapshot keeps its file open, so it stays
    readable when a writer replaces the file.
    """

    def __init__(self, path: Path, entries: dict[str, _Entry], metadata: dict[str, dict[str, str]], source,
                 identity: tuple, truncated: str = ""):
        self.path = path
        self.truncated = truncated  # why the file ends early ("" for a complete recording)
        self.identity = identity  # (device, inode, size, mtime): tells whether the file changed since
        self._entries = entries
        self._metadata = {k: v for k, v in metadata.items() if k != DIGESTS_META}
        self._source = source
        stored = json.loads(metadata.get(DIGESTS_META, {}).get("digests", "{}"))
        for prov in self.provenances():  # earlier versions kept digests in provenance only
            for topic, digest in prov.outputs.items():
                stored.setdefault(topic, digest)
        self._infos = {}
        for topic, e in entries.items():
            digest = stored.get(topic)
            if digest is None:
                digest = _legacy_digest(topic, e.schema, e.metadata, *source.messages(e.channel_id))
            self._infos[topic] = ChannelInfo(topic, e.schema.name, e.count, e.start_ns, e.end_ns, dict(e.metadata),
                                             digest)

    # -- opening -------------------------------------------------------------------------

    @classmethod
    def open(cls, path: str | os.PathLike, recover: bool = False) -> "Recording":
        """Open a recording (its summary; channels are read when asked for). ``recover``: also
        read one that ends early (a live recording whose writer was killed): every record
        before the damage, with :attr:`truncated` saying why."""
        path = Path(path)
        try:
            stream = open(path, "rb")
        except FileNotFoundError:
            raise PipelineError(f"{path}: no such recording") from None
        except IsADirectoryError:
            raise PipelineError(f"{path}: is a directory, not an MCAP recording") from None
        except OSError as exc:
            raise PipelineError(f"{path}: cannot read ({exc.strerror})") from None
        try:
            st = os.fstat(stream.fileno())
            identity = (st.st_dev, st.st_ino, st.st_size, st.st_mtime_ns)
            if stream.read(len(MAGIC)) != MAGIC:
                raise PipelineError(f"{path}: not an MCAP file (bad magic bytes)")
            stream.seek(max(0, st.st_size - len(MAGIC)))
            if stream.read(len(MAGIC)) == MAGIC and st.st_size > 2 * len(MAGIC):
                indexed = cls._indexed(path, stream, identity)
                if indexed is not None:
                    return indexed
            stream.seek(0)
            data = stream.read()
        except BaseException:
            stream.close()
            raise
        stream.close()
        return cls._parse(path, data, recover, identity)

    @classmethod
    def _indexed(cls, path: Path, stream, identity) -> "Recording | None":
        """The recording through its summary, or None when the file has no usable summary or
        shares chunks between channels (an earlier version's layout: read whole)."""
        try:
            reader = FileReader(stream)
        except (McapError, EOFError, struct.error, ValueError, KeyError, IndexError):
            return None
        if any(len(c.channels) > 1 for c in reader.chunks):
            return None
        entries = {}
        for cid, ch in sorted(reader.channels.items()):
            schema = reader.schemas.get(ch.schema_id)
            if schema is None:
                raise PipelineError(f"{path}: channel {ch.topic} refers to a missing schema")
            if ch.topic in entries:
                raise PipelineError(f"{path}: channel {ch.topic} appears twice")
            span = reader.span(cid) or (None, None)
            entries[ch.topic] = _Entry(ch.topic, cid, schema, ch.message_encoding, dict(ch.metadata),
                                       reader.counts.get(cid, 0), *span)
        return cls(path, entries, reader.metadata, _IndexedSource(reader, stream), identity)

    @classmethod
    def _parse(cls, path: Path, data: bytes, recover: bool = False, identity: tuple = ()) -> "Recording":
        truncated = ""
        if not data.endswith(MAGIC):
            if not recover:
                raise PipelineError(f"{path}: truncated MCAP file (no closing magic; interrupted write?)")
            truncated = "no closing magic"
        schemas_by_id: dict[int, Schema] = {}
        entries: dict[str, _Entry] = {}
        by_id: dict[int, _Entry] = {}
        messages: dict[int, tuple[list[int], list[bytes]]] = {}
        metadata: dict[str, dict[str, str]] = {}
        saw_footer = False
        try:
            reader = StreamReader(io.BytesIO(data), validate_crcs=True)
            for record in reader.records:
                if isinstance(record, Schema):
                    schemas_by_id[record.id] = record
                elif isinstance(record, McapChannel):
                    if record.id in by_id:
                        continue  # repeated in the summary section
                    schema = schemas_by_id.get(record.schema_id)
                    if schema is None:
                        raise PipelineError(f"{path}: channel {record.topic} refers to a missing schema")
                    if record.topic in entries:
                        raise PipelineError(f"{path}: channel {record.topic} appears twice")
                    e = _Entry(record.topic, record.id, schema, record.message_encoding, dict(record.metadata), 0,
                               None, None)
                    entries[record.topic] = by_id[record.id] = e
                    messages[record.id] = ([], [])
                elif isinstance(record, Message):
                    e = by_id.get(record.channel_id)
                    if e is None:
                        raise PipelineError(f"{path}: message for unknown channel id {record.channel_id}")
                    times, datas = messages[record.channel_id]
                    times.append(record.log_time)
                    datas.append(bytes(record.data))
                elif isinstance(record, Metadata):
                    metadata[record.name] = dict(record.metadata)
                elif isinstance(record, Footer):
                    saw_footer = True
        except PipelineError:
            raise
        except (McapError, EOFError, struct.error, ValueError, KeyError, IndexError) as exc:
            if not recover:
                raise PipelineError(f"{path}: corrupt or truncated MCAP file ({type(exc).__name__}: {exc})") from None
            truncated = truncated or f"{type(exc).__name__} after the last complete record"
        if not saw_footer:
            if not recover:
                raise PipelineError(f"{path}: truncated MCAP file (no footer)")
            truncated = truncated or "no footer"
        for cid, e in by_id.items():
            times = messages[cid][0]
            e.count = len(times)
            e.start_ns, e.end_ns = (times[0], times[-1]) if times else (None, None)
        rec = cls(path, entries, metadata, _MemorySource(messages), identity, truncated)
        rec._data = data
        return rec

    def close(self) -> None:
        self._source.close()

    def __enter__(self) -> "Recording":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    @property
    def file_digest(self) -> str:
        """SHA-256 of the file as it was read (a live journal's identity)."""
        data = getattr(self, "_data", None)
        if data is None:
            h = hashlib.sha256()
            with open(self.path, "rb") as f:
                for block in iter(lambda: f.read(1 << 20), b""):
                    h.update(block)
            return h.hexdigest()
        return hashlib.sha256(data).hexdigest()

    # -- what is in it -------------------------------------------------------------------

    def __contains__(self, topic: str) -> bool:
        return topic in self._entries

    @property
    def topics(self) -> list[str]:
        return list(self._entries)

    def channels(self) -> list[ChannelInfo]:
        return list(self._infos.values())

    def info(self, topic: str) -> ChannelInfo:
        try:
            return self._infos[topic]
        except KeyError:
            known = ", ".join(self._entries) or "none"
            raise PipelineError(f"{self.path}: no channel {topic!r} (channels: {known})") from None

    @property
    def metadata(self) -> Mapping[str, Mapping[str, str]]:
        return self._metadata

    @property
    def recording_metadata(self) -> Mapping[str, str]:
        return self._metadata.get(RECORDING_META, {})

    def metadata_digest(self) -> str:
        return digest_bytes(json.dumps(self.recording_metadata, sort_keys=True).encode())

    def provenance(self, stage: str) -> Provenance | None:
        record = self._metadata.get(PROVENANCE_PREFIX + stage)
        return Provenance.from_record(record) if record else None

    def provenances(self) -> list[Provenance]:
        return [Provenance.from_record(v) for k, v in self._metadata.items() if k.startswith(PROVENANCE_PREFIX)]

    # -- reading -------------------------------------------------------------------------

    def read(self, topic: str, start_ns: int | None = None, end_ns: int | None = None) -> Channel:
        """Decode a channel into numpy arrays, validating every message against its schema;
        with ``start_ns``/``end_ns``, only its messages timed in ``[start_ns, end_ns)``. A whole
        channel is also checked against the digest stored when it was written."""
        info = self.info(topic)
        e = self._entries[topic]
        DECODES[topic] += 1
        try:
            times, data = self._source.messages(e.channel_id, start_ns, end_ns)
        except (McapError, EOFError, struct.error, ValueError) as exc:
            raise PipelineError(f"{self.path}: channel {topic}: corrupt or truncated MCAP file "
                                f"({type(exc).__name__}: {exc})") from None
        try:
            if e.message_encoding == encoding.MESSAGE_ENCODING:
                channel = _decode_frames(e, times, data)
            else:
                channel = Channel.decode(topic, info.schema, e.metadata, times, list(data))
                if channel.schema_bytes() != bytes(e.schema.data):
                    # Decoding uses this version's schema; refuse to guess when the file's
                    # differs (a recording from another version of the project, or an edited file).
                    raise PipelineError(f"channel {topic}: stored schema {info.schema} differs from this version's")
        except PipelineError as exc:
            raise PipelineError(f"{self.path}: {exc}") from None
        if start_ns is None and end_ns is None and len(times) == info.count:
            self._check_digest(e, info, times, data)
        return channel

    def _check_digest(self, e: _Entry, info: ChannelInfo, times, data) -> None:
        if info.digest.startswith(_DIGEST_V2):
            body = _BodyDigest()
            body.update(times, data)
            actual = body.channel_digest(_header(e.topic, e.schema, e.message_encoding, e.metadata), bytes(e.schema.data))
        else:
            actual = _legacy_digest(e.topic, e.schema, e.metadata, times, data if isinstance(data, list) else list(data))
        if actual != info.digest:
            raise PipelineError(f"{self.path}: channel {e.topic}: content differs from its stored digest "
                                "(the file was altered outside the pipeline)")

    def dataframe(self, topic: str) -> pd.DataFrame:
        return self.read(topic).to_dataframe()


def _grid_shape(e: _Entry) -> tuple[int, int] | None:
    if "shape" not in e.metadata:
        return None
    try:
        shape = tuple(int(n) for n in json.loads(e.metadata["shape"]))
        assert len(shape) == 2 and min(shape) > 0
        return shape  # type: ignore[return-value]
    except (ValueError, TypeError, AssertionError):
        raise PipelineError(f"channel {e.topic}: grid metadata lacks a valid 'shape'") from None


def _decode_frames(e: _Entry, times: np.ndarray, data) -> Channel:
    """A protobuf channel's messages as a :class:`Channel`, checked against its schema."""
    topic, meta = e.topic, e.metadata
    try:
        names = tuple(json.loads(meta["names"]))
        units = tuple(json.loads(meta["units"]))
    except (KeyError, ValueError, TypeError):
        raise PipelineError(f"channel {topic}: metadata lacks valid 'names'/'units'") from None
    spec = _spec(e.schema.name, topic)
    shape = _grid_shape(e) if spec.grid else None
    codec = encoding.codec(e.schema.name, names, shape)
    if bytes(e.schema.data) != codec.schema_data():
        raise PipelineError(f"channel {topic}: stored schema {e.schema.name} differs from this version's")
    if not isinstance(data, np.ndarray) or not len(data):
        data = codec.stack(list(data), topic)  # another writer's chunks: one message at a time
    elif data.shape[1] != codec.message_size:
        raise PipelineError(f"channel {topic}: messages of {data.shape[1]} bytes, schema {e.schema.name} with "
                            f"these names needs {codec.message_size}")
    values = codec.decode(data, topic)
    attrs = {k: v for k, v in meta.items() if k not in ("names", "units", "shape")}
    if spec.grid:
        try:
            quantum = float(meta["quantum"])
        except (KeyError, ValueError):
            raise PipelineError(f"channel {topic}: grid metadata lacks a valid 'quantum'") from None
        values = values * quantum
    return Channel(topic, e.schema.name, names, units, times, values, attrs)


# --- writing -----------------------------------------------------------------------------


@dataclass
class _NewChannel:
    topic: str
    channel_id: int
    schema: str
    names: tuple[str, ...]
    units: tuple[str, ...]
    grid_shape: tuple[int, int] | None
    codec: encoding.FrameCodec
    metadata: dict[str, str] = field(default_factory=dict)
    count: int = 0
    last_ns: int | None = None
    body: _BodyDigest = field(default_factory=_BodyDigest)
    pending: list = field(default_factory=list)  # (times, messages) not yet in a chunk
    written: int = 0  # messages already in chunks


class StageWriter:
    """Writes one producer's channels into a recording, window after window (see
    :func:`stage_writer`): :meth:`add` each window's channels, in time order, then
    :meth:`commit`. Until the commit nothing of the recording changes."""

    def __init__(self, recording: Recording, stage: str, role: str):
        self.base, self.stage, self.role = recording, stage, role
        path = recording.path
        self.kept = []
        for info in recording.channels():
            if info.stage == stage and info.metadata.get("role") == "derived" and role == "derived":
                continue
            self.kept.append(info.topic)
        self._new: dict[str, _NewChannel] = {}
        fd, name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".spool.partial", dir=path.parent)
        self._spool_path = Path(name)
        self._spool = os.fdopen(fd, "w+b")
        self._spooled = FileWriter(self._spool, PROFILE)
        self._spool_chunks: list[tuple[int, int]] = []  # (index into chunk indexes, channel id)

    def add(self, channels: Sequence[Channel]) -> None:
        """One window of the producer's channels (the first window decides which channels)."""
        path = self.base.path
        if not self._new:
            self._declare(channels)
        topics = {ch.topic for ch in channels}
        if topics != set(self._new):
            raise PipelineError(f"{path}: {self.stage} wrote channels {sorted(topics)} in a window, "
                                f"{sorted(self._new)} in the first")
        for ch in channels:
            new = self._new[ch.topic]
            if (ch.schema, ch.names, ch.units) != (new.schema, new.names, new.units) or (
                    ch.values.ndim == 4 and tuple(ch.values.shape[2:]) != new.grid_shape):
                raise PipelineError(f"{path}: channel {ch.topic}: a window's names, units or shape differ from the first's")
            if len(ch) and new.last_ns is not None and int(ch.log_time_ns[0]) <= new.last_ns:
                raise PipelineError(f"{path}: channel {ch.topic}: windows overlap in time (at {int(ch.log_time_ns[0])} ns)")
            data = _encode(ch, new.codec)
            new.metadata = ch.channel_metadata()
            new.metadata.update(stage=self.stage, role=self.role)
            if len(ch):
                new.pending.append((ch.log_time_ns, data))
                new.body.update(ch.log_time_ns, data)
                new.count += len(ch)
                new.last_ns = int(ch.log_time_ns[-1])
                self._flush(new, final=False)

    def _flush(self, new: _NewChannel, final: bool) -> None:
        """Write the channel's pending messages as whole chunks (``final``: all of them), so the
        chunks are the same however the stage's windows fell."""
        if not new.pending:
            return
        grid = new.grid_shape is not None
        chunk_bytes = GRID_CHUNK_BYTES if grid else mcap_io.CHUNK_BYTES
        per_chunk = max(1, chunk_bytes // (mcap_io.MESSAGE_HEAD + new.codec.message_size))
        pending = sum(len(t) for t, _ in new.pending)
        take = pending if final else pending // per_chunk * per_chunk
        if not take:
            return
        times = np.concatenate([t for t, _ in new.pending])
        data = np.concatenate([d for _, d in new.pending])
        before = len(self._spooled.chunk_indexes)
        self._spooled.write_messages(new.channel_id, times[:take], data[:take], new.written,
                                     level=GRID_ZSTD_LEVEL if grid else ZSTD_LEVEL, chunk_bytes=chunk_bytes)
        self._spool_chunks += [(i, new.channel_id) for i in range(before, len(self._spooled.chunk_indexes))]
        new.written += take
        new.pending = [(times[take:], data[take:])] if take < pending else []

    def _declare(self, channels: Sequence[Channel]) -> None:
        path = self.base.path
        seen = set()
        for ch in channels:
            if ch.topic in seen:
                raise PipelineError(f"{path}: channel {ch.topic} written twice")
            seen.add(ch.topic)
            if ch.topic in self.kept:
                owner = self.base.info(ch.topic).stage
                raise PipelineError(
                    f"{path}: stage {self.stage} may not write channel {ch.topic}, owned by {owner or 'the recording'}")
        used = {self.base._entries[t].channel_id for t in self.kept}
        free = (i for i in range(1, 1 << 16) if i not in used)
        for ch in channels:
            grid = tuple(ch.values.shape[2:]) if ch.values.ndim == 4 else None
            codec = encoding.codec(ch.schema, ch.names, grid)
            self._new[ch.topic] = _NewChannel(ch.topic, next(free), ch.schema, ch.names, ch.units, grid, codec)

    def commit(self, provenance: Provenance, metadata: Mapping[str, Mapping[str, str]] | None = None) -> Recording:
        """Assemble the new recording and put it in place of the old; returns it. The
        provenance's outputs are the digests of the channels written."""
        base, path = self.base, self.base.path
        meta = {k: dict(v) for k, v in (metadata if metadata is not None else base.metadata).items()}
        schema_ids: dict[tuple[str, str, bytes], int] = {}
        fd, tmp_name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".partial", dir=path.parent)
        tmp = Path(tmp_name)
        try:
            umask = os.umask(0)  # mkstemp makes the file private; a recording gets the usual permissions
            os.umask(umask)
            os.fchmod(fd, 0o666 & ~umask)
            with os.fdopen(fd, "wb") as out:
                w = FileWriter(out, PROFILE)

                def schema_id(name: str, enc: str, data: bytes) -> int:
                    key = (name, enc, data)
                    if key not in schema_ids:
                        schema_ids[key] = len(schema_ids) + 1
                        w.add_schema(schema_ids[key], name, enc, data)
                    return schema_ids[key]

                digests = {}
                for topic in self.kept:
                    e = base._entries[topic]
                    w.add_channel(e.channel_id, topic, e.message_encoding,
                                  schema_id(e.schema.name, e.schema.encoding, bytes(e.schema.data)), e.metadata)
                    digests[topic] = base.info(topic).digest
                for new in self._new.values():
                    data = new.codec.schema_data()
                    w.add_channel(new.channel_id, new.topic, encoding.MESSAGE_ENCODING,
                                  schema_id(new.schema, encoding.SCHEMA_ENCODING, data), new.metadata)
                    schema = Schema(id=0, name=new.schema, encoding=encoding.SCHEMA_ENCODING, data=data)
                    digests[new.topic] = new.body.channel_digest(
                        _header(new.topic, schema, encoding.MESSAGE_ENCODING, new.metadata), data)
                self._copy_kept(w)
                for new in self._new.values():
                    self._flush(new, final=True)
                self._spool.flush()
                for i, cid in self._spool_chunks:
                    ref = _ref(self._spooled.chunk_indexes[i], cid)
                    self._spool.seek(ref.index.chunk_start_offset)
                    w.copy_chunk(self._spool.read(ref.index.chunk_length + ref.index.message_index_length), ref)
                for new in self._new.values():
                    w.add_count(new.channel_id, new.count)
                prov = Provenance(provenance.stage, provenance.code_version, provenance.params,
                                  provenance.params_digest, provenance.inputs,
                                  {t: digests[t] for t in self._new})
                meta[PROVENANCE_PREFIX + prov.stage] = prov.to_record()
                meta[DIGESTS_META] = {"digests": json.dumps(digests, sort_keys=True)}
                for name in sorted(meta):
                    w.add_metadata(name, meta[name])
                w.finish()
                out.flush()
                os.fsync(out.fileno())
            written = Recording.open(tmp)  # what we wrote opens, before it replaces anything
            written.close()
            os.replace(tmp, path)
            dir_fd = os.open(path.parent, os.O_RDONLY)
            try:
                os.fsync(dir_fd)
            finally:
                os.close(dir_fd)
        except BaseException:
            tmp.unlink(missing_ok=True)
            raise
        finally:
            self.discard()
        return Recording.open(path)

    def _copy_kept(self, w: FileWriter) -> None:
        base = self.base
        kept_ids = {base._entries[t].channel_id: t for t in self.kept}
        source = base._source
        if isinstance(source, _IndexedSource):
            for ref in source.reader.chunks:
                if ref.channels[0] in kept_ids:
                    w.copy_chunk(source.reader.raw_chunk(ref), ref)
            for cid, topic in kept_ids.items():
                w.add_count(cid, base.info(topic).count)
        else:  # an earlier layout: each channel into its own chunks, messages unchanged
            for cid in kept_ids:
                times, data = source.messages(cid)
                if len(times):
                    w.write_messages(cid, times, data)

    def discard(self) -> None:
        self._spool.close()
        self._spool_path.unlink(missing_ok=True)


def _ref(index, channel_id: int) -> ChunkRef:
    return ChunkRef(index, (channel_id,))


def _encode(ch: Channel, codec: encoding.FrameCodec) -> np.ndarray:
    spec = _spec(ch.schema, ch.topic)
    # The codec checks the values as the JSON schema did: finite, NaN only where null is allowed.
    values = _quantise(ch.values, float(ch.attrs["quantum"]), spec.dtype, ch.topic) if spec.grid else ch.values
    return codec.encode(values, ch.topic)


@contextlib.contextmanager
def stage_writer(recording: Recording, stage: str, role: str = "derived") -> Iterator[StageWriter]:
    """Write (or replace) one producer's channels: holds the recording's lock from here to the
    commit, and refuses a snapshot that is no longer the file on disk."""
    path = recording.path
    with _locked(path):
        try:
            st = os.stat(path)
            on_disk = (st.st_dev, st.st_ino, st.st_size, st.st_mtime_ns)
        except FileNotFoundError:
            on_disk = None
        if on_disk != recording.identity:
            raise PipelineError(f"{path}: recording changed on disk while {stage} ran; run again")
        writer = StageWriter(recording, stage, role)
        try:
            yield writer
        finally:
            writer.discard()


def create(path: str | os.PathLike, channels: Sequence[Channel], metadata: Mapping[str, Mapping[str, str]],
           provenance: Provenance, *, overwrite: bool = False) -> Recording:
    """Write a new recording of raw channels (an ingest), atomically.

    Refuses to replace an existing file unless ``overwrite``: raw channels are never
    rewritten behind the user's back.
    """
    path = Path(path)
    with _locked(path):
        if path.exists() and not overwrite:
            raise PipelineError(f"{path}: recording exists (raw channels are never rewritten; pass --overwrite to replace it)")
        empty = Recording(path, {}, {}, _MemorySource({}), ())
        writer = StageWriter(empty, provenance.stage, "raw")
        try:
            writer.add(channels)
            return writer.commit(provenance, metadata)
        finally:
            writer.discard()


def append(recording: Recording, channels: Sequence[Channel], provenance: Provenance) -> Recording:
    """Add (or replace) the derived channels of one stage, atomically.

    Channels previously written by the same stage are dropped; every other channel is copied
    byte for byte. A stage may not write a channel that another producer owns.
    """
    with stage_writer(recording, provenance.stage) as writer:
        writer.add(channels)
        return writer.commit(provenance)


@contextlib.contextmanager
def _locked(path: Path) -> Iterator[None]:
    """Serialise writers of one recording (a sidecar lock file; readers need no lock)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    lock_path = path.with_name(f".{path.name}.lock")
    with open(lock_path, "a") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        try:
            # Whoever holds the lock is the only writer: any partial file is a dead writer's.
            for stale in path.parent.glob(f".{path.name}.*.partial"):
                stale.unlink(missing_ok=True)
            yield
        finally:
            fcntl.flock(lock, fcntl.LOCK_UN)
