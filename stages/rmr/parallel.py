"""Frame matrices built by worker processes while the main process solves.

The OpenSim part of a frame (state update, muscle equilibrium, one dynamics solve, the path
forces) takes about three times as long as the SOCP, and it does not depend on the previous
frame's solution: only the activation bounds do. So on a machine with two cores the matrices of
frames k+1, k+2, ... are built by workers (frame k by worker k mod W) while the main process
solves frame k. Each worker loads its own copy of the prepared model; the results are the same
numbers, bit for bit, as building them in the main process.

Workers are started by :mod:`pipeline.processes` and kept for the life of the process, one pool
per model file.
"""

from __future__ import annotations

import atexit
import time
from pathlib import Path
from typing import Iterator

import numpy as np

from pipeline import processes
from pipeline.errors import PipelineError

LOOKAHEAD_PER_WORKER = 4


def default_workers() -> int:
    cores = processes.cores()
    return max(cores - 1, 1) if cores >= 2 else 0


def _worker(conn, model_file: str, sha256: str | None) -> None:
    try:
        from pipeline import model
        from .dynamics import FrameDynamics
        from . import frame_matrices

        mdl, state = model.load_for_rmr(model_file, sha256)
        fd = FrameDynamics(mdl, state)
        conn.send(("ready", None))
    except Exception as exc:  # reported to the parent as one line
        conn.send(("error", f"{type(exc).__name__}: {exc}"))
        return
    while True:
        task = conn.recv()
        if task is None:
            break
        k, t, q, qd, wrench = task
        try:
            conn.send((k, tuple(frame_matrices(fd, t, q, qd, wrench=wrench))))
        except Exception as exc:
            conn.send((k, f"{type(exc).__name__}: {exc}"))


class MatrixWorkers:
    _pools: dict[tuple, "MatrixWorkers"] = {}

    @classmethod
    def shared(cls, model_file: Path, sha256: str | None, workers: int) -> "MatrixWorkers":
        key = (str(model_file), sha256, workers)
        pool = cls._pools.get(key)
        if pool is None or not pool.alive():
            pool = cls._pools[key] = cls(model_file, sha256, workers)
        return pool

    def __init__(self, model_file: Path, sha256: str | None, workers: int):
        ctx = processes.context()
        self.conns, self.procs = [], []
        for _ in range(workers):
            parent, child = ctx.Pipe()
            proc = processes.start(_worker, child, str(model_file), sha256)
            child.close()
            self.conns.append(parent)
            self.procs.append(proc)
        for conn in self.conns:
            kind, message = conn.recv()
            if kind != "ready":
                self.close()
                raise PipelineError(f"stage rmr: a matrix worker could not start ({message})")
        atexit.register(self.close)

    def alive(self) -> bool:
        return all(p.is_alive() for p in self.procs)

    def frames(self, times: np.ndarray, q: np.ndarray, qd: np.ndarray, wrench: np.ndarray | None = None) -> Iterator:
        """The matrices of every frame, in order, built ahead by the workers."""
        from .dynamics import FrameMatrices

        n, w = len(times), len(self.conns)
        sent = 0
        ahead = LOOKAHEAD_PER_WORKER * w
        for k in range(n):
            while sent < min(n, k + ahead):
                self.conns[sent % w].send((sent, float(times[sent]), q[sent], qd[sent],
                                           None if wrench is None else wrench[sent]))
                sent += 1
            got, result = self.conns[k % w].recv()
            if isinstance(result, str) or got != k:
                self.close()
                raise PipelineError(f"stage rmr: matrix worker failed on frame {k} ({result})")
            yield FrameMatrices(*result)

    def close(self) -> None:
        for conn in self.conns:
            try:
                conn.send(None)
            except (OSError, ValueError):
                pass
        for proc in self.procs:
            proc.join(timeout=2)
            if proc.is_alive():
                proc.kill()
        self.conns, self.procs = [], []


# --- the next frame's matrices, built before it arrives (live mode) ----------------------------

# What the helper writes for a pose: the frame's matrices without the elbow wrench, and the
# wrench's effect per unit component (they are linear in it), so that the frame loop only adds
# the measured wrench's share once the frame is in.
AHEAD_OUTPUTS = ("udot0", "A_acc", "F0", "A_f", "E_udot", "E_F", "axis")


def _ahead_worker(conn, model_file: str, sha256: str | None, shm_name: str, layout: dict) -> None:
    from multiprocessing import shared_memory

    try:
        from pipeline import model
        from .dynamics import FrameDynamics

        mdl, state = model.load_for_rmr(model_file, sha256)
        fd = FrameDynamics(mdl, state)
        shm = shared_memory.SharedMemory(name=shm_name)
        views = _views(shm.buf, layout)
        conn.send_bytes(b"ready")
    except Exception as exc:  # reported to the parent as one line
        conn.send_bytes(f"error {type(exc).__name__}: {exc}".encode())
        return
    try:
        while True:
            try:
                msg = conn.recv_bytes()
            except EOFError:
                break
            if msg == b"stop":
                break
            try:
                fd.set_frame(float(views["t"][0]), views["q"], views["qd"])
                parts = (*fd.fast_matrices(), *fd.elbow_wrench_basis(), fd.glenoid_axis())
                for name, value in zip(AHEAD_OUTPUTS, parts):
                    views[name][...] = value
                conn.send_bytes(b"ok")
            except Exception as exc:
                conn.send_bytes(f"error {type(exc).__name__}: {exc}".encode())
    finally:
        del views
        shm.close()


def _views(buf, layout: dict) -> dict[str, np.ndarray]:
    out, offset = {}, 0
    for name, shape in layout.items():
        count = int(np.prod(shape))
        out[name] = np.ndarray(shape, dtype=np.float64, buffer=buf, offset=offset)
        offset += 8 * count
    return out


class AheadWorker:
    """A second process that builds a pose's frame matrices (all but the elbow wrench's share,
    :data:`AHEAD_OUTPUTS`) while this process does other work: live mode gives it the next
    frame's predicted pose. Inputs and results go through shared memory; a short message each
    way says when. The numbers are those :func:`stages.rmr.frame_matrices` gives, bit for bit."""

    def __init__(self, model_file: Path, sha256: str | None, n_coords: int, n_x: int):
        from multiprocessing import shared_memory

        self.layout = {"t": (1,), "q": (n_coords,), "qd": (n_coords,), "udot0": (n_coords,), "A_acc": (n_coords, n_x),
                       "F0": (3,), "A_f": (3, n_x), "E_udot": (n_coords, 3), "E_F": (3, 3), "axis": (3,)}
        size = 8 * sum(int(np.prod(s)) for s in self.layout.values())
        self.shm = shared_memory.SharedMemory(create=True, size=size)
        self.views = _views(self.shm.buf, self.layout)
        ctx = processes.context()
        self.conn, child = ctx.Pipe()
        self.proc = processes.start(_ahead_worker, child, str(model_file), sha256, self.shm.name, self.layout)
        child.close()
        try:
            reply = self.conn.recv_bytes() if self.conn.poll(120) else b"error: no reply in 120 s"
        except EOFError:
            reply = b"error: it exited"
        if reply != b"ready":
            self.close()
            raise PipelineError(f"live mode: the matrix helper could not start ({reply.decode()[6:]})")
        # Poses sent whose reply has not been received: at most 2, the newest and, behind it, one
        # the loop gave up waiting for (its reply, when it comes, is dropped). A helper late for
        # one frame then starts on the next as soon as it is free, rather than the next frame
        # finding it busy and building its matrices in the loop too (at 200 Hz half the frames
        # of a slow spell did that, one late frame and one unasked after it, by turns).
        self.in_flight = 0
        self.submitted_ns = 0  # when the newest pose was asked for (monotonic ns)

    def _collect(self, timeout_s: float | None) -> bool:
        """Receive one reply (within ``timeout_s``; None: wait); False if none came."""
        if timeout_s is not None and not self.conn.poll(max(timeout_s, 0.0)):
            return False
        reply = self.conn.recv_bytes()
        self.in_flight -= 1
        if reply != b"ok":
            raise PipelineError(f"live mode: the matrix helper failed ({reply.decode()[6:]})")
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
        self.conn.send_bytes(b"go")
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
        try:
            self.conn.send_bytes(b"stop")
        except (OSError, ValueError):
            pass
        self.proc.join(timeout=2)
        if self.proc.is_alive():
            self.proc.kill()
        self.views = {}
        try:
            self.shm.close()
            self.shm.unlink()
        except (FileNotFoundError, BufferError):
            pass
