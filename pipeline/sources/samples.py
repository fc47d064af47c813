"""A bag's decoded samples of one kind, kept compactly while the bag is read, so that an ingest's
memory does not grow with the session: each sample's stamp in memory (8 bytes: the ingest's
checks sort them, find duplicates, gaps and the median period over the whole stream), its values
in blocks of float64 rows, spooled to a file beside the recording being written (or kept in
memory, for a reader that wants the channels whole anyway). The channels they make
(:class:`SpooledChannel`) are then written window by window (:func:`windows`).
"""

from __future__ import annotations

import os
import tempfile
from array import array
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator, Mapping, Sequence

import numpy as np

from pipeline.store.channel import Channel
from pipeline.errors import PipelineError

BLOCK_ROWS = 4096  # rows decoded before they are packed (and written)


class Samples:
    """The stamps and value rows of one kind of sample, appended in the order read.

    ``spool``: a folder to keep the values in a temporary file of (None: in memory);
    ``where``: the topic, for errors."""

    def __init__(self, where: str, spool: Path | None = None):
        self.where = where
        self._stamps = array("q")
        self._rows: list[Sequence[Any]] = []
        self._blocks: list[np.ndarray] = []
        self._file = None
        if spool is not None:
            fd, name = tempfile.mkstemp(prefix=".ingest-", suffix=".samples.partial", dir=spool)
            os.unlink(name)  # nothing left behind, whatever ends the process
            self._file = os.fdopen(fd, "w+b")
        self.width: int | None = None
        self._written = 0  # rows in the file

    def __len__(self) -> int:
        return len(self._stamps)

    def append(self, stamp: int, row: Sequence[Any]) -> None:
        if self.width is None:
            self.width = len(row)
        elif len(row) != self.width:
            raise PipelineError(f"{self.where}: message {len(self._stamps)} has {len(row)} values, the first had "
                                f"{self.width}")
        self._stamps.append(stamp)
        self._rows.append(row)
        if len(self._rows) >= BLOCK_ROWS:
            self._pack()

    def _pack(self) -> None:
        if not self._rows:
            return
        block = np.array(self._rows, dtype=np.float64)
        self._rows = []
        if self._file is None:
            self._blocks.append(block)
        else:
            self._file.write(block.tobytes())
            self._written += len(block)

    def stamps(self) -> np.ndarray:
        """Every stamp, in the order read (int64, read-only: a view of what was appended)."""
        return np.frombuffer(self._stamps, dtype=np.int64) if len(self._stamps) else np.zeros(0, dtype=np.int64)

    def values(self, index: np.ndarray) -> np.ndarray:
        """The rows at ``index`` (positions in the order read), in that order."""
        self._pack()
        width = self.width or 0
        index = np.asarray(index, dtype=np.int64)
        if not len(index):
            return np.zeros((0, width))
        if self._file is None:
            return np.concatenate(self._blocks)[index] if len(self._blocks) > 1 else self._blocks[0][index]
        self._file.flush()
        lo, hi = int(index.min()), int(index.max()) + 1
        if hi - lo <= 4 * len(index) + BLOCK_ROWS:
            # A window of a stream read in order (give or take the samples that came out of
            # order): the rows between the first and the last asked for, in one piece.
            return self._read(lo, hi)[index - lo]
        out = np.empty((len(index), width))
        order = np.argsort(index, kind="stable")
        wanted = index[order]
        runs = np.flatnonzero(np.diff(wanted) > 1) + 1
        for part in np.split(np.arange(len(wanted)), runs):
            first, last = int(wanted[part[0]]), int(wanted[part[-1]]) + 1
            out[order[part]] = self._read(first, last)[wanted[part] - first]
        return out

    def _read(self, lo: int, hi: int) -> np.ndarray:
        assert self._file is not None and self.width is not None
        data = os.pread(self._file.fileno(), (hi - lo) * self.width * 8, lo * self.width * 8)
        return np.frombuffer(data, dtype=np.float64).reshape(hi - lo, self.width)

    def close(self) -> None:
        if self._file is not None:
            self._file.close()
            self._file = None
        self._blocks, self._rows = [], []


@dataclass(frozen=True)
class SpooledChannel:
    """A raw channel whose values are still in their :class:`Samples`: its frames' times (ns,
    session time, in order) and the positions of their rows among the samples read."""

    topic: str
    schema: str
    names: tuple[str, ...]
    units: tuple[str, ...]
    time_ns: np.ndarray
    samples: Samples
    index: np.ndarray
    attrs: Mapping[str, str]

    def channel(self, lo: int = 0, hi: int | None = None) -> Channel:
        """The channel's frames ``[lo, hi)`` (all by default) with their values."""
        part = slice(lo, len(self.time_ns) if hi is None else hi)
        return Channel(self.topic, self.schema, self.names, self.units, self.time_ns[part],
                       self.samples.values(self.index[part]), dict(self.attrs))


def windows(channels: Sequence[SpooledChannel], seconds: float) -> Iterator[list[Channel]]:
    """Every channel's frames, in windows of ``seconds`` of the first channel's time (the first
    window from the beginning, the last to the end), each window all channels' frames of its span."""
    clock = channels[0].time_ns
    step = int(round(seconds * 1e9))
    start, end = int(clock[0]), int(clock[-1])
    bounds = [start + k * step for k in range(1, (end - start) // step + 1)]
    edges = [np.searchsorted(ch.time_ns, bounds, side="left") for ch in channels]
    for k in range(len(bounds) + 1):
        yield [ch.channel(int(e[k - 1]) if k else 0, int(e[k]) if k < len(bounds) else None)
               for ch, e in zip(channels, edges)]
