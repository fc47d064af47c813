"""Checks of the paths a command is told to write (``--out``, ``--save``, ``--record`` ...), made
before any work: a folder where a file is expected, a file where a folder is, or an existing
recording that only ``--overwrite`` may replace, is the one-line error naming the option, and
nothing is written.
"""

from __future__ import annotations

from pathlib import Path

from ..errors import PipelineError


def file_target(option: str, path: str | Path, expected: str = "a file") -> Path:
    """``path`` for an option that names a file to write: a folder there is an error (a writer
    would fail on it half-way, or write beside it under another name)."""
    path = Path(path)
    if path.is_dir():
        raise PipelineError(f"option {option} {path}: is a folder, expected {expected}")
    return path


def folder_target(option: str, path: str | Path) -> Path:
    """``path`` for an option that names a folder to write into: a file there is an error."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise PipelineError(f"option {option} {path}: is a file, expected a folder")
    return path


def occupied(path: Path) -> bool:
    """Whether writing ``path`` would replace something: a file, or a folder that holds any."""
    if path.is_dir():
        return any(path.iterdir())
    return path.exists() or path.is_symlink()


def new_outputs(option: str, paths: list[Path], overwrite: bool) -> None:
    """Refuse to replace any of ``paths`` that exists, unless ``--overwrite`` was given: a
    recording or a bag is never replaced by a command that was not asked to."""
    if overwrite:
        return
    for path in paths:
        if occupied(path):
            raise PipelineError(f"option {option}: {path} exists (pass --overwrite to replace it)")
