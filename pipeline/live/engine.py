"""One live frame: the registered stages' own live steps, run causally, in this process and one
helper process.

A frame is one joint-angle sample of the robot, at the stream's own rate (recognised from its
stamps, :mod:`pipeline.robot.rate`: 100 Hz by the stack's default, 200, 500 or 1000 Hz as
configured). Live mode composes the registry as the offline runner does: every stage that
declares a live step (:class:`pipeline.runner.live_step.Live`) takes part, in pipeline order,
with live mode's defaults for its parameters (declared on the stage) under the run's ``--set``.
Today that is, for each frame:

1. ``kinematics``: the robot's joints to the model's coordinates, and the low-delay Kalman
   estimator (or the causal Butterworth);
2. ``forces``: the elbow wrench from the frame's latest force sample, filtered causally;
3. ``rmr``: the muscle solve, its matrices built ahead at the estimator's prediction of the
   frame by a helper process (the stage's live step says how, and what it checks);
4. ``strain``: tendon strain from the strain tables;
5. ``guidance`` (opt-in: ``pipeline live --guide record|advise|wrench``): each tendon's margin,
   zone and time to its threshold, the way back and the restoring force (sent to the robot by
   :mod:`pipeline.live.commands`);

and, in the recorder process, ``maps``: the pose on its map, the maps at their cadence, the
threshold crossings (:mod:`pipeline.live.delivery`).

A *skipped* frame (the loop falls behind) runs only the steps that need every sample
(``every_frame``: the estimators); the others write their rows unsolved (the next solved frame's
activation bounds span the gap). The models and tables come from
:mod:`pipeline.runner.resources`, provided once per process.
"""

from __future__ import annotations

import dataclasses
import threading
from dataclasses import dataclass, field
from typing import Any, Mapping, Sequence

import numpy as np

from pipeline import catalogue
from pipeline.catalogue import ChannelSpec
from pipeline.errors import PipelineError, parameters_of
from pipeline.runner import resources
from pipeline.runner.live_step import FRAME, RECORDER, LiveContext, LiveFrame
from pipeline.runner.run import order
from pipeline.runner.stage import Stage

from pipeline.live.latency import LatencyStats
from pipeline.live.outputs import FrameOutputs

PHASE_MAX_MS = 100.0  # a phase's histogram (0.01 ms bins, 80 kB): longer phases fall in its last bin

@dataclass(frozen=True)
class LiveParams:
    """How live mode runs (``--set live.NAME=VALUE``)."""

    # the robot's rate as configured, a check (2 %) of its stamps' rate; 0: the stamps'. Hz, at most
    # 10 kHz (the stack runs 100 to 1000 Hz)
    rate_hz: float = field(default=0.0, metadata={"minimum": 0, "maximum": 10_000.0})
    # The lag budget: past it a frame waiting behind newer ones skips its solve. After a hold of H
    # ms the longest-waiting frame has waited H plus the frame in progress (up to ~8 ms: helper
    # deadline, matrices here, solve): 192-208 ms measured for H = 200 at 100 and 200 Hz.
    # At most 1e9 ms: "never skip" (a replay that solves every frame).
    max_lag_ms: float = field(default=250.0, metadata={"minimum": 0, "above": True, "maximum": 1e9})
    # bounded queue, s of frames at the stream's rate; beyond it the oldest are dropped
    queue_s: float = field(default=2.0, metadata={"minimum": 0, "above": True, "maximum": 3600.0})
    # the bound in frames instead (0: queue_s at the stream's rate); 1e7 is close to 3 h at 1 kHz
    queue_frames: int = field(default=0, metadata={"minimum": 0, "maximum": 10_000_000})
    # wait this long for the wrench sample of a frame's own stamp
    wrench_wait_ms: float = field(default=1.0, metadata={"minimum": 0, "maximum": 1000.0})
    stall_s: float = field(default=0.5, metadata={"minimum": 0, "above": True, "maximum": 3600.0})  # a source silent this long is reported
    # the live MCAP's chunks are flushed at least this often (wall clock)
    flush_s: float = field(default=0.5, metadata={"minimum": 0, "above": True, "maximum": 3600.0})
    view_hz: float = field(default=20.0, metadata={"minimum": 0, "above": True, "maximum": 1000.0})  # 3-D scene and maps in the live viewer
    # 1: matrices built ahead from the predicted pose by a helper process; 0: per frame, here. The
    # engine has one helper: a larger number would be taken as 1 without saying so.
    workers: int = field(default=1, metadata={"minimum": 0, "maximum": 1})
    # Predicted pose this close (and its speeds 300x this, rad/s): the matrices built for it are
    # used. The Kalman estimator's prediction is its a-priori state, which the sample then corrects
    # by about the encoders' noise: p50 3e-5 rad (speeds 2e-3 rad/s), which moves activations by
    # p50 3e-5 (the matrices are smooth in the pose). 5e-4 rad is 10 sigma of that noise: only a
    # surprise (a restart, a knock) has its matrices built afresh. The Butterworth's predictions
    # are off by 1e-8 rad at most.
    prediction_tol_rad: float = field(default=5e-4, metadata={"minimum": 0, "maximum": 3.1416})  # at most pi
    # the helper's matrices not in this long after they were asked for: built here
    helper_deadline_ms: float = field(default=4.0, metadata={"minimum": 0, "above": True, "maximum": 1000.0})
    pin_cpus: bool = True  # frame loop alone on one core, helper and recorder on the others (Linux)
    # the recorder yields its core to the helper (it buffers; the helper is on the clock); a nice value
    recorder_nice: int = field(default=10, metadata={"minimum": -20, "maximum": 19})
    # the recorder handles what has come in at most this often (0: each batch at once)
    recorder_every_ms: float = field(default=20.0, metadata={"minimum": 0, "maximum": 10_000.0})
    # frame loop and helper at this SCHED_FIFO priority (Linux, if permitted; SCHED_FIFO's are 1 to 99); 0: off
    realtime_priority: int = field(default=10, metadata={"minimum": 0, "maximum": 99})
    # PM QoS CPU latency held while live (0: idle cores poll, not halt); -1: leave it
    cpu_latency_us: int = field(default=0, metadata={"minimum": -1, "maximum": 1_000_000})
    # synthetic frames run (and forgotten) on the loop's core before the stream: 40 are enough to
    # warm it; 10000 are about a minute, beyond which a rehearsal delays the start for nothing
    rehearse_frames: int = field(default=40, metadata={"minimum": 0, "maximum": 10_000})


@dataclass(frozen=True)
class LiveStages:
    """The stages live mode runs: the registry's stages that declare a live step, in pipeline
    order, with live mode's parameter defaults and the run's settings; and the resources'
    parameters (the strain grid) of the run."""

    stages: tuple[Stage, ...]
    resource_params: tuple[tuple[str, Any], ...] = ()

    @classmethod
    def default(cls, opted_in: Sequence[str] = ()) -> "LiveStages":
        """The registry's live stages, in the order the offline runner runs them: those whose
        live step is opt-in only when named in ``opted_in``."""
        from stages import registry

        live = [s for s in order(registry()) if s.live is not None]
        unknown = sorted(set(opted_in) - {s.name for s in live if s.live is not None and s.live.opt_in})
        if unknown:
            raise PipelineError(f"live mode: no opt-in live stage {unknown[0]!r}")
        return cls(tuple(dataclasses.replace(s, params=s.live.live_params(s.params))
                         for s in live if s.live is not None and (not s.live.opt_in or s.name in opted_in)))

    def params(self, name: str) -> Any:
        """A stage's parameters for this run."""
        for s in self.stages:
            if s.name == name:
                return s.params
        raise KeyError(f"no live stage {name!r} (live stages: {', '.join(s.name for s in self.stages)})")

    def replace(self, **params: Any) -> "LiveStages":
        """These stages' parameters replaced (``kinematics=Params(...)``)."""
        unknown = set(params) - {s.name for s in self.stages}
        if unknown:
            raise KeyError(f"no live stage {sorted(unknown)[0]!r}")
        return dataclasses.replace(self, stages=tuple(
            dataclasses.replace(s, params=params[s.name]) if s.name in params else s for s in self.stages))

    def resource(self, name: str) -> Any:
        """A resource's parameters for this run (its defaults unless set)."""
        return dict(self.resource_params).get(name, resources.PARAMS.get(name))

    def check(self) -> None:
        for s in self.stages:
            if s.live is not None and s.live.needs is not None:
                s.live.needs(s.params)

    def in_process(self, process: str) -> tuple[Stage, ...]:
        return tuple(s for s in self.stages if s.live is not None and s.live.process == process)

    def entries(self) -> tuple[ChannelSpec, ...]:
        """The catalogue entries of what these stages write."""
        return tuple(catalogue.spec(t) for s in self.stages for t in s.writes)

    def as_dict(self) -> dict[str, Any]:
        # A resource's parameters as the offline stages record them (absent: the defaults).
        return {**{s.name: dataclasses.asdict(s.params) for s in self.stages},
                **resources.recorded(self.resource_params)}


def context(meta: Mapping[str, str], plan: LiveStages, live: Any, overrides: Mapping[str, Any] | None = None
            ) -> LiveContext:
    """The context the live steps are built in; ``overrides``: resources given (a test's tables)."""
    given = dict(overrides or {})

    def provide(name: str, meta: Mapping[str, str], params: Any = None) -> Any:
        return given[name] if name in given else resources.provide(name, meta, params=params)

    return LiveContext(meta, provide, live, {r: plan.resource(r) for r in resources.PARAMS})


class LiveEngine:
    """The frame loop's live steps, built once for the session: models, estimators, solver,
    tables; then one :meth:`frame` per joint sample.

    ``meta``: the recording's metadata (its model and session); ``rate_hz``: the stream's rate
    if known (a replay's), else None until :meth:`design` is called with the rate the stream's
    stamps show; ``tables``: the strain tables (default: the ``strain_tables`` resource)."""

    def __init__(self, meta: Mapping[str, str], plan: LiveStages, live: LiveParams, rate_hz: float | None,
                 tables: Any = None):
        plan.check()
        self.meta, self.plan, self.live = meta, plan, live
        self.ctx = context(meta, plan, live, {"strain_tables": tables} if tables is not None else None)
        self.stages = plan.in_process(FRAME)
        self.steps: list[Any] = []
        try:
            for s in self.stages:
                assert s.live is not None
                with parameters_of(s.name):
                    self.steps.append(s.live.build(self.ctx, s.params))
        except BaseException:
            self.close()
            raise
        self.every_frame = [s.live is not None and s.live.every_frame for s in self.stages]
        # Where a frame's time goes: each step's phases, in order (the slow frames keep them).
        self.phases = tuple(p for step in self.steps for p in step.phases)
        self.phase_end = []
        end = 0
        for step in self.steps:
            end += len(step.phases)
            self.phase_end.append(end)
        self.estimator = self.ctx.shared.get("estimator")
        self.rate_hz: float | None = None
        self.recorded: frozenset[str] = frozenset()
        self.group_delay_s = float("nan")
        self._frame = LiveFrame(len(self.phases))
        self.phase_totals_ns = [0] * len(self.phases)  # over the solved frames: what a frame typically takes
        self.phase_stats = [LatencyStats(PHASE_MAX_MS) for _ in self.phases]  # and its percentiles
        self.solved_frames = 0
        self.warm_up()
        if rate_hz is not None:
            self.design(rate_hz)

    @property
    def marks(self) -> list[int]:
        return self._frame.marks

    def design(self, rate_hz: float) -> None:
        """Every step for frames at ``rate_hz`` (the estimators designed for it); the state starts afresh."""
        self.rate_hz = float(rate_hz)
        for s, step in zip(self.stages, self.steps):
            with parameters_of(s.name):
                step.design(self.rate_hz)
        if self.estimator is not None:
            self.group_delay_s = self.estimator.group_delay_s(1.0)
        # What the steps record; the rest of a frame's values (qd, qdd) stay here, as their
        # channels are left to the offline run.
        self.recorded = frozenset(ch.spec.topic for ch in self.channels(self.rate_hz, recorder=False))
        self.restart()

    def describe_filter(self) -> str:
        """The kinematics' estimator, in words (once designed)."""
        if self.rate_hz is None or self.estimator is None:
            raise PipelineError("live mode: the estimator needs the stream's rate (LiveEngine.design)")
        return str(self.estimator.describe())

    def helper_process(self) -> Any:
        """The matrix helper's process (None without one)."""
        return self.ctx.shared.get("helper_process")

    def set_topics(self, topics: Sequence[str]) -> None:
        """The raw topics the source has (the forces' source is chosen among them as offline)."""
        present = frozenset(topics)
        for s, step in zip(self.stages, self.steps):
            with parameters_of(s.name):
                step.present(present)

    def warm_up(self) -> None:
        """Do once, before the stream, what the first frame would otherwise pay for: the tables'
        spline coefficients, the solver's first solve, the first model realisations, the pose
        search's grid."""
        for step in self.steps:
            step.warm_up()

    def rehearse(self, frames: int = 40, stop: threading.Event | None = None) -> bool:
        """Run ``frames`` whole frames of a slow synthetic abduction (the helper predicting, the
        solver solving), then forget them: the state the stream starts from is as before.
        Called on the loop's own core at its own priority, just before the stream, so that the
        first real frames find the code, data and caches warm there, as frames later do. False
        if the session's robot cannot reach the pose (then nothing was run). At the designed rate.
        A set ``stop`` (SIGINT/SIGTERM) ends it at the next frame: a user who stops live mode
        while it warms up is not kept waiting for the rehearsal."""
        if self.rate_hz is None:
            raise PipelineError("live mode: the rehearsal needs the stream's rate (LiveEngine.design)")
        pose = self.ctx.shared.get("rehearsal_joints")
        joints = pose(frames, self.rate_hz, stop) if pose is not None else None
        if joints is None:
            return False
        wrench, torque = np.array([0.0, 0.0, 2.0, 0.0, 0.0, 0.0]), np.zeros(7)
        for i in range(len(joints)):
            if stop is not None and stop.is_set():
                break
            self.frame(i / self.rate_hz, joints[i], wrench, torque)
        # Forget it all: estimators, pose search, prediction, activation history, counts.
        self.restart()
        for step in self.steps:
            step.forget()
        self.phase_totals_ns = [0] * len(self.phases)
        self.phase_stats = [LatencyStats(PHASE_MAX_MS) for _ in self.phases]
        self.solved_frames = 0
        return True

    def close(self) -> None:
        steps, self.steps = self.steps, []
        for step in steps:
            step.close()

    def restart(self) -> None:
        """After a gap in the stream: the steps start afresh (their state is of another time)."""
        for step in self.steps:
            step.restart()

    def frame(self, t_s: float, joints: np.ndarray, wrench: np.ndarray | None, torque: np.ndarray | None,
              solve: bool = True, predict_next: bool = True, waited_ms: float = 0.0) -> FrameOutputs:
        """One frame. ``solve``: False to skip the muscle solve and what follows it (the loop's
        overload policy). ``predict_next``: have the helper start on the next frame's matrices.
        ``waited_ms``: how long the frame waited in the queue (a skipped frame's solver row says it)."""
        if self.rate_hz is None:
            raise PipelineError("live mode: a frame needs the stream's rate (LiveEngine.design)")
        f = self._frame
        f.start(t_s, joints, wrench, torque, solve, predict_next, waited_ms)
        for step, every, end in zip(self.steps, self.every_frame, self.phase_end):
            if solve or every:
                step(f)
            else:
                step.skip(f)
            f.marks_to(end)
        recorded = self.recorded
        out = FrameOutputs({t: v for t, v in f.values.items() if t in recorded}, skipped=not solve, solved=f.solved, ahead=f.ahead, helper_late=f.helper_late,
                           prediction_error=f.prediction_error)
        if solve:
            marks, totals, stats = f.marks, self.phase_totals_ns, self.phase_stats
            for i in range(len(totals)):
                ns = marks[i + 1] - marks[i]
                totals[i] += ns
                stats[i].add(ns / 1e6)
            self.solved_frames += 1
        return out

    def phases_ms(self) -> dict[str, float]:
        """The last frame's time in each of :attr:`phases`, ms."""
        m = self._frame.marks
        return {name: round((m[i + 1] - m[i]) / 1e6, 3) for i, name in enumerate(self.phases)}

    def typical_phases_ms(self) -> dict[str, float]:
        """A solved frame's mean time in each of :attr:`phases` so far, ms."""
        n = max(self.solved_frames, 1)
        return {name: round(total / n / 1e6, 4) for name, total in zip(self.phases, self.phase_totals_ns)}

    def phase_percentiles_ms(self, p: float) -> dict[str, float | None]:
        """The ``p``-th percentile of a solved frame's time in each of :attr:`phases`, ms (to 0.01 ms)."""
        return {name: stats.percentile(p) for name, stats in zip(self.phases, self.phase_stats)}

    def channels(self, rate_hz: float, recorder: bool = True) -> list[Any]:
        """What the live steps fill (:class:`~pipeline.runner.live_step.LiveChannel`), in pipeline
        order: the frame loop's, then (``recorder``) the recorder's, with this run's attributes."""
        out = []
        stages = self.stages + (self.plan.in_process(RECORDER) if recorder else ())
        for s in stages:
            assert s.live is not None
            for ch in s.live.channels(self.ctx, s.params, rate_hz):
                out.append(ch)
                names = tuple(ch.names if ch.names is not None else ch.spec.names or ())
                self.ctx.recorded[ch.spec.topic] = (names, ch.attrs)
        return out

    def provenance_params(self) -> dict[str, Any]:
        extra: dict[str, Any] = {}
        for step in self.steps:
            extra.update(step.provenance())
        return {"live": dataclasses.asdict(self.live), "rate_hz": self.rate_hz, **extra, **self.plan.as_dict()}
