"""The recording store: one MCAP file per recording, the source of truth.

A recording holds typed channels (see :mod:`pipeline.channel`) and metadata records:

- ``recording``: what the recording is (dataset, trial, task, model file and digest, ...);
- ``provenance/<stage>``: for every stage that wrote channels, its name, code version,
  parameters and their digest, and the digests of the channels it read and wrote.

Channels are *raw* (written by an ingest or a live source; never rewritten) or *derived*
(written by a stage; replaced as a whole when that stage is recomputed). Appending rewrites the
file: the other channels are copied byte for byte, the result goes to a new file that is
fsynced and renamed over the old one, under an exclusive lock, so a reader or a crash only
ever sees the old or the new recording, never a half-written one.
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import io
import json
import os
import struct
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Iterator, Mapping, Sequence

import numpy as np
import pandas as pd
from mcap.exceptions import McapError
from mcap.records import Channel as McapChannel
from mcap.records import Footer, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from .channel import Channel, digest_bytes
from .errors import PipelineError

PROFILE = "shoulder-strain-pipeline"
RECORDING_META = "recording"
PROVENANCE_PREFIX = "provenance/"
MAGIC = b"\x89MCAP0\r\n"
# What a recording adds to each channel's attributes: which stage wrote it, raw or derived.
OWNER_ATTRS = ("stage", "role")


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


@dataclass(frozen=True)
class Provenance:
    """Why a stage's channels are what they are."""

    stage: str
    code_version: str
    params: Mapping[str, object]
    params_digest: str
    inputs: Mapping[str, str]  # topic (or "@recording") -> digest
    outputs: Mapping[str, str]  # topic -> digest

    def to_record(self) -> dict[str, str]:
        return {
            "stage": self.stage,
            "code_version": self.code_version,
            "params": json.dumps(self.params, sort_keys=True),
            "params_digest": self.params_digest,
            "inputs": json.dumps(dict(self.inputs), sort_keys=True),
            "outputs": json.dumps(dict(self.outputs), sort_keys=True),
        }

    @classmethod
    def from_record(cls, data: Mapping[str, str]) -> "Provenance":
        return cls(
            stage=data["stage"],
            code_version=data["code_version"],
            params=json.loads(data["params"]),
            params_digest=data["params_digest"],
            inputs=json.loads(data["inputs"]),
            outputs=json.loads(data["outputs"]),
        )


@dataclass
class _StoredChannel:
    topic: str
    schema_name: str
    schema_data: bytes
    metadata: dict[str, str]
    log_times: list[int]
    messages: list[bytes]

    def digest(self) -> str:
        times = struct.pack(f"<{len(self.log_times)}q", *self.log_times)
        header = json.dumps([self.topic, self.schema_name, self.metadata], sort_keys=True).encode()
        return digest_bytes(header, self.schema_data, times, *self.messages)

    def info(self) -> ChannelInfo:
        return ChannelInfo(
            topic=self.topic,
            schema=self.schema_name,
            count=len(self.messages),
            start_ns=self.log_times[0] if self.log_times else None,
            end_ns=self.log_times[-1] if self.log_times else None,
            metadata=dict(self.metadata),
            digest=self.digest(),
        )


class Recording:
    """An immutable snapshot of one recording file.

    Open with :meth:`Recording.open`; read channels with :meth:`read` (numpy) or
    :meth:`dataframe` (pandas). To add channels use :func:`append`, which writes a new
    snapshot and returns it.
    """

    def __init__(self, path: Path, channels: dict[str, _StoredChannel], metadata: dict[str, dict[str, str]],
                 file_digest: str, truncated: str = ""):
        self.path = path
        self.truncated = truncated  # why the file ends early ("" for a complete recording)
        self.file_digest = file_digest  # of the file's bytes: tells whether it changed since
        self._channels = channels
        self._metadata = metadata
        self._infos = {t: c.info() for t, c in channels.items()}

    # -- opening -------------------------------------------------------------------------

    @classmethod
    def open(cls, path: str | os.PathLike, recover: bool = False) -> "Recording":
        """Read a recording. ``recover``: also read one that ends early (a live recording whose
        writer was killed): every record before the damage, with :attr:`truncated` saying why."""
        path = Path(path)
        try:
            data = path.read_bytes()
        except FileNotFoundError:
            raise PipelineError(f"{path}: no such recording") from None
        except IsADirectoryError:
            raise PipelineError(f"{path}: is a directory, not an MCAP recording") from None
        except OSError as exc:
            raise PipelineError(f"{path}: cannot read ({exc.strerror})") from None
        return cls._parse(path, data, recover)

    @classmethod
    def _parse(cls, path: Path, data: bytes, recover: bool = False) -> "Recording":
        if not data.startswith(MAGIC):
            raise PipelineError(f"{path}: not an MCAP file (bad magic bytes)")
        truncated = ""
        if not data.endswith(MAGIC):
            if not recover:
                raise PipelineError(f"{path}: truncated MCAP file (no closing magic; interrupted write?)")
            truncated = "no closing magic"
        schemas_by_id: dict[int, Schema] = {}
        chans_by_id: dict[int, McapChannel] = {}
        stored: dict[str, _StoredChannel] = {}
        metadata: dict[str, dict[str, str]] = {}
        saw_footer = False
        try:
            reader = StreamReader(io.BytesIO(data), validate_crcs=True)
            for record in reader.records:
                if isinstance(record, Schema):
                    schemas_by_id[record.id] = record
                elif isinstance(record, McapChannel):
                    if record.id in chans_by_id:
                        continue  # repeated in the summary section
                    chans_by_id[record.id] = record
                    schema = schemas_by_id.get(record.schema_id)
                    if schema is None:
                        raise PipelineError(f"{path}: channel {record.topic} refers to a missing schema")
                    if record.topic in stored:
                        raise PipelineError(f"{path}: channel {record.topic} appears twice")
                    stored[record.topic] = _StoredChannel(
                        record.topic, schema.name, bytes(schema.data), dict(record.metadata), [], [])
                elif isinstance(record, Message):
                    chan = chans_by_id.get(record.channel_id)
                    if chan is None:
                        raise PipelineError(f"{path}: message for unknown channel id {record.channel_id}")
                    s = stored[chan.topic]
                    s.log_times.append(record.log_time)
                    s.messages.append(bytes(record.data))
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
        return cls(path, stored, metadata, hashlib.sha256(data).hexdigest(), truncated)

    # -- what is in it -------------------------------------------------------------------

    def __contains__(self, topic: str) -> bool:
        return topic in self._channels

    @property
    def topics(self) -> list[str]:
        return list(self._channels)

    def channels(self) -> list[ChannelInfo]:
        return list(self._infos.values())

    def info(self, topic: str) -> ChannelInfo:
        try:
            return self._infos[topic]
        except KeyError:
            known = ", ".join(self._channels) or "none"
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

    def read(self, topic: str) -> Channel:
        """Decode a channel into numpy arrays, validating every message against its schema."""
        info = self.info(topic)
        s = self._channels[topic]
        try:
            channel = Channel.decode(topic, info.schema, s.metadata, np.asarray(s.log_times, dtype=np.int64), s.messages)
        except PipelineError as exc:
            raise PipelineError(f"{self.path}: {exc}") from None
        if channel.schema_bytes() != s.schema_data:
            # Decoding uses this version's schema; refuse to guess when the file's differs
            # (a recording from another version of the project, or an edited file).
            raise PipelineError(f"{self.path}: channel {topic}: stored schema {info.schema} differs from this version's")
        return channel

    def dataframe(self, topic: str) -> pd.DataFrame:
        return self.read(topic).to_dataframe()

    # -- internals for writing -----------------------------------------------------------

    def _stored(self) -> Iterable[_StoredChannel]:
        return self._channels.values()


# --- writing -----------------------------------------------------------------------------


def _stored_from_channel(ch: Channel, stage: str, role: str) -> _StoredChannel:
    meta = ch.channel_metadata()
    meta["stage"] = stage
    meta["role"] = role
    return _StoredChannel(
        topic=ch.topic,
        schema_name=ch.schema,
        schema_data=ch.schema_bytes(),
        metadata=meta,
        log_times=ch.log_time_ns.tolist(),
        messages=ch.encode(),
    )


def create(path: str | os.PathLike, channels: Sequence[Channel], metadata: Mapping[str, Mapping[str, str]],
           provenance: Provenance, *, overwrite: bool = False) -> Recording:
    """Write a new recording of raw channels (an ingest), atomically.

    Refuses to replace an existing file unless ``overwrite``: raw channels are never
    rewritten behind the user's back.
    """
    path = Path(path)
    stored = [_stored_from_channel(ch, provenance.stage, "raw") for ch in channels]
    _check_unique(path, stored)
    meta = {k: dict(v) for k, v in metadata.items()}
    prov = _with_outputs(provenance, stored)
    meta[PROVENANCE_PREFIX + prov.stage] = prov.to_record()
    with _locked(path):
        if path.exists() and not overwrite:
            raise PipelineError(f"{path}: recording exists (raw channels are never rewritten; pass --overwrite to replace it)")
        return _write_atomic(path, stored, meta)


def append(recording: Recording, channels: Sequence[Channel], provenance: Provenance) -> Recording:
    """Add (or replace) the derived channels of one stage, atomically.

    Channels previously written by the same stage are dropped; every other channel is copied
    byte for byte. A stage may not write a channel that another producer owns.
    """
    path = recording.path
    with _locked(path):
        try:
            on_disk = hashlib.sha256(path.read_bytes()).hexdigest()
        except FileNotFoundError:
            on_disk = None
        if on_disk != recording.file_digest:
            raise PipelineError(f"{path}: recording changed on disk while {provenance.stage} ran; run again")
        current = recording
        kept = []
        for s in current._stored():
            owner = s.metadata.get("stage")
            if owner == provenance.stage and s.metadata.get("role") == "derived":
                continue
            if any(ch.topic == s.topic for ch in channels):
                raise PipelineError(
                    f"{path}: stage {provenance.stage} may not write channel {s.topic}, owned by {owner or 'the recording'}")
            kept.append(s)
        new = [_stored_from_channel(ch, provenance.stage, "derived") for ch in channels]
        stored = kept + new
        _check_unique(path, stored)
        meta = {k: dict(v) for k, v in current.metadata.items()}
        prov = _with_outputs(provenance, new)
        meta[PROVENANCE_PREFIX + prov.stage] = prov.to_record()
        return _write_atomic(path, stored, meta)


def _with_outputs(prov: Provenance, stored: list[_StoredChannel]) -> Provenance:
    return Provenance(prov.stage, prov.code_version, prov.params, prov.params_digest, prov.inputs,
                      {s.topic: s.digest() for s in stored})


def _check_unique(path: Path, stored: list[_StoredChannel]) -> None:
    seen = set()
    for s in stored:
        if s.topic in seen:
            raise PipelineError(f"{path}: channel {s.topic} written twice")
        seen.add(s.topic)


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


def _write_atomic(path: Path, stored: list[_StoredChannel], metadata: Mapping[str, Mapping[str, str]]) -> Recording:
    fd, tmp_name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".partial", dir=path.parent)
    tmp = Path(tmp_name)
    try:
        # mkstemp makes the file private; a recording should get the usual umask permissions.
        umask = os.umask(0)
        os.umask(umask)
        os.fchmod(fd, 0o666 & ~umask)
        with os.fdopen(fd, "wb") as out:
            _write_mcap(out, stored, metadata)
            out.flush()
            os.fsync(out.fileno())
        # Check what we wrote before it replaces anything; the parse is also the new snapshot.
        written = Recording._parse(path, tmp.read_bytes())
        os.replace(tmp, path)
        dir_fd = os.open(path.parent, os.O_RDONLY)
        try:
            os.fsync(dir_fd)
        finally:
            os.close(dir_fd)
        return written
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def _write_mcap(out, stored: list[_StoredChannel], metadata: Mapping[str, Mapping[str, str]]) -> None:
    writer = Writer(out, compression=CompressionType.ZSTD)
    writer.start(profile=PROFILE, library="mcap-python")
    schema_ids: dict[tuple[str, bytes], int] = {}
    for s in stored:
        key = (s.schema_name, s.schema_data)
        if key not in schema_ids:
            schema_ids[key] = writer.register_schema(s.schema_name, "jsonschema", s.schema_data)
        chan_id = writer.register_channel(s.topic, "json", schema_ids[key], s.metadata)
        for seq, (t, data) in enumerate(zip(s.log_times, s.messages)):
            writer.add_message(chan_id, log_time=t, data=data, publish_time=t, sequence=seq)
    for name in sorted(metadata):
        writer.add_metadata(name, dict(metadata[name]))
    writer.finish()
