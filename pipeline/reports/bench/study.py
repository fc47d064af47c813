"""``pipeline bench study``: the model-uncertainty study on one local worker and on several, in
the same run, from the same seed: wall time, frames per second, the speed-up, and whether the
tables are identical (they must be: the parallelism is the scheduler's alone).

Each run writes a new study folder (nothing is resumed from the other); the trials' ingest and
the tables' writing are outside the timed part, which is the tasks' (screening and solving).
"""

from __future__ import annotations

import shutil
import tempfile
from pathlib import Path
from typing import Callable


def study(settings, workers: int, keep: Path | None = None, progress: Callable[[str], None] | None = None) -> dict:
    """``settings``: a :class:`pipeline.reports.study.Settings`; ``workers``: the parallel run's."""
    import pandas as pd

    from pipeline.reports import study as studies
    from pipeline.reports.study import execute

    say = progress or (lambda text: None)
    with tempfile.TemporaryDirectory(prefix="bench-study-") as tmp:
        root = keep or Path(tmp)
        runs = {}
        for label, n in (("one_worker", 1), ("workers", workers)):
            shutil.rmtree(root / label, ignore_errors=True)  # a run resumes nothing
            say(f"study on {n} local worker(s): {settings.models} models, {len(settings.trials)} trials")
            with execute.connect("local", n) as client:
                runs[label] = studies.perturb(settings, root / label, client, overwrite=True, figures=False)
        tables = {k: pd.read_parquet(r["table"]) for k, r in runs.items()}
        identical = tables["one_worker"].equals(tables["workers"])
    one, many = runs["one_worker"], runs["workers"]
    return {
        "tasks": many["tasks"],
        "frames": many["frames"],
        "frames_screened": many["frames_screened"],
        "workers": many["workers"],
        "wall_s": many["wall_s"],
        "frames_per_s": round(many["frames"] / many["wall_s"], 2),
        "speedup_vs_one_worker": round(one["wall_s"] / many["wall_s"], 3),
        "one_worker": {"wall_s": one["wall_s"], "frames_per_s": round(one["frames"] / one["wall_s"], 2)},
        "tables_identical": bool(identical),
        "models_accepted": many["models_accepted"],
        "models_rejected": many["models_rejected"],
        "settings": many["settings"],
    }
