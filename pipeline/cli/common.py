"""What every command module of the CLI shares: the two consoles, the progress display, the
argument parser that keeps usage errors to one line, where recordings are by default, and the
error handling that turns every failure into one line and an exit code.

Data goes to stdout (``out``, :func:`print_json`), progress and status to stderr (``err``).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
import warnings
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, NoReturn, Sequence

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

from pipeline.models import data
from pipeline.errors import FileError, OptionError, PipelineError
from pipeline.numbers import NotANumber, parse_float, parse_int

if TYPE_CHECKING:
    from pipeline.robot.session import Session

# Where `pipeline run` with no recording, and `pipeline ingest` without --out, put recordings
# (the help texts show it; commands take it from default_recordings(), which checks it).
RECORDINGS_ENV = "PIPELINE_RECORDINGS"
REPO_RECORDINGS = data.REPO_ROOT / "recordings" / "seth2019"
DEFAULT_RECORDINGS = Path(os.environ.get(RECORDINGS_ENV) or REPO_RECORDINGS)
DEFAULT_TRIAL = "ABD01"
# Where robot sessions go (simulated bags, ingested ROS 2 recordings) unless --out says otherwise.
ROBOT_RECORDINGS = Path("recordings/robot")

# What each command module's ``register`` receives: the subparsers of its parent command.
Subparsers = argparse._SubParsersAction


def _console(stderr: bool) -> Console:
    # Off a terminal (CI logs, pipes) rich would wrap at 80 columns: errors must stay one line
    # and tables readable, so give it room and let long lines be long.
    probe = Console(stderr=stderr)
    width = None if probe.is_terminal else 200
    return Console(stderr=stderr, highlight=False, soft_wrap=True, width=width)


err = _console(stderr=True)
out = _console(stderr=False)


class Parser(argparse.ArgumentParser):
    """argparse, but a usage error is one line and exit code 2 like every other error."""

    def error(self, message: str) -> NoReturn:  # noqa: D401 - argparse API
        err.print(f"error: {self.prog}: {message} (see `{self.prog} --help`)", markup=False)
        raise SystemExit(2)


# Option value types: argparse turns their ArgumentTypeError into the parser's one-line usage
# error naming the option (`argument --duration: nan is not a finite number`).

def _float(text: str) -> float:
    try:
        return parse_float(text)
    except NotANumber as wrong:
        raise argparse.ArgumentTypeError(f"{text!r} {wrong}") from None


def _int(text: str) -> int:
    try:
        return parse_int(text)
    except NotANumber as wrong:
        raise argparse.ArgumentTypeError(f"{text!r} {wrong}") from None


def finite(text: str) -> float:
    """A finite number (no nan, no inf)."""
    return _float(text)


def _at_least_zero(value, text: str, above: bool):
    if above and value <= 0:
        raise argparse.ArgumentTypeError(f"{text} is not above 0")
    if value < 0:
        raise argparse.ArgumentTypeError(f"{text} is negative")
    return value


def positive(text: str) -> float:
    """A finite number above 0."""
    return _at_least_zero(_float(text), text, above=True)


def non_negative(text: str) -> float:
    """A finite number of at least 0."""
    return _at_least_zero(_float(text), text, above=False)


def positive_int(text: str) -> int:
    """A whole number above 0."""
    return _at_least_zero(_int(text), text, above=True)


def non_negative_int(text: str) -> int:
    """A whole number of at least 0 (a seed, a count that may be none)."""
    return _at_least_zero(_int(text), text, above=False)


def between(minimum: float, maximum: float, *, above: bool = False, unit: str = "",
            integer: bool = False, zero: bool = False) -> Callable[[str], float]:
    """An option value type: a finite number in ``[minimum, maximum]`` (``above``: the minimum
    itself excluded; ``zero``: 0 allowed too, as "off" or "none"), whole with ``integer``. The
    bounds are physical or practical limits (a rate no device has, a duration no memory holds
    are typing mistakes), named with ``unit`` in the parser's one-line error."""
    low = "above" if above else "at least"
    what = f"{low} {minimum:g} and at most {maximum:g}{' ' + unit if unit else ''}"
    if zero:
        what = f"0 or {what}"

    def check(text: str) -> float:
        value = _int(text) if integer else _float(text)
        if zero and value == 0:
            return value
        if value < minimum or (above and value == minimum):
            raise argparse.ArgumentTypeError(f"{text} is not {low} {minimum:g} (expected {what})")
        if value > maximum:
            raise argparse.ArgumentTypeError(f"{text} is above the maximum {maximum:g} (expected {what})")
        return value

    check.__name__ = "int" if integer else "float"
    return check


def group(sub: Subparsers, name: str, help_text: str, dest: str) -> Subparsers:
    """A command with subcommands of its own (``pipeline validate ik``, ...); ``dest`` names
    the chosen subcommand in the parsed arguments."""
    parser = sub.add_parser(name, help=help_text)
    return parser.add_subparsers(dest=dest, required=True, parser_class=Parser)


LOG_PROGRESS_S = 10.0  # how often long work reaches a log (stderr not a terminal)


class LogProgress(Progress):
    """Progress for a log (stderr not a terminal): no bar, but for work that lasts, a line every
    ``LOG_PROGRESS_S`` (the first that long after the task began) and one when it is done, so
    that piped or logged long work (``maps build | tee``) is never silent for long. Work done
    sooner says nothing: a command that fails at once still writes its one line."""

    def __init__(self, *columns: Any, **kwargs: Any):
        super().__init__(*columns, **{**kwargs, "disable": True})
        self._logged: dict[Any, float] = {}  # task -> when it was last logged (inf: its end was)

    def _log(self, task_id: Any) -> None:
        with self._lock:
            task = self._tasks.get(task_id)
        if task is None or not task.description or task.start_time is None:
            return
        now = self.get_time()
        last = self._logged.get(task_id)
        done = task.total is not None and task.completed >= task.total
        if last == math.inf or (last is None and now - task.start_time < LOG_PROGRESS_S):
            return
        if not done and last is not None and now - last < LOG_PROGRESS_S:
            return
        self._logged[task_id] = math.inf if done else now
        count = f"{task.completed:g}" + (f"/{task.total:g}" if task.total else "")
        percent = f" ({100 * task.completed / task.total:.0f} %)" if task.total else ""
        left = f", about {task.time_remaining:.0f} s left" if task.time_remaining is not None and not done else ""
        self.console.print(f"{task.description}: {count}{percent} in {now - task.start_time:.0f} s{left}"
                           + (", done" if done else ""), markup=False, highlight=False)

    def update(self, task_id: Any, *args: Any, **kwargs: Any) -> None:
        super().update(task_id, *args, **kwargs)
        self._log(task_id)

    def advance(self, task_id: Any, advance: float = 1) -> None:
        super().advance(task_id, advance)
        self._log(task_id)


def progress() -> Progress:
    """The progress display on stderr: bars on a terminal (or with $PIPELINE_PROGRESS set), with
    the time left where the total is known; else a line now and then (:class:`LogProgress`)."""
    columns = (TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
               TextColumn("eta"), TimeRemainingColumn())
    if not err.is_terminal and not os.environ.get("PIPELINE_PROGRESS"):
        return LogProgress(*columns, console=err, transient=False)
    return Progress(*columns, console=err, transient=False)


def print_json(value: Any) -> None:
    print(json.dumps(value, indent=2))


def recordings(args_paths: Sequence[str]) -> list[Path]:
    """The recordings a command was given: files as they are, folders as their .mcap files."""
    from pipeline.sources import bag_storage

    paths: list[Path] = []
    for item in args_paths:
        p = Path(item)
        if bag_storage.is_bag(p):
            raise bag_storage.ingest_first(p)
        if p.is_dir():
            found = sorted(p.glob("*.mcap"))
            if not found:
                raise FileError(p, "folder holds no .mcap recordings")
            paths += found
        elif p.exists():
            paths.append(p)
        else:
            raise FileError(p, "no such recording")
    return paths


def recordings_folder(option: str | None, name: str = "--recordings") -> Path:
    """``--recordings DIR`` (or ``--out DIR``, ``name`` saying which), else the default
    recordings folder; a file there, or on the way to it, is the error naming the option
    (recordings are written into it)."""
    from pipeline.cli.outputs import folder_target

    return folder_target(name, option) if option else default_recordings()


def default_recordings() -> Path:
    """The recordings folder when no option names one: ``$PIPELINE_RECORDINGS``, else the
    repository's ``recordings/seth2019``. Commands read and write recordings there, so a value
    that is no folder this user can use is the error naming the variable, before any work
    (the system's own error would name neither the variable nor what is wrong with it)."""
    value = os.environ.get(RECORDINGS_ENV)
    if not value:
        return REPO_RECORDINGS
    folder = Path(value)
    try:
        wrong = _unusable_folder(folder)
    except OSError as exc:  # a folder on the way this user may not look into
        wrong = f"cannot be looked up ({exc.strerror})"
    if wrong:
        raise PipelineError(f"${RECORDINGS_ENV}={value}: {wrong} (it names the folder recordings are kept in; "
                            f"unset, they are kept in {REPO_RECORDINGS})")
    return folder


def _unusable_folder(folder: Path) -> str:
    """What makes ``folder`` unusable for reading and writing recordings ("" when nothing does):
    a file or a dangling link there or on the way to it, or no permission to write where it is
    or is to be made."""
    for p in [*reversed(folder.parents), folder]:
        at = "" if p == folder else f"{p} on the way "
        if p.is_symlink() and not p.exists():
            return f"{at}is a symbolic link to nothing (dangling, or a loop)"
        if p.exists() and not p.is_dir():
            return f"{at}is a file, not a folder"
        if not p.exists():  # made by the first recording written
            parent = p.parent
            if not os.access(parent, os.W_OK | os.X_OK):
                return f"does not exist, and {parent} is not a folder this user may write in"
            return ""
    if not os.access(folder, os.R_OK | os.W_OK | os.X_OK):
        return "is a folder this user may not read and write"
    return ""


def ensure_default_recording() -> Path:
    """The default trial's recording, ingested first when it is missing."""
    from pipeline.sources import seth2019

    folder = default_recordings()
    path = folder / f"{DEFAULT_TRIAL}.mcap"
    if not path.exists():
        err.print(f"ingesting the default trial {DEFAULT_TRIAL} into {path}")
        seth2019.ingest(DEFAULT_TRIAL, folder)
    return path


def session_config(path: str | None) -> Session | None:
    """``--config SESSION.toml`` as a robot :class:`~pipeline.robot.session.Session`, or None."""
    from pipeline.robot.session import Session

    return Session.from_toml(path) if path else None


def session(args: argparse.Namespace) -> Session:
    """``--config``'s session, or the built-in one."""
    from pipeline.robot.session import Session

    return Session.from_toml(args.config) if getattr(args, "config", None) else Session()


LOG_NAME = "pipeline.log"


def log_warnings() -> Path:
    """Send Python's warnings (numpy's floating-point ones, a library's deprecation) to the
    project's log (``pipeline.log`` in the cache folder, made at the first one) instead of the
    terminal: a command's output is its data, its progress and at most one error line. An option
    given by its old name is the one said on the terminal (``warning: ...``, one line). With
    $PIPELINE_DEBUG set they are shown as they come. Returns the log's path."""
    path = data.cache_dir() / LOG_NAME
    if os.environ.get("PIPELINE_DEBUG"):
        return path

    def to_log(message, category, filename, lineno, file=None, line=None) -> None:
        from pipeline.runner.parameters import RenamedParameter

        if issubclass(category, RenamedParameter):  # the user's own option: said to them, not the log
            err.print(f"warning: {message}", markup=False)
            return
        text = warnings.formatwarning(message, category, filename, lineno, line)
        stamp = time.strftime("%Y-%m-%dT%H:%M:%S")
        try:  # a log that cannot be written is dropped: a warning never becomes a failure
            path.parent.mkdir(parents=True, exist_ok=True)
            with open(path, "a", encoding="utf-8") as f:
                f.write(f"{stamp} {' '.join(text.split())}\n")
        except OSError:
            pass

    warnings.showwarning = to_log
    return path


def dispatch(func: Callable[[argparse.Namespace], int | None], args: argparse.Namespace) -> int:
    """Run a command: a user error is one line and exit code 2, an interrupt 130, a bug one line
    and exit code 1 (its traceback with $PIPELINE_DEBUG set). Warnings go to the log."""
    log_warnings()
    try:
        return int(func(args) or 0)
    except PipelineError as exc:
        err.print(f"error: {exc}", markup=False)
        return exc.exit_code
    except KeyboardInterrupt:
        err.print("interrupted: recordings are left as they were before the interrupted write")
        return 130
    except BrokenPipeError:
        # The reader went away (``pipeline stages --json | head``): nothing wrong to say. Quiet,
        # with the status of a tool the pipe's signal ends (128 + SIGPIPE); stdout is pointed
        # at /dev/null so that the interpreter's final flush does not raise again.
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 141
    except OSError as exc:
        if exc.filename is None or os.environ.get("PIPELINE_DEBUG"):
            return _internal(exc)
        # A path the system would not create, read or write (permissions, a full disk, a name
        # too long, /proc): the path and the system's reason. Writers leave nothing behind.
        err.print(f"error: {exc.filename}: {exc.strerror or exc}", markup=False)
        return 2
    except Exception as exc:  # a bug, not bad input: still one line unless asked for more
        return _internal(exc)


def _internal(exc: Exception) -> int:
    if os.environ.get("PIPELINE_DEBUG"):
        raise exc
    first = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
    err.print(f"internal error: {type(exc).__name__}: {first} (set PIPELINE_DEBUG=1 for the traceback)", markup=False)
    return 1


def add_threshold(p: argparse.ArgumentParser) -> None:
    p.add_argument("--threshold", action="append", metavar="[NAME=]PCT",
                   help="a strain threshold, %%: NAME=PCT for a muscle or element (Supraspinatus_A=3, Infraspinatus=4), "
                        "PCT alone for every other element (repeatable; over the session's safety profile)")


def threshold_settings(items: Sequence[str] | None, settings: Sequence[str]) -> list[str]:
    """``--threshold [NAME=]PCT`` options as the safety profile's ``--set`` settings, appended
    to ``settings``: by a muscle's or an element's name, never by a position in a list."""
    from pipeline.catalogue import RC_ELEMENTS
    from pipeline.safety import MUSCLES

    if not items:
        return list(settings)
    keys = {item.partition("=")[0].strip() for item in settings}
    for key in ("safety.threshold_pct", "safety.thresholds_pct"):
        if key in keys:
            raise OptionError("--threshold", f"give it or --set {key}, not both (they set the same thresholds)")
    every, named = None, {}
    for item in items:
        name, sep, text = item.rpartition("=")
        try:
            value = float(text)
        except ValueError:
            raise OptionError("--threshold", "expected [NAME=]PCT, PCT a number (percent strain)", item) from None
        if not (math.isfinite(value) and 0 < value <= 100):
            raise OptionError("--threshold", "must be above 0 and at most 100 %", item)
        if not sep:
            if every is not None:
                raise OptionError("--threshold", f"a threshold for every element given twice ({every:g} and {value:g})", item)
            every = value
            continue
        if name not in RC_ELEMENTS and name not in MUSCLES:
            raise OptionError("--threshold", f"{name!r} is no rotator-cuff muscle ({', '.join(MUSCLES)}) or element "
                                             f"({', '.join(RC_ELEMENTS)})", item)
        if name in named:
            raise OptionError("--threshold", f"{name} given twice", item)
        named[name] = value
    out = list(settings)
    if every is not None:
        out.append(f"safety.threshold_pct={every:g}")
    if named:
        out.append(f"safety.thresholds_pct={json.dumps(named)}")
    return out
