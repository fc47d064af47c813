"""The view's ``/events``: infeasible frames, threshold crossings, wrap repairs in use, frames off
the grid. An event is ``(frame, time_s, level, text)``; intervals (runs of frames) that reach a
batch's end are held open and logged once, whole, by the batch in which they end."""

from __future__ import annotations

import json
from dataclasses import dataclass
from typing import Any, Callable, Hashable

import numpy as np

from pipeline.kernels.rmr.solvers import SKIPPED, SOLVED

from pipeline.store.channel import Channel
from pipeline.models.strain_tables import RC_ELEMENTS

Event = tuple[int, float, str, str]  # (frame, time in s, level, text)


def intervals(mask: np.ndarray) -> list[tuple[int, int]]:
    """(start, end) index pairs (inclusive) of the runs of True."""
    out: list[tuple[int, int]] = []
    start = None
    for i, m in enumerate(mask):
        if m and start is None:
            start = i
        if not m and start is not None:
            out.append((start, i - 1))
            start = None
    if start is not None:
        out.append((start, len(mask) - 1))
    return out


@dataclass
class Run:
    """An interval of frames (off the grid, a wrap repair in use): first and last frame and time,
    peak value."""

    start: int
    t_start: float
    end: int
    t_end: float
    peak: float = 0.0


def runs(open_runs: dict[Hashable, Run], key: Hashable, mask: np.ndarray, values: np.ndarray | None,
         frame_offset: int, times: np.ndarray, final: bool) -> list[Run]:
    """The finished runs of True in a batch's mask: a run that reaches the batch's end stays open
    (in ``open_runs``) unless ``final``, and continues a run left open by the previous batch."""
    done = []
    left = open_runs.pop(key, None)
    if left is not None and (left.end + 1 != frame_offset or not (len(mask) and mask[0])):
        done.append(left)  # ended with the previous batch
        left = None
    for a, b in intervals(mask):
        peak = float(values[a:b + 1].max()) if values is not None else 0.0
        run = Run(frame_offset + a, float(times[a]), frame_offset + b, float(times[b]), peak)
        if a == 0 and left is not None:
            run.start, run.t_start, run.peak = left.start, left.t_start, max(left.peak, peak)
        if b == len(mask) - 1 and not final:
            open_runs[key] = run
        else:
            done.append(run)
    return done


def run_text(key: Any, run: Run) -> str:
    kind, name = key
    if kind == "outside":
        return f"{run.t_start:.2f}-{run.t_end:.2f} s: pose outside the strain-map grid (shown at the grid's edge)"
    return (f"{run.t_start:.2f}-{run.t_end:.2f} s: wrap repair in use for {name} "
            f"(up to {run.peak:.1f} mm from OpenSim's path)")


def solver_events(status: np.ndarray, frame_offset: int, times: np.ndarray) -> list[Event]:
    """A warning at every frame whose muscle-redundancy problem is not solved (a frame live mode
    skipped is not a failed solve: the live status line counts those)."""
    return [(frame_offset + int(i), float(times[i]), "WARN",
             f"frame {frame_offset + int(i)}: the RMR problem is not solved (status {int(status[i])})")
            for i in np.nonzero((status != SOLVED) & (status != SKIPPED))[0]]


def outside_events(open_runs: dict[Hashable, Run], outside: np.ndarray, frame_offset: int, times: np.ndarray,
                   final: bool) -> list[Event]:
    """The spells of poses off the strain-map grid (``outside``: per frame) that end here."""
    key = ("outside", None)
    return [(run.start, run.t_start, "INFO", run_text(key, run))
            for run in runs(open_runs, key, outside, None, frame_offset, times, final)]


def crossing_events(crossings: Channel, at: Callable[[int, float], tuple[int, float]]) -> list[Event]:
    """Each threshold crossing, at its frame (``at``: a message's time in ns and s -> its frame
    and time)."""
    names = json.loads(crossings.attrs.get("elements", "[]")) or list(RC_ELEMENTS)
    out: list[Event] = []
    for k in range(len(crossings)):
        e, direction, value, threshold = crossings.values[k]
        i, t = at(int(crossings.log_time_ns[k]), float(crossings.time[k]))
        word = "above" if direction > 0 else "back below"
        out.append((i, t, "WARN" if direction > 0 else "INFO",
                    f"{names[int(e)]} strain {value:.2f} % {word} its threshold {threshold:g} %"))
    return out


def repair_events(open_runs: dict[Hashable, Run], repair: Channel, frame_offset: int, times: np.ndarray,
                  final: bool) -> list[Event]:
    """The spells in which an element's repaired path is more than 0.5 mm from OpenSim's."""
    out: list[Event] = []
    for e, name in enumerate(repair.names):
        size = np.abs(repair.values[:, e])
        key = ("repair", name)
        out += [(run.start, run.t_start, "INFO", run_text(key, run))
                for run in runs(open_runs, key, size > 0.5, size, frame_offset, times, final)]
    return out


def closing_events(open_runs: dict[Hashable, Run]) -> list[Event]:
    """The intervals still open, logged at the stream's end (and forgotten)."""
    out = [(run.start, run.t_start, "INFO", run_text(key, run))
           for key, run in sorted(open_runs.items(), key=lambda kv: kv[1].start)]
    open_runs.clear()
    return out


def log_events(stream: Any, events: list[Event]) -> int:
    """Log the events, in frame order; returns how many."""
    import rerun as rr

    events.sort(key=lambda x: x[0])
    for i, t, level, text in events:
        stream.set_time("time", duration=t)
        stream.set_time("frame", sequence=int(i))
        stream.log("/events", rr.TextLog(text, level=level))
    return len(events)
