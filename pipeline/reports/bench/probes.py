"""The machine's own wake-up latency: the floor under live mode's.

A probe is a worker process (:mod:`pipeline.parallel.workers`) pinned to one core, at a real-time
priority where permitted, that sleeps 1 ms again and again and keeps how late each wake-up is:
with nothing else running, the latency a frame loop cannot go below (a virtual machine's host
may hold a core for milliseconds). ``pipeline bench wakeups`` runs one on every core for a
while (:func:`wakeups`); ``pipeline bench live`` keeps one on every core beside a live run
(:class:`WakeupProbe`), to tell the machine's stalls from the loop's.
"""

from __future__ import annotations

import math
import os
import time
from typing import Any, Callable

import numpy as np

from pipeline.live.latency import LatencyStats
from pipeline.parallel.workers import Worker, WorkerError

# A wake-up later than this counts as the core held from the probe (at the top priority, only
# interrupts with the core's interrupts off, or the host not running the vCPU, hold it).
HELD_MS = 0.5
MAX_HELD = 50_000
PROBE = f"{__name__}.probe"  # the probes' worker factory


def probe(cpu: int, realtime_priority: int, sleep_s: float, stop: Any = None) -> Callable[[float], dict]:
    """Worker factory: this process pinned to ``cpu`` and under SCHED_FIFO at
    ``realtime_priority`` (where permitted); each request, a duration in s, sleeps ``sleep_s``
    again and again for that long (or until ``stop``, an event, is set) and answers how late the
    wake-ups were."""
    scheduling = []
    try:
        os.sched_setaffinity(0, {cpu})
        scheduling.append("pinned")
    except (OSError, AttributeError):
        pass
    if realtime_priority > 0:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(realtime_priority))
            scheduling.append(f"fifo:{realtime_priority}")
        except (OSError, AttributeError):
            pass
    return lambda duration_s: _probe(cpu, duration_s, sleep_s, " ".join(scheduling) or "normal", stop)


def _probe(cpu: int, duration_s: float, sleep_s: float, scheduling: str, stop: Any) -> dict:
    """One core: sleep ``sleep_s`` again and again, and keep how late each wake-up is (until
    ``duration_s`` or ``stop``, an event, is set)."""
    late = LatencyStats()
    held: list[tuple[float, float]] = []  # (when it should have woken, s on the monotonic clock; how late, ms), over HELD_MS
    sleep_ns = int(sleep_s * 1e9)
    end = time.monotonic_ns() + int(duration_s * 1e9)
    while True:
        target = time.monotonic_ns() + sleep_ns
        if target > end or (stop is not None and stop.is_set()):
            break
        time.sleep(sleep_s)
        ms = (time.monotonic_ns() - target) / 1e6
        late.add(ms)
        if ms > HELD_MS and len(held) < MAX_HELD:
            held.append((target / 1e9, ms))
    over = {f"late_over_{t}ms": late.count_at_least(t) for t in (5, 15)}
    return {"cpu": cpu, "wakeups": late.n, "p50_ms": late.percentile(50), "p99_ms": late.percentile(99),
            "max_ms": late.max, **over, "scheduling": scheduling, "held": held}


def _result(worker: Worker, timeout_s: float) -> dict | None:
    """A probe's answer, or None when it gave none within ``timeout_s`` (or failed)."""
    try:
        if worker.ready(timeout_s) and worker.poll(timeout_s):
            return worker.recv()
    except WorkerError:
        pass
    return None


def hold_episodes(probes: list[dict], over_ms: float, gap_s: float = 1.0) -> list[dict]:
    """The probes' holds longer than ``over_ms``, on any core, grouped into episodes (holds no
    more than ``gap_s`` apart): when the machine held the cores, for how long, how hard.
    ``probes``: :class:`WakeupProbe` results (``held``: due time, s on the monotonic clock, and
    ms late). Each episode: ``t_s`` (monotonic), ``utc`` (its wall-clock time), ``length_ms``
    (first hold's start to last one's end), ``holds`` and ``max_ms`` per core."""
    offset = time.time() - time.monotonic()  # the monotonic clock is the same in every process
    holds = sorted((t, ms, p["cpu"]) for p in probes for t, ms in p.get("held", []) if ms > over_ms)
    episodes: list[dict] = []
    end = -math.inf
    for t, ms, cpu in holds:
        if t - end > gap_s:
            episodes.append({"t_s": t, "holds": 0, "max_ms": {p["cpu"]: 0.0 for p in probes}, "_end": t})
        e = episodes[-1]
        e["holds"] += 1
        e["max_ms"][cpu] = max(e["max_ms"][cpu], round(ms, 1))
        e["_end"] = end = max(e["_end"], t + ms / 1e3)
    for e in episodes:
        e["length_ms"] = round((e.pop("_end") - e["t_s"]) * 1e3, 1)
        e["utc"] = time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime(e["t_s"] + offset)) + f"{(e['t_s'] + offset) % 1:.1f}"[1:] + "Z"
        e["t_s"] = round(e["t_s"], 3)
    return episodes


def wakeups(duration_s: float, realtime_priority: int = 10, cpu_latency_us: int = -1, sleep_s: float = 0.001,
            holds_over_ms: float = 10.0) -> dict:
    """How late this machine wakes a thread from a ``sleep_s`` sleep, on every core at once, for
    ``duration_s``: with nothing else running, the latency a frame loop cannot go below (a
    virtual machine's host may hold a core for milliseconds). Under SCHED_FIFO at
    ``realtime_priority`` where permitted, as live mode's loop runs; with the PM QoS CPU
    latency held at ``cpu_latency_us`` (-1: as the system is configured). ``episodes``: the
    holds over ``holds_over_ms`` (:func:`hold_episodes`), and ``episode_interval_s`` the median
    time between their starts (a host's periodic work shows as a steady interval)."""
    from pipeline.live.realtime import cpu_latency

    with cpu_latency(cpu_latency_us) as held:
        report = _wakeups(duration_s, realtime_priority, sleep_s)
    episodes = hold_episodes(report["cpus"], holds_over_ms)
    for r in report["cpus"]:
        r.pop("held", None)  # what matters of them is in the episodes
    starts = [e["t_s"] for e in episodes]
    interval = float(np.median(np.diff(starts))) if len(starts) > 1 else None
    return {"cpu_latency_us": cpu_latency_us, "cpu_latency_held": held, **report, "holds_over_ms": holds_over_ms,
            "episodes": episodes, "episode_interval_s": None if interval is None else round(interval, 2)}


def side_by_side(duration_s: float, realtime_priority: int, holds_over_ms: float,
                 progress: Callable[[str], None] | None = None) -> list[dict]:
    """:func:`wakeups` with the idle states as the system has them, then held as live mode holds
    them (PM QoS CPU latency 0)."""
    runs = []
    for label, us in (("as configured", -1), ("cpu_latency 0, as live mode", 0)):
        if progress:
            progress(f"bench wakeups ({label}): a 1 ms sleeper on each core for {duration_s:g} s")
        runs.append(wakeups(duration_s, realtime_priority, us, holds_over_ms=holds_over_ms))
    return runs


def _wakeups(duration_s: float, realtime_priority: int, sleep_s: float) -> dict:
    cpus = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else list(range(os.cpu_count() or 1))
    # Every probe started (and sent its request) before any is waited for: they run at once.
    workers = [Worker(PROBE, cpu, realtime_priority, sleep_s, name=f"wake-up probe on cpu {cpu}", wait=False)
               for cpu in cpus]
    for worker in workers:
        worker.send(duration_s)
    results = []
    for worker in workers:
        result = _result(worker, duration_s + 60)
        results.append({"error": "no result"} if result is None else result)
        worker.close(timeout_s=5)
    return {"duration_s": duration_s, "sleep_ms": sleep_s * 1e3, "cpus": results}


class WakeupProbe:
    """:func:`wakeups`' probe on one core for as long as a ``with`` block runs: beside a live
    run, it tells whether the machine held a core while a frame was late. Its priority must be
    above the live loop's and helper's, so that it waits for nothing of ours; its cost to them
    is a wake-up a millisecond (a few microseconds each)."""

    def __init__(self, cpu: int, realtime_priority: int, sleep_s: float = 0.001):
        self.cpu, self.priority, self.sleep_s = cpu, realtime_priority, sleep_s
        self.result: dict = {}

    def __enter__(self) -> "WakeupProbe":
        from pipeline.parallel import processes

        self._stop = processes.context().Event()
        self._worker = Worker(PROBE, self.cpu, self.priority, self.sleep_s, self._stop,
                              name=f"wake-up probe on cpu {self.cpu}", wait=False)
        self._worker.send(1e9)  # until the block ends
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self.result = _result(self._worker, 30) or {}
        self._worker.close(timeout_s=5)
