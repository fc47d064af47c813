"""What live mode does with a frame once its result exists (in the recorder process,
:mod:`.recorder`):

- write the raw samples and the results into the live MCAP journal (:mod:`.journal`), flushing
  its chunks at least every ``flush_s``;
- place each frame on its strain map (``/live/maps/pose``), draw the maps at the maps stage's
  cadence (:func:`pipeline.kernels.maps.map_frames`, :func:`~pipeline.kernels.maps.map_layer`,
  with the latest solved activations) and track threshold crossings
  (:class:`~pipeline.kernels.maps.CrossingTracker`): the maps stage's own functions;
- feed the live Rerun view on a thread of its own, which drops batches rather than fall behind.
"""

from __future__ import annotations

import queue
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from pipeline import catalogue
from pipeline.store.channel import Channel
from pipeline.kernels import maps as maps_kernel
from pipeline.models.strain_tables import GH_COORDINATES, MIN_ACTIVATION

from pipeline.live.channels import Spec, by_offline_topic
from pipeline.live.journal import Journal
from pipeline.live.outputs import FrameOutputs

SKIPPED = 3  # /live/rmr/solver status of a frame whose muscle solve was skipped
RC_ELEMENTS = catalogue.RC_ELEMENTS
N_RC = len(RC_ELEMENTS)
# The live results' topics, in the order each frame writes them.
(Q, ELBOW_WRENCH, ACTIVATION, RESERVE_CONTROL, GH_FORCE, SOLVER, TENDON_STRAIN, MAP_POSE, MAP_STRAIN, MAP_UNSAFE,
 CROSSINGS) = (s.live.topic for s in catalogue.LIVE_RESULTS)
FRAMES = catalogue.LIVE_FRAMES.topic


@dataclass
class SinkConfig:
    journal: Path
    meta: dict
    live_meta: dict | None
    specs: list[Spec] | None  # None: sent later ("open"), when the stream's rate is known
    flush_s: float
    viewer: str  # spawn | web | none
    view_hz: float
    save_view: Path | None
    coordinates: tuple[str, ...]
    actuators: tuple[str, ...]
    n_muscles: int
    path_model: str
    map_rate_hz: float
    thresholds: tuple[float, ...]
    tables_meta: dict = field(default_factory=dict)
    nice: int = 0  # the recorder's scheduling niceness (live.recorder_nice)
    # At most this often (s) the recorder handles what has come in (live.recorder_every_ms). At
    # 200 Hz the loop sends every frame on its own; gathered, they cost the recorder's core less
    # (the map rows are computed for a whole batch). The viewer gets batches at view_hz and the
    # journal flushes at flush_s: neither notices 20 ms.
    every_s: float = 0.0


# A batch item: ("raw", topic, t_ns, values) or ("frame", t_ns, FrameOutputs, /live/frames row), and
# once, before the first of them, ("clock", Clock): the recording's epoch (its session time 0).
Frame = tuple[str, int, FrameOutputs, np.ndarray]


class Sink:
    def __init__(self, c: SinkConfig):
        from pipeline.runner import resources

        self.c = c
        self.tables = resources.provide("strain_tables", c.tables_meta)
        self.gh_cols = [c.coordinates.index(x) for x in GH_COORDINATES]
        self.rc = [c.actuators.index(x) for x in RC_ELEMENTS]
        self.thresholds = np.asarray(c.thresholds, dtype=float)
        self.crossings = maps_kernel.CrossingTracker(self.thresholds)
        self.t0_ns: int | None = None
        self.last_period: int | None = None  # the map period of the last frame (the maps' cadence)
        self.latest_activation = np.full(N_RC, MIN_ACTIVATION)
        shape = (len(catalogue.MAP_LAYERS), len(self.tables.pe), len(self.tables.se))
        self.maps = np.empty(shape, dtype=np.float32)
        self.unsafe = np.empty((1,) + shape[1:])
        self.frames = 0
        self.map_count = 0
        self.view: Any = None  # pipeline.views.live.LiveView
        self.view_url = ""
        self.view_dropped = 0
        self._view_queue: queue.Queue = queue.Queue(maxsize=8)
        self._view_thread: threading.Thread | None = None
        self._pending: list = []
        self._last_view = 0.0
        self._view_frames = 0
        self._specs: dict[str, Spec] = {}
        if c.viewer != "none" or c.save_view:
            from pipeline.views.live import LiveView

            self.view = LiveView(c.meta, c.viewer, scene_hz=c.view_hz, save=c.save_view)
            self.view_url = getattr(self.view, "url", "") or ""
            self._view_thread = threading.Thread(target=self._view_loop, name="live-view", daemon=True)
            self._view_thread.start()
        # Last: a viewer that cannot start leaves no recording behind. Without specs, the
        # journal waits for them (an "open" request: the channels carry the stream's rate).
        self.journal: Journal | None = None
        if c.specs is not None and c.live_meta is not None:
            self.open_journal(c.specs, c.live_meta, warm=False)
        self._cpu_start = time.process_time()

    def open_journal(self, specs: list[Spec], live_meta: dict, warm: bool = True) -> None:
        self.c.specs, self.c.live_meta = specs, live_meta
        self._specs = by_offline_topic(specs)
        self.journal = Journal(self.c.journal, self.c.meta, live_meta, specs, self.c.flush_s)
        if not warm:
            return
        # The first map layer and pose rows, computed and forgotten now: done at the stream's
        # first frames, their first-time work (tens of ms) kept this core busy while the stream
        # began, and the first 0.5 s of 200 Hz frames took twice their usual time.
        maps_kernel.map_layer(self.tables, 0.0, np.full(N_RC, 0.1), self.c.path_model, self.thresholds,
                              np.empty_like(self.maps), np.empty_like(self.unsafe[0]))
        maps_kernel.pose_rows(self.tables, self.c.path_model, np.array([[0.0, 45.0, 0.0]]), np.full((1, N_RC), 0.1),
                              np.zeros((1, N_RC)), self.thresholds)

    # -- frames ----------------------------------------------------------------------------

    def handle(self, batch: list) -> None:
        journal = self._journal()
        frames = []
        for item in batch:
            if item[0] == "raw":
                _, topic, t_ns, values = item
                journal.write(topic, t_ns, values)
            elif item[0] == "clock":
                journal.start(item[1])
            else:
                frames.append(item)
        if frames:
            self._frames(frames)

    def _journal(self) -> Journal:
        if self.journal is None:
            raise RuntimeError("live recorder: frames before the journal was opened")
        return self.journal

    def _frames(self, frames: list[Frame]) -> None:
        c, j = self.c, self._journal()
        n = len(frames)
        nm = c.n_muscles
        gh_deg = np.empty((n, 3))
        act_rc = np.empty((n, N_RC))
        strain = np.empty((n, N_RC))
        for i, (_, t_ns, r, stats) in enumerate(frames):
            if self.t0_ns is None:
                self.t0_ns = t_ns
            j.write(Q, t_ns, r.q)
            j.write(ELBOW_WRENCH, t_ns, r.elbow_wrench)
            if r.skipped or r.x is None or r.gh is None or r.status is None or r.strain is None:
                x = np.full(len(c.actuators), np.nan)
                gh = np.full(5, np.nan)
                status = np.array([SKIPPED, 0, 0, stats[1], 0])
                strain_row = np.full(N_RC, np.nan)
            else:
                x, gh, status, strain_row = r.x, r.gh, r.status, r.strain
            j.write(ACTIVATION, t_ns, x[:nm])
            j.write(RESERVE_CONTROL, t_ns, x[nm:])
            j.write(GH_FORCE, t_ns, gh)
            j.write(SOLVER, t_ns, status)
            j.write(TENDON_STRAIN, t_ns, strain_row)
            j.write(FRAMES, t_ns, stats)
            gh_deg[i] = np.degrees(r.q[self.gh_cols])
            act_rc[i] = x[self.rc]
            strain[i] = strain_row
            for event in self.crossings.update(strain_row):
                j.write(CROSSINGS, t_ns, np.array(event))
        pose = maps_kernel.pose_rows(self.tables, c.path_model, gh_deg, act_rc, strain, self.thresholds)
        # The maps' cadence as the maps stage's: periods of 1/rate_hz from the first frame.
        assert self.t0_ns is not None
        t_s = np.array([f[1] for f in frames], dtype=np.int64) / 1e9
        mapped, self.last_period = maps_kernel.map_frames(t_s, c.map_rate_hz, self.t0_ns / 1e9, self.last_period)
        has_map = np.zeros(n, dtype=bool)
        has_map[mapped] = True
        map_times, map_rows = [], []
        for i, (_, t_ns, r, _) in enumerate(frames):
            j.write(MAP_POSE, t_ns, pose[i])
            if np.isfinite(act_rc[i]).all():
                self.latest_activation = act_rc[i]
            if has_map[i]:
                # A skipped frame shows the map of the latest solved activations.
                maps_kernel.map_layer(self.tables, gh_deg[i, 2], self.latest_activation, c.path_model,
                                      self.thresholds, self.maps, self.unsafe[0])
                layer = self.maps.astype(np.float64)
                j.write(MAP_STRAIN, t_ns, layer)
                j.write(MAP_UNSAFE, t_ns, self.unsafe)
                map_times.append(t_ns)
                map_rows.append(layer)
                self.map_count += 1
        if self.view is not None:
            # The viewer gets batches at view_hz: each call is tens of chunks (an entity each).
            self._pending.append((frames, pose, map_times, map_rows))
            now = time.monotonic()
            if now - self._last_view >= 1.0 / self.c.view_hz:
                self._send_view()
                self._last_view = now
        self.frames += n

    def _send_view(self) -> None:
        if not self._pending:
            return
        frames = [f for p in self._pending for f in p[0]]
        pose = np.vstack([p[1] for p in self._pending])
        map_times = [t for p in self._pending for t in p[2]]
        map_rows = [m for p in self._pending for m in p[3]]
        first = self._view_frames
        self._view_frames += len(frames)
        self._pending = []
        try:
            self._view_queue.put_nowait((first, self._view_batch(frames, pose, map_times, map_rows)))
        except queue.Full:
            self.view_dropped += 1

    def _view_batch(self, frames: list[Frame], pose: np.ndarray, map_times: list[int],
                    map_rows: list[np.ndarray]) -> dict[str, Channel]:
        """The batch as the offline view's channels (the same entity paths and layout)."""
        t = np.array([f[1] for f in frames], dtype=np.int64)
        nm = self.c.n_muscles

        def channel(offline: catalogue.ChannelSpec, values: Any, times: np.ndarray = t) -> Channel:
            s = self._specs[offline.topic]
            return Channel(offline.topic, s.schema, s.names, s.units, times, np.asarray(values), s.attrs)

        skipped_x = np.full(len(self.c.actuators), np.nan)

        def solved(r: FrameOutputs, value: np.ndarray | None, missing: np.ndarray) -> np.ndarray:
            return missing if r.skipped or value is None else value

        outputs = [f[2] for f in frames]
        out = {
            catalogue.Q.topic: channel(catalogue.Q, [r.q for r in outputs]),
            catalogue.ACTIVATION.topic: channel(catalogue.ACTIVATION, [solved(r, r.x, skipped_x)[:nm] for r in outputs]),
            catalogue.GH_FORCE.topic: channel(catalogue.GH_FORCE, [solved(r, r.gh, np.full(5, np.nan)) for r in outputs]),
            catalogue.TENDON_STRAIN.topic: channel(catalogue.TENDON_STRAIN,
                                                   [solved(r, r.strain, np.full(N_RC, np.nan)) for r in outputs]),
            catalogue.ELBOW_WRENCH.topic: channel(catalogue.ELBOW_WRENCH, [r.elbow_wrench for r in outputs]),
            catalogue.MAP_POSE.topic: channel(catalogue.MAP_POSE, pose),
        }
        if map_times:
            out[catalogue.MAP_STRAIN.topic] = channel(catalogue.MAP_STRAIN, map_rows, np.array(map_times, dtype=np.int64))
        return out

    def _view_loop(self) -> None:
        while True:
            item = self._view_queue.get()
            if item is None:
                return
            offset, batch = item
            try:
                self.view.log(batch, offset)
            except Exception:  # a viewer problem must not stop the recording
                self.view_dropped += 1

    def counts(self) -> dict:
        # cpu_s: the recorder's CPU time since it was ready, all its threads (it shares a core
        # with the helper, so this is what it takes from that core).
        return {"frames": self.frames, "maps": self.map_count, "messages": self.journal.messages if self.journal else 0,
                "view_batches_dropped": self.view_dropped, "cpu_s": round(time.process_time() - self._cpu_start, 2)}

    def close(self, summary: dict) -> None:
        if self._view_thread is not None:
            self._send_view()
            self._view_queue.put(None)
            self._view_thread.join(timeout=10)
            try:
                self.view.close()
            except Exception:
                pass
        if self.journal is not None:
            self.journal.close({**summary, **{k: str(v) for k, v in self.counts().items()}})
