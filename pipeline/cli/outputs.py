"""Checks of the paths a command is told to write (``--out``, ``--save``, ``--record`` ...), made
before any work: a folder where a file is expected, a file where a folder is, or an existing
recording that only ``--overwrite`` may replace, a path through a file (``f/out.csv`` where
``f`` is a file), or an output that is one of the command's inputs, is the one-line error naming
the option, and nothing is written.
"""

from __future__ import annotations

from pathlib import Path

from pipeline.errors import PipelineError


def through_folders(option: str, path: Path) -> None:
    """Every folder on the way to ``path`` that exists must be a folder: a writer would make the
    missing ones and fail on a file among them only after the work (FileExistsError)."""
    for parent in reversed(path.parents):
        if parent.is_symlink() and not parent.exists():
            raise PipelineError(f"option {option} {path}: {parent} is a symbolic link to nothing (dangling, or a loop)")
        if parent.exists() and not parent.is_dir():
            raise PipelineError(f"option {option} {path}: {parent} is a file, not a folder")
        if not parent.exists():
            return  # the rest is made by the writer


def file_target(option: str, path: str | Path, expected: str = "a file", suffix: str | None = None) -> Path:
    """``path`` for an option that names a file to write: a folder there is an error (a writer
    would fail on it half-way, or write beside it under another name), and so is a file among
    the folders on its way, and (``suffix`` given) a name that says another format."""
    path = Path(path)
    through_folders(option, path)
    if path.is_dir():
        raise PipelineError(f"option {option} {path}: is a folder, expected {expected}")
    if suffix is not None and path.suffix.lower() != suffix:
        raise PipelineError(f"option {option} {path}: expected {expected}, a name ending in {suffix}")
    return path


def folder_target(option: str, path: str | Path) -> Path:
    """``path`` for an option that names a folder to write into: a file there, or among the
    folders on its way, is an error."""
    path = Path(path)
    through_folders(option, path)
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


def _same(a: Path, b: Path) -> bool:
    try:
        return a.exists() and b.exists() and a.samefile(b)
    except OSError:
        return a.resolve() == b.resolve()


def not_an_input(option: str, path: str | Path, inputs: list[Path] | tuple[Path, ...]) -> Path:
    """``path``, which must not be one of the command's inputs: writing it would replace the
    file the command reads (``calibrate shoulder cal.mcap --out cal.mcap``)."""
    path = Path(path)
    for source in inputs:
        source = Path(source)
        if _same(path, source):
            raise PipelineError(f"option {option} {path}: is the input {source} (an input is never overwritten)")
    return path
