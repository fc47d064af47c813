"""Does the guidance warn in time, and does the robot's force keep the tendons below their
thresholds (``pipeline validate guidance DIR``)? Over a closed-loop folder
(:mod:`pipeline.live.closed_loop`): the same seeded episodes with guidance off, advise and
wrench, each mode's live recording cut into its episodes by the robot's index.

Per mode, from the live recording's tendon strain (what the guidance acted on), its guidance
zones and the profile's thresholds (the channels' ``threshold_pct``):

- ``crossings``: an element's strain rising above its threshold (each rise once);
- ``warned_fraction``: the crossings whose element was in the warning zone, without a break, for
  at least ``WARNED_AHEAD_MS`` (300 ms) before the crossing; ``warned_ahead_ms_p5``: the 5th
  percentile of how long before;
- ``false_warning_fraction``: of all frames, those with an element in the warning zone and no
  crossing of that element within the horizon and 0.5 s after;
- ``time_over_s``: the time with any element over its threshold, summed over the episodes;
  ``peak_over_pp``: the largest strain above a threshold in an episode, averaged over the
  episodes where it is over in the ``off`` run;
- ``reductions``: ``1 - wrench / off`` for ``time_over_s`` and ``peak_over_pp``;
- ``safe_episodes``: the episodes whose target is safe (no element over in the last 0.5 s of the
  ``off`` run), and ``range_of_motion_ratio``: for them, the elevation gained from the start
  with ``wrench`` over that without (worst of them, and all).

``criteria`` says, for each of the issue's bounds, the value and whether it is met.

With ``settings`` (``guidance.PARAM=VALUE``, ``safety.NAME=VALUE``), the guidance of the ``off``
and ``advise`` runs is computed again over their own inputs with those settings over the recorded
ones (:func:`pipeline.live.replay.rerun`): in those runs the guidance did not move the arm, so
the replay is what the run would have warned. The ``wrench`` run's arm moved with its own force
and is not replayed: its metrics, the reductions and the range of motion are left out.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from pipeline import catalogue
from pipeline.errors import PipelineError
from pipeline.recording import Recording
from pipeline.store.channel import Channel

WARNED_AHEAD_MS = 300.0
AFTER_HORIZON_S = 0.5
MODES = ("off", "advise", "wrench")
REPLAYABLE = ("off", "advise")  # the modes whose guidance does not move the arm
SE = 1  # shoulder_elv among the glenohumeral coordinates


def _episodes_of(folder: Path, mode: str) -> tuple[Recording, list[dict]]:
    record, index = folder / f"{mode}.mcap", folder / f"{mode}.episodes.json"
    for f in (record, index):
        if not f.is_file():
            raise PipelineError(f"{f}: missing (a closed-loop folder from `pipeline simulate closed-loop` has one per mode)")
    return Recording.open(record), json.loads(index.read_text())["episodes"]


def _series(rec: Recording, first_ns: int, last_ns: int, zone: Channel | None = None) -> dict[str, Any]:
    """One episode's frames of a live recording: time (s), strain, zones (the recording's, or
    ``zone`` on its frames), elevation (deg)."""
    epoch = int(rec.recording_metadata.get("epoch_ns", "0"))
    strain = rec.read(catalogue.TENDON_STRAIN.live.topic)
    zone = zone if zone is not None else rec.read(catalogue.GUIDANCE_ZONE.live.topic)
    q = rec.read(catalogue.Q.live.topic)
    lo, hi = first_ns - epoch, last_ns - epoch

    def cut(ch):
        keep = (ch.log_time_ns >= lo) & (ch.log_time_ns <= hi)
        return ch.log_time_ns[keep], ch.values[keep]

    t, s = cut(strain)
    tz, z = cut(zone)
    tq, qv = cut(q)
    if not len(t) or not np.array_equal(t, tz):
        raise PipelineError(f"{rec.path}: the episode at {first_ns} ns has no frames, or strain and zones differ in time")
    se = np.degrees(qv[:, q.names.index("shoulder_elv")]) if len(tq) else np.array([np.nan])
    thresholds = np.array(json.loads(zone.attrs["threshold_pct"]), dtype=float)
    horizon = float(zone.attrs.get("horizon_s", "1.0"))
    return {"t": t / 1e9, "strain": s, "zone": z, "se": se, "thresholds": thresholds, "horizon_s": horizon}


def _episode_metrics(e: dict[str, Any]) -> dict[str, Any]:
    t, s, z, theta = e["t"], e["strain"], e["zone"], e["thresholds"]
    valid = np.isfinite(s).all(axis=1)
    over = (s > theta) & valid[:, None]
    dt = float(np.median(np.diff(t))) if len(t) > 1 else 0.0
    crossings, ahead = [], []
    for k in range(s.shape[1]):
        rises = np.nonzero(over[1:, k] & ~over[:-1, k])[0] + 1
        for i in rises:
            crossings.append((k, t[i]))
            j = i - 1
            while j >= 0 and z[j, k] >= 1:  # the warning (or over) run just before
                j -= 1
            ahead.append((t[i] - t[j + 1]) * 1e3 if j + 1 < i else 0.0)
    warned = (z == 1)
    reach = e["horizon_s"] + AFTER_HORIZON_S
    rises_of = {k: np.array([tc for kk, tc in crossings if kk == k]) for k in range(s.shape[1])}
    # A frame is falsely warned when any of its warned elements has no crossing ahead.
    false_frames = 0
    for i in np.nonzero(warned.any(axis=1))[0]:
        if any(not np.any((rises_of[int(k)] > t[i]) & (rises_of[int(k)] <= t[i] + reach))
               for k in np.nonzero(warned[i])[0]):
            false_frames += 1
    margin = np.where(valid[:, None], s - theta, -np.inf)
    tail = t >= t[-1] - 0.5
    return {"frames": int(len(t)), "crossings": len(crossings), "warned_ahead_ms": ahead,
            "false_warning_frames": false_frames, "time_over_s": float(over.any(axis=1).sum() * dt),
            "peak_over_pp": float(max(margin.max(), 0.0)), "target_safe": bool(not over[tail].any()),
            "elevation_gain_deg": float(np.nanmax(e["se"]) - e["se"][0]) if len(e["se"]) else float("nan")}


def validate(folder: str | Path, settings: Sequence[str] | None = None) -> dict[str, Any]:
    folder = Path(folder)
    plan_file = folder / "closed-loop.json"
    if not plan_file.is_file():
        raise PipelineError(f"{folder}: not a closed-loop folder (no closed-loop.json; `pipeline simulate closed-loop "
                            f"--out {folder}` makes one)")
    plan = json.loads(plan_file.read_text())
    modes = [m for m in MODES if m in plan["modes"] and (settings is None or m in REPLAYABLE)]
    per_mode: dict[str, list[dict]] = {}
    for mode in modes:
        rec, index = _episodes_of(folder, mode)
        zone = None
        if settings is not None:
            from pipeline.live.replay import rerun

            zone = rerun(rec.path, settings)[2][catalogue.GUIDANCE_ZONE.topic]
        per_mode[mode] = [_episode_metrics(_series(rec, ep["first_ns"], ep["last_ns"], zone)) for ep in index]
    report: dict[str, Any] = {"folder": str(folder), "episodes": len(plan["episodes"]), "seed": plan["seed"],
                              "threshold_pct": plan["threshold_pct"], "patient": plan["patient"], "modes": {}}
    if settings is not None:
        report["replayed"] = {"settings": list(settings), "modes": modes}
    off = per_mode.get("off")
    over_in_off = [i for i, m in enumerate(off) if m["peak_over_pp"] > 0] if off else []
    for mode, eps in per_mode.items():
        ahead = [a for m in eps for a in m["warned_ahead_ms"]]
        frames = sum(m["frames"] for m in eps)
        peaks = [eps[i]["peak_over_pp"] for i in over_in_off] if over_in_off else [m["peak_over_pp"] for m in eps]
        report["modes"][mode] = {
            "crossings": len(ahead),
            "warned_fraction": float(np.mean([a >= WARNED_AHEAD_MS for a in ahead])) if ahead else None,
            "warned_ahead_ms_p5": float(np.percentile(ahead, 5)) if ahead else None,
            "false_warning_fraction": sum(m["false_warning_frames"] for m in eps) / frames if frames else None,
            "time_over_s": float(sum(m["time_over_s"] for m in eps)),
            "peak_over_pp": float(np.mean(peaks)) if peaks else 0.0,
        }
    if off and "wrench" in per_mode:
        o, w = report["modes"]["off"], report["modes"]["wrench"]
        report["reductions"] = {k: (1 - w[k] / o[k]) if o[k] > 0 else None for k in ("time_over_s", "peak_over_pp")}
        safe = [i for i, m in enumerate(off) if m["target_safe"]]
        ratios = [per_mode["wrench"][i]["elevation_gain_deg"] / off[i]["elevation_gain_deg"] for i in safe
                  if off[i]["elevation_gain_deg"] > 1.0]
        report["safe_episodes"] = len(safe)
        worst = float(ratios[int(np.argmax(np.abs(1 - np.array(ratios))))]) if ratios else None
        report["range_of_motion_ratio"] = {"worst": worst, "all": [round(x, 4) for x in ratios]}
    report["criteria"] = _criteria(report)
    return report


def _criteria(r: dict[str, Any]) -> dict[str, dict[str, Any]]:
    """The issue's bounds: each value and whether it is met (None: not measurable here)."""
    out: dict[str, dict[str, Any]] = {}
    off = r["modes"].get("off", {})

    def bound(name: str, value: Any, ok: Any) -> None:
        out[name] = {"value": value, "met": None if value is None else bool(ok)}

    bound("episodes >= 20", r["episodes"], r["episodes"] >= 20)
    wf = off.get("warned_fraction")
    bound("warned_fraction >= 0.95", wf, wf is not None and wf >= 0.95)
    ff = off.get("false_warning_fraction")
    bound("false_warning_fraction <= 0.05", ff, ff is not None and ff <= 0.05)
    red = r.get("reductions") or {}
    bound("reductions.time_over_s >= 0.8", red.get("time_over_s"), (red.get("time_over_s") or 0) >= 0.8)
    bound("reductions.peak_over_pp >= 0.5", red.get("peak_over_pp"), (red.get("peak_over_pp") or 0) >= 0.5)
    rom = (r.get("range_of_motion_ratio") or {}).get("worst")
    bound("safe range of motion within 10 %", rom, rom is not None and abs(1 - rom) <= 0.10)
    return out
