"""The 3-D scene sampled ahead in worker processes (:mod:`pipeline.parallel.workers`), while the view
logs the batch before.

The model's calls hold the GIL, so threads would not run side by side: each worker is a process
with its own OpenSim model (:func:`scene_worker`, built from the model's file and digest, as
:class:`pipeline.views.scene.Scene` builds this process's). The model is deterministic: a
worker's geometry is what :meth:`Scene.sample` gives here, to the bit.
"""

from __future__ import annotations

import signal
import threading
from collections import deque
from concurrent.futures import Future, InvalidStateError
from multiprocessing.connection import wait
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from pipeline.parallel.workers import Worker, WorkerError
from pipeline.views.scene import Geometry, Scene

SCENE_BLOCK = 250  # frames per job: small, so that the workers and this process share even a short window
FACTORY = f"{__name__}.scene_worker"
_TICK_S = 0.1  # how often the dispatcher looks whether it is to stop


def scene_worker(model_file: str, sha: str | None) -> Callable[[tuple[tuple[str, ...], np.ndarray]], Geometry]:
    """A worker's handler (:class:`pipeline.parallel.workers.Worker` factory): the geometry of a block
    of poses ``(names, rows)``. A failing block raises; the caller then samples it itself and
    meets the error there."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the caller's to handle: it closes the workers
    scene = Scene(Path(model_file), sha)

    def handle(job: tuple[tuple[str, ...], np.ndarray]) -> Geometry:
        names, rows = job
        return scene.sample(names, rows)

    return handle


class Job:
    """A block of poses to sample: taken by a worker or by the caller, done when ``future`` is."""

    def __init__(self, names: tuple[str, ...], rows: np.ndarray):
        self.names, self.rows = names, rows
        self.taken = False
        self.future: Future[Geometry] = Future()

    def fail(self, exc: BaseException) -> None:
        try:
            self.future.set_exception(exc)
        except InvalidStateError:  # failed already (the worker died while a block was sent to it)
            pass


class SceneWorker:
    """One worker process and the job it has in hand: it is given one job at a time, so that
    this process samples the blocks no worker has taken."""

    def __init__(self, scene: Scene):
        self.worker = Worker(FACTORY, str(scene.model_file), scene.sha, name="scene worker", wait=False)
        self.proc = self.worker.proc
        self.started = False
        self.idle = False  # ready for a job: set once its model is loaded, and after each result
        self.job: Job | None = None


class SceneSampler:
    """The 3-D scene's geometry at the poses of coming batches, sampled ahead: :meth:`submit`
    queues the poses of a batch in blocks of :data:`SCENE_BLOCK` frames, :meth:`result` returns
    its geometry.

    ``workers`` processes take the queued blocks one at a time while the caller logs the batch
    before; :meth:`result` samples here the blocks no worker has taken (while the workers start,
    or with none), or that a worker failed on (died, or raised: the error then comes from here).
    One dispatcher thread receives the workers' results and hands them the next block; the
    caller's thread only hands blocks to idle workers (:meth:`submit`), under the lock.
    """

    def __init__(self, scene: Scene, workers: int):
        self.scene = scene
        self.lock = threading.Lock()
        self.queue: deque[Job] = deque()  # jobs no one has taken
        self.workers: list[SceneWorker] = []
        for _ in range(workers):
            try:
                self.workers.append(SceneWorker(scene))
            except Exception:  # no process to be had (none left, or this one is a daemon): the blocks are sampled here
                break
        self._stop = threading.Event()
        self.dispatcher = threading.Thread(target=self._dispatch, name="scene-dispatcher", daemon=True)
        if self.workers:
            self.dispatcher.start()

    def submit(self, names: Sequence[str], rows: np.ndarray) -> list[Job]:
        """Queue the poses ``rows`` (k, coordinates) for sampling; the jobs for :meth:`result`."""
        names, rows = tuple(names), np.asarray(rows)
        jobs = [Job(names, rows[a:a + SCENE_BLOCK]) for a in range(0, len(rows), SCENE_BLOCK)]
        with self.lock:
            self.queue.extend(jobs)
            idle = list(self.workers)
        for w in idle:
            self._feed(w)
        return jobs

    def _feed(self, w: SceneWorker) -> None:
        """Give an idle worker the next queued job."""
        with self.lock:
            if not w.idle or not self.queue:
                return
            job = self.queue.popleft()
            job.taken, w.idle, w.job = True, False, job
        try:
            w.worker.send((job.names, job.rows))
        except WorkerError as exc:  # the worker is gone: the caller samples the job
            job.fail(exc)

    def _dispatch(self) -> None:
        """The dispatcher thread: every worker's start and results, until :meth:`close`."""
        while not self._stop.is_set():
            with self.lock:
                live = [w for w in self.workers if w.worker.conn is not None]
            if not live:
                return
            by_conn = {id(w.worker.conn): w for w in live}
            for conn in wait([w.worker.conn for w in live if w.worker.conn is not None], timeout=_TICK_S):
                self._receive(by_conn[id(conn)])

    def _receive(self, w: SceneWorker) -> None:
        if not w.started:
            try:
                w.worker.ready(0)
            except WorkerError:  # could not start: the blocks are sampled elsewhere
                self._drop(w, None)
                return
            w.started = w.idle = True
            self._feed(w)
            return
        try:
            result, error = w.worker.recv(), None
        except WorkerError as exc:  # it raised (and goes on), or died
            result, error = None, exc
        with self.lock:
            job, w.job = w.job, None
            w.idle = w.worker.alive
        if job is not None:
            if error is not None:
                job.fail(error)
            else:
                job.future.set_result(result)
        if not w.worker.alive:
            self._drop(w, error)
        else:
            self._feed(w)

    def _drop(self, w: SceneWorker, error: WorkerError | None) -> None:
        with self.lock:
            w.idle, job, w.job = False, w.job, None
        if job is not None:
            job.fail(error or WorkerError("scene worker could not start"))
        w.worker.close()

    def result(self, jobs: list[Job]) -> Geometry | None:
        """The geometry of the jobs of a batch (None: no frames). The jobs no worker has taken are
        sampled here from the last back (the workers take them from the first on), then the
        workers' results are collected."""
        geos: dict[int, Geometry] = {}
        for k in range(len(jobs) - 1, -1, -1):
            job = jobs[k]
            with self.lock:
                mine = not job.taken
                if mine:
                    self.queue.remove(job)
                    job.taken = True
            if mine:
                geos[k] = self.scene.sample(job.names, job.rows)
        for k, job in enumerate(jobs):
            if k not in geos:
                try:
                    geos[k] = job.future.result()
                except Exception:  # the worker died or failed: the model is here too
                    geos[k] = self.scene.sample(job.names, job.rows)
        return Geometry.concat([geos[k] for k in range(len(jobs))]) if jobs else None

    def close(self) -> None:
        """Stop the dispatcher, then the workers (a block in hand is not waited for)."""
        with self.lock:
            self.queue.clear()
        self._stop.set()
        if self.dispatcher.is_alive():
            self.dispatcher.join()
        for w in self.workers:
            w.worker.close()
        self.workers = []
