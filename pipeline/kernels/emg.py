"""EMG against estimated activations: the thesis' Table I protocol
(../shared/docs/validation-protocol.md, section B).

Envelope of a raw EMG channel (1000 Hz): divide by its MVC; 4th-order Butterworth high-pass at
100 Hz, forward only; full-wave rectification; 2nd-order Butterworth low-pass at 2.5 Hz, forward
and backward as MATLAB's filtfilt (6 samples of odd extension: the published code's; the
envelope's edges, where the minimum below often lies, depend on it); for Infraspinatus and
Latissimus dorsi the minimum is subtracted. Time
normalisation: start -> peak is 0-100 % of the movement and peak -> end is 100-200 %; the three
repetitions of a task are resampled onto the % grid of the shortest, the EMG curves smoothed by a
centred moving mean of 30 samples, and the repetitions averaged. A muscle's MAE for a task is
the mean over the % grid of |mean estimate - mean EMG envelope|, the EMG mean interpolated onto
the estimate's grid.

``as_published``: the published analysis read every .exp file as 9 header lines, a Frame column
and 14 channels. shrug01.exp has neither header nor Frame column, so there each channel was
taken from the column to its right (its "TS" is TM, its "Infra" is SA). Reading the file as it
is, SHRUG_0kg TrapS and Infra differ from the published table by 0.06; reading it as published
reproduces the table. The correct reading is the default; the other only reproduces the
published numbers.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable

import numpy as np
import pandas as pd
from scipy import signal

from pipeline.kernels.dsp import filtfilt_matlab
from pipeline.errors import PipelineError

# Table I: name, EMG column, model element(s), MVC.
TABLE_I = (
    ("TrapM", "TM", ("TrapeziusScapula_M",), 4.175),
    ("TrapS", "TS", ("TrapeziusScapula_S",), 0.547),
    ("TrapI", "TI", ("TrapeziusScapula_I",), 3.202),
    ("DeltA", "AD", ("DeltoideusClavicle_A",), 2.225),
    ("DeltP", "PD", ("DeltoideusScapula_P",), 1.378),
    ("DeltM", "MD", ("DeltoideusScapula_M",), 0.706),
    ("PMClav", "PM_Clav", ("PectoralisMajorClavicle_S",), 0.564),
    ("SA", "SA", ("SerratusAnterior_I", "SerratusAnterior_M", "SerratusAnterior_S"), 1.862),
    ("Infra", "Infra", ("Infraspinatus_S",), 0.173),
    ("LatD", "LatD", ("LatissimusDorsi_M",), 0.448),
    ("TMaj", "TMajor", ("TeresMajor",), 1.155),
)
SUBTRACT_MINIMUM = {"Infra", "LatD"}
EXP_COLUMNS = ("AD", "MD", "PD", "TS", "TM", "TI", "Infra", "SA", "LatD", "PM_Sternal", "PM_Clav", "TMajor",
               "Bic", "Tric")
PUBLISHED_HEADER_LINES = 9

# The thesis' Table I (with the GH constraint): M = MATLAB RMR, P = the thesis' Python.
PUBLISHED = {
    ("ABD_0kg", "M"): (0.09, 0.11, 0.06, 0.09, 0.07, 0.07, 0.02, 0.07, 0.08, 0.06, 0.06),
    ("ABD_0kg", "P"): (0.09, 0.11, 0.06, 0.10, 0.06, 0.08, 0.02, 0.06, 0.07, 0.06, 0.05),
    ("ABD_2kg", "M"): (0.07, 0.11, 0.05, 0.07, 0.10, 0.04, 0.03, 0.06, 0.05, 0.13, 0.08),
    ("ABD_2kg", "P"): (0.08, 0.10, 0.06, 0.09, 0.09, 0.04, 0.03, 0.05, 0.06, 0.13, 0.07),
    ("FLX_0kg", "M"): (0.06, 0.07, 0.04, 0.05, 0.05, 0.05, 0.02, 0.05, 0.04, 0.10, 0.07),
    ("FLX_0kg", "P"): (0.06, 0.07, 0.04, 0.05, 0.05, 0.06, 0.02, 0.06, 0.04, 0.10, 0.06),
    ("FLX_2kg", "M"): (0.04, 0.08, 0.02, 0.05, 0.07, 0.04, 0.04, 0.06, 0.02, 0.16, 0.11),
    ("FLX_2kg", "P"): (0.04, 0.08, 0.02, 0.05, 0.06, 0.06, 0.03, 0.06, 0.02, 0.17, 0.10),
    ("SHRUG_0kg", "M"): (0.02, 0.09, 0.01, 0.01, 0.02, 0.02, 0.06, 0.01, 0.08, 0.03, 0.17),
    ("SHRUG_0kg", "P"): (0.02, 0.09, 0.01, 0.01, 0.01, 0.01, 0.06, 0.01, 0.08, 0.03, 0.15),
    ("SHRUG_2kg", "M"): (0.04, 0.06, 0.02, 0.01, 0.02, 0.02, 0.05, 0.02, 0.02, 0.10, 0.12),
    ("SHRUG_2kg", "P"): (0.04, 0.06, 0.02, 0.01, 0.02, 0.01, 0.05, 0.02, 0.01, 0.10, 0.13),
}
TASKS = ("ABD_0kg", "ABD_2kg", "FLX_0kg", "FLX_2kg", "SHRUG_0kg", "SHRUG_2kg")
SMOOTH_SAMPLES = 30
HIGH_PASS_HZ = 100.0  # the envelope's high-pass, as the published analysis filtered


def envelope(raw: np.ndarray, rate_hz: float, mvc: float, subtract_minimum: bool) -> np.ndarray:
    """Normalised linear envelope of one raw EMG channel."""
    if not rate_hz > 2 * HIGH_PASS_HZ:
        raise PipelineError(f"channel /emg: a {rate_hz:g} Hz EMG cannot take the envelope's {HIGH_PASS_HZ:g} Hz "
                            f"high-pass (it needs a rate above {2 * HIGH_PASS_HZ:g} Hz)")
    hp = signal.butter(4, HIGH_PASS_HZ, btype="high", fs=rate_hz, output="sos")
    lp = signal.butter(2, 2.5, btype="low", fs=rate_hz, output="sos")
    x = signal.sosfilt(hp, raw / mvc)
    x = np.abs(x)
    x = filtfilt_matlab(lp, x)
    return x - x.min() if subtract_minimum else x


def as_published(raw: pd.DataFrame) -> pd.DataFrame:
    """A header-less, Frame-less EMG export as the published analysis read it: the first 9 rows
    taken for the header, and every channel from the column to its right."""
    out = raw.iloc[PUBLISHED_HEADER_LINES:].reset_index(drop=True)
    shifted = {left: raw[right].to_numpy()[PUBLISHED_HEADER_LINES:] for left, right in zip(EXP_COLUMNS, EXP_COLUMNS[1:])}
    out = out.assign(**shifted)
    out["time"] = raw["time"].to_numpy()[: len(out)]
    return out


def phase_normalise(values: np.ndarray, rate_hz: float, start: float, peak: float, end: float,
                    n_up: int, n_down: int) -> np.ndarray:
    """The movement's up phase on n_up points (0-100 %) and down phase on n_down (100-200 %)."""
    t = np.arange(len(values)) / rate_hz
    up = np.interp(np.linspace(start, peak, n_up, endpoint=False), t, values)
    down = np.interp(np.linspace(peak, end, n_down), t, values)
    return np.concatenate([up, down])


def percent_grid(n_up: int, n_down: int) -> np.ndarray:
    return np.concatenate([np.linspace(0.0, 100.0, n_up, endpoint=False), np.linspace(100.0, 200.0, n_down)])


@dataclass
class TaskCurves:
    grid: np.ndarray  # % of the movement, estimate's grid
    estimate: np.ndarray  # (reps, points, muscles)
    emg: np.ndarray  # (reps, points, muscles) on the EMG grid
    emg_grid: np.ndarray


def task_curves(trials: list[dict]) -> TaskCurves:
    """``trials``: per repetition a dict with ``activation`` (DataFrame: time + muscles, 100 Hz),
    ``emg`` (DataFrame: time + EMG columns, 1000 Hz) and ``phases`` (start, peak, end in s)
    (the EMG of a header-less file already passed through :func:`as_published` if wanted)."""
    def phase_lengths(rate):
        ups = [int(round((tr["phases"][1] - tr["phases"][0]) * rate)) for tr in trials]
        downs = [int(round((tr["phases"][2] - tr["phases"][1]) * rate)) for tr in trials]
        shortest = int(np.argmin([u + d for u, d in zip(ups, downs)]))
        return ups[shortest], downs[shortest]

    est_rate, emg_rate = 100.0, 1000.0
    n_up, n_down = phase_lengths(est_rate)
    e_up, e_down = phase_lengths(emg_rate)
    estimate, emg = [], []
    for tr in trials:
        start, peak, end = tr["phases"]
        act, raw = tr["activation"], tr["emg"]
        est_rate = 1.0 / float(np.median(np.diff(act["time"])))
        emg_rate = 1.0 / float(np.median(np.diff(raw["time"])))
        est_cols, emg_cols = [], []
        for name, column, elements, mvc in TABLE_I:
            values = act[list(elements)].to_numpy().mean(axis=1)
            est_cols.append(phase_normalise(values, est_rate, start, peak, end, n_up, n_down))
            env = envelope(raw[column].to_numpy(), emg_rate, mvc, name in SUBTRACT_MINIMUM)
            curve = phase_normalise(env, emg_rate, start, peak, end, e_up, e_down)
            curve = pd.Series(curve).rolling(SMOOTH_SAMPLES, center=True, min_periods=1).mean().to_numpy()
            emg_cols.append(curve)
        estimate.append(np.column_stack(est_cols))
        emg.append(np.column_stack(emg_cols))
    return TaskCurves(percent_grid(n_up, n_down), np.array(estimate), np.array(emg), percent_grid(e_up, e_down))


def task_mae(curves: TaskCurves) -> np.ndarray:
    """Per Table I muscle: mean over the grid of |mean estimate - mean EMG|."""
    est = curves.estimate.mean(axis=0)
    emg = curves.emg.mean(axis=0)
    emg_on_grid = np.column_stack([np.interp(curves.grid, curves.emg_grid, emg[:, j]) for j in range(emg.shape[1])])
    return np.abs(est - emg_on_grid).mean(axis=0)


def _muscle_figure(draw: Callable[[Any, int], None], title: str, path) -> None:
    """One panel per Table I muscle (``draw(ax, j)`` fills panel j), on the movement's % grid."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(3, 4, figsize=(13, 8), sharex=True)
    for j, (name, *_rest) in enumerate(TABLE_I):
        ax = axes.flat[j]
        draw(ax, j)
        ax.set_title(name, fontsize=10)
        ax.set_ylim(bottom=0)
        ax.axvline(100, color="0.7", lw=0.6, ls=":")
    axes.flat[-1].axis("off")
    axes.flat[0].legend(fontsize=8, loc="upper left")
    for ax in axes[-1]:
        ax.set_xlabel("movement (%)")
    for ax in axes[:, 0]:
        ax.set_ylabel("activation")
    fig.suptitle(f"{title}; Seth et al. 2019 data, CC BY 4.0")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_task(curves: TaskCurves, task: str, path) -> None:
    """Mean +- SD of the three repetitions per muscle, EMG in grey (the thesis' Fig. 6)."""
    def draw(ax, j: int) -> None:
        e_mean, e_sd = curves.emg.mean(axis=0)[:, j], curves.emg.std(axis=0)[:, j]
        ax.fill_between(curves.emg_grid, e_mean - e_sd, e_mean + e_sd, color="0.85", lw=0)
        ax.plot(curves.emg_grid, e_mean, color="0.45", lw=1.2, label="EMG")
        m, sd = curves.estimate.mean(axis=0)[:, j], curves.estimate.std(axis=0)[:, j]
        ax.fill_between(curves.grid, m - sd, m + sd, color="tab:blue", alpha=0.25, lw=0)
        ax.plot(curves.grid, m, color="tab:blue", lw=1.5, label="RMR (ours)")

    _muscle_figure(draw, f"{task}: mean +- SD of three repetitions (EMG grey)", path)


def plot_model_band(curves: list[TaskCurves], task: str, path) -> None:
    """A model-uncertainty study's task figure: per muscle, the range across models of the
    repetitions' mean activation (band) and its mean across models (line), EMG in grey
    (``curves``: one per model, the same trials)."""
    per_model = np.array([c.estimate.mean(axis=0) for c in curves])  # (models, points, muscles)
    ref = curves[0]

    def draw(ax, j: int) -> None:
        ax.plot(ref.emg_grid, ref.emg.mean(axis=0)[:, j], color="0.55", lw=1.2, label="EMG")
        ax.fill_between(ref.grid, per_model[:, :, j].min(axis=0), per_model[:, :, j].max(axis=0),
                        color="tab:orange", alpha=0.35, lw=0, label=f"range of {len(curves)} models")
        ax.plot(ref.grid, per_model[:, :, j].mean(axis=0), color="tab:orange", lw=1.4, label="mean of models")

    _muscle_figure(draw, f"{task}: activations across {len(curves)} perturbed models (mean of three repetitions; "
                         "EMG grey)", path)
