"""A channel's content digest: what the recording stores for it when it is written, what a stage's
provenance names as its input, and what a whole read checks the messages against.

This layout's digest (prefix :data:`DIGEST_V2`) covers a header (topic, schema, encodings,
metadata), the schema's bytes and the messages in order, each with its time and size; how the
messages fall into chunks does not change it, so it can be computed as they stream in, window by
window (:class:`BodyDigest`). Recordings of earlier versions stored another digest
(:func:`legacy_digest`), which their channels keep.

MCAP gives a metadata record no CRC: a flipped byte in the ``recording`` record would be read as
the truth. So the ``channel_digests`` record also keeps, under ``metadata``, a digest of each
other metadata record (:func:`metadata_digests`), checked when the file is opened; a file of an
earlier version, without it, opens as it did (its metadata checked for form only).
"""

from __future__ import annotations

import hashlib
import json
import struct
from typing import Iterable, Mapping, TypeAlias

import numpy as np
from mcap.records import Schema

from pipeline.store.channel import digest_bytes

DIGEST_V2 = "2:"  # digests of this layout: header, then each message (time, size, bytes)

# A channel's messages: a uint8 array (n, size) of fixed-size ones, or one bytes each.
MessageData: TypeAlias = np.ndarray | list[bytes]


def header(topic: str, schema: Schema, message_encoding: str, metadata: Mapping[str, str]) -> bytes:
    """What of a channel's declaration its digest covers."""
    return json.dumps([topic, schema.name, schema.encoding, message_encoding, dict(metadata)], sort_keys=True).encode()


class BodyDigest:
    """The running digest of a channel's messages, in order: chunking does not change it."""

    def __init__(self) -> None:
        self.times, self.data = hashlib.sha256(), hashlib.sha256()

    def update(self, times: np.ndarray, data: MessageData) -> None:
        self.times.update(np.ascontiguousarray(times, dtype="<i8").data)
        if isinstance(data, np.ndarray):  # fixed-size messages (their size is in the schema)
            self.data.update(np.ascontiguousarray(data).data)
        else:
            for d in data:
                self.data.update(struct.pack("<Q", len(d)))
                self.data.update(d)

    def channel_digest(self, header: bytes, schema_data: bytes) -> str:
        return DIGEST_V2 + digest_bytes(header, schema_data, self.times.digest(), self.data.digest())


def legacy_digest(topic: str, schema: Schema, metadata: Mapping[str, str], times: np.ndarray | list[int],
                  messages: Iterable[bytes | np.ndarray]) -> str:
    """The digest recordings of earlier versions stored (and still carry for their channels)."""
    packed = np.asarray(times, dtype="<i8").tobytes()
    head = json.dumps([topic, schema.name, dict(metadata)], sort_keys=True).encode()
    return digest_bytes(head, bytes(schema.data), packed, *(bytes(m) for m in messages))


def metadata_digest(record: Mapping[str, str]) -> str:
    """The digest of one metadata record (its keys and values)."""
    return digest_bytes(json.dumps(dict(record), sort_keys=True).encode())


def metadata_digests(records: Mapping[str, Mapping[str, str]], skip: str) -> dict[str, str]:
    """Each metadata record's digest by name, but ``skip`` (the record that keeps them)."""
    return {name: metadata_digest(record) for name, record in records.items() if name != skip}
