"""The recording store: one MCAP file per recording, the source of truth. This package's top is
its one API (everything here is what other modules import); its modules are the parts:

- :mod:`.layout`: the names a recording file uses (metadata records, owner attributes,
  compression settings) and what is known of a channel without reading it;
- :mod:`.digests`: a channel's content digest, as this layout and earlier ones store it;
- :mod:`.clock`: when the session happened (its epoch: the file's log times are on the source's
  clock, the channels' times count from the session's start);
- :mod:`.readers`: where a snapshot's messages are (chunks read on demand, or every message of a
  file read front to back: a live journal, possibly cut short, or an earlier layout);
- :mod:`.frames`: protobuf frames to and from :class:`pipeline.store.channel.Channel`;
- :mod:`.snapshot`: :class:`Recording`, an immutable snapshot of one file;
- :mod:`.writer`: a producer's channels written window by window, atomically, under a lock.

A recording holds typed channels (see :mod:`pipeline.store.channel`) and metadata records:

- ``recording``: what the recording is (dataset, trial, task, model file and digest, ...);
- ``provenance/<stage>``: for every stage that wrote channels, its name, code version,
  parameters and their digest, and the digests of the channels it read and wrote
  (:class:`Provenance`, :mod:`pipeline.store.provenance`);
- ``channel_digests``: every channel's digest, computed once, when the channel is written.

Channels are *raw* (written by an ingest or a live source; never rewritten) or *derived*
(written by a stage; replaced as a whole when that stage is recomputed).

Layout, for a session of an hour: each chunk holds one channel's messages
(:mod:`pipeline.store.mcap_io`), numeric messages are protobuf frames (:mod:`pipeline.store.encoding`), so
opening a recording reads its summary only, and reading a channel (or a time window of it) reads
that channel's chunks only (:class:`Recording`). A stage's output goes in through
:func:`stage_writer`, window by window: its chunks are compressed once, into a spool file; on
commit a new file is assembled from the chunks already there (copied byte for byte, never
recompressed), the spooled ones and the new summary, fsynced and renamed over the old one, under
an exclusive lock. A reader or a crash (even in the middle of a windowed stage) only ever sees
the old or the new recording.

Recordings of earlier versions (JSON messages, all channels in shared chunks) open as they are;
the first stage that writes to one moves its channels into their own chunks, their messages
unchanged. A live journal whose writer was killed opens with ``Recording.open(path,
recover=True)``: every complete chunk, JSON or protobuf messages alike.
"""

from __future__ import annotations

from pipeline.store.mcap_io import MAGIC
from pipeline.store.provenance import Provenance
from pipeline.recording.digests import DIGEST_V2
from pipeline.recording.layout import (DIGESTS_META, GRID_CHUNK_BYTES, GRID_ZSTD_LEVEL, OWNER_ATTRS, PROFILE, PROVENANCE_PREFIX, RECORDING_META, ZSTD_LEVEL, ChannelInfo, own_attrs)
from pipeline.recording.snapshot import DECODES, Recording
from pipeline.recording.writer import StageWriter, append, create, create_in_windows, locked, stage_writer

__all__ = [
    "DECODES", "DIGESTS_META", "DIGEST_V2", "GRID_CHUNK_BYTES", "GRID_ZSTD_LEVEL", "MAGIC", "OWNER_ATTRS", "PROFILE",
    "PROVENANCE_PREFIX", "RECORDING_META", "ZSTD_LEVEL", "ChannelInfo", "Provenance", "Recording", "StageWriter",
    "append", "create", "create_in_windows", "locked", "own_attrs", "stage_writer",
]
