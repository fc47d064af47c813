"""Benchmarks: ours side by side with a baseline, in the same run, as ratios and percentiles.

``kinematics``: per-frame OpenSim IK as the stage runs it (one solver built per recording,
``track`` per frame) against the published way, OpenSim's InverseKinematicsTool reading the TRC
file and writing a .mot (the tool does the same solve plus its file I/O), on the same frames.
"""

from __future__ import annotations

import contextlib
import math
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Callable

import numpy as np

from . import data, model
from .channel import Channel
from .latency import LatencyStats
from .recording import Recording


def _summary(frame_seconds: np.ndarray, total_s: float, frames: int) -> dict:
    ms = frame_seconds * 1e3
    return {
        "fps": frames / total_s,
        "p50_ms": float(np.percentile(ms, 50)) if ms.size else None,
        "p99_ms": float(np.percentile(ms, 99)) if ms.size else None,
        "max_ms": float(ms.max()) if ms.size else None,
        "seconds": total_s,
    }


def kinematics(recording: Path, frames: int, repeat: int, progress: Callable[[str], None] | None = None) -> dict:
    from stages import kinematics as kin

    rec = Recording.open(recording)
    meta = rec.recording_metadata
    markers = rec.read(kin.MARKERS)
    n = min(frames, len(markers)) if frames else len(markers)
    markers = Channel(markers.topic, markers.schema, markers.names, markers.units, markers.log_time_ns[:n],
                      markers.values[:n], markers.attrs)
    params = kin.Params()
    # Steady state: the model is loaded once per process (as in a pipeline run), not per run.
    model.load(data.path(meta["model_file"]), meta.get("model_sha256"))
    model.info(data.path(meta["model_file"]))
    runs = {"ours": [], "baseline": []}
    for i in range(repeat):
        stamps: list[float] = []
        t0 = time.perf_counter()
        kin.solve_ik(markers, meta, params, lambda done, total: None, stamps)
        total = time.perf_counter() - t0
        per_frame = np.diff(np.array([t0] + stamps))
        runs["ours"].append(_summary(per_frame, total, n))
        if progress:
            progress(f"ours, run {i + 1}: {n / total:.0f} frames/s")

        total = _ik_tool(meta, markers, params)
        runs["baseline"].append(_summary(np.array([]), total, n))
        if progress:
            progress(f"baseline (InverseKinematicsTool), run {i + 1}: {n / total:.0f} frames/s")

    def median_run(items: list[dict]) -> dict:
        by_fps = sorted(items, key=lambda r: r["fps"])
        chosen = dict(by_fps[len(by_fps) // 2])
        chosen["fps_all_runs"] = [round(r["fps"], 1) for r in items]
        return chosen

    ours, base = median_run(runs["ours"]), median_run(runs["baseline"])
    return {
        "trial": meta.get("trial"),
        "frames": n,
        "repeat": repeat,
        "ours": ours,
        "baseline": base,
        "ratio": ours["fps"] / base["fps"],
        "ratios_per_run": [a["fps"] / b["fps"] for a, b in zip(runs["ours"], runs["baseline"])],
        "ratio_median": statistics.median(a["fps"] / b["fps"] for a, b in zip(runs["ours"], runs["baseline"])),
    }


def _ik_tool(meta, markers: Channel, params) -> float:
    """Seconds OpenSim's InverseKinematicsTool takes on the same frames, set up as the stage."""
    import opensim as osim
    from stages import kinematics as kin

    mdl = model.load_private(data.path(meta["model_file"]))
    tool = osim.InverseKinematicsTool(str(data.path("markers/IKSetup_2019.xml")))
    tool.setModel(mdl)
    tasks = tool.getIKTaskSet()
    for name, w in zip(kin.SCAPULA_COORDINATES, params.scapula_weights):
        task = osim.IKCoordinateTask.safeDownCast(tasks.get(name))
        task.setWeight(float(w))
        task.setValueType(osim.IKCoordinateTask.DefaultValue)
    tool.set_accuracy(params.ik_accuracy)
    tool.setMarkerDataFileName(str(data.path(f"markers/{meta['trial']}.trc")))
    tool.setStartTime(float(markers.time[0]))
    tool.setEndTime(float(markers.time[-1]))
    with tempfile.TemporaryDirectory() as tmp:
        tool.setOutputMotionFileName(str(Path(tmp) / "ik.mot"))
        tool.set_report_errors(False)
        tool.setResultsDir(tmp)
        with _stdout_silenced():  # the tool prints the model's summary on stdout
            t0 = time.perf_counter()
            tool.run()
            return time.perf_counter() - t0


@contextlib.contextmanager
def _stdout_silenced():
    sys.stdout.flush()
    saved = os.dup(1)
    try:
        with open(os.devnull, "w") as null:
            os.dup2(null.fileno(), 1)
        yield
    finally:
        os.dup2(saved, 1)
        os.close(saved)


def rmr(recording: Path, frames: int, repeat: int, gh: bool = True, progress: Callable[[str], None] | None = None) -> dict:
    """End-to-end frames per second of the rmr frame loop (state update + matrices + solve):
    ours (one dynamics solve, Clarabel) and the seed (51 dynamics solves, SLSQP), same frames."""
    import stages.rmr as rmr_stage

    rec = Recording.open(recording)
    meta = rec.recording_metadata
    q, qd, qdd = (rec.read(t) for t in (rmr_stage.Q, rmr_stage.QD, rmr_stage.QDD))
    n = min(frames, len(q)) if frames else len(q)
    times = q.time

    def one_run(solver: str) -> dict:
        params = rmr_stage.Params(solver=solver, gh_constraint=gh)
        loop = rmr_stage.RmrFrameLoop(meta, params)
        t_start = time.perf_counter()
        sol = rmr_stage.solve_frames(meta, params, times[:n], q.values[:n], qd.values[:n], qdd.values[:n], loop=loop)
        out = _summary(sol.status[:, 3] / 1e3, time.perf_counter() - t_start, n)
        out["solved"] = int(np.sum(sol.status[:, 0] == 0))
        return out

    # Warm-up: model preparation, solver construction and the worker pool are per recording
    # (per process, even), not per frame.
    warm = rmr_stage.Params(gh_constraint=gh)
    rmr_stage.solve_frames(meta, warm, times[:2], q.values[:2], qd.values[:2], qdd.values[:2])
    runs = {"ours": [], "seed": []}
    for i in range(repeat):
        for name, solver in (("ours", "clarabel"), ("seed", "slsqp")):
            runs[name].append(one_run(solver))
            if progress:
                progress(f"{name}, run {i + 1}: {runs[name][-1]['fps']:.1f} frames/s")

    def median_run(items):
        chosen = dict(sorted(items, key=lambda r: r["fps"])[len(items) // 2])
        chosen["fps_all_runs"] = [round(r["fps"], 1) for r in items]
        return chosen

    ours, seed = median_run(runs["ours"]), median_run(runs["seed"])
    return {"trial": meta.get("trial"), "frames": n, "repeat": repeat, "gh_constraint": gh,
            "ours": ours, "seed": seed, "ratio": ours["fps"] / seed["fps"],
            "ratios_per_run": [a["fps"] / b["fps"] for a, b in zip(runs["ours"], runs["seed"])]}


# --- the machine's own wake-up latency: the floor under live mode's ----------------------------


def _wakeup_probe(conn, cpu: int, duration_s: float, realtime_priority: int, sleep_s: float, stop=None) -> None:
    """One core: sleep ``sleep_s`` again and again, and keep how late each wake-up is (until
    ``duration_s`` or ``stop``, an event, is set)."""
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
    late = LatencyStats()
    held = []  # (when it should have woken, s on the monotonic clock; how late, ms), over HELD_MS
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
    conn.send({"cpu": cpu, "wakeups": late.n, "p50_ms": late.percentile(50), "p99_ms": late.percentile(99),
               "max_ms": late.max, **over,
               "scheduling": " ".join(scheduling) or "normal", "held": held})


# A wake-up later than this counts as the core held from the probe (at the top priority, only
# interrupts with the core's interrupts off, or the host not running the vCPU, hold it).
HELD_MS = 0.5
MAX_HELD = 50_000


def attribute_stalls(slow_frames: list, probes: list[dict], t0_s: float = 0.0, gap_s: float = 0.05,
                     typical: dict | None = None) -> list[dict]:
    """Each stall of a live run (its slow or skipped frames, no more than ``gap_s`` apart) with
    how long each core's probe was held meanwhile: a core held for most of a stall was the
    machine's doing, not the loop's. ``slow_frames``: :class:`~pipeline.live.runner.SlowFrame`
    (arrival s, latency ms, skipped, and optionally phases, ms); ``probes``: :class:`WakeupProbe`
    results; ``t0_s``: where each stall's ``t_s`` counts from. A stall's ``phases_ms`` sums its
    frames' phases: where the loop's time went while it lasted. With ``typical`` (a solved
    frame's mean time per phase, ms), ``slowdown`` is how many times longer the stall's solved
    frames took in those phases than typical ones: about the same for every phase, the core ran
    slowly; one phase far above, that phase's own doing."""
    groups: list[list] = []
    for frame in sorted(slow_frames, key=lambda f: f[0]):
        if groups and frame[0] - groups[-1][-1][0] <= gap_s:
            groups[-1].append(frame)
        else:
            groups.append([frame])
    out = []
    for g in groups:
        start = g[0][0]
        end = max(f[0] + f[1] / 1e3 for f in g)
        held = {}
        for p in probes:
            # A wake-up due in the window, or due before it and still held when it began.
            held[p["cpu"]] = round(sum(min(t + ms / 1e3, end) - max(t, start) for t, ms in p.get("held", [])
                                       if t < end and t + ms / 1e3 > start) * 1e3, 1)
        phases: dict[str, float] = {}
        for f in g:
            for name, ms in (f[3] if len(f) > 3 else {}).items():
                phases[name] = round(phases.get(name, 0.0) + ms, 3)
        stall = {"t_s": round(start - t0_s, 3), "length_ms": round((end - start) * 1e3, 1),
                 "max_ms": round(max(f[1] for f in g), 1), "frames": len(g),
                 "skipped": sum(1 for f in g if f[2]), "cpu_held_ms": held, "phases_ms": phases}
        solved = [f[3] for f in g if not f[2] and len(f) > 3]
        if typical and solved:
            spent = {name: sum(p.get(name, 0.0) for p in solved) for name in typical}
            stall["slowdown"] = {name: round(spent[name] / (ms * len(solved)), 2) for name, ms in typical.items() if ms > 0}
            stall["slowdown"]["all"] = round(sum(spent.values()) / (sum(typical.values()) * len(solved)), 2)
        out.append(stall)
    return out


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
    from . import processes
    from .live.realtime import cpu_latency

    with cpu_latency(cpu_latency_us) as held:
        report = _wakeups(processes, duration_s, realtime_priority, sleep_s)
    episodes = hold_episodes(report["cpus"], holds_over_ms)
    for r in report["cpus"]:
        r.pop("held", None)  # what matters of them is in the episodes
    starts = [e["t_s"] for e in episodes]
    interval = float(np.median(np.diff(starts))) if len(starts) > 1 else None
    return {"cpu_latency_us": cpu_latency_us, "cpu_latency_held": held, **report, "holds_over_ms": holds_over_ms,
            "episodes": episodes, "episode_interval_s": None if interval is None else round(interval, 2)}


def _wakeups(processes, duration_s: float, realtime_priority: int, sleep_s: float) -> dict:

    ctx = processes.context()
    cpus = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else list(range(os.cpu_count() or 1))
    pipes, procs = [], []
    for cpu in cpus:
        parent, child = ctx.Pipe()
        proc = processes.start(_wakeup_probe, child, cpu, duration_s, realtime_priority, sleep_s)
        pipes.append(parent)
        procs.append(proc)
    results = []
    for parent, proc in zip(pipes, procs):
        result = parent.recv() if parent.poll(duration_s + 60) else {"error": "no result"}
        results.append(result)
        proc.join(timeout=5)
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
        from . import processes

        ctx = processes.context()
        self._stop = ctx.Event()
        self._conn, child = ctx.Pipe()
        self._proc = processes.start(_wakeup_probe, child, self.cpu, 1e9, self.priority, self.sleep_s, self._stop)
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self.result = self._conn.recv() if self._conn.poll(30) else {}
        self._proc.join(timeout=5)


# --- the host's holds of the whole machine during a live run, and the loop's recovery ----------

# Holds of every core at once longer than this are the machine's (the VM host's periodic work:
# 15-130 ms of both cores every 120 s here). 10 ms as `bench wakeups --holds-over`: a hold of
# both cores under it delays a frame by at most itself plus a frame's work (~2 ms), inside the
# 20 ms that frames away from holds are held to, so leaving it out of the holds can hide no
# frame from that bound; a lower threshold would excuse frames the loop itself made late.
MACHINE_HOLD_MS = 10.0
# A probe sleeps 1 ms between wake-ups: two late wake-ups of a core no more than this apart are
# one hold (the core may have run in the sleep between them; the probe cannot see into it).
PROBE_BLINK_S = 0.002


def _merged(intervals: list[tuple[float, float]], gap_s: float) -> list[list[float]]:
    out: list[list[float]] = []
    for start, end in sorted(intervals):
        if out and start - out[-1][1] <= gap_s:
            out[-1][1] = max(out[-1][1], end)
        else:
            out.append([start, end])
    return out


def machine_holds(probes: list[dict], over_ms: float = MACHINE_HOLD_MS,
                  blink_s: float = PROBE_BLINK_S) -> list[tuple[float, float, dict]]:
    """The spans in which every core's probe was held at once, longer than ``over_ms``: (start,
    end, s on the monotonic clock; each core's own hold around it, ms). ``probes``:
    :class:`WakeupProbe` results (``held``: a late wake-up's due time, s, and how late, ms: the
    core held over that stretch)."""
    per_cpu = {p["cpu"]: _merged([(t, t + ms / 1e3) for t, ms in p.get("held", [])], blink_s) for p in probes}
    if not per_cpu:
        return []
    common = next(iter(per_cpu.values()))
    for spans in list(per_cpu.values())[1:]:
        both, i, j = [], 0, 0
        while i < len(common) and j < len(spans):
            start, end = max(common[i][0], spans[j][0]), min(common[i][1], spans[j][1])
            if start < end:
                both.append([start, end])
            if common[i][1] < spans[j][1]:
                i += 1
            else:
                j += 1
        common = both
    out = []
    for start, end in common:
        if (end - start) * 1e3 > over_ms:
            own = {cpu: round(max(((e - s) * 1e3 for s, e in spans if s <= start and e >= end), default=0.0), 1)
                   for cpu, spans in per_cpu.items()}
            out.append((start, end, own))
    return out


def host_holds(slow_frames: list, probes: list[dict], t0_s: float, fast_max_ms: float | None,
               end_s: float = math.inf, over_ms: float = MACHINE_HOLD_MS, after_s: float = 0.5,
               under_ms: float = 5.0, settled_s: float = 0.1) -> dict:
    """The machine's holds during a live run and what each did to the frames, and the worst
    frame away from them.

    ``slow_frames``: the run's frames slower than ``under_ms`` or skipped
    (:class:`~pipeline.live.runner.SlowFrame`: arrival s, latency ms, skipped); ``probes``:
    :class:`WakeupProbe` results beside the run (started before it: the models load meanwhile);
    ``t0_s`` and ``end_s``: the run's start and end (monotonic s), outside which holds are
    not the run's; ``fast_max_ms``: the worst latency of the solved frames not in
    ``slow_frames`` (None: none). Frames in ``slow_frames`` no slower than ``under_ms`` (kept
    under a lower bound) count as fast ones.

    ``host_holds``: per hold of every core at once over ``over_ms`` (:func:`machine_holds`),
    ``at_s`` (since ``t0_s``), ``held_ms`` (every core held), ``cpu_held_ms`` (each core's own
    hold around it), and of its frames (those waiting or in progress while it lasted, or
    arriving within ``after_s`` after it): ``slow_frames`` (slow or skipped), ``skipped``,
    ``max_ms`` (the worst solved one's latency; None if none was over ``under_ms``), and
    ``recovered_ms``: from the hold's end until the latency is back under ``under_ms`` for
    good, i.e. the last slow or skipped frame done, in the run of them that starts with the
    hold and has no ``settled_s`` of frames all under ``under_ms`` in it (0: none after the
    hold's end).
    ``max_ms_outside_holds``: the worst latency of the solved frames outside every hold's frames
    (None: no solved frame)."""
    holds = [h for h in machine_holds(probes, over_ms) if h[1] >= t0_s and h[0] <= end_s]
    frames = sorted((f for f in slow_frames if f[1] > under_ms or f[2]), key=lambda f: f[0])
    # A hold's frames: waiting or in progress while it lasted, or arriving up to after_s after it.
    windows = [(start, end + after_s) for start, end, _ in holds]

    def of(f, window) -> bool:
        return f[0] <= window[1] and f[0] + f[1] / 1e3 >= window[0]

    near = set()  # indices into frames of some hold's frames
    out = []
    for (start, end, own), window in zip(holds, windows):
        mine = [i for i, f in enumerate(frames) if of(f, window)]
        near.update(mine)
        solved = [frames[i][1] for i in mine if not frames[i][2]]
        reach, done = end, end  # the run of slow frames reaches on while each comes within settled_s
        for f in frames:
            if f[0] + f[1] / 1e3 < start:
                continue
            if f[0] > reach + settled_s:
                break
            reach, done = max(reach, f[0]), max(done, f[0] + f[1] / 1e3)
        recovered = (done - end) * 1e3
        out.append({"at_s": round(start - t0_s, 3), "held_ms": round((end - start) * 1e3, 1), "cpu_held_ms": own,
                    "slow_frames": len(mine), "skipped": sum(1 for i in mine if frames[i][2]),
                    "max_ms": round(max(solved), 2) if solved else None, "recovered_ms": round(recovered, 1)})
    outside = [f[1] for i, f in enumerate(frames) if i not in near and not f[2]]
    # Those kept though no slower than under_ms, by the same windows; the rest by their worst.
    outside += [f[1] for f in slow_frames if f[1] <= under_ms and not f[2] and not any(of(f, w) for w in windows)]
    if fast_max_ms is not None:
        outside.append(fast_max_ms)
    return {"host_holds": out, "max_ms_outside_holds": float(max(outside)) if outside else None}
