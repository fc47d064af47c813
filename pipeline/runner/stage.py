"""What a stage is: a pure transform between declared channels, with frozen parameters.

A stage module builds one :class:`Stage` and names it ``STAGE``::

    @dataclass(frozen=True)
    class Params:
        cutoff_hz: float = 3.0   # Butterworth cut-off

    def run(ctx: StageContext, params: Params) -> dict[str, Channel]:
        markers = ctx.channels["/markers"]
        ...
        return {"/kinematics/q": q}

    STAGE = Stage(name="kinematics", reads=("/markers",), writes=("/kinematics/q",),
                  params=Params(), run=run)

The runner gives ``run`` the channels it declared, the recording's metadata and a progress
reporter; the stage opens no files and writes nothing itself. Its output must be a function of
those inputs, its parameters and its code (whose digest is part of the provenance).

A stage that declares :class:`Windows` is run over a long recording one window of its clock
channel at a time, so that its memory is bounded by a window, not by the session. It sees the
window's input channels (with ``context_s`` more on either side), :attr:`StageContext.window`,
and :attr:`StageContext.state`, one dict kept from window to window (an activation-dynamics
stage keeps its last solved frame there); what it returns outside the window is dropped. Its
output must not depend on where the windows fall: the runner's tests run such stages in windows
of a few frames and hold the result to a whole-recording run. A channel's attributes are those
the last window returns (where totals over the session belong). Whole or windowed, a stage
also sees each input channel's :class:`Extent` in the recording (how many frames, from when to
when), which a window alone does not show.
"""

from __future__ import annotations

import dataclasses
import hashlib
import inspect
import json
import math
import sys
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Collection, Mapping, Sequence

import numpy as np

from pipeline.runner import codeversion
from pipeline.store.channel import Channel
from pipeline.errors import OptionError, PipelineError
from pipeline.numbers import parse_decimal, parse_int
from pipeline.store.provenance import params_dict


@dataclass(frozen=True)
class Windows:
    """How a stage runs over a long recording.

    Parameters
    ----------
    seconds : float
        Window length in seconds of the clock channel's time.
    context_s : float or callable ``(params, clock rate Hz) -> float``
        Input given beyond each side of the window (what a filter needs); 0 for a stage that
        carries its state instead. A callable for a context that depends on the parameters and
        the data's rate (a filter's reach).
    clock : str or callable ``(present topics, params) -> str``
        The topic whose frames the windows split ("" : the stage's first read); a callable for
        a stage whose source depends on the recording and its parameters.
    """

    seconds: float = 60.0
    context_s: float | Callable[[Any, float], float] = 0.0
    clock: str | Callable[[Collection[str], Any], str] = ""

    def clock_topic(self, stage: "Stage", present: Collection[str]) -> str:
        if callable(self.clock):
            return self.clock(present, stage.params)
        return self.clock or stage.reads[0]

    def context_for(self, params: Any, rate_hz: float) -> float:
        return self.context_s(params, rate_hz) if callable(self.context_s) else self.context_s


@dataclass(frozen=True)
class Extent:
    """A channel's extent in the whole recording: its count of frames, its first and last times
    (ns; None when it has none)."""

    count: int
    start_ns: int | None
    end_ns: int | None

    @classmethod
    def of(cls, ch: Channel) -> "Extent":
        t = ch.log_time_ns
        return cls(len(t), int(t[0]) if len(t) else None, int(t[-1]) if len(t) else None)


@dataclass(frozen=True)
class Window:
    """The part of the recording a windowed stage is computing: ``[start_ns, end_ns)`` of its
    clock (``end_ns`` None: to the end), the ``index``-th window, ``first`` and ``last``, and
    the clock's first frame time of the whole recording (``origin_ns``: what a cadence counts from)."""

    start_ns: int
    end_ns: int | None
    index: int
    first: bool
    last: bool
    origin_ns: int

    @classmethod
    def split(cls, start_ns: int, end_ns: int, seconds: float) -> list["Window"]:
        """Consecutive windows of ``seconds`` over a clock whose frames span ``[start_ns,
        end_ns]``, from its first frame (the last window open at the end)."""
        length = int(round(seconds * 1e9))
        if length <= 0:
            raise PipelineError(f"window length {seconds} s must be positive")
        n = (end_ns - start_ns) // length + 1
        return [cls(start_ns + k * length, None if k == n - 1 else start_ns + (k + 1) * length, k, k == 0, k == n - 1,
                    start_ns) for k in range(n)]

    def own(self, ch: Channel) -> Channel:
        """The channel's messages that belong to this window (the first window also takes what
        comes before the clock's start, the last what comes after its end), without the context."""
        t = ch.log_time_ns
        keep = np.ones(len(t), bool) if self.first else t >= self.start_ns
        if self.end_ns is not None:
            keep &= t < self.end_ns
        if keep.all():
            return ch
        return Channel(ch.topic, ch.schema, ch.names, ch.units, t[keep], ch.values[keep], ch.attrs)


class StageContext:
    """What a running stage may see: its input channels, the recording's metadata, progress;
    for a windowed stage also the window and the state it keeps between windows."""

    def __init__(self, channels: Mapping[str, Channel], meta: Mapping[str, str],
                 progress: Callable[[int, int], None] | None = None,
                 resources: Mapping[str, Any] | None = None,
                 window: Window | None = None, state: dict | None = None,
                 extents: Mapping[str, Extent] | None = None):
        self.channels = channels
        self.meta = meta
        self.resources = resources or {}
        self._progress = progress or (lambda done, total: None)
        self.warnings: list[str] = []
        self.window = window
        self.state: dict = state if state is not None else {}
        self._extents = extents

    def extent(self, topic: str) -> Extent:
        """An input channel's extent in the whole recording (the channel's own when the stage
        runs whole)."""
        if self._extents is not None and topic in self._extents:
            return self._extents[topic]
        if self.window is not None:
            raise PipelineError(f"channel {topic}: no extent given to a windowed stage")
        return Extent.of(self.channels[topic])

    def own(self, topic: str) -> Channel:
        """An input channel's messages in the window being computed, without the context (the
        whole channel when the stage runs whole)."""
        ch = self.channels[topic]
        return ch if self.window is None else self.window.own(ch)

    def progress(self, done: int, total: int) -> None:
        """Report ``done`` of ``total`` units of work (frames, usually)."""
        self._progress(done, total)

    def warn(self, text: str) -> None:
        """Hand a warning to the runner (a stage prints nothing): ``pipeline run`` shows it as
        ``warning: ...``. A stage that warns should also say it in its output's attributes,
        which outlive the run."""
        self.warnings.append(text)


class _Declared:
    """What a stage and a sink share: frozen parameters, a code version, declared inputs."""

    name: str
    params: Any
    version: str
    code_digest: str
    reads: tuple[str, ...]
    optional_reads: tuple[str, ...]

    def _declare(self, kind: str, entry: Callable) -> None:
        frozen = getattr(getattr(self.params, "__dataclass_params__", None), "frozen", False)
        if not (dataclasses.is_dataclass(self.params) and frozen):
            raise TypeError(f"{kind} {self.name}: params must be a frozen dataclass instance")
        hash(self.params)  # frozen and hashable: every field must be hashable too
        if not self.code_digest:
            object.__setattr__(self, "code_digest", _source_digest(entry))

    @property
    def code_version(self) -> str:
        return f"{self.version}+{self.code_digest}"

    @property
    def inputs(self) -> tuple[str, ...]:
        return self.reads + self.optional_reads


@dataclass(frozen=True)
class Stage(_Declared):
    """A registered transform.

    Parameters
    ----------
    name : str
        Stage name used on the command line and in provenance.
    reads : tuple of str
        Topics that must be present in the recording.
    writes : tuple of str
        Topics the stage produces; ``run`` must return exactly these.
    params : frozen dataclass instance
        The default parameters; ``pipeline run --set NAME.FIELD=VALUE`` overrides fields.
    run : callable ``(StageContext, params) -> {topic: Channel}``
    optional_reads : tuple of str
        Topics used when present (e.g. the robot's elbow wrench); their absence is an input too.
    resources : tuple of str
        Derived data the runner provides in ``ctx.resources`` (see :mod:`pipeline.runner.resources`),
        e.g. the strain tables; their keys are inputs too.
    resource_params : tuple of (str, frozen dataclass)
        A resource's parameters for this run (``--set RESOURCE.PARAM=VALUE``), where not its
        defaults.
    applies_when : tuple of str
        Raw topics that make the stage apply: on a recording with none of them the stage is
        skipped (e.g. the robot's forces stage on a motion-capture trial).
    version : str
        Bump to invalidate outputs when behaviour changes in a way the source digest misses.
    windows : Windows, optional
        Run over long recordings in windows (see the module's docstring).
    check : callable ``(present topics, params) -> object``, optional
        Raises a :class:`PipelineError` when the recording lacks what the stage needs with these
        parameters (a stage whose inputs are all optional); the runner calls it before it
        provides any resource, so the error names the missing channel, not a model.
    """

    name: str
    reads: tuple[str, ...]
    writes: tuple[str, ...]
    params: Any
    run: Callable[[StageContext, Any], Mapping[str, Channel]]
    optional_reads: tuple[str, ...] = ()
    resources: tuple[str, ...] = ()
    applies_when: tuple[str, ...] = ()
    version: str = "1"
    description: str = ""
    windows: Windows | None = None
    check: Callable[[Collection[str], Any], object] | None = None
    code_digest: str = field(default="", compare=False)
    resource_params: tuple[tuple[str, Any], ...] = ()

    def __post_init__(self):
        self._declare("stage", self.run)
        hash(self.resource_params)

    def with_overrides(self, overrides: Mapping[str, str]) -> "Stage":
        """A copy whose params have the given fields replaced (values parsed from text)."""
        if not overrides:
            return self
        return dataclasses.replace(self, params=override_params(self.params, overrides, self.name, f"stage {self.name}"))


class RenamedParameter(FutureWarning):
    """A parameter set by its old name (a field's ``renamed_from``): taken, and said once, so
    that a user's scripts keep working while they learn the new name (the CLI prints it as
    ``warning: ...``)."""


def _renamed(params: Any, overrides: Mapping[str, str], prefix: str) -> dict[str, str]:
    """``overrides`` with each old name of a field (its metadata's ``renamed_from``) as the new."""
    new_of = {f.metadata["renamed_from"]: f.name for f in dataclasses.fields(params) if "renamed_from" in f.metadata}
    out = {}
    for key, text in overrides.items():
        if key in new_of:
            new = new_of[key]
            if new in overrides:
                raise OptionError.setting(f"{prefix}.{key}", f"is the old name of {prefix}.{new}, given too: give one")
            warnings.warn(f"option --set {prefix}.{key}: renamed {prefix}.{new} (the old name still works, for now)",
                          RenamedParameter, stacklevel=3)
            key = new
        out[key] = text
    return out


def override_params(params: Any, overrides: Mapping[str, str], prefix: str, owner: str) -> Any:
    """A copy of ``params`` (a frozen dataclass) with the named fields replaced, each value
    parsed from text as its field's type; ``--set PREFIX.NAME=VALUE`` with an unknown NAME is
    an error saying ``owner`` has no such parameter."""
    fields = [f.name for f in dataclasses.fields(params)]
    changes = {}
    for key, text in _renamed(params, overrides, prefix).items():
        if key not in fields:
            raise OptionError.setting(f"{prefix}.{key}", f"{owner} has no parameter {key!r} "
                                                         f"(parameters: {', '.join(fields) or 'none'})")
        changes[key] = _parse_value(prefix, key, text, getattr(params, key), _range(params, prefix, key))
    return dataclasses.replace(params, **changes)


def _source_digest(run: Callable) -> str:
    """Digest of the code behind a stage: its module and every project module it imports,
    transitively (:mod:`pipeline.runner.codeversion`), so editing a helper it uses makes it stale. A
    stage defined outside the project (a test's) is digested by its own module's source."""
    name = getattr(run, "__module__", "")
    if codeversion.is_project_module(name):
        return codeversion.digest(name)
    module = sys.modules.get(name, None)
    try:
        if module is not None and hasattr(module, "__path__"):
            files = sorted(Path(module.__path__[0]).glob("*.py"))
            source = "".join(f"{f.name}\n{f.read_text()}" for f in files)
        elif module is not None:
            source = inspect.getsource(module)
        else:
            source = inspect.getsource(run)
    except (OSError, TypeError):
        source = repr(run)
    return hashlib.sha256(source.encode()).hexdigest()[:16]


# A parameter's range is declared next to it, in its Params dataclass, as field metadata:
#     filter_order: int = field(default=4, metadata={"minimum": 1, "maximum": 8})
# ``minimum`` / ``maximum``: the bounds of a number (of each item of a tuple of numbers);
# ``above``: the minimum itself excluded; ``choices``: the values a string (or each item of a
# tuple of strings) may take; ``length``: how many items a tuple must have. Every number must be
# finite, and one with a range in it (a time constant of 0 divides by 0, a negative weight
# rewards what it should cost, an order of 100000 or a priority of 1000 is a typing mistake).
# ``renamed_from``: the name the field had before, still taken (with a RenamedParameter warning).
RANGE_KEYS = ("minimum", "above", "maximum", "choices", "length")


def _range(params: Any, prefix: str, key: str) -> Mapping[str, Any] | None:
    """A parameter's declared range (its field's metadata), or None for one without."""
    meta = next(f.metadata for f in dataclasses.fields(params) if f.name == key)
    return meta if any(k in meta for k in RANGE_KEYS) else None


def ranges(params: Any, prefix: str) -> dict[str, Mapping[str, Any]]:
    """Every declared range of ``params``' fields, by ``PREFIX.NAME``."""
    found = {f"{prefix}.{f.name}": _range(params, prefix, f.name) for f in dataclasses.fields(params)}
    return {k: v for k, v in found.items() if v is not None}


def _number_in_range(value: object, bounds: Mapping[str, Any] | None) -> str:
    """What is wrong with one number of a parameter ("" when nothing is)."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return f"{json.dumps(value)} is not a number"
    if not math.isfinite(value):
        return f"{value} is not a finite number"
    if bounds is None:
        return ""
    minimum, maximum, above = bounds.get("minimum"), bounds.get("maximum"), bool(bounds.get("above", False))
    if minimum is not None and (value < minimum or (above and value == minimum)):
        return f"{_shown(value)} is not {'above' if above else 'at least'} {_shown(minimum)}" + _span(bounds)
    if maximum is not None and value > maximum:
        return f"{_shown(value)} is above the maximum {_shown(maximum)}" + _span(bounds)
    return ""


def _shown(x: float) -> str:
    """A number as the user would write it: a whole one in full, another in %g."""
    return str(x) if isinstance(x, int) else f"{x:g}"


def _span(bounds: Mapping[str, Any]) -> str:
    """`` (expected MIN..MAX)`` for a range with both ends, else ""."""
    minimum, maximum = bounds.get("minimum"), bounds.get("maximum")
    if minimum is None or maximum is None:
        return ""
    return f" (expected {'above ' if bounds.get('above') else ''}{_shown(minimum)} to {_shown(maximum)})"


def _choice(key: str, value: str, bounds: Mapping[str, Any] | None) -> str:
    """What is wrong with a string parameter's value ("" when nothing is)."""
    choices = (bounds or {}).get("choices")
    if choices and value not in choices:
        return f"unknown {key} {value!r} (one of {', '.join(choices)})"
    return ""


def _parse_value(stage: str, key: str, text: str, current: Any, bounds: Mapping[str, Any] | None = None) -> Any:
    shown = text if len(text) <= 60 else text[:60] + "..."

    def where(reason: str) -> OptionError:
        return OptionError.setting(f"{stage}.{key}", reason, shown)

    try:
        if isinstance(current, bool):
            lowered = text.strip().lower()
            if lowered not in ("true", "false", "1", "0", "yes", "no", "on", "off"):
                raise ValueError
            return lowered in ("true", "1", "yes", "on")
        if isinstance(current, (int, float)):
            value: Any = parse_int(text) if isinstance(current, int) else parse_decimal(text)
            wrong = _number_in_range(value, bounds)
            if wrong:
                raise where(wrong)
            return value
        if isinstance(current, str):
            wrong = _choice(key, text, bounds)
            if wrong:
                raise where(wrong)
            return text
        if isinstance(current, tuple):
            value = _json(where, text, current)
            value = tuple(value) if isinstance(value, list) else (value,)
            return _tuple_like(where, key, value, current, bounds)
        if current is None:
            return _json(where, text, current)
    except ValueError:
        # The type's name, as the message has always said it, and what it means.
        kind = {int: "an int (a whole number)", float: "a float (a number)"}.get(type(current),
                                                                                f"a {type(current).__name__}")
        raise where(f"expected {kind}") from None
    raise where(f"parameters of type {type(current).__name__} cannot be set from the command line")


def _json(where: Callable[[str], OptionError], text: str, current: Any) -> Any:
    """A --set value written as JSON; nesting deep enough to exhaust the parser's stack is not
    a list of numbers (or of strings) either."""
    try:
        return json.loads(text)
    except RecursionError:
        kind = "strings" if current and all(isinstance(x, str) for x in current) else "numbers"
        raise where(f"expected a list of {kind} (not nested lists)") from None


def _tuple_like(where: Callable[[str], OptionError], key: str, value: tuple, current: tuple,
                bounds: Mapping[str, Any] | None) -> tuple:
    """A tuple parameter's new value, its items of the default's kind: finite numbers (in the
    parameter's range) for a tuple of numbers, strings (of its choices) for one of strings, as
    many as its declared length."""
    length = (bounds or {}).get("length")
    if length is not None and len(value) != length:
        raise where(f"expected a list of {length} values, got {len(value)}")
    if current and all(isinstance(x, str) for x in current):
        if not all(isinstance(x, str) for x in value):
            raise where("expected a list of strings")
        for x in value:
            wrong = _choice(key, x, bounds)
            if wrong:
                raise where(wrong)
        return value
    if current and all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in current):
        for x in value:
            wrong = _number_in_range(x, bounds)
            if wrong:
                raise where(wrong)
        return tuple(float(x) for x in value)
    return value


class SinkContext:
    """What a running sink may see: the recording's channels, read through the runner (each
    decoded once per run), its metadata and the resources it declared."""

    def __init__(self, read: Callable[[str, int | None, int | None], Channel], info: Callable[[str], Any],
                 topics: Sequence[str], meta: Mapping[str, str], recording_path: Path,
                 metadata_digest: str, resources: Mapping[str, Any] | None = None,
                 progress: Callable[[int, int], None] | None = None):
        self._read = read
        self.info = info  # topic -> the recording's ChannelInfo (count, start_ns, end_ns, ...)
        self.topics = tuple(topics)  # the declared inputs present in the recording
        self.meta = meta
        self.recording_path = recording_path  # for names shown to the user, never opened by the sink
        self.metadata_digest = metadata_digest
        self.resources = resources or {}
        self._progress = progress or (lambda done, total: None)

    def read(self, topic: str, start_ns: int | None = None, end_ns: int | None = None) -> Channel:
        """A declared input channel, or its messages in ``[start_ns, end_ns)``."""
        if topic not in self.topics:
            raise PipelineError(f"sink reads channel {topic}, which it did not declare or the recording lacks")
        return self._read(topic, start_ns, end_ns)

    def progress(self, done: int, total: int) -> None:
        self._progress(done, total)


@dataclass(frozen=True)
class Sink(_Declared):
    """A view of a recording written to a file (the Rerun view): like a stage it declares what
    it reads and its parameters, and its provenance decides whether the file is fresh; unlike a
    stage it appends nothing to the recording.

    ``write(ctx, params, out)`` writes ``out`` (atomically) and returns a summary for the user.
    ``requires``: the topic whose absence makes the sink not apply (nothing to view).
    """

    name: str
    reads: tuple[str, ...]
    params: Any
    write: Callable[[SinkContext, Any, Path], Any]
    optional_reads: tuple[str, ...] = ()
    resources: tuple[str, ...] = ()
    requires: str = ""
    version: str = "1"
    description: str = ""
    code_digest: str = field(default="", compare=False)

    def __post_init__(self):
        self._declare("sink", self.write)
