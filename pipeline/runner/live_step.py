"""How a stage runs live: its per-frame step, declared beside its windowed ``run``.

A stage that can run live gives its :class:`~pipeline.runner.stage.Stage` a :class:`Live`::

    def build_live(ctx: LiveContext, params: Params) -> Step:
        return EffortStep(ctx, params)          # built once, before the stream

    STAGE = Stage(name="effort", ..., run=run,
                  live=Live(build=build_live, channels=live_channels))

Live mode (:mod:`pipeline.live.engine`) composes the registry's live stages in pipeline order,
as the offline runner composes their ``run``: each frame goes through the steps of the stages
that run in the frame loop, and the results of those that run in the recorder (``process=
"recorder"``: the maps, which need a whole batch of frames and the other core) are computed
there. A step reads its inputs from, and writes its outputs to, :attr:`LiveFrame.values`, keyed
by the catalogue's (offline) topic; what it writes is recorded under ``/live`` with the
attributes its ``channels`` gives (:func:`channels` lists them for a run). Nothing else in live
mode knows a stage by name: a new stage is its kernel, its stage module and its catalogue entry.

Live mode's own parameter defaults (a causal estimator where offline filters zero-phase) are
data on the declaration (``defaults``), applied under the run's ``--set``; ``needs`` says what a
live run requires of the parameters (an option error naming the setting).
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass
from typing import Any, Callable, Mapping, Sequence

import numpy as np

from pipeline.catalogue import ChannelSpec
from pipeline.errors import PipelineError

FRAME, RECORDER = "frame", "recorder"


@dataclass(frozen=True)
class LiveChannel:
    """One channel a live step fills: its catalogue entry (recorded under ``/live``), the
    attributes of this run, and the names and units where the entry leaves them to the model."""

    spec: ChannelSpec
    attrs: Mapping[str, str]
    names: Sequence[str] | None = None
    units: Sequence[str] | str | None = None
    grid_shape: tuple[int, int] | None = None  # a map channel's (plane_elv, shoulder_elv) nodes


@dataclass(frozen=True)
class Live:
    """A stage's live step.

    Parameters
    ----------
    build : callable ``(LiveContext, params) -> Step``
        Builds the step once, before the stream, from the resources and the parameters.
    channels : callable ``(LiveContext, params, rate_hz) -> list of LiveChannel``
        What the step's outputs fill, in writing order, with this run's attributes (called
        where the recording is opened, once the stream's rate is known).
    defaults : tuple of (field, value)
        Live mode's defaults for the stage's parameters, where they differ from offline's.
    needs : callable ``(params) -> None``, optional
        Raises an :class:`~pipeline.errors.OptionError` when live mode cannot run these
        parameters.
    process : ``"frame"`` or ``"recorder"``
        Where the step runs: the frame loop (one frame at a time, in order) or the recorder
        process (batches of frames, off the loop's core).
    every_frame : bool
        The step runs on a frame whose solve is skipped too (an estimator needs every sample);
        otherwise such a frame calls its ``skip``.
    opt_in : bool
        Live mode runs the step only when the run asks for the stage by name (``pipeline live
        --guide record`` for the guidance); offline the stage runs as every other.
    """

    build: Callable[["LiveContext", Any], Any]
    channels: Callable[["LiveContext", Any, float], list[LiveChannel]]
    defaults: tuple[tuple[str, Any], ...] = ()
    needs: Callable[[Any], None] | None = None
    process: str = FRAME
    every_frame: bool = False
    opt_in: bool = False

    def __post_init__(self) -> None:
        if self.process not in (FRAME, RECORDER):
            raise ValueError(f"Live.process must be {FRAME!r} or {RECORDER!r}, not {self.process!r}")

    def live_params(self, params: Any) -> Any:
        """``params`` with live mode's defaults (the stage's defaults as offline otherwise)."""
        return dataclasses.replace(params, **dict(self.defaults)) if self.defaults else params


class LiveContext:
    """What a live step is built from: the recording's metadata, the resources (each built once
    per process), live mode's own settings, and what earlier steps offer later ones
    (``shared``: e.g. the kinematics' estimator, whose prediction of the next frame the muscle
    solve builds its matrices at)."""

    def __init__(self, meta: Mapping[str, str], provide: Callable[..., Any], options: Any,
                 resource_params: Mapping[str, Any] | None = None):
        self.meta = meta
        self._provide = provide
        self.options = options  # live mode's settings (pipeline.live.engine.LiveParams)
        self.resource_params = dict(resource_params or {})
        self.shared: dict[str, Any] = {}
        # The channels the earlier steps fill, as recorded (catalogue topic -> (names, attrs)):
        # a later step takes the names and attributes of its inputs from here, offline's way.
        self.recorded: dict[str, tuple[tuple[str, ...], Mapping[str, str]]] = {}

    def names(self, topic: str) -> tuple[str, ...]:
        """The names of an earlier step's output channel (its model's coordinates, muscles)."""
        return self._recorded(topic)[0]

    def attrs(self, topic: str) -> Mapping[str, str]:
        """The attributes of an earlier step's output channel, as recorded."""
        return self._recorded(topic)[1]

    def _recorded(self, topic: str) -> tuple[tuple[str, ...], Mapping[str, str]]:
        if topic not in self.recorded:
            raise PipelineError(f"live mode: no live step before this one fills channel {topic}")
        return self.recorded[topic]

    def resource(self, name: str) -> Any:
        """A resource of :mod:`pipeline.runner.resources`, with this run's parameters."""
        return self._provide(name, self.meta, params=self.resource_params.get(name))


class LiveFrame:
    """One frame on its way through the steps. One object serves every frame (no allocation per
    frame but the output rows); ``values`` maps a catalogue topic to this frame's row."""

    def __init__(self, n_marks: int):
        self.t_s = 0.0
        self.joints: np.ndarray = np.zeros(0)
        self.wrench: np.ndarray | None = None
        self.torque: np.ndarray | None = None
        self.solve = True
        self.predict_next = True
        self.waited_ms = 0.0
        self.values: dict[str, np.ndarray] = {}
        self.scratch: dict[str, Any] = {}  # what a step hands the later ones within a frame (the flange's pose)
        self.ahead = False  # matrices built ahead from the predicted pose
        self.helper_late = False
        self.solved = False
        self.prediction_error = float("nan")
        # Monotonic ns at the frame's start and at the end of each phase (the steps' phases in
        # order); a list of ints: no allocation per mark.
        self.marks = [0] * (n_marks + 1)
        self.mark_index = 0

    def start(self, t_s: float, joints: np.ndarray, wrench: np.ndarray | None, torque: np.ndarray | None,
              solve: bool, predict_next: bool, waited_ms: float) -> None:
        self.t_s, self.joints, self.wrench, self.torque = t_s, joints, wrench, torque
        self.solve, self.predict_next, self.waited_ms = solve, predict_next, waited_ms
        self.values.clear()  # what the frame hands on is a copy (LiveEngine.frame)
        self.ahead = self.helper_late = self.solved = False
        self.prediction_error = float("nan")
        self.mark_index = 0
        self.marks[0] = time.monotonic_ns()

    def mark(self) -> None:
        """The end of one of the running step's phases."""
        self.mark_index += 1
        self.marks[self.mark_index] = time.monotonic_ns()

    def marks_to(self, index: int) -> None:
        """Phases up to ``index`` not marked (a step that returned early, or was skipped) took no time."""
        marks, i = self.marks, self.mark_index
        while i < index:
            i += 1
            marks[i] = marks[i - 1]
        self.mark_index = index


class Step:
    """The hooks a live step may have, each doing nothing here. The step itself is its
    ``__call__``: ``(frame: LiveFrame) -> None`` in the frame loop, ``(batch: LiveBatch) ->
    Messages`` in the recorder."""

    phases: tuple[str, ...] = ()  # where its time goes, in order (each ends with ``frame.mark()``)

    def skip(self, frame: LiveFrame) -> None:
        """A frame whose solve is skipped (the loop fell behind): the step's rows, unsolved."""

    def design(self, rate_hz: float) -> None:
        """The stream's rate is known (filters are designed for it); the state starts afresh."""

    def present(self, topics: frozenset[str]) -> None:
        """The raw topics the source has (a step that chooses among them chooses here)."""

    def warm_up(self) -> None:
        """Pay before the stream what the first frame would (first solves, tables' splines)."""

    def restart(self) -> None:
        """A gap in the stream: state of another time is dropped."""

    def forget(self) -> None:
        """After a rehearsal: everything it learnt is forgotten."""

    def provenance(self) -> dict[str, Any]:
        """What the live recording's parameters add for this step (beyond the stage's params)."""
        return {}

    def close(self) -> None:
        """Stop what the step started (a helper process)."""


class LiveBatch:
    """Frames for a step that runs in the recorder: their times (ns from the recording's start)
    and, per catalogue topic the frame steps filled, one row per frame."""

    def __init__(self, log_time_ns: np.ndarray, values: Mapping[str, np.ndarray]):
        self.log_time_ns = log_time_ns
        self.values = values


# What a recorder step returns: per catalogue topic, its messages' times (ns) and rows.
Messages = dict[str, tuple[np.ndarray, np.ndarray]]
