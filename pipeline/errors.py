"""The errors users see: one line each, and a type that says what the line is about.

Anything a user can cause (a bad file, an unknown channel, a wrong option) raises a
:class:`PipelineError` with a single line that names the thing and what is wrong with it. The
CLI catches ``PipelineError`` alone, prints that line and exits with code 2; nothing else
reaches the terminal.

Code that decides something about an error decides by its type and attributes, never by its
text (a reworded message must not change what the program does)::

    PipelineError            the one the CLI catches and prints
    ├── FileError            a file: path, and where known its line or byte offset
    │   └── DatasetError     the dataset (the data locator's folder) lacks a file
    ├── OptionError          a command-line option: option, value; param for --set PREFIX.NAME=TEXT
    ├── ParameterError       a kernel's argument: name, value; stage and param once the caller says whose
    ├── ChannelError         a recording's channel: topic
    │   └── TopicError       a bag's or a stream's topic (the stamps' rate, a gap)
    ├── SettingError         a session setting: setting, and the file or record it came from
    ├── ModelMismatch        a model that does not fit the data (kernels.robot.BraceMismatch)
    ├── WorkerError          a helper process (pipeline.parallel.workers)
    └── DecodeError          a payload that does not decode (pipeline.live.ros2_messages)

A new kind is a subclass here whose constructor takes the thing it is about as attributes and
builds its line from them in :meth:`PipelineError._line`. A caller that knows more than the
raiser adds it without touching the line: :meth:`~PipelineError.within` (where it happened,
before the line), :meth:`~PipelineError.also` (after it), :meth:`~PipelineError.relocated` (a
working file the user never named, as the file they did); :meth:`~PipelineError.names` says
whether the line already names a file. Each keeps the type and the attributes, and errors
pickle whole (a Dask worker's or a helper process's error is the same error in the parent).
"""

from __future__ import annotations

import contextlib
import copy
import os
from pathlib import Path
from typing import Any, Callable, Iterator, TypeVar

E = TypeVar("E", bound="PipelineError")


class _NoValue:
    """The value of an argument wrong as a whole (a ParameterError shows none)."""

    def __repr__(self) -> str:
        return "<no value>"

    def __reduce__(self) -> str:
        return "_NO_VALUE"  # one of it, in a pickled error too


_NO_VALUE: Any = _NoValue()


def _one_line(text: object) -> str:
    return " ".join(str(text).split())


def _rebuild(cls: "type[PipelineError]", args: tuple, state: dict) -> "PipelineError":
    exc = cls.__new__(cls)
    exc.args = args
    exc.__dict__.update(state)
    return exc


class PipelineError(Exception):
    """A user-facing failure: one line, names the file/channel/option, exit code 2."""

    exit_code = 2
    path: Path | None = None  # the file the line names first, for the kinds that name one
    _within: tuple[object, ...] = ()  # subjects callers put before the line, innermost first
    _after: str = ""

    def __init__(self, message: str):
        # Keep it to one line whatever the caller passed in.
        self.message = _one_line(message)
        super().__init__(self.message)

    def _line(self) -> str:
        """The line as the raiser said it (subclasses: from their attributes)."""
        return self.message

    def __str__(self) -> str:
        line = self._line()
        for subject in self._within:
            line = f"{subject}: {line}"
        return _one_line(line + self._after)

    def __reduce__(self):
        # Exception's own pickling calls cls(*args), which a subclass's constructor of named
        # parts does not take: rebuild from the attributes instead.
        return _rebuild, (type(self), self.args, dict(self.__dict__))

    def within(self: E, subject: object) -> E:
        """This error as a caller that knows where it happened says it: ``subject: line``
        (a recording among many, the setting that named a file). A ``Path`` subject is a file
        the line names (:meth:`names`); text is only shown."""
        new = copy.copy(self)
        new._within = (*self._within, subject)
        new.args = (str(new),)
        return new

    def also(self: E, text: str) -> E:
        """This error with ``text`` after the line (what the caller did about it)."""
        new = copy.copy(self)
        new._after = self._after + text
        new.args = (str(new),)
        return new

    def files(self) -> tuple[Path, ...]:
        """The files the line names: the one it is about and those callers put before it."""
        own = (self.path,) if self.path is not None else ()
        return own + tuple(Path(s) for s in self._within if isinstance(s, os.PathLike))

    def names(self, path: str | os.PathLike) -> bool:
        """Whether the line already says it is about ``path`` (a caller need not say it again)."""
        return Path(path) in self.files()

    def relocated(self: E, new_path: Path, is_old: Callable[[Path], bool]) -> E:
        """This error with each file ``is_old`` accepts shown as ``new_path``: a working copy
        (a file being assembled) is the user's file to them."""
        new = copy.copy(self)
        if new.path is not None and is_old(new.path):
            new._moved(new_path)
        new._within = tuple(new_path if isinstance(s, os.PathLike) and is_old(Path(s)) else s for s in self._within)
        new.args = (str(new),)
        return new

    def _moved(self, new_path: Path) -> None:
        self.path = new_path


class FileError(PipelineError):
    """A file that cannot be used: ``path``, what is wrong (``reason``), and where known the
    ``line`` (shown as ``path:line``) or the byte ``offset`` it is at."""

    def __init__(self, path: str | os.PathLike, reason: str, *, line: int | None = None, offset: int | None = None):
        self.path, self.shown_path = Path(path), str(path)  # shown as the caller wrote it (./x, ~/x)
        self.reason, self.line, self.offset = _one_line(reason), line, offset
        super().__init__(self._line())

    def _line(self) -> str:
        where = self.shown_path if self.line is None else f"{self.shown_path}:{self.line}"
        return f"{where}: {self.reason}"

    def _moved(self, new_path: Path) -> None:
        self.path, self.shown_path = new_path, str(new_path)


class DatasetError(FileError):
    """The dataset (the data locator's folder) lacks the file ``path``."""


def unreadable(path: object, exc: OSError, missing: str, directory: str | None = None) -> FileError:
    """The one-line error for a file that cannot be opened: ``missing`` when it does not exist,
    ``directory`` when it is a folder (if the reader says so), else the system's reason."""
    shown = path if isinstance(path, (str, os.PathLike)) else str(path)
    if isinstance(exc, FileNotFoundError):
        return FileError(shown, missing)
    if isinstance(exc, IsADirectoryError) and directory:
        return FileError(shown, directory)
    return FileError(shown, f"cannot read ({exc.strerror})")


class OptionError(PipelineError):
    """A command-line option: ``option`` (``--source``, ``--set``), the ``value`` given (None
    when the option as a whole is wrong) and the ``reason``; for ``--set`` also ``param``, the
    ``PREFIX.NAME`` it sets (:meth:`setting`)."""

    def __init__(self, option: str, reason: str, value: object = None, *, param: str | None = None, sep: str = ": "):
        self.option, self.reason, self.value, self.param = option, _one_line(reason), value, param
        self.sep = sep  # " " where the reason reads on from the option ("option --set x given twice")
        super().__init__(self._line())

    def _line(self) -> str:
        shown = self.option if self.value is None else f"{self.option} {self.value}"
        return f"option {shown}{self.sep}{self.reason}"

    @classmethod
    def setting(cls, param: str, reason: str, text: str | None = None, sep: str = ": ") -> "OptionError":
        """``--set PARAM=TEXT`` (``text`` None: the parameter whatever its value)."""
        return cls("--set", reason, param if text is None else f"{param}={text}", param=param, sep=sep)


class ParameterError(PipelineError):
    """A kernel's argument ``name`` it cannot use (``value``, unless the argument as a whole is
    wrong). A kernel knows its own arguments, not the stage or the option they came from: its
    caller says whose they are with :meth:`of`, and then the line names the stage's parameter
    and how to change it (``--set STAGE.PARAM``)."""

    def __init__(self, name: str, reason: str, value: object = _NO_VALUE):
        self.name, self.reason, self.value = name, _one_line(reason), value
        self.stage: str | None = None
        self.param = name
        super().__init__(self._line())

    def _line(self) -> str:
        shown = self.name if self.value is _NO_VALUE else f"{self.name}={self.value}"
        if self.stage is None:
            return f"{shown} {self.reason}"
        return f"stage {self.stage}: {shown} {self.reason} (--set {self.stage}.{self.param})"

    @property
    def option(self) -> str | None:
        """``STAGE.PARAM`` once the caller said whose the argument is."""
        return None if self.stage is None else f"{self.stage}.{self.param}"

    def of(self, stage: str, param: str | None = None) -> "ParameterError":
        """The error as the stage's: its parameter ``param`` (default: the argument's name) of
        ``stage``. An error a caller already claimed is returned as it is."""
        if self.stage is not None:
            return self
        new = copy.copy(self)
        new.stage, new.param = stage, param or self.name
        new.args = (str(new),)
        return new


@contextlib.contextmanager
def parameters_of(stage: str) -> Iterator[None]:
    """Kernel calls whose arguments are ``stage``'s parameters of the same names: a
    :class:`ParameterError` from them is said as the stage's (live mode runs kernels without the
    runner, which says it for the stages it runs)."""
    try:
        yield
    except ParameterError as exc:
        raise exc.of(stage) from None


class ChannelError(PipelineError):
    """A channel of a recording: its ``topic`` and what is wrong with it (``reason``)."""

    kind = "channel"

    def __init__(self, topic: str, reason: str):
        self.topic, self.reason = topic, _one_line(reason)
        super().__init__(self._line())

    def _line(self) -> str:
        return f"{self.kind} {self.topic}: {self.reason}"


class TopicError(ChannelError):
    """A topic of a bag or a live stream (before it is a recording's channel)."""

    kind = "topic"


class SettingError(PipelineError):
    """A session setting: its name (``setting``, None for the settings as a whole) and the
    ``detail`` that follows the name in the line (``": expected a number"``, ``" must be ..."``);
    ``source`` is the file or record it came from (the session file, a recording's metadata)."""

    def __init__(self, setting: str | None, detail: str, source: object = None):
        self.setting, self.detail, self.source = setting, detail, source  # its leading space is the line's
        super().__init__(self._line())

    def _line(self) -> str:
        what = "session settings" if self.setting is None else f"session setting {self.setting!r}"
        return f"{what}{self.detail}" if self.source is None else f"{self.source}: {what}{self.detail}"


class ModelMismatch(PipelineError):
    """A model that does not fit the data it is given (a brace calibration that puts the elbow
    where the model's arm cannot be): the data are read, the model is not theirs."""
