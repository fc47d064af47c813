"""A study's tables and figures.

- ``activations.parquet``: one row per (model, trial, frame, muscle): ``model`` (0 .. N-1, the
  kept models in draw order), ``draw`` (its draw index), ``trial``, ``time`` (s), ``muscle``,
  ``activation``, and ``ik_rmse_m``, the model's mean marker RMS over the study's trials (the
  acceptance test's number);
- ``summary.parquet`` (and ``.csv``): one row per (trial, muscle): across the models, the mean,
  SD, smallest and largest of each model's mean activation over the trial, and the largest SD
  across models at any frame (``frame_sd_max``);
- ``draws.csv``: every draw tried, its mean marker RMS, whether it was kept and as which model;
- ``figures/<task>.png`` for each task whose three repetitions are in the study: as the paper's,
  per muscle the band of the models' activations (mean over repetitions, phase-normalised as in
  Table I) with their mean, the EMG envelope in grey.
"""

from __future__ import annotations

import csv
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from pipeline.store import atomic

if TYPE_CHECKING:
    import pandas as pd

    from pipeline.reports.study.driver import Result

TABLE = "activations.parquet"
SUMMARY = "summary.parquet"
DRAWS = "draws.csv"
COLUMNS = ("model", "draw", "trial", "time", "muscle", "activation", "ik_rmse_m")


def activations(result: "Result") -> "pd.DataFrame":
    import pandas as pd

    parts = []
    for rank, d in enumerate(result.draws.accepted()):
        for trial in result.settings.trials:
            s = result.solved.get((d, trial))
            if s is None:  # failed: reported in study.json and by the command
                continue
            n, m = s.activation.shape
            parts.append(pd.DataFrame({
                "model": np.full(n * m, rank, dtype=np.int32),
                "draw": np.full(n * m, d, dtype=np.int32),
                "trial": trial,
                "time": np.repeat(s.time_s, m),
                "muscle": np.tile(np.array(s.muscles, dtype=object), n),
                "activation": s.activation.reshape(-1),
                "ik_rmse_m": result.draws.mean_rms(d),
            }))
    if not parts:
        return pd.DataFrame({c: [] for c in COLUMNS})
    table = pd.concat(parts, ignore_index=True)
    for c in ("trial", "muscle"):
        table[c] = table[c].astype("category")
    return table


def summary(table: "pd.DataFrame") -> "pd.DataFrame":
    import pandas as pd

    if table.empty:
        return pd.DataFrame(columns=["trial", "muscle", "models", "mean", "sd", "min", "max", "frame_sd_max"])
    per_model = table.groupby(["trial", "muscle", "model"], observed=True)["activation"].mean().rename("mean_activation")
    across = per_model.groupby(["trial", "muscle"], observed=True).agg(
        models="count", mean="mean", sd=lambda v: float(np.std(v, ddof=1)) if len(v) > 1 else 0.0, min="min", max="max")
    per_frame = table.groupby(["trial", "muscle", "time"], observed=True)["activation"].std(ddof=1)
    across["frame_sd_max"] = per_frame.groupby(["trial", "muscle"], observed=True).max().fillna(0.0)
    return across.reset_index()


def _atomic(path: Path, write) -> None:
    with atomic.replacing(path) as tmp:
        write(str(tmp))


def write(result: "Result", out: Path) -> tuple[dict[str, Path], "pd.DataFrame"]:
    """Write the tables into ``out``; returns their paths by name and the activation table."""
    table = activations(result)
    summ = summary(table)
    paths = {"table": out / TABLE, "summary": out / SUMMARY, "draws": out / DRAWS}
    _atomic(paths["table"], lambda p: table.to_parquet(p, index=False))
    _atomic(paths["summary"], lambda p: summ.to_parquet(p, index=False))
    _atomic(out / "summary.csv", lambda p: summ.to_csv(p, index=False, float_format="%.6g"))
    kept = {d: rank for rank, d in enumerate(result.draws.accepted())}

    def draws_csv(p: str) -> None:
        with open(p, "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(["draw", "mean_marker_rms_m", "kept", "model", "failed"])
            for d in range(result.draws.started):
                rms = result.draws.mean_rms(d) if d in result.draws.rms and result.draws.decided(d) else float("nan")
                w.writerow([d, f"{rms:.6g}", d in kept, kept.get(d, ""), d in result.draws.failed])

    _atomic(paths["draws"], draws_csv)
    return paths, table


def sd_of_mean_activation(table: "pd.DataFrame") -> "pd.Series":
    """Per muscle: the SD across models of the model's mean activation over every trial (the
    issue's headline number), largest first."""
    per_model = table.groupby(["muscle", "model"], observed=True)["activation"].mean()
    return per_model.groupby("muscle", observed=True).std(ddof=1).sort_values(ascending=False)


def figures(table: "pd.DataFrame", bases: dict[str, Path], folder: Path) -> list[Path]:
    """One figure per task with all three repetitions in the table (see the module's docstring)."""
    from pipeline.store import atomic
    from pipeline import catalogue
    from pipeline.kernels import emg
    from pipeline.recording import Recording
    from pipeline.sources import seth2019

    written = []
    by_task: dict[str, list[str]] = {}
    for trial in table["trial"].cat.categories if len(table) else ():
        by_task.setdefault(seth2019.trial(trial).label, []).append(trial)
    for task, trials in sorted(by_task.items()):
        if len(trials) < 3:
            continue
        reps_emg, phases = [], []
        for trial in sorted(trials):
            rec = Recording.open(bases[trial])
            meta = rec.recording_metadata
            reps_emg.append(rec.dataframe(catalogue.EMG_RAW.topic))
            phases.append(tuple(float(meta[k]) for k in ("phase_start_s", "phase_peak_s", "phase_end_s")))
        curves = []
        for _, rows in table[table["trial"].isin(trials)].groupby("model", observed=True):
            if rows["trial"].nunique() < len(trials):  # a failed task: the model is left out of this figure
                continue
            reps = []
            for trial, raw, ph in zip(sorted(trials), reps_emg, phases):
                wide = rows[rows["trial"] == trial].pivot(index="time", columns="muscle", values="activation")
                wide.columns = wide.columns.astype(str)
                reps.append({"activation": wide.reset_index(), "emg": raw, "phases": ph})
            curves.append(emg.task_curves(reps))
        if not curves:
            continue
        folder.mkdir(parents=True, exist_ok=True)
        path = folder / f"{task}.png"
        emg.plot_model_band(curves, task, path)
        written.append(path)
    return written
