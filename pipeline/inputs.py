"""Opening what a user names: a regular file or nothing.

A named pipe given where a file belongs would block its reader forever, a device would never
end, a folder fails with a system message that names no option. Every reader of user input
opens through :func:`open_regular`, which opens without blocking and checks what it opened (so
the file that is checked is the file that is read), and refuses anything else in one line.
"""

from __future__ import annotations

import os
import stat
from pathlib import Path
from typing import BinaryIO

from pipeline.errors import PipelineError, unreadable


def _kind(mode: int) -> str:
    if stat.S_ISDIR(mode):
        return "a folder"
    if stat.S_ISFIFO(mode):
        return "a named pipe (FIFO)"
    if stat.S_ISCHR(mode) or stat.S_ISBLK(mode):
        return "a device"
    if stat.S_ISSOCK(mode):
        return "a socket"
    return "not a file"


def open_regular(path: str | os.PathLike[str], missing: str = "file not found", directory: str | None = None) -> BinaryIO:
    """``path`` opened for reading in binary, or a one-line error naming it: ``missing`` when it
    does not exist, ``directory`` (if given) when it is a folder, else what it is instead of a
    regular file."""
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK)
    except OSError as exc:
        raise unreadable(path, exc, missing, directory) from None
    try:
        mode = os.fstat(fd).st_mode
        if not stat.S_ISREG(mode):
            if stat.S_ISDIR(mode) and directory:
                raise PipelineError(f"{path}: {directory}")
            raise PipelineError(f"{path}: is {_kind(mode)}, not a regular file")
        os.set_blocking(fd, True)
        return os.fdopen(fd, "rb")
    except BaseException:
        os.close(fd)
        raise


def read_regular(path: str | os.PathLike[str], missing: str = "file not found", directory: str | None = None) -> bytes:
    """The bytes of a regular file (:func:`open_regular`'s checks)."""
    with open_regular(path, missing, directory) as f:
        try:
            return f.read()
        except OSError as exc:
            raise unreadable(path, exc, missing, directory) from None


def regular_file(path: str | os.PathLike[str], missing: str = "file not found", directory: str | None = None) -> Path:
    """``path``, after checking that it is a regular file (for readers that open by name)."""
    open_regular(path, missing, directory).close()
    return Path(path)
