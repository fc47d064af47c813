"""What live mode does with a frame once its result exists (in the recorder process,
:mod:`.recorder`):

- write the raw samples and the results into the live MCAP journal (:mod:`.journal`), flushing
  its chunks at least every ``flush_s``;
- run the live steps of the stages that run here (``Live.process="recorder"``: the maps stage,
  which places each frame on its strain map, draws the maps at its cadence with the latest
  solved activations and tracks threshold crossings), on batches of frames;
- feed the live Rerun view on a thread of its own, which drops batches rather than fall behind.
"""

from __future__ import annotations

import queue
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from pipeline import catalogue
from pipeline.errors import parameters_of
from pipeline.runner.live_step import LiveBatch, LiveContext
from pipeline.runner.stage import Stage
from pipeline.store.channel import Channel

from pipeline.live.channels import Spec, by_offline_topic
from pipeline.live.journal import Journal
from pipeline.live.outputs import FrameOutputs

FRAMES = catalogue.LIVE_FRAMES.topic
FRAME_CLOCK = catalogue.Q.topic  # every frame has one: the viewer counts frames by it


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
    stages: tuple[Stage, ...]  # the stages whose live steps run here (with the run's parameters)
    resource_params: dict  # the resources' parameters of the run (the strain grid)
    nice: int = 0  # the recorder's scheduling niceness (live.recorder_nice)
    # At most this often (s) the recorder handles what has come in (live.recorder_every_ms). At
    # 200 Hz the loop sends every frame on its own; gathered, they cost the recorder's core less
    # (the map rows are computed for a whole batch). The viewer gets batches at view_hz and the
    # journal flushes at flush_s: neither notices 20 ms.
    every_s: float = 0.0
    # The catalogue entries of what the live stages write: this process imports no stage but
    # its own, so a plugin's channels are registered here from these (its viewer draws them).
    entries: tuple[catalogue.ChannelSpec, ...] = ()


# A batch item: ("raw", topic, t_ns, values) or ("frame", t_ns, FrameOutputs, /live/frames row), and
# once, before the first of them, ("clock", Clock): the recording's epoch (its session time 0).
Frame = tuple[str, int, FrameOutputs, np.ndarray]


class Sink:
    def __init__(self, c: SinkConfig):
        from pipeline.runner import resources

        self.c = c
        for entry in c.entries:
            if entry.topic not in catalogue.ALL:
                catalogue.register(entry)
        self.ctx = LiveContext(c.meta, lambda name, meta, params=None: resources.provide(name, meta, params=params),
                               None, {r: c.resource_params.get(r, p) for r, p in resources.PARAMS.items()})
        self.steps: list[Any] = []  # built once the channels are known (open_journal)
        self.frames = 0
        self.map_count = 0
        self.view: Any = None  # pipeline.views.live.LiveView
        self.view_url = ""
        self.view_dropped = 0
        self._view_queue: queue.Queue = queue.Queue(maxsize=8)
        self._view_thread: threading.Thread | None = None
        self._pending: list[dict[str, tuple[np.ndarray, np.ndarray]]] = []
        self._last_view = 0.0
        self._view_frames = 0
        self._specs: dict[str, Spec] = {}
        if c.viewer != "none" or c.save_view:
            from pipeline.views.live import LiveView

            tables = self.ctx.resource("strain_tables")
            self.view = LiveView(c.meta, c.viewer, scene_hz=c.view_hz, save=c.save_view, grid=(tables.pe, tables.se))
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
        self.ctx.recorded.update((t, (s.names, s.attrs)) for t, s in self._specs.items())
        for s in self.c.stages:
            assert s.live is not None
            with parameters_of(s.name):
                self.steps.append(s.live.build(self.ctx, s.params))
        self.journal = Journal(self.c.journal, self.c.meta, live_meta, specs, self.c.flush_s)
        if warm:
            for step in self.steps:
                step.warm_up()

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
        j = self._journal()
        prefix = catalogue.LIVE_PREFIX
        for _, t_ns, r, stats in frames:
            for topic, row in r.values.items():
                j.write(prefix + topic, t_ns, row)
            j.write(FRAMES, t_ns, stats)
        # The frames' rows by topic, for the steps here and the viewer.
        t = np.array([f[1] for f in frames], dtype=np.int64)
        first = frames[0][2].values
        columns = {topic: (t, np.array([f[2].values[topic] for f in frames])) for topic in first}
        batch = LiveBatch(t, {topic: rows for topic, (_, rows) in columns.items()})
        for step in self.steps:
            for topic, (times, rows) in step(batch).items():
                for k in range(len(times)):
                    j.write(prefix + topic, int(times[k]), rows[k])
                columns[topic] = (times, rows)
        if catalogue.MAP_STRAIN.topic in columns:
            self.map_count += len(columns[catalogue.MAP_STRAIN.topic][0])
        if self.view is not None:
            # The viewer gets batches at view_hz: each call is tens of chunks (an entity each).
            self._pending.append(columns)
            now = time.monotonic()
            if now - self._last_view >= 1.0 / self.c.view_hz:
                self._send_view()
                self._last_view = now
        self.frames += len(frames)

    def _send_view(self) -> None:
        if not self._pending:
            return
        pending, self._pending = self._pending, []
        n = sum(len(p[FRAME_CLOCK][0]) for p in pending if FRAME_CLOCK in p)
        first = self._view_frames
        self._view_frames += n
        try:
            self._view_queue.put_nowait((first, self._view_batch(pending)))
        except queue.Full:
            self.view_dropped += 1

    def _view_batch(self, pending: list[dict[str, tuple[np.ndarray, np.ndarray]]]) -> dict[str, Channel]:
        """The batches as the offline view's channels (the same entity paths and layout)."""
        out = {}
        for topic in pending[0]:
            s = self._specs.get(topic)
            parts = [p[topic] for p in pending if topic in p and len(p[topic][0])]
            if s is None or not parts:
                continue
            times = np.concatenate([p[0] for p in parts])
            rows = np.concatenate([p[1] for p in parts])
            out[topic] = Channel(topic, s.schema, s.names, s.units, times, rows, s.attrs)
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
