"""Stage ``kinematics``: markers -> OpenSim inverse kinematics -> Butterworth low-pass -> q, qd, qdd.

The maths is :mod:`pipeline.kernels.kinematics` (IK, the filters, a robot's joints), which live
mode runs too; this adapter picks the source channel, calls the kernels on it with the
recording's model (the runner's ``model`` resource) and builds the output channels.

The source (``source``): ``ik`` solves IK on the markers, or, on a robot recording (joints and
no markers), turns the robot's joint angles into the model's coordinates; ``reference`` takes q
from the recording's published IK instead of solving IK, so that comparisons with the published
MATLAB solutions use identical kinematics (it is filtered the same way); ``robot`` asks for the
joints. All three are declared inputs, so the provenance records which were there.

It runs in windows of its source's frames, as the later stages do, so that its memory is a
window's: every frame's coordinates are computed once, in order, by the IK solver or the arm's
kinematics carried from window to window, and filtered by
:class:`pipeline.kernels.streams.SeriesFilter` (the zero-phase filter within a proven 1e-9 of
the whole session's: its blocks, not the windows, decide the result). The window's context is
what the filter needs after it (two of its blocks: 15 s at 3 Hz), and at least the 20 s its rate
is measured over (:mod:`pipeline.kernels.streams`).

``frames=N`` keeps the first N frames of every output. The whole trial is solved and filtered
first, so those frames have exactly the values of a whole run: a zero-phase filter's output at
frame k depends on the frames after k, and an unsolved frame's interpolation on the next solved
one, so no shorter input would give them.
"""

from __future__ import annotations

from typing import Any, Collection, Mapping

import json

import numpy as np

from pipeline import catalogue
from pipeline.store.channel import Channel
from pipeline.errors import OptionError, PipelineError, parameters_of
from pipeline.kernels import kinematics as kernel
from pipeline.kernels import robot as robot_kernel
from pipeline.kernels import streams
from pipeline.models.shoulder import Glenohumeral
from pipeline.robot.session import Session
from pipeline.runner.live_step import Live, LiveChannel, LiveContext, LiveFrame, Step
from pipeline.runner.stage import Stage, StageContext, Windows

Params = kernel.Params  # the stage's parameters (cli, bench and validate take them from here)

# The channels, as the catalogue names them (validate and bench take the topics from here).
MARKERS = catalogue.MARKERS.topic
ROBOT = catalogue.JOINT_POSITION.topic  # robot sessions (ingest ros2)
REFERENCE_IK = catalogue.REFERENCE_IK.topic
Q_UNFILTERED = catalogue.Q_UNFILTERED.topic
Q = catalogue.Q.topic
QD = catalogue.QD.topic
QDD = catalogue.QDD.topic
RESIDUALS = catalogue.MARKER_RESIDUALS.topic

SOURCES = {"ik": catalogue.MARKERS, "reference": catalogue.REFERENCE_IK, "robot": catalogue.JOINT_POSITION}


def _source_kind(present: Collection[str], params: Params) -> str:
    """The source's kind: ``ik`` on a recording with joints and no markers is the robot's."""
    if params.source not in SOURCES:
        raise PipelineError(f"stage kinematics: unknown source {params.source!r} (ik, reference or robot)")
    kind = "robot" if params.source == "ik" and ROBOT in present and MARKERS not in present else params.source
    topic = SOURCES[kind].topic
    if topic not in present:
        raise PipelineError(f"stage kinematics with source={params.source} needs channel {topic}, which the recording lacks")
    return kind


def _clock(present: Collection[str], params: Params) -> str:
    """The windows split the source's frames."""
    return SOURCES[_source_kind(present, params)].topic


def _source(ctx: StageContext, params: Params) -> tuple[str, Channel]:
    kind = _source_kind(ctx.channels, params)
    return kind, ctx.channels[SOURCES[kind].topic]


def _enough_markers(markers: Channel, params: Params, whole: bool) -> None:
    """IK solves a frame from ``min_markers`` markers or more: a setting above the marker set,
    or a marker set no frame of which has that many, leaves every frame unsolved, which is said
    here, naming the setting or the channel, before the solver spends any time (the second
    when the first window holds the ``whole`` session; else a window without a solvable frame
    says it)."""
    total = len(markers.names)
    if params.min_markers > total:
        raise PipelineError(f"option --set kinematics.min_markers={params.min_markers}: more than the {total} markers "
                            f"of channel {markers.topic} (at most {total}, or every frame is left unsolved)")
    present = (~np.isnan(markers.values[:, :, 0])).sum(axis=1)
    most = int(present.max()) if len(present) else 0
    if whole and most < params.min_markers:
        source = markers.attrs.get("source")
        raise PipelineError(f"channel {markers.topic}{f' (from {source})' if source else ''}: no frame has the "
                            f"{params.min_markers} markers IK needs (kinematics.min_markers); at most {most} of its "
                            f"{total} markers have a value in any frame")


def _marker_weights(meta: Mapping[str, str]) -> dict[str, float]:
    """The IK weight of each marker, as the ingest recorded them (the dataset's IKSetup)."""
    weights = json.loads(meta.get("ik_marker_weights", "{}"))
    if not weights:
        raise PipelineError("stage kinematics: the recording's metadata has no ik_marker_weights (re-ingest it)")
    return weights


class _Session:
    """What the stage keeps from one window of a session to the next: the source's solver (IK,
    the arm's kinematics), the frames computed ahead of the window (its context), those not yet
    filled (an unsolved run not yet ended), and the filter."""

    def __init__(self, ctx: StageContext, params: Params, kind: str, source: Channel, n: int):
        topic = source.topic
        if kind == "ik":
            _enough_markers(source, params, len(source) == n)
        if params.method == "kalman" and kind != "robot":
            raise PipelineError(f"stage kinematics: method=kalman is for robot sessions (its noise is the encoders'); "
                                f"channel {topic} is not a robot's")
        if params.frames < 0:
            raise PipelineError(f"stage kinematics: frames={params.frames} must be 0 (all) or positive")
        if n < 3 * (2 * params.filter_order + 1):
            raise PipelineError(f"channel {topic}: {n} frames are too few to filter (need {3 * (2 * params.filter_order + 1)})")
        time_s = source.time
        step = streams.prefix_step(time_s)
        self.rate = 1.0 / step
        if params.method != "kalman":  # a bad filter is said before the IK, not after it
            kernel.check_filter(params, self.rate)
        model = ctx.resources["model"]
        self.kind, self.params, self.topic, self.n = kind, params, topic, n
        session = Session.from_metadata(ctx.meta) if kind == "robot" else None  # the kernels take it parsed
        self.robot = robot_kernel.RobotKinematics(session, model, Glenohumeral.of(model.model, model.state)) \
            if session is not None else None
        self.ik = kernel.InverseKinematics(source, model, _marker_weights(ctx.meta), params,
                                           model_file=ctx.meta.get("model_file", "")) if kind == "ik" else None
        if kind == "reference":
            coordinates = source.names
            markers = ctx.channels.get(MARKERS)  # no IK: the residuals channel only carries flags
            self.marker_names: tuple[str, ...] = markers.names if markers is not None else ()
        else:
            coordinates = model.info.coordinates
            self.marker_names = source.names if kind == "ik" else ()
        if tuple(coordinates) != model.info.coordinates:
            raise PipelineError(f"channel {topic}: coordinates differ from the model's {ctx.meta['model_file']}")
        self.coordinates, self.units = tuple(coordinates), model.info.coordinate_units()
        steps = np.diff(time_s)
        uniform = len(source) == n and bool((steps == steps[0]).all())  # what np.gradient sees on the whole
        self.filter, self.design, self.delay = kernel.series_filter(params, session, n, len(coordinates), step, uniform)
        self.unsolved = kernel.Unsolved()
        self.emitted = self.computed = self.filled = 0
        width = len(self.marker_names)
        # Frames [emitted, computed): residual rows; [filled, computed): coordinates not yet filled.
        self.errors, self.flags, self.used = np.zeros((0, width)), np.zeros(0, dtype=int), np.zeros(0)
        self.raw, self.raw_t = np.zeros((0, len(coordinates))), np.zeros(0)
        self.q_filled = np.zeros((0, len(coordinates)))  # frames [emitted, filled)

    def _compute(self, data: Channel, rows: slice, progress) -> None:
        """The source's coordinates of data's frames ``rows`` (the session's next), in order."""
        t, values = data.time[rows], data.values[rows]
        k = len(t)
        if self.robot is not None:
            q = np.empty((k, len(self.coordinates)))
            for i, qj in enumerate(values):
                self.robot(qj, q[i])
                if i % 200 == 0:
                    progress(i + 1, k)
            errors, flags, used = np.zeros((k, 0)), np.zeros(k, dtype=int), np.zeros(k)
        elif self.ik is not None:
            part = Channel(data.topic, data.schema, data.names, data.units, data.log_time_ns[rows], values, data.attrs)
            q, errors, flags = self.ik(part, self.computed, progress)
            used = (~np.isnan(values[:, :, 0])).sum(axis=1)
        else:
            q = values
            errors, flags, used = np.full((k, len(self.marker_names)), np.nan), np.zeros(k, dtype=int), np.zeros(k)
        self.errors, self.flags = np.concatenate([self.errors, errors]), np.concatenate([self.flags, flags])
        self.used = np.concatenate([self.used, used])
        self.raw, self.raw_t = np.concatenate([self.raw, q]), np.concatenate([self.raw_t, t])
        self.computed += k

    def _fill(self) -> None:
        """Fill what can be filled of the frames computed, and filter it."""
        filled = self.unsolved(self.raw, self.raw_t, self.computed == self.n)
        m = len(filled)
        self.filter.feed(filled, self.raw_t[:m])
        self.q_filled = np.concatenate([self.q_filled, filled])
        self.raw, self.raw_t = self.raw[m:], self.raw_t[m:]
        self.filled += m

    def window(self, ctx: StageContext, data: Channel, last: bool) -> dict[str, Channel]:
        own = ctx.own(self.topic)
        a, b = self.emitted, self.emitted + len(own)
        w = ctx.window
        if len(own):
            left = int(np.searchsorted(data.log_time_ns, own.log_time_ns[0]))
        else:
            left = 0 if w is None or w.first else int(np.searchsorted(data.log_time_ns, w.start_ns))
        base = a - left  # the session's index of data's first frame
        if self.computed < base + len(data):
            self._compute(data, slice(self.computed - base, len(data)), ctx.progress)
        self._fill()
        need = self.filter.needs(b)
        if self.filter.fed < need:
            self._short(data, b, need)
        q, qd, qdd = self.filter.take(a, b) if b > a else [np.zeros((0, len(self.coordinates)))] * 3
        rows = slice(0, b - a)
        q_unfiltered = self.q_filled[rows]
        names, units, values = kernel.residuals(self.errors[rows], self.used[rows], self.flags[rows], self.marker_names)
        self.q_filled, self.errors, self.flags, self.used = (x[b - a:] for x in
                                                             (self.q_filled, self.errors, self.flags, self.used))
        self.emitted = b
        if last:
            if self.robot is not None:
                self.robot.check()
            self.filter.check(f"channel {self.topic}")
        keep = slice(None) if self.params.frames == 0 else slice(0, max(0, min(b, self.params.frames) - a))
        return self._channels(own.log_time_ns[keep], q_unfiltered[keep], q[keep], qd[keep], qdd[keep],
                              names, units, values[keep])

    def _short(self, data: Channel, b: int, need: int) -> None:
        """Why the frames after the window are not at hand: an unsolved run not ended within them,
        or a context too short for the filter (the session's rate far above its clock's)."""
        if self.filled < self.computed:
            t = self.raw_t[0]
            raise PipelineError(f"channel {self.topic}: no frame from t = {t:.3f} s to {data.time[-1]:.3f} s could be "
                                f"solved (too few markers, or IK failed): an unsolved run longer than the kinematics' "
                                f"windows reach; run it in one window (--window-s longer than the session)")
        raise PipelineError(f"channel {self.topic}: the window ending at frame {b} has frames up to {self.filled}, its "
                            f"filter needs {need}; run it in one window (--window-s longer than the session)")

    def _channels(self, t_ns: np.ndarray, q_filled: np.ndarray, q: np.ndarray, qd: np.ndarray, qdd: np.ndarray,
                  res_names: tuple[str, ...], res_units: tuple[str, ...], res_values: np.ndarray) -> dict[str, Channel]:
        params, rate, coordinates, units = self.params, self.rate, self.coordinates, self.units

        def attrs(derivatives: int, what: str) -> dict[str, str]:
            return {"sample_rate_hz": f"{rate:g}", "description": what, "filter": params.method,
                    "group_delay_s_at_1hz": repr(self.delay(1.0, derivatives)), **self.design}

        rot = np.array([u == "rad" for u in units])
        marker_names = self.marker_names
        return {
            Q_UNFILTERED: catalogue.Q_UNFILTERED.channel(
                t_ns, q_filled, {"sample_rate_hz": f"{rate:g}", "source": self.kind,
                                 "description": "inverse kinematics before filtering (unsolved frames interpolated, see flags)"},
                names=coordinates, units=units),
            Q: catalogue.Q.channel(t_ns, q, attrs(0, "filtered generalized coordinates"), names=coordinates, units=units),
            QD: catalogue.QD.channel(t_ns, qd, attrs(1, "generalized speeds"),
                                     names=coordinates, units=tuple(np.where(rot, "rad/s", "m/s"))),
            QDD: catalogue.QDD.channel(t_ns, qdd, attrs(2, "generalized accelerations"),
                                       names=coordinates, units=tuple(np.where(rot, "rad/s^2", "m/s^2"))),
            RESIDUALS: catalogue.MARKER_RESIDUALS.channel(
                t_ns, res_values,
                {"sample_rate_hz": f"{rate:g}", "markers": json.dumps(list(marker_names)),
                 "flag_bits": json.dumps({"marker_missing": kernel.FLAG_MARKER_MISSING,
                                          "too_few_markers": kernel.FLAG_TOO_FEW_MARKERS,
                                          "solver_failed": kernel.FLAG_SOLVER_FAILED}),
                 "description": "per-frame IK marker errors (distance model marker to measured, m)"},
                names=res_names, units=res_units),
        }


def run(ctx: StageContext, params: Params) -> dict[str, Channel]:
    kind, data = _source(ctx, params)
    # A whole run (no window) keeps nothing: the context may be used again.
    session = ctx.state.get("session") if ctx.window is not None else None
    if session is None:  # the session's first window, or the whole session
        session = _Session(ctx, params, kind, data, ctx.extent(data.topic).count)
        if ctx.window is not None:
            ctx.state["session"] = session
    return session.window(ctx, data, ctx.window is None or ctx.window.last)


# --- live: a robot's joints, one frame at a time ------------------------------------------------

LIVE_METHODS = ("kalman", "causal")  # the causal estimators: the low-delay one, and the Butterworth


def _live_needs(p: Params) -> None:
    if p.method not in LIVE_METHODS:
        raise OptionError.setting("kinematics.method", "live mode estimates causally (kalman or causal)", p.method)


class LiveKinematics(Step):
    """The robot's joints to the model's coordinates (:class:`~pipeline.kernels.robot.RobotKinematics`:
    forward kinematics, the brace calibration, the glenohumeral angles from the previous frame),
    then the estimator of ``method`` (:func:`~pipeline.kernels.kinematics.live_filter`: the same
    recurrences as the stage's method of that name). It offers the later steps the estimator's
    prediction of the next frame (``shared["predict_next"]``), and the flange's pose this frame."""

    phases = ("kinematics", "filter")

    def __init__(self, ctx: LiveContext, p: Params):
        self.p = p
        self.model = ctx.resource("model")
        self.session = Session.from_metadata(ctx.meta)
        self.kin = robot_kernel.RobotKinematics(self.session, self.model, Glenohumeral.of(self.model.model, self.model.state))
        self.coordinates = self.kin.coordinates
        self.filter: kernel.KalmanFilter | kernel.CausalFilter | None = None
        self.q_raw: np.ndarray | None = None
        self.q_raw_prev: np.ndarray | None = None
        ctx.shared.update(coordinates=self.coordinates, default_pose=self.kin.defaults, predict_next=self.predict_next,
                          estimator=self, rehearsal_joints=self.rehearsal_joints, session=self.session)

    def design(self, rate_hz: float) -> None:
        with parameters_of("kinematics"):
            self.filter = kernel.live_filter(self.p, self.session, rate_hz, len(self.coordinates))
        self.restart()

    def __call__(self, frame: LiveFrame) -> None:
        estimator = self.filter
        if estimator is None:
            raise PipelineError("live mode: a frame needs the stream's rate (the estimator is designed for it)")
        self.q_raw_prev, self.q_raw = self.q_raw, self.kin(frame.joints)
        self.kin.check()
        frame.scratch["flange"] = self.kin.flange
        frame.mark()
        frame.values[Q], frame.values[QD], frame.values[QDD] = estimator(self.q_raw)
        frame.mark()

    def predict_next(self) -> tuple[np.ndarray, np.ndarray] | None:
        """(q, qd) the estimator expects at the next frame, from this frame's sample (None
        before it has three samples since a restart)."""
        f = self.filter
        if f is None or self.q_raw is None or self.q_raw_prev is None or f.count < 3:
            return None
        return f.predict_next(self.q_raw, self.q_raw_prev)

    def group_delay_s(self, at_hz: float = 1.0) -> float:
        return self.filter.group_delay_s(at_hz) if self.filter is not None else float("nan")

    def describe(self) -> str:
        if self.filter is None:
            raise PipelineError("live mode: the estimator needs the stream's rate")
        return self.filter.describe()

    def warm_up(self) -> None:
        self.kin.gh.coarse_angles(np.eye(3))  # builds its grid: the first frame's pose search (35 ms)

    def restart(self) -> None:
        if self.filter is not None:
            self.filter.reset()
        self.kin.reset()
        self.q_raw = self.q_raw_prev = None

    def forget(self) -> None:
        self.restart()
        self.kin.worst_rotation_deg, self.kin.worst_elbow_m = 0.0, 0.0

    def rehearsal_joints(self, frames: int, rate_hz: float, stop: Any = None) -> np.ndarray | None:
        """The joints of ``frames`` frames of a slow abduction (45 +- 5 deg at 0.5 Hz) at
        ``rate_hz``, as the session's robot would hold the brace (None if it cannot reach it);
        fewer once ``stop`` (an Event) is set."""
        gh, session = self.kin.gh, self.session
        t = np.arange(frames) / rate_hz
        angles = np.column_stack([np.zeros(frames), 45.0 + 5.0 * np.sin(2 * np.pi * 0.5 * t), np.zeros(frames)])
        joints = np.empty((frames, 7))
        for i in range(frames):
            if stop is not None and stop.is_set():
                return joints[:i]
            R_sh = gh.humerus_rotation(np.radians(angles[i]))
            p, R = session.flange_from_humerus(R_sh, R_sh @ (gh.elbow_in_humerus - gh.gh_in_humerus))
            try:
                if i == 0:
                    joints[i], ok = session.arm.inverse_from_scratch(p, R, restarts=8), True
                else:
                    joints[i], ok = session.arm.inverse(p, R, joints[i - 1])
            except PipelineError:
                ok = False
            if not ok:
                return None
        return joints


def _live_channels(ctx: LiveContext, p: Params, rate_hz: float) -> list[LiveChannel]:
    # The filter attribute says "causal" whatever the estimator, as live recordings always have.
    info = ctx.resource("model").info
    attrs = {"sample_rate_hz": f"{rate_hz:g}", "filter": "causal", "cutoff_hz": repr(p.cutoff_hz),
             "filter_order": str(p.filter_order)}
    return [LiveChannel(catalogue.Q, attrs, info.coordinates, info.coordinate_units())]


STAGE = Stage(
    name="kinematics",
    reads=(),
    optional_reads=(MARKERS, REFERENCE_IK, ROBOT),
    writes=(Q_UNFILTERED, Q, QD, QDD, RESIDUALS),
    params=Params(),
    run=run,
    resources=("model",),
    check=_source_kind,
    description="OpenSim IK of the markers (or the reference IK, or the robot's joints), Butterworth low-pass, q, qd, qdd",
    # The source's frames in order, each solved from the one before (the solver carried); the
    # context gives the zero-phase filter the frames it needs after a window.
    windows=Windows(seconds=60.0, context_s=kernel.context_s, clock=_clock),
    # Live: the robot's joints; the low-delay estimator by default (offline: zero-phase).
    live=Live(build=LiveKinematics, channels=_live_channels, defaults=(("method", "kalman"),), needs=_live_needs,
              every_frame=True),
)
