"""Readers for the text and MATLAB files of motion-capture datasets.

Each reader returns plain numpy arrays and raises :class:`PipelineError` with the file, the line
and what is wrong on anything it cannot read unambiguously (a missing or truncated file, a wrong
column count, a non-number). Oddities that the published data really has and that do not make
the data ambiguous (a header frame count that disagrees with the rows) are returned as notes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import PipelineError, unreadable


def _read_lines(path: Path) -> list[str]:
    try:
        text = Path(path).read_text(encoding="utf-8", errors="strict")
    except UnicodeDecodeError:
        raise PipelineError(f"{path}: not a text file") from None
    except OSError as exc:
        raise unreadable(path, exc, "file not found") from None
    return text.splitlines()


def _fields(line: str, expected: int) -> list[str]:
    parts = line.split("\t")
    # Exporters end rows with a tab; drop empty trailing fields beyond the expected count only,
    # because a trailing empty field inside the count is a gap.
    while len(parts) > expected and parts[-1].strip() == "":
        parts.pop()
    return parts


def _number(text: str, path: Path, line_no: int, blank_is_nan: bool) -> float:
    text = text.strip()
    if not text:
        if blank_is_nan:
            return math.nan
        raise PipelineError(f"{path}:{line_no}: empty value")
    try:
        return float(text)
    except ValueError:
        raise PipelineError(f"{path}:{line_no}: {text!r} is not a number") from None


# --- TRC ---------------------------------------------------------------------------------


@dataclass
class MarkerTrajectories:
    names: list[str]
    time: np.ndarray  # s, (n,)
    positions: np.ndarray  # m, (n, markers, 3), NaN for gaps
    rate_hz: float
    notes: list[str] = field(default_factory=list)


_UNIT_SCALE = {"mm": 1e-3, "cm": 1e-2, "m": 1.0}


def read_trc(path: str | Path) -> MarkerTrajectories:
    """Read a TRC marker file (tab-separated, ``PathFileType 4``) into metres."""
    path = Path(path)
    lines = _read_lines(path)
    if len(lines) < 5 or not lines[0].startswith("PathFileType"):
        raise PipelineError(f"{path}: not a TRC file (no 'PathFileType' header)")
    keys = [k.strip() for k in lines[1].split("\t")]
    vals = [v.strip() for v in lines[2].split("\t")]
    header = {k: v for k, v in zip(keys, vals) if k}
    for key in ("DataRate", "NumFrames", "NumMarkers", "Units"):
        if key not in header:
            raise PipelineError(f"{path}:2: TRC header lacks {key}")
    try:
        rate = float(header["DataRate"])
        n_frames = int(header["NumFrames"])
        n_markers = int(header["NumMarkers"])
    except ValueError:
        raise PipelineError(f"{path}:3: TRC header values are not numbers") from None
    unit = header["Units"]
    if unit not in _UNIT_SCALE:
        raise PipelineError(f"{path}:3: unknown marker unit {unit!r} (expected mm, cm or m)")
    name_fields = lines[3].split("\t")
    if len(name_fields) < 2 or name_fields[0].strip() != "Frame#":
        raise PipelineError(f"{path}:4: expected the 'Frame#' column header")
    names = [n.strip() for n in name_fields[2:] if n.strip()]
    if len(names) != n_markers:
        raise PipelineError(f"{path}:4: header says {n_markers} markers, column header names {len(names)}")
    if len(set(names)) != len(names):
        raise PipelineError(f"{path}:4: duplicate marker names")
    expected = 2 + 3 * n_markers
    rows = []
    for i, line in enumerate(lines[5:], start=6):
        if not line.strip():
            continue
        parts = _fields(line, expected)
        if len(parts) != expected:
            raise PipelineError(
                f"{path}:{i}: {len(parts)} columns, expected {expected} (Frame#, Time, 3 x {n_markers} markers); truncated?")
        rows.append([_number(p, path, i, blank_is_nan=j >= 2) for j, p in enumerate(parts)])
    if not rows:
        raise PipelineError(f"{path}: no data rows")
    data = np.asarray(rows)
    time = data[:, 1]
    if np.any(np.diff(time) <= 0):
        bad = int(np.argmax(np.diff(time) <= 0)) + 1
        raise PipelineError(f"{path}: time does not increase at data row {bad + 1}")
    positions = data[:, 2:].reshape(len(rows), n_markers, 3) * _UNIT_SCALE[unit]
    # A marker is missing as a whole; a partial triple is as missing as an empty one.
    positions[np.isnan(positions).any(axis=2)] = math.nan
    notes = []
    if len(rows) != n_frames:
        notes.append(f"{path.name}: header NumFrames={n_frames} but the file has {len(rows)} rows; the rows are used")
    return MarkerTrajectories(names, time, positions, rate, notes)


# --- EMG export (.exp) -------------------------------------------------------------------


@dataclass
class EmgSamples:
    names: list[str]
    time: np.ndarray  # s
    samples: np.ndarray  # (n, channels), as recorded
    rate_hz: float
    notes: list[str] = field(default_factory=list)


def read_exp(path: str | Path, default_columns: list[str], default_rate_hz: float) -> EmgSamples:
    """Read an EMG text export: 9 header lines, a ``Frame #`` column header, tab-separated rows.

    One file of the Seth 2019 set (shrug01.exp) was exported without header and frame column; it
    is read with ``default_columns`` and ``default_rate_hz`` when its column count matches them
    exactly, and the fact is returned as a note.
    """
    path = Path(path)
    lines = _read_lines(path)
    header_at = next((i for i, l in enumerate(lines[:40]) if l.startswith("Frame #")), None)
    notes = []
    if header_at is None:
        columns = list(default_columns)
        rate = default_rate_hz
        start = 0
        has_frame = False
        if not lines or len(_fields(lines[0], len(columns))) != len(columns):
            raise PipelineError(f"{path}: no 'Frame #' header and rows are not {len(columns)} EMG columns")
        notes.append(f"{path.name}: no header; read as {len(columns)} columns in the dataset's order at {rate:g} Hz")
        duration = None
    else:
        columns = [c.strip() for c in lines[header_at].split("\t")[1:] if c.strip()]
        meta = {l.split("//")[-1].strip(): l.split("\t")[0].strip() for l in lines[:header_at] if "//" in l}
        try:
            rate = float(meta["Measurement rate"])
            duration = float(meta["Data capture period"]) if "Data capture period" in meta else None
        except (KeyError, ValueError):
            raise PipelineError(f"{path}: header lacks a numeric 'Measurement rate'") from None
        start = header_at + 1
        has_frame = True
    width = len(columns) + has_frame
    rows = []
    for i, line in enumerate(lines[start:], start=start + 1):
        if not line.strip():
            continue
        parts = _fields(line, width)
        if len(parts) != width:
            raise PipelineError(f"{path}:{i}: {len(parts)} columns, expected {width}; truncated?")
        rows.append([_number(p, path, i, blank_is_nan=False) for p in parts])
    if not rows:
        raise PipelineError(f"{path}: no data rows")
    data = np.asarray(rows)
    samples = data[:, 1:] if has_frame else data
    if duration is not None:
        expected = int(round(duration * rate))
        if len(rows) < expected:
            raise PipelineError(
                f"{path}: truncated: header says {duration:g} s at {rate:g} Hz ({expected} samples), file has {len(rows)}")
    time = np.arange(len(rows)) / rate
    return EmgSamples(columns, time, samples, rate, notes)


# --- OpenSim .mot / .sto -----------------------------------------------------------------


@dataclass
class MotionTable:
    columns: list[str]  # without "time"
    time: np.ndarray
    values: np.ndarray
    in_degrees: bool


def read_mot(path: str | Path) -> MotionTable:
    """Read an OpenSim motion/storage text file (header, ``endheader``, column names, rows)."""
    path = Path(path)
    lines = _read_lines(path)
    try:
        end = next(i for i, l in enumerate(lines) if l.strip().lower() == "endheader")
    except StopIteration:
        raise PipelineError(f"{path}: not an OpenSim motion file (no 'endheader')") from None
    header = {}
    for line in lines[:end]:
        key, sep, value = line.partition("=")
        if sep:
            header[key.strip()] = value.strip()
    if end + 1 >= len(lines):
        raise PipelineError(f"{path}: truncated: no column names after 'endheader'")
    columns = lines[end + 1].split()
    if not columns or columns[0].lower() != "time":
        raise PipelineError(f"{path}:{end + 2}: first column must be 'time'")
    if "nColumns" in header and int(header["nColumns"]) != len(columns):
        raise PipelineError(f"{path}: header says {header['nColumns']} columns, column line has {len(columns)}")
    rows = []
    for i, line in enumerate(lines[end + 2:], start=end + 3):
        if not line.strip():
            continue
        parts = line.split()
        if len(parts) != len(columns):
            raise PipelineError(f"{path}:{i}: {len(parts)} columns, expected {len(columns)}; truncated?")
        rows.append([_number(p, path, i, blank_is_nan=False) for p in parts])
    if "nRows" in header and int(header["nRows"]) != len(rows):
        raise PipelineError(f"{path}: truncated: header says {header['nRows']} rows, file has {len(rows)}")
    if not rows:
        raise PipelineError(f"{path}: no data rows")
    data = np.asarray(rows)
    return MotionTable(columns[1:], data[:, 0], data[:, 1:], header.get("inDegrees", "no").lower() == "yes")


# --- MATLAB ------------------------------------------------------------------------------


def read_mat(path: str | Path, variable: str) -> np.ndarray:
    """One numeric variable of a MATLAB v5 .mat file."""
    from scipy.io import loadmat

    path = Path(path)
    if not path.is_file():
        raise PipelineError(f"{path}: file not found")
    try:
        content = loadmat(path, variable_names=[variable])
    except Exception as exc:  # scipy raises several types for damaged files
        raise PipelineError(f"{path}: not a readable MATLAB file ({type(exc).__name__})") from None
    if variable not in content:
        raise PipelineError(f"{path}: has no variable {variable!r}")
    value = np.asarray(content[variable], dtype=float)
    return value


# --- OpenSim IK setup --------------------------------------------------------------------


def read_ik_marker_weights(path: str | Path) -> dict[str, float]:
    """Weights of the applied marker tasks of an OpenSim InverseKinematicsTool setup file."""
    import xml.etree.ElementTree as ET

    path = Path(path)
    if not path.is_file():
        raise PipelineError(f"{path}: file not found")
    try:
        tree = ET.parse(path)
    except ET.ParseError as exc:
        raise PipelineError(f"{path}: not valid XML ({exc})") from None
    weights = {}
    for task in tree.iter("IKMarkerTask"):
        apply = (task.findtext("apply") or "true").strip().lower() == "true"
        try:
            weight = float((task.findtext("weight") or "0").strip())
        except ValueError:
            raise PipelineError(f"{path}: marker task {task.get('name')} has a non-numeric weight") from None
        if apply and weight > 0:
            weights[task.get("name") or ""] = weight
    if not weights:
        raise PipelineError(f"{path}: no applied IKMarkerTask with a positive weight")
    return weights
