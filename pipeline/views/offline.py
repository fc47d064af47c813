"""The offline view as a sink: a processed recording written as a Rerun recording (.rrd) with its
provenance beside it (:data:`VIEW`, run by :func:`pipeline.runner.run.run_sink`).

Like a stage, the view declares what it reads (``/kinematics/q``, and every channel it shows when
the recording has it: :data:`VIEW` the built-in ones, :func:`view_sink` also the plugins' series
channels), its parameters and the model it draws; the runner hands it those through
a :class:`~pipeline.runner.stage.SinkContext`, and whether an .rrd is fresh is decided by provenance:
the code version over the view's import closure, the parameters and the digests of its inputs
(:func:`pipeline.runner.run.sink_staleness`), not by file times.

The session is read (``ctx.read``) and logged window by window (:data:`WINDOW_S` of recording
time): the runner decodes each channel once and cuts the windows from it while it fits its budget,
and reads it window by window from the file beyond (:class:`pipeline.runner.decoded.Decoded`), so the
view's memory is bounded by a window, not the session. The file holds what logging the whole
session as one batch gives. What needs the whole session (the default element: the one with the highest peak strain)
comes from a first pass over the windows of the strains. The maps' colour scale is fixed
(:data:`pipeline.views.style.MAP_SCALE_PCT`), the same in every view.
With more than one window, worker processes sample the 3-D scene of the next window while this
one logs (:class:`pipeline.views.sampler.SceneSampler`).
"""

from __future__ import annotations

import dataclasses
import json
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

from pipeline import catalogue
from pipeline.parallel import processes
from pipeline.store.channel import Channel
from pipeline.errors import PipelineError
from pipeline.robot.session import Session
from pipeline.runner.stage import Sink, SinkContext, Window
from pipeline.models.strain_tables import RC_ELEMENTS
from pipeline.views.batch import BATCH_TOPICS, BatchState, log_batch, log_static, series_topics
from pipeline.views.sampler import SceneSampler
from pipeline.views.scene import Scene
from pipeline.views.style import APPLICATION_ID, MAP_SCALE_PCT, blueprint, check_element

WINDOW_S = 30.0  # recording time (s) logged at a time: the view logs one window's channels, not the session's
MAX_SCENE_WORKERS = 3  # processes that sample the 3-D scene beside this one: one per further core, at most this

Q = catalogue.Q.topic
Bounds = tuple[int | None, int | None]  # [start, end) of a window (ns; None: open)


@dataclass(frozen=True)
class ViewParams:
    """``element``: the element whose strain map is shown beside the max (None: the one with the
    highest peak tendon strain of the session)."""

    element: str | None = None

    def __post_init__(self) -> None:
        if self.element is not None:
            check_element(self.element)


@dataclass(frozen=True)
class ViewSummary:
    rrd: Path
    frames: int
    maps: int
    events: int
    element: str


def default_rrd_path(recording: Path) -> Path:
    """Where a recording's view goes: beside it, ``.rrd`` for ``.mcap``."""
    return Path(recording).with_suffix(".rrd")


def write(ctx: SinkContext, params: ViewParams, out: Path) -> ViewSummary:
    """Write the Rerun recording of a processed recording to ``out`` (atomically: temp file,
    then rename); see the module's docstring."""
    import rerun as rr

    out = Path(out)
    if Q not in ctx.topics:
        raise PipelineError(f"{ctx.recording_path}: no {Q} channel to view (run `pipeline run` first)")
    element = params.element
    if element is not None:
        check_element(element)
    meta = ctx.meta
    series = series_topics(ctx.topics)
    topics = [t for t in BATCH_TOPICS if t in ctx.topics] + series
    windows = _windows(ctx, WINDOW_S)
    loaded = ctx.resources["model"]
    scene = Scene(loaded.file, loaded.sha256)  # a private copy of the model (pipeline.views.scene says why)
    sampler = SceneSampler(scene, min(MAX_SCENE_WORKERS, processes.cores() - 1) if len(windows) > 1 else 0)
    try:
        # The first window's scene is under way while the first pass reads the session.
        ahead = [ctx.read(Q, *windows[0])]
        ahead_jobs = [sampler.submit(ahead[0].names, ahead[0].values)]
        peak_element, peak = session_peaks(ctx, windows)
        if element is None:
            element = peak_element
        thresholds = (json.loads(ctx.info(catalogue.MAP_POSE.topic).metadata.get("threshold_pct", "[]"))
                      if catalogue.MAP_POSE.topic in ctx.topics else [])
        q0 = ahead[0]
        look_at = scene.look_at(q0.names, q0.values[0]) if len(q0) else None
        out.parent.mkdir(parents=True, exist_ok=True)
        stream = rr.RecordingStream(APPLICATION_ID, recording_id=f"{meta.get('trial', out.stem)}-{ctx.metadata_digest[:12]}")
        stream.set_log_time_enabled(False)  # two timelines only: the recording's time and the frame
        try:  # a name of up to 255 characters is the user's; its temporary takes 20 more
            fd, tmp = tempfile.mkstemp(prefix=f".{out.stem[:200]}.", suffix=".rrd.partial", dir=out.parent)
        except OSError as exc:  # a read-only place, /proc, ...
            raise PipelineError(f"{out}: cannot be written there ({exc.strerror or exc})") from None
        os.close(fd)
        try:
            stream.save(tmp, default_blueprint=blueprint(element, look_at, series, strain_axis_top(peak, thresholds)))
            log_static(stream, meta, ctx.recording_path.stem, scene)
            state = BatchState(session=Session.of_recording(ctx.meta, ctx.recording_path))
            # Sampled at the scene's frames: each window with its neighbours (np.interp at its edges).
            between = {t: _Neighbours(ctx, t, windows) for t in (catalogue.ELBOW_WRENCH.topic, catalogue.JOINT_POSITION.topic)
                       if t in ctx.topics}
            frame, events = 0, 0
            total = ctx.info(Q).count
            ctx.progress(0, total)  # the frames to log, counted window by window
            for k, (start, end) in enumerate(windows):
                if k + 1 < len(windows):  # the next window's scene, sampled while this one is logged
                    q_next = ctx.read(Q, *windows[k + 1])
                    ahead.append(q_next)
                    ahead_jobs.append(sampler.submit(q_next.names, q_next.values))
                q, jobs = ahead.pop(0), ahead_jobs.pop(0)
                ch = {t: ctx.read(t, start, end) for t in topics if t != Q and t not in between}
                ch.update((t, n.window(k)) for t, n in between.items())
                # Every frame gets the 3-D scene; the maps' colour scale is every view's.
                events += log_batch(stream, {Q: q, **ch}, frame, element=element, vmax=MAP_SCALE_PCT,
                                    scene=scene, scene_every=1, state=state, final=k == len(windows) - 1,
                                    geometry=sampler.result(jobs))
                frame += len(q)
                ctx.progress(frame, total)
            stream.flush()
            stream.disconnect()
            os.chmod(tmp, 0o644)
            os.replace(tmp, out)
        except BaseException:
            try:
                stream.disconnect()
            finally:
                Path(tmp).unlink(missing_ok=True)
            raise
    finally:
        sampler.close()
    maps = ctx.info(catalogue.MAP_STRAIN.topic).count if catalogue.MAP_STRAIN.topic in ctx.topics else 0
    return ViewSummary(out, frame, maps, events, element)


def _windows(ctx: SinkContext, window_s: float) -> list[Bounds]:
    """The [start, end) bounds (ns; None: open) of the windows of a view: ``window_s`` of the
    kinematics' clock each from its first frame, the first window open at the start and the last
    at the end, so that every message of every channel falls in exactly one."""
    info = ctx.info(Q)
    if not info.count or info.start_ns is None or info.end_ns is None:
        return [(None, None)]
    return [(None if w.first else w.start_ns, w.end_ns) for w in Window.split(info.start_ns, info.end_ns, window_s)]


def session_peaks(ctx: SinkContext, windows: Sequence[Bounds]) -> tuple[str, float | None]:
    """The first pass of a view, over the windows of the strains only: the element with the
    highest peak tendon strain ("max" when there is none) and that peak (%; None without one)."""
    strain_topic = catalogue.TENDON_STRAIN.topic
    peaks = None  # each element's peak strain so far (%)
    if strain_topic in ctx.topics:
        for start, end in windows:
            strain = ctx.read(strain_topic, start, end)
            if len(strain):
                v = strain.values
                window_peaks = np.where(np.isfinite(v), v, -np.inf).max(axis=0)
                peaks = window_peaks if peaks is None else np.maximum(peaks, window_peaks)
    if peaks is None or not np.isfinite(peaks).any():
        return "max", None
    k = int(np.argmax(peaks))
    return RC_ELEMENTS[k], float(peaks[k])


def strain_axis_top(peak_pct: float | None, thresholds: Sequence[float]) -> float | None:
    """The top of the strain plot's axis (%): the session's peak and its thresholds, with room
    above (None: neither known, the viewer's own range). Fixed from the start, so that the plot
    never shows a range the session's data does not have while the page loads."""
    tops = [v for v in (peak_pct, *thresholds) if v is not None and np.isfinite(v)]
    if not tops:
        return None
    return float(np.ceil(max(tops) * 1.1 * 2.0) / 2.0)  # to the half percent above


class _Neighbours:
    """A channel read window by window, each window's messages with the channel's last message
    before the window and its first after it: what ``np.interp`` over the whole channel uses at
    the window's edges (the elbow wrench, interpolated at the scene frames)."""

    def __init__(self, ctx: SinkContext, topic: str, windows: Sequence[Bounds]):
        self.ctx, self.topic, self.windows = ctx, topic, windows
        self.before: Channel | None = None  # the last message of the windows read so far
        self.ahead: dict[int, Channel] = {}  # a window read ahead, for its first message

    def _read(self, k: int) -> Channel:
        if k in self.ahead:
            return self.ahead.pop(k)
        return self.ctx.read(self.topic, *self.windows[k])

    def window(self, k: int) -> Channel:
        """Window k's messages, with the neighbours (windows in increasing order)."""
        own = self._read(k)
        after = None
        for j in range(k + 1, len(self.windows)):  # the next window with a message (usually the next)
            c = self._read(j)
            if len(c):
                self.ahead[j] = c
                after = _rows_of(c, slice(0, 1))
                break
        parts = [c for c in (self.before, own, after) if c is not None and len(c)]
        if len(own):
            self.before = _rows_of(own, slice(len(own) - 1, None))
        if len(parts) <= 1:
            return parts[0] if parts else own
        return Channel(own.topic, own.schema, own.names, own.units, np.concatenate([c.log_time_ns for c in parts]),
                       np.concatenate([c.values for c in parts]), own.attrs)


def _rows_of(c: Channel, rows: slice) -> Channel:
    return Channel(c.topic, c.schema, c.names, c.units, c.log_time_ns[rows], c.values[rows], c.attrs)


VIEW = Sink(
    name="view",
    reads=(Q,),
    optional_reads=tuple(t for t in BATCH_TOPICS if t != Q),
    params=ViewParams(),
    write=write,
    resources=("model",),
    requires=Q,
    description="the Rerun view (.rrd): the shoulder, the muscles and the strain maps on one timeline",
)


def view_sink() -> Sink:
    """:data:`VIEW` as it reads now: also every ``series`` channel the catalogue has at this call
    (a plugin's, registered when the stage registry was imported, maybe after this module)."""
    # Every registered series channel is an optional read, present or not: the runner keeps an
    # absent one as "absent" among the view's input digests, so a view written before a plugin was
    # registered (or after one was removed) differs in its inputs and is written again, and one
    # whose series channel changed differs in that channel's digest. None registered: VIEW itself.
    extra = tuple(series_topics(catalogue.ALL))
    return dataclasses.replace(VIEW, optional_reads=VIEW.optional_reads + extra) if extra else VIEW


VIEW_ROW = "view (.rrd)"  # the view's row among a run's stage results


def refresh(path: Path, progress=None):
    """The last step of a run: the recording's Rerun view beside it, written again when its
    provenance says it is stale (its code, its parameters or a channel it shows changed).
    Returns the view's :class:`pipeline.runner.run.StageResult`, or None for a recording with
    nothing to view (no kinematics). ``progress(done, total)``, when given, follows the writing."""
    from pipeline.runner import run as runner
    from pipeline.recording import Recording

    rec = Recording.open(path)
    view = view_sink()
    if view.requires not in rec:
        return None
    out = default_rrd_path(path)
    if not runner.sink_staleness(rec, view, out):
        return runner.StageResult(rec.path, VIEW_ROW, "fresh", 0.0)
    result, _ = runner.run_sink(rec, view, out, progress)
    return dataclasses.replace(result, stage=VIEW_ROW)
