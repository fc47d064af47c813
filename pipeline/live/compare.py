"""Live results against the offline pipeline on the same raw data, and both against the
simulator's truth (``pipeline validate live REC [--truth T]``).

Live against offline. The offline stages are the reference; run on a finished live recording
they write their channels beside live mode's ``/live/...`` ones. What differs is what causality
costs: the causal estimate lags the zero-phase one and its derivatives are noisier, and strain
comes from the tables rather than each frame's own equilibrium. Reported: mean absolute
differences of the activations (all muscles, and the rotator cuff) and of the tendon strains
over the frames both solved, and ``lag_ms``, how long live lags offline (ms, > 0 when live is
later), by :func:`lag_s` on the offline frame grid (frames live did not solve are gaps) of

- ``q``: shoulder_elv of ``/live/kinematics/q`` behind ``/kinematics/q``;
- ``activation``: the summed rotator-cuff activation (the eight RC_ELEMENTS of ``/rmr/activation``);
- ``strain``: the peak strain, per frame the largest of the rotator-cuff tendons' strains
  (``/strain/tendon_strain``, %).

Against the truth (``--truth``, the simulator's ``S.truth.parquet``). The truth's activation and
strain are the stages' own results on the true motion: q is the model's default coordinates with
plane_elv, shoulder_elv and axial_rot from the truth (deg -> rad) interpolated to the recording's
frame times (those of ``/kinematics/q``), qd and qdd their central differences (``np.gradient``;
the true angles have no noise to filter), ``/forces/elbow_wrench`` the truth's force_y, force_z
and torque_x. On these, in memory (:func:`pipeline.runner.run.evaluate`), the ``rmr`` stage and the
``strain`` stage run with the parameters the live run recorded (metadata ``live`` -> ``params``;
``strain.method`` = tables), and the strain stage once more with the offline strain stage's
parameters (``equilibrium`` by default), since the offline strain is to be judged by its own
method, not by the tables'. Both blocks are over the same frames: those live solved, offline
solved and the truth solved (all activations finite), ``frames`` of them:

- ``truth``: live (``/live/rmr/activation``, ``/live/strain/tendon_strain``) against the truth
  activation and the truth's table strain;
- ``offline_truth``: the zero-phase offline result (``/rmr/activation``,
  ``/strain/tendon_strain``) against the same truth activation and the truth's strain by the
  offline method.

Each block: ``activation_mae`` (mean |a - a_true| over all muscles and frames),
``activation_mae_rotator_cuff`` (the eight RC elements), ``strain_peak_error_pp`` (mean over the
frames of |peak RC strain - true peak RC strain|, percentage points) and
``strain_peak_error_pp_max`` (its largest).

The one place of live mode that imports ``stages``: the comparison runs the offline stages
(``stages.registry()``, through :func:`pipeline.runner.run.evaluate`) on the truth; live mode's own
frames go through the kernels only (``tests/test_architecture.py`` allows this crossing alone).
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from pipeline import catalogue
from pipeline.runner import resources
from pipeline.store.channel import Channel
from pipeline.errors import PipelineError
from pipeline.recording import Recording
from pipeline.runner.stage import Stage
from pipeline.models.strain_tables import GH_COORDINATES, RC_ELEMENTS

Q, QD, QDD = catalogue.Q.topic, catalogue.QD.topic, catalogue.QDD.topic
ACTIVATION, STRAIN, ELBOW_WRENCH = catalogue.ACTIVATION.topic, catalogue.TENDON_STRAIN.topic, catalogue.ELBOW_WRENCH.topic
JOINT_POSITION = catalogue.JOINT_POSITION.topic  # the raw frames the offline kinematics computes q at
WRENCH_NAMES = catalogue.ELBOW_WRENCH_NAMES  # elbow frame, N, N, N m
TRUTH_COLUMNS = ("time", *GH_COORDINATES, *WRENCH_NAMES)  # s, deg, N, N m
COVER_TOL_S = 1e-6  # the truth's and the recording's clocks agree to rounding


def _live(topic: str) -> str:
    return catalogue.spec(topic).live.topic


def lag_s(reference: np.ndarray, delayed: np.ndarray, dt: float, max_lag_s: float = 0.5) -> float:
    """How long ``delayed`` lags ``reference`` (s, > 0 when it is later): the shift that makes
    them agree best (least mean squared difference over the overlap; a raw cross-correlation
    favours no shift on signals with long holds), refined by a parabola through its neighbours.
    NaN marks a gap; NaN is returned when no shift overlaps on more than half the samples."""
    m = int(round(max_lag_s / dt))
    n = len(reference)
    lags = np.arange(-m, m + 1)
    cost = np.full(len(lags), np.inf)
    for j, k in enumerate(range(-m, m + 1)):
        a = reference[max(0, -k):n - max(0, k)]
        b = delayed[max(0, k):n - max(0, -k)]
        ok = np.isfinite(a) & np.isfinite(b)
        if ok.sum() > n // 2:
            cost[j] = np.mean((a[ok] - b[ok]) ** 2)
    if not np.isfinite(cost).any():
        return float("nan")
    i = int(np.argmin(cost))
    shift = 0.0
    if 0 < i < len(cost) - 1 and np.isfinite(cost[i - 1:i + 2]).all():
        denom = cost[i - 1] - 2 * cost[i] + cost[i + 1]
        shift = 0.5 * (cost[i - 1] - cost[i + 1]) / denom if denom > 0 else 0.0
    return float((lags[i] + shift) * dt)


@dataclass(frozen=True)
class Truth:
    """The simulator's truth table (``S.truth.parquet``), checked: its columns are TRUTH_COLUMNS'."""

    path: Path
    time_s: np.ndarray
    columns: dict[str, np.ndarray]

    def at(self, name: str, times_s: np.ndarray) -> np.ndarray:
        return np.interp(times_s, self.time_s, self.columns[name])

    def check_covers(self, times_s: np.ndarray) -> None:
        if self.time_s[0] > times_s[0] + COVER_TOL_S or self.time_s[-1] < times_s[-1] - COVER_TOL_S:
            raise PipelineError(f"{self.path}: the truth covers {self.time_s[0]:.3f}-{self.time_s[-1]:.3f} s, "
                                f"not the recording's frames at {times_s[0]:.3f}-{times_s[-1]:.3f} s")


def truth_file(truth: Path, recording: Path) -> Path:
    """The simulator's truth for ``recording``: ``truth`` itself, or ``<recording stem>.truth.parquet``
    in the folder ``truth`` (every report that takes a truth finds it here)."""
    truth = Path(truth)
    if truth.is_dir():
        truth = truth / (Path(recording).stem + ".truth.parquet")
    if not truth.is_file():
        raise PipelineError(f"{truth}: no such truth file (the simulator writes BAG.truth.parquet beside the bag)")
    return truth


def load_truth(truth: Path, rec: Recording) -> Truth:
    """The truth for ``rec`` (:func:`truth_file`), read and checked against the recording's raw
    frames, so a bad file is an error before any stage runs."""
    import pandas as pd

    truth = truth_file(truth, rec.path)
    try:
        table = pd.read_parquet(truth)
    except Exception as exc:  # pyarrow's errors have no common base; any means "not a truth table"
        first = (str(exc).strip().splitlines() or [type(exc).__name__])[0]
        raise PipelineError(f"{truth}: not a readable parquet table ({first})") from None
    _same_session(truth, rec)
    missing = [c for c in TRUTH_COLUMNS if c not in table.columns]
    if missing:
        raise PipelineError(f"{truth}: no column {', '.join(missing)} (a simulator's truth has {', '.join(TRUTH_COLUMNS)})")
    columns = {}
    for c in TRUTH_COLUMNS:
        if not pd.api.types.is_numeric_dtype(table[c]) or pd.api.types.is_bool_dtype(table[c]):
            raise PipelineError(f"{truth}: column {c} holds {table[c].dtype} values, not numbers")
        columns[c] = table[c].to_numpy(dtype=float)
    bad = [c for c, v in columns.items() if not np.isfinite(v).all()]
    if bad or len(table) < 2:
        raise PipelineError(f"{truth}: " + (f"column {bad[0]} is not finite throughout" if bad else "fewer than 2 rows"))
    t = columns.pop("time")
    if not (np.diff(t) > 0).all():
        raise PipelineError(f"{truth}: its time column is not increasing")
    out = Truth(truth, t, columns)
    if JOINT_POSITION in rec:
        info = rec.info(JOINT_POSITION)
        out.check_covers(np.array([info.start_ns, info.end_ns]) / 1e9)
    return out


def _same_session(truth: Path, rec: Recording) -> None:
    """A simulator's truth and bag both keep its settings: those of another session (flexion
    against an abduction's recording) would be compared as if they were the same movement."""
    import pyarrow.parquet as pq

    try:
        said = json.loads((pq.read_schema(truth).metadata or {}).get(b"settings", b"{}"))
        recorded = json.loads(rec.recording_metadata.get("simulation", "{}"))
    except (ValueError, TypeError, AttributeError):
        return  # a truth or a recording that does not say: its columns are what is checked
    if not isinstance(said, dict) or not isinstance(recorded, dict):
        return
    for key in ("exercise", "stiffness", "seed", "duration", "rate_hz"):
        if key in said and key in recorded and said[key] != recorded[key]:
            raise PipelineError(f"{truth}: the truth of another session: its {key} is {said[key]!r}, the recording "
                                f"{rec.path.name}'s {recorded[key]!r}")


def _with_params(stage: Stage, given: object, where: str) -> Stage:
    """``stage`` with the parameters a live run recorded (JSON: tuples came back as lists)."""
    if not isinstance(given, dict):
        raise PipelineError(f"{where}: the live run recorded no {stage.name} parameters")
    fields = {f.name for f in dataclasses.fields(stage.params)}
    unknown = sorted(set(given) - fields)
    if unknown:
        raise PipelineError(f"{where}: the live run's {stage.name}.{unknown[0]} is not a parameter of stage {stage.name}")
    values = {k: tuple(v) if isinstance(v, list) else v for k, v in given.items()}
    return dataclasses.replace(stage, params=dataclasses.replace(stage.params, **values))


def truth_results(rec: Recording, truth: Truth, offline_strain: Stage, rmr: Stage, strain: Stage,
                  progress=None) -> tuple[Channel, Channel, Channel]:
    """The truth's activation, its strain by live's method and its strain by the offline
    ``offline_strain`` stage's, from the true motion at the frames of the recording's
    ``/kinematics/q`` (the ``rmr`` and ``strain`` stages carry live's parameters)."""
    from pipeline.runner import run as runner

    q_off, w_off = rec.read(Q), rec.read(ELBOW_WRENCH)
    t = q_off.time
    truth.check_covers(t)
    meta = rec.recording_metadata
    cs = resources.provide("model", meta).model.getCoordinateSet()
    if tuple(cs.get(i).getName() for i in range(cs.getSize())) != q_off.names:
        raise PipelineError(f"{rec.path}: channel {Q}: coordinates differ from the model's {meta['model_file']}")
    q = np.tile([cs.get(i).getDefaultValue() for i in range(cs.getSize())], (len(t), 1))
    for name in GH_COORDINATES:
        q[:, q_off.names.index(name)] = np.radians(truth.at(name, t))
    qd = np.gradient(q, t, axis=0)
    qdd = np.gradient(qd, t, axis=0)
    attrs = {"sample_rate_hz": q_off.attrs.get("sample_rate_hz", ""), "filter": "none",
             "description": f"the simulator's true motion ({truth.path.name})"}
    units = tuple(f"{u}/s" for u in q_off.units), tuple(f"{u}/s^2" for u in q_off.units)  # as the kinematics' qd, qdd
    order = [w_off.names.index(n) for n in WRENCH_NAMES]
    wrench = np.column_stack([truth.at(n, t) for n in WRENCH_NAMES])
    channels = {
        Q: Channel(Q, q_off.schema, q_off.names, q_off.units, q_off.log_time_ns, q, attrs),
        QD: Channel(QD, q_off.schema, q_off.names, units[0], q_off.log_time_ns, qd, attrs),
        QDD: Channel(QDD, q_off.schema, q_off.names, units[1], q_off.log_time_ns, qdd, attrs),
        ELBOW_WRENCH: Channel(ELBOW_WRENCH, w_off.schema, tuple(w_off.names[j] for j in order),
                              tuple(w_off.units[j] for j in order), q_off.log_time_ns, wrench, attrs),
    }
    live = runner.evaluate(channels, meta, [rmr, strain], progress)
    if offline_strain.params == strain.params:
        by_offline = live[STRAIN]
    else:
        by_offline = runner.evaluate({Q: channels[Q], ACTIVATION: live[ACTIVATION]}, meta, [offline_strain],
                                     progress)[STRAIN]
    return live[ACTIVATION], live[STRAIN], by_offline


def _on_grid(grid_ns: np.ndarray, ch: Channel, names: Sequence[str] | None = None) -> np.ndarray:
    """``ch``'s values (the named columns, in that order) at the frames ``grid_ns``; NaN where
    it has no frame (skipped or dropped)."""
    cols = [ch.names.index(n) for n in names] if names is not None else list(range(len(ch.names)))
    out = np.full((len(grid_ns), len(cols)), np.nan)
    _, i_grid, i_ch = np.intersect1d(grid_ns, ch.log_time_ns, return_indices=True)
    out[i_grid] = ch.values[i_ch][:, cols]
    return out


def _peak_rc(strain: np.ndarray, names: Sequence[str]) -> np.ndarray:
    return strain[:, [list(names).index(n) for n in RC_ELEMENTS]].max(axis=1)


def _truth_errors(activation: np.ndarray, strain: np.ndarray, true_activation: np.ndarray, true_strain: np.ndarray,
                  frames: np.ndarray, rc: list[int]) -> dict:
    err = np.abs(activation[frames] - true_activation[frames])
    peak = np.abs(strain[frames].max(axis=1) - true_strain[frames].max(axis=1))
    return {"activation_mae": float(err.mean()), "activation_mae_rotator_cuff": float(err[:, rc].mean()),
            "strain_peak_error_pp": float(peak.mean()), "strain_peak_error_pp_max": float(peak.max()),
            "frames": int(frames.sum())}


def compare(rec: Recording, truth: Truth | None = None, stages: Sequence[Stage] | None = None, progress=None) -> dict:
    """Live against offline channels of one recording (both must be present), and each against
    ``truth`` when given. ``stages``: the offline stages the recording was processed with (the
    registry's by default): their ``rmr`` and ``strain`` stages, with live's parameters, make
    the truth's results, and their ``strain`` stage the truth's strain for the offline result.
    ``progress``: a runner progress factory for those truth stages."""
    needed = [Q, ACTIVATION, STRAIN]
    for topic in needed:
        if topic not in rec or _live(topic) not in rec:
            missing = topic if topic not in rec else _live(topic)
            raise PipelineError(f"{rec.path}: no channel {missing} (a finished live recording, processed with "
                                f"`pipeline run`, has both)")
    q_off, q_live = rec.read(Q), rec.read(_live(Q))
    a_off, a_live = rec.read(ACTIVATION), rec.read(_live(ACTIVATION))
    s_off, s_live = rec.read(STRAIN), rec.read(_live(STRAIN))
    # Everything on the offline frames: a live recording may have skipped (NaN) or dropped some.
    grid = q_off.log_time_ns
    names, s_names = a_live.names, s_live.names
    A_off, A_live = _on_grid(grid, a_off, names), _on_grid(grid, a_live)
    S_off, S_live = _on_grid(grid, s_off, s_names), _on_grid(grid, s_live)
    common = np.isin(grid, a_live.log_time_ns) & np.isin(grid, a_off.log_time_ns)
    if common.sum() < 10:
        raise PipelineError(f"{rec.path}: live and offline channels share {int(common.sum())} frames")
    both = np.isfinite(A_off).all(axis=1) & np.isfinite(A_live).all(axis=1)
    s_both = np.isfinite(S_off).all(axis=1) & np.isfinite(S_live).all(axis=1)
    rc = [names.index(n) for n in RC_ELEMENTS]
    dt = float(np.median(np.diff(q_off.time)))
    se = ["shoulder_elv"]
    lags = {
        "q": lag_s(_on_grid(grid, q_off, se)[:, 0], _on_grid(grid, q_live, se)[:, 0], dt),
        "activation": lag_s(A_off[:, rc].sum(axis=1), A_live[:, rc].sum(axis=1), dt),
        "strain": lag_s(_peak_rc(S_off, s_names), _peak_rc(S_live, s_names), dt),
    }
    err = np.abs(A_live[both] - A_off[both])
    s_err = np.abs(S_live[s_both] - S_off[s_both])
    report: dict[str, Any] = {
        "recording": str(rec.path),
        "frames": int(common.sum()),
        "frames_compared": int(both.sum()),
        "kinematics_filter": q_off.attrs.get("filter", ""),
        "activation_mae": float(err.mean()),
        "activation_mae_rotator_cuff": float(err[:, rc].mean()),
        "activation_mae_by_element": {n: float(err[:, i].mean()) for n, i in zip(RC_ELEMENTS, rc)},
        "activation_max_abs": float(err.max()),
        "strain_mae_pct": float(s_err.mean()),
        "strain_max_abs_pct": float(s_err.max()),
        "strain_mae_by_element_pct": {n: float(s_err[:, i].mean()) for i, n in enumerate(s_names)},
        "lag_ms": {k: v * 1000.0 for k, v in lags.items()},
        "group_delay_s_at_1hz": float(rec.metadata.get("live", {}).get("group_delay_s_at_1hz", "nan")),
    }
    if truth is None:
        return report

    from stages import registry

    by_name = {s.name: s for s in (stages if stages is not None else registry())}
    try:
        live_params = json.loads(rec.metadata.get("live", {}).get("params", ""))
    except json.JSONDecodeError:
        raise PipelineError(f"{rec.path}: metadata live.params is not the JSON a live run records") from None
    where = f"{rec.path}: metadata live.params"
    rmr = _with_params(by_name["rmr"], live_params.get("rmr"), where)
    strain = _with_params(by_name["strain"], live_params.get("strain"), where)
    a_true, s_true, s_true_offline = truth_results(rec, truth, by_name["strain"], rmr, strain, progress)
    A_true = _on_grid(grid, a_true, names)
    S_true, S_true_off = _on_grid(grid, s_true, RC_ELEMENTS), _on_grid(grid, s_true_offline, RC_ELEMENTS)
    rc_cols = [list(s_names).index(n) for n in RC_ELEMENTS]
    S_live_rc, S_off_rc = S_live[:, rc_cols], S_off[:, rc_cols]
    frames = (both & np.isfinite(A_true).all(axis=1) & np.isfinite(S_live_rc).all(axis=1)
              & np.isfinite(S_off_rc).all(axis=1) & np.isfinite(S_true).all(axis=1) & np.isfinite(S_true_off).all(axis=1))
    if not frames.any():
        raise PipelineError(f"{rec.path}: no frame solved by live, offline and on the truth ({truth.path})")
    report["truth_file"] = str(truth.path)
    report["truth"] = _truth_errors(A_live, S_live_rc, A_true, S_true, frames, rc)
    report["offline_truth"] = _truth_errors(A_off, S_off_rc, A_true, S_true_off, frames, rc)
    report["truth"]["strain_method"] = strain.params.method
    report["offline_truth"]["strain_method"] = by_name["strain"].params.method
    return report
