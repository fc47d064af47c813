"""Writing a recording: one producer's channels (an ingest's raw ones, or a stage's derived ones)
go in window by window and appear at once, or not at all.

:func:`stage_writer` holds the recording's lock (:func:`locked`) and refuses a snapshot that is no
longer the file on disk. Each window's messages are encoded and compressed once, into whole
chunks in a spool file beside the recording (the same chunks however the windows fell). On
:meth:`StageWriter.commit` a new file is assembled from the chunks already there (copied byte for
byte, never recompressed; an earlier layout's channels each moved into their own chunks, their
messages unchanged), the spooled chunks and the new summary, fsynced, opened to check it, and
renamed over the old one. A reader or a crash only ever sees the old or the new recording.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Iterator, Mapping, Sequence

import numpy as np
from mcap.exceptions import McapError
from mcap.records import ChunkIndex, Schema

from pipeline.store import encoding, mcap_io
from pipeline.store.channel import Channel
from pipeline.errors import FileError, PipelineError
from pipeline.store.mcap_io import ChunkRef, FileWriter
from pipeline.store.provenance import Provenance
from pipeline.recording import clock, frames
from pipeline.recording.digests import BodyDigest, header, metadata_digests
from pipeline.recording.layout import (DIGESTS_META, GRID_CHUNK_BYTES, GRID_ZSTD_LEVEL, PROFILE, PROVENANCE_PREFIX, RECORDING_META, ZSTD_LEVEL)
from pipeline.recording.snapshot import Recording
from pipeline.recording.readers import IndexedSource


@dataclass
class NewChannel:
    """A channel being written: its declaration, its running digest, and the messages not yet
    in a chunk."""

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
    body: BodyDigest = field(default_factory=BodyDigest)
    pending: list[tuple[np.ndarray, np.ndarray]] = field(default_factory=list)  # (log times, messages) not in a chunk
    written: int = 0  # messages already in chunks


class StageWriter:
    """Writes one producer's channels into a recording, window after window (see
    :func:`stage_writer`): :meth:`add` each window's channels, in time order, then
    :meth:`commit`. Until the commit nothing of the recording changes."""

    def __init__(self, recording: Recording, stage: str, role: str):
        self.base, self.stage, self.role = recording, stage, role
        # The channels' session times go in as log times on the recording's clock (the chunks
        # kept are copied as they are, on it already).
        self.clock = recording.clock
        path = recording.path
        self.kept: list[str] = []
        for info in recording.channels():
            if info.stage == stage and info.metadata.get("role") == "derived" and role == "derived":
                continue
            self.kept.append(info.topic)
        self._new: dict[str, NewChannel] = {}
        fd, name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".spool.partial", dir=path.parent)
        self._spool_path = Path(name)
        self._spool = os.fdopen(fd, "w+b")
        self._spooled = FileWriter(self._spool, PROFILE)
        self._spool_chunks: list[tuple[int, int]] = []  # (index into chunk indexes, channel id)
        self._attach: dict[str, tuple[str, bytes, int]] = {}  # attachments added or replaced
        self._detach: set[str] = set()

    def attach(self, name: str, media_type: str, data: bytes, log_time_ns: int | None = None) -> None:
        """Keep a file in the recording (replacing one of that name) from the commit on;
        ``log_time_ns``: when it was added, on the recording's clock (Unix ns; None: the
        session's start)."""
        when = self.clock.epoch_ns if log_time_ns is None else int(log_time_ns)
        self._attach[name] = (media_type, bytes(data), when)
        self._detach.discard(name)

    def detach(self, name: str) -> None:
        """Leave a kept file out of the recording from the commit on (nothing when there is none)."""
        self._attach.pop(name, None)
        self._detach.add(name)

    def add(self, channels: Sequence[Channel]) -> None:
        """One window of the producer's channels (the first window decides which channels)."""
        path = self.base.path
        if not self._new:
            self._declare(channels)
        topics = {ch.topic for ch in channels}
        if topics != set(self._new):
            raise FileError(path, f"{self.stage} wrote channels {sorted(topics)} in a window, "
                                  f"{sorted(self._new)} in the first")
        for ch in channels:
            new = self._new[ch.topic]
            if (ch.schema, ch.names, ch.units) != (new.schema, new.names, new.units) or (
                    ch.values.ndim == 4 and tuple(ch.values.shape[2:]) != new.grid_shape):
                raise FileError(path, f"channel {ch.topic}: a window's names, units or shape differ from the first's")
            if len(ch) and new.last_ns is not None and int(ch.log_time_ns[0]) <= new.last_ns:
                raise FileError(path, f"channel {ch.topic}: windows overlap in time (at {int(ch.log_time_ns[0])} ns)")
            try:  # the values as the schema allows them (no infinity; NaN only where it means missing)
                data = frames.encode(ch, new.codec)
            except PipelineError as exc:
                raise exc.within(path) from None
            new.metadata = ch.channel_metadata()
            new.metadata.update(stage=self.stage, role=self.role)
            if len(ch):
                log_times = self._log_times(ch)
                new.pending.append((log_times, data))
                new.body.update(log_times, data)
                new.count += len(ch)
                new.last_ns = int(ch.log_time_ns[-1])
                self._flush(new, final=False)

    def _log_times(self, ch: Channel) -> np.ndarray:
        """A window's session times as the file's log times (the epoch added), which MCAP
        keeps unsigned and this store below 2**63."""
        epoch = self.clock.epoch_ns
        first, last = int(ch.log_time_ns[0]) + epoch, int(ch.log_time_ns[-1]) + epoch
        if first < 0 or last > clock.MAX_NS:
            raise FileError(self.base.path, f"channel {ch.topic}: times {int(ch.log_time_ns[0])} .. "
                                            f"{int(ch.log_time_ns[-1])} ns from the session's start at {epoch} ns "
                                            f"fall outside the log times an MCAP file keeps (0 to {clock.MAX_NS} ns)")
        return ch.log_time_ns + epoch if epoch else ch.log_time_ns

    def _flush(self, new: NewChannel, final: bool) -> None:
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
        # A copy: a view would keep the chunk just written in memory until the next one.
        new.pending = [(times[take:].copy(), data[take:].copy())] if take < pending else []

    def _declare(self, channels: Sequence[Channel]) -> None:
        path = self.base.path
        seen = set()
        for ch in channels:
            if ch.topic in seen:
                raise FileError(path, f"channel {ch.topic} written twice")
            seen.add(ch.topic)
            if ch.topic in self.kept:
                owner = self.base.info(ch.topic).stage
                raise FileError(path, f"stage {self.stage} may not write channel {ch.topic}, owned by "
                                      f"{owner or 'the recording'}")
        used = {self.base.entry(t).channel_id for t in self.kept}
        free = (i for i in range(1, 1 << 16) if i not in used)
        for ch in channels:
            grid = (int(ch.values.shape[2]), int(ch.values.shape[3])) if ch.values.ndim == 4 else None
            codec = encoding.codec(ch.schema, ch.names, grid)
            self._new[ch.topic] = NewChannel(ch.topic, next(free), ch.schema, ch.names, ch.units, grid, codec)

    def commit(self, provenance: Provenance, metadata: Mapping[str, Mapping[str, str]] | None = None) -> Recording:
        """Assemble the new recording and put it in place of the old; returns it. The
        provenance's outputs are the digests of the channels written."""
        base, path = self.base, self.base.path
        meta = {k: dict(v) for k, v in (metadata if metadata is not None else base.metadata).items()}
        if clock.of_recording(meta.get(RECORDING_META, {})) != self.clock:
            # The chunks kept, and those written, are on this clock: other metadata would move them.
            raise FileError(path, f"{self.stage} gave metadata of another epoch than the recording's "
                                  f"({self.clock.epoch_ns} ns, {self.clock.name or 'none'})")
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
                    e = base.entry(topic)
                    w.add_channel(e.channel_id, topic, e.message_encoding,
                                  schema_id(e.schema.name, e.schema.encoding, bytes(e.schema.data)), e.metadata)
                    digests[topic] = base.info(topic).digest
                for new in self._new.values():
                    data = new.codec.schema_data()
                    w.add_channel(new.channel_id, new.topic, encoding.MESSAGE_ENCODING,
                                  schema_id(new.schema, encoding.SCHEMA_ENCODING, data), new.metadata)
                    schema = Schema(id=0, name=new.schema, encoding=encoding.SCHEMA_ENCODING, data=data)
                    digests[new.topic] = new.body.channel_digest(
                        header(new.topic, schema, encoding.MESSAGE_ENCODING, new.metadata), data)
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
                for name in base.attachments:  # copied as they are, unless replaced
                    if name not in self._attach and name not in self._detach:
                        a = base.attachment(name)
                        w.add_attachment(a.name, a.media_type, a.data, a.log_time)
                for name, (media_type, data, log_time) in self._attach.items():
                    w.add_attachment(name, media_type, data, log_time)
                prov = Provenance(provenance.stage, provenance.code_version, provenance.params,
                                  provenance.params_digest, provenance.inputs,
                                  {t: digests[t] for t in self._new})
                meta[PROVENANCE_PREFIX + prov.stage] = prov.to_record()
                meta.pop(DIGESTS_META, None)
                meta[DIGESTS_META] = {"digests": json.dumps(digests, sort_keys=True),
                                      "metadata": json.dumps(metadata_digests(meta, DIGESTS_META), sort_keys=True)}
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
        kept_ids = {base.entry(t).channel_id: t for t in self.kept}
        source = base.source
        if isinstance(source, IndexedSource):
            for ref in source.reader.chunks:
                if ref.channels[0] in kept_ids:
                    try:
                        raw = source.reader.checked_chunk(ref)
                    except McapError as exc:
                        raise FileError(base.path, f"channel {kept_ids[ref.channels[0]]}: {exc}; the recording is "
                                                   "left as it is (a damaged chunk is not copied on)") from None
                    w.copy_chunk(raw, ref)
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


def _ref(index: ChunkIndex, channel_id: int) -> ChunkRef:
    return ChunkRef(index, (channel_id,))


@contextlib.contextmanager
def stage_writer(recording: Recording, stage: str, role: str = "derived") -> Iterator[StageWriter]:
    """Write (or replace) one producer's channels: holds the recording's lock from here to the
    commit, and refuses a snapshot that is no longer the file on disk."""
    path = recording.path
    with locked(path):
        try:
            st = os.stat(path)
            on_disk: tuple[int, ...] | None = (st.st_dev, st.st_ino, st.st_size, st.st_mtime_ns)
        except FileNotFoundError:
            on_disk = None
        if on_disk != recording.identity:
            raise FileError(path, f"recording changed on disk while {stage} ran; run again")
        writer = StageWriter(recording, stage, role)
        try:
            yield writer
        finally:
            writer.discard()


def create(path: str | os.PathLike[str], channels: Sequence[Channel], metadata: Mapping[str, Mapping[str, str]],
           provenance: Provenance, *, overwrite: bool = False) -> Recording:
    """Write a new recording of raw channels (an ingest), atomically, its log times on the
    source's clock (:func:`pipeline.recording.clock.of_source`: kept in the ``recording`` record).

    Refuses to replace an existing file unless ``overwrite``: raw channels are never
    rewritten behind the user's back.
    """
    return create_in_windows(path, [channels], metadata, provenance, overwrite=overwrite)


def create_in_windows(path: str | os.PathLike[str], windows: Iterable[Sequence[Channel]],
                      metadata: Mapping[str, Mapping[str, str]], provenance: Provenance, *,
                      overwrite: bool = False) -> Recording:
    """:func:`create` from the channels' windows, in time order (each window every channel's
    messages of one span of time), so that an ingest holds one window, not the session. The
    chunks, and so the channels' digests, are those of one :func:`create` of the whole."""
    path = Path(path)
    with locked(path):
        if path.exists() and not overwrite:
            raise FileError(path, "recording exists (raw channels are never rewritten; pass --overwrite to replace it)")
        source_clock = clock.of_source(metadata.get(RECORDING_META, {}), str(path))
        records = {k: dict(v) for k, v in metadata.items()}
        if source_clock.known:
            records[RECORDING_META] = {**records.get(RECORDING_META, {}), **source_clock.record()}
        writer = StageWriter(Recording.empty(path), provenance.stage, "raw")
        writer.clock = source_clock
        try:
            for channels in windows:
                writer.add(channels)
            return writer.commit(provenance, records)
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
def locked(path: Path) -> Iterator[None]:
    """Serialise writers of one recording (a sidecar lock file; readers need no lock)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    lock_path = path.with_name(f".{path.name}.lock")
    fd = _lock(lock_path)
    try:
        # Whoever holds the lock is the only writer: any partial file is a dead writer's.
        for stale in path.parent.glob(f".{path.name}.*.partial"):
            stale.unlink(missing_ok=True)
        yield
    finally:
        # Nothing is left beside the recording. Removed while held: a process waiting on this
        # file finds, once it has the lock, that the name no longer points at it, and retries.
        lock_path.unlink(missing_ok=True)
        fcntl.flock(fd, fcntl.LOCK_UN)
        os.close(fd)


def _lock(lock_path: Path) -> int:
    """An exclusive lock on the file at ``lock_path`` (made when missing), still that name's file."""
    while True:
        fd = os.open(lock_path, os.O_RDWR | os.O_CREAT, 0o644)
        fcntl.flock(fd, fcntl.LOCK_EX)
        try:
            if os.stat(lock_path).st_ino == os.fstat(fd).st_ino:
                return fd
        except FileNotFoundError:
            pass
        os.close(fd)
