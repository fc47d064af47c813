"""Validation reports: the project's results against the published ones.

``ik``: the kinematics stage's unfiltered IK against the authors' IK (reference/ik), RMS per
coordinate over each trial. Bounds (issue 3): 0.6 deg for every rotational coordinate except
axial_rot, 1.5 deg for axial_rot (poorly observed by the markers).

With the arm hanging (the shrugging trials) shoulder_elv comes within a few degrees of zero,
where the first and third glenohumeral axes line up: only plane_elv + axial_rot is defined
there, and how a solver splits it is decided by round-off. OpenSim 4.6 (the stage and the IK
tool alike, bit for bit) then departs from the published split by up to 4 deg in each while
the sum agrees within 0.8 deg. For those trials the two are therefore judged by the RMS of
their sum against the axial_rot bound; their own RMS is still reported.

The same holds on the low frames of every trial: below shoulder_elv 20 deg (the reference's)
the IK is flat along plane_elv and axial_rot, and at its accuracy (1e-5) it stops where
round-off leaves it, so the split between the two depends on the BLAS kernels the CPU picks
(FLX02's plane_elv RMS over all frames is 0.50, 0.64 or 0.69 deg with OpenSim's Prescott,
Haswell/Zen or Sandybridge kernels; measured 2026-12-18 with ``OPENBLAS_CORETYPE``). So on
the frames below :data:`SINGULAR_ELEVATION_DEG` the two are judged by their sum, on the others
one by one; the RMS of each over all frames is still reported.

``matlab``: activations against the published MATLAB RMR, on the reference kinematics.
``emg``: the thesis' Table I, activations against the EMG envelopes (:mod:`pipeline.kernels.emg`).
``session``, ``estimators``, ``sessions_report``: robot sessions against the simulator's truth,
and across a folder. ``live``: a live recording against the offline pipeline on its raw data.

Each returns a report (a JSON-ready dict); the CLI (:mod:`pipeline.cli.validate`) renders it.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np

from pipeline import catalogue
from pipeline.runner import run as runner
from pipeline.recording import Recording
from pipeline.robot.session import session_labels

IK_BOUND_DEG = 0.6
IK_BOUNDS_DEG = {"axial_rot": 1.5}
HANGING_PAIR = ("plane_elv", "axial_rot")
SINGULAR_ELEVATION_DEG = 20.0  # below it (reference shoulder_elv) only plane_elv + axial_rot is judged
IK_BOUNDS_TEXT = ("0.6 deg RMS for every rotational coordinate, 1.5 deg for axial_rot; arm hanging (shrug), and "
                  "frames below shoulder_elv 20 deg: plane_elv + axial_rot (pe+ar) within 1.5 deg instead of each "
                  "(see pipeline/reports/validate.py)")
# The three glenohumeral angles the robot sessions are judged by.
GH_ANGLES = ("plane_elv", "shoulder_elv", "axial_rot")


def _phases(rec: Recording) -> tuple[float, float, float]:
    """A trial's movement phases (start, peak, end, s) from its metadata (numbers, checked
    when the recording opened; a recording without them is named, not a KeyError)."""
    from pipeline.errors import PipelineError
    from pipeline.recording import RECORDING_META

    keys = ("phase_start_s", "phase_peak_s", "phase_end_s")
    meta = rec.recording_metadata
    missing = [k for k in keys if k not in meta]
    if missing:
        raise PipelineError(f"{rec.path}: metadata {RECORDING_META}.{missing[0]} is missing (re-ingest the trial)")
    start, peak, end = (float(meta[k]) for k in keys)
    return start, peak, end

def ensure_recording(trial: str, folder: Path) -> Path:
    from pipeline.sources import seth2019

    path, _ = seth2019.ingest(trial, folder)  # "unchanged" when it exists from the same files
    return path


def ik_trials(given: Sequence[str] | None) -> list[str]:
    """The trials ``ik`` compares: those given (by any spelling the dataset knows), else all 18."""
    from pipeline.sources import seth2019

    return [seth2019.trial(t).name for t in given] if given else list(seth2019.TRIALS)


def matlab_trials(given: Sequence[str] | None) -> list[str]:
    """The trials ``matlab`` compares: those given, else every one with a MATLAB solution (the
    solutions exist for repetitions 1 and 2)."""
    from pipeline.sources import seth2019

    return [seth2019.trial(t).name for t in given] if given else [t for t in seth2019.TRIALS if t[-1] in "12"]


def ik(trials: Sequence[str], folder: Path, progress: Callable[[str], None] | None = None) -> dict:
    """Bring ``kinematics`` (default parameters: IK, zero phase) up to date on each trial and
    compare its unfiltered IK with the reference IK."""
    from stages import stage

    kinematics = stage("kinematics")
    report: dict = {"bounds_deg": {"default": IK_BOUND_DEG, **IK_BOUNDS_DEG}, "trials": {}}
    for trial in trials:
        path = ensure_recording(trial, folder)
        runner.run(path, [kinematics])
        rec = Recording.open(path)
        ours = rec.read(catalogue.Q_UNFILTERED.topic)
        ref = rec.read(catalogue.REFERENCE_IK.topic)
        n = min(len(ours), len(ref))
        diff = ours.values[:n] - ref.values[:n]
        rms = np.sqrt(np.mean(diff**2, axis=0))
        residuals = rec.read(catalogue.MARKER_RESIDUALS.topic)
        hanging = rec.recording_metadata.get("arm_hanging") == "true"
        rms_deg: dict[str, float] = {}
        rms_mm: dict[str, float] = {}
        failures: list[str] = []
        combined: dict[str, float] = {}
        elevated: dict[str, float] = {}
        # The frames where plane_elv and axial_rot are each defined (all of none, arm hanging).
        high = np.zeros(n, bool) if hanging else \
            np.rad2deg(ref.values[:n, ref.names.index("shoulder_elv")]) >= SINGULAR_ELEVATION_DEG
        pair_cols = [ours.names.index(c) for c in HANGING_PAIR]
        for name, unit, value in zip(ours.names, ours.units, rms):
            if unit == "rad":
                rms_deg[name] = round(float(np.rad2deg(value)), 4)
                bound = IK_BOUNDS_DEG.get(name, IK_BOUND_DEG)
                judged = rms_deg[name]
                if name in HANGING_PAIR:
                    col = diff[high, ours.names.index(name)]
                    judged = elevated[name] = round(float(np.rad2deg(np.sqrt(np.mean(col**2)))), 4) if len(col) else 0.0
                    if not len(col):  # arm hanging: the pair is judged by its sum alone
                        del elevated[name]
                if not judged <= bound:
                    failures.append(f"{name} {judged:.3f} > {bound} deg" +
                                    ("" if judged == rms_deg[name] else f" (frames at shoulder_elv >= {SINGULAR_ELEVATION_DEG:g} deg)"))
            else:
                rms_mm[name] = round(float(value * 1e3), 4)
        if (~high).any():
            pair = diff[~high][:, pair_cols].sum(axis=1)
            key = "+".join(HANGING_PAIR)
            combined[key] = round(float(np.rad2deg(np.sqrt(np.mean(pair**2)))), 4)
            if not combined[key] <= IK_BOUNDS_DEG["axial_rot"]:
                failures.append(f"{key} {combined[key]:.3f} > {IK_BOUNDS_DEG['axial_rot']} deg")
        report["trials"][trial] = {
            "frames": n,
            "rms_deg": rms_deg,
            "rms_mm": rms_mm,
            "arm_hanging": hanging,
            "rms_deg_combined": combined,  # of plane_elv + axial_rot, on the frames below SINGULAR_ELEVATION_DEG
            "rms_deg_elevated": elevated,  # of each, on the others
            "singular_frames": int((~high).sum()),
            "marker_rms_mm_mean": round(float(np.nanmean(residuals.column("rms")) * 1e3), 3),
            "pass": not failures,
            "failures": failures,
        }
        if progress:
            progress(trial)
    report["pass"] = all(t["pass"] for t in report["trials"].values())
    return report


# --- against the published MATLAB RMR ------------------------------------------------------

MATLAB_BOUNDS = {"mae": 1e-3, "worst_muscle_mae": 3e-3}


def matlab(trials: Sequence[str], folder: Path, gh: bool, progress: Callable[[str], None] | None = None) -> dict:
    """Our activations against reference/rmr_matlab, on the reference kinematics (so that both
    solve the same frames): per trial the mean absolute error over muscles and frames, the worst
    muscle's mean error and the largest single error."""
    from stages import stage

    setting = "with_gh" if gh else "without_gh"
    topic = catalogue.REFERENCE_RMR[setting].topic
    stages = [stage("kinematics").with_overrides({"source": "reference"}),
              stage("rmr").with_overrides({"gh_constraint": str(gh).lower()})]
    report: dict = {"gh_constraint": gh, "bounds": MATLAB_BOUNDS, "trials": {}}
    for trial in trials:
        path = ensure_recording(trial, folder)
        if topic not in Recording.open(path):
            continue
        runner.run(path, runner.order(stages))
        rec = Recording.open(path)
        ours = rec.read(catalogue.ACTIVATION.topic)
        ref = rec.read(topic)
        n = min(len(ours), len(ref))
        err = np.abs(ours.values[:n] - ref.values[:n, : len(ours.names)])
        per_muscle = np.nanmean(err, axis=0)
        worst = int(np.nanargmax(per_muscle))
        status = rec.read(catalogue.SOLVER.topic).column("status")
        row: dict[str, Any] = {
            "frames": n,
            "mae": float(np.nanmean(err)),
            "worst_muscle": ours.names[worst],
            "worst_muscle_mae": float(per_muscle[worst]),
            "max_abs_error": float(np.nanmax(err)),
            "unsolved_frames": int(np.sum(status != 0)),
        }
        row["pass"] = row["mae"] <= MATLAB_BOUNDS["mae"] and row["worst_muscle_mae"] <= MATLAB_BOUNDS["worst_muscle_mae"]
        report["trials"][trial] = row
        if progress:
            progress(trial)
    report["pass"] = bool(report["trials"]) and all(r["pass"] for r in report["trials"].values())
    return report


MATLAB_SETTINGS = {"on": (True,), "off": (False,), "both": (True, False)}


def matlab_settings(trials: Sequence[str], folder: Path, gh: str,
                    progress: Callable[[str], None] | None = None) -> dict:
    """:func:`matlab` for each GH setting of ``gh`` (``on``, ``off`` or ``both``): the report of
    each (``settings``: ``with_gh``, ``without_gh``) and whether every one passed."""
    reports = {}
    for on in MATLAB_SETTINGS[gh]:
        reports["with_gh" if on else "without_gh"] = matlab(trials, folder, on, progress=progress)
    return {"settings": reports, "pass": all(r["pass"] for r in reports.values())}


# --- against EMG (the thesis' Table I) -------------------------------------------------------

EMG_CELL_TOLERANCE = 0.02


def emg(folder: Path, figures: Path | None, source: str = "reference", as_published: bool = False,
        progress: Callable[[str], None] | None = None) -> dict:
    """Table I: per task and muscle, the MAE of our activations (GH constraint on) against the
    EMG envelopes, beside the published MATLAB (M) and Python (P) values. ``as_published``
    reads the header-less EMG file as the published analysis did (see :mod:`pipeline.kernels.emg`)."""
    from stages import stage

    from pipeline.kernels import emg as emg_protocol
    from pipeline.sources import seth2019

    stages = runner.order([stage("kinematics").with_overrides({"source": source}),
                           stage("rmr").with_overrides({"gh_constraint": "true"})])
    names = [row[0] for row in emg_protocol.TABLE_I]
    report: dict = {"kinematics": source, "as_published": as_published, "muscles": names,
                    "tolerance": EMG_CELL_TOLERANCE, "tasks": {}}
    outside = []
    for task in emg_protocol.TASKS:
        reps = []
        for trial in seth2019.TRIALS:
            if seth2019.Trial(trial).label != task:
                continue
            path = ensure_recording(trial, folder)
            runner.run(path, stages)
            rec = Recording.open(path)
            meta = rec.recording_metadata
            raw = rec.dataframe(catalogue.EMG_RAW.topic)
            if as_published and "no header" in meta.get("notes", ""):
                raw = emg_protocol.as_published(raw)
            reps.append({"activation": rec.dataframe(catalogue.ACTIVATION.topic), "emg": raw,
                         "phases": _phases(rec)})
            if progress:
                progress(trial)
        curves = emg_protocol.task_curves(reps)
        ours = emg_protocol.task_mae(curves)
        matlab_row = emg_protocol.PUBLISHED[(task, "M")]
        report["tasks"][task] = {
            "ours": {n: round(float(v), 4) for n, v in zip(names, ours)},
            "matlab": dict(zip(names, matlab_row)),
            "python": dict(zip(names, emg_protocol.PUBLISHED[(task, "P")])),
        }
        for n, v, m in zip(names, ours, matlab_row):
            if abs(v - m) > EMG_CELL_TOLERANCE:
                outside.append({"task": task, "muscle": n, "ours": round(float(v), 4), "matlab": m})
        if figures is not None:
            figures.mkdir(parents=True, exist_ok=True)
            emg_protocol.plot_task(curves, task, figures / f"emg_{task}.png")
    cells = len(emg_protocol.TASKS) * len(names)
    report["cells"] = cells
    report["within_tolerance"] = cells - len(outside)
    report["outside_tolerance"] = outside
    report["pass"] = not outside
    return report


def session(recording: Path, truth: Path) -> dict:
    """A processed robot recording against the simulator's ground truth: glenohumeral angles
    (unfiltered and filtered kinematics) and the elbow-frame wrench on the arm."""
    from pipeline.errors import PipelineError
    from pipeline.live.compare import load_truth

    rec = Recording.open(recording)
    rec.verify()  # figures of a damaged file are not reported, whichever channel the damage is in
    topics = (catalogue.Q_UNFILTERED.topic, catalogue.Q.topic, catalogue.ELBOW_WRENCH.topic)
    for topic in topics:
        if topic not in rec:
            raise PipelineError(f"{rec.path}: no channel {topic} (run `pipeline run` on it first)")
    t = load_truth(Path(truth), rec)  # read and checked: a damaged table is one line naming it
    truth = t.path
    q_raw, q, w = (rec.read(topic) for topic in topics)
    angles = GH_ANGLES
    ref = np.column_stack([t.at(a, q.time) for a in angles])
    err_raw = np.abs(np.degrees(np.column_stack([q_raw.column(a) for a in angles])) - ref)
    err_f = np.abs(np.degrees(np.column_stack([q.column(a) for a in angles])) - ref)
    wref = np.column_stack([t.at(c, w.time) for c in catalogue.ELBOW_WRENCH_NAMES])
    werr = np.abs(w.values - wref)
    return {
        "recording": str(rec.path), "truth": str(truth), "frames": len(q),
        "angle_error_deg_max": round(float(err_raw.max()), 6),
        "angle_error_deg": {a: round(float(err_raw[:, k].max()), 6) for k, a in enumerate(angles)},
        "filtered_angle_error_deg_max": round(float(err_f.max()), 6),
        "force_error_N_max": round(float(werr[:, :2].max()), 6),
        "force_error_N_rms": round(float(np.sqrt(np.mean(werr[:, :2] ** 2))), 6),
        "torque_error_Nm_max": round(float(werr[:, 2].max()), 6),
        "peak_force_N": round(float(np.hypot(wref[:, 0], wref[:, 1]).max()), 4),
    }


def session_start(rec: Recording) -> dict[str, Any] | None:
    """When the session began (its epoch: UTC, ISO 8601, Unix ns, and the clock it is on), or
    None for a recording that kept no clock (:mod:`pipeline.recording.clock`)."""
    clock = rec.clock
    return {"utc": clock.utc(), "epoch_ns": clock.epoch_ns, "clock": clock.name} if clock.known else None


def sessions_report(folder: Path) -> list[dict]:
    """Per processed robot session in ``folder``: when it began (:func:`session_start`),
    exercise, stiffness and robot (:func:`session_labels`), peak rotator-cuff strain (and its
    element) and peak interaction force on the arm (elbow frame, N)."""
    rows = []
    for path in sorted(Path(folder).glob("*.mcap")):
        rec = Recording.open(path)
        meta = rec.recording_metadata
        if meta.get("dataset") != "robot" or catalogue.TENDON_STRAIN.topic not in rec \
                or catalogue.ELBOW_WRENCH.topic not in rec:
            continue
        rec.verify()  # a row of a damaged file is not reported, whichever channel the damage is in
        strain = rec.read(catalogue.TENDON_STRAIN.topic)
        w = rec.read(catalogue.ELBOW_WRENCH.topic)
        peak = np.nanmax(np.where(np.isfinite(strain.values), strain.values, -np.inf), axis=0)
        if not np.isfinite(peak).any():
            continue  # no solved frame: nothing to report
        rows.append({"recording": path.name, "start": session_start(rec), **session_labels(meta),
                     "force_source": w.attrs.get("source", ""),
                     "peak_strain_pct": round(float(np.nanmax(peak)), 3), "peak_strain_element": strain.names[int(np.nanargmax(peak))],
                     "peak_force_N": round(float(np.hypot(w.column("force_y"), w.column("force_z")).max()), 3)})
    order = {"abduction": 0, "adduction": 1, "flexion": 2, "extension": 3}
    return sorted(rows, key=lambda r: (order.get(r["exercise"], 9), r["stiffness_N_per_m"] or 0, r["recording"]))


ESTIMATORS = ("zero_phase", "causal", "kalman")


def estimators(recording: Path, truth: Path, progress: Callable[[str], None] | None = None) -> dict:
    """Each estimator of the kinematics and forces stages (``method``: zero_phase, the offline
    reference; causal, the Butterworth forward only; kalman, the low-delay estimator) on one
    robot recording's raw channels, against the simulator's truth: its group delay at 1 Hz, its
    lag behind the zero-phase result (:func:`pipeline.live.compare.lag_s`: shoulder_elv, and the
    elbow force's magnitude), and its errors (angles, speeds and accelerations of the three
    glenohumeral angles against the truth's, differentiated by central differences; the elbow
    force). Computed in memory with the stages' own code (:func:`runner.evaluate`)."""
    from pipeline.errors import PipelineError
    from pipeline.live.compare import lag_s, load_truth
    from stages import stage

    joints = catalogue.JOINT_POSITION.topic
    rec = Recording.open(recording)
    rec.verify()
    if joints not in rec:
        raise PipelineError(f"{rec.path}: no channel {joints} (not a robot recording)")
    t = load_truth(truth, rec)
    raw = {topic: rec.read(topic) for topic in (joints, catalogue.EXTERNAL_TORQUE.topic, catalogue.WRENCH.topic)
           if topic in rec}
    angles = GH_ANGLES
    results: dict[str, dict] = {}
    reference = None
    for method in ESTIMATORS:
        if progress:
            progress(method)
        stages = [stage(name).with_overrides({"method": method}) for name in ("kinematics", "forces")]
        out = runner.evaluate(raw, rec.recording_metadata, stages)
        q, qd, qdd, w = (out[spec.topic] for spec in (catalogue.Q, catalogue.QD, catalogue.QDD, catalogue.ELBOW_WRENCH))
        time = q.time
        true_q = np.radians(np.column_stack([t.at(a, time) for a in angles]))
        true_qd = np.gradient(true_q, time, axis=0)
        true_qdd = np.gradient(true_qd, time, axis=0)
        cols = [q.names.index(a) for a in angles]
        true_w = np.column_stack([t.at(c, w.time) for c in ("force_y", "force_z")])
        force = np.column_stack([w.column("force_y"), w.column("force_z")])
        magnitude = np.hypot(force[:, 0], force[:, 1])
        if reference is None:
            reference = (q.column("shoulder_elv"), magnitude)
        dt = float(np.median(np.diff(time)))
        results[method] = {
            "group_delay_ms_at_1hz": round(float(q.attrs["group_delay_s_at_1hz"]) * 1e3, 2),
            "design": q.attrs.get("design", ""),
            "lag_ms_q": round(lag_s(reference[0], q.column("shoulder_elv"), dt) * 1e3, 2),
            "lag_ms_force": round(lag_s(reference[1], magnitude, dt) * 1e3, 2),
            "angle_error_deg_mean": float(np.degrees(np.abs(q.values[:, cols] - true_q)).mean()),
            "angle_error_deg_max": float(np.degrees(np.abs(q.values[:, cols] - true_q)).max()),
            "speed_error_deg_s_rms": float(np.degrees(np.sqrt(np.mean((qd.values[:, cols] - true_qd) ** 2)))),
            "acceleration_error_deg_s2_rms": float(np.degrees(np.sqrt(np.mean((qdd.values[:, cols] - true_qdd) ** 2)))),
            "force_error_N_rms": float(np.sqrt(np.mean((force - true_w) ** 2))),
            "force_filter": w.attrs.get("filter", ""),
        }
    return {"recording": str(rec.path), "truth": str(t.path), "frames": len(raw[joints]),
            "estimators": results}



def live(recording: Path, truth: Path | None, settings: Sequence[str],
         progress: Callable[[str], Callable[[int, int], None]] | None = None) -> dict:
    """A finished live recording against the offline pipeline on its raw data: the offline
    stages (the registry's, with ``settings``: ``STAGE.PARAM=VALUE``) brought up to date on it,
    then :func:`pipeline.live.compare.compare`, against the simulator's ``truth`` too when
    given. ``progress``: a runner progress factory (stage name -> callback)."""
    from stages import registry

    from pipeline.errors import PipelineError
    from pipeline.live import journal
    from pipeline.live.compare import compare, load_truth

    rec = Recording.open(recording)
    if journal.is_journal(rec):
        raise PipelineError(f"{recording}: an unfinished live recording; run `pipeline recover {recording}` first")
    truth_data = load_truth(truth, rec) if truth else None  # a bad file fails before any stage runs
    stages = runner.apply_overrides(registry(), settings)
    runner.run(recording, stages, progress=progress)
    on_truth = None if progress is None else (lambda stage_name: progress(f"{stage_name} on the truth"))
    return compare(Recording.open(recording), truth_data, stages, progress=on_truth)
