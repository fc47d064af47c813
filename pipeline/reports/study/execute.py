"""Where a study's (or a run's) tasks execute: a Dask cluster.

Why Dask (distributed): it is the Python ecosystem's engine for many independent, uneven tasks
on one machine or a cluster, with the same client code for both. A ``LocalCluster`` is a
scheduler and one worker process per core on this machine; ``tcp://HOST:PORT`` is any running
scheduler, e.g. one that dask-jobqueue's ``SLURMCluster`` started with its workers as Slurm jobs
(README, "Studies on a cluster"). A worker runs one task at a time (one thread), and a task runs
in one process (:mod:`.tasks`), so one worker is one core.

A task that raises is retried once (``retries=1``), then reported as failed with its error; a
task whose worker dies is given to another worker by the scheduler (up to
``distributed.scheduler.allowed-failures`` deaths). Nothing is silently missing: the caller
gets every task back as done or failed.
"""

from __future__ import annotations

import logging
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any, Callable, Iterator

from pipeline.parallel import processes
from pipeline.errors import PipelineError

CONNECT_TIMEOUT_S = 10.0
WORKERS_TIMEOUT_S = 60.0  # a scheduler with no worker after this long is an error, not a wait


def check_scheduler(value: str, option: str = "--scheduler") -> str:
    if value == "local" or value.startswith(("tcp://", "tls://")):
        return value
    raise PipelineError(f"option {option} {value!r}: expected local or a scheduler address tcp://HOST:PORT")


@contextmanager
def connect(scheduler: str, workers: int | None = None, option: str = "--scheduler") -> Iterator[Any]:
    """A ``distributed.Client`` on ``scheduler`` (``local``: a LocalCluster of ``workers``
    processes, default one per core; else the address of a running scheduler)."""
    import distributed

    check_scheduler(scheduler, option)
    if scheduler == "local":
        n = workers or processes.cores()
        if n < 1:
            raise PipelineError(f"option --workers {n}: must be at least 1")
        cluster = distributed.LocalCluster(n_workers=n, threads_per_worker=1, processes=True,
                                           dashboard_address=None, silence_logs=logging.ERROR)
        try:
            with distributed.Client(cluster) as client:
                yield client
        finally:
            cluster.close()
        return
    if workers is not None:
        raise PipelineError(f"option --workers: only with --scheduler local (the scheduler {scheduler} has its own workers)")
    try:
        client = distributed.Client(scheduler, timeout=f"{CONNECT_TIMEOUT_S}s")
    except (OSError, TimeoutError) as exc:
        raise PipelineError(f"option {option} {scheduler}: no Dask scheduler answers there ({type(exc).__name__})") from None
    try:
        try:
            client.wait_for_workers(1, timeout=WORKERS_TIMEOUT_S)
        except TimeoutError:
            raise PipelineError(f"option {option} {scheduler}: no worker joined the scheduler in {WORKERS_TIMEOUT_S:g} s") from None
        yield client
    finally:
        client.close()


def worker_count(client: Any) -> int:
    return len(client.scheduler_info(n_workers=-1)["workers"])


@dataclass
class Outcome:
    """What became of one task."""

    key: str
    value: Any = None
    error: str = ""  # the last attempt's error, when it failed twice

    @property
    def failed(self) -> bool:
        return bool(self.error)


@dataclass
class Tasks:
    """Tasks submitted to a client, handed back as they finish (in any order), each once.

    ``on_progress(done, failed, total)`` is called after each; ``total`` grows as tasks are added.
    """

    client: Any
    on_progress: Callable[[int, int, int], None] | None = None
    done: int = 0
    failed: int = 0
    total: int = 0
    _pending: Any = None
    _tags: dict[str, Any] = field(default_factory=dict)

    def submit(self, fn: Callable, arg: Any, key: str, tag: Any = None) -> None:
        import distributed

        future = self.client.submit(fn, arg, key=key, retries=1, pure=False)
        self._tags[future.key] = tag
        if self._pending is None:
            self._pending = distributed.as_completed([future])
        else:
            self._pending.add(future)
        self.total += 1
        self._report()

    def _report(self) -> None:
        if self.on_progress:
            self.on_progress(self.done, self.failed, self.total)

    def __iter__(self) -> Iterator[tuple[Any, Outcome]]:
        """(tag, outcome) of each task as it finishes; tasks submitted meanwhile are included."""
        while self._pending is not None and not self._pending.is_empty():
            future = next(self._pending)
            tag = self._tags.pop(future.key)
            if future.status == "finished":
                outcome = Outcome(future.key, future.result())
                self.done += 1
            else:
                exc = future.exception()
                outcome = Outcome(future.key, error=_one_line(exc))
                self.failed += 1
            future.release()
            self._report()
            yield tag, outcome


def _one_line(exc: BaseException | None) -> str:
    if exc is None:
        return "cancelled"
    text = str(exc).strip().splitlines()
    return f"{type(exc).__name__}: {text[0]}" if text else type(exc).__name__
