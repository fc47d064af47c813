"""``pipeline live``: samples in, results out within a frame period, recorded as they happen.

Threads and processes:

- the source's thread puts every sample into a bounded queue (:class:`SampleQueue`);
- this process's main thread runs the frame loop (:class:`pipeline.live.engine.LiveEngine`),
  with a helper process building each frame's matrices from its predicted pose;
- the sink process (:mod:`pipeline.live.sink`) records, draws the maps and feeds the viewer.

Overload policy (stated, counted): a frame whose wait in the queue exceeds ``max_lag_ms`` while
a newer frame is waiting is *skipped*: its kinematics, filter and forces still run (the causal
filter needs every sample), its muscle solve and strain do not. The newest frame is always
solved, and so is a frame arriving ``max_lag_ms`` or more after the last solved one, so results
keep coming however far behind the loop is. The catch-up work per skipped frame is a fraction
of a solved one's, so the loop soon gets back to the newest frame and the latency stays bounded
by about ``max_lag_ms`` plus a few frames' work. If even that
falls behind, the queue (``queue_frames``) drops its oldest samples, counted too; memory stays
bounded either way. Both counts are per frame in ``/live/frames`` and in the summary.

A source silent for ``stall_s`` is reported (and again when it resumes); a gap longer than the
session's ``max_gap_s`` restarts the causal filter, whose state would belong to another time.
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

from pipeline import data, model, processes, resources
from pipeline.errors import PipelineError
from pipeline.latency import LatencyStats
from pipeline.robot.channels import EXTERNAL_TORQUE, JOINT_POSITION, WRENCH
from pipeline.robot.session import Session

from . import channels as live_channels
from . import realtime
from .engine import LiveEngine, LiveParams, StageParams

LIVE_VERSION = "1"
RAW_TOPIC = {"joint_states": JOINT_POSITION, "wrench": WRENCH, "state": EXTERNAL_TORQUE}  # by sample kind
SLOW_FRAME_MS = 10.0
MAX_SLOW_FRAMES = 10_000


class SlowFrame(NamedTuple):
    """A frame slower than SLOW_FRAME_MS, or skipped: what `bench live` lines up with its probes
    of the cores, and where the frame's time went."""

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
    started_s: float = 0.0  # when the loop started, s on the monotonic clock
    typical_phases_ms: dict = field(default_factory=dict)  # a solved frame's mean time per engine phase

    def as_dict(self) -> dict:
        lat = self.latency
        return {"frames": self.frames, "skipped": self.skipped,
                "p50_ms": lat.percentile(50), "p99_ms": lat.percentile(99), "max_ms": lat.max if lat.n else None,
                "rss_mb_start": round(self.rss_mb_start, 1), "rss_mb_end": round(self.rss_mb_end, 1),
                "solved": self.solved, "matrices_ahead": self.ahead, "helper_late": self.helper_late, "dropped": self.dropped, "out_of_order": self.out_of_order,
                "stalls": self.stalls, "scheduling": self.scheduling, "seconds": round(self.seconds, 3),
                "recorder_cpu_s": self.sink.get("cpu_s"), "record": self.record, "source": self.source}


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
    """Live mode's version and a digest of its code and of the stages it runs."""
    here = Path(__file__).resolve().parent
    stages_dir = here.parent.parent / "stages"
    files = sorted(here.glob("*.py")) + sorted(stages_dir.glob("*.py")) + sorted((stages_dir / "rmr").glob("*.py"))
    h = hashlib.sha256()
    for f in files:
        h.update(f.name.encode())
        h.update(f.read_bytes())
    return f"{LIVE_VERSION}+{h.hexdigest()[:16]}"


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
    rate_hz = live.rate_hz or source.rate_hz
    tables = resources.provide("strain_tables", meta)
    engine = LiveEngine(meta, stage_params, live, rate_hz, tables)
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
    specs = live_channels.specs(info.coordinates, info.coordinate_units(), fd.actuator_names, fd.n_muscles, rate_hz,
                                tables, stage_params, source.raw_attrs)
    params = {"rate": rate, **engine.provenance_params()}
    digest = params_digest(params)
    version = code_version()  # once: the journal and the finished recording say the same
    live_meta = {"source": source_spec, "rate": repr(rate), "started_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
                 "params": json.dumps(params, sort_keys=True, default=str), "code_version": version,
                 "group_delay_s_at_1hz": repr(engine.group_delay_s)}
    from .sink import SinkConfig, main as sink_main

    config = SinkConfig(record, meta, live_meta, specs, live.flush_s, viewer, live.view_hz, save_view,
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
    # Warm, on the loop's core at its priority, before the first sample: in one run in ten the
    # first frames took 2-3 times their usual time, with no core held.
    if live.rehearse_frames > 0 and not engine.rehearse(live.rehearse_frames):
        event("rehearsal skipped: the session's robot cannot reach its pose")
    stop = threading.Event()
    previous = {sig: signal.signal(sig, lambda *_: stop.set()) for sig in (signal.SIGINT, signal.SIGTERM)}
    # The source's thread needs the interpreter lock for every sample; OpenSim calls keep it,
    # so hand it over at 0.5 ms rather than the default 5 ms (the sample would wait that long).
    switch = sys.getswitchinterval()
    sys.setswitchinterval(0.0005)
    # The frame loop allocates little that lives; a full collection of everything the models
    # and tables allocated would pause it for milliseconds. Frozen, they are never scanned.
    gc.collect()
    gc.freeze()
    gc_clock = GcClock()
    gc.callbacks.append(gc_clock)
    q = SampleQueue(live.queue_frames)
    # Live mode's own processes, both times (not whatever else this process has started).
    live_pids = [os.getpid()] + [p.pid for p in (getattr(engine.worker, "proc", None), sink) if p is not None]
    summary.rss_mb_start = rss_mb(live_pids)
    try:
        _loop(source, q, engine, conn, summary, live, session, stop, duration, on_status, event, gc_clock)
    finally:
        gc.callbacks.remove(gc_clock)
        summary.rss_mb_end = rss_mb(live_pids)
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        sys.setswitchinterval(switch)
        gc.unfreeze()
        unschedule()
        source.close()
        engine.close()
        try:
            conn.send(("end", {"frames": summary.frames, "skipped": summary.skipped, "dropped": summary.dropped,
                               "stopped_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}))
            kind, body = conn.recv() if conn.poll(60) else ("error", {})
            summary.sink = body if isinstance(body, dict) else {}
        except (OSError, EOFError):
            pass
        sink.join(timeout=30)
    if finish:
        from .journal import finish as finish_journal

        event(f"finishing {record}")
        finish_journal(record, version, params, digest)
    if tmp_dir is not None:
        tmp_dir.cleanup()
    return summary


def _loop(source, q: SampleQueue, engine: LiveEngine, conn, summary: LiveSummary, live: LiveParams, session: Session,
          stop: threading.Event, duration: float | None, on_status, event, gc_clock: GcClock) -> None:
    t0_ns = None
    last_stamp: dict[str, int] = {}
    latest_wrench, latest_torque = None, None
    wrenches: collections.deque = collections.deque(maxlen=64)  # received, not yet older than the frames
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
    source.start(q.put)

    def raw(kind: str, stamp: int, values) -> None:
        batch.append(("raw", RAW_TOPIC[kind], stamp - t0_ns, values if kind != "state" else values[7:]))

    clock_offset = None  # stream clock minus arrival clock, from the first stamped sample

    def accept(kind: str, stamp, arrival: int) -> int | None:
        """The sample's stamp if it is in order (a repeated or older stamp is dropped, counted)."""
        nonlocal t0_ns
        if stamp is None:  # LBRState has no header: its arrival, on the stream's clock
            if clock_offset is None:
                return None
            stamp = arrival + clock_offset
        if t0_ns is None:
            t0_ns = stamp
        if stamp <= last_stamp.get(kind, -1) or stamp < t0_ns:
            summary.out_of_order += 1
            return None
        last_stamp[kind] = stamp
        return stamp

    def force_sample(kind: str, stamp: int, values) -> None:
        """A wrench or robot-state sample, in order: kept for the frames it belongs to."""
        nonlocal latest_torque
        if kind == "wrench":
            wrenches.append((stamp, values))
        else:
            latest_torque = values[7:]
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
        # Zenoh may deliver first, waits for its own frame).
        while len(wrenches) > 1 and wrenches[1][0] <= stamp:
            wrenches.popleft()
        if wrenches and wrenches[0][0] <= stamp:
            latest_wrench = wrenches[0][1]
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
        if (latency > SLOW_FRAME_MS or not solve) and len(summary.slow_frames) < MAX_SLOW_FRAMES:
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
                       "queue": waiting})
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
