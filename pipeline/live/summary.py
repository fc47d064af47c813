"""What a live session reports: its counts and latencies (:class:`LiveSummary`), the frames
slower than the loop's target (:class:`SlowFrame`), and the clocks that account for them."""

from __future__ import annotations

import os
import time
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import numpy as np

from pipeline.catalogue import RC_ELEMENTS
from pipeline.live.latency import LatencyStats

# Frames slower than this are kept (arrival, latency, phases): the frame loop's own target (p99
# at most 5 ms), so `bench live` can tell when the latency is back under it after a host hold
# and what the worst frame away from the holds was. Bounded: at that target ~1 % of 12,000
# frames a minute at 200 Hz are over it, and a 130 ms hold adds ~40 more.
SLOW_FRAME_MS = 5.0
MAX_SLOW_FRAMES = 10_000


class SlowFrame(NamedTuple):
    """A frame slower than SLOW_FRAME_MS, or skipped: what `bench live` lines up with its probes
    of the cores (the stalls, the host's holds and the recovery after each), and where the
    frame's time went."""

    arrival_s: float  # on the monotonic clock
    latency_ms: float
    skipped: bool
    # ms: queued (arrival to the loop taking it: earlier frames' work, waits); since the
    # previous frame was done, send (handing results to the recorder), wrench_wait and gc
    # (the interpreter's collections); then the live steps' phases (LiveEngine.phases), and cpu
    # (this thread's CPU time in them: far below their sum, the thread was not running).
    phases_ms: dict


class GcClock:
    """The interpreter's time in garbage collections, ns (a ``gc.callbacks`` entry)."""

    def __init__(self) -> None:
        self.total_ns = 0
        self._start = 0

    def __call__(self, phase: str, info: Any) -> None:
        if phase == "start":
            self._start = time.monotonic_ns()
        else:
            self.total_ns += time.monotonic_ns() - self._start


@dataclass
class LiveSummary:
    frames: int = 0
    solved: int = 0
    ahead: int = 0  # solved frames whose matrices the helper built ahead
    helper_late: int = 0  # solved frames whose matrices the helper had not built in time
    skipped: int = 0
    dropped: int = 0
    out_of_order: int = 0
    stalls: int = 0
    latency: LatencyStats = field(default_factory=LatencyStats)
    rss_mb_start: float = 0.0
    rss_mb_end: float = 0.0
    seconds: float = 0.0
    record: str = ""
    source: str = ""
    view_url: str = ""
    scheduling: str = ""  # what realtime.schedule could take: pinned, fifo:P, cpu_latency:US, or normal
    sink: dict = field(default_factory=dict)
    slow_frames: list[SlowFrame] = field(default_factory=list)
    slow_frames_unkept: int = 0  # slow or skipped frames past MAX_SLOW_FRAMES (not in slow_frames)
    fast_max_ms: float = 0.0  # the worst latency of the solved frames not in slow_frames (at most SLOW_FRAME_MS)
    started_s: float = 0.0  # when the loop started, s on the monotonic clock
    typical_phases_ms: dict = field(default_factory=dict)  # a solved frame's mean time per engine phase
    phases_p50_ms: dict = field(default_factory=dict)  # and its median and 99th percentile
    phases_p99_ms: dict = field(default_factory=dict)
    rate_hz: float | None = None  # the stream's frame rate, from its stamps
    decode_errors: dict = field(default_factory=dict)  # topic -> reason -> samples not decoded
    strain: StrainWatch | None = None  # the tendons' peaks and time over their thresholds

    def as_dict(self) -> dict:
        lat = self.latency
        return {"frames": self.frames, "skipped": self.skipped,
                "p50_ms": lat.percentile(50), "p99_ms": lat.percentile(99), "max_ms": lat.max if lat.n else None,
                "rss_mb_start": round(self.rss_mb_start, 1), "rss_mb_end": round(self.rss_mb_end, 1),
                "solved": self.solved, "matrices_ahead": self.ahead, "helper_late": self.helper_late,
                "dropped": self.dropped, "out_of_order": self.out_of_order,
                "stalls": self.stalls, "scheduling": self.scheduling, "seconds": round(self.seconds, 3),
                "recorder_cpu_s": self.sink.get("cpu_s"), "record": self.record, "source": self.source,
                "rate_hz": self.rate_hz, "decode_errors": self.decode_errors,
                "slow_frames_unkept": self.slow_frames_unkept, "phases_p50_ms": self.phases_p50_ms,
                "phases_p99_ms": self.phases_p99_ms,
                "strain": self.strain.as_dict() if self.strain is not None else None}


ZONES = ("safe", "warning", "over")


class StrainWatch:
    """The tendons' state as the session goes, for the status line and the summary: each
    element's peak strain and its time over its threshold, and the frame's most strained element
    against its threshold (its zone: the guidance's when it runs, else by the margin alone).

    Per frame a few operations on rows of eight, into arrays made once (the frame loop's)."""

    def __init__(self, thresholds_pct: np.ndarray, warning_margin_pp: float, max_gap_s: float):
        self.thresholds = np.asarray(thresholds_pct, dtype=float)
        self.warning_margin_pp, self.max_gap_s = warning_margin_pp, max_gap_s
        self.peak = np.full(len(RC_ELEMENTS), np.nan)  # %
        self.over_s = np.zeros(len(RC_ELEMENTS))
        self.any_over_s = 0.0
        self.over = np.zeros(len(RC_ELEMENTS), dtype=bool)  # at the last frame with a strain
        self.t_prev: float | None = None
        self.current: tuple[str, float, str] | None = None  # element, strain %, zone

    def add(self, t_s: float, strain: np.ndarray | None, zone: np.ndarray | None) -> None:
        """A frame's tendon strain (%; NaN when its solve was skipped) and guidance zones (or None)."""
        if strain is None or not np.isfinite(strain).all():
            return
        if self.t_prev is not None and 0 < t_s - self.t_prev <= self.max_gap_s:
            # The time since the last frame counts as the last frame's state (over or not).
            dt = t_s - self.t_prev
            self.over_s += dt * self.over
            self.any_over_s += dt * bool(self.over.any())
        self.t_prev = t_s
        np.fmax(self.peak, strain, out=self.peak)
        np.greater(strain, self.thresholds, out=self.over)
        k = int(np.argmax(strain - self.thresholds))  # the nearest its threshold, or the most over
        if zone is not None and np.isfinite(zone[k]):
            z = int(zone[k])
        else:
            z = 2 if self.over[k] else 1 if self.thresholds[k] - strain[k] < self.warning_margin_pp else 0
        self.current = (RC_ELEMENTS[k], float(strain[k]), ZONES[z])

    def as_dict(self) -> dict:
        return {"threshold_pct": dict(zip(RC_ELEMENTS, self.thresholds.tolist())),
                "peak_strain_pct": {e: (None if np.isnan(v) else round(float(v), 4)) for e, v in zip(RC_ELEMENTS, self.peak)},
                "time_over_s": {e: round(float(v), 3) for e, v in zip(RC_ELEMENTS, self.over_s)},
                "time_over_any_s": round(self.any_over_s, 3)}


def rss_mb(pids: list[int]) -> float:
    """Resident memory of these processes (live mode's: this one, the helper, the recorder), MB."""
    total = 0
    for pid in pids:
        try:
            with open(f"/proc/{pid}/statm") as f:
                total += int(f.read().split()[1])
        except (OSError, ValueError, IndexError):
            pass
    return total * os.sysconf("SC_PAGE_SIZE") / 1e6
