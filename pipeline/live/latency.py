"""Latency percentiles in constant memory: live mode's frames and the bench's wake-up probes
keep theirs the same way."""

from __future__ import annotations

import numpy as np


class LatencyStats:
    """Latencies in a fixed histogram (0.01 ms bins up to 2 s, the rest in the last bin) and
    the exact maximum: percentiles within 0.01 ms in constant memory, however long the session."""

    BIN_MS = 0.01

    def __init__(self, max_ms: float = 2000.0):
        self.counts = np.zeros(int(max_ms / self.BIN_MS) + 1, dtype=np.int64)
        self.max = 0.0
        self.n = 0

    def add(self, ms: float) -> None:
        self.counts[min(int(ms / self.BIN_MS), len(self.counts) - 1)] += 1
        self.max = max(self.max, ms)
        self.n += 1

    def percentile(self, p: float) -> float | None:
        if self.n == 0:
            return None
        k = int(np.searchsorted(np.cumsum(self.counts), p / 100.0 * self.n))
        return min((k + 0.5) * self.BIN_MS, self.max)

    def count_at_least(self, ms: float) -> int:
        """How many were at least ``ms`` (to the bin)."""
        return int(self.counts[int(ms / self.BIN_MS):].sum())
