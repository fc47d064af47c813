"""What waits between the source's threads and the frame loop: the samples (:class:`SampleQueue`),
the force samples ahead of their frames (:class:`ForceSamples`) and the samples that did not
decode (:class:`DecodeErrorReport`). All bounded, all counted."""

from __future__ import annotations

import collections
import threading
import time
from typing import Any

import numpy as np

from pipeline.kernels.forces import align_wrench

# A queued sample: (kind, stamp ns or None, values, arrival ns on the monotonic clock).
Sample = tuple[str, Any, np.ndarray, int]


class SampleQueue:
    """A bounded FIFO between the source's thread and the frame loop. When full, the oldest
    sample goes (kept aside, so that the recording still has it, and counted)."""

    def __init__(self, max_frames: int):
        # About three samples (joints, wrench, state) per frame.
        self.max_items = 3 * max_frames
        self.items: collections.deque[Sample] = collections.deque()
        self.dropped: list[Sample] = []
        self.dropped_frames = 0
        self.frames = 0  # joint samples queued: the frames waiting (counted, not scanned for)
        self.cond = threading.Condition()
        self.last_arrival = time.monotonic_ns()

    def put(self, kind: str, stamp_ns: Any, values: Any, arrival_ns: int) -> None:
        with self.cond:
            self.items.append((kind, stamp_ns, np.asarray(values, dtype=float), arrival_ns))
            self.frames += kind == "joint_states"
            self.last_arrival = arrival_ns
            while len(self.items) > self.max_items:
                old = self.items.popleft()
                self.dropped.append(old)
                if old[0] == "joint_states":
                    self.dropped_frames += 1
                    self.frames -= 1
            self.cond.notify()

    def get(self, timeout: float) -> Sample | None:
        with self.cond:
            if not self.items:
                self.cond.wait(timeout)
            if not self.items:
                return None
            item = self.items.popleft()
            self.frames -= item[0] == "joint_states"
            return item

    def resize(self, max_frames: int) -> None:
        """A new bound (the stream's rate known); a shorter queue drops its oldest at the next put."""
        with self.cond:
            self.max_items = 3 * max_frames

    def joint_stamps(self, n: int) -> list[tuple[int, int]] | None:
        """(stamp, arrival) of the first ``n`` joint samples waiting, or None while fewer wait."""
        with self.cond:
            if self.frames < n:
                return None
            out = [(i[1], i[3]) for i in self.items if i[0] == "joint_states"]
            return out[:n] if len(out) >= n else None

    def take_dropped(self) -> list[Sample]:
        with self.cond:
            out, self.dropped = self.dropped, []
            return out

    def joint_frames_waiting(self) -> int:
        return self.frames

    def wait_for_wrench(self, stamp_ns: int, timeout_s: float) -> None:
        """Until a wrench sample of at least ``stamp_ns`` is queued, or the time is up."""
        deadline = time.monotonic() + timeout_s
        with self.cond:
            while not any(i[0] == "wrench" and i[1] >= stamp_ns for i in self.items):
                left = deadline - time.monotonic()
                if left <= 0:
                    return
                self.cond.wait(left)

    def pop_force_samples(self) -> list[Sample]:
        """The queued wrench and state samples (they precede the next frames in time order)."""
        with self.cond:
            keep: collections.deque[Sample] = collections.deque()
            out: list[Sample] = []
            for item in self.items:
                (keep if item[0] == "joint_states" else out).append(item)
            self.items = keep
            return out

    def __len__(self) -> int:
        return len(self.items)


class ForceSamples:
    """Wrench or robot-state samples received ahead of the frames they belong to; each frame
    takes the one :func:`pipeline.kernels.forces.align_wrench` picks, the rule offline uses too:
    the latest not newer than its stamp (plus ``ahead_ns``). Unlike offline, a frame older than
    every sample received so far takes none (None: the first frames) or the previous frame's:
    live mode uses no sample before it has arrived. In a backlog, taking a frame's own wrench
    from the queue takes the later frames' samples with it; they wait here for their frames
    rather than be used at once. Bounded as the sample queue is (``maxlen``): samples beyond it
    belong to frames the queue dropped."""

    def __init__(self, maxlen: int):
        self.items: collections.deque[tuple[int, np.ndarray]] = collections.deque(maxlen=maxlen)
        self.value: np.ndarray | None = None  # the last frame's (kept while no sample is old enough for a frame)

    def add(self, stamp_ns: int, values: np.ndarray) -> None:
        self.items.append((stamp_ns, values))

    def at(self, stamp_ns: int, ahead_ns: int = 0) -> np.ndarray | None:
        limit = stamp_ns + ahead_ns
        items = self.items
        if items and items[0][0] <= limit:
            stamps = np.fromiter((s for s, _ in items), dtype=np.int64, count=len(items))
            latest = int(align_wrench(np.array([limit], dtype=np.int64), stamps, np.arange(len(items)))[0])
            for _ in range(latest):  # the older ones belong to frames already done
                items.popleft()
            self.value = items[0][1]
        return self.value


class DecodeErrorReport:
    """Samples that did not decode, by topic and reason: counted as they come (from the source's
    threads), reported at most once per ``interval_s`` per topic with the count since the last
    report (the first at once)."""

    def __init__(self, interval_s: float = 1.0):
        self.interval_ns = int(interval_s * 1e9)
        self.lock = threading.Lock()
        self.totals: dict[tuple[str, str], int] = {}
        self._pending: dict[str, dict[str, list]] = {}  # topic -> reason -> [count, last text, last arrival]
        self._last_report: dict[str, int] = {}
        self.waiting = False  # anything not reported yet (read without the lock: a hint)

    def add(self, topic: str, reason: str, text: str, arrival_ns: int) -> None:
        with self.lock:
            self.totals[(topic, reason)] = self.totals.get((topic, reason), 0) + 1
            row = self._pending.setdefault(topic, {}).setdefault(reason, [0, "", 0])
            row[0] += 1
            row[1], row[2] = text, arrival_ns
            self.waiting = True

    def due(self, now_ns: int, force: bool = False) -> list[tuple[str, str, int, str, int]]:
        """(topic, reason, count since the last report, latest message, its arrival) of each
        topic whose last report is ``interval_s`` old (or that has none; all with ``force``)."""
        if not self.waiting:
            return []
        out = []
        with self.lock:
            for topic in list(self._pending):
                last = self._last_report.get(topic)
                if not force and last is not None and now_ns - last < self.interval_ns:
                    continue
                for reason, (count, text, arrival) in self._pending.pop(topic).items():
                    out.append((topic, reason, count, text, arrival))
                self._last_report[topic] = now_ns
            self.waiting = bool(self._pending)
        return out

    def by_topic(self) -> dict[str, dict[str, int]]:
        with self.lock:
            out: dict[str, dict[str, int]] = {}
            for (topic, reason), n in sorted(self.totals.items()):
                out.setdefault(topic, {})[reason] = n
            return out
