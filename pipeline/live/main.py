"""``pipeline live``: samples in, results out within a frame period, recorded as they happen.

Threads and processes:

- the source's thread puts every sample into a bounded queue (:class:`~.queues.SampleQueue`);
- this process's main thread runs the frame loop (:class:`~.loop.FrameLoop` over
  :class:`~.engine.LiveEngine`), with a helper process building each frame's matrices from its
  predicted pose;
- the recorder process (:mod:`.recorder`, :mod:`.sink`) records, draws the maps and feeds the
  viewer.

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

Provenance: live mode's code version and parameter digest are made as every producer's
(:mod:`pipeline.store.provenance`), its code version over this module's import closure (the engine
and the kernels included).
"""

from __future__ import annotations

import gc
import json
import os
import signal
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any, Callable, Mapping

import numpy as np

from pipeline.models import model, model_input, strain_tables
from pipeline.store import provenance
from pipeline.runner import codeversion
from pipeline.errors import PipelineError
from pipeline.kernels import robot as robot_kernel
from pipeline.robot.session import Session

from pipeline.live import channels as live_channels
from pipeline.live import journal as live_journal
from pipeline.robot import rate as stream_rate
from pipeline.live import realtime
from pipeline.live.commands import CAUSES as COMMAND_CAUSES, MODES as COMMAND_MODES, Commander
from pipeline.live.engine import LiveEngine, LiveParams, LiveStages
from pipeline.runner import resources
from pipeline.runner.live_step import RECORDER
from pipeline.live.loop import FrameLoop
from pipeline.live.queues import DecodeErrorReport, ForceSamples, SampleQueue
from pipeline.live.recorder import RecorderClient
from pipeline.live.ros2_messages import REASONS
from pipeline.live.delivery import SinkConfig
from pipeline.live.summary import MAX_SLOW_FRAMES, SLOW_FRAME_MS, GcClock, LiveSummary, SlowFrame, StrainWatch, rss_mb

LIVE_VERSION = "1"

__all__ = ["LIVE_VERSION", "MAX_SLOW_FRAMES", "SLOW_FRAME_MS", "DecodeErrorReport", "ForceSamples", "GcClock",
           "LiveSummary", "SampleQueue", "SlowFrame", "code_version", "params_digest", "rss_mb", "run_live"]


def params_digest(params: Mapping[str, Any]) -> str:
    """The digest of live mode's parameters, as provenance records it."""
    return provenance.params_digest(live_journal.STAGE, params)


def code_version() -> str:
    """Live mode's version and a digest of its code: this module and every project module it
    imports, the kernels' frame code included (as a stage's code version is made)."""
    return codeversion.code_version(LIVE_VERSION, __name__)


def _queue_frames(live: LiveParams, rate_hz: float) -> int:
    return live.queue_frames or max(1, int(round(live.queue_s * rate_hz)))


class _Session:
    """One run of live mode's parts: source, engine, recorder, queue (built by :func:`run_live`)."""

    def __init__(self, source_spec: str, source: Any, record: Path, viewer: str, rate: float, live: LiveParams,
                 stage_params: LiveStages, save_view: Path | None, event: Callable[[str], None],
                 guide: str = "off", publish: Mapping[str, Any] | None = None):
        self.source_spec, self.source, self.record, self.rate = source_spec, source, record, rate
        self.live, self.stage_params, self.event = live, stage_params, event
        meta = dict(source.meta)
        if "model_sha256" not in meta:
            meta["model_sha256"] = model.sha256_file(model_input.path_of(meta))
        self.meta = meta
        self.session = Session.from_metadata(meta, getattr(source, "path", source_spec))
        if not strain_tables.cache_path(meta["model_sha256"], stage_params.resource("strain_tables").grid()).is_file():
            # A patient's new model has none yet: say why the stream waits (once per model).
            event(f"building the strain tables of model {meta.get('model_name') or meta['model_file']} "
                  f"(once per model, before the stream starts)")
        self.engine = LiveEngine(meta, stage_params, live, source.rate_hz)  # a robot's rate: from its stamps
        self.engine.set_topics(tuple(source.raw_attrs))
        self.summary = LiveSummary(source=source_spec, record=str(record))
        self.version = code_version()  # once: the journal and the finished recording say the same
        self.errors = DecodeErrorReport() if hasattr(source, "decode_errors") else None
        s = self.session
        self.decoded_topics = (s.joint_states_topic, s.wrench_topic, s.state_topic) if self.errors else ()
        # The journal's channels and metadata wait for the stream's rate (:meth:`open_recording`).
        # The recorder builds the steps that run there (the maps): only their stages travel, so
        # that it imports neither the models nor the other stages.
        config = SinkConfig(record, meta, None, None, live.flush_s, viewer, live.view_hz, save_view,
                            stage_params.in_process(RECORDER), dict(stage_params.resource_params),
                            live.recorder_nice, live.recorder_every_ms / 1e3, stage_params.entries())
        try:
            self.recorder = RecorderClient(config)
        except PipelineError:
            self.engine.close()
            raise
        self.summary.view_url = self.recorder.view_url
        if self.summary.view_url:
            event(f"viewer: {self.summary.view_url}")
        self.commander: Commander | None = None
        safety = resources.provide("safety", meta, params=stage_params.resource("safety"))
        self.summary.strain = StrainWatch(np.asarray(safety.per_element()), safety.warning_margin_pp,
                                          self.session.max_gap_s)
        if guide in COMMAND_MODES:
            self.commander = Commander(guide, self.session, safety, 1 / source.rate_hz if source.rate_hz else None,
                                       **(publish or {}))
        self.q = SampleQueue(_queue_frames(live, max(stream_rate.STACK_RATES_HZ)))  # until the rate is known
        self.opened: dict = {}
        self.stop = threading.Event()  # set by SIGINT/SIGTERM while run() runs

    def open_recording(self, rate_hz: float, told_by: str) -> None:
        """The stream's rate is known: filter designed for it, channels opened with it,
        rehearsal at it."""
        engine, source, live = self.engine, self.source, self.live
        if engine.rate_hz != rate_hz:
            engine.design(rate_hz)
        if getattr(source, "rate_hz", None) != rate_hz and hasattr(source, "describe"):
            source.describe(rate_hz)
        self.summary.rate_hz = rate_hz
        self.q.resize(_queue_frames(live, rate_hz))
        commands = None
        if self.commander is not None:
            self.commander.period_s = 1 / rate_hz
            commands = {"causes": json.dumps(list(COMMAND_CAUSES)), "topic": self.commander.topics["wrench"],
                        "guide": self.commander.mode}
        specs = live_channels.specs(engine.channels(rate_hz), rate_hz, source.raw_attrs, self.decoded_topics, REASONS,
                                    commands)
        params = {"rate": self.rate, **engine.provenance_params()}
        describe = engine.describe_filter()
        live_meta = {"source": self.source_spec, "rate": repr(self.rate), "rate_hz": repr(rate_hz), "rate_from": told_by,
                     "started_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
                     "params": json.dumps(params, sort_keys=True, default=str), "code_version": self.version,
                     "group_delay_s_at_1hz": repr(engine.group_delay_s), "estimator": describe}
        self.recorder.open(specs, live_meta)
        self.opened.update(params=params, digest=params_digest(params))
        self.event(f"rate {rate_hz:g} Hz ({told_by}); kinematics: {describe}")
        # Warm, on the loop's core at its priority, before the first frame: in one run in ten
        # the first frames took 2-3 times their usual time, with no core held.
        if live.rehearse_frames > 0 and not engine.rehearse(live.rehearse_frames, self.stop):
            self.event("rehearsal skipped: the session's robot cannot reach its pose")
        # And the recorder: its journal open and its first maps done (on the helper's core)
        # before the frames come, not while the first of them do.
        self.recorder.opened(self.record)

    def run(self, duration: float | None, on_status: Callable[[dict], None] | None) -> None:
        """The frame loop, with the process set up for it (signals, interpreter, collections)."""
        engine, summary, stop = self.engine, self.summary, self.stop
        previous = {sig: signal.signal(sig, lambda *_: stop.set()) for sig in (signal.SIGINT, signal.SIGTERM)}
        switch = sys.getswitchinterval()
        unschedule, summary.scheduling = realtime.schedule(self.live, engine.helper_process(), self.recorder.proc)
        try:
            if self.source.rate_hz is not None:
                self.open_recording(self.source.rate_hz, f"the stamps of {self.source.path.name}")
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
            live_pids = [os.getpid()] + [p.pid for p in (engine.helper_process(), self.recorder.proc)
                                         if p is not None and p.pid is not None]
            summary.rss_mb_start = rss_mb(live_pids)
            try:
                FrameLoop(self.source, self.q, engine, self.recorder, summary, self.live, self.session, stop, duration,
                          on_status, self.event, gc_clock, self.errors, self.decoded_topics,
                          self.open_recording, self.commander).run()
            finally:
                gc.callbacks.remove(gc_clock)
                summary.rss_mb_end = rss_mb(live_pids)
        finally:
            for sig, handler in previous.items():
                signal.signal(sig, handler)
            sys.setswitchinterval(switch)
            gc.unfreeze()
            unschedule()
            self.close()

    def close(self) -> None:
        """Source, engine and recorder stopped; the recorder's journal closed with the counts."""
        summary = self.summary
        if self.commander is not None:
            self.commander.close()  # the loop's own finally did, unless it never started
            if self.commander.unsent:
                self.event(f"warning: {self.commander.unsent} guidance messages were not sent (the Zenoh session had "
                           f"closed); they are recorded as made")
        self.source.close()
        self.engine.close()
        if self.errors is not None:
            summary.decode_errors = self.errors.by_topic()
        summary.sink = self.recorder.end({
            "frames": summary.frames, "skipped": summary.skipped, "dropped": summary.dropped,
            "decode_errors": json.dumps(summary.decode_errors),
            "stopped_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())})
        self.recorder.close()


def _publish_endpoints(guide: str, publish: str | None, source_spec: str, stage_params: LiveStages) -> dict | None:
    """Where ``--guide advise|wrench`` publishes: the Zenoh source's session (None), or the
    endpoints of ``--publish zenoh:SETTINGS``."""
    from pipeline.live.sources import zenoh_options

    if guide not in ("off", "record", *COMMAND_MODES):
        raise PipelineError(f"option --guide {guide}: expected off, record, {', '.join(COMMAND_MODES)}")
    if guide not in COMMAND_MODES:
        if publish:
            raise PipelineError(f"option --publish {publish}: only with --guide {' or '.join(COMMAND_MODES)}")
        return None
    if not any(s.name == "guidance" for s in stage_params.stages):
        raise PipelineError(f"option --guide {guide}: the guidance stage is not among the live stages")
    if publish is None:
        if not source_spec.startswith("zenoh:"):
            raise PipelineError(f"option --guide {guide}: a replay has no robot to tell; give --publish "
                                "zenoh:connect=ENDPOINT (or listen=ENDPOINT) to publish its guidance")
        return None
    if not publish.startswith("zenoh:"):
        raise PipelineError(f"option --publish {publish}: expected zenoh:[connect=...;listen=...;mode=peer|client]")
    options = zenoh_options(publish, "--publish")
    connect = [v for v in options.pop("connect", "").split(",") if v]
    listen = [v for v in options.pop("listen", "").split(",") if v]
    mode = options.pop("mode", "peer")
    if options:
        raise PipelineError(f"option --publish {publish}: unknown setting {sorted(options)[0]!r} (connect, listen, mode)")
    return {"connect": connect, "listen": listen, "zenoh_mode": mode}


def _session_model(session: Session | None) -> dict[str, str]:
    """The recording metadata naming the session's own model (``model``; {} without one), the
    model checked as ingest checks it and put into the model store, where the engine's
    resources, the recorder and the journal find it."""
    if session is None or not session.model:
        return {}
    try:
        return model_input.naming(Path(session.model))
    except PipelineError as exc:
        raise exc.within("session setting 'model'") from None


def run_live(source_spec: str, *, session: Session | None = None, record: Path | None = None, viewer: str = "none",
             rate: float = 1.0, duration: float | None = None, live: LiveParams = LiveParams(),
             stage_params: LiveStages | None = None, finish: bool = True, save_view: Path | None = None,
             on_status: Callable[[dict], None] | None = None, on_event: Callable[[str], None] | None = None,
             guide: str = "off", publish: str | None = None) -> LiveSummary:
    """Run a live session until the source ends, ``duration`` passes, or SIGINT/SIGTERM.

    ``guide``: ``off`` or ``record`` send nothing; ``advise`` and ``wrench`` send the guidance
    (:mod:`pipeline.live.commands`; the guidance stage must be among ``stage_params``), on the
    Zenoh source's session or, with a replay, on ``publish`` (``zenoh:connect=...;listen=...``)."""
    from pipeline.live.sources import open_source

    if viewer not in ("spawn", "web", "none"):
        raise PipelineError(f"option --viewer {viewer}: expected spawn, web or none")
    stage_params = stage_params if stage_params is not None else LiveStages.default()
    stage_params.check()
    if record is not None and Path(record).exists():  # before seconds of model loading, not after
        raise PipelineError(f"option --record {record}: the file exists (a recording is never overwritten)")
    event = on_event or (lambda text: None)
    trial = record.stem if record else "live"
    patient = _session_model(session)  # before the source: a model it cannot use is refused first
    source = open_source(source_spec, session, rate, duration, live.rate_hz, trial)
    source.meta.update(patient)  # the stages, the tables and the recording: the patient's model
    tmp_dir = None
    if record is None:
        tmp_dir = tempfile.TemporaryDirectory(prefix="pipeline-live-")
        record = Path(tmp_dir.name) / "live.mcap"
        finish = False
    publish_to = _publish_endpoints(guide, publish, source_spec, stage_params)
    run = _Session(source_spec, source, Path(record), viewer, rate, live, stage_params, save_view, event, guide,
                   publish_to)
    try:
        run.run(duration, on_status)
    except robot_kernel.BraceMismatch as exc:
        if not patient or session is None:
            raise
        raise PipelineError(f"session setting 'model': {session.model}: {exc}") from None
    if run.opened and finish:
        event(f"finishing {record}")
        live_journal.finish(Path(record), run.version, run.opened["params"], run.opened["digest"])
    if tmp_dir is not None:
        tmp_dir.cleanup()
    if not run.opened:
        # A session that received nothing is a failure to say, not a run of 0 frames.
        waited = f" in {run.summary.seconds:.1f} s" if run.summary.seconds else ""
        hint = " (is the robot publishing, and do connect=/listen= reach it?)" if source_spec.startswith("zenoh:") else ""
        raise PipelineError(f"{source_spec}: no {run.session.joint_states_topic} samples arrived{waited}; nothing was "
                            f"recorded{hint}")
    return run.summary
