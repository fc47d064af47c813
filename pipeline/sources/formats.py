"""Readers for the text and MATLAB files of motion-capture datasets.

Each reader returns plain numpy arrays and raises :class:`PipelineError` with the file, the line
and what is wrong on anything it cannot read unambiguously: a missing file or one that is not a
regular file (a folder, a named pipe: refused before opening, so a pipe cannot block), an empty,
binary, UTF-16 or otherwise non-UTF-8 file, a truncated file, a wrong column count, a header
value or a field that is not a number, a value that is not finite (inf, and NaN except where a
reader says it is a gap), a time that does not increase, a rate that is not positive, and a
value beyond the physical bound the reader names. Oddities that the published data really has
and that do not make the data ambiguous (a header frame count a few rows off the rows) are
returned as notes. A header key given twice, frame numbers that are not whole or do not
increase, and header values the rows contradict (a rate unlike the times' step, a frame or
sample count far from the rows) are refused: which of the two is right cannot be known.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pipeline.errors import PipelineError, unreadable
from pipeline.inputs import open_regular
from pipeline.numbers import NotANumber, parse_float
from pipeline.sources import text_table as tt
from pipeline.sources.text_table import MAX_TIME_S

# --- TRC ---------------------------------------------------------------------------------


@dataclass
class MarkerTrajectories:
    names: list[str]
    time: np.ndarray  # s, (n,)
    positions: np.ndarray  # m, (n, markers, 3), NaN for gaps
    rate_hz: float
    notes: list[str] = field(default_factory=list)


_UNIT_SCALE = {"mm": 1e-3, "cm": 1e-2, "m": 1.0}
# Optical capture volumes are a few metres across (the largest halls some tens of metres) and
# this dataset's markers lie within 0.4 m of its origin, so a coordinate beyond 100 m is no
# motion-capture coordinate but a damaged value; one such value makes inverse kinematics fail
# slowly on every frame after it, so the reader refuses it.
MAX_COORDINATE_M = 100.0
# Optical capture runs at tens to thousands of frames a second; below one a second it does not
# follow a movement, so such a DataRate is a damaged header, not a capture rate.
MIN_MARKER_RATE_HZ = 1.0
# How far the header's NumFrames may be from the rows: the published set's worst is 18 rows of
# 444 (SHRUG02; a note). Beyond 10 % (20 rows for a short trial), the header or the rows are
# damaged (rows lost, a count overwritten) and the file is refused.
FRAME_COUNT_SLACK = 0.1
# The times' step and the header's DataRate agree within this share (exporters round the times).
RATE_AGREEMENT = 0.01


def read_trc(path: str | Path) -> MarkerTrajectories:
    """Read a TRC marker file (tab-separated, ``PathFileType 4``) into metres.

    The header's ``DataRate`` must be a finite rate of at least :data:`MIN_MARKER_RATE_HZ` that
    the times step by, ``NumMarkers`` a whole number (at least 1) that matches the marker names,
    ``NumFrames`` a whole number within :data:`FRAME_COUNT_SLACK` of the rows (a smaller
    disagreement is a note: the published data has some); each key once. ``Frame#`` must be
    whole increasing numbers, ``Time`` from 0 to :data:`MAX_TIME_S` and increasing. A marker field that is blank or an explicit ``nan``
    (OpenSim's TRC writer writes NaN for a missing marker) is a gap, and a marker with any
    coordinate missing is missing as a whole; ``inf`` is never accepted, a coordinate beyond
    :data:`MAX_COORDINATE_M` after unit scaling is refused, and so is a file in which no marker
    has a value in any frame.
    """
    path = Path(path)
    lines = tt.read_lines(path)
    if len(lines) < 5 or not lines[0].startswith("PathFileType"):
        raise PipelineError(f"{path}: not a TRC file (no 'PathFileType' header)")
    keys = [k.strip() for k in lines[1].split("\t")]
    vals = [v.strip() for v in lines[2].split("\t")]
    tt.unique_keys(path, [(k, 2) for k in keys if k], "header key")
    header = {k: v for k, v in zip(keys, vals) if k}
    for key in ("DataRate", "NumFrames", "NumMarkers", "Units"):
        if key not in header:
            raise PipelineError(f"{path}:2: TRC header lacks {key}")
    rate = tt.header_rate(header["DataRate"], "DataRate", path, 3)
    if rate < MIN_MARKER_RATE_HZ:
        raise PipelineError(f"{path}:3: header DataRate {header['DataRate']!r} is below {MIN_MARKER_RATE_HZ:g} Hz: "
                            "not a motion-capture rate")
    n_frames = tt.header_count(header["NumFrames"], "NumFrames", path, 3)
    n_markers = tt.header_count(header["NumMarkers"], "NumMarkers", path, 3, minimum=1)
    unit = header["Units"]
    if unit not in _UNIT_SCALE:
        raise PipelineError(f"{path}:3: unknown marker unit {unit!r} (expected mm, cm or m)")
    name_fields = lines[3].split("\t")
    if len(name_fields) < 2 or name_fields[0].strip() != "Frame#":
        raise PipelineError(f"{path}:4: expected the 'Frame#' column header")
    names = [n.strip() for n in name_fields[2:] if n.strip()]
    if len(names) != n_markers:
        raise PipelineError(f"{path}:4: header says {n_markers} markers, column header names {len(names)}")
    tt.unique_keys(path, [(n, 4) for n in names], "marker name")
    expected = 2 + 3 * n_markers
    columns = ["Frame#", "Time"] + [f"marker {n} {axis}, {unit}" for n in names for axis in "XYZ"]
    table = tt.table(path, lines, 5, columns, lambda line: tt.fields(line, expected),
                   f" (Frame#, Time, 3 x {n_markers} markers)", [j >= 2 for j in range(expected)])
    data = table.data
    tt.check_finite(table, path, columns, nan_ok=np.arange(expected) >= 2)
    tt.check_frames(table, path, "Frame#")
    time = data[:, 1]
    tt.check_time(time, table, path, 1)
    _check_rate(time, rate, table, path, header["DataRate"])
    scaled = data[:, 2:] * _UNIT_SCALE[unit]
    tt.check_bound(table, path, columns, 2, scaled, MAX_COORDINATE_M,
                 f"beyond {MAX_COORDINATE_M:g} m: not a motion-capture coordinate")
    positions = scaled.reshape(len(data), n_markers, 3)
    # A marker is missing as a whole; a partial triple is as missing as an empty one.
    positions[np.isnan(positions).any(axis=2)] = math.nan
    if np.isnan(positions).all():
        # Gaps are a marker's, for a while; a file of gaps only is no capture (every value lost or
        # blanked), and would ingest as a trial of which IK can solve no frame.
        raise PipelineError(f"{path}: no marker has a value in any of its {len(data)} frames (every marker is a "
                            "gap, blank or nan, throughout)")
    notes = []
    if abs(len(data) - n_frames) > max(20, FRAME_COUNT_SLACK * len(data)):
        raise PipelineError(f"{path}:3: header NumFrames={n_frames} but the file has {len(data)} rows "
                            f"(more than {FRAME_COUNT_SLACK:.0%} apart: rows lost, or a damaged header)")
    if len(data) != n_frames:
        notes.append(f"{path.name}: header NumFrames={n_frames} but the file has {len(data)} rows; the rows are used")
    return MarkerTrajectories(names, time, positions, rate, notes)


def _check_rate(time: np.ndarray, rate: float, table: tt.Table, path: Path, text: str) -> None:
    """The header's rate is the times' (their median step): else one of them is damaged, and
    the recording would say a rate its stamps do not have."""
    if len(time) < 2:
        return
    step = float(np.median(np.diff(time)))
    if abs(step * rate - 1) > RATE_AGREEMENT:
        raise PipelineError(f"{path}:3: header DataRate {text!r} disagrees with the times: they step by {step:g} s "
                            f"({1 / step:g} Hz)")


# --- EMG export (.exp) -------------------------------------------------------------------


@dataclass
class EmgSamples:
    names: list[str]
    time: np.ndarray  # s
    samples: np.ndarray  # (n, channels), as recorded
    rate_hz: float
    notes: list[str] = field(default_factory=list)
    header_line: int = 0  # the 'Frame #' line naming the channels (0: none, the names are the defaults)
    # The header's 'Source file name and timestamp' after the name ("13-1-2010\t18:28:50:515"), and its line.
    timestamp: str = ""
    timestamp_line: int = 0


# The Seth 2019 exports hold the amplifier's output in volts at a +-10 V converter (the largest
# |sample| of the 18 trials is 9.9997, the converter's full scale). A million is a hundred times
# any surface-EMG reading in any unit an export uses (at the electrode under 1e4 uV; amplified,
# under 1e4 mV), so a larger sample is a damaged value, and one that the EMG stage's squares and
# filters would turn into inf.
MAX_EMG_SAMPLE = 1e6
# Surface EMG carries content up to 400-500 Hz and is sampled at 1-2 kHz (this set: 1000 Hz); a
# rate below 100 Hz cannot hold it, so such a Measurement rate is a damaged header.
MIN_EMG_RATE_HZ = 100.0
# The rows and the header's period x rate agree exactly in the published set; beyond 1 % (or 1
# sample) more rows than the header makes, its rate or period is wrong.
SAMPLE_COUNT_SLACK = 0.01


def read_exp(path: str | Path, default_columns: list[str], default_rate_hz: float) -> EmgSamples:
    """Read an EMG text export: 9 header lines, a ``Frame #`` column header, tab-separated rows.

    The header's ``Measurement rate`` must be a finite rate of at least :data:`MIN_EMG_RATE_HZ`
    and its ``Data capture period`` (when present) a positive finite duration within
    :data:`MAX_TIME_S`; a file with fewer rows than the two make is truncated, one with more
    (beyond :data:`SAMPLE_COUNT_SLACK`) has a wrong rate or period. Each header key and channel
    name once; frame numbers whole and increasing. Every field (frame numbers and samples) must be a
    finite number, samples within +-:data:`MAX_EMG_SAMPLE`; a blank field is an error (an EMG
    sample has no gaps).

    One file of the Seth 2019 set (shrug01.exp) was exported without header and frame column; it
    is read with ``default_columns`` and ``default_rate_hz`` when its column count matches them
    exactly, and the fact is returned as a note.
    """
    path = Path(path)
    lines = tt.read_lines(path)
    header_at = next((i for i, l in enumerate(lines[:40]) if l.startswith("Frame #")), None)
    notes = []
    duration: float | None = None
    rate_line = 0
    timestamp, stamp_line = "", 0
    if header_at is None:
        columns = list(default_columns)
        rate = default_rate_hz
        start = 0
        has_frame = False
        if len(tt.fields(lines[0], len(columns))) != len(columns):
            raise PipelineError(f"{path}: no 'Frame #' header and rows are not {len(columns)} EMG columns")
        notes.append(f"{path.name}: no header; read as {len(columns)} columns in the dataset's order at {rate:g} Hz")
    else:
        columns = [c.strip() for c in lines[header_at].split("\t")[1:] if c.strip()]
        if not columns:
            raise PipelineError(f"{path}:{header_at + 1}: the 'Frame #' header names no EMG channel")
        # Two columns of one name: which is the muscle? (The channel would refuse it later, without the file.)
        tt.unique_keys(path, [(c, header_at + 1) for c in columns], "channel name")
        # Header lines are "VALUE<tab>// KEY"; the line of each key is kept for the messages.
        keyed = [(l.split("//")[-1].strip(), l.split("\t")[0].strip(), i + 1)
                 for i, l in enumerate(lines[:header_at]) if "//" in l]
        tt.unique_keys(path, [(key, line_no) for key, _, line_no in keyed], "header")
        meta = {key: (value, line_no) for key, value, line_no in keyed}
        if "Source file name and timestamp" in meta:
            stamp_line = meta["Source file name and timestamp"][1]
            fields = lines[stamp_line - 1].split("//")[0].split("\t")[1:]
            timestamp = "\t".join(f.strip() for f in fields if f.strip())
        if "Measurement rate" not in meta:
            raise PipelineError(f"{path}: header lacks a 'Measurement rate'")
        text, line_no = meta["Measurement rate"]
        rate_line = line_no
        rate = tt.header_rate(text, "Measurement rate", path, line_no)
        if rate < MIN_EMG_RATE_HZ:
            raise PipelineError(f"{path}:{line_no}: header Measurement rate {text!r} is below {MIN_EMG_RATE_HZ:g} Hz: "
                                "not a surface-EMG sampling rate")
        if "Data capture period" in meta:
            text, line_no = meta["Data capture period"]
            duration = tt.header_number(text, "Data capture period", path, line_no)
            if not 0 < duration <= MAX_TIME_S:
                raise PipelineError(
                    f"{path}:{line_no}: header Data capture period {text!r} is not a duration in (0, {MAX_TIME_S:g}] s")
        start = header_at + 1
        has_frame = True
    width = len(columns) + has_frame
    names = (["Frame #"] if has_frame else []) + [f"channel {c}" for c in columns]
    table = tt.table(path, lines, start, names, lambda line: tt.fields(line, width), "", [False] * width)
    tt.check_finite(table, path, names)
    if has_frame:
        tt.check_frames(table, path, "Frame #")
    samples = table.data[:, 1:] if has_frame else table.data
    tt.check_bound(table, path, names, int(has_frame), samples, MAX_EMG_SAMPLE,
                 f"beyond +-{MAX_EMG_SAMPLE:g}: not an EMG sample in any unit")
    n = len(samples)
    if duration is not None:
        expected = int(round(duration * rate))
        if n < expected:
            raise PipelineError(
                f"{path}: truncated: header says {duration:g} s at {rate:g} Hz ({expected} samples), file has {n}")
        if n > expected + max(1, SAMPLE_COUNT_SLACK * expected):
            raise PipelineError(
                f"{path}:{rate_line}: header says {duration:g} s at {rate:g} Hz ({expected} samples), "
                f"the file has {n}: its Measurement rate or Data capture period is wrong")
    if (n - 1) / rate > MAX_TIME_S:
        raise PipelineError(f"{path}: {n} samples at {rate:g} Hz last beyond {MAX_TIME_S:g} s; not a capture")
    time = np.arange(n) / rate
    return EmgSamples(columns, time, samples, rate, notes, header_at + 1 if header_at is not None else 0, timestamp,
                      stamp_line)


# --- OpenSim .mot / .sto -----------------------------------------------------------------


@dataclass
class MotionTable:
    columns: list[str]  # without "time"
    time: np.ndarray
    values: np.ndarray
    in_degrees: bool


# A motion's coordinates are joint angles (degrees or radians) and translations (metres): ten
# thousand is 28 turns in degrees, 1600 in radians, 10 km; beyond it a value is damaged, and one
# such value would turn to inf in the stages' derivatives and filters.
MAX_MOTION_VALUE = 1e4


def read_mot(path: str | Path) -> MotionTable:
    """Read an OpenSim motion/storage text file (header, ``endheader``, column names, rows).

    The header's ``nRows`` and ``nColumns``, when present, must be whole numbers that match the
    file, and ``inDegrees`` ``yes`` or ``no``; each key once. Every value must be a finite number
    (a motion has no gaps) within +-:data:`MAX_MOTION_VALUE`, times from 0 to :data:`MAX_TIME_S`
    and increasing.
    """
    path = Path(path)
    lines = tt.read_lines(path)
    try:
        end = next(i for i, l in enumerate(lines) if l.strip().lower() == "endheader")
    except StopIteration:
        raise PipelineError(f"{path}: not an OpenSim motion file (no 'endheader')") from None
    keyed = [(key.strip(), value.strip(), i) for i, (key, sep, value) in
             enumerate((line.partition("=") for line in lines[:end]), start=1) if sep]
    tt.unique_keys(path, [(key, i) for key, _, i in keyed], "header key")
    header = {key: (value, i) for key, value, i in keyed}  # key: (value, line)
    counts = {key: tt.header_count(header[key][0], key, path, header[key][1])
              for key in ("nRows", "nColumns") if key in header}
    in_degrees = header.get("inDegrees", ("no", 0))
    if in_degrees[0].lower() not in ("yes", "no"):
        raise PipelineError(f"{path}:{in_degrees[1]}: header inDegrees {in_degrees[0]!r} is neither 'yes' nor 'no'")
    if end + 1 >= len(lines):
        raise PipelineError(f"{path}: truncated: no column names after 'endheader'")
    columns = lines[end + 1].split()
    if not columns or columns[0].lower() != "time":
        raise PipelineError(f"{path}:{end + 2}: first column must be 'time'")
    tt.unique_keys(path, [(c, end + 2) for c in columns], "column")
    if "nColumns" in counts and counts["nColumns"] != len(columns):
        raise PipelineError(f"{path}:{header['nColumns'][1]}: header says nColumns={counts['nColumns']}, "
                            f"the column line has {len(columns)}")
    table = tt.table(path, lines, end + 2, columns, str.split, "", [False] * len(columns))
    if "nRows" in counts and counts["nRows"] != len(table.data):
        said = f"header says nRows={counts['nRows']}, the file has {len(table.data)} rows"
        raise PipelineError(f"{path}:{header['nRows'][1]}: " + (f"truncated: {said}" if len(table.data) < counts["nRows"] else said))
    tt.check_finite(table, path, columns)
    time = table.data[:, 0]
    tt.check_time(time, table, path, 0)
    tt.check_bound(table, path, columns, 1, table.data[:, 1:], MAX_MOTION_VALUE,
                 f"beyond +-{MAX_MOTION_VALUE:g}: not a joint angle (deg, rad) nor a translation (m)")
    return MotionTable(columns[1:], time, table.data[:, 1:], in_degrees[0].lower() == "yes")


# --- MATLAB ------------------------------------------------------------------------------


def read_mat(path: str | Path, variable: str) -> np.ndarray:
    """One numeric variable of a MATLAB v5 .mat file, as real numbers (finiteness is the
    caller's to judge: what a value may be depends on what it is)."""
    from scipy.io import loadmat

    path = Path(path)
    with open_regular(path) as f:
        try:
            content = loadmat(f, variable_names=[variable])
        except Exception as exc:  # scipy raises several types for damaged files
            raise PipelineError(f"{path}: not a readable MATLAB file ({type(exc).__name__})") from None
    if variable not in content:
        raise PipelineError(f"{path}: has no variable {variable!r}")
    raw = content[variable]
    # A struct, cell, text or complex variable converts to float wrongly or not at all.
    if not isinstance(raw, np.ndarray) or raw.dtype.kind not in "biuf":
        kind = getattr(getattr(raw, "dtype", None), "kind", "")
        what = {"c": "complex", "U": "text", "S": "text", "O": "a cell or struct", "V": "a struct"}.get(kind, "not numeric")
        raise PipelineError(f"{path}: variable {variable!r} is {what}, expected real numbers")
    return np.asarray(raw, dtype=float)


# --- OpenSim IK setup --------------------------------------------------------------------


# IK weights are relative (the published setup's are 0.5 and 1); a million times one
# marker over another is no weighting but a damaged value, and 1e308 overflows the squared
# residuals to inf.
MAX_IK_WEIGHT = 1e6


def read_ik_marker_weights(path: str | Path) -> dict[str, float]:
    """Weights of the applied marker tasks of an OpenSim InverseKinematicsTool setup file (each
    a finite number up to :data:`MAX_IK_WEIGHT`; the tasks with a positive weight are the
    applied ones)."""
    import xml.etree.ElementTree as ET

    path = Path(path)
    with open_regular(path) as f:
        try:
            tree = ET.parse(f)
        except ET.ParseError as exc:
            raise PipelineError(f"{path}: not valid XML ({exc})") from None
        except OSError as exc:
            raise unreadable(path, exc, "file not found") from None
    weights = {}
    for task in tree.iter("IKMarkerTask"):
        apply = (task.findtext("apply") or "true").strip().lower() == "true"
        text = (task.findtext("weight") or "0").strip()
        try:
            weight = parse_float(text)
        except NotANumber as wrong:
            raise PipelineError(f"{path}: marker task {task.get('name')} has weight {text!r}, which {wrong}") from None
        if weight < 0:  # OpenSim takes it as "not applied", which then reads as a missing task
            raise PipelineError(f"{path}: marker task {task.get('name')} has weight {text!r}, which is negative "
                                "(0 leaves a marker out)")
        if weight > MAX_IK_WEIGHT:
            raise PipelineError(f"{path}: marker task {task.get('name')} has weight {text!r}, beyond {MAX_IK_WEIGHT:g} "
                                "(weights are relative: the published ones are 0.5 and 1)")
        if apply and weight > 0:
            weights[task.get("name") or ""] = weight
    if not weights:
        raise PipelineError(f"{path}: no applied IKMarkerTask with a positive weight")
    return weights
