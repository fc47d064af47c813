"""The live view: a view that grows while a session runs (:class:`LiveView`), logged batch by
batch through the same functions as the offline file (:mod:`pipeline.views.batch`), to a Rerun
viewer over gRPC and/or an .rrd."""

from __future__ import annotations

import sys
import threading
import time
from collections import deque
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from pipeline import catalogue
from pipeline.models import model_input
from pipeline.store.channel import Channel
from pipeline.errors import PipelineError
from pipeline.kernels.tables import Grid
from pipeline.views.batch import FRAME_TOPICS, BatchState, log_batch, log_legend, log_static, series_topics
from pipeline.views.scene import Scene
from pipeline.views.style import APPLICATION_ID, MAP_SCALE_PCT, blueprint, check_element, viridis_rgb
from pipeline.views.viewer import ViewerProcess, free_port, start_viewer

LIVE_VMAX_PCT = MAP_SCALE_PCT  # the colour scale every view has (the peak is not known in advance anyway)


class LiveView:
    """A view that grows while a session runs: the same entities and layout as the offline view
    (:mod:`pipeline.views.offline`), logged batch by batch (:meth:`log`) to a Rerun viewer and/or
    an .rrd file.

    ``mode``: ``"spawn"`` starts the native viewer (``rerun --port P``, analytics off through
    :func:`pipeline.views.viewer.viewer_env`) and streams to it over gRPC; ``"web"`` starts
    ``rerun --serve-web`` with no file (its gRPC proxy receives the stream, its web viewer shows
    it: :attr:`url`); ``"none"``: no viewer. ``save`` also (``"none"``: only) writes the stream
    to an .rrd.

    The numbers go in at every frame, the 3-D scene at ``scene_hz`` (every ``scene_every``-th
    frame, from the kinematics' ``sample_rate_hz`` or frame spacing; ``scene_hz=None``: every
    frame), the maps at the frames that have one, on a fixed 0..``vmax_pct`` colour scale.

    Thread-safe for one producer: :meth:`log` and :meth:`close` may be called from different
    threads; :meth:`log` is meant for a thread of the caller's own, off its hot loop (it costs
    ~1 ms per 3-D scene frame for the model poses, plus the logging calls; the sending is done
    by Rerun's own threads and does not block).
    """

    MODES = ("spawn", "web", "none")

    def __init__(self, meta: Mapping[str, str], mode: str = "spawn", element: str = "max",
                 vmax_pct: float = LIVE_VMAX_PCT, scene_hz: float | None = 20.0, save: Path | None = None, *,
                 scene_every: int | None = None, recording_id: str | None = None, web_port: int | None = None,
                 grpc_port: int | None = None, quiet: bool = False, startup_timeout_s: float = 30.0,
                 grid: tuple[np.ndarray, np.ndarray] | None = None):
        import rerun as rr

        if mode not in self.MODES:
            raise PipelineError(f"live view: unknown mode {mode!r} (one of {', '.join(self.MODES)})")
        check_element(element)
        if not vmax_pct > 0:
            raise PipelineError(f"live view: vmax_pct must be positive, got {vmax_pct!r}")
        self.mode, self.element, self.vmax = mode, element, float(vmax_pct)
        self.scene_hz = scene_hz
        self.scene_every = int(scene_every) if scene_every else (1 if not scene_hz else None)  # None: at the first batch
        self.save = Path(save) if save is not None else None
        self.url: str | None = None
        self.process: ViewerProcess | None = None  # the viewer process (spawn, web)
        self.log_seconds: deque[float] = deque(maxlen=100_000)  # wall time of each log() call
        self.log_cpu_seconds: deque[float] = deque(maxlen=100_000)  # and its CPU time on the calling thread
        self._lock = threading.Lock()
        self._closed = False
        self._next_frame = 0
        self._state = BatchState()
        if grid is None:  # the tables' default grid
            grid = (Grid().axis("plane_elv"), Grid().axis("shoulder_elv"))
        self._state.grid = grid  # until the first map gives its own
        # Live mode has no sink context: the model is found from the session's metadata.
        self.scene = Scene(model_input.path_of(meta), meta.get("model_sha256"))
        look_at = self.scene.look_at()  # the model's default pose: no frame yet

        sinks: list[Any] = []
        try:
            if mode in ("spawn", "web"):
                grpc_port = grpc_port or free_port()
                self.process, self.url = start_viewer(mode, grpc_port, web_port, startup_timeout_s)
                sinks.append(rr.GrpcSink(f"rerun+http://127.0.0.1:{grpc_port}/proxy"))
            if self.save is not None:
                self.save.parent.mkdir(parents=True, exist_ok=True)
                sinks.append(rr.FileSink(str(self.save)))
            # A flush tick near the scene rate: chunks reach the viewer every ~50 ms.
            self.stream = rr.RecordingStream(APPLICATION_ID, recording_id=recording_id,
                                             batcher_config=rr.ChunkBatcherConfig(flush_tick=0.05))
            self.stream.set_log_time_enabled(False)  # two timelines only: the recording's time and the frame
            # A plot for every series channel registered: which of them the session has is not known yet.
            layout = blueprint(element, look_at, series_topics(catalogue.ALL))
            self.stream.set_sinks(*sinks, default_blueprint=layout)  # no sink: data dropped
            log_static(self.stream, meta, meta.get("trial", "live"), self.scene)
            # The legend now (re-drawn if the first map has another grid), and matplotlib's
            # colour map loaded: the first batches cost what the others do.
            log_legend(self.stream, self._state, self.vmax, *grid)
            viridis_rgb(np.zeros((1, 1)), self.vmax)
        except BaseException:
            self._stop_process()
            raise
        if self.url and not quiet:
            print(f"live web viewer: {self.url}", file=sys.stderr, flush=True)

    def log(self, channels: Mapping[str, Channel], frame_offset: int | None = None) -> int:
        """Log a batch of consecutive frames (see :func:`pipeline.views.batch.log_batch`);
        ``frame_offset`` is the index of the batch's first frame (None: right after the last
        batch). Returns the number of events logged; after :meth:`close`, does nothing."""
        t0, c0 = time.perf_counter(), time.thread_time()
        with self._lock:
            if self._closed:
                return 0
            ref = next((channels[t] for t in FRAME_TOPICS if t in channels), None)
            if frame_offset is None:
                frame_offset = self._next_frame
            q = channels.get(catalogue.Q.topic)
            if self.scene_every is None and q is not None:
                self.scene_every = scene_every(q, self.scene_hz)
            events = log_batch(self.stream, channels, frame_offset, element=self.element, vmax=self.vmax,
                               scene=self.scene, scene_every=self.scene_every or 1, state=self._state, final=False)
            self._next_frame = frame_offset + (len(ref) if ref is not None else 0)
            self.log_seconds.append(time.perf_counter() - t0)
            self.log_cpu_seconds.append(time.thread_time() - c0)
            return events

    def close(self, stop_viewer: bool | None = None) -> None:
        """Flush and close the stream (and the .rrd). The viewer process is stopped when
        ``stop_viewer`` (default: a web server is stopped, a native viewer window stays)."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            log_batch(self.stream, {}, self._next_frame, element=self.element, state=self._state)  # open intervals
            try:
                self.stream.flush(timeout_sec=10.0)
            except Exception:  # a viewer gone away: what was not sent is lost, the file is still closed
                pass
            self.stream.disconnect()
            if stop_viewer if stop_viewer is not None else self.mode == "web":
                self._stop_process()

    def _stop_process(self) -> None:
        if self.process is not None and self.process.poll() is None:
            self.process.terminate()
            try:
                self.process.wait(timeout=10)
            except Exception:
                self.process.kill()

    def __enter__(self) -> "LiveView":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def scene_every(q: Channel, scene_hz: float | None) -> int | None:
    """Frames per 3-D scene update at scene_hz, from the rate of the kinematics (None: not yet known)."""
    if not scene_hz:
        return 1
    try:
        rate = float(q.attrs["sample_rate_hz"])
    except (KeyError, ValueError):
        dt = np.diff(q.time)
        if not len(dt) or not np.median(dt) > 0:
            return None
        rate = 1.0 / float(np.median(dt))
    return max(1, int(round(rate / scene_hz)))
