"""Studies over many models and trials, on a Dask cluster: the published model-uncertainty
study (``pipeline study perturb``; Belli et al. 2023, :mod:`.driver`).

A study folder holds everything a study writes, and is what workers on other machines must
reach (a shared filesystem on a cluster):

- ``base/``: the trials' ingested recordings (raw channels only);
- ``models/``: the perturbed models (``draw-0007-no-load.osim``, ``draw-0007-2kg.osim``);
- ``recordings/draw-0007/ABD01.mcap``: one recording per (draw, trial), the task's state;
- the tables and figures of :mod:`.results`, and ``study.json``: the settings and the report.

Running a study again into the same folder with the same settings resumes it: the draws are the
same, and each task finds its recording's stages fresh. Other settings need ``overwrite``.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Callable

from pipeline.errors import PipelineError
from pipeline.reports.study.driver import Result, Settings

__all__ = ["Settings", "Result", "perturb", "STUDY_FILE"]

STUDY_FILE = "study.json"
TOP_SD = 8  # muscles shown with the largest across-model SD


def _prepare_folder(out: Path, settings: Settings, overwrite: bool) -> None:
    if out.exists() and not out.is_dir():
        raise PipelineError(f"option --out {out}: is a file, not a folder")
    record = out / STUDY_FILE
    if record.is_file():
        try:
            before = json.loads(record.read_text()).get("settings")
        except (ValueError, UnicodeDecodeError):
            before = None
        if before != settings.as_dict():
            if not overwrite:
                raise PipelineError(f"option --out {out}: holds a study with other settings (pass --overwrite to replace it)")
            for part in ("recordings", "models", "figures"):
                shutil.rmtree(out / part, ignore_errors=True)
            record.unlink()
    elif out.is_dir() and any(out.iterdir()) and not (out / "base").is_dir():
        if not overwrite:
            raise PipelineError(f"option --out {out}: is a folder that holds no study (pass --overwrite to write into it)")
    out.mkdir(parents=True, exist_ok=True)


def perturb(settings: Settings, out: Path, client, overwrite: bool = False,
            on_progress: Callable[[int, int, int], None] | None = None,
            on_draw: Callable[[str], None] | None = None, figures: bool = True) -> dict:
    """Run the model-uncertainty study into ``out`` on the Dask ``client``; returns the report
    (also written to ``out/study.json``)."""
    from pipeline.sources import seth2019
    from pipeline.reports.study import driver, results

    settings.check()
    _prepare_folder(out, settings, overwrite)
    bases = {t: seth2019.ingest(t, out / "base")[0] for t in settings.trials}
    result = driver.run(settings, out, bases, driver.trial_loads(settings.trials), client, on_progress, on_draw)
    paths, table = results.write(result, out)
    figure_paths = results.figures(table, bases, out / "figures") if figures and len(table) else []
    sd = results.sd_of_mean_activation(table) if result.settings.models > 1 and len(table) else None
    report = {
        "settings": settings.as_dict(),
        "models_accepted": len(result.draws.accepted()),
        "models_rejected": len(result.draws.rejected()),
        "draws": result.draws.started,
        "table": str(paths["table"]),
        "summary": str(paths["summary"]),
        "draws_table": str(paths["draws"]),
        "figures": [str(p) for p in figure_paths],
        "failed": result.failures,
        "tasks": result.task_count,
        "frames": int(sum(len(s.time_s) for s in result.solved.values())),  # solved (IK and RMR)
        "frames_screened": result.draws.frames,  # IK of every draw on every trial
        "unsolved_frames": int(sum(s.unsolved_frames for s in result.solved.values())),
        "workers": result.workers,
        "wall_s": round(result.wall_s, 3),
        "sd_of_mean_activation": {} if sd is None else {m: round(float(v), 6) for m, v in sd.head(TOP_SD).items()},
    }
    (out / STUDY_FILE).write_text(json.dumps(report, indent=2) + "\n")
    return report


def trials(given: list[str] | None) -> tuple[str, ...]:
    """``--trials``: names the dataset knows, or ``all`` (the default)."""
    from pipeline.sources import seth2019

    if not given or given == ["all"]:
        return tuple(seth2019.TRIALS)
    if "all" in given:
        raise PipelineError("option --trials: 'all' stands alone")
    names = tuple(seth2019.trial(t).name for t in given)
    if len(set(names)) != len(names):
        raise PipelineError(f"option --trials: a trial is given twice ({', '.join(given)})")
    return names
