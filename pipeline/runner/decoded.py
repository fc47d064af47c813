"""The runner's decode cache: each channel decoded once per process, whole, and windows cut from
it, within a memory budget (:class:`Decoded`; :data:`DECODED` is the process's)."""

from __future__ import annotations

import json
import math

import numpy as np

from pipeline.recording import Recording
from pipeline.store.channel import Channel


class Decoded:
    """Channels decoded in this process, by content digest: each is decoded once, whole, and
    windows are cut from it. At most ``budget_bytes`` are kept (the oldest dropped first); a
    channel larger than that, or a window of one larger than ``window_bytes``, is read window
    by window from the file, so that memory stays bounded on long sessions (a window's, not the
    session's, once its channels outgrow a few chunks). Keyed by digest, an entry is never
    stale: a changed channel has another digest."""

    def __init__(self, budget_bytes: int = 256 << 20, window_bytes: int = 4 << 20):
        self.budget, self.window_bytes = budget_bytes, window_bytes
        self._have: dict[str, tuple[Channel, int]] = {}
        self._bytes = 0

    def read(self, rec: Recording, topic: str, start_ns: int | None = None, end_ns: int | None = None) -> Channel:
        info = rec.info(topic)
        got = self._have.get(info.digest)
        if got is None:
            size = estimate_bytes(info)
            window = start_ns is not None or end_ns is not None
            if size > self.budget or (window and size > self.window_bytes):
                return rec.read(topic, start_ns, end_ns)
            while self._have and self._bytes + size > self.budget:
                oldest = next(iter(self._have))
                self._bytes -= self._have.pop(oldest)[1]
            got = self._have[info.digest] = (rec.read(topic), size)
            self._bytes += size
        ch = got[0]
        return ch if start_ns is None and end_ns is None else cut(ch, start_ns, end_ns)


DECODED = Decoded()  # the process's: `pipeline run` and the view it refreshes share it


def estimate_bytes(info) -> int:
    per_value = 8 * (3 if info.schema == "pipeline.MarkerPositions" else 1)
    if "plane_elv_deg" in info.metadata:  # a map: each named value is a layer of the pose grid
        axes = (json.loads(info.metadata.get(a, "[]")) for a in ("plane_elv_deg", "shoulder_elv_deg"))
        per_value *= math.prod(max(len(a), 1) for a in axes)
    return info.count * (8 + per_value * max(len(info.names), 1))


def cut(ch: Channel, start_ns: int | None, end_ns: int | None) -> Channel:
    """The messages of ``ch`` timed in ``[start_ns, end_ns)`` (what ``Recording.read`` gives)."""
    t = ch.log_time_ns
    keep = np.ones(len(t), bool)
    if start_ns is not None:
        keep &= t >= start_ns
    if end_ns is not None:
        keep &= t < end_ns
    if keep.all():
        return ch
    return Channel(ch.topic, ch.schema, ch.names, ch.units, t[keep], ch.values[keep], ch.attrs)
