"""The model-uncertainty study: draw perturbed models, keep those whose IK fits the markers,
solve every trial with every kept model (Belli et al. 2023; :mod:`.perturbed`).

The published script draws model after model, runs IK on the dataset with each and keeps it when
the mean over trials of its mean marker RMS is at most ``max_rmse_m``, until it has ``models``.
Here the draws are screened in parallel, one IK task per (draw, trial), and the kept models are
*the first ``models`` draws by index that pass*: a draw is only started while the draws started
so far could still fall short of ``models`` (passed + undecided < models), so the draws tried
are always the shortest prefix of the draw sequence that holds ``models`` passes, whatever the
order tasks finish in. With each draw from its own seeded stream (:func:`.perturbed.offsets`), the
kept models, and so every table, depend on the seed alone, not on the number of workers.

A kept draw's solve tasks (IK, fresh from the screening, then RMR) start as soon as it passes.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from pipeline.errors import PipelineError
from pipeline.reports.study import perturbed, tasks
from pipeline.reports.study.execute import Outcome, Tasks

MAX_DRAWS_PER_MODEL = 20  # a bound on the draws (the published loop has none): a limit no model passes is an error


@dataclass(frozen=True)
class Settings:
    models: int
    seed: int
    trials: tuple[str, ...]
    max_radius_m: float = 0.01
    max_rmse_m: float = 0.01
    gh_constraint: bool = True

    def check(self) -> None:
        if self.models < 1:
            raise PipelineError(f"option --models {self.models}: must be at least 1")
        if self.seed < 0:
            raise PipelineError(f"option --seed {self.seed}: must be 0 or positive")
        if not (np.isfinite(self.max_radius_m) and self.max_radius_m >= 0):
            raise PipelineError(f"option --max-radius {self.max_radius_m}: must be a distance in metres, 0 or more")
        if not (np.isfinite(self.max_rmse_m) and self.max_rmse_m > 0):
            raise PipelineError(f"option --max-rmse {self.max_rmse_m}: must be a positive distance in metres")
        if not self.trials:
            raise PipelineError("option --trials: no trials")

    def as_dict(self) -> dict:
        return {"models": self.models, "seed": self.seed, "trials": list(self.trials), "max_radius_m": self.max_radius_m,
                "max_rmse_m": self.max_rmse_m, "gh_constraint": self.gh_constraint}


@dataclass
class Draws:
    """The screening's state: each draw's per-trial marker RMS, and what was decided."""

    settings: Settings
    rms: dict[int, dict[str, float]] = field(default_factory=dict)
    frames: int = 0  # frames screened (IK)
    failed: set[int] = field(default_factory=set)
    started: int = 0  # draws 0 .. started-1 have been started

    def mean_rms(self, draw: int) -> float:
        return float(np.mean(list(self.rms[draw].values())))

    def decided(self, draw: int) -> bool:
        return draw in self.failed or len(self.rms.get(draw, {})) == len(self.settings.trials)

    def passed(self, draw: int) -> bool:
        return draw not in self.failed and self.decided(draw) and self.mean_rms(draw) <= self.settings.max_rmse_m

    def undecided(self) -> int:
        return sum(not self.decided(d) for d in range(self.started))

    def passes(self) -> int:
        return sum(self.passed(d) for d in range(self.started))

    def wanted(self) -> bool:
        """Whether another draw must start now (see the module's docstring)."""
        return self.passes() + self.undecided() < self.settings.models

    def accepted(self) -> list[int]:
        return [d for d in range(self.started) if self.passed(d)][: self.settings.models]

    def rejected(self) -> list[int]:
        return [d for d in range(self.started) if self.decided(d) and d not in self.failed and not self.passed(d)]


@dataclass
class Result:
    settings: Settings
    draws: Draws
    solved: dict[tuple[int, str], tasks.Solved]
    failures: list[dict]
    wall_s: float
    workers: int
    task_count: int


def run(settings: Settings, out: Path, bases: dict[str, Path], load_kg: dict[str, float], client,
        on_progress: Callable[[int, int, int], None] | None = None, on_draw: Callable[[str], None] | None = None) -> Result:
    """Run the study on ``client`` (see :mod:`.execute`): ``bases`` are the trials' ingested
    recordings, ``out`` the study folder (models/ and recordings/ go into it)."""
    from pipeline.reports.study.execute import worker_count

    settings.check()
    t0 = time.perf_counter()
    draws = Draws(settings)
    queue = Tasks(client, on_progress)
    files: dict[int, perturbed.Draw] = {}
    solved: dict[tuple[int, str], tasks.Solved] = {}
    failures: list[dict] = []
    limit = MAX_DRAWS_PER_MODEL * settings.models

    def task(draw: int, trial: str) -> tasks.Task:
        return tasks.Task(draw, trial, str(out / "recordings" / f"draw-{draw:04d}" / f"{trial}.mcap"),
                          str(bases[trial]), str(files[draw].file_for(load_kg[trial])), settings.gh_constraint)

    def start_draws() -> None:
        while draws.wanted():
            if draws.started >= limit:
                raise PipelineError(f"study: {draws.passes()} of {settings.models} models passed after {limit} draws "
                                    f"(mean marker RMS <= {settings.max_rmse_m} m; is --max-rmse too strict?)")
            d = draws.started
            files[d] = perturbed.make(d, settings.seed, settings.max_radius_m, out / "models")
            draws.started += 1
            for trial in settings.trials:
                t = task(d, trial)
                queue.submit(tasks.screen, t, key=f"screen-{t.key}", tag=("screen", d, trial))

    def fail(kind: str, draw: int, trial: str, outcome: Outcome) -> None:
        failures.append({"task": kind, "draw": draw, "trial": trial, "error": outcome.error})

    announced: set[int] = set()
    start_draws()
    for (kind, d, trial), outcome in queue:
        if kind == "screen":
            if outcome.failed:
                fail(kind, d, trial, outcome)
                draws.failed.add(d)
            else:
                draws.rms.setdefault(d, {})[trial] = outcome.value.marker_rms_m
                draws.frames += outcome.value.frames
            if d in announced or not draws.decided(d):
                pass
            elif draws.passed(d):
                announced.add(d)
                if on_draw:
                    on_draw(f"draw {d}: kept (mean marker RMS {draws.mean_rms(d) * 1e3:.2f} mm)")
                for tr in settings.trials:
                    t = task(d, tr)
                    queue.submit(tasks.solve, t, key=f"solve-{t.key}", tag=("solve", d, tr))
            else:
                announced.add(d)
                if on_draw:
                    on_draw(f"draw {d}: " + ("failed" if d in draws.failed else
                                             f"rejected (mean marker RMS {draws.mean_rms(d) * 1e3:.2f} mm)"))
            start_draws()
        elif outcome.failed:
            fail(kind, d, trial, outcome)
        else:
            solved[d, trial] = outcome.value
    return Result(settings, draws, solved, failures, time.perf_counter() - t0, worker_count(client), queue.total)


def trial_loads(trials: Sequence[str]) -> dict[str, float]:
    from pipeline.sources import seth2019

    return {t: seth2019.trial(t).load_kg for t in trials}
