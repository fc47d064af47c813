"""Which robot stiffness keeps a tendon below its threshold in an exercise (``pipeline advise
stiffness``)? The exercise simulated at each stiffness and run through the whole chain, one
session per stiffness, each a task on the project's Dask execution (:mod:`.study.execute`), as
the model-uncertainty study's.

Each session is what ``pipeline simulate session --exercise E --stiffness K``, ``pipeline
ingest ros2`` and ``pipeline run`` make of it, with the element's threshold in the session's
safety profile (so that its maps, events and report use it): the bag, its truth and the processed
recording stay in the output folder, to be looked at or reported (``pipeline report session``).

What the simulation assumes (:mod:`pipeline.robot.simulate`): the patient moves the arm along the
exercise's prescribed path, whatever the stiffness; the robot's Cartesian impedance holds the
start pose as its reference, so a stiffer robot pushes back harder along the way, and the
muscles the solve finds must overcome it. It says what a stiffness does to the strain of a patient
who keeps to the movement, not whether the patient would.

Per stiffness, from the processed recording (as ``pipeline report session`` computes them):
the element's ``peak_strain_pct``, ``mean_strain_pct`` (over the frames with a strain) and
``time_over_s`` (the frames over the threshold times the frame period). The peak can come where
the robot adds no force (at the start pose, its reference), and then does not change with the
stiffness; the mean says what the stiffness does over the whole movement. ``recommended``: the longest run of consecutive tested stiffnesses whose peak
stays at or below the threshold, as ``{min_n_per_m, max_n_per_m}`` (None when no tested
stiffness does): a range among the values tried, not between them.
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Sequence

from pipeline.errors import PipelineError
from pipeline.robot.session import Session


@dataclass(frozen=True)
class Job:
    """One session to simulate and process."""

    exercise: str
    stiffness_n_per_m: float
    element: str
    threshold_pct: float
    duration_s: float
    seed: int
    folder: str
    session: Session

    @property
    def name(self) -> str:
        return f"{self.exercise}_K{self.stiffness_n_per_m:g}"


def session_of(base: Session, exercise: str, stiffness: float, element: str, threshold_pct: float) -> Session:
    """The session file's settings for one stiffness: the exercise, the stiffness, and the
    element's threshold laid over the profile's others."""
    names = dict(base.safety.thresholds_pct)
    names[element] = threshold_pct
    return dataclasses.replace(base, exercise=exercise, stiffness_n_per_m=stiffness,
                               safety=dataclasses.replace(base.safety, thresholds_pct=tuple(sorted(names.items()))))


def run_one(job: Job) -> dict[str, Any]:
    """Simulate, ingest and process one session (in a worker); its row. A worker is one core of
    the cluster: the session's stages start no helper processes of their own."""
    from pipeline.models import model
    from pipeline.parallel import processes

    with processes.limited(1), model.released():
        return _run_one(job)


def _run_one(job: Job) -> dict[str, Any]:
    from pipeline.models import data
    from pipeline.models import model as model_files
    from pipeline.models.shoulder import Glenohumeral
    from pipeline.reports import session_report
    from pipeline.robot import simulate
    from pipeline.robot.stack import RELEASES
    from pipeline.runner import run as runner
    from pipeline.sources import ros2
    from stages import registry

    folder = Path(job.folder)
    config = job.session
    gh = Glenohumeral(data.path(model_files.MODEL_2KG if config.load == "2kg" else model_files.MODEL_NO_LOAD))
    settings = simulate.Settings(rate_hz=RELEASES["rolling"].rate_hz, seed=job.seed, exercise=job.exercise,
                                 stiffness=job.stiffness_n_per_m, duration=job.duration_s)
    settings.check()
    bag = folder / "bags" / f"{job.name}.mcap"
    bag.parent.mkdir(parents=True, exist_ok=True)
    sim = simulate.simulate(config, gh, settings)
    simulate.write_bag(sim, config, bag, settings)
    simulate.write_truth(sim, settings, config, bag)
    path = ros2.ingest(bag, folder, config, overwrite=True)
    runner.run(path, runner.plan(registry(), "all"))
    report = session_report.numbers(path)
    row = next(e for e in report["elements"] if e["element"] == job.element)
    return {"stiffness_n_per_m": job.stiffness_n_per_m, "peak_strain_pct": row["peak_strain_pct"],
            "mean_strain_pct": row["mean_strain_pct"], "time_over_s": row["time_over_s"],
            "threshold_pct": row["threshold_pct"], "recording": str(path)}


def recommended(table: Sequence[dict[str, Any]], threshold_pct: float) -> dict[str, float] | None:
    rows = sorted(table, key=lambda r: r["stiffness_n_per_m"])
    best: list[dict] = []
    run: list[dict] = []
    for r in rows:
        run = run + [r] if r["peak_strain_pct"] <= threshold_pct else []
        if len(run) > len(best):
            best = run
    if not best:
        return None
    return {"min_n_per_m": best[0]["stiffness_n_per_m"], "max_n_per_m": best[-1]["stiffness_n_per_m"]}


def advise(exercise: str, element: str, threshold_pct: float, stiffnesses: Sequence[float], folder: Path,
           base: Session, duration_s: float, seed: int, scheduler: str = "local", workers: int | None = None,
           on_progress: Callable[[int, int, int], None] | None = None) -> dict[str, Any]:
    from pipeline.catalogue import RC_ELEMENTS
    from pipeline.reports.study.execute import Tasks, connect

    if element not in RC_ELEMENTS:
        raise PipelineError(f"option --element {element!r}: not a rotator-cuff element ({', '.join(RC_ELEMENTS)})")
    if not (math.isfinite(threshold_pct) and 0 < threshold_pct <= 100):
        raise PipelineError(f"option --threshold {threshold_pct:g}: must be above 0 and at most 100 %")
    jobs = [Job(exercise, float(k), element, threshold_pct, duration_s, seed, str(folder),
                session_of(base, exercise, float(k), element, threshold_pct)) for k in stiffnesses]
    table, failed = [], []
    with connect(scheduler, workers) as client:
        tasks = Tasks(client, on_progress)
        for job in jobs:
            tasks.submit(run_one, job, key=f"advise-{job.name}-{seed}", tag=job)
        for job, outcome in tasks:
            if outcome.failed:
                failed.append(f"K = {job.stiffness_n_per_m:g} N/m: {outcome.error}")
            else:
                table.append(outcome.value)
    if failed:
        raise PipelineError(f"advise stiffness: {len(failed)} of {len(jobs)} sessions failed; {failed[0]}")
    table.sort(key=lambda r: r["stiffness_n_per_m"])
    return {"exercise": exercise, "element": element, "threshold_pct": threshold_pct, "duration_s": duration_s,
            "seed": seed, "table": table, "recommended": recommended(table, threshold_pct)}


def plot(result: dict[str, Any], out: Path) -> Path:
    """Peak strain (and time over) against stiffness, with the threshold and the range."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    k = [r["stiffness_n_per_m"] for r in result["table"]]
    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    ax.plot(k, [r["peak_strain_pct"] for r in result["table"]], marker="o", color="#0072B2", label="peak strain")
    ax.axhline(result["threshold_pct"], color="#b00020", linestyle="-.", label=f"threshold {result['threshold_pct']:g} %")
    rec = result["recommended"]
    if rec is not None:
        ax.axvspan(rec["min_n_per_m"] - 1, rec["max_n_per_m"] + 1, color="#009E73", alpha=0.15, label="below the threshold")
    ax.set_xlabel("robot stiffness (N/m)")
    ax.set_ylabel(f"{result['element'].replace('_', ' ')} peak strain (%)")
    ax.set_title(f"{result['exercise']}: {result['element'].replace('_', ' ')} against stiffness", fontsize=10)
    ax.legend(fontsize=8)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.tmp.png")
    fig.savefig(tmp)
    plt.close(fig)
    tmp.replace(out)
    return out


def write_json(result: dict[str, Any], out: Path) -> Path:
    tmp = out.with_name(f".{out.name}.tmp")
    tmp.write_text(json.dumps(result, indent=2))
    tmp.replace(out)
    return out
