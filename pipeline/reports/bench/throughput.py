"""Throughput benchmarks: ours side by side with a baseline, in the same run, as ratios and
percentiles of per-frame times.

``kinematics``: per-frame OpenSim IK as the stage runs it (one solver built per recording,
``track`` per frame) against the published way, OpenSim's InverseKinematicsTool reading the TRC
file and writing a .mot (the tool does the same solve plus its file I/O), on the same frames.

``rmr``: the muscle-redundancy frame loop, ours (one dynamics solve per frame, Clarabel) against
the seed (51 dynamics solves, SLSQP), on the same frames.
"""

from __future__ import annotations

import contextlib
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any, Callable, Iterator

import numpy as np

from pipeline import catalogue
from pipeline.models import data, model
from pipeline.runner import resources
from pipeline.store.channel import Channel
from pipeline.recording import Recording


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
    """Frames per second of the kinematics stage's IK loop (its kernel, on the recording's
    model as the runner provides it) and of OpenSim's IK tool, on the first ``frames`` frames
    (0: all), each run ``repeat`` times; the median run of each is reported."""
    from pipeline.kernels import kinematics as kin

    rec = Recording.open(recording)
    meta = rec.recording_metadata
    markers = rec.read(catalogue.MARKERS.topic)
    n = min(frames, len(markers)) if frames else len(markers)
    markers = Channel(markers.topic, markers.schema, markers.names, markers.units, markers.log_time_ns[:n],
                      markers.values[:n], markers.attrs)
    params = kin.Params()
    # Steady state: the model is loaded once per process (as in a pipeline run), not per run.
    loaded = resources.provide("model", meta)
    runs: dict[str, list[dict]] = {"ours": [], "baseline": []}
    for i in range(repeat):
        stamps: list[float] = []
        t0 = time.perf_counter()
        kin.solve_ik(markers, loaded, meta, params, lambda done, total: None, stamps)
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


def _ik_tool(meta: Any, markers: Channel, params: Any) -> float:
    """Seconds OpenSim's InverseKinematicsTool takes on the same frames, set up as the stage."""
    from pipeline.models.model import opensim

    osim = opensim()

    from pipeline.kernels import kinematics as kin

    # The tool takes the model over (it initialises the model's system itself when it runs): a
    # private copy, not the shared one the stage's loop uses.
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
def _stdout_silenced() -> Iterator[None]:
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
    ours (one dynamics solve, Clarabel) and the seed (51 dynamics solves, SLSQP), same frames.
    The frames are the reference kinematics' (brought up to date first), as the MATLAB
    comparison uses: the same frames for everyone."""
    from stages import kinematics as kinematics_stage

    from pipeline.runner import run as runner
    from pipeline.kernels import rmr as rmr_kernel

    runner.run(recording, [kinematics_stage.STAGE.with_overrides({"source": "reference"})])
    rec = Recording.open(recording)
    meta = rec.recording_metadata
    rmr_model = resources.provide("rmr_model", meta)
    q, qd, qdd = (rec.read(spec.topic) for spec in (catalogue.Q, catalogue.QD, catalogue.QDD))
    n = min(frames, len(q)) if frames else len(q)
    times = q.time

    def one_run(solver: str) -> dict:
        params = rmr_kernel.Params(solver=solver, gh_constraint=gh)
        loop = rmr_kernel.RmrFrameLoop(meta, params, rmr_model)
        t_start = time.perf_counter()
        sol = rmr_kernel.solve_frames(loop, times[:n], q.values[:n], qd.values[:n], qdd.values[:n])
        out = _summary(sol.status[:, 3] / 1e3, time.perf_counter() - t_start, n)
        out["solved"] = int(np.sum(sol.status[:, 0] == 0))
        return out

    # Warm-up: model preparation, solver construction and the worker pool are per recording
    # (per process, even), not per frame.
    warm = rmr_kernel.RmrFrameLoop(meta, rmr_kernel.Params(gh_constraint=gh), rmr_model)
    rmr_kernel.solve_frames(warm, times[:2], q.values[:2], qd.values[:2], qdd.values[:2])
    runs: dict[str, list[dict]] = {"ours": [], "seed": []}
    for i in range(repeat):
        for name, solver in (("ours", "clarabel"), ("seed", "slsqp")):
            runs[name].append(one_run(solver))
            if progress:
                progress(f"{name}, run {i + 1}: {runs[name][-1]['fps']:.1f} frames/s")

    def median_run(items: list[dict]) -> dict:
        chosen = dict(sorted(items, key=lambda r: r["fps"])[len(items) // 2])
        chosen["fps_all_runs"] = [round(r["fps"], 1) for r in items]
        return chosen

    ours, seed = median_run(runs["ours"]), median_run(runs["seed"])
    return {"trial": meta.get("trial"), "frames": n, "repeat": repeat, "gh_constraint": gh,
            "ours": ours, "seed": seed, "ratio": ours["fps"] / seed["fps"],
            "ratios_per_run": [a["fps"] / b["fps"] for a, b in zip(runs["ours"], runs["seed"])]}
