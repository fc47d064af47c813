"""``pipeline live``: samples in, results out within a frame period, recorded as they happen.

Threads and processes:

- the source's thread puts every sample into a bounded queue (:class:`SampleQueue`);
- this process's main thread runs the frame loop (:class:`pipeline.live.engine.LiveEngine`),
  with a helper process building each frame's matrices from its predicted pose;
- the sink process (:mod:`pipeline.live.sink`) records, draws the maps and feeds the viewer.

Catch-up, then overload (stated, counted): a backlog (the machine held this process, the
frames queued meanwhile) is worked off at full speed, every frame solved, in order, its latency
from its own arrival recorded as any other's: at ~2 ms of work per 5-10 ms frame the loop gains
3-8 ms a frame on the newest. Only a frame whose wait in the queue exceeds ``max_lag_ms`` (the
lag budget) while a newer frame is waiting is *skipped*: its kinematics, filter and forces
still run (the estimator needs every sample), its muscle solve and strain do not. The
newest frame is always solved, and so is a frame arriving ``max_lag_ms`` or more after the last
solved one, so results keep coming however far behind the loop is. The work per skipped frame
is a fraction of a solved one's, so the loop soon gets back to the newest frame and the latency
stays bounded by about ``max_lag_ms`` plus a few frames' work. If even that falls behind, the
queue (``queue_frames``) drops its oldest samples, counted too; memory stays bounded either
way. Both counts are per frame in ``/live/frames`` and in the summary. Force samples taken
from the queue ahead of their frames (with a frame's own wrench) wait for their frames: a
frame in a backlog gets its own wrench and torques, not the newest.

A source silent for ``stall_s`` is reported (and again when it resumes); a gap longer than the
session's ``max_gap_s`` restarts the estimator, whose state would belong to another time.

The frame rate is the stream's own (:mod:`.rate`): a replay's from its stamps at once; a robot's
from its first joint_states stamps, which wait in the queue meanwhile (0.15 s at 100 Hz). Only
then are the filter designed, the recording's channels opened (they carry the rate) and the
rehearsal run, and the frames processed, the waiting ones first.

A sample that does not decode is counted by topic and reason, reported on the console within a
second (``warning: ...``, at most once a second per topic, with the count since the last), and
recorded in ``/live/decode_errors``.
"""

from __future__ import annotations

import collections
import gc
import hashlib
import json
import os
import signal
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, NamedTuple

import numpy as np

from pipeline import codeversion, data, model, processes, resources
from pipeline.errors import PipelineError
from pipeline.latency import LatencyStats
from pipeline.robot.channels import EXTERNAL_TORQUE, JOINT_POSITION, WRENCH
from pipeline.robot.session import Session

from . import channels as live_channels
from . import rate as stream_rate
from . import realtime
from .engine import LiveEngine, LiveParams, StageParams
from .ros2_messages import REASONS

LIVE_VERSION = "1"
RAW_TOPIC = {"joint_states": JOINT_POSITION, "wrench": WRENCH, "state": EXTERNAL_TORQUE}  # by sample kind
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
    # (the interpreter's collections); then the engine's PHASES, and cpu (this thread's CPU
    # time in them: far below their sum, the thread was not running).
    phases_ms: dict


class SampleQueue:
    """A bounded FIFO between the source's thread and the frame loop. When full, the oldest
    sample goes (kept aside, so that the recording still has it, and counted)."""

    def __init__(self, max_frames: int):
        # About three samples (joints, wrench, state) per frame.
        self.max_items = 3 * max_frames
        self.items: collections.deque = collections.deque()
        self.dropped: list = []
        self.dropped_frames = 0
        self.frames = 0  # joint samples queued: the frames waiting (counted, not scanned for)
        self.cond = threading.Condition()
        self.last_arrival = time.monotonic_ns()

    def put(self, kind: str, stamp_ns, values, arrival_ns: int) -> None:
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

    def get(self, timeout: float):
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

    def take_dropped(self) -> list:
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

    def pop_force_samples(self) -> list:
        """The queued wrench and state samples (they precede the next frames in time order)."""
        with self.cond:
            keep, out = collections.deque(), []
            for item in self.items:
                (keep if item[0] == "joint_states" else out).append(item)
            self.items = keep
            return out

    def __len__(self) -> int:
        return len(self.items)


class ForceSamples:
    """Wrench or robot-state samples received ahead of the frames they belong to; each frame
    takes the latest not newer than its stamp (plus ``ahead_ns``). In a backlog, taking a
    frame's own wrench from the queue takes the later frames' samples with it; they wait here
    for their frames rather than be used at once. Bounded as the sample queue is (``maxlen``):
    samples beyond it belong to frames the queue dropped."""

    def __init__(self, maxlen: int):
        self.items: collections.deque = collections.deque(maxlen=maxlen)
        self.value = None  # the last frame's (kept while no sample is old enough for a frame)

    def add(self, stamp_ns: int, values) -> None:
        self.items.append((stamp_ns, values))

    def at(self, stamp_ns: int, ahead_ns: int = 0):
        limit = stamp_ns + ahead_ns
        items = self.items
        while len(items) > 1 and items[1][0] <= limit:
            items.popleft()
        if items and items[0][0] <= limit:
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


class GcClock:
    """The interpreter's time in garbage collections, ns (a ``gc.callbacks`` entry)."""

    def __init__(self):
        self.total_ns = 0
        self._start = 0

    def __call__(self, phase: str, info) -> None:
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
    rate_hz: float | None = None  # the stream's frame rate, from its stamps
    decode_errors: dict = field(default_factory=dict)  # topic -> reason -> samples not decoded

    def as_dict(self) -> dict:
        lat = self.latency
        return {"frames": self.frames, "skipped": self.skipped,
                "p50_ms": lat.percentile(50), "p99_ms": lat.percentile(99), "max_ms": lat.max if lat.n else None,
                "rss_mb_start": round(self.rss_mb_start, 1), "rss_mb_end": round(self.rss_mb_end, 1),
                "solved": self.solved, "matrices_ahead": self.ahead, "helper_late": self.helper_late, "dropped": self.dropped, "out_of_order": self.out_of_order,
                "stalls": self.stalls, "scheduling": self.scheduling, "seconds": round(self.seconds, 3),
                "recorder_cpu_s": self.sink.get("cpu_s"), "record": self.record, "source": self.source,
                "rate_hz": self.rate_hz, "decode_errors": self.decode_errors,
                "slow_frames_unkept": self.slow_frames_unkept}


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


def params_digest(params: dict) -> str:
    """The digest of live mode's parameters, as provenance records it."""
    return hashlib.sha256(json.dumps(params, sort_keys=True, default=str).encode()).hexdigest()[:16]


def code_version() -> str:
    """Live mode's version and a digest of its code: this module and every project module it
    imports, the stages' frame code included (as a stage's code version is made)."""
    return f"{LIVE_VERSION}+{codeversion.digest(__name__)}"


def run_live(source_spec: str, *, session: Session | None = None, record: Path | None = None, viewer: str = "none",
             rate: float = 1.0, duration: float | None = None, live: LiveParams = LiveParams(),
             stage_params: StageParams = StageParams(), finish: bool = True, save_view: Path | None = None,
             on_status: Callable[[dict], None] | None = None, on_event: Callable[[str], None] | None = None) -> LiveSummary:
    """Run a live session until the source ends, ``duration`` passes, or SIGINT/SIGTERM."""
    from .sources import open_source

    if viewer not in ("spawn", "web", "none"):
        raise PipelineError(f"option --viewer {viewer}: expected spawn, web or none")
    stage_params.check()
    if record is not None and Path(record).exists():  # before seconds of model loading, not after
        raise PipelineError(f"option --record {record}: the file exists (a recording is never overwritten)")
    event = on_event or (lambda text: None)
    trial = record.stem if record else "live"
    source = open_source(source_spec, session, rate, duration, live.rate_hz, trial)
    meta = dict(source.meta)
    if "model_sha256" not in meta:
        meta["model_sha256"] = model.sha256_file(data.path(meta["model_file"]))
    session = Session.from_dict(json.loads(meta["session"]))
    tables = resources.provide("strain_tables", meta)
    engine = LiveEngine(meta, stage_params, live, source.rate_hz, tables)  # a robot's rate: from its stamps
    engine.set_topics(WRENCH in source.raw_attrs, EXTERNAL_TORQUE in source.raw_attrs)
    summary = LiveSummary(source=source_spec)
    tmp_dir = None
    if record is None:
        tmp_dir = tempfile.TemporaryDirectory(prefix="pipeline-live-")
        record = Path(tmp_dir.name) / "live.mcap"
        finish = False
    record = Path(record)
    summary.record = str(record)
    fd = engine.fd
    info = model.info(data.path(meta["model_file"]))
    version = code_version()  # once: the journal and the finished recording say the same
    errors = DecodeErrorReport() if hasattr(source, "decode_errors") else None
    decoded_topics = (session.joint_states_topic, session.wrench_topic, session.state_topic) if errors else ()
    from .sink import SinkConfig, main as sink_main

    # The journal's channels and metadata wait for the stream's rate (``opened`` below).
    config = SinkConfig(record, meta, None, None, live.flush_s, viewer, live.view_hz, save_view,
                        info.coordinates, fd.actuator_names, fd.n_muscles, stage_params.strain.path_model,
                        stage_params.maps.rate_hz, tuple(stage_params.maps.threshold_pct), dict(meta),
                        live.recorder_nice, live.recorder_every_ms / 1e3)
    ctx = processes.context()
    conn, child = ctx.Pipe()
    sink = processes.start(sink_main, child, config, name="live-sink")
    child.close()
    try:
        kind, body = conn.recv() if conn.poll(120) else ("error", "no reply in 120 s")
    except EOFError:
        kind, body = "error", "it exited"
    if kind != "ready":
        engine.close()
        sink.join(timeout=5)
        raise PipelineError(f"live mode: the recorder could not start ({body})")
    summary.view_url = body or ""
    if summary.view_url:
        event(f"viewer: {summary.view_url}")

    unschedule, summary.scheduling = realtime.schedule(live, getattr(engine.worker, "proc", None), sink)
    q = SampleQueue(_queue_frames(live, max(stream_rate.STACK_RATES_HZ)))  # until the rate is known
    opened: dict = {}

    def open_recording(rate_hz: float, told_by: str) -> None:
        """The stream's rate is known: filter designed for it, channels opened with it,
        rehearsal at it."""
        if engine.rate_hz != rate_hz:
            engine.design(rate_hz)
        if getattr(source, "rate_hz", None) != rate_hz and hasattr(source, "describe"):
            source.describe(rate_hz)
        summary.rate_hz = rate_hz
        q.resize(_queue_frames(live, rate_hz))
        specs = live_channels.specs(info.coordinates, info.coordinate_units(), fd.actuator_names, fd.n_muscles,
                                    rate_hz, tables, stage_params, source.raw_attrs, decoded_topics, REASONS)
        params = {"rate": rate, **engine.provenance_params()}
        live_meta = {"source": source_spec, "rate": repr(rate), "rate_hz": repr(rate_hz), "rate_from": told_by,
                     "started_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
                     "params": json.dumps(params, sort_keys=True, default=str), "code_version": version,
                     "group_delay_s_at_1hz": repr(engine.group_delay_s), "estimator": engine.filter.describe()}
        conn.send(("open", (specs, live_meta)))
        opened.update(params=params, digest=params_digest(params))
        event(f"rate {rate_hz:g} Hz ({told_by}); kinematics: {engine.filter.describe()}")
        # Warm, on the loop's core at its priority, before the first frame: in one run in ten
        # the first frames took 2-3 times their usual time, with no core held.
        if live.rehearse_frames > 0 and not engine.rehearse(live.rehearse_frames):
            event("rehearsal skipped: the session's robot cannot reach its pose")
        # And the recorder: its journal open and its first maps done (on the helper's core)
        # before the frames come, not while the first of them do.
        try:
            reply = conn.recv() if conn.poll(60) else ("error", "no reply in 60 s")
        except EOFError:
            reply = ("error", "it exited")
        if reply[0] != "opened":
            raise PipelineError(f"live mode: the recorder could not open {record} ({reply[1]})")

    stop = threading.Event()
    previous = {sig: signal.signal(sig, lambda *_: stop.set()) for sig in (signal.SIGINT, signal.SIGTERM)}
    switch = sys.getswitchinterval()
    try:
        if source.rate_hz is not None:
            open_recording(source.rate_hz, f"the stamps of {source.path.name}")
        # The source's thread needs the interpreter lock for every sample; OpenSim calls keep it,
        # so hand it over at 0.5 ms rather than the default 5 ms (the sample would wait that long).
        sys.setswitchinterval(0.0005)
        # The frame loop allocates little that lives; a full collection of everything the models
        # and tables allocated would pause it for milliseconds. Frozen, they are never scanned.
        gc.collect()
        gc.freeze()
        gc_clock = GcClock()
        gc.callbacks.append(gc_clock)
        # Live mode's own processes, both times (not whatever else this process has started).
        live_pids = [os.getpid()] + [p.pid for p in (getattr(engine.worker, "proc", None), sink) if p is not None]
        summary.rss_mb_start = rss_mb(live_pids)
        try:
            _loop(source, q, engine, conn, summary, live, session, stop, duration, on_status, event, gc_clock,
                  errors, decoded_topics, open_recording)
        finally:
            gc.callbacks.remove(gc_clock)
            summary.rss_mb_end = rss_mb(live_pids)
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        sys.setswitchinterval(switch)
        gc.unfreeze()
        unschedule()
        source.close()
        engine.close()
        if errors is not None:
            summary.decode_errors = errors.by_topic()
        try:
            conn.send(("end", {"frames": summary.frames, "skipped": summary.skipped, "dropped": summary.dropped,
                               "decode_errors": json.dumps(summary.decode_errors),
                               "stopped_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}))
            kind, body = conn.recv() if conn.poll(60) else ("error", {})
            summary.sink = body if isinstance(body, dict) else {}
        except (OSError, EOFError):
            pass
        sink.join(timeout=30)
    if not opened:
        event(f"no joint_states from {source_spec}: the stream's rate never showed, nothing was recorded")
    elif finish:
        from .journal import finish as finish_journal

        event(f"finishing {record}")
        finish_journal(record, version, opened["params"], opened["digest"])
    if tmp_dir is not None:
        tmp_dir.cleanup()
    return summary


def _queue_frames(live: LiveParams, rate_hz: float) -> int:
    return live.queue_frames or max(1, int(round(live.queue_s * rate_hz)))


def _loop(source, q: SampleQueue, engine: LiveEngine, conn, summary: LiveSummary, live: LiveParams, session: Session,
          stop: threading.Event, duration: float | None, on_status, event, gc_clock: GcClock,
          errors: DecodeErrorReport | None = None, decoded_topics: tuple[str, ...] = (),
          open_recording: Callable[[float, str], None] | None = None) -> None:
    t0_ns = None
    last_stamp: dict[str, int] = {}
    # Received, not yet older than the frames. Bounded as the queue (its bound before the rate
    # is known is for the fastest rate): a backlog's wrench samples are popped from the queue
    # together, and a shorter bound (64, before) lost those of the backlog's first frames.
    wrenches, torques = ForceSamples(q.max_items), ForceSamples(q.max_items)
    last_frame_stamp = None
    pending_gap = 0.0
    batch: list = []
    silent_since = None
    wrench_expected = WRENCH in source.raw_attrs
    max_gap_ns = session.max_gap_s * 1e9
    max_lag_ns = live.max_lag_ms * 1e6
    started = summary.started_s = time.monotonic()
    last_status = started
    dropped_reported = 0
    last_solve_arrival = 0
    # Since the previous frame was done: ns sending to the recorder and waiting for a wrench,
    # and the collections' total then (a slow frame's account of where its time went).
    sent_ns, wrench_wait_ns, prev_gc_ns = 0, 0, 0
    error_rows: list = []  # /live/decode_errors rows (arrival, topic, count, reason) not yet written
    configured = (("the session's rate_hz", session.rate_hz), ("live.rate_hz", live.rate_hz))
    if errors is not None:
        source.start(q.put, errors.add)
    else:
        source.start(q.put)

    def report_errors(force: bool = False) -> None:
        for topic, reason, count, text, arrival in errors.due(time.monotonic_ns(), force):
            total = errors.totals[(topic, reason)]
            event(f"warning: {count} sample{'s' if count != 1 else ''} not decoded ({reason}; {total} in all): {text}")
            index = decoded_topics.index(topic) if topic in decoded_topics else -1
            error_rows.append((arrival, index, count, REASONS.index(reason)))
        if error_rows and engine.rate_hz is not None and t0_ns is not None and clock_offset is not None:
            for arrival, index, count, reason in error_rows:
                batch.append(("raw", live_channels.DECODE_ERRORS, max(0, arrival + clock_offset - t0_ns),
                              np.array([index, count, reason], dtype=float)))
            error_rows.clear()

    def raw(kind: str, stamp: int, values) -> None:
        batch.append(("raw", RAW_TOPIC[kind], stamp - t0_ns, values if kind != "state" else values[7:]))

    clock_offset = None  # stream clock minus arrival clock, from the first stamped sample
    state_by_arrival = False  # robot-state samples stamped by their arrival (no header), not by the robot

    def accept(kind: str, stamp, arrival: int) -> int | None:
        """The sample's stamp if it is in order (a repeated or older stamp is dropped, counted)."""
        nonlocal t0_ns, state_by_arrival
        if stamp is None:  # LBRState has no header: its arrival, on the stream's clock
            if clock_offset is None:
                return None
            stamp = arrival + clock_offset
            state_by_arrival = True
        if t0_ns is None:
            t0_ns = stamp
        if stamp <= last_stamp.get(kind, -1) or stamp < t0_ns:
            summary.out_of_order += 1
            return None
        last_stamp[kind] = stamp
        return stamp

    def force_sample(kind: str, stamp: int, values) -> None:
        """A wrench or robot-state sample, in order: kept for the frames it belongs to."""
        (wrenches if kind == "wrench" else torques).add(stamp, values if kind == "wrench" else values[7:])
        raw(kind, stamp, values)

    stopping = False
    pull = getattr(source, "pull", None)  # a replay is pulled here; a robot pushes from its thread
    while True:
        if not stopping and (stop.is_set() or (duration is not None and source.kind != "replay"
                                               and time.monotonic() - started > duration)):
            # A clean stop: no new samples, but what has arrived is still processed (the queue
            # is bounded, so this ends). A replay stops by itself at its duration.
            stopping = True
            source.close()
        if errors is not None and (errors.waiting or error_rows):
            report_errors()
        if engine.rate_hz is None:
            # The stream's rate from its first stamps; its samples wait in the queue meanwhile.
            first = q.joint_stamps(stream_rate.FIRST_SAMPLES)
            if first is not None:
                topic = session.joint_states_topic
                rate_hz = stream_rate.recognise([t for t, _ in first], topic, configured)
                # The stream's clock from its first frame: an LBRState (no stamp) queued before
                # it is placed by its arrival, not dropped.
                clock_offset = first[0][0] - first[0][1]
                open_recording(rate_hz, f"{len(first)} stamps of {topic}")
                started = summary.started_s = time.monotonic()
            elif stopping:
                break
            else:
                time.sleep(0.005)
                continue
        if pull is not None:
            for sample in pull(time.monotonic_ns()):
                q.put(*sample)
            item = q.get(timeout=0)
            if item is None and not source.finished.is_set():
                due = source.next_due_ns()
                wait = 0.1 if due is None else min(max(due - time.monotonic_ns(), 0) / 1e9, 0.1)
                time.sleep(wait)
        else:
            item = q.get(timeout=min(live.stall_s, 0.1))
        now = time.monotonic()
        if item is None:
            if stopping or (source.finished.is_set() and len(q) == 0):
                break
            if silent_since is None and (time.monotonic_ns() - q.last_arrival) / 1e9 >= live.stall_s and t0_ns is not None:
                silent_since = now
                summary.stalls += 1
                event(f"source silent for {live.stall_s:g} s")
            sent_ns += _flush(conn, batch)
            continue
        if silent_since is not None:
            event(f"source resumed after {now - silent_since + live.stall_s:.1f} s")
            silent_since = None
        for old in q.take_dropped():
            stamp = accept(old[0], old[1], old[3])
            if stamp is not None:
                raw(old[0], stamp, old[2])
        dropped_now = q.dropped_frames - dropped_reported
        kind, stamp, values, arrival = item
        if clock_offset is None and stamp is not None:
            clock_offset = stamp - arrival
        stamp = accept(kind, stamp, arrival)
        if stamp is None:
            continue
        if kind != "joint_states":
            force_sample(kind, stamp, values)
            continue
        # A joint frame. Its own wrench sample may be a moment behind it.
        if wrench_expected and last_stamp.get("wrench", -1) < stamp:
            wait_start = time.monotonic_ns()
            q.wait_for_wrench(stamp, live.wrench_wait_ms / 1e3)
            wrench_wait_ns += time.monotonic_ns() - wait_start
            for f_kind, f_stamp, f_values, f_arrival in q.pop_force_samples():
                f_stamp = accept(f_kind, f_stamp, f_arrival)
                if f_stamp is not None:
                    force_sample(f_kind, f_stamp, f_values)
        # The frame's wrench: the latest sample not newer than the frame (a newer one, which
        # Zenoh may deliver first, or a backlog's, waits for its own frame). Over Zenoh the robot
        # state's stamp is its arrival (no header): one stamped up to half a frame after the
        # frame is the same controller cycle's (taken, as the latest received was before); the
        # next cycle's, popped with a backlog's wrenches, is a frame period on and waits.
        latest_wrench = wrenches.at(stamp)
        latest_torque = torques.at(stamp, int(0.5e9 / engine.rate_hz) if state_by_arrival else 0)
        raw(kind, stamp, values)
        if last_frame_stamp is not None and stamp - last_frame_stamp > max_gap_ns:
            pending_gap = (stamp - last_frame_stamp) / 1e9
            engine.restart()
        last_frame_stamp = stamp
        start_ns = time.monotonic_ns()
        waited = start_ns - arrival
        waiting = q.joint_frames_waiting()
        # Skip the solve of a frame that waited too long while newer ones wait, unless no frame
        # was solved for max_lag_ms: results keep coming even when the queue never empties.
        solve = waiting == 0 or waited <= max_lag_ns or arrival - last_solve_arrival >= max_lag_ns
        t_s = (stamp - t0_ns) / 1e9
        cpu_start = time.thread_time_ns()
        result = engine.frame(t_s, values, latest_wrench, latest_torque, solve=solve)
        done_ns = time.monotonic_ns()
        cpu_ns = time.thread_time_ns() - cpu_start
        latency = (done_ns - arrival) / 1e6
        summary.frames += 1
        if solve:
            last_solve_arrival = arrival
            summary.solved += 1
            summary.ahead += int(result.ahead)
            summary.helper_late += int(result.helper_late)
            summary.latency.add(latency)
        else:
            summary.skipped += 1
        slow = latency > SLOW_FRAME_MS or not solve
        if not slow:
            summary.fast_max_ms = max(summary.fast_max_ms, latency)
        elif len(summary.slow_frames) >= MAX_SLOW_FRAMES:
            summary.slow_frames_unkept += 1
        else:
            phases = {"queued": waited / 1e6, "send": sent_ns / 1e6, "wrench_wait": wrench_wait_ns / 1e6,
                      "gc": (gc_clock.total_ns - prev_gc_ns) / 1e6}
            phases = {k: round(v, 3) for k, v in phases.items()}
            summary.slow_frames.append(SlowFrame(arrival / 1e9, latency, not solve,
                                                 {**phases, **engine.phases_ms(), "cpu": round(cpu_ns / 1e6, 3)}))
        sent_ns, wrench_wait_ns, prev_gc_ns = 0, 0, gc_clock.total_ns
        summary.dropped = q.dropped_frames
        stats = np.array([latency, waited / 1e6, waiting, 0.0 if solve else 1.0, dropped_now, pending_gap,
                          1.0 if result.ahead else 0.0, engine.prediction_error if result.ahead else np.nan,
                          1.0 if result.helper_late else 0.0])
        dropped_reported = q.dropped_frames
        pending_gap = 0.0
        batch.append(("frame", stamp - t0_ns, result, stats))
        if len(q) == 0 or len(batch) >= 40:
            sent_ns += _flush(conn, batch)
        if on_status is not None and now - last_status > 0.25:
            last_status = now
            on_status({"t": t_s, "frames": summary.frames, "skipped": summary.skipped, "latency_ms": latency,
                       "queue": waiting, "rate_hz": engine.rate_hz,
                       "decode_errors": sum(errors.totals.values()) if errors is not None else 0})
    if errors is not None:
        report_errors(force=True)  # what came since the last report, before the recording closes
    _flush(conn, batch)
    summary.seconds = time.monotonic() - started
    summary.typical_phases_ms = engine.typical_phases_ms()


def _flush(conn, batch: list) -> int:
    """Send the batch to the recorder; the ns it took (a full pipe blocks)."""
    if not batch:
        return 0
    start = time.monotonic_ns()
    conn.send(("batch", list(batch)))
    batch.clear()
    return time.monotonic_ns() - start
