"""Frame matrices built by worker processes (:mod:`pipeline.parallel.workers`) while this one solves.

The OpenSim part of a frame (state update, muscle equilibrium, one dynamics solve, the path
forces) takes about three times as long as the SOCP, and it does not depend on the previous
frame's solution: only the activation bounds do. So:

- offline, :class:`MatrixWorkers` builds the matrices of frames k+1, k+2, ... (frame k by worker
  k mod W, up to :data:`LOOKAHEAD_PER_WORKER` frames per worker ahead) while the main process
  solves frame k;
- live, :class:`AheadWorker` builds the next frame's matrices from its predicted pose while the
  main process does the rest of the frame; inputs and results go through shared memory.

Each worker builds its own copy of the prepared model from the :class:`~.dynamics.PreparedModel`'s
file and digest (the factories below are the one place of the kernels that builds a model: a
worker's copy, not a stage opening a file). The results are the same numbers, bit for bit, as
building the matrices in the main process.
"""

from __future__ import annotations

import atexit
import importlib
import time
from multiprocessing import shared_memory
from typing import Any, Callable, Iterator

import numpy as np

from pipeline.parallel import processes
from pipeline.errors import PipelineError
from pipeline.parallel.workers import Worker, WorkerError

from pipeline.kernels.rmr.dynamics import FrameDynamics, FrameMatrices, PreparedModel, frame_matrices

LOOKAHEAD_PER_WORKER = 4
Layout = dict[str, tuple[int, ...]]


def default_workers() -> int:
    """Matrix workers for the offline loop: one per core beyond this one's, none on one core."""
    cores = processes.cores()
    return max(cores - 1, 1) if cores >= 2 else 0


def _frame_dynamics(rebuild: str, model_file: str, sha256: str) -> FrameDynamics:
    """In a worker: its own prepared model (the same one the main process has), built by the
    function the model names (:attr:`~.dynamics.PreparedModel.rebuild`): the kernels load nothing."""
    module, _, function = rebuild.rpartition(".")
    if not module:
        raise PipelineError("stage rmr: the prepared model cannot be rebuilt in a helper process (no rebuild)")
    return FrameDynamics(getattr(importlib.import_module(module), function)(model_file, sha256))


def _rebuild_args(rmr_model: PreparedModel) -> tuple[str, str, str]:
    return rmr_model.rebuild, str(rmr_model.file), rmr_model.sha256


# --- offline: a pool building the coming frames' matrices -----------------------------------


def matrix_handler(rebuild: str, model_file: str, sha256: str) -> Callable[[tuple], tuple]:
    """Worker factory: a handler of (k, t, q, qd, wrench) -> (k, the frame's matrices)."""
    fd = _frame_dynamics(rebuild, model_file, sha256)

    def handle(request: tuple) -> tuple:
        k, t, q, qd, wrench = request
        return k, tuple(frame_matrices(fd, t, q, qd, wrench=wrench))

    return handle


class MatrixWorkers:
    """Worker processes that build frame matrices ahead of the frame loop; kept for the life of
    the process, one pool per model and size (:meth:`shared`)."""

    _pools: dict[tuple[str, str, int], "MatrixWorkers"] = {}

    @classmethod
    def shared(cls, rmr_model: PreparedModel, workers: int) -> "MatrixWorkers":
        key = (str(rmr_model.file), rmr_model.sha256, workers)
        pool = cls._pools.get(key)
        if pool is None or not pool.alive():
            pool = cls._pools[key] = cls(rmr_model, workers)
        return pool

    def __init__(self, rmr_model: PreparedModel, workers: int):
        factory = f"{__name__}.matrix_handler"
        # Started together, then waited for: the models load in parallel.
        self.workers = [Worker(factory, *_rebuild_args(rmr_model), name="stage rmr: a matrix worker",
                               wait=False) for _ in range(workers)]
        self.pending = [0] * workers  # requests sent to each worker whose reply is not received
        try:
            for w in self.workers:
                w.ready()
        except WorkerError:
            self.close()
            raise
        atexit.register(self.close)

    def alive(self) -> bool:
        return bool(self.workers) and all(w.alive for w in self.workers)

    def _drain(self) -> None:
        """Receive what an abandoned :meth:`frames` left in flight, so the next starts clean."""
        for i, w in enumerate(self.workers):
            while self.pending[i]:
                self.pending[i] -= 1
                w.recv()

    def frames(self, times: np.ndarray, q: np.ndarray, qd: np.ndarray,
               wrench: np.ndarray | None = None) -> Iterator[FrameMatrices]:
        """The matrices of every frame, in order, built ahead by the workers."""
        n, w = len(times), len(self.workers)
        if not w:
            raise PipelineError("stage rmr: the matrix workers are closed")
        try:
            self._drain()
        except WorkerError:
            self.close()
            raise
        sent = 0
        ahead = LOOKAHEAD_PER_WORKER * w
        for k in range(n):
            try:
                while sent < min(n, k + ahead):
                    self.workers[sent % w].send((sent, float(times[sent]), q[sent], qd[sent],
                                                 None if wrench is None else wrench[sent]))
                    self.pending[sent % w] += 1
                    sent += 1
                self.pending[k % w] -= 1
                got, result = self.workers[k % w].recv()
            except WorkerError as exc:
                self.close()
                raise PipelineError(f"{exc} on frame {k}") from None
            if got != k:
                self.close()
                raise PipelineError(f"stage rmr: a matrix worker answered frame {got} for frame {k}")
            yield FrameMatrices(*result)

    def close(self) -> None:
        for w in self.workers:
            w.close()
        self.workers, self.pending = [], []


# --- live: the next frame's matrices, built before it arrives --------------------------------

# What the helper writes for a pose: the frame's matrices without the elbow wrench, and the
# wrench's effect per unit component (they are linear in it), so that the frame loop only adds
# the measured wrench's share once the frame is in.
AHEAD_OUTPUTS = ("udot0", "A_acc", "F0", "A_f", "E_udot", "E_F", "axis")


def _views(buf: Any, layout: Layout) -> dict[str, np.ndarray]:
    out, offset = {}, 0
    for name, shape in layout.items():
        count = int(np.prod(shape))
        out[name] = np.ndarray(shape, dtype=np.float64, buffer=buf, offset=offset)
        offset += 8 * count
    return out


def ahead_handler(rebuild: str, model_file: str, sha256: str, shm_name: str, layout: Layout) -> Callable[[Any], bool]:
    """Worker factory: a handler that builds the pose in the shared memory ``shm_name`` into it
    (:data:`AHEAD_OUTPUTS`)."""
    fd = _frame_dynamics(rebuild, model_file, sha256)
    shm = shared_memory.SharedMemory(name=shm_name)

    def handle(request: Any) -> bool:
        # Views for this request only: none outlives it, so the segment closes cleanly when the
        # worker ends.
        views = _views(shm.buf, layout)
        fd.set_frame(float(views["t"][0]), views["q"], views["qd"])
        parts = (*fd.fast_matrices(), *fd.elbow_wrench_basis(), fd.glenoid_axis())
        for name, value in zip(AHEAD_OUTPUTS, parts):
            views[name][...] = value
        return True

    return handle


class AheadWorker:
    """A second process that builds a pose's frame matrices (all but the elbow wrench's share,
    :data:`AHEAD_OUTPUTS`) while this process does other work: live mode gives it the next
    frame's predicted pose. Inputs and results go through shared memory; a short message each
    way says when. The numbers are those :func:`~.dynamics.frame_matrices` gives, bit for bit.

    Parameters
    ----------
    rmr_model : PreparedModel
        The model prepared for the solve (the ``rmr_model`` resource); the helper builds its own
        copy from its file and digest.
    n_coords, n_x : int
        Coordinates and decision variables of the model (:class:`~.dynamics.FrameDynamics`).
    """

    def __init__(self, rmr_model: PreparedModel, n_coords: int, n_x: int):
        self.layout: Layout = {"t": (1,), "q": (n_coords,), "qd": (n_coords,), "udot0": (n_coords,),
                               "A_acc": (n_coords, n_x), "F0": (3,), "A_f": (3, n_x), "E_udot": (n_coords, 3),
                               "E_F": (3, 3), "axis": (3,)}
        size = 8 * sum(int(np.prod(s)) for s in self.layout.values())
        self.shm = shared_memory.SharedMemory(create=True, size=size)
        self.views = _views(self.shm.buf, self.layout)
        self.worker = Worker(f"{__name__}.ahead_handler", *_rebuild_args(rmr_model), self.shm.name, self.layout, name="live mode: the matrix helper", wait=False)
        try:
            started = self.worker.ready(timeout_s=120)
        except WorkerError:
            self.close()
            raise
        if not started:
            self.close()
            raise PipelineError("live mode: the matrix helper could not start (no reply in 120 s)")
        # Poses sent whose reply has not been received: at most 2, the newest and, behind it, one
        # the loop gave up waiting for (its reply, when it comes, is dropped). A helper late for
        # one frame then starts on the next as soon as it is free, rather than the next frame
        # finding it busy and building its matrices in the loop too (at 200 Hz half the frames
        # of a slow spell did that, one late frame and one unasked after it, by turns).
        self.in_flight = 0
        self.submitted_ns = 0  # when the newest pose was asked for (monotonic ns)

    @property
    def proc(self) -> Any:
        """The helper's process (its ``pid``: what a test stops to hold the helper's core)."""
        return self.worker.proc

    def _collect(self, timeout_s: float | None) -> bool:
        """Receive one reply (within ``timeout_s``; None: wait); False if none came. A failed
        pose raises :class:`~pipeline.parallel.workers.WorkerError` ("live mode: the matrix helper failed (...)")."""
        if timeout_s is not None and not self.worker.poll(max(timeout_s, 0.0)):
            return False
        try:
            self.worker.recv()
        finally:
            self.in_flight -= 1
        return True

    def _drop_stale(self, timeout_s: float | None) -> bool:
        """Receive the replies of poses older than the newest; False if they did not all come."""
        while self.in_flight > 1:
            if not self._collect(timeout_s):
                return False
        return True

    def ready(self) -> bool:
        """True when a submit would not wait (at most one pose in flight)."""
        self._drop_stale(0.0)
        return self.in_flight <= 1

    def submit(self, t: float, q: np.ndarray, qd: np.ndarray) -> None:
        """Ask for a pose's matrices. The helper reads its inputs when it starts a pose, so they
        may be written while it finishes an older one (whose reply is then dropped)."""
        self._drop_stale(None)
        v = self.views
        v["t"][0], v["q"][:], v["qd"][:] = t, q, qd
        self.worker.send("pose")
        self.in_flight += 1
        self.submitted_ns = time.monotonic_ns()

    def result(self, deadline_ms: float | None = None) -> tuple[np.ndarray, ...] | None:
        """The newest submitted pose's :data:`AHEAD_OUTPUTS` (copies: the buffers are reused), or
        None if they are not in ``deadline_ms`` after its submit (it stays in flight: a later
        submit drops its reply)."""
        if self.in_flight == 0:
            raise PipelineError("live mode: no pose was asked of the matrix helper")
        left = None
        if deadline_ms is not None:
            left = (self.submitted_ns - time.monotonic_ns()) / 1e9 + deadline_ms / 1e3
        if not self._drop_stale(left):
            return None
        if deadline_ms is not None:
            left = (self.submitted_ns - time.monotonic_ns()) / 1e9 + deadline_ms / 1e3
        if not self._collect(left):
            return None
        v = self.views
        return tuple(v[name].copy() for name in AHEAD_OUTPUTS)

    def close(self) -> None:
        if hasattr(self, "worker"):  # (not when starting it failed)
            self.worker.close()
        self.views = {}
        try:
            self.shm.close()
            self.shm.unlink()
        except (FileNotFoundError, BufferError):
            pass
