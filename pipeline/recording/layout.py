"""What a recording file is made of, by name: its metadata records, what it adds to each
channel's attributes, how its chunks are compressed; and what a snapshot knows of a channel
before reading any of its messages (:class:`ChannelInfo`)."""

from __future__ import annotations

import json
from dataclasses import dataclass
from typing import Mapping

from mcap.records import Schema

PROFILE = "shoulder-strain-pipeline"
RECORDING_META = "recording"
PROVENANCE_PREFIX = "provenance/"
DIGESTS_META = "channel_digests"
# The metadata record a live recording writes first (pipeline.live.journal's LIVE_META): a file
# that has it and is damaged or cut short is a live journal, which `pipeline recover` finishes.
JOURNAL_META = "live"
# A recording's metadata names a file kept in it (an MCAP attachment) as ATTACHED_PREFIX + its
# name (pipeline.models.model_input: ``attachment:model.osim``), any other file by its path in the dataset.
ATTACHED_PREFIX = "attachment:"
# What a recording adds to each channel's attributes: which stage wrote it, raw or derived.
OWNER_ATTRS = ("stage", "role")

# zstd, measured on a 160 s session at 100 Hz: float64 frames compress alike at levels 3 and 9
# (their low mantissa bits are noise); strain maps (integers) take 13.4 MB in 16 MB chunks at
# level 9 against 15.5 MB in 4 MB chunks at level 6 and 17.1 MB at level 3 (1.0 s of zstd).
ZSTD_LEVEL = 3
GRID_ZSTD_LEVEL = 9
GRID_CHUNK_BYTES = 16 << 20

# A file's identity on disk: (device, inode, size, mtime ns); () for a recording not yet on disk.
Identity = tuple[int, ...]


def own_attrs(attrs: Mapping[str, str]) -> dict[str, str]:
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
        names: list[str] = json.loads(self.metadata.get("names", "[]"))
        return names


@dataclass
class Entry:
    """One channel of a snapshot as its file declares it: id, schema record, metadata, and the
    count and time span of its messages."""

    topic: str
    channel_id: int
    schema: Schema
    message_encoding: str
    metadata: dict[str, str]
    count: int
    start_ns: int | None
    end_ns: int | None
