"""Ingest of the Seth 2019 shoulder dataset: one recording per trial.

Raw channels of a trial recording:

=============================== ======================================= =========== ========
topic                           schema                                  unit        rate
=============================== ======================================= =========== ========
``/markers``                    pipeline.MarkerPositions                m           100 Hz
``/emg/raw``                    pipeline.EMG                            raw         1000 Hz
``/reference/ik``               pipeline.GeneralizedCoordinates         rad, m      100 Hz
``/reference/rmr/with_gh``      pipeline.ActuatorControls               --          100 Hz
``/reference/rmr/without_gh``   pipeline.ActuatorControls               --          100 Hz
=============================== ======================================= =========== ========

``/reference/ik`` is the authors' IK solution (so later stages can run on exactly the published
kinematics); ``/reference/rmr/*`` are the published MATLAB RMR solutions (repetitions 1 and 2
only). The ``recording`` metadata record says what the trial is: task, load, repetition, the
model file and its sha256, the movement's phase times (start, peak, end, in s of the trial), and
when it was captured (its epoch: the EMG export's timestamp, :data:`EXPORT_STAMP`).
"""

from __future__ import annotations

import datetime
import hashlib
import inspect
import json
import os
import re
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline import catalogue
from pipeline.models import data, model
from pipeline.store.channel import Channel
from pipeline.errors import PipelineError
from pipeline.recording import Provenance, Recording, create
from pipeline.recording.clock import CLOCK_KEY, EPOCH_KEY
from pipeline.inputs import regular_file
from pipeline.sources.formats import read_exp, read_ik_marker_weights, read_mat, read_mot, read_trc
from pipeline.sources.text_table import MAX_RATE_HZ, MAX_TIME_S

SOURCE = "ingest.seth2019"
VERSION = "1"

# Order of the rows of timings_matrix and of the tOpt*.mat timing vectors.
TRIALS = (
    "ABD01", "ABD02", "ABD03", "ABD21", "ABD22", "ABD23",
    "FLX01", "FLX02", "FLX03", "FLX21", "FLX22", "FLX23",
    "SHRUG01", "SHRUG02", "SHRUG03", "SHRUG21", "SHRUG22", "SHRUG23",
)
MOVEMENTS = {"ABD": "abduction", "FLX": "forward flexion", "SHRUG": "shrugging"}
EMG_COLUMNS = ["AD", "MD", "PD", "TS", "TM", "TI", "Infra", "SA", "LatD", "PM_Sternal", "PM_Clav",
               "TMajor", "Bic", "Tric"]
EMG_RATE_HZ = 1000.0
LICENCE = "CC BY 4.0"
ATTRIBUTION = (
    "Seth A, Dong M, Matias R, Delp S. Frontiers in Neurorobotics 13:90, 2019 (model and data); "
    "Belli I et al. PLOS ONE 18(11):e0295003, 2023 (RMR model variant, IK and MATLAB RMR results)")

# When a trial happened: the EMG system stamps each export with the date and time of its capture
# ("AABD01  13-1-2010  18:28:50:515", day-month-year, milliseconds after the last colon), on the
# lab's clock, which the set does not place in a time zone: read as UTC, and said so. The 17
# stamped trials were all captured on 13 January 2010, 18:28 to 18:53, in the order of TRIALS.
# The stamp is taken as the trial's time 0 (the export's capture period is the trial's marker
# time, ABD01's 10.91 s both; whether it stamps the capture's start or its end the set does not
# say, so it may be that much late).
EXPORT_STAMP = re.compile(r"(\d{1,2})-(\d{1,2})-(\d{4})\t(\d{1,2}):(\d{2}):(\d{2}):(\d{3})\Z")
DATASET_CLOCK = "dataset date: the EMG export's timestamp, on the lab's clock, read as UTC for want of a time zone"
# shrug01.exp was exported without its header, so without its stamp. Its epoch is stated: the
# date every other trial gives, 2010-01-13, at 00:00 UTC, so that the day is the session's and
# the hour plainly not a measurement (its capture lies between FLX23's, 18:38, and SHRUG02's).
STATED_EPOCH_NS = 1_263_340_800 * 1_000_000_000  # 2010-01-13T00:00:00Z
STATED_CLOCK = "stated epoch: the session's date at 00:00 UTC, for want of the EMG export's timestamp"

TOPIC_MARKERS = catalogue.MARKERS.topic
TOPIC_EMG = catalogue.EMG_RAW.topic
TOPIC_REFERENCE_IK = catalogue.REFERENCE_IK.topic
TOPIC_REFERENCE_RMR = {setting: spec.topic for setting, spec in catalogue.REFERENCE_RMR.items()}


@dataclass(frozen=True)
class Trial:
    name: str  # e.g. "ABD21"

    @property
    def task(self) -> str:
        return self.name.rstrip("0123456789")

    @property
    def load_kg(self) -> float:
        return 2.0 if self.name[len(self.task)] == "2" else 0.0

    @property
    def repetition(self) -> int:
        return int(self.name[-1])

    @property
    def label(self) -> str:
        """The task name of the validation protocol, e.g. ``ABD_2kg``."""
        return f"{self.task}_{self.load_kg:.0f}kg"

    @property
    def model_file(self) -> str:
        return model.MODEL_2KG if self.load_kg else model.MODEL_NO_LOAD

    def files(self) -> dict[str, str]:
        """Dataset files (relative paths) that make up the trial; the MATLAB ones are optional."""
        files = {
            "markers": f"markers/{self.name}.trc",
            "emg": f"emg/{self.name.lower()}.exp",
            "ik": f"reference/ik/{self.name}.mot",
            "timings": "reference/timings_matrix_experiments.mat",
            "ik_setup": "markers/IKSetup_2019.xml",
            "model": self.model_file,
        }
        for setting in TOPIC_REFERENCE_RMR:
            files[f"rmr_{setting}"] = f"reference/rmr_matlab/{setting}/muscle_activations_Seth2019_experiment_{self.name}.mat"
        return files


def trial(name: str) -> Trial:
    key = name.strip().upper()
    if key not in TRIALS:
        raise PipelineError(f"option --trial: unknown trial {name!r} (trials: {', '.join(TRIALS)})")
    return Trial(key)


def code_version() -> str:
    source = inspect.getsource(sys.modules[__name__]) + inspect.getsource(sys.modules[read_trc.__module__])
    return f"{VERSION}+{hashlib.sha256(source.encode()).hexdigest()[:16]}"


def _ns(time_s: np.ndarray, path: Path) -> np.ndarray:
    """Times in whole nanoseconds, as recordings keep them. The readers bound the times, so this
    cannot overflow; times closer than a nanosecond would merge, and that is the file's error."""
    ns = np.round(np.asarray(time_s, dtype=float) * 1e9).astype(np.int64)
    merged = np.diff(ns) <= 0
    if merged.any():
        i = int(np.argmax(merged)) + 1
        raise PipelineError(f"{path}: times {float(time_s[i - 1])!r} s and {float(time_s[i])!r} s (data rows {i} and {i + 1}) "
                            "are less than 1 ns apart; recordings keep whole nanoseconds")
    return ns


def _clock(timestamp: str, path: Path, line: int) -> dict[str, str]:
    """The recording's epoch from the EMG export's stamp (see :data:`EXPORT_STAMP`), or the
    stated one when the export has none."""
    if not timestamp:
        return {EPOCH_KEY: str(STATED_EPOCH_NS), CLOCK_KEY: STATED_CLOCK}
    m = EXPORT_STAMP.match(timestamp)
    try:
        if m is None:
            raise ValueError
        day, month, year, hour, minute, second, ms = (int(g) for g in m.groups())
        when = datetime.datetime(year, month, day, hour, minute, second, tzinfo=datetime.timezone.utc)
    except ValueError:
        raise PipelineError(f"{path}:{line}: header Source file name and timestamp {timestamp[:60]!r} is not a date "
                            "and time (D-M-YYYY, then HH:MM:SS:mmm)") from None
    seconds = int((when - datetime.datetime(1970, 1, 1, tzinfo=datetime.timezone.utc)).total_seconds())
    return {EPOCH_KEY: str(seconds * 1_000_000_000 + ms * 1_000_000), CLOCK_KEY: DATASET_CLOCK}


def _digest(path: Path, t: Trial) -> str:
    regular_file(path, f"file not found (needed for trial {t.name})")  # before opening: a pipe would block
    return model.sha256_file(path)


def _present(t: Trial, root: Path) -> dict[str, str]:
    """The trial's files that ingest reads: all but the optional MATLAB ones that are absent. A
    path that exists but is no regular file (a folder, a pipe) counts as present, so that it is
    an error rather than a reference silently left out."""
    return {k: v for k, v in t.files().items() if not k.startswith("rmr_") or os.path.lexists(root / v)}


def build(t: Trial, root: Path) -> tuple[list[Channel], dict[str, dict[str, str]], Provenance]:
    """Read a trial's files and make its channels, metadata and ingest provenance (no writing)."""
    files = t.files()
    present = _present(t, root)
    digests = {}
    for key, rel in present.items():
        digests[rel] = _digest(root / rel, t)

    notes: list[str] = []
    markers = read_trc(root / files["markers"])
    notes += markers.notes
    emg = read_exp(root / files["emg"], EMG_COLUMNS, EMG_RATE_HZ)
    notes += emg.notes
    _dataset_channels(emg.names, f"{root / files['emg']}:{emg.header_line}")
    ik = read_mot(root / files["ik"])
    marker_weights = read_ik_marker_weights(root / files["ik_setup"])
    missing_weight = [m for m in markers.names if m not in marker_weights]
    if missing_weight:
        raise PipelineError(f"{root / files['ik_setup']}: no marker task for marker {missing_weight[0]} of {files['markers']}")
    info = model.info(root / files["model"])

    channels = [
        Channel(TOPIC_MARKERS, "pipeline.MarkerPositions", tuple(markers.names), "m", _ns(markers.time, root / files["markers"]),
                markers.positions, {"sample_rate_hz": f"{markers.rate_hz:g}", "source": files["markers"],
                                    "description": "skin-marker trajectories, lab frame"}),
        Channel(TOPIC_EMG, "pipeline.EMG", tuple(emg.names), "raw", _ns(emg.time, root / files["emg"]), emg.samples,
                {"sample_rate_hz": f"{emg.rate_hz:g}", "source": files["emg"],
                 "description": "surface EMG as recorded (divide by MVC to normalise)"}),
        _reference_ik(t, ik, info, root / files["ik"], files["ik"]),
    ]
    for setting, topic in TOPIC_REFERENCE_RMR.items():
        rel = files[f"rmr_{setting}"]
        if rel in digests:
            channels.append(_reference_rmr(root / rel, rel, topic, info, setting))

    start, end, peak = _phase_times(t, root / files["timings"], markers.time, root / files["markers"])

    meta = {
        "dataset": "seth2019",
        "trial": t.name,
        "task": t.task,
        "task_label": t.label,
        "movement": MOVEMENTS[t.task],
        "load_kg": f"{t.load_kg:g}",
        "repetition": str(t.repetition),
        "model_file": t.model_file,
        "model_sha256": digests[t.model_file],
        "phase_start_s": repr(float(start)),
        "phase_peak_s": repr(float(peak)),
        "phase_end_s": repr(float(end)),
        # The published IK's marker weights (IKSetup_2019.xml), for the kinematics stage.
        "ik_marker_weights": json.dumps(marker_weights),
        # With the arm hanging (shrugging) the plane of elevation and axial rotation are ill
        # defined; the RMR stage treats them as the published method did.
        "arm_hanging": "true" if t.task == "SHRUG" else "false",
        "ill_defined_coordinates": json.dumps(["plane_elv", "axial_rot"] if t.task == "SHRUG" else []),
        "marker_rate_hz": f"{markers.rate_hz:g}",
        "emg_rate_hz": f"{emg.rate_hz:g}",
        "notes": "; ".join(notes),
        "licence": LICENCE,
        "attribution": ATTRIBUTION,
        **_clock(emg.timestamp, root / files["emg"], emg.timestamp_line),
    }
    prov = Provenance(stage=SOURCE, code_version=code_version(), params={"trial": t.name},
                      params_digest=hashlib.sha256(t.name.encode()).hexdigest()[:16],
                      inputs=dict(sorted(digests.items())), outputs={})
    return channels, {"recording": meta}, prov


def _dataset_channels(names: list[str], path: str) -> None:
    """Every export of the set has the same 14 channels (Table I maps them to muscles by name):
    a channel renamed or missing would leave its muscle out of the validation without a word."""
    unknown = [n for n in names if n not in EMG_COLUMNS]
    missing = [c for c in EMG_COLUMNS if c not in names]
    if unknown or missing:
        what = f"channel {unknown[0]!r} is not one of the set's" if unknown else f"channel {missing[0]!r} is missing of the set's"
        raise PipelineError(f"{path}: {what} {len(EMG_COLUMNS)} EMG channels ({', '.join(EMG_COLUMNS)})")


def _phase_times(t: Trial, path: Path, marker_time: np.ndarray, markers_path: Path) -> tuple[float, float, float]:
    """The trial's (start, end, peak) from the timings matrix: finite, start < peak < end, and
    within the trial's marker time (the stages cut the trial's frames at them)."""
    timings = read_mat(path, "timings_matrix")
    if timings.shape != (len(TRIALS), 3):
        raise PipelineError(f"{path}: timings_matrix is {timings.shape}, expected ({len(TRIALS)}, 3)")
    start, end, peak = (float(v) for v in timings[TRIALS.index(t.name)])
    row = f"{path}: timings_matrix row {TRIALS.index(t.name) + 1} (trial {t.name})"
    if not all(np.isfinite([start, end, peak])):
        raise PipelineError(f"{row}: phase times {start!r}, {end!r}, {peak!r} are not all finite numbers")
    if not (start < peak < end):
        raise PipelineError(f"{row}: phase times are not start < peak < end")
    if start < marker_time[0] or end > marker_time[-1]:
        raise PipelineError(f"{row}: phase times {start:g} to {end:g} s lie outside the trial's marker time "
                            f"{marker_time[0]:g} to {marker_time[-1]:g} s ({markers_path})")
    return start, end, peak


def _reference_ik(t: Trial, ik, info: model.ModelInfo, path: Path, rel: str) -> Channel:
    missing = [c for c in info.coordinates if c not in ik.columns]
    if missing:
        raise PipelineError(f"{path}: no column for model coordinate {missing[0]}")
    if len(ik.time) < 2:
        raise PipelineError(f"{path}: one row; a reference motion needs two or more for its rate")
    values = ik.values[:, [ik.columns.index(c) for c in info.coordinates]].copy()
    if ik.in_degrees:
        rot = np.asarray(info.rotational)
        values[:, rot] = np.deg2rad(values[:, rot])
    return Channel(TOPIC_REFERENCE_IK, "pipeline.GeneralizedCoordinates", info.coordinates,
                   info.coordinate_units(), _ns(ik.time, path), values,
                   {"sample_rate_hz": f"{1.0 / np.median(np.diff(ik.time)):g}", "source": rel,
                    "description": "published inverse-kinematics solution (Belli et al. 2023)"})


def _reference_rmr(path: Path, rel: str, topic: str, info: model.ModelInfo, setting: str) -> Channel:
    xsol = read_mat(path, "xsol")
    freq_values = read_mat(path, "frequency_solution")
    if freq_values.size != 1:
        raise PipelineError(f"{path}: frequency_solution has {freq_values.size} values, expected one")
    freq = float(freq_values.ravel()[0])
    if not 0 < freq <= MAX_RATE_HZ:  # also refuses NaN
        raise PipelineError(f"{path}: frequency_solution {freq!r} is not a rate in (0, {MAX_RATE_HZ:g}] Hz")
    n_act = len(info.actuators)
    # xsol has the model's actuators (muscles, then reserves) and one extra column: the mean of
    # the three serratus anterior elements, which is derived and left out.
    if xsol.ndim != 2 or xsol.shape[1] != n_act + 1 or not len(xsol):
        raise PipelineError(f"{path}: xsol has shape {xsol.shape}, expected (frames, {n_act + 1})")
    if (len(xsol) - 1) / freq > MAX_TIME_S:
        raise PipelineError(f"{path}: {len(xsol)} frames at frequency_solution {freq:g} Hz last beyond {MAX_TIME_S:g} s")
    bad = ~np.isfinite(xsol)
    if bad.any():
        frame, column = np.argwhere(bad)[0]
        raise PipelineError(f"{path}: xsol frame {frame + 1} column {column + 1} is {float(xsol[frame, column])!r}, "
                            "not a finite number")
    n_mus = len(info.muscles)
    units = ("activation",) * n_mus + ("control",) * (n_act - n_mus)
    return Channel(topic, "pipeline.ActuatorControls", info.actuators, units, _ns(np.arange(len(xsol)) / freq, path),
                   xsol[:, :n_act], {"sample_rate_hz": f"{freq:g}", "source": rel,
                                     "description": f"published MATLAB RMR solution, {setting.replace('_', ' ')}"})


def ingest(name: str, out_dir: Path, *, overwrite: bool = False) -> tuple[Path, str]:
    """Ingest one trial into ``out_dir/<TRIAL>.mcap``; returns the path and what happened.

    An existing recording made from the same files by the same ingest code is left alone
    ("unchanged"); one made from different files is an error unless ``overwrite``.
    """
    t = trial(name)
    root = data.root()
    out = Path(out_dir) / f"{t.name}.mcap"
    if out.exists() and not overwrite:
        with Recording.open(out) as rec:
            try:
                rec.verify()  # a damaged recording is never reported unchanged
            except PipelineError as exc:
                raise PipelineError(f"{exc}; pass --overwrite to ingest it again") from None
            existing = rec.provenance(SOURCE)
        files = set(_present(t, root).values())
        if existing and existing.code_version == code_version() and set(existing.inputs) == files and all(
                _digest(root / rel, t) == d for rel, d in existing.inputs.items()):
            return out, "unchanged"
        raise PipelineError(
            f"{out}: exists and was ingested from other files or by another ingest version; "
            "pass --overwrite to replace it (its derived channels are dropped)")
    channels, meta, prov = build(t, root)
    create(out, channels, meta, prov, overwrite=overwrite)
    return out, "written"
