"""The kinematics' maths: markers (or a robot's joints) -> model coordinates -> q, qd, qdd.

As the published pipeline did (Belli et al. 2023; docs/method/estimators.md, "Marker trials"):

- IK with OpenSim's own solver (``InverseKinematicsSolver``, accuracy 1e-5 as the IK tool), the
  marker weights of the dataset's IKSetup_2019.xml (recorded in the recording's metadata by the
  ingest) and four weak scapula coordinate tasks that hold the scapula rhythm plausible.
  A marker that is missing in a frame is left out of that frame; a frame with fewer than
  ``min_markers`` markers is not solved: it is flagged and its q interpolated between solved
  neighbours (the flag says so);
- a 4th-order Butterworth low-pass at 3 Hz, zero phase (forward-backward, second-order
  sections), then central differences for qd and qdd (second order inside, one-sided at the
  ends, as MATLAB's ``gradient``) (:mod:`pipeline.kernels.filters`); over a session fed window
  by window (:func:`series_filter`, :mod:`pipeline.kernels.streams`).

``method="causal"`` is the same filter forward only (its group delay at 1 Hz goes into the
channels' ``group_delay_s_at_1hz``) and a causal three-point backward-difference
differentiator, exact for quadratics. ``method="kalman"`` (robot sessions; live mode's default)
is the low-delay estimator of :mod:`pipeline.kernels.kalman`: a steady-state Kalman filter on a
constant-acceleration model per coordinate, with the noise and band of the session's settings
(``angle_noise_rad``, ``angle_jerk_psd``), which gives q, qd and qdd from one state and lags the
motion by none of the Butterworth's ~140 ms.

A robot's joints become coordinates through :class:`pipeline.kernels.robot.RobotKinematics`, one
frame at a time, offline and in live mode alike; the causal estimators run one
sample at a time too (:func:`live_filter`), with the recurrences of the whole-series methods.

No I/O here: the model comes in as an argument (:class:`Model`: a
:class:`pipeline.runner.resources.LoadedModel`), and what the recording's metadata says as typed values
(the marker weights, the robot session's noise: :class:`Session`), which the caller reads
from it. An argument the kernels cannot use is a :class:`~pipeline.errors.ParameterError` naming
the argument; the caller says whose parameter it is.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any, Callable, Mapping, Protocol

import numpy as np

from pipeline import catalogue
from pipeline.kernels import kalman
from pipeline.store.channel import Channel
from pipeline.errors import ParameterError, PipelineError

from pipeline.kernels import streams
from pipeline.kernels.filters import CausalFilter, butter_sos, group_delay_s
from pipeline.kernels.streams import SeriesFilter


Progress = Callable[[int, int], None]

SCAPULA_COORDINATES = ("scapula_abduction", "scapula_elevation", "scapula_upward_rot", "scapula_winging")

# Bits of the residual channel's ``flags``.
FLAG_MARKER_MISSING = 1  # solved without one or more markers
FLAG_TOO_FEW_MARKERS = 2  # not solved: q interpolated
FLAG_SOLVER_FAILED = 4  # the solver threw: q interpolated
# Where IK gives up: a frame that fails is interpolated, but this many failing in a row means the
# markers are not a pose of the model (a unit or a label wrong, values damaged), and each failing
# frame costs the solver its whole iteration budget: stop and say so rather than grind on.
MAX_FAILED_IN_A_ROW = 25
# Marker coordinates beyond this (m, from the lab origin) are no capture volume's (the readers
# refuse them in files; a recording's channel is checked here, before the solver sees it).
MAX_MARKER_M = 100.0


@dataclass(frozen=True)
class Params:
    # "ik": solve IK on /markers; "reference": the recording's published IK; "robot": the joint angles
    source: str = field(default="ik", metadata={"choices": ("ik", "reference", "robot")})
    # Butterworth order of one pass: above 8 the sections lose precision and the filter needs more
    # frames than a trial has (6 x order + 3)
    filter_order: int = field(default=4, metadata={"minimum": 1, "maximum": 8})
    # Hz; below the data's Nyquist rate too, which only the data knows (checked when the filter is made)
    cutoff_hz: float = field(default=3.0, metadata={"minimum": 0, "above": True, "maximum": 500.0})
    # "zero_phase" (offline, the reference), "causal" (the same Butterworth forward only) or
    # "kalman" (robot sessions: the low-delay estimator, live mode's default)
    method: str = field(default="zero_phase", metadata={"choices": ("zero_phase", "causal", "kalman")})
    # Keep only the first N frames (0: all), for quick checks. The whole trial is still solved
    # and filtered, so those frames have the values of a whole run (a zero-phase filter's output
    # near frame N depends on the frames after it).
    frames: int = field(default=0, metadata={"minimum": 0})  # a number past the trial's end: all
    # abduction, elevation, upward rotation, winging: one weight each
    scapula_weights: tuple[float, ...] = field(default=(1e-4, 1e-4, 2e-4, 1e-4),
                                               metadata={"minimum": 0, "maximum": 1e6, "length": 4})
    ik_accuracy: float = field(default=1e-5, metadata={"minimum": 0, "above": True, "maximum": 1.0})
    # fewer markers in a frame: not solved, flagged
    min_markers: int = field(default=6, metadata={"minimum": 0, "maximum": 1000})


class Session(Protocol):
    """What the estimators take of a robot session (:class:`pipeline.robot.session.Session`): the
    encoders' noise and the motion's band."""

    @property
    def angle_noise_rad(self) -> float: ...

    @property
    def angle_jerk_psd(self) -> float: ...


class Names(Protocol):
    """The model's names the kinematics use (:class:`pipeline.models.model.ModelInfo`)."""

    @property
    def coordinates(self) -> tuple[str, ...]: ...

    @property
    def markers(self) -> tuple[str, ...]: ...


class Model(Protocol):
    """What the kinematics take of a loaded model (:class:`pipeline.runner.resources.LoadedModel`)."""

    @property
    def info(self) -> Names: ...

    @property
    def opensim(self) -> Any: ...  # the opensim module, as the models load it

    @property
    def model(self) -> Any: ...  # opensim.Model, initialised (shared: its topology is not changed)

    @property
    def state(self) -> Any: ...  # its default opensim.State (copied, never changed)


# --- inverse kinematics ------------------------------------------------------------------


def _coordinate_q_index(osim: Any, mdl: Any, state: Any) -> np.ndarray:
    """Where each coordinate (model order) sits in the state's Q vector."""
    probe = osim.State(state)
    coords = mdl.getCoordinateSet()
    for i in range(coords.getSize()):
        coords.get(i).setValue(probe, 1000.0 + i, False)
    q = probe.getQ().to_numpy()
    return np.array([int(np.flatnonzero(q == 1000.0 + i)[0]) for i in range(coords.getSize())])


def solve_ik(markers: Channel, model: Model, weights: Mapping[str, float], params: Params, progress: Progress,
             frame_end_times: list[float] | None = None, model_file: str = ""
             ) -> tuple[np.ndarray, np.ndarray, np.ndarray, tuple[str, ...]]:
    """OpenSim IK of every frame: q (n, coordinates), per-marker errors (n, markers), flags.

    ``model``: the recording's model (``model_file``: its name, for errors); ``weights``: each
    marker's IK weight (the recording's ``ik_marker_weights``; a marker without one weighs 0).
    Frame k is solved from frame k - 1's solution, so the IK of the first N frames does not
    depend on the frames after them. ``frame_end_times``, when given, receives
    ``time.perf_counter()`` after each frame (benchmarks).
    """
    ik = InverseKinematics(markers, model, weights, params, model_file)
    q, errors, flags = ik(markers, 0, progress, frame_end_times)
    return q, errors, flags, model.info.coordinates


class InverseKinematics:
    """:func:`solve_ik` continued from one window of markers to the next: each call solves the
    next frames from the last one solved (its state carried), so a session in windows gets the
    whole session's IK bit for bit (a solver assembled afresh from that state, as each window's
    is, takes the step ``track`` would: measured on ABD01 in windows of 37 frames)."""

    def __init__(self, markers: Channel, model: Model, weights: Mapping[str, float], params: Params,
                 model_file: str = ""):
        self.osim, self.model, self.params, self.model_file = model.opensim, model, params, model_file
        self.weights = dict(weights)
        if not self.weights:
            raise ParameterError("weights", "is empty: IK needs the markers' weights")
        unknown = [m for m in markers.names if m not in model.info.markers]
        if unknown:
            raise PipelineError(f"channel {markers.topic}: marker {unknown[0]} is not in the model {model_file}")
        if len(params.scapula_weights) != len(SCAPULA_COORDINATES):
            raise ParameterError("scapula_weights", f"needs {len(SCAPULA_COORDINATES)} values")
        self.q_index = _coordinate_q_index(self.osim, model.model, model.state)
        self.state = self.osim.State(model.state)
        self.failed_in_a_row = 0
        self.failed_from = (0, 0.0)  # where the failing run began (frame, t): perhaps a window before

    def _solver(self, markers: Channel) -> Any:
        osim, mdl, params = self.osim, self.model.model, self.params
        table = osim.TimeSeriesTableVec3()
        table.setColumnLabels(list(markers.names))
        for t, row in zip(markers.time.tolist(), markers.values.tolist()):
            table.appendRow(t, osim.RowVectorVec3([osim.Vec3(*p) for p in row]))
        weight_set = osim.SetMarkerWeights()
        for name in markers.names:
            weight_set.cloneAndAppend(osim.MarkerWeight(name, float(self.weights.get(name, 0.0))))
        coordinate_tasks = osim.SimTKArrayCoordinateReference()
        coords = mdl.getCoordinateSet()
        for name, w in zip(SCAPULA_COORDINATES, params.scapula_weights):
            ref = osim.CoordinateReference(name, osim.Constant(coords.get(name).getDefaultValue()))
            ref.setWeight(float(w))
            coordinate_tasks.push_back(ref)
        solver = osim.InverseKinematicsSolver(mdl, osim.MarkersReference(table, weight_set), coordinate_tasks, math.inf)
        solver.setAccuracy(params.ik_accuracy)
        return solver

    def __call__(self, markers: Channel, first: int, progress: Progress,
                 frame_end_times: list[float] | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """q, errors and flags of the next frames (``first``: the session's index of the first)."""
        params = self.params
        far = np.abs(np.nan_to_num(markers.values, nan=0.0)) > MAX_MARKER_M
        if far.any():
            k, m, _ = np.argwhere(far)[0]
            raise PipelineError(f"channel {markers.topic}: marker {markers.names[m]} at frame {first + k} (t = "
                                f"{markers.time[k]:.3f} s) is {np.abs(markers.values[k, m]).max():.3g} m from the origin, "
                                f"beyond {MAX_MARKER_M:g} m: not a motion-capture coordinate")
        n, n_markers = len(markers), len(markers.names)
        present = ~np.isnan(markers.values[:, :, 0])
        q = np.full((n, len(self.q_index)), np.nan)
        errors = np.full((n, n_markers), np.nan)
        flags = np.where(present.all(axis=1), 0, FLAG_MARKER_MISSING)
        if not n:
            return q, errors, flags
        solver = self._solver(markers)
        solver_order = None
        state, marker_errors = self.state, self.osim.SimTKArrayDouble()
        assembled = False  # a new solver assembles first; from the state carried, that is track's step
        times = markers.time.tolist()
        for k in range(n):
            if present[k].sum() < params.min_markers:
                flags[k] |= FLAG_TOO_FEW_MARKERS
                continue
            state.setTime(times[k])
            try:
                if not assembled:
                    solver.assemble(state)
                    assembled = True
                else:
                    solver.track(state)
            except RuntimeError:
                flags[k] |= FLAG_SOLVER_FAILED
                if not self.failed_in_a_row:
                    self.failed_from = (first + k, times[k])
                self.failed_in_a_row += 1
                if self.failed_in_a_row >= MAX_FAILED_IN_A_ROW:
                    frame, t = self.failed_from
                    raise PipelineError(
                        f"channel {markers.topic}: IK failed on {self.failed_in_a_row} frames in a row from frame {frame} "
                        f"(t = {t:.3f} s): the markers are not a pose of the model {self.model_file} "
                        "(check their units and names)") from None
                continue
            self.failed_in_a_row = 0
            q[k] = state.getQ().to_numpy()[self.q_index]
            solver.computeCurrentMarkerErrors(marker_errors)
            if solver_order is None:
                names = [solver.getMarkerNameForIndex(i) for i in range(solver.getNumMarkersInUse())]
                solver_order = np.array([names.index(m) for m in markers.names])
            errors[k] = np.array([marker_errors.getElt(i) for i in range(marker_errors.size())])[solver_order]
            if frame_end_times is not None:
                frame_end_times.append(time.perf_counter())
            if k % 50 == 0:
                progress(k, n)
        progress(n, n)
        errors[~present] = np.nan  # the solver reports 0 for a marker it did not see
        return q, errors, flags


def fill_unsolved(q: np.ndarray, time_s: np.ndarray) -> np.ndarray:
    """q with each unsolved frame (NaN) interpolated between its solved neighbours."""
    return Unsolved()(q, time_s, True)


class Unsolved:
    """:func:`fill_unsolved` over a session fed window by window: each call is given the frames
    after those already filled, and fills those it can: up to the last solved one, or all of
    them at the session's end (``at_end``). Each frame is interpolated between the same two
    solved frames as on the whole session (before the first, held at it; after the last, at
    it), so with the same arithmetic."""

    def __init__(self) -> None:
        self.last: tuple[float, np.ndarray] | None = None  # the last solved frame filled (t, q)

    def __call__(self, q: np.ndarray, time_s: np.ndarray, at_end: bool) -> np.ndarray:
        solved = ~np.isnan(q[:, 0])
        where = np.flatnonzero(solved)
        m = len(q) if at_end else (int(where[-1]) + 1 if len(where) else 0)
        xp, fp = time_s[solved], q[solved]
        if self.last is not None:
            xp, fp = np.r_[self.last[0], xp], np.vstack([self.last[1], fp])
        if not len(xp):
            if at_end:
                raise PipelineError("stage kinematics: no frame could be solved (too few markers in every frame)")
            return q[:0]
        if len(where) and where[0] < m:
            k = int(where[where < m][-1])
            self.last = (float(time_s[k]), q[k].copy())
        if solved[:m].all():
            return q[:m]
        out = q[:m].copy()
        miss = ~solved[:m]
        for j in range(q.shape[1]):
            out[miss, j] = np.interp(time_s[:m][miss], xp, fp[:, j])
        return out


def residuals(errors: np.ndarray, used: np.ndarray, flags: np.ndarray, marker_names: tuple[str, ...]
              ) -> tuple[tuple[str, ...], tuple[str, ...], np.ndarray]:
    """(names, units, values) of the residual channel: per frame the RMS and largest error over
    the markers seen, which is worst, how many were present (``used``), the flags and every
    marker's error."""
    seen = ~np.isnan(errors)
    counts = seen.sum(axis=1)
    sum_sq = np.sum(np.where(seen, errors, 0.0) ** 2, axis=1)
    rms = np.where(counts > 0, np.sqrt(sum_sq / np.maximum(counts, 1)), np.nan)
    masked = np.where(seen, errors, -np.inf)
    worst = np.where(counts > 0, np.argmax(masked, axis=1), -1) if errors.shape[1] else np.full(len(counts), -1)
    max_err = np.where(counts > 0, masked.max(axis=1), np.nan) if errors.shape[1] else np.full(len(counts), np.nan)
    names = ("rms", "max", "worst_marker", "markers_used", "flags") + tuple(f"error.{m}" for m in marker_names)
    units = ("m", "m", "index", "count", "flags") + ("m",) * len(marker_names)
    values = np.column_stack([rms, max_err, worst, used, flags, errors]) if len(marker_names) else \
        np.column_stack([rms, max_err, worst, used, flags])
    return names, units, values


# --- filtering -----------------------------------------------------------------------------


def check_filter(params: Params, rate_hz: float) -> None:
    """Raise the error :func:`series_filter` would raise for a bad filter design or method,
    before any frame is solved."""
    if params.method not in ("zero_phase", "causal", "kalman"):
        raise ParameterError("method", "is unknown (zero_phase, causal or kalman)", params.method)
    butter_sos(params.filter_order, params.cutoff_hz, rate_hz)


def series_filter(params: Params, session: Session | None, frames: int, width: int, step_s: float, uniform: bool
                  ) -> tuple[SeriesFilter, dict[str, str], Callable[[float, int], float]]:
    """``params.method`` over a session of ``frames`` frames of ``width`` coordinates, ``step_s``
    apart (the session's median step), fed window by window: the filter giving q, qd, qdd, the
    estimator's design for the channels' attributes ({} for the Butterworth) and its group delay
    (s) at a frequency (Hz) after n derivatives. ``session``: the robot session's (its noise and
    band), which ``kalman`` needs."""
    rate_hz = 1.0 / step_s
    if params.method == "kalman":
        if session is None:
            raise ParameterError("method", "is for robot sessions (its noise is the encoders')", params.method)
        est = KalmanFilter(session, rate_hz, width)
        return (SeriesFilter("kalman", frames, rate_hz, 2, per_sample=est),
                {"design": est.tracker.describe()}, est.tracker.group_delay_s)
    check_filter(params, rate_hz)
    sos = butter_sos(params.filter_order, params.cutoff_hz, rate_hz)

    def delay(at_hz: float, derivatives: int) -> float:
        return group_delay_s(sos, rate_hz, params.method, derivatives, at_hz)

    return SeriesFilter(params.method, frames, rate_hz, 2, sos, dt=step_s, uniform=uniform), {}, delay


def context_s(params: Params, rate_hz: float) -> float:
    """The context the stage's windows need at ``rate_hz`` (:func:`pipeline.kernels.streams.context_s`)."""
    if params.method != "zero_phase":
        return streams.context_s(None, rate_hz, 2)
    return streams.context_s(lambda rate: butter_sos(params.filter_order, params.cutoff_hz, rate), rate_hz, 2)


class KalmanFilter:
    """``method="kalman"`` one sample at a time, with :class:`CausalFilter`'s interface: q, qd,
    qdd from one state (no differentiator), so a stream gives what the stage gives."""

    def __init__(self, session: Session, rate_hz: float, n: int):
        self.tracker = kalman.KalmanTracker(2, rate_hz, session.angle_noise_rad, session.angle_jerk_psd, n,
                                            names=("angle_noise_rad", "angle_jerk_psd"))

    @property
    def count(self) -> int:
        return self.tracker.count

    def reset(self) -> None:
        self.tracker.reset()

    def __call__(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        s = self.tracker(x)
        return s[0].copy(), s[1].copy(), s[2].copy()

    def predict_next(self, x: np.ndarray, x_prev: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(q, qd) expected at the next sample, from the samples so far (the a-priori state)."""
        s = self.tracker.predict()
        return s[0], s[1]

    def group_delay_s(self, at_hz: float = 1.0) -> float:
        return self.tracker.group_delay_s(at_hz)

    def describe(self) -> str:
        return self.tracker.describe()


def live_filter(params: Params, session: Session, rate_hz: float, n: int) -> KalmanFilter | CausalFilter:
    """The per-sample estimator of ``params.method`` (causal or kalman) for ``n`` coordinates at
    ``rate_hz``: live mode's, the same recurrences as the stage's."""
    if params.method == "kalman":
        return KalmanFilter(session, rate_hz, n)
    if params.method == "causal":
        return CausalFilter(butter_sos(params.filter_order, params.cutoff_hz, rate_hz), rate_hz, n)
    raise ParameterError("method", "is not causal: live mode filters causally (causal or kalman)", params.method)
