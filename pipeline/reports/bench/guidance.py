"""What the guidance stage costs a live frame (``pipeline bench guidance``): the same replay live
without the stage and with it, in one run, each as ``bench live`` measures it (wake-up probes
beside, the host's holds told apart), and the guidance step's own time per solved frame."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Callable

STAGE = "guidance"


def guidance(source: str, duration_s: float, rate: float, live_params: Any, stage_params: Any,
             config: str | Path | None = None, repeat: int = 1,
             progress: Callable[[str], None] | None = None) -> dict:
    """Live on ``source`` without the guidance stage, then with it, ``repeat`` times in turn.
    The report: per run (``without``, ``with``) the frames' latency percentiles and skips, the
    guidance phase's p50/p99 (ms, solved frames of the runs with it), and the frame's p50 and
    p99 added by the stage (with minus without; medians over the repeats)."""
    from pipeline.live.engine import LiveStages
    from pipeline.reports.bench.live_latency import live

    if not any(s.name == STAGE for s in stage_params.stages):
        raise ValueError(f"bench guidance: no {STAGE} stage among the live stages")
    without = LiveStages(tuple(s for s in stage_params.stages if s.name != STAGE), stage_params.resource_params)
    runs: dict[str, list[dict]] = {"without": [], "with": []}
    for k in range(repeat):
        for name, stages in (("without", without), ("with", stage_params)):
            if progress:
                progress(f"bench guidance {k + 1}/{repeat}: live {name} the guidance stage")
            r = live(source, duration_s, rate, live_params, stages, config=config, baseline=False)
            runs[name].append({key: r.get(key) for key in ("frames", "skipped", "dropped", "p50_ms", "p99_ms", "max_ms",
                                                           "max_ms_outside_holds", "rate_hz", "phases_p50_ms",
                                                           "phases_p99_ms", "typical_phases_ms", "stalls", "recorder_cpu_s")}
                              | {"host_holds": len(r.get("host_holds") or [])})

    def median(values: list[float]) -> float:
        v = sorted(values)
        n = len(v)
        return v[n // 2] if n % 2 else (v[n // 2 - 1] + v[n // 2]) / 2

    report: dict[str, Any] = {"source": source, "rate": rate, "duration_s": duration_s, "repeat": repeat, **runs}
    added = {}
    for p in ("p50_ms", "p99_ms"):
        pairs = [(w[p], o[p]) for w, o in zip(runs["with"], runs["without"]) if w[p] is not None and o[p] is not None]
        added[p] = median([w - o for w, o in pairs]) if pairs else None
    report["added_ms"] = added
    phase = [r["phases_p99_ms"].get(STAGE) for r in runs["with"] if r["phases_p99_ms"]]
    report["guidance_phase_p99_ms"] = median([x for x in phase if x is not None]) if phase else None
    phase50 = [r["phases_p50_ms"].get(STAGE) for r in runs["with"] if r["phases_p50_ms"]]
    report["guidance_phase_p50_ms"] = median([x for x in phase50 if x is not None]) if phase50 else None
    return report
