"""Starting helper processes: the one place that says how.

Helpers are started with "spawn" (OpenSim and the BLAS thread pools do not survive a fork
reliably). Each helper is one of several processes sharing two cores and works on small
matrices, so its BLAS libraries (numpy's and scipy's OpenBLAS) must not start thread pools of
their own: idle pool threads spin, on whichever core, for a while after each call. The libraries
read ``OPENBLAS_NUM_THREADS`` once, when they load, which in a spawned child is before any of
its code runs; so it is set here, in the parent's environment, while the child starts.
"""

from __future__ import annotations

import multiprocessing as mp
import os
from contextlib import contextmanager
from typing import Iterator

BLAS_THREADS = "OPENBLAS_NUM_THREADS"


_LIMIT: int | None = None  # set by :func:`limited`


def cores() -> int:
    """The cores this process may use: those it may run on, or fewer inside :func:`limited`."""
    if _LIMIT is not None:
        return _LIMIT
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


def context():
    return mp.get_context("spawn")


def start(target, *args, name: str | None = None) -> mp.process.BaseProcess:
    """A helper process running ``target(*args)``: spawned, a daemon (it ends with this
    process), its BLAS single-threaded."""
    proc = context().Process(target=target, args=args, name=name, daemon=True)
    with single_threaded_blas():
        proc.start()
    return proc


@contextmanager
def single_threaded_blas() -> Iterator[None]:
    """Processes started in this block load their BLAS with one thread (unless the user set
    ``OPENBLAS_NUM_THREADS``); this process's own setting is restored after."""
    before = os.environ.get(BLAS_THREADS)
    os.environ.setdefault(BLAS_THREADS, "1")
    try:
        yield
    finally:
        if before is None:
            os.environ.pop(BLAS_THREADS, None)
        else:
            os.environ[BLAS_THREADS] = before


@contextmanager
def limited(n: int) -> Iterator[None]:
    """Inside the block, :func:`cores` says ``n``: whatever sizes its helpers by the cores starts
    that many (``n`` = 1: none). A study's worker is one core of a cluster that runs one task per
    core, so its tasks must not start helpers of their own."""
    global _LIMIT
    before, _LIMIT = _LIMIT, n
    try:
        yield
    finally:
        _LIMIT = before
