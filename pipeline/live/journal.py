"""The live recording on disk: an MCAP file written as frames arrive, and its finishing.

While live, the file is a *journal*: schemas and channels first, the recording's metadata, then
zstd chunks of messages, each written through to the file at least every ``flush_s`` seconds
(and fsynced in the background). A writer
killed at any moment leaves a file whose complete chunks :meth:`Recording.open(recover=True)`
reads, so a crash loses at most the last ``flush_s`` of data (``pipeline info`` shows such a
file; ``pipeline recover`` finishes it).

Finishing (a clean stop, or ``pipeline recover``) rewrites the journal, atomically, into the
form of every other recording: the raw channels as an ingest writes them (producer
``ingest.live``), then live mode's results appended as one stage's (``live``) with their
provenance, so that ``pipeline run`` can process the recording offline as it would an ingested
robot session.
"""

from __future__ import annotations

import hashlib
import json
import os
import threading
import time
from pathlib import Path
from typing import Mapping

import numpy as np
from mcap.writer import CompressionType, Writer

from pipeline.channel import Channel, RowEncoder, channel_metadata, schema_bytes
from pipeline.errors import PipelineError
from pipeline.recording import PROFILE, PROVENANCE_PREFIX, RECORDING_META, Provenance, Recording, append, create, own_attrs

from .channels import Spec

LIVE_META = "live"  # metadata record: how the session ran (written at the start, completed at the stop)
RAW_PRODUCER = "ingest.live"
STAGE = "live"


class Journal:
    """Writes one live recording, message by message (one process: the sink's)."""

    def __init__(self, path: Path, meta: Mapping[str, str], live_meta: Mapping[str, str], specs: list[Spec],
                 flush_s: float):
        self.path = Path(path)
        self.flush_s = flush_s
        self.path.parent.mkdir(parents=True, exist_ok=True)
        try:
            self._file = open(self.path, "xb")
        except FileExistsError:
            raise PipelineError(f"option --record {self.path}: the file exists (a recording is never overwritten)") from None
        # Chunks close on time (flush), not size: a large size keeps one chunk per flush.
        self.writer = Writer(self._file, compression=CompressionType.ZSTD, chunk_size=64 * 1024 * 1024)
        self.writer.start(profile=PROFILE, library="shoulder-strain-pipeline live")
        self.ids: dict[str, int] = {}
        self.encoders: dict[str, RowEncoder] = {}
        self.sequence: dict[str, int] = {}
        schema_ids: dict[tuple[str, bytes], int] = {}
        for s in specs:
            data = schema_bytes(s.schema, s.names, s.units)
            key = (s.schema, data)
            if key not in schema_ids:
                schema_ids[key] = self.writer.register_schema(s.schema, "jsonschema", data)
            grid = None
            if s.schema in ("pipeline.StrainMap", "pipeline.PoseMask"):
                grid = (len(json.loads(s.attrs["plane_elv_deg"])), len(json.loads(s.attrs["shoulder_elv_deg"])))
            metadata = channel_metadata(s.attrs, s.names, s.units, grid)
            metadata.update(stage=RAW_PRODUCER if s.raw else STAGE, role="raw" if s.raw else "derived")
            self.ids[s.topic] = self.writer.register_channel(s.topic, "json", schema_ids[key], metadata)
            # Not validated here but when the journal is finished (every message is read back
            # against its schema then): the encoding shares a core with the frame loop's helper.
            self.encoders[s.topic] = RowEncoder(s.topic, s.schema, s.names, s.attrs, validate=False)
            self.sequence[s.topic] = 0
        self.writer.add_metadata(RECORDING_META, dict(meta))
        self.writer.add_metadata(LIVE_META, dict(live_meta))
        self._closing = False
        self._sync = threading.Event()
        self._sync_thread = threading.Thread(target=self._syncer, name="journal-fsync", daemon=True)
        self._sync_thread.start()
        self.writer.flush()  # the channel records reach the file before the first second is over
        self._last_flush = time.monotonic()
        self.messages = 0

    def write(self, topic: str, t_ns: int, row: np.ndarray) -> None:
        seq = self.sequence[topic]
        data = self.encoders[topic].encode(row, seq)
        self.writer.add_message(self.ids[topic], log_time=int(t_ns), data=data, publish_time=int(t_ns), sequence=seq)
        self.sequence[topic] = seq + 1
        self.messages += 1

    def maybe_flush(self, now: float | None = None) -> bool:
        now = time.monotonic() if now is None else now
        if now - self._last_flush < self.flush_s:
            return False
        self.flush()
        return True

    def flush(self) -> None:
        # Written through to the operating system, which keeps it if this process is killed;
        # the fsync (for a crash of the machine) goes to a thread: on this VM's disk it can take
        # hundreds of ms, and the sink must keep reading the frame loop's pipe meanwhile.
        self.writer.flush()
        self._last_flush = time.monotonic()
        self._sync.set()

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
        self.writer.add_metadata(LIVE_META + "/summary", dict(summary))
        self.writer.finish()
        self._file.flush()
        os.fsync(self._file.fileno())
        self._file.close()


def finish(path: Path, code_version: str, params: Mapping[str, object], params_digest: str) -> Recording:
    """Rewrite a (complete or interrupted) journal as a recording of the usual form, in place
    and atomically; returns it. An interrupted one says so in its ``live`` metadata."""
    journal = Recording.open(path, recover=True)
    if LIVE_META not in journal.metadata:
        raise PipelineError(f"{path}: not a live recording (no '{LIVE_META}' metadata)")
    if RECORDING_META not in journal.metadata:
        raise PipelineError(f"{path}: the live recording lost its metadata (killed before the first flush?)")
    raw, derived = [], []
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
    raw_digest = hashlib.sha256(journal.file_digest.encode()).hexdigest()[:16]
    ingest = Provenance(RAW_PRODUCER, "1", {"source": live.get("source", "")}, raw_digest, {"@live": journal.file_digest}, {})
    rec = create(path, raw, meta, ingest, overwrite=True)
    inputs = {c.topic: rec.info(c.topic).digest for c in raw}
    inputs["@recording"] = rec.metadata_digest()
    return append(rec, derived, Provenance(STAGE, code_version, params, params_digest, inputs, {}))


def is_journal(rec: Recording) -> bool:
    """A live recording not yet finished (interrupted, or still being written)."""
    return LIVE_META in rec.metadata and PROVENANCE_PREFIX + STAGE not in rec.metadata
