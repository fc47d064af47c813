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
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Collection, Mapping, Sequence

import numpy as np

from pipeline.runner import codeversion
from pipeline.store.channel import Channel
from pipeline.errors import PipelineError
from pipeline.runner.live_step import Live
from pipeline.runner.parameters import override_params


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
    live : Live, optional
        The stage's per-frame step for live mode (:mod:`pipeline.runner.live_step`).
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
    live: Live | None = None

    def __post_init__(self):
        self._declare("stage", self.run)
        hash(self.resource_params)

    def with_overrides(self, overrides: Mapping[str, str]) -> "Stage":
        """A copy whose params have the given fields replaced (values parsed from text)."""
        if not overrides:
            return self
        return dataclasses.replace(self, params=override_params(self.params, overrides, self.name, f"stage {self.name}"))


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
