"""Live mode's latency on a replayed session: ours against the same stages frame by frame in one
process, in the same run, each with a wake-up probe on every core beside it so that the
machine's stalls are told from the loop's (``pipeline bench live``)."""

from __future__ import annotations

import contextlib
import dataclasses
import os
from pathlib import Path
from typing import Any, Callable

from pipeline.reports.bench.holds import attribute_stalls, host_holds
from pipeline.reports.bench.probes import WakeupProbe


def live(source: str, duration_s: float, rate: float, live_params: Any, stage_params: Any,
         config: str | Path | None = None, baseline: bool = True,
         progress: Callable[[str], None] | None = None) -> dict:
    """One live run of ``source`` with ``live_params`` (and, with ``baseline``, one with the
    stages' per-frame code as it is, frame after frame in one process: no matrices ahead, no
    helper, no pinning, ordinary scheduling), each with :class:`WakeupProbe` on every core
    above its priorities. The report is ours (``rate`` added), with the baseline's under
    ``baseline`` and ``ratio_p99_baseline_over_ours``; each run's ``machine_wakeups``,
    ``stalls`` (:func:`attribute_stalls`) and ``host_holds`` (:func:`host_holds`).
    ``config``: the session file (default: the recording's, or the defaults)."""
    from pipeline.live.main import SLOW_FRAME_MS, run_live
    from pipeline.robot.session import Session

    runs = [("ours", live_params)]
    if baseline:
        runs.append(("baseline", dataclasses.replace(live_params, workers=0, pin_cpus=False, realtime_priority=0,
                                                    cpu_latency_us=-1)))
    results = {}
    for name, params in runs:
        if progress:
            progress(f"bench live {name}: {source} at rate {rate:g} for {duration_s:g} s "
                     f"({'matrices ahead in a helper process' if params.workers else 'one process, frame by frame'})")
        # A probe on each core, beside the run, above our priorities: when a stall came, was
        # a core held by the machine (the VM's host, interrupts) rather than by us?
        priority = max(live_params.realtime_priority, 10) + 1
        with contextlib.ExitStack() as stack:
            probes = [stack.enter_context(WakeupProbe(cpu, priority)) for cpu in sorted(os.sched_getaffinity(0))]
            summary = run_live(source, session=Session.from_toml(config) if config else None, rate=rate,
                               duration=duration_s, live=params, stage_params=stage_params)
        wakeups = [p.result for p in probes]
        stalls = attribute_stalls(summary.slow_frames, wakeups, summary.started_s, typical=summary.typical_phases_ms)
        # The host's holds of both cores, lined up with the frames around them (and the worst
        # frame away from them): the loop is answerable for the latter, the machine for the former.
        holds = host_holds(summary.slow_frames, wakeups, summary.started_s,
                           summary.fast_max_ms if summary.solved else None,
                           end_s=summary.started_s + summary.seconds, under_ms=SLOW_FRAME_MS)
        for w in wakeups:
            w.pop("held", None)
        results[name] = {**summary.as_dict(), **holds, "machine_wakeups": wakeups,
                         "typical_phases_ms": summary.typical_phases_ms, "stalls": stalls}
    report: dict[str, Any] = dict(results["ours"])
    report.pop("record", None)
    report["rate"] = rate
    if "baseline" in results:
        base = results["baseline"]
        base.pop("record", None)
        report["baseline"] = base
        if report["p99_ms"] and base["p99_ms"]:
            report["ratio_p99_baseline_over_ours"] = base["p99_ms"] / report["p99_ms"]
    return report
