"""Stage ``kinematics``: markers -> OpenSim inverse kinematics -> Butterworth low-pass -> q, qd, qdd.

As the published pipeline did (Belli et al. 2023; ../shared/docs/rmr-method.md, "Inputs"):

- IK with OpenSim's own solver (``InverseKinematicsSolver``, accuracy 1e-5 as the IK tool), the
  marker weights of the dataset's IKSetup_2019.xml (recorded in the recording's metadata by the
  ingest) and four weak scapula coordinate tasks that hold the scapula rhythm plausible.
  A marker that is missing in a frame is left out of that frame; a frame with fewer than
  ``min_markers`` markers is not solved: it is flagged and its q interpolated between solved
  neighbours (the flag says so);
- a 4th-order Butterworth low-pass at 3 Hz, zero phase (forward-backward, second-order
  sections), then central differences for qd and qdd (second order inside, one-sided at the
  ends, as MATLAB's ``gradient``).

``method="causal"`` is the same filter forward only (its group delay at 1 Hz is written into the
channels' ``group_delay_s_at_1hz``) and a causal three-point backward-difference
differentiator, exact for quadratics. ``method="kalman"`` (robot sessions; live mode's default)
is the low-delay estimator of :mod:`pipeline.kalman`: a steady-state Kalman filter on a
constant-acceleration model per coordinate, with the noise and band of the session's settings
(``angle_noise_rad``, ``angle_jerk_psd``), which gives q, qd and qdd from one state and lags the
motion by none of the Butterworth's ~140 ms. ``source="reference"`` takes q from the
recording's published IK (``/reference/ik``) instead of solving IK, so that comparisons with the
published MATLAB solutions use identical kinematics; it is filtered the same way.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass

import numpy as np
from scipy import signal

from pipeline import data, kalman, model
from pipeline.channel import Channel
from pipeline.dsp import filtfilt_matlab
from pipeline.errors import PipelineError
from pipeline.stage import Stage, StageContext

MARKERS = "/markers"
ROBOT = "/robot/joint_position"  # robot sessions (ingest ros2)
ROBOT_ELBOW_TOLERANCE_M = 0.03  # flange-implied elbow centre vs the model's: beyond it the brace calibration is wrong
REFERENCE_IK = "/reference/ik"
Q_UNFILTERED = "/kinematics/q_unfiltered"
Q = "/kinematics/q"
QD = "/kinematics/qd"
QDD = "/kinematics/qdd"
RESIDUALS = "/kinematics/marker_residuals"

SCAPULA_COORDINATES = ("scapula_abduction", "scapula_elevation", "scapula_upward_rot", "scapula_winging")

# Bits of the residual channel's ``flags``.
FLAG_MARKER_MISSING = 1  # solved without one or more markers
FLAG_TOO_FEW_MARKERS = 2  # not solved: q interpolated
FLAG_SOLVER_FAILED = 4  # the solver threw: q interpolated


@dataclass(frozen=True)
class Params:
    source: str = "ik"  # "ik": solve IK on /markers; "reference": the recording's published IK
    filter_order: int = 4  # Butterworth order of one pass
    cutoff_hz: float = 3.0
    # "zero_phase" (offline, the reference), "causal" (the same Butterworth forward only) or
    # "kalman" (robot sessions: the low-delay estimator, live mode's default)
    method: str = "zero_phase"
    frames: int = 0  # process only the first N frames (0: all), for quick checks
    scapula_weights: tuple[float, ...] = (1e-4, 1e-4, 2e-4, 1e-4)  # abduction, elevation, upward rot., winging
    ik_accuracy: float = 1e-5
    min_markers: int = 6  # fewer markers in a frame: not solved, flagged


# --- filtering and differentiation (shared with the live runner) -------------------------


def butter_sos(order: int, cutoff_hz: float, rate_hz: float) -> np.ndarray:
    """Second-order sections of a Butterworth low-pass."""
    if not 0 < cutoff_hz < rate_hz / 2:
        raise PipelineError(f"stage kinematics: cutoff_hz={cutoff_hz} must lie in (0, {rate_hz / 2:g}) Hz for {rate_hz:g} Hz data")
    if order < 1:
        raise PipelineError(f"stage kinematics: filter_order={order} must be at least 1")
    return signal.butter(order, cutoff_hz, btype="low", fs=rate_hz, output="sos")


def lowpass(x: np.ndarray, sos: np.ndarray, method: str) -> np.ndarray:
    """Filter along axis 0. Zero phase: forward and backward (the magnitude response squared).
    Causal: forward only, started in the steady state of the first sample."""
    if method == "zero_phase":
        return filtfilt_matlab(sos, x, axis=0)  # as the published pipeline (MATLAB's filtfilt)
    if method == "causal":
        zi = signal.sosfilt_zi(sos)[:, :, None] * x[0][None, None, :]
        y, _ = signal.sosfilt(sos, x, axis=0, zi=zi)
        return y
    raise PipelineError(f"stage kinematics: unknown method {method!r} (zero_phase or causal)")


# Causal three-point backward difference: exact for quadratics, (3 x_k - 4 x_{k-1} + x_{k-2}) / 2 dt.
BACKWARD_DIFF = np.array([1.5, -2.0, 0.5])


def differentiate(x: np.ndarray, time_s: np.ndarray, method: str) -> np.ndarray:
    """d/dt along axis 0: central differences (zero phase) or causal backward differences."""
    if method == "zero_phase":
        return np.gradient(x, time_s, axis=0, edge_order=1)
    dt = float(np.median(np.diff(time_s)))
    y = np.empty_like(x)
    y[2:] = (BACKWARD_DIFF[0] * x[2:] + BACKWARD_DIFF[1] * x[1:-1] + BACKWARD_DIFF[2] * x[:-2]) / dt
    y[1] = (x[1] - x[0]) / dt
    y[0] = 0.0  # nothing is known of the past: start at rest
    return y


def group_delay_s(sos: np.ndarray, rate_hz: float, method: str, derivatives: int = 0, at_hz: float = 1.0) -> float:
    """Group delay (s) at ``at_hz`` of the filter followed by ``derivatives`` differentiators."""
    if method == "zero_phase":
        return 0.0
    w = 2 * np.pi * at_hz / rate_hz
    b, a = signal.sos2tf(sos)
    _, gd = signal.group_delay((b, a), w=[w])
    total = float(gd[0])
    if derivatives:
        # The differentiator's zero at z = 1 only adds +90 deg of phase; its delay is that of
        # the rest of its response.
        _, h = signal.freqz(BACKWARD_DIFF, worN=[w - 1e-6, w + 1e-6])
        phase = np.unwrap(np.angle(h))
        total += derivatives * float(-(phase[1] - phase[0]) / 2e-6)
    return total / rate_hz


# --- inverse kinematics ------------------------------------------------------------------


def _coordinate_q_index(osim, mdl, state) -> np.ndarray:
    """Where each coordinate (model order) sits in the state's Q vector."""
    probe = osim.State(state)
    coords = mdl.getCoordinateSet()
    for i in range(coords.getSize()):
        coords.get(i).setValue(probe, 1000.0 + i, False)
    q = probe.getQ().to_numpy()
    return np.array([int(np.flatnonzero(q == 1000.0 + i)[0]) for i in range(coords.getSize())])


def solve_ik(markers: Channel, meta, params: Params, progress, frame_end_times: list | None = None
             ) -> tuple[np.ndarray, np.ndarray, np.ndarray, tuple[str, ...]]:
    """OpenSim IK of every frame: q (n, coordinates), per-marker errors (n, markers), flags.

    ``frame_end_times``, when given, receives ``time.perf_counter()`` after each frame (benchmarks).
    """
    import opensim as osim

    mdl, default_state = model.load(data.path(meta["model_file"]), meta.get("model_sha256"))
    info = model.info(data.path(meta["model_file"]))
    weights = json.loads(meta.get("ik_marker_weights", "{}"))
    if not weights:
        raise PipelineError("stage kinematics: the recording's metadata has no ik_marker_weights (re-ingest it)")
    unknown = [m for m in markers.names if m not in info.markers]
    if unknown:
        raise PipelineError(f"channel {markers.topic}: marker {unknown[0]} is not in the model {meta['model_file']}")
    if len(params.scapula_weights) != len(SCAPULA_COORDINATES):
        raise PipelineError(f"stage kinematics: scapula_weights needs {len(SCAPULA_COORDINATES)} values")

    table = osim.TimeSeriesTableVec3()
    table.setColumnLabels(list(markers.names))
    for t, row in zip(markers.time.tolist(), markers.values.tolist()):
        table.appendRow(t, osim.RowVectorVec3([osim.Vec3(*p) for p in row]))
    weight_set = osim.SetMarkerWeights()
    for name in markers.names:
        weight_set.cloneAndAppend(osim.MarkerWeight(name, float(weights.get(name, 0.0))))
    coordinate_tasks = osim.SimTKArrayCoordinateReference()
    coords = mdl.getCoordinateSet()
    for name, w in zip(SCAPULA_COORDINATES, params.scapula_weights):
        ref = osim.CoordinateReference(name, osim.Constant(coords.get(name).getDefaultValue()))
        ref.setWeight(float(w))
        coordinate_tasks.push_back(ref)
    solver = osim.InverseKinematicsSolver(mdl, osim.MarkersReference(table, weight_set), coordinate_tasks, math.inf)
    solver.setAccuracy(params.ik_accuracy)

    n, n_markers = len(markers), len(markers.names)
    q_index = _coordinate_q_index(osim, mdl, default_state)
    solver_order = None
    present = ~np.isnan(markers.values[:, :, 0])
    q = np.full((n, len(q_index)), np.nan)
    errors = np.full((n, n_markers), np.nan)
    flags = np.where(present.all(axis=1), 0, FLAG_MARKER_MISSING)
    state = osim.State(default_state)
    marker_errors = osim.SimTKArrayDouble()
    assembled = False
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
            continue
        q[k] = state.getQ().to_numpy()[q_index]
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
    return q, errors, flags, info.coordinates


def _fill_unsolved(q: np.ndarray, time_s: np.ndarray) -> np.ndarray:
    solved = ~np.isnan(q[:, 0])
    if not solved.any():
        raise PipelineError("stage kinematics: no frame could be solved (too few markers in every frame)")
    if solved.all():
        return q
    out = q.copy()
    for j in range(q.shape[1]):
        out[~solved, j] = np.interp(time_s[~solved], time_s[solved], q[solved, j])
    return out


# --- the stage ---------------------------------------------------------------------------


def run(ctx: StageContext, params: Params) -> dict[str, Channel]:
    if params.source not in ("ik", "reference", "robot"):
        raise PipelineError(f"stage kinematics: unknown source {params.source!r} (ik, reference or robot)")
    source_kind = "robot" if params.source == "ik" and ROBOT in ctx.channels and MARKERS not in ctx.channels else params.source
    topic = {"ik": MARKERS, "reference": REFERENCE_IK, "robot": ROBOT}[source_kind]
    if topic not in ctx.channels:
        raise PipelineError(f"stage kinematics with source={params.source} needs channel {topic}, which the recording lacks")
    source = ctx.channels[topic]
    if params.method == "kalman" and source_kind != "robot":
        raise PipelineError(f"stage kinematics: method=kalman is for robot sessions (its noise is the encoders'); "
                            f"channel {topic} is not a robot's")
    if params.frames < 0:
        raise PipelineError(f"stage kinematics: frames={params.frames} must be 0 (all) or positive")
    n = len(source) if params.frames == 0 else min(params.frames, len(source))
    if n < 3 * (2 * params.filter_order + 1):
        raise PipelineError(f"channel {topic}: {n} frames are too few to filter (need {3 * (2 * params.filter_order + 1)})")
    time_s = source.time[:n]
    t_ns = source.log_time_ns[:n]
    rate = 1.0 / float(np.median(np.diff(time_s)))

    if source_kind == "robot":
        q_raw, coordinates = robot_coordinates(source.values[:n], ctx.meta, ctx.progress)
        errors, flags, marker_names = np.zeros((n, 0)), np.zeros(n, dtype=int), ()
        used = np.zeros(n)
    elif source_kind == "ik":
        markers = Channel(source.topic, source.schema, source.names, source.units, t_ns, source.values[:n], source.attrs)
        q_raw, errors, flags, coordinates = solve_ik(markers, ctx.meta, params, ctx.progress)
        marker_names = markers.names
        used = (~np.isnan(markers.values[:, :, 0])).sum(axis=1)
    else:
        q_raw = source.values[:n]
        coordinates = source.names
        errors, flags, marker_names = _reference_residuals(ctx, n)
        used = np.zeros(n)

    info = model.info(data.path(ctx.meta["model_file"]))
    if tuple(coordinates) != info.coordinates:
        raise PipelineError(f"channel {topic}: coordinates differ from the model's {ctx.meta['model_file']}")
    units = info.coordinate_units()
    q_filled = _fill_unsolved(q_raw, time_s)
    if params.method == "kalman":
        est = KalmanFilter(_session(ctx.meta), rate, q_filled.shape[1])
        q, qd, qdd = np.empty_like(q_filled), np.empty_like(q_filled), np.empty_like(q_filled)
        for k in range(n):
            q[k], qd[k], qdd[k] = est(q_filled[k])
        design = {"design": est.tracker.describe()}
        delay = est.tracker.group_delay_s
    else:
        sos = butter_sos(params.filter_order, params.cutoff_hz, rate)
        q = lowpass(q_filled, sos, params.method)
        qd = differentiate(q, time_s, params.method)
        qdd = differentiate(qd, time_s, params.method)
        design = {}

        def delay(at_hz: float, derivatives: int) -> float:
            return group_delay_s(sos, rate, params.method, derivatives, at_hz)

    def attrs(derivatives: int, what: str) -> dict[str, str]:
        return {"sample_rate_hz": f"{rate:g}", "description": what, "filter": params.method,
                "group_delay_s_at_1hz": repr(delay(1.0, derivatives)), **design}

    rot = np.array([u == "rad" for u in units])
    gc = "pipeline.GeneralizedCoordinates"
    out = {
        Q_UNFILTERED: Channel(Q_UNFILTERED, gc, coordinates, units, t_ns, q_filled,
                              {"sample_rate_hz": f"{rate:g}", "source": source_kind,
                               "description": "inverse kinematics before filtering (unsolved frames interpolated, see flags)"}),
        Q: Channel(Q, gc, coordinates, units, t_ns, q, attrs(0, "filtered generalized coordinates")),
        QD: Channel(QD, gc, coordinates, tuple(np.where(rot, "rad/s", "m/s")), t_ns, qd, attrs(1, "generalized speeds")),
        QDD: Channel(QDD, gc, coordinates, tuple(np.where(rot, "rad/s^2", "m/s^2")), t_ns, qdd,
                     attrs(2, "generalized accelerations")),
        RESIDUALS: _residual_channel(t_ns, errors, used, flags, marker_names, rate),
    }
    return out


class RobotKinematics:
    """The model's 17 coordinates from the arm's joint angles, one frame at a time: the forward
    kinematics of the session's LBR model to the flange, the session's brace calibration to the
    humerus, the model's own glenohumeral joint to plane_elv, shoulder_elv and axial_rot (solved
    from the previous frame); every other coordinate at the model's default (the robot sees
    neither the scapula nor the thorax). Offline (:func:`robot_coordinates`) and live mode use
    this same object."""

    def __init__(self, meta):
        from pipeline.robot.session import Session
        from pipeline.robot.shoulder import Glenohumeral

        if "session" not in meta:
            raise PipelineError("recording metadata: a robot recording needs its 'session' calibration (ingest ros2 writes it)")
        self.session = Session.from_dict(json.loads(meta["session"]))
        self.forward = self.session.arm.forward  # the session's LBR model; bound once, called every frame
        model_file = data.path(meta["model_file"])
        self.gh = Glenohumeral(model_file)
        info = model.info(model_file)
        self.coordinates = info.coordinates
        mdl, _ = model.load(model_file, meta.get("model_sha256"))
        cs = mdl.getCoordinateSet()
        self.defaults = np.array([cs.get(i).getDefaultValue() for i in range(cs.getSize())])
        self.cols = [info.coordinates.index(c) for c in ("plane_elv", "shoulder_elv", "axial_rot")]
        self.arm = self.gh.elbow_in_humerus - self.gh.gh_in_humerus
        self.guess, self.previous = None, None
        self.flange = None  # the last frame's flange pose (base frame), for the forces
        self.worst_rotation_deg, self.worst_elbow_m = 0.0, 0.0

    def reset(self) -> None:
        """Forget the previous frames (after a gap in the stream)."""
        self.guess, self.previous = None, None

    def __call__(self, joints: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        self.flange = self.forward(joints)
        R_sh, elbow = self.session.humerus_from_flange(*self.flange)
        if self.guess is None:
            start = self.gh.coarse_angles(R_sh)
        elif self.previous is None:
            start = self.guess
        else:
            start = 2.0 * self.guess - self.previous  # the motion is smooth at 200 Hz: extrapolate
        self.previous = self.guess
        self.guess, residual = self.gh.angles(R_sh, start)
        q = self.defaults.copy() if out is None else out
        if out is not None:
            q[:] = self.defaults
        q[self.cols] = self.guess
        # The brace calibration must agree with the model: the elbow the flange implies against
        # the model's elbow at the fitted angles.
        self.worst_rotation_deg = max(self.worst_rotation_deg, math.degrees(residual))
        self.worst_elbow_m = max(self.worst_elbow_m, float(np.linalg.norm(elbow - R_sh @ self.arm)))
        return q

    def check(self) -> None:
        if self.worst_rotation_deg > 1.0 or self.worst_elbow_m > ROBOT_ELBOW_TOLERANCE_M:
            raise PipelineError(f"channel {ROBOT}: the brace calibration does not fit the model (humerus orientation off by "
                                f"{self.worst_rotation_deg:.2f} deg, elbow centre by {self.worst_elbow_m * 1000:.1f} mm; check "
                                f"the session's flange_to_elbow and humerus_in_flange)")


def robot_coordinates(joints: np.ndarray, meta, progress) -> tuple[np.ndarray, tuple[str, ...]]:
    """:class:`RobotKinematics` over every frame."""
    kin = RobotKinematics(meta)
    q = np.empty((len(joints), len(kin.coordinates)))
    for i, qj in enumerate(joints):
        kin(qj, q[i])
        if i % 200 == 0:
            progress(i + 1, len(joints))
    kin.check()
    return q, kin.coordinates


class CausalLowpass:
    """``lowpass(method="causal")`` one sample at a time: the same recurrence and start."""

    def __init__(self, sos: np.ndarray):
        self.sos = sos
        self._zi0 = signal.sosfilt_zi(sos)[:, :, None]
        self.zi = None

    def reset(self) -> None:
        self.zi = None

    def __call__(self, x: np.ndarray) -> np.ndarray:
        if self.zi is None:
            self.zi = self._zi0 * x[None, None, :]
        y, self.zi = signal.sosfilt(self.sos, x[None, :], axis=0, zi=self.zi)
        return y[0]


class CausalFilter:
    """``lowpass(method="causal")`` then ``differentiate(method="causal")`` twice, one sample at
    a time (the live runner's; the same recurrences and start as the offline functions, so a
    stream gives what the stage gives on the whole recording)."""

    def __init__(self, sos: np.ndarray, rate_hz: float, n: int):
        self.sos, self.dt, self.n = sos, 1.0 / rate_hz, n
        self.low = CausalLowpass(sos)
        self.reset()

    @property
    def zi(self):
        return self.low.zi

    def reset(self) -> None:
        self.low.reset()
        self.count = 0
        self.q_hist = np.zeros((2, self.n))  # q_{k-1}, q_{k-2}
        self.qd_hist = np.zeros((2, self.n))

    def __call__(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        q = self.low(x)
        qd = self._derivative(q, self.q_hist)
        qdd = self._derivative(qd, self.qd_hist)
        self.count += 1
        return q, qd, qdd

    def predict_next(self, x: np.ndarray, x_prev: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(q, qd) expected at the next sample: the filter's output for the raw samples' linear
        extrapolation (it depends on the newest sample only through its small feed-through)."""
        return self.predict(2.0 * x - x_prev)

    def group_delay_s(self, at_hz: float = 1.0) -> float:
        return group_delay_s(self.sos, 1.0 / self.dt, "causal", 0, at_hz)

    def describe(self) -> str:
        return f"butterworth causal: group delay at 1 Hz {self.group_delay_s() * 1e3:.1f} ms"

    def predict(self, x_next: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(q, qd) the next call would return for the raw sample ``x_next``, without changing
        the state (live mode builds the next frame's matrices from it ahead of time)."""
        if self.zi is None or self.count < 2:
            raise ValueError("no prediction before the third sample")
        y, _ = signal.sosfilt(self.sos, x_next[None, :], axis=0, zi=self.zi)
        q = y[0]
        qd = (BACKWARD_DIFF[0] * q + BACKWARD_DIFF[1] * self.q_hist[0] + BACKWARD_DIFF[2] * self.q_hist[1]) / self.dt
        return q, qd

    def _derivative(self, x: np.ndarray, hist: np.ndarray) -> np.ndarray:
        k = self.count
        if k == 0:
            d = np.zeros(self.n)
        elif k == 1:
            d = (x - hist[0]) / self.dt
        else:
            d = (BACKWARD_DIFF[0] * x + BACKWARD_DIFF[1] * hist[0] + BACKWARD_DIFF[2] * hist[1]) / self.dt
        hist[1] = hist[0]
        hist[0] = x
        return d


class KalmanFilter:
    """``method="kalman"`` one sample at a time, with :class:`CausalFilter`'s interface: q, qd,
    qdd from one state (no differentiator), so a stream gives what the stage gives."""

    def __init__(self, session, rate_hz: float, n: int):
        self.tracker = kalman.KalmanTracker(2, rate_hz, session.angle_noise_rad, session.angle_jerk_psd, n)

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


def live_filter(params: Params, meta, rate_hz: float, n: int):
    """The per-sample estimator of ``params.method`` (causal or kalman) for ``n`` coordinates at
    ``rate_hz``: live mode's, the same recurrences as the stage's."""
    if params.method == "kalman":
        return KalmanFilter(_session(meta), rate_hz, n)
    if params.method == "causal":
        return CausalFilter(butter_sos(params.filter_order, params.cutoff_hz, rate_hz), rate_hz, n)
    raise PipelineError(f"option --set kinematics.method={params.method}: live mode filters causally (causal or kalman)")


def _session(meta):
    from pipeline.robot.session import Session

    return Session.from_dict(json.loads(meta["session"]))


def _reference_residuals(ctx: StageContext, n: int):
    """For reference kinematics there is no IK; the residuals channel then only carries flags."""
    markers = ctx.channels.get(MARKERS)
    names = markers.names if markers is not None else ()
    return np.full((n, len(names)), np.nan), np.zeros(n, dtype=int), names


def _residual_channel(t_ns, errors, used, flags, marker_names, rate) -> Channel:
    """Per frame: RMS and largest error over the markers seen, which is worst, how many were
    present (used when the frame was solved), the flags and every marker's error."""
    seen = ~np.isnan(errors)
    counts = seen.sum(axis=1)
    sum_sq = np.sum(np.where(seen, errors, 0.0) ** 2, axis=1)
    rms = np.where(counts > 0, np.sqrt(sum_sq / np.maximum(counts, 1)), np.nan)
    masked = np.where(seen, errors, -np.inf)
    worst = np.where(counts > 0, np.argmax(masked, axis=1), -1) if errors.shape[1] else np.full(len(counts), -1)
    max_err = np.where(counts > 0, masked.max(axis=1), np.nan) if errors.shape[1] else np.full(len(counts), np.nan)
    counts = used
    names = ("rms", "max", "worst_marker", "markers_used", "flags") + tuple(f"error.{m}" for m in marker_names)
    units = ("m", "m", "index", "count", "flags") + ("m",) * len(marker_names)
    values = np.column_stack([rms, max_err, worst, counts, flags, errors]) if len(marker_names) else \
        np.column_stack([rms, max_err, worst, counts, flags])
    return Channel(RESIDUALS, "pipeline.MarkerResiduals", names, units, t_ns, values,
                   {"sample_rate_hz": f"{rate:g}", "markers": json.dumps(list(marker_names)),
                    "flag_bits": json.dumps({"marker_missing": FLAG_MARKER_MISSING,
                                             "too_few_markers": FLAG_TOO_FEW_MARKERS,
                                             "solver_failed": FLAG_SOLVER_FAILED}),
                    "description": "per-frame IK marker errors (distance model marker to measured, m)"})


STAGE = Stage(
    name="kinematics",
    reads=(),
    optional_reads=(MARKERS, REFERENCE_IK, ROBOT),
    writes=(Q_UNFILTERED, Q, QD, QDD, RESIDUALS),
    params=Params(),
    run=run,
    description="OpenSim IK of the markers (or the reference IK, or the robot's joints), Butterworth low-pass, q, qd, qdd",
)
