"""The sink process: everything live mode does with a frame once its result exists.

The frame loop's process only computes; it hands each batch of results through a pipe to this
process (the machine's second core has room: the muscle helper uses a quarter of it), which

- writes the raw samples and the results into the live MCAP journal (:mod:`.journal`), flushing
  its chunks at least every ``flush_s``;
- places each frame on its strain map (``/live/maps/pose``), draws the maps at the maps stage's
  rate (:func:`stages.maps.map_layer`, with the latest solved activations) and tracks threshold
  crossings (:class:`stages.maps.CrossingTracker`): the maps stage's own functions;
- feeds the live Rerun view on a thread of its own, which drops batches rather than fall behind.

If the frame loop's process dies, the pipe closes: the journal is then closed as it stands and
marked interrupted.
"""

from __future__ import annotations

import collections
import os
import queue
import sys
import threading
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pipeline.strain_tables import GH_COORDINATES, MIN_ACTIVATION, RC_ELEMENTS
from stages import maps as maps_stage

from .channels import FRAMES, Spec, live_topic

SKIPPED = 3  # /live/rmr/solver status of a frame whose muscle solve was skipped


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


def main(conn, config: SinkConfig) -> None:
    if config.nice:
        # Before any thread starts (the journal's, the viewer's): they inherit it.
        try:
            os.nice(config.nice)
        except OSError:
            pass
    try:
        sink = Sink(config)
    except Exception as exc:  # one line for the parent to show
        conn.send(("error", f"{type(exc).__name__}: {exc}"))
        return
    conn.send(("ready", sink.view_url))
    # The pipe's reader thread needs the interpreter lock after every read; at the default 5 ms
    # hand-over it waited behind the frames being handled, the pipe filled and the loop's sends
    # blocked (52-86 ms stalls at rate 2, with the recorder's core far from busy).
    sys.setswitchinterval(0.0005)
    summary: dict = {}
    interrupted = ""
    inbox = Inbox(INBOX_ITEMS)
    threading.Thread(target=_read_pipe, args=(conn, inbox), name="live-sink-pipe", daemon=True).start()
    try:
        done = False
        while not done:
            started = time.monotonic()
            frames: list = []
            for message in inbox.take(timeout_s=0.05, max_items=TAKE_ITEMS):
                if message is None:
                    interrupted, done = "the live process ended without a stop", True
                    break
                kind, body = message
                if kind == "end":
                    summary, done = body, True
                    break
                if kind == "open":  # the channels, once the stream's rate is known
                    sink.open_journal(*body)
                    conn.send(("opened", None))  # the loop starts its stream on this
                    continue
                frames.extend(body)
            if frames:
                sink.handle(frames)
            if sink.journal is not None:
                sink.journal.maybe_flush()
            if not done and config.every_s > 0:
                time.sleep(max(0.0, config.every_s - (time.monotonic() - started)))  # let batches gather
    except Exception:
        interrupted = "sink failed: " + traceback.format_exc().strip().splitlines()[-1]
    finally:
        sink.close({**{k: str(v) for k, v in summary.items()}, **({"interrupted": interrupted} if interrupted else {})})
    try:
        conn.send(("closed", sink.counts()))
    except (OSError, ValueError):
        pass


# Items (frames and raw samples, ~4 a frame: ~10 s at 200 Hz, ~10 MB) read from the pipe and
# not yet handled. Beyond it the reader waits, and so, once the pipe is full, do the frame
# loop's sends: memory stays bounded. (A bound on messages did not bound memory: a batch holds
# 1-40 frames, more the further behind the loop is.)
INBOX_ITEMS = 8000
TAKE_ITEMS = 400  # at most this many handled at a time (~100 frames): memory stays at the inbox's bound


class Inbox:
    """What the reader thread has taken from the pipe, bounded by the items it carries."""

    def __init__(self, max_items: int):
        self.max_items = max_items
        self.messages: collections.deque = collections.deque()
        self.items = 0
        self.cond = threading.Condition()

    def put(self, message) -> None:
        n = len(message[1]) if message is not None and message[0] == "batch" else 1
        with self.cond:
            while self.items >= self.max_items:
                self.cond.wait()
            self.messages.append((message, n))
            self.items += n
            self.cond.notify_all()

    def take(self, timeout_s: float, max_items: int) -> list:
        """The messages waiting, oldest first, up to ``max_items`` items (at least one message),
        after waiting up to ``timeout_s`` for one ([] if none came; None among them for the
        pipe's end)."""
        with self.cond:
            if not self.messages:
                self.cond.wait(timeout_s)
            out, items = [], 0
            while self.messages and (not out or items + self.messages[0][1] <= max_items):
                message, n = self.messages.popleft()
                out.append(message)
                items += n
            self.items -= items
            self.cond.notify_all()
            return out


def _read_pipe(conn, inbox: Inbox) -> None:
    """Drain the frame loop's pipe as fast as it fills. The journal's writes can wait for
    hundreds of ms while the background fsync holds the file (at 400 frames/s the loop's sends
    then stalled for up to 73 ms, at every flush); this thread keeps reading meanwhile. None
    in the inbox: the pipe closed without an "end"."""
    while True:
        try:
            message = conn.recv()
        except (EOFError, OSError):
            inbox.put(None)
            return
        inbox.put(message)
        if message[0] == "end":
            return


class Sink:
    def __init__(self, c: SinkConfig):
        from pipeline import resources

        from .journal import Journal

        self.c = c
        self.tables = resources.provide("strain_tables", c.tables_meta)
        self.gh_cols = [c.coordinates.index(x) for x in GH_COORDINATES]
        self.rc = [c.actuators.index(x) for x in RC_ELEMENTS]
        self.thresholds = np.asarray(c.thresholds, dtype=float)
        self.crossings = maps_stage.CrossingTracker(self.thresholds)
        self.t0_ns: int | None = None
        self.last_period = -1
        self.latest_activation = np.full(len(RC_ELEMENTS), MIN_ACTIVATION)
        shape = (len(maps_stage.MAP_NAMES), len(self.tables.pe), len(self.tables.se))
        self.maps = np.empty(shape, dtype=np.float32)
        self.unsafe = np.empty((1,) + shape[1:])
        self.frames = 0
        self.map_count = 0
        self.view = None
        self.view_url = ""
        self.view_dropped = 0
        self._view_queue: queue.Queue = queue.Queue(maxsize=8)
        self._view_thread = None
        self._pending: list = []
        self._last_view = 0.0
        self._view_frames = 0
        if c.viewer != "none" or c.save_view:
            from pipeline.views.rerun_view import LiveView

            self.view = LiveView(c.meta, c.viewer, scene_hz=c.view_hz, save=c.save_view)
            self.view_url = getattr(self.view, "url", "") or ""
            self._view_thread = threading.Thread(target=self._view_loop, name="live-view", daemon=True)
            self._view_thread.start()
        # Last: a viewer that cannot start leaves no recording behind. Without specs, the
        # journal waits for them (an "open" message: the channels carry the stream's rate).
        self.journal = None if c.specs is None else Journal(c.journal, c.meta, c.live_meta, c.specs, c.flush_s)
        self._cpu_start = time.process_time()

    def open_journal(self, specs: list[Spec], live_meta: dict) -> None:
        from .journal import Journal

        self.c.specs, self.c.live_meta = specs, live_meta
        self.journal = Journal(self.c.journal, self.c.meta, live_meta, specs, self.c.flush_s)
        # The first map layer and pose rows, computed and forgotten now: done at the stream's
        # first frames, their first-time work (tens of ms) kept this core busy while the stream
        # began, and the first 0.5 s of 200 Hz frames took twice their usual time.
        n_rc = len(RC_ELEMENTS)
        maps_stage.map_layer(self.tables, 0.0, np.full(n_rc, 0.1), self.c.path_model, self.thresholds,
                             np.empty_like(self.maps), np.empty_like(self.unsafe[0]))
        maps_stage.pose_rows(self.tables, self.c.path_model, np.array([[0.0, 45.0, 0.0]]), np.full((1, n_rc), 0.1),
                             np.zeros((1, n_rc)), self.thresholds)

    # -- frames ----------------------------------------------------------------------------

    def handle(self, batch: list) -> None:
        frames = []
        for item in batch:
            if item[0] == "raw":
                _, topic, t_ns, values = item
                self.journal.write(topic, t_ns, values)
            else:
                frames.append(item)
        if frames:
            self._frames(frames)

    def _frames(self, frames: list) -> None:
        c, j = self.c, self.journal
        n = len(frames)
        nm = c.n_muscles
        gh_deg = np.empty((n, 3))
        act_rc = np.empty((n, len(RC_ELEMENTS)))
        strain = np.empty((n, len(RC_ELEMENTS)))
        for i, (_, t_ns, r, stats) in enumerate(frames):
            if self.t0_ns is None:
                self.t0_ns = t_ns
            j.write(live_topic("/kinematics/q"), t_ns, r.q)
            j.write(live_topic("/forces/elbow_wrench"), t_ns, r.elbow_wrench)
            if r.skipped:
                x = np.full(len(c.actuators), np.nan)
                gh = np.full(5, np.nan)
                status = np.array([SKIPPED, 0, 0, stats[1], 0])
                strain_row = np.full(len(RC_ELEMENTS), np.nan)
            else:
                x, gh, status, strain_row = r.x, r.gh, r.status, r.strain
            j.write(live_topic("/rmr/activation"), t_ns, x[:nm])
            j.write(live_topic("/rmr/reserve_control"), t_ns, x[nm:])
            j.write(live_topic("/rmr/gh_force"), t_ns, gh)
            j.write(live_topic("/rmr/solver"), t_ns, status)
            j.write(live_topic("/strain/tendon_strain"), t_ns, strain_row)
            j.write(FRAMES, t_ns, stats)
            gh_deg[i] = np.degrees(r.q[self.gh_cols])
            act_rc[i] = x[self.rc]
            strain[i] = strain_row
            for event in self.crossings.update(strain_row):
                j.write(live_topic("/maps/threshold_crossings"), t_ns, np.array(event))
        pose = maps_stage.pose_rows(self.tables, c.path_model, gh_deg, act_rc, strain, self.thresholds)
        map_times, map_rows = [], []
        for i, (_, t_ns, r, _) in enumerate(frames):
            j.write(live_topic("/maps/pose"), t_ns, pose[i])
            if np.isfinite(act_rc[i]).all():
                self.latest_activation = act_rc[i]
            period = int(np.floor((t_ns - self.t0_ns) / 1e9 * c.map_rate_hz + 1e-9)) if c.map_rate_hz > 0 else self.frames + i
            if period > self.last_period:
                self.last_period = period
                # A skipped frame shows the map of the latest solved activations.
                maps_stage.map_layer(self.tables, gh_deg[i, 2], self.latest_activation, c.path_model,
                                     self.thresholds, self.maps, self.unsafe[0])
                layer = self.maps.astype(np.float64)
                j.write(live_topic("/maps/strain"), t_ns, layer)
                j.write(live_topic("/maps/unsafe"), t_ns, self.unsafe)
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

    def _view_batch(self, frames, pose, map_times, map_rows) -> dict:
        """The batch as the offline view's channels (the same entity paths and layout)."""
        from pipeline.channel import Channel

        t = np.array([f[1] for f in frames], dtype=np.int64)
        specs = {s.offline_topic(): s for s in self.c.specs}
        nm = self.c.n_muscles

        def channel(topic, values, times=t):
            s = specs[topic]
            return Channel(topic, s.schema, s.names, s.units, times, np.asarray(values), s.attrs)

        skipped_x = np.full(len(self.c.actuators), np.nan)
        out = {
            "/kinematics/q": channel("/kinematics/q", [f[2].q for f in frames]),
            "/rmr/activation": channel("/rmr/activation", [(skipped_x if f[2].skipped else f[2].x)[:nm] for f in frames]),
            "/rmr/gh_force": channel("/rmr/gh_force", [np.full(5, np.nan) if f[2].skipped else f[2].gh for f in frames]),
            "/strain/tendon_strain": channel("/strain/tendon_strain",
                                             [np.full(8, np.nan) if f[2].skipped else f[2].strain for f in frames]),
            "/forces/elbow_wrench": channel("/forces/elbow_wrench", [f[2].elbow_wrench for f in frames]),
            "/maps/pose": channel("/maps/pose", pose),
        }
        if map_times:
            out["/maps/strain"] = channel("/maps/strain", map_rows, np.array(map_times, dtype=np.int64))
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
