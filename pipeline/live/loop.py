"""The frame loop: samples from the queue, in order, to frames for the engine and batches for
the recorder (:class:`FrameLoop`; the policies it carries out are :mod:`.runner`'s docstring's).

Each pass of :meth:`FrameLoop.step` takes one sample: a force sample is kept for the frames it
belongs to (:meth:`~FrameLoop.force_sample`), a joint sample is a frame
(:meth:`~FrameLoop.frame`): its own wrench and torques, a gap's restart, the overload policy's
solve-or-skip, the engine, the frame's account (latency, phases, counts), its batch item.
"""

from __future__ import annotations

import threading
import time
from typing import Any, Callable, Protocol

import numpy as np

from pipeline import catalogue
from pipeline.robot.session import Session

from pipeline.robot import rate as stream_rate
from pipeline.live.engine import LiveEngine, LiveParams
from pipeline.live.queues import DecodeErrorReport, ForceSamples, Sample, SampleQueue
from pipeline.live.ros2_messages import REASONS
from pipeline.live.summary import MAX_SLOW_FRAMES, SLOW_FRAME_MS, GcClock, LiveSummary, SlowFrame

RAW_TOPIC = {"joint_states": catalogue.JOINT_POSITION.topic, "wrench": catalogue.WRENCH.topic,
             "state": catalogue.EXTERNAL_TORQUE.topic}  # by sample kind
DECODE_ERRORS = catalogue.DECODE_ERRORS.topic
COMMAND = catalogue.GUIDANCE_COMMAND.topic
BATCH_FRAMES = 40  # a batch goes to the recorder when the queue is empty or it holds this many items
STATUS_S = 1.0  # the status line's period (s): a person reads it, once a second is enough
STRAIN, ZONE = catalogue.TENDON_STRAIN.topic, catalogue.GUIDANCE_ZONE.topic


class Recorder(Protocol):
    """Where the loop's batches go (:class:`pipeline.live.recorder.RecorderClient`)."""

    def post(self, batch: list) -> int: ...  # sends the batch (and empties it); the ns it took


class FrameLoop:
    """One session's frame loop (see the module's docstring): :meth:`run` until the source ends,
    ``duration`` passes or ``stop`` is set."""

    def __init__(self, source: Any, q: SampleQueue, engine: LiveEngine, recorder: Recorder, summary: LiveSummary,
                 live: LiveParams, session: Session, stop: threading.Event, duration: float | None,
                 on_status: Callable[[dict], None] | None, event: Callable[[str], None], gc_clock: GcClock,
                 errors: DecodeErrorReport | None = None, decoded_topics: tuple[str, ...] = (),
                 open_recording: Callable[[float, str], None] | None = None, commander: Any = None):
        self.source, self.q, self.engine, self.recorder, self.summary = source, q, engine, recorder, summary
        self.live, self.session, self.stop, self.duration = live, session, stop, duration
        self.on_status, self.event, self.gc_clock = on_status, event, gc_clock
        self.errors, self.decoded_topics, self.open_recording = errors, decoded_topics, open_recording
        self.commander = commander  # pipeline.live.commands.Commander (--guide advise|wrench), or None
        self.last_command_t = -1
        self.t0_ns: int | None = None  # the stream's first stamp: recording time 0
        self.last_stamp: dict[str, int] = {}
        # Received, not yet older than the frames. Bounded as the queue (its bound before the rate
        # is known is for the fastest rate): a backlog's wrench samples are popped from the queue
        # together, and a shorter bound (64, before) lost those of the backlog's first frames.
        self.wrenches, self.torques = ForceSamples(q.max_items), ForceSamples(q.max_items)
        self.last_frame_stamp: int | None = None
        self.pending_gap = 0.0
        self.batch: list = []
        self.silent_since: float | None = None
        self.wrench_expected = catalogue.WRENCH.topic in source.raw_attrs
        self.max_gap_ns = session.max_gap_s * 1e9
        self.max_lag_ns = live.max_lag_ms * 1e6
        self.started = summary.started_s = time.monotonic()
        self.last_status = self.started
        self.dropped_reported = 0
        self.last_solve_arrival = 0
        # Since the previous frame was done: ns sending to the recorder and waiting for a wrench,
        # and the collections' total then (a slow frame's account of where its time went).
        self.sent_ns, self.wrench_wait_ns, self.prev_gc_ns = 0, 0, 0
        self.error_rows: list[tuple[int, int, int, int]] = []  # decode errors (arrival, topic, count, reason) not yet written
        self.configured = (("the session's rate_hz", session.rate_hz), ("live.rate_hz", live.rate_hz))
        self.clock_offset: int | None = None  # stream clock minus arrival clock, from the latest joint sample
        self.state_by_arrival = False  # robot-state samples stamped by their arrival (no header), not by the robot
        self.stopping = False
        self.pull = getattr(source, "pull", None)  # a replay is pulled here; a robot pushes from its thread

    # -- the loop ----------------------------------------------------------------------------

    def run(self) -> None:
        if self.errors is not None:
            self.source.start(self.q.put, self.errors.add)
        else:
            self.source.start(self.q.put)
        commander = self.commander
        ended = False
        try:
            if commander is not None:
                commander.start(getattr(self.source, "zenoh_session", None))
            while self.step():
                pass
            ended = True
        finally:
            if commander is not None:
                # The zero command of every exit (the stream's end, a signal's stop, an error),
                # recorded with the rest when the recorder can still take it.
                commander.close()
                self.take_commands()
                if not ended:
                    try:
                        self.recorder.post(self.batch)
                    except Exception:
                        pass
        if self.errors is not None:
            self.report_errors(force=True)  # what came since the last report, before the recording closes
        self.recorder.post(self.batch)
        self.summary.seconds = time.monotonic() - self.started
        self.summary.typical_phases_ms = self.engine.typical_phases_ms()
        self.summary.phases_p50_ms = self.engine.phase_percentiles_ms(50)
        self.summary.phases_p99_ms = self.engine.phase_percentiles_ms(99)

    def step(self) -> bool:
        """One sample (or a wait for one); False when the loop is done."""
        source, q = self.source, self.q
        if not self.stopping and (self.stop.is_set() or (self.duration is not None and source.kind != "replay"
                                                         and time.monotonic() - self.started > self.duration)):
            # A clean stop: no new samples, but what has arrived is still processed (the queue
            # is bounded, so this ends). A replay stops by itself at its duration. The robot is
            # told first: its zero command goes out on the source's session, before that closes.
            self.stopping = True
            if self.commander is not None:
                self.commander.close()
            source.close()
        if self.errors is not None and (self.errors.waiting or self.error_rows):
            self.report_errors()
        if self.engine.rate_hz is None:
            if self._recognise_rate():
                pass
            elif self.stopping:
                return False
            else:
                time.sleep(0.005)
                return True
        item = self._next_sample()
        now = time.monotonic()
        if item is None:
            if self.stopping or (source.finished.is_set() and len(q) == 0):
                return False
            self._check_silence(now)
            self.take_commands()  # the watchdog's, meanwhile
            self.sent_ns += self.recorder.post(self.batch)
            return True
        if self.silent_since is not None:
            self.event(f"source resumed after {now - self.silent_since + self.live.stall_s:.1f} s")
            self.silent_since = None
        for old in q.take_dropped():
            stamp = self.accept(old[0], old[1], old[3])
            if stamp is not None:
                self.raw(old[0], stamp, old[2])
        dropped_now = q.dropped_frames - self.dropped_reported
        kind, stamp, values, arrival = item
        if stamp is not None and (kind == "joint_states" or self.clock_offset is None):
            # The robot stamps a cycle's joint states; its LBRState (no header) comes from the
            # same cycle: placed by the latest joint sample, not the first, so that a sender
            # falling behind (every arrival later than its stamp) moves both streams alike.
            self.clock_offset = stamp - arrival
        stamp = self.accept(kind, stamp, arrival)
        if stamp is None:
            return True
        if kind != "joint_states":
            self.force_sample(kind, stamp, values)
            return True
        self.frame(stamp, values, arrival, dropped_now, now)
        return True

    def _recognise_rate(self) -> bool:
        """The stream's rate from its first stamps (its samples wait in the queue meanwhile):
        True once known and the recording opened."""
        first = self.q.joint_stamps(stream_rate.FIRST_SAMPLES)
        if first is None:
            return False
        topic = self.session.joint_states_topic
        rate_hz = stream_rate.recognise([t for t, _ in first], topic, self.configured)
        # The stream's clock from its first frame: an LBRState (no stamp) queued before it is
        # placed by its arrival, not dropped.
        self.clock_offset = first[0][0] - first[0][1]
        assert self.open_recording is not None
        self.open_recording(rate_hz, f"{len(first)} stamps of {topic}")
        self.started = self.summary.started_s = time.monotonic()
        return True

    def _next_sample(self) -> Sample | None:
        q = self.q
        if self.pull is None:
            return q.get(timeout=min(self.live.stall_s, 0.1))
        for sample in self.pull(time.monotonic_ns()):
            q.put(*sample)
        item = q.get(timeout=0)
        if item is None and not self.source.finished.is_set():
            due = self.source.next_due_ns()
            wait = 0.1 if due is None else min(max(due - time.monotonic_ns(), 0) / 1e9, 0.1)
            time.sleep(wait)
        return item

    def _check_silence(self, now: float) -> None:
        stall_s = self.live.stall_s
        if self.silent_since is None and (time.monotonic_ns() - self.q.last_arrival) / 1e9 >= stall_s \
                and self.t0_ns is not None:
            self.silent_since = now
            self.summary.stalls += 1
            self.event(f"source silent for {stall_s:g} s")

    # -- samples -----------------------------------------------------------------------------

    def accept(self, kind: str, stamp: int | None, arrival: int) -> int | None:
        """The sample's stamp if it is in order (a repeated or older stamp is dropped, counted)."""
        if stamp is None:  # LBRState has no header: its arrival, on the stream's clock
            if self.clock_offset is None:
                return None
            # Kept in order when the latest joint sample came late (its offset smaller).
            stamp = max(arrival + self.clock_offset, self.last_stamp.get(kind, -1) + 1)
            self.state_by_arrival = True
        if self.t0_ns is None:
            self.t0_ns = stamp
            # The recording's epoch: this first sample's time on the source's clock (a replay's
            # stamps count from its recording's, a robot's are ROS time).
            self.batch.append(("clock", self.source.clock.at(stamp)))
        if stamp <= self.last_stamp.get(kind, -1) or stamp < self.t0_ns:
            self.summary.out_of_order += 1
            return None
        self.last_stamp[kind] = stamp
        return stamp

    def raw(self, kind: str, stamp: int, values: np.ndarray) -> None:
        assert self.t0_ns is not None
        self.batch.append(("raw", RAW_TOPIC[kind], stamp - self.t0_ns, values if kind != "state" else values[7:]))

    def force_sample(self, kind: str, stamp: int, values: np.ndarray) -> None:
        """A wrench or robot-state sample, in order: kept for the frames it belongs to."""
        (self.wrenches if kind == "wrench" else self.torques).add(stamp, values if kind == "wrench" else values[7:])
        self.raw(kind, stamp, values)

    def report_errors(self, force: bool = False) -> None:
        errors = self.errors
        assert errors is not None
        for topic, reason, count, text, arrival in errors.due(time.monotonic_ns(), force):
            total = errors.totals[(topic, reason)]
            self.event(f"warning: {count} sample{'s' if count != 1 else ''} not decoded ({reason}; {total} in all): "
                       f"{text}")
            index = self.decoded_topics.index(topic) if topic in self.decoded_topics else -1
            self.error_rows.append((arrival, index, count, REASONS.index(reason)))
        if self.error_rows and self.engine.rate_hz is not None and self.t0_ns is not None \
                and self.clock_offset is not None:
            for arrival, index, count, reason_index in self.error_rows:
                self.batch.append(("raw", DECODE_ERRORS, max(0, arrival + self.clock_offset - self.t0_ns),
                                   np.array([index, count, reason_index], dtype=float)))
            self.error_rows.clear()

    def take_commands(self) -> None:
        """The commands sent since the last call into the batch (their send times on the
        stream's clock, by the latest joint sample's offset)."""
        if self.commander is None or self.t0_ns is None or self.clock_offset is None:
            return
        for sent_ns, row in self.commander.take_sent():
            # The offset moves with each joint sample (a replay off real time moves it steadily):
            # kept in order, as a channel's times must be.
            t = max(sent_ns + self.clock_offset - self.t0_ns, self.last_command_t + 1)
            self.last_command_t = t
            self.batch.append(("raw", COMMAND, t, row))

    # -- a frame -----------------------------------------------------------------------------

    def frame(self, stamp: int, values: np.ndarray, arrival: int, dropped_now: int, now: float) -> None:
        """A joint sample: the frame's forces, the engine, the frame's account and batch item."""
        q, engine, live = self.q, self.engine, self.live
        assert self.t0_ns is not None and engine.rate_hz is not None
        # Its own wrench sample may be a moment behind it.
        if self.wrench_expected and self.last_stamp.get("wrench", -1) < stamp:
            wait_start = time.monotonic_ns()
            q.wait_for_wrench(stamp, live.wrench_wait_ms / 1e3)
            self.wrench_wait_ns += time.monotonic_ns() - wait_start
            for f_kind, f_stamp, f_values, f_arrival in q.pop_force_samples():
                accepted = self.accept(f_kind, f_stamp, f_arrival)
                if accepted is not None:
                    self.force_sample(f_kind, accepted, f_values)
        # The frame's wrench: the latest sample not newer than the frame (a newer one, which
        # Zenoh may deliver first, or a backlog's, waits for its own frame). Over Zenoh the robot
        # state's stamp is its arrival (no header): one stamped up to half a frame after the
        # frame is the same controller cycle's (taken, as the latest received was before); the
        # next cycle's, popped with a backlog's wrenches, is a frame period on and waits.
        latest_wrench = self.wrenches.at(stamp)
        latest_torque = self.torques.at(stamp, int(0.5e9 / engine.rate_hz) if self.state_by_arrival else 0)
        self.raw("joint_states", stamp, values)
        if self.last_frame_stamp is not None and stamp - self.last_frame_stamp > self.max_gap_ns:
            self.pending_gap = (stamp - self.last_frame_stamp) / 1e9
            engine.restart()
        self.last_frame_stamp = stamp
        start_ns = time.monotonic_ns()
        waited = start_ns - arrival
        waiting = q.joint_frames_waiting()
        # Skip the solve of a frame that waited too long while newer ones wait, unless no frame
        # was solved for max_lag_ms: results keep coming even when the queue never empties.
        solve = waiting == 0 or waited <= self.max_lag_ns or arrival - self.last_solve_arrival >= self.max_lag_ns
        t_s = (stamp - self.t0_ns) / 1e9
        cpu_start = time.thread_time_ns()
        result = engine.frame(t_s, values, latest_wrench, latest_torque, solve=solve, waited_ms=waited / 1e6)
        if self.commander is not None:
            self.commander.frame(stamp, arrival, values, result.values)
        done_ns = time.monotonic_ns()
        cpu_ns = time.thread_time_ns() - cpu_start
        latency = (done_ns - arrival) / 1e6
        self._account(result, solve, arrival, latency, waited, cpu_ns)
        summary = self.summary
        if summary.strain is not None:
            summary.strain.add(t_s, result.values.get(STRAIN), result.values.get(ZONE))
        summary.dropped = q.dropped_frames
        stats = np.array([latency, waited / 1e6, waiting, 0.0 if solve else 1.0, dropped_now, self.pending_gap,
                          1.0 if result.ahead else 0.0, result.prediction_error if result.ahead else np.nan,
                          1.0 if result.helper_late else 0.0])
        self.dropped_reported = q.dropped_frames
        self.pending_gap = 0.0
        self.batch.append(("frame", stamp - self.t0_ns, result, stats))
        self.take_commands()
        if len(q) == 0 or len(self.batch) >= BATCH_FRAMES:
            self.sent_ns += self.recorder.post(self.batch)
        if self.on_status is not None and now - self.last_status >= STATUS_S:
            self.last_status = now
            errors = self.errors
            tendon = summary.strain.current if summary.strain is not None else None
            self.on_status({"t": t_s, "frames": summary.frames, "skipped": summary.skipped, "latency_ms": latency,
                            "queue": waiting, "rate_hz": engine.rate_hz,
                            "decode_errors": sum(errors.totals.values()) if errors is not None else 0,
                            "tendon": tendon})

    def _account(self, result: Any, solve: bool, arrival: int, latency: float, waited: int, cpu_ns: int) -> None:
        """The frame in the summary's counts, latencies and slow frames."""
        summary = self.summary
        summary.frames += 1
        if solve:
            self.last_solve_arrival = arrival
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
            phases = {"queued": waited / 1e6, "send": self.sent_ns / 1e6, "wrench_wait": self.wrench_wait_ns / 1e6,
                      "gc": (self.gc_clock.total_ns - self.prev_gc_ns) / 1e6}
            phases = {k: round(v, 3) for k, v in phases.items()}
            summary.slow_frames.append(SlowFrame(arrival / 1e9, latency, not solve,
                                                 {**phases, **self.engine.phases_ms(), "cpu": round(cpu_ns / 1e6, 3)}))
        self.sent_ns, self.wrench_wait_ns, self.prev_gc_ns = 0, 0, self.gc_clock.total_ns
