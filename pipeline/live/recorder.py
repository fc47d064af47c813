"""The recorder process: a worker of the one protocol (:mod:`pipeline.parallel.workers`), started as
``Worker(RECORDER, config)``, that does with each frame what :class:`pipeline.live.delivery.Sink`
says (journal, maps, view) on the machine's second core (the muscle helper uses a quarter of it).
The frame loop's process only computes; it *posts* each batch of results here and *calls* the
rest.

Requests: ``("view_url", None)`` -> the viewer's address; ``("open", (specs, live_meta))`` -> the
journal opened (once the stream's rate is known); ``("batch", items)``, posted: raw samples and
frames; ``("end", summary)`` -> the counts, once the journal is closed.

The worker protocol's own thread reads the frame loop's pipe into a bounded :class:`Inbox`; a
thread of the recorder's handles what is in it. If the frame loop's process dies, the pipe
closes: the journal is then closed as it stands and marked interrupted.
"""

from __future__ import annotations

import collections
import os
import sys
import threading
import time
import traceback
from multiprocessing import util as mp_util
from typing import Any, Callable

from pipeline.errors import PipelineError
from pipeline.parallel.workers import Worker, WorkerError

from pipeline.live.delivery import Sink, SinkConfig

RECORDER = "pipeline.live.recorder.recorder"  # the worker factory (pipeline.parallel.workers)


# Items (frames and raw samples, ~4 a frame: ~10 s at 200 Hz, ~10 MB) read from the pipe and
# not yet handled. Beyond it the reader waits, and so, once the pipe is full, do the frame
# loop's sends: memory stays bounded. (A bound on messages did not bound memory: a batch holds
# 1-40 frames, more the further behind the loop is.)
INBOX_ITEMS = 8000
TAKE_ITEMS = 400  # at most this many handled at a time (~100 frames): memory stays at the inbox's bound


class Inbox:
    """What the reader has taken from the pipe, bounded by the items it carries."""

    def __init__(self, max_items: int):
        self.max_items = max_items
        self.messages: collections.deque = collections.deque()
        self.items = 0
        self.cond = threading.Condition()

    def put(self, message: Any) -> None:
        n = len(message[1]) if message is not None and message[0] == "batch" else 1
        with self.cond:
            while self.items >= self.max_items:
                self.cond.wait()
            self._append(message, n)

    def close(self) -> None:
        """The pipe's end (None), never refused: the reader is gone."""
        with self.cond:
            self._append(None, 1)

    def _append(self, message: Any, n: int) -> None:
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
            out: list = []
            items = 0
            while self.messages and (not out or items + self.messages[0][1] <= max_items):
                message, n = self.messages.popleft()
                out.append(message)
                items += n
            self.items -= items
            self.cond.notify_all()
            return out


class _Reply:
    """A called request's answer, from the recorder's thread to the protocol's."""

    def __init__(self) -> None:
        self.done = threading.Event()
        self.value: Any = None


class Recorder:
    """The recorder's two threads: the protocol's (:meth:`handle`, reading the pipe, as fast as
    it fills) and its own (:meth:`_run`, the journal, the maps and the view)."""

    def __init__(self, config: SinkConfig):
        self.config = config
        self.sink = Sink(config)
        self.inbox = Inbox(INBOX_ITEMS)
        self.failure: str | None = None
        self.finished = threading.Event()
        self.counts: dict = {}
        self._thread = threading.Thread(target=self._run, name="live-recorder")
        self._thread.start()
        # The protocol's loop ends when the pipe closes or the worker is closed; then, before the
        # process waits for this thread, the inbox is told (the pipe's end: the journal closes,
        # interrupted unless the session had ended).
        mp_util.Finalize(None, self.inbox.close, exitpriority=10)

    def handle(self, request: tuple[str, Any]) -> Any:
        kind, body = request
        if kind == "view_url":
            return self.sink.view_url
        if kind == "batch":
            # The journal's writes can wait for hundreds of ms while the background fsync holds
            # the file (at 400 frames/s the loop's sends then stalled for up to 73 ms, at every
            # flush); queued here, the pipe keeps being read meanwhile.
            if self.failure is not None:
                raise RuntimeError(self.failure)
            self.inbox.put(("batch", body))
            return None
        reply = _Reply()
        self.inbox.put((kind, body, reply))
        while not reply.done.wait(0.1):
            if self.finished.is_set() and not reply.done.is_set():
                if kind == "end":
                    return self.counts
                raise RuntimeError(self.failure or "the recorder has stopped")
        return reply.value

    def _run(self) -> None:
        sink, every_s = self.sink, self.config.every_s
        summary: dict = {}
        interrupted = ""
        end: _Reply | None = None
        try:
            done = False
            while not done:
                started = time.monotonic()
                frames: list = []
                for message in self.inbox.take(timeout_s=0.05, max_items=TAKE_ITEMS):
                    if message is None:
                        interrupted, done = "the live process ended without a stop", True
                        break
                    kind, body = message[0], message[1]
                    if kind == "end":
                        summary, end, done = body, message[2], True
                        break
                    if kind == "open":  # the channels, once the stream's rate is known
                        sink.open_journal(*body)
                        message[2].done.set()  # the loop starts its stream on this
                        continue
                    frames.extend(body)
                if frames:
                    sink.handle(frames)
                if sink.journal is not None:
                    sink.journal.maybe_flush()
                if not done and every_s > 0:
                    time.sleep(max(0.0, every_s - (time.monotonic() - started)))  # let batches gather
        except Exception:
            interrupted = "sink failed: " + traceback.format_exc().strip().splitlines()[-1]
            self.failure = interrupted
        finally:
            try:
                sink.close({**{k: str(v) for k, v in summary.items()},
                            **({"interrupted": interrupted} if interrupted else {})})
            finally:
                self.counts = sink.counts()
                self.finished.set()
        if end is not None:
            end.value = self.counts
            end.done.set()


def recorder(config: SinkConfig) -> Callable[[tuple[str, Any]], Any]:
    """The worker factory: the recorder built (viewer started, tables loaded), its handler."""
    if config.nice:
        # Before any thread starts (the journal's, the viewer's, the recorder's): they inherit it.
        try:
            os.nice(config.nice)
        except OSError:
            pass
    # The pipe's reader needs the interpreter lock after every read; at the default 5 ms
    # hand-over it waited behind the frames being handled, the pipe filled and the loop's sends
    # blocked (52-86 ms stalls at rate 2, with the recorder's core far from busy).
    sys.setswitchinterval(0.0005)
    return Recorder(config).handle


class RecorderClient:
    """The frame loop's side of the recorder: the worker started, its viewer's address, the
    journal opened, batches posted, the end (see the module's docstring)."""

    def __init__(self, config: SinkConfig, timeout_s: float = 120.0):
        self.worker = Worker(RECORDER, config, name="the recorder", wait=False)
        try:
            if not self.worker.ready(timeout_s):
                raise WorkerError(f"the recorder could not start (no reply in {timeout_s:g} s)")
            self.view_url: str = self.worker.call(("view_url", None)) or ""
        except WorkerError as exc:
            self.worker.close(timeout_s=5)
            raise PipelineError(f"live mode: {exc}") from None

    @property
    def proc(self) -> Any:
        return self.worker.proc

    def open(self, specs: list, live_meta: dict) -> None:
        """Ask for the journal (it opens on the recorder's core while this one rehearses)."""
        self.worker.send(("open", (specs, live_meta)))

    def opened(self, record: Any, timeout_s: float = 60.0) -> None:
        """Wait for the journal asked for by :meth:`open`."""
        try:
            if not self.worker.poll(timeout_s):
                raise WorkerError(f"no reply in {timeout_s:g} s")
            self.worker.recv()
        except WorkerError as exc:
            raise PipelineError(f"live mode: the recorder could not open {record} ({exc})") from None

    def post(self, batch: list) -> int:
        """Send the batch (and empty it); the ns it took (a full pipe blocks)."""
        if not batch:
            return 0
        start = time.monotonic_ns()
        self.worker.post(("batch", list(batch)))
        batch.clear()
        return time.monotonic_ns() - start

    def end(self, summary: dict, timeout_s: float = 60.0) -> dict:
        """The session's end: the journal closed; the recorder's counts ({} if it did not say)."""
        try:
            self.worker.send(("end", summary))
            if self.worker.poll(timeout_s):
                counts = self.worker.recv()
                return counts if isinstance(counts, dict) else {}
        except WorkerError:
            pass
        return {}

    def close(self, timeout_s: float = 30.0) -> None:
        self.worker.close(timeout_s=timeout_s)
