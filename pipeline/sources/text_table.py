"""The text tables of motion-capture files: lines, headers and rows of numbers, each value
read by the one rule of :mod:`pipeline.numbers` and every error naming the file and the line.

The readers of :mod:`pipeline.sources.formats` are built on these; a reader knows its format's
header keys, columns and physical bounds, and these know how a number, a row and a table of
rows are read and checked.
"""

from __future__ import annotations

import codecs
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from pipeline.errors import PipelineError
from pipeline.inputs import read_regular
from pipeline.numbers import NotANumber, parse_decimal, parse_float, parse_int

# Times are seconds from the start of a capture. A million seconds (11.6 days) is far beyond any
# trial and keeps times well inside the int64 nanoseconds recordings store (9.2e9 s), so an
# absurd time is the reader's error and not an overflow later.
MAX_TIME_S = 1e6
# Recordings keep times in whole nanoseconds; a faster rate could not be told apart in time.
MAX_RATE_HZ = 1e9
# A frame number counts frames from the start of a capture: a billion is 115 days at 100 Hz.
MAX_FRAME = 1e9


def unique_keys(path: Path, keys: Sequence[tuple[str, int]], what: str) -> None:
    """Each header key (with its line) once: a second one would silently win or lose."""
    seen: dict[str, int] = {}
    for key, line_no in keys:
        if key in seen:
            first = "" if seen[key] == line_no else f" (first on line {seen[key]})"
            raise PipelineError(f"{path}:{line_no}: {what} {key!r} given twice{first}")
        seen[key] = line_no


def line_of(data: bytes, offset: int) -> int:
    return data.count(b"\n", 0, offset) + 1


def read_lines(path: Path) -> list[str]:
    data = read_regular(path)  # opened once: checked to be a regular file, then read
    if data.startswith((codecs.BOM_UTF16_LE, codecs.BOM_UTF16_BE)):
        raise PipelineError(f"{path}: is UTF-16 text (byte-order mark); expected UTF-8")
    # UTF-8 text never holds NUL bytes; binary files and UTF-16 without a byte-order mark do.
    nul = data.find(b"\0")
    if nul >= 0:
        raise PipelineError(f"{path}:{line_of(data, nul)}: NUL byte: a binary or UTF-16 file, not UTF-8 text")
    try:
        text = data.decode("utf-8-sig")  # a UTF-8 byte-order mark (Windows editors) is harmless
    except UnicodeDecodeError as exc:
        offset = exc.start + (3 if data.startswith(codecs.BOM_UTF8) else 0)
        raise PipelineError(
            f"{path}:{line_of(data, offset)}: byte 0x{data[offset]:02x} is not UTF-8 text; a binary file?") from None
    if not text.strip():
        raise PipelineError(f"{path}: empty file")
    return text.splitlines()


def fields(line: str, expected: int) -> list[str]:
    parts = line.split("\t")
    # Exporters end rows with a tab; drop empty trailing fields beyond the expected count only,
    # because a trailing empty field inside the count is a gap.
    while len(parts) > expected and parts[-1].strip() == "":
        parts.pop()
    return parts


def number(text: str, path: Path, line_no: int, blank_is_nan: bool, column: str) -> float:
    text = text.strip()
    if not text:
        if blank_is_nan:
            return math.nan
        raise PipelineError(f"{path}:{line_no}: empty value ({column})")
    try:
        return parse_decimal(text)
    except NotANumber as wrong:
        raise PipelineError(f"{path}:{line_no}: {text!r} {wrong} ({column})") from None


def header_number(text: str, key: str, path: Path, line_no: int) -> float:
    """A header's number: finite, else the error names the key and the line."""
    try:
        return parse_float(text)
    except NotANumber as wrong:
        raise PipelineError(f"{path}:{line_no}: header {key} {text!r} {wrong}") from None


def header_count(text: str, key: str, path: Path, line_no: int, minimum: int = 0) -> int:
    """A header's whole number of at least ``minimum`` (a count: frames, rows, columns, markers)."""
    try:
        value = parse_int(text)
    except NotANumber as wrong:
        raise PipelineError(f"{path}:{line_no}: header {key} {text!r} {wrong}") from None
    if value < minimum:
        raise PipelineError(f"{path}:{line_no}: header {key}={value} must be at least {minimum}")
    return value


def header_rate(text: str, key: str, path: Path, line_no: int) -> float:
    rate = header_number(text, key, path, line_no)
    if not 0 < rate <= MAX_RATE_HZ:
        raise PipelineError(f"{path}:{line_no}: header {key} {text!r} is not a rate in (0, {MAX_RATE_HZ:g}] Hz")
    return rate


@dataclass
class Table:
    """Rows of numbers of a text file, with the line of each row for the messages."""

    data: np.ndarray  # (rows, columns)
    line_nos: list[int]
    fields: list[list[str]]


def table(path: Path, lines: list[str], start: int, names: Sequence[str], split: Callable[[str], list[str]],
           expected: str, blank_is_nan: Sequence[bool]) -> Table:
    """The rows from line ``start`` (0-based) on, each of ``len(names)`` numbers; blank lines are
    skipped, a blank field is NaN in the columns ``blank_is_nan`` marks and an error elsewhere."""
    width = len(names)
    rows, line_nos, fields = [], [], []
    for i, line in enumerate(lines[start:], start=start + 1):
        if not line.strip():
            continue
        parts = split(line)
        if len(parts) != width:
            raise PipelineError(f"{path}:{i}: {len(parts)} columns, expected {width}{expected}; truncated?")
        rows.append([number(p, path, i, blank, name) for p, blank, name in zip(parts, blank_is_nan, names)])
        line_nos.append(i)
        fields.append(parts)
    if not rows:
        raise PipelineError(f"{path}: no data rows")
    return Table(np.asarray(rows, dtype=float), line_nos, fields)


def check_finite(table: Table, path: Path, names: Sequence[str], nan_ok: np.ndarray | None = None) -> None:
    """Every value finite, except NaN in the columns ``nan_ok`` marks (gaps)."""
    bad = ~np.isfinite(table.data)
    if nan_ok is not None:
        bad &= ~(np.isnan(table.data) & nan_ok)
    if bad.any():
        r, c = np.argwhere(bad)[0]
        raise PipelineError(
            f"{path}:{table.line_nos[r]}: {table.fields[r][c].strip()!r} is not a finite number ({names[c]})")


def check_bound(table: Table, path: Path, names: Sequence[str], first: int, values: np.ndarray,
                 bound: float, why: str) -> None:
    """|value| <= bound for ``values``, the table's columns from ``first`` on in the unit of
    ``bound`` (NaN passes); ``why`` completes the message "FILE:LINE: 'TEXT' (COLUMN) is WHY"."""
    bad = np.abs(values) > bound
    if bad.any():
        r, c = np.argwhere(bad)[0]
        c += first
        raise PipelineError(f"{path}:{table.line_nos[r]}: {table.fields[r][c].strip()!r} ({names[c]}) is {why}")


def check_time(time: np.ndarray, table: Table, path: Path, column: int) -> None:
    """Times (finite already) from 0 to MAX_TIME_S and strictly increasing (recordings keep
    times as unsigned nanoseconds from the capture's start)."""
    beyond = np.abs(time) > MAX_TIME_S
    if beyond.any():
        r = int(np.argmax(beyond))
        raise PipelineError(f"{path}:{table.line_nos[r]}: time {table.fields[r][column].strip()!r} is beyond "
                            f"{MAX_TIME_S:g} s; not a time of a capture")
    before = time < 0
    if before.any():
        r = int(np.argmax(before))
        raise PipelineError(f"{path}:{table.line_nos[r]}: time {table.fields[r][column].strip()!r} is before 0 s; "
                            "a capture's times count from its start")
    step = np.diff(time) <= 0
    if step.any():
        r = int(np.argmax(step)) + 1
        raise PipelineError(f"{path}:{table.line_nos[r]}: time {table.fields[r][column].strip()!r} does not increase "
                            f"(the row before is at {table.fields[r - 1][column].strip()!r})")


def check_frames(table: Table, path: Path, name: str) -> None:
    """Frame numbers (column 0, finite already): whole numbers in [0, MAX_FRAME], increasing."""
    frames = table.data[:, 0]
    bad = (frames < 0) | (frames > MAX_FRAME) | (frames != np.round(frames))
    if bad.any():
        r = int(np.argmax(bad))
        raise PipelineError(f"{path}:{table.line_nos[r]}: {name} {table.fields[r][0].strip()!r} is not a frame number "
                            f"(a whole number from 0 to {MAX_FRAME:g})")
    step = np.diff(frames) <= 0
    if step.any():
        r = int(np.argmax(step)) + 1
        raise PipelineError(f"{path}:{table.line_nos[r]}: {name} {table.fields[r][0].strip()!r} does not increase "
                            f"(the row before is frame {table.fields[r - 1][0].strip()!r})")
