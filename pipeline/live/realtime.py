"""How live mode asks Linux for real-time service, each step only if the system permits it.

- **Cores.** The frame loop alone on the first core; the helper and the recorder on the rest.
  Left to the scheduler, they were put on the loop's core and stalled it for ms at a time.
- **Priority.** The loop and the helper under SCHED_FIFO (``live.realtime_priority``), so that
  no ordinary process, the recorder included, preempts them. Both sleep between frames, so the
  rest of the system keeps its share, and Linux caps real-time threads at 95 % of a core.
- **Idle states.** While live, the CPU latency is held at ``live.cpu_latency_us`` through
  ``/dev/cpu_dma_latency`` (Linux PM QoS, what cyclictest holds). At 0 the cores poll instead of
  halting when idle. On a virtual machine a halted vCPU goes back to its host, which may take
  milliseconds to run it again. Here, with nothing else running, 7-9 wake-ups a minute per core
  were more than 5 ms late while halting, and 1 while polling (``pipeline bench wakeups``). The
  cost is that both cores show busy while a live session runs.
"""

from __future__ import annotations

import os
import struct
from contextlib import contextmanager
from typing import Callable, Iterator

CPU_LATENCY_DEVICE = "/dev/cpu_dma_latency"


@contextmanager
def cpu_latency(us: int) -> Iterator[bool]:
    """Hold the PM QoS CPU latency at ``us`` microseconds for the block (the request lasts
    while the device is open). Yields whether it was taken; ``us`` < 0 asks nothing."""
    fd = None
    if us >= 0:
        try:
            fd = os.open(CPU_LATENCY_DEVICE, os.O_WRONLY)
            os.write(fd, struct.pack("i", int(us)))
        except OSError:
            if fd is not None:
                os.close(fd)
            fd = None
    try:
        yield fd is not None
    finally:
        if fd is not None:
            os.close(fd)


def schedule(live, helper, recorder) -> tuple[Callable[[], None], str]:
    """Cores, priority and idle states for the frame loop (this thread), the ``helper`` and the
    ``recorder`` processes, as ``live`` (:class:`~pipeline.live.engine.LiveParams`) asks.
    Returns what undoes it, and what was taken (``pinned fifo:10 cpu_latency:0``, or
    ``normal``)."""
    undo: list[Callable[[], None]] = []
    taken: list[str] = []
    if live.pin_cpus and hasattr(os, "sched_setaffinity"):
        cpus = sorted(os.sched_getaffinity(0))
        if len(cpus) >= 2:
            try:
                for proc in (helper, recorder):
                    if proc is not None and proc.pid:
                        os.sched_setaffinity(proc.pid, set(cpus[1:]))
                os.sched_setaffinity(0, {cpus[0]})
                undo.append(lambda: os.sched_setaffinity(0, set(cpus)))
                taken.append("pinned")
            except OSError:
                pass
    if live.realtime_priority > 0 and hasattr(os, "SCHED_FIFO"):
        try:
            before = os.sched_getscheduler(0), os.sched_getparam(0)
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(live.realtime_priority))
            undo.append(lambda: os.sched_setscheduler(0, before[0], before[1]))
            if helper is not None and helper.pid:
                os.sched_setscheduler(helper.pid, os.SCHED_FIFO, os.sched_param(live.realtime_priority))
                # Back to ordinary before it is stopped: its exit (freeing the model) takes 0.1 s.
                undo.append(lambda: os.sched_setscheduler(helper.pid, os.SCHED_OTHER, os.sched_param(0)))
            taken.append(f"fifo:{live.realtime_priority}")
        except OSError:
            pass
    held = cpu_latency(live.cpu_latency_us)
    if held.__enter__():
        taken.append(f"cpu_latency:{live.cpu_latency_us}")

    def release() -> None:
        held.__exit__(None, None, None)

    undo.append(release)

    def restore() -> None:
        for step in reversed(undo):
            try:
                step()
            except OSError:
                pass
    return restore, " ".join(taken) or "normal"
