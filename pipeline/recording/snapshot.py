"""A recording as an immutable snapshot of one file: what is in it (channels, metadata,
provenance) and reading its channels.

Opening reads the summary only (:class:`~pipeline.recording.readers.IndexedSource`); a file
without a usable summary, or of an earlier layout, is read front to back once
(:func:`~pipeline.recording.readers.read_stream`). The snapshot keeps its file open, so it stays
readable when a writer replaces the file (:mod:`pipeline.recording.writer`), and remembers the
file's identity, so a writer can tell whether the file changed since.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections import Counter
from pathlib import Path
from typing import TYPE_CHECKING, Any, BinaryIO, Callable, Mapping

import numpy as np
from mcap.records import Attachment

from pipeline.store import encoding
from pipeline.store.channel import Channel, digest_bytes
from pipeline.errors import PipelineError
from pipeline.store.mcap_io import MAGIC, FileReader
from pipeline.inputs import open_regular
from pipeline.store.mcap_scan import first_line
from pipeline.store.provenance import Provenance
from pipeline.recording import checks, clock, frames
from pipeline.recording.digests import DIGEST_V2, BodyDigest, MessageData, header, legacy_digest
from pipeline.recording.layout import DIGESTS_META, PROVENANCE_PREFIX, RECORDING_META, ChannelInfo, Entry, Identity
from pipeline.recording.readers import (READ_ERRORS, IndexedSource, MemorySource, MessageSource, indexed_entries, read_stream)

if TYPE_CHECKING:  # pandas costs a command 0.4 s to import: only the table form needs it
    import pandas as pd

# How many times each topic was decoded in this process (whole or a window): one `pipeline run`
# decodes each channel once (tests count it).
DECODES: Counter[str] = Counter()


def _kept(attachment: Attachment) -> Callable[[], Attachment]:
    return lambda: attachment


class Recording:
    """An immutable snapshot of one recording file.

    Open with :meth:`Recording.open`; read channels with :meth:`read` (numpy) or
    :meth:`dataframe` (pandas). To add channels use :func:`pipeline.recording.append` or
    :func:`pipeline.recording.stage_writer`, which write a new snapshot and return it. The
    snapshot keeps its file open, so it stays readable when a writer replaces the file.
    """

    def __init__(self, path: Path, entries: dict[str, Entry], metadata: Mapping[str, Mapping[str, str]],
                 source: MessageSource, identity: Identity, truncated: str = "", data: bytes | None = None,
                 attachments: Mapping[str, Callable[[], Attachment]] | None = None):
        self.path = path
        self._attachments = dict(attachments or {})  # name -> how to read it
        self.truncated = truncated  # why the file ends early ("" for a complete recording)
        self.identity = identity  # (device, inode, size, mtime): tells whether the file changed since
        self._entries = entries
        self._metadata = {k: v for k, v in metadata.items() if k != DIGESTS_META}
        self._source = source
        self._data = data  # the file's bytes, when it was read whole
        checks.metadata(path, metadata, entries)
        stored = dict(checks.digests(path, metadata))
        for prov in self.provenances():  # earlier versions kept digests in provenance only
            for topic, digest in prov.outputs.items():
                stored.setdefault(topic, digest)
        # After the checks of form (a crafted value is named by its key): a damaged record by its name.
        checks.metadata_digests(path, metadata)
        # Read once: the file keeps log times on the source's clock, this snapshot gives session time.
        self.clock = clock.of_recording(metadata.get(RECORDING_META, {}))
        epoch = self.clock.epoch_ns
        self._infos = {}
        for topic, e in entries.items():
            if topic not in stored and DIGESTS_META in metadata and not truncated:
                # Every channel a commit writes has its digest kept with the others: one without
                # was added to the file by something else, whatever it holds.
                raise PipelineError(f"{path}: channel {topic} has no stored digest: the pipeline did not write "
                                    "it (the file was altered outside the pipeline)")
            digest = stored.get(topic) or self._legacy_digest(e)
            self._infos[topic] = ChannelInfo(topic, e.schema.name, e.count, None if e.start_ns is None else e.start_ns - epoch,
                                             None if e.end_ns is None else e.end_ns - epoch, dict(e.metadata), digest)

    def _legacy_digest(self, e: Entry) -> str:
        """The digest of a channel whose file stored none (an earlier version's): its messages'."""
        try:
            times, data = self._source.messages(e.channel_id)
        except READ_ERRORS as exc:
            raise PipelineError(f"{self.path}: channel {e.topic}: corrupt or truncated MCAP file "
                                f"({first_line(exc)})") from None
        return legacy_digest(e.topic, e.schema, e.metadata, times, data)

    @classmethod
    def empty(cls, path: Path) -> "Recording":
        """A recording with nothing in it, not on disk (what an ingest writes into)."""
        return cls(path, {}, {}, MemorySource({}), ())

    # -- opening -------------------------------------------------------------------------

    @classmethod
    def open(cls, path: str | os.PathLike[str], recover: bool = False) -> "Recording":
        """Open a recording (its summary; channels are read when asked for). ``recover``: also
        read one that ends early (a live recording whose writer was killed): every record
        before the damage, with :attr:`truncated` saying why."""
        path = Path(path)
        stream = open_regular(path, "no such recording", "is a directory, not an MCAP recording")
        try:
            st = os.fstat(stream.fileno())
            identity = (st.st_dev, st.st_ino, st.st_size, st.st_mtime_ns)
            if stream.read(len(MAGIC)) != MAGIC:
                raise PipelineError(f"{path}: not an MCAP file (bad magic bytes)")
            stream.seek(max(0, st.st_size - len(MAGIC)))
            complete = stream.read(len(MAGIC)) == MAGIC and st.st_size > 2 * len(MAGIC)
            if complete:
                indexed = cls._indexed(path, stream, identity)
                if indexed is not None:
                    return indexed
            stream.seek(0)
            data = stream.read()
        except BaseException:
            stream.close()
            raise
        stream.close()
        found = read_stream(path, data, recover)
        rec = cls(path, found.entries, found.metadata, MemorySource(found.messages), identity, found.truncated,
                  data, {name: _kept(a) for name, a in found.attachments.items()})
        if complete and not recover:
            # A finished file whose summary cannot be used: its chunks passed their CRCs as they
            # were read, but a chunk put in another's place passes its own; every channel is held
            # to its stored digest now (the messages are in memory), not only those a command reads,
            # so no stage commits on top of it.
            rec.verify()
        return rec

    @classmethod
    def _indexed(cls, path: Path, stream: BinaryIO, identity: Identity) -> "Recording | None":
        """The recording through its summary, or None when the file has no usable summary or
        shares chunks between channels (an earlier version's layout: read whole)."""
        try:
            reader = FileReader(stream)
        except READ_ERRORS:
            return None
        entries = indexed_entries(path, reader)
        if entries is None:
            return None
        attachments = {name: (lambda name=name: reader.attachment(name)) for name in reader.attachments}
        return cls(path, entries, reader.metadata, IndexedSource(reader, stream), identity, attachments=attachments)

    def close(self) -> None:
        self._source.close()

    def __enter__(self) -> "Recording":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    @property
    def file_digest(self) -> str:
        """SHA-256 of the file as it was read (a live journal's identity)."""
        if self._data is None:
            h = hashlib.sha256()
            with open(self.path, "rb") as f:
                for block in iter(lambda: f.read(1 << 20), b""):
                    h.update(block)
            return h.hexdigest()
        return hashlib.sha256(self._data).hexdigest()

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

    def entry(self, topic: str) -> Entry:
        """How the file declares a channel (its id, schema record and metadata)."""
        return self._entries[topic]

    @property
    def source(self) -> MessageSource:
        """Where the snapshot's messages are (a writer copies them from here)."""
        return self._source

    @property
    def metadata(self) -> Mapping[str, Mapping[str, str]]:
        return self._metadata

    @property
    def attachments(self) -> tuple[str, ...]:
        """The names of the files kept in the recording (e.g. its model, :mod:`pipeline.models.model_input`)."""
        return tuple(self._attachments)

    def attachment(self, name: str) -> Attachment:
        """One kept file: its name, media type, time and bytes (its CRC checked)."""
        if name not in self._attachments:
            raise PipelineError(f"{self.path}: no attachment {name!r} (attachments: {', '.join(self._attachments) or 'none'})")
        try:
            return self._attachments[name]()
        except READ_ERRORS as exc:
            raise PipelineError(f"{self.path}: attachment {name!r} is damaged ({type(exc).__name__}: {exc})") from None

    @property
    def recording_metadata(self) -> Mapping[str, str]:
        return self._metadata.get(RECORDING_META, {})

    def metadata_digest(self) -> str:
        return digest_bytes(json.dumps(self.recording_metadata, sort_keys=True).encode())

    def provenance(self, stage: str) -> Provenance | None:
        record = self._metadata.get(PROVENANCE_PREFIX + stage)
        return Provenance.from_record(record, f"{self.path}: metadata {PROVENANCE_PREFIX + stage}") if record else None

    def provenances(self) -> list[Provenance]:
        return [Provenance.from_record(v, f"{self.path}: metadata {k}") for k, v in self._metadata.items()
                if k.startswith(PROVENANCE_PREFIX)]

    # -- reading -------------------------------------------------------------------------

    def verify(self) -> None:
        """Check every chunk of the file against its CRC and its index without decoding a message (what
        ``pipeline info`` does, so that a damaged chunk of any channel is found, not only of
        the channels a command happens to read). A file read front to back was checked whole
        when it was opened."""
        if not isinstance(self._source, IndexedSource):
            # Its chunks were checked as it was read; what they hold is checked against the
            # digests (a chunk put in another's place, of another channel's or time's messages,
            # passes its own CRC): the messages are in memory, and digesting decodes none.
            for topic, e in self._entries.items():
                times, data = self._source.messages(e.channel_id)
                self._check_digest(e, self._infos[topic], np.asarray(times, dtype=np.int64), data)
            return
        reader = self._source.reader
        for ref in reader.chunks:
            try:
                reader.checked_chunk(ref)
            except READ_ERRORS as exc:
                topics = ", ".join(reader.channels[c].topic for c in ref.channels if c in reader.channels)
                raise PipelineError(f"{self.path}: channel {topics}: {exc}") from None

    @property
    def epoch_ns(self) -> int:
        """The source clock's time of session time 0 (0: a recording that kept no clock)."""
        return self.clock.epoch_ns

    def read(self, topic: str, start_ns: int | None = None, end_ns: int | None = None) -> Channel:
        """Decode a channel into numpy arrays, validating every message against its schema;
        with ``start_ns``/``end_ns``, only its messages timed in ``[start_ns, end_ns)``. Times
        are session time (the file's log times less :attr:`epoch_ns`). A whole channel is also
        checked against the digest stored when it was written (of the log times as stored)."""
        info = self.info(topic)
        e = self._entries[topic]
        DECODES[topic] += 1
        epoch = self.clock.epoch_ns
        try:
            times, data = self._source.messages(e.channel_id, None if start_ns is None else start_ns + epoch,
                                                None if end_ns is None else end_ns + epoch)
        except READ_ERRORS as exc:
            raise PipelineError(f"{self.path}: channel {topic}: corrupt or truncated MCAP file ({first_line(exc)})") from None
        session_times = times - epoch if epoch else times
        try:
            if e.message_encoding == encoding.MESSAGE_ENCODING:
                channel = frames.decode(e, session_times, data)
            else:
                # JSON messages (a live journal's, an earlier version's): bytes each, even where
                # they happen to be all one size (then the chunk parser gives an array).
                messages = data if isinstance(data, list) else [bytes(row) for row in data]
                channel = Channel.decode(topic, info.schema, e.metadata, session_times, messages)
                if channel.schema_bytes() != bytes(e.schema.data):
                    # Decoding uses this version's schema; refuse to guess when the file's
                    # differs (a recording from another version of the project, or an edited file).
                    raise PipelineError(f"channel {topic}: stored schema {info.schema} differs from this version's")
        except PipelineError as exc:
            raise PipelineError(f"{self.path}: {exc}") from None
        if start_ns is None and end_ns is None and len(times) == info.count:
            self._check_digest(e, info, times, data)
        return channel

    def _check_digest(self, e: Entry, info: ChannelInfo, times: np.ndarray, data: MessageData) -> None:
        if info.digest.startswith(DIGEST_V2):
            if (isinstance(data, list) and data and e.message_encoding == encoding.MESSAGE_ENCODING
                    and len({len(d) for d in data}) == 1):
                # Frames read one by one (a front-to-back read, when the summary is damaged) are
                # digested as the writer digested them: as one array of fixed-size messages.
                data = np.frombuffer(b"".join(data), np.uint8).reshape(len(data), -1)
            body = BodyDigest()
            body.update(times, data)
            actual = body.channel_digest(header(e.topic, e.schema, e.message_encoding, e.metadata), bytes(e.schema.data))
        else:
            actual = legacy_digest(e.topic, e.schema, e.metadata, times, data if isinstance(data, list) else list(data))
        if actual != info.digest:
            raise PipelineError(f"{self.path}: channel {e.topic}: content differs from its stored digest "
                                "(the file was altered outside the pipeline)")

    def dataframe(self, topic: str) -> pd.DataFrame:
        return self.read(topic).to_dataframe()
