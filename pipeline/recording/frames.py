"""Protobuf frames (:mod:`pipeline.store.encoding`) to and from :class:`pipeline.store.channel.Channel`: a
channel's values as the fixed-size messages a recording stores, and back, checked against its
schema. A grid channel (a strain map) is stored quantised: integers x its ``quantum``."""

from __future__ import annotations

import json

import numpy as np

from pipeline.store import encoding
from pipeline.store.channel import Channel, _quantise, _spec
from pipeline.errors import PipelineError
from pipeline.recording.digests import MessageData
from pipeline.recording.layout import Entry


def grid_shape(e: Entry) -> tuple[int, int] | None:
    """A grid channel's (plane_elv, shoulder_elv) shape from its metadata (None: none given)."""
    if "shape" not in e.metadata:
        return None
    try:
        rows, cols = (int(n) for n in json.loads(e.metadata["shape"]))
        assert min(rows, cols) > 0
        return rows, cols
    except (ValueError, TypeError, AssertionError):
        raise PipelineError(f"channel {e.topic}: grid metadata lacks a valid 'shape'") from None


def decode(e: Entry, times: np.ndarray, data: MessageData) -> Channel:
    """A protobuf channel's messages as a :class:`Channel`, checked against its schema."""
    topic, meta = e.topic, e.metadata
    try:
        names = tuple(json.loads(meta["names"]))
        units = tuple(json.loads(meta["units"]))
    except (KeyError, ValueError, TypeError):
        raise PipelineError(f"channel {topic}: metadata lacks valid 'names'/'units'") from None
    spec = _spec(e.schema.name, topic)
    shape = grid_shape(e) if spec.grid else None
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


def encode(ch: Channel, codec: encoding.FrameCodec) -> np.ndarray:
    """A channel's values as its messages: a uint8 array (n, message size)."""
    spec = _spec(ch.schema, ch.topic)
    # The codec checks the values as the JSON schema did: finite, NaN only where null is allowed.
    values = _quantise(ch.values, float(ch.attrs["quantum"]), spec.dtype, ch.topic) if spec.grid else ch.values
    return codec.encode(values, ch.topic)
