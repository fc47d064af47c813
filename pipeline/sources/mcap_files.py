"""One MCAP file of a bag, opened with its summary checked, and the one line that names a
damaged file's damage (the storage readers of :mod:`pipeline.sources.bag_storage` and the
definitions of :mod:`pipeline.sources.ros2_bag` both open files this way)."""

from __future__ import annotations

from pathlib import Path
from typing import BinaryIO

from mcap.exceptions import McapError

from pipeline.errors import FileError, PipelineError
from pipeline.inputs import open_regular
from pipeline.store.mcap_scan import PARSE_ERRORS, check_summary_crc, find_damage, first_line

__all__ = ["PARSE_ERRORS", "open_file", "read_error"]


def open_file(path: Path, name: Path | None = None) -> BinaryIO:
    """One of a bag's MCAP files, opened (a regular file only: a FIFO would never end the read),
    its summary checked against the footer's CRC: the mcap library's readers find messages
    through the summary's indexes and take its schemas and counts as they are, so a damaged one
    is refused here rather than trusted (the raw data of a session is never guessed at).
    ``name``: the file as the user knows it, for errors (a file-compressed bag's stored file)."""
    f = open_regular(path, "no such file")
    try:
        check_summary_crc(f)
        f.seek(0)
    except McapError as exc:
        f.close()
        raise FileError(name or path, f"cannot read the bag ({exc})") from None
    except BaseException:
        f.close()
        raise
    return f


def read_error(path: Path, exc: BaseException, name: Path | None = None) -> PipelineError:
    """The one-line error for a bag file the mcap library's readers failed on: they report a
    damaged chunk as a zstandard or struct error, so the file is read again, chunk by chunk, to
    name the damage and where it is (a chunk: its offset and the topics of its messages)."""
    try:
        with open_file(path) as f:
            where = find_damage(f)
    except (PipelineError, OSError):
        where = None
    return FileError(name or path, f"cannot read the bag ({where or f'{type(exc).__name__}: {first_line(exc)}'})")
