"""What held a live run's late frames: the machine or the loop.

A live run's slow frames, set beside the wake-up probes that ran on every core meanwhile
(:class:`pipeline.reports.bench.probes.WakeupProbe`): :func:`attribute_stalls` says for each stall how
long each core was held from its probe; :func:`host_holds` finds the spans in which the host
held every core at once and what each did to the frames around it, and the worst frame away
from them (what the loop itself is answerable for).
"""

from __future__ import annotations

import math

def attribute_stalls(slow_frames: list, probes: list[dict], t0_s: float = 0.0, gap_s: float = 0.05,
                     typical: dict | None = None) -> list[dict]:
    """Each stall of a live run (its slow or skipped frames, no more than ``gap_s`` apart) with
    how long each core's probe was held meanwhile: a core held for most of a stall was the
    machine's doing, not the loop's. ``slow_frames``: :class:`~pipeline.live.main.SlowFrame`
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
    (:class:`~pipeline.live.main.SlowFrame`: arrival s, latency ms, skipped); ``probes``:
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
