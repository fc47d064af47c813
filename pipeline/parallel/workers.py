"""Helper processes that serve requests: the one protocol every worker of the project speaks.

A worker is started with the dotted name of a *factory* and its arguments. In the worker the
factory builds whatever the work needs (an OpenSim model, a scene) and returns the handler, a
callable ``handle(request) -> reply``; then the worker answers requests one at a time, in order,
until it is closed or its parent dies. Errors travel as one line of text:

- the factory raises: :meth:`Worker.start` raises :class:`WorkerError` with its message;
- the handler raises: that request's :meth:`Worker.recv` raises it, and the worker goes on;
- the worker dies: the next :meth:`Worker.recv` raises it.

A request sent with :meth:`Worker.post` is one-way (a stream of samples to a recorder): its reply
is dropped, and an error in it ends the worker, whose last word is then that error (the parent
sees it at its next :meth:`Worker.recv`, or from :meth:`Worker.close`).

Processes are started by :mod:`pipeline.parallel.processes` (spawned, daemonic, single-threaded BLAS).
Requests and replies are pickled over a pipe; bulk arrays that must not be copied go through
shared memory that the caller names in the factory's arguments.
"""

from __future__ import annotations

import importlib
from multiprocessing.connection import Connection
from typing import Any, Callable

from pipeline.parallel import processes
from pipeline.errors import PipelineError

_READY, _OK, _FAILED = "ready", "ok", "failed"
_CALL, _POST = "call", "post"


class WorkerError(PipelineError):
    """A worker could not start, failed a request or died."""


def _line(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return f"{type(exc).__name__}: {text[0]}" if text else type(exc).__name__


def _resolve(factory: str) -> Callable[..., Callable[[Any], Any]]:
    module, _, name = factory.rpartition(".")
    return getattr(importlib.import_module(module), name)


def _serve(conn: Connection, factory: str, args: tuple) -> None:
    try:
        _serve_requests(conn, factory, args)
    except (EOFError, OSError):  # the parent closed the pipe, or is gone: nobody to answer
        return


def _serve_requests(conn: Connection, factory: str, args: tuple) -> None:
    try:
        handle = _resolve(factory)(*args)
    except Exception as exc:
        conn.send((_FAILED, _line(exc)))
        return
    conn.send((_READY, None))
    while True:
        try:
            request = conn.recv()
        except (EOFError, OSError):  # the parent is gone
            return
        if request is None:
            return
        kind, body = request
        try:
            reply = handle(body)
        except Exception as exc:
            conn.send((_FAILED, _line(exc)))
            if kind == _POST:
                return
            continue
        if kind == _CALL:
            conn.send((_OK, reply))


class Worker:
    """One helper process (see the module's docstring).

    Parameters
    ----------
    factory : str
        Dotted name of ``factory(*args) -> handle``, importable in a fresh interpreter.
    *args
        Picklable arguments of the factory.
    name : str
        What the worker is, for messages ("matrix worker").
    wait : bool
        Wait for the factory to finish (else call :meth:`ready` later).
    """

    def __init__(self, factory: str, *args: Any, name: str = "worker", wait: bool = True):
        self.name = name
        parent, child = processes.context().Pipe()
        self.proc = processes.start(_serve, child, factory, args, name=name)
        child.close()
        self.conn: Connection | None = parent
        self._started = False
        if wait:
            self.ready()

    def ready(self, timeout_s: float | None = None) -> bool:
        """Whether the worker has started (waiting up to ``timeout_s``; None: until it has);
        raises :class:`WorkerError` when its factory failed."""
        if self._started:
            return True
        if timeout_s is not None and not self.poll(timeout_s):
            return False
        kind, message = self._recv()
        if kind != _READY:
            self.close()
            raise WorkerError(f"{self.name} could not start ({message})")
        self._started = True
        return True

    @property
    def alive(self) -> bool:
        return self.conn is not None and self.proc.is_alive()

    def send(self, request: Any) -> None:
        """Queue a request (the worker answers requests in the order they were sent)."""
        self._send((_CALL, request))

    def post(self, request: Any) -> None:
        """Send a one-way request: no reply (see the module's docstring)."""
        self._send((_POST, request))

    def _send(self, message: tuple[str, Any]) -> None:
        if self.conn is None:
            raise WorkerError(f"{self.name} is closed")
        try:
            self.conn.send(message)
        except (OSError, ValueError):
            raise self._died() from None

    def poll(self, timeout_s: float | None = 0.0) -> bool:
        """Whether a reply (or the worker's end) can be received without waiting longer than
        ``timeout_s``."""
        return self.conn is not None and self.conn.poll(timeout_s)

    def recv(self) -> Any:
        """The reply to the oldest unanswered request."""
        self.ready()
        kind, reply = self._recv()
        if kind != _OK:
            raise WorkerError(f"{self.name} failed ({reply})")
        return reply

    def call(self, request: Any) -> Any:
        self.send(request)
        return self.recv()

    def _recv(self) -> tuple[str, Any]:
        if self.conn is None:
            raise WorkerError(f"{self.name} is closed")
        try:
            return self.conn.recv()
        except (EOFError, OSError):
            raise self._died() from None

    def _died(self) -> WorkerError:
        self.proc.join(timeout=1.0)
        code = self.proc.exitcode
        return WorkerError(f"{self.name} died" + (f" (exit code {code})" if code is not None else ""))

    def close(self, timeout_s: float = 2.0) -> str | None:
        """Ask the worker to end, and make sure it has; returns the error that ended it early,
        if one did (a failed :meth:`post`), else None."""
        error = None
        if self.conn is not None:
            try:
                while self.conn.poll(0):
                    kind, message = self.conn.recv()
                    if kind == _FAILED:
                        error = message
            except (EOFError, OSError):
                pass
            try:
                self.conn.send(None)
            except (OSError, ValueError):
                pass
            self.conn.close()
            self.conn = None
        self.proc.join(timeout=timeout_s)
        if self.proc.is_alive():
            self.proc.kill()
            self.proc.join(timeout=timeout_s)
        return error

    def kill(self) -> None:
        """End the worker at once (a test's way to lose one)."""
        self.proc.kill()
        self.proc.join()
