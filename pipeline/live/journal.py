"""The live recording on disk: an MCAP file written as frames arrive, and its finishing.

While live, the file is a *journal*, written by the one MCAP writer of the project
(:class:`pipeline.store.mcap_io.FileWriter`) in the recordings' own encoding (protobuf frames,
:mod:`pipeline.store.encoding`): schemas and channels first, the recording's metadata (with its epoch:
the stream's first sample's time on the source's clock, :mod:`pipeline.recording.clock`), then
zstd chunks, each of one channel's messages, written through to the file at least every
``flush_s`` seconds (and fsynced in the background). A writer killed at any moment leaves a file
whose complete chunks :meth:`Recording.open(recover=True)` reads, so a crash loses at most the last
``flush_s`` of data (``pipeline info`` shows such a file; ``pipeline recover`` finishes it).

Finishing (a clean stop, or ``pipeline recover``) rewrites the journal, atomically, into the
form of every other recording: the raw channels as an ingest writes them (producer
``ingest.live``), then live mode's results appended as one stage's (``live``) with their
provenance, so that ``pipeline run`` can process the recording offline as it would an ingested
robot session.
"""

from __future__ import annotations

import hashlib
import os
import re
import socket
import threading
import time
from pathlib import Path
from typing import Mapping

import numpy as np

from pipeline.store import encoding
from pipeline.models import model_input
from pipeline.store.channel import Channel, channel_metadata
from pipeline.errors import PipelineError
from pipeline.store.mcap_io import FileWriter
from pipeline.store.provenance import Provenance
from pipeline.recording import (PROFILE, PROVENANCE_PREFIX, RECORDING_META, Recording, create, locked, own_attrs,
                                stage_writer)
from pipeline.recording.clock import CLOCK_KEY, EPOCH_KEY, NO_CLOCK, Clock

from pipeline.live.channels import Spec

LIVE_META = "live"  # metadata record: how the session ran (written at the start, completed at the stop)
# Metadata record: which process's recorder wrote the journal (host, pid of the live process), so
# that a live run that fails removes its own recording and never another run's.
WRITER_META = "live/writer"
RAW_PRODUCER = "ingest.live"
STAGE = "live"
LIBRARY = "shoulder-strain-pipeline live"


class _Channel:
    """One journal channel: its id, its codec, and the rows not yet in a chunk."""

    def __init__(self, channel_id: int, spec: Spec):
        self.id = channel_id
        self.topic = spec.topic
        self.codec = encoding.codec(spec.schema, spec.names, spec.grid_shape)
        self.quantum = float(spec.attrs["quantum"]) if spec.grid_shape is not None else 0.0
        self.times: list[int] = []
        self.rows: list[np.ndarray] = []
        self.written = 0  # messages already in chunks (the next one's sequence number)

    def frames(self) -> np.ndarray:
        """The pending rows as protobuf frames (checked as every recording's are)."""
        values = np.stack(self.rows)
        if self.quantum:
            values = _quantised(values, self.quantum, self.codec, self.topic)
        return self.codec.encode(values, self.topic)


def _quantised(values: np.ndarray, quantum: float, codec: encoding.FrameCodec, topic: str) -> np.ndarray:
    """A grid's values as the integers of ``quantum`` steps its channel stores (as a recording
    quantises them)."""
    steps = np.rint(values / quantum)
    assert codec.grid_dtype is not None
    info = np.iinfo(codec.grid_dtype)
    if not np.isfinite(steps).all() or steps.min(initial=0) < info.min or steps.max(initial=0) > info.max:
        raise PipelineError(f"channel {topic}: grid values outside what {codec.grid_dtype} steps of {quantum} can hold")
    return steps.astype(codec.grid_dtype)


class Journal:
    """Writes one live recording, message by message (one process: the recorder's). Messages
    wait in memory until the next :meth:`flush`, which writes each channel's as its chunks."""

    def __init__(self, path: Path, meta: Mapping[str, str], live_meta: Mapping[str, str], specs: list[Spec],
                 flush_s: float):
        self.path = Path(path)
        self.flush_s = flush_s
        self.path.parent.mkdir(parents=True, exist_ok=True)
        try:
            self._file = open(self.path, "xb")
        except FileExistsError:
            raise PipelineError(f"option --record {self.path}: the file exists (a recording is never overwritten)") from None
        self.writer = FileWriter(self._file, PROFILE, library=LIBRARY)
        self.channels: dict[str, _Channel] = {}
        schema_ids: dict[tuple[str, bytes], int] = {}
        for channel_id, s in enumerate(specs, start=1):
            channel = _Channel(channel_id, s)
            data = channel.codec.schema_data()
            key = (s.schema, data)
            if key not in schema_ids:
                schema_ids[key] = len(schema_ids) + 1
                self.writer.add_schema(schema_ids[key], s.schema, encoding.SCHEMA_ENCODING, data)
            metadata = channel_metadata(s.attrs, s.names, s.units, s.grid_shape)
            metadata.update(stage=RAW_PRODUCER if s.raw else STAGE, role="raw" if s.raw else "derived")
            self.writer.add_channel(channel_id, s.topic, encoding.MESSAGE_ENCODING, schema_ids[key], metadata)
            self.channels[s.topic] = channel
        kept = model_input.stored(meta)
        if kept is not None:
            # Before the metadata that names it: a journal cut short never names a model it lacks.
            self.writer.add_attachment(model_input.ATTACHMENT, model_input.MEDIA_TYPE, kept, time.time_ns())
        # The recording's metadata waits for the stream's first sample (:meth:`start`): it keeps
        # the epoch, which the log times of every chunk after it are on.
        self._meta: dict[str, str] | None = dict(meta)
        self.clock = NO_CLOCK
        self.writer.add_metadata(LIVE_META, dict(live_meta))
        # The recorder is a process the live process started (spawned): its parent is the writer.
        self.writer.add_metadata(WRITER_META, writer_record(os.getppid()))
        self._closing = False
        self._sync = threading.Event()
        self._sync_thread = threading.Thread(target=self._syncer, name="journal-fsync", daemon=True)
        self._sync_thread.start()
        self._file.flush()  # the channel records reach the file before the first second is over
        self._last_flush = time.monotonic()
        self.messages = 0

    def start(self, clock: Clock) -> None:
        """The stream's first sample: its time on the source's clock is session time 0 (a
        replay's on its bag's ROS time, a robot's on its stamps'), the recording's epoch."""
        if self._meta is None:
            raise RuntimeError("live journal: the stream's clock came after its first samples were written")
        self.clock = clock
        self._write_meta()

    def _write_meta(self) -> None:
        if self._meta is not None:
            # A replayed recording's own epoch is not the stream's.
            meta = {k: v for k, v in self._meta.items() if k not in (EPOCH_KEY, CLOCK_KEY)}
            self.writer.add_metadata(RECORDING_META, {**meta, **self.clock.record()})
            self._meta = None

    def write(self, topic: str, t_ns: int, row: np.ndarray) -> None:
        # A copy: the recorder reuses some of its buffers (the unsafe-pose mask) for the next row.
        channel = self.channels[topic]
        channel.times.append(int(t_ns))
        channel.rows.append(np.array(row, dtype=np.float64))
        self.messages += 1

    def maybe_flush(self, now: float | None = None) -> bool:
        now = time.monotonic() if now is None else now
        if now - self._last_flush < self.flush_s:
            return False
        self.flush()
        return True

    def flush(self) -> None:
        """Each channel's waiting messages as complete chunks, written through to the operating
        system (which keeps them if this process is killed); the fsync (for a crash of the
        machine) goes to a thread: on this VM's disk it can take hundreds of ms, and the
        recorder must keep reading the frame loop's pipe meanwhile."""
        self._write_pending()
        self._file.flush()
        self._last_flush = time.monotonic()
        self._sync.set()

    def _write_pending(self) -> None:
        if any(channel.rows for channel in self.channels.values()):
            self._write_meta()  # before the first chunk (at the latest): a journal cut short keeps it
        epoch = self.clock.epoch_ns
        for channel in self.channels.values():
            if not channel.rows:
                continue
            times = np.asarray(channel.times, dtype=np.int64) + epoch  # log times on the source's clock
            self.writer.write_messages(channel.id, times, channel.frames(), channel.written)
            channel.written += len(times)
            channel.times, channel.rows = [], []

    def _syncer(self) -> None:
        while not self._closing:
            self._sync.wait()
            self._sync.clear()
            try:
                os.fsync(self._file.fileno())
            except (OSError, ValueError):
                return

    def close(self, summary: Mapping[str, str]) -> None:
        self._closing = True
        self._sync.set()
        self._sync_thread.join(timeout=30)
        self._write_pending()
        self._write_meta()  # a stream without a sample: the recording's metadata all the same
        self.writer.add_metadata(LIVE_META + "/summary", dict(summary))
        self.writer.finish()
        self._file.flush()
        os.fsync(self._file.fileno())
        self._file.close()


def finish(path: Path, code_version: str, params: Mapping[str, object], params_digest: str) -> Recording:
    """Rewrite a (complete or interrupted) journal as a recording of the usual form, in place
    and atomically; returns it. An interrupted one says so in its ``live`` metadata.

    Everything is read and checked before anything is written, and the two commits (the raw
    channels, then live mode's results) go to a file beside the journal that replaces it only
    once both are done: a refusal leaves the journal as it was, and names it, never the file
    being assembled."""
    path = Path(path)
    if not isinstance(params, Mapping):
        raise PipelineError(f"{path}: metadata {LIVE_META}.params is not a JSON object")
    with locked(path):
        journal = Recording.open(path, recover=True)
        if LIVE_META not in journal.metadata:
            raise PipelineError(f"{path}: not a live recording (no '{LIVE_META}' metadata)")
        if not is_journal(journal):
            raise PipelineError(f"{path}: a finished recording, not an unfinished live one (nothing to recover)")
        if RECORDING_META not in journal.metadata:
            raise PipelineError(f"{path}: the live recording lost its metadata (killed before the first flush?)")
        raw: list[Channel] = []
        derived: list[Channel] = []
        for info in journal.channels():
            channel = journal.read(info.topic)
            channel = Channel(channel.topic, channel.schema, channel.names, channel.units, channel.log_time_ns,
                              channel.values, own_attrs(channel.attrs))
            (raw if info.raw else derived).append(channel)
        if not raw:
            raise PipelineError(f"{path}: the live recording holds no robot samples")
        meta = {k: dict(v) for k, v in journal.metadata.items() if not k.startswith(PROVENANCE_PREFIX)}
        live = dict(meta.get(LIVE_META, {}))
        if journal.truncated:
            live["interrupted"] = f"the writer stopped without closing the file ({journal.truncated}); recovered"
        meta[LIVE_META] = live
        file_digest = journal.file_digest
        kept = model_input.attached(journal)  # the patient's model: the recording is solved with it again
        journal.close()
        ingest = Provenance(RAW_PRODUCER, "1", {"source": live.get("source", "")},
                            hashlib.sha256(file_digest.encode()).hexdigest()[:16], {"@live": file_digest}, {})
        # Removed by the lock above when this process dies before the rename (a stale partial file).
        work = path.with_name(f".{path.name}.finish.partial")
        try:
            rec = create(work, raw, meta, ingest, overwrite=True)
            inputs = {c.topic: rec.info(c.topic).digest for c in raw}
            inputs["@recording"] = rec.metadata_digest()
            with stage_writer(rec, STAGE) as writer:
                writer.add(derived)
                if kept is not None:
                    writer.attach(model_input.ATTACHMENT, model_input.MEDIA_TYPE, kept, time.time_ns())
                writer.commit(Provenance(STAGE, code_version, dict(params), params_digest, inputs, {})).close()
            rec.close()
            os.replace(work, path)
        except PipelineError as exc:
            # The files being assembled (this one, and each commit's beside it) are not the user's.
            raise PipelineError(re.sub(r"\S*" + re.escape(work.name) + r"[^\s:]*", str(path), str(exc))) from None
        finally:
            work.unlink(missing_ok=True)
        _sync_folder(path.parent)
    return Recording.open(path)


def _sync_folder(folder: Path) -> None:
    fd = os.open(folder, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def writer_record(pid: int) -> dict[str, str]:
    return {"host": socket.gethostname(), "pid": str(pid)}


def discard_own(path: Path) -> bool:
    """Remove the live recording at ``path`` (a journal, or one half finished) when this process's
    live run wrote it, with its lock and partial files: what a live run that failed leaves behind.
    Anything else at ``path`` (another run's recording, a file that is no recording) is kept.
    Whether it removed one."""
    path = Path(path)
    try:
        rec = Recording.open(path, recover=True)
        mine = rec.metadata.get(WRITER_META) == writer_record(os.getpid())
    except (PipelineError, OSError):
        mine = False
    if mine:
        path.unlink(missing_ok=True)
        path.with_name(f".{path.name}.lock").unlink(missing_ok=True)
        for partial in path.parent.glob(f".{path.name}.*.partial"):
            partial.unlink(missing_ok=True)
    return mine


def is_journal(rec: Recording) -> bool:
    """A live recording not yet finished (interrupted, or still being written): it has live
    metadata and no producer's provenance but, at most, the raw channels' of a finish that was
    stopped half-way (any other producer's makes it a recording of another kind)."""
    producers = {k[len(PROVENANCE_PREFIX):] for k in rec.metadata if k.startswith(PROVENANCE_PREFIX)}
    return LIVE_META in rec.metadata and producers <= {RAW_PRODUCER}
