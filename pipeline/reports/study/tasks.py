"""What a study's worker does: one task per (model, trial), each in one process.

A task's state is a recording: the trial's ingested recording copied into the study folder
(``recordings/draw-0007/ABD01.mcap``) with the draw's model attached (:func:`pipeline.models.model_input.assign`).
The runner then brings ``kinematics`` (``screen``) or ``kinematics`` and ``rmr`` (``solve``) up
to date on it, so a task that is run again (a retry, a worker lost mid-task, a resumed study)
finds what is already done fresh and does only the rest; a recording's commits are atomic, so a
task killed half-way leaves it readable.

Inside a task the RMR runs in this process alone (:func:`pipeline.parallel.processes.limited`): on a
cluster the parallelism is the scheduler's, one task per core, and a task's helpers would only
fight its neighbours for the core.

Tasks return plain arrays (no recording is sent back); what a task reads and writes lives on the
filesystem every worker shares.
"""

from __future__ import annotations

import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline.store import atomic
from pipeline import catalogue
from pipeline.models import model, model_input
from pipeline.parallel import processes
from pipeline.runner import run as runner
from pipeline.recording import Recording


@dataclass(frozen=True)
class Task:
    """One (model, trial) of a study: where its recording is and what it is made from."""

    draw: int  # the perturbed model's draw index
    trial: str
    recording: str  # the task's recording (created from ``base`` on first use)
    base: str  # the trial's ingested recording
    model_file: str  # the draw's model for the trial's load condition
    gh_constraint: bool = True

    @property
    def key(self) -> str:
        return f"draw-{self.draw:04d}-{self.trial}"


@dataclass(frozen=True)
class Screened:
    """IK of one trial with one model: the mean over frames of the per-frame marker RMS (m),
    as the published script's acceptance test takes it (IK tool's ``marker_error_RMS``)."""

    draw: int
    trial: str
    marker_rms_m: float
    frames: int


@dataclass(frozen=True)
class Solved:
    draw: int
    trial: str
    time_s: np.ndarray  # (frames,)
    muscles: tuple[str, ...]
    activation: np.ndarray  # (frames, muscles); NaN where a frame has no solution
    unsolved_frames: int


def _prepare(task: Task) -> Path:
    """The task's recording, made on first use: the base recording's bytes, then the model."""
    path = Path(task.recording)
    if not path.is_file():
        with atomic.replacing(path) as tmp:
            shutil.copyfile(task.base, tmp)
    rec = Recording.open(path)
    model_input.assign(rec, Path(task.model_file))  # no-op when it is the recording's model already
    return path


def _stages(task: Task, solve: bool):
    from stages import kinematics, rmr

    chosen = [kinematics.STAGE]
    if solve:
        chosen.append(rmr.STAGE.with_overrides({"gh_constraint": str(task.gh_constraint).lower()}))
    return runner.order(chosen)


def screen(task: Task) -> Screened:
    """IK of the trial with the draw's model (the acceptance test's half of the work)."""
    with processes.limited(1), model.released():
        path = _prepare(task)
        runner.run(path, _stages(task, solve=False))
        rms = Recording.open(path).read(catalogue.MARKER_RESIDUALS.topic).column("rms")
    return Screened(task.draw, task.trial, float(np.nanmean(rms)), len(rms))


def solve(task: Task) -> Solved:
    """IK (fresh from :func:`screen`, unless run elsewhere) and RMR of the trial with the draw's model."""
    with processes.limited(1), model.released():
        path = _prepare(task)
        runner.run(path, _stages(task, solve=True))
        act = Recording.open(path).read(catalogue.ACTIVATION.topic)
    values = np.ascontiguousarray(act.values, dtype=np.float64)
    return Solved(task.draw, task.trial, act.time, tuple(act.names), values,
                  int(np.isnan(values).any(axis=1).sum()))


# --- pipeline run --scheduler: one task per recording ----------------------------------------


@dataclass(frozen=True)
class RunTask:
    """``pipeline run`` of one recording on a worker: the planned stages, then the view."""

    recording: str
    stages: tuple  # the planned :class:`pipeline.runner.stage.Stage` objects, in order
    force: bool = False
    window_s: float | None = None
    view: bool = True


def run_recording(task: RunTask) -> list:
    """The recording's stage results (:class:`pipeline.runner.run.StageResult`), the view's last."""
    from pipeline.views.offline import refresh

    with processes.limited(1):
        results = runner.run(Path(task.recording), list(task.stages), force=task.force, window_s=task.window_s)
        view = refresh(Path(task.recording)) if task.view else None
    return results + ([view] if view is not None else [])
