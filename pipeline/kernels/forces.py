"""The forces' maths: the robot's measured wrench as the wrench on the arm in the elbow frame.

Source (:func:`choose_source`): ``auto`` takes the external joint torques of the LBRState
through the arm's Jacobian (tau = J^T w, solved for w by least squares), as the driver's own
estimator does but without its 10 Hz filter, dead-band and lag; the wrench topic only when the
session says a real force-torque sensor publishes it (``force_torque_sensor = true``), or when
the recording has no external torques. The wrench topic of the lbr_fri_ros2_stack is that
estimator's output: a dead-band of 2 N / 0.5 N m subtracted, which shows as many exact zeros in a
component (or, for a clipping dead-band, steps of the threshold's size):
:func:`estimator_signature` finds it.

Frames: the forces are computed on the kinematics' clock, the joint-angle samples. Each frame
takes the measured sample by one rule, offline and live (:func:`align_wrench`): **the latest
sample at or before the frame's stamp** (a zero-order hold; a frame before the first sample
takes the first). Live mode cannot use a sample that has not arrived, so interpolating between
the samples either side of a frame, which only an offline run could do, would make offline and
live differ; with the hold they compute the same. Where the force stamps coincide with the
joints' (the stack stamps every topic of a cycle alike; the simulator's sessions) the rule picks
each frame's own sample.

For each frame (:func:`elbow_wrench`) its joint angles give the flange pose by forward
kinematics; the session's brace calibration gives the elbow centre and the humerus; the external
wrench on the robot (about the flange origin) is turned into the opposite wrench on the arm about
the elbow centre, in the elbow frame (x_el towards the GH centre, z_el the humerus z made
perpendicular, y_el = z_el x x_el): force_y, force_z and the torque about x_el.

Then it is low-passed (:func:`series_filter`; ``cutoff_hz``, zero phase, :func:`zero_phase_lowpass`)
with the design the kinematics use for the angles the RMR stage combines it with (Butterworth,
order 4, 3 Hz): the equations of motion then see forces and accelerations of one band. Measured
why (`pipeline simulate session`, 10 s at 100 Hz, 0.1 N m of noise on each joint torque, the
driver's 10 Hz filter; `validate session` force_error_N_max over the 12 exercise x K sessions):
0.70-1.33 N unfiltered, 0.22-0.42 N filtered. The 7 torques determine the 6-D flange wrench with
one equation to spare (the Jacobian's condition number 10-14 over an abduction; A4's torque moves
the elbow force most, 4-4.7 N per N m), so one raw sample gives the elbow force 0.5 N of noise:
ordinary least squares is already the best linear estimate for equal, independent joint noise,
and only averaging over time removes it. ``method`` ``causal`` and ``kalman`` are the
per-sample filters of live mode (:func:`live_filter`), run over the series.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy import signal

from pipeline import catalogue
from pipeline.kernels import kalman
from pipeline.errors import ParameterError, PipelineError
from pipeline.kernels.estimator import THRESHOLDS
from pipeline.kernels.elbow import Setup, elbow_axes, wrench_on_arm_in_elbow_frame

from pipeline.kernels import streams
from pipeline.kernels.filters import CausalLowpass, butter_sos
from pipeline.kernels.streams import SeriesFilter

WRENCH_NAMES = catalogue.WRENCH.names or ()  # force_x ... torque_z: the wrench topic's components, in this order
METHODS = ("zero_phase", "causal", "kalman")


@dataclass(frozen=True)
class Params:
    # auto: the external joint torques, or the wrench topic when the session has a real FT sensor;
    # "wrench" (the wrench topic) or "torque" (the external joint torques through J) to force one.
    source: str = field(default="auto", metadata={"choices": ("auto", "wrench", "torque")})
    # low-pass of the elbow wrench, as the kinematics stage's (0: none)
    cutoff_hz: float = field(default=3.0, metadata={"minimum": 0, "maximum": 500.0})
    filter_order: int = field(default=4, metadata={"minimum": 1, "maximum": 8})  # Butterworth order of one pass
    # zero_phase: forward and backward (offline, the reference); causal: forward only; kalman: the
    # low-delay estimator (pipeline.kernels.kalman, constant-velocity model, the session's wrench_noise
    # and wrench_accel_psd; cutoff_hz unused), live mode's default. As the kinematics' methods.
    method: str = field(default="zero_phase", metadata={"choices": ("zero_phase", "causal", "kalman")})


# The driver's FTEstimator dead-band (N, N m; in WRENCH_NAMES' order), as the simulator's copy
# of the estimator has it: subtracted from |force| and |torque|.
DEAD_BAND = THRESHOLDS
# A sensor's noise never gives exact zeros; a dead-band gives them whenever a component is small.
ZERO_SHARE = 0.02
ESTIMATE = "driver estimate (dead-band)"


def estimator_signature(values: np.ndarray) -> str:
    """What in a wrench series (n, 6; WRENCH_NAMES' order) shows the driver's dead-band, or ""
    when nothing does: a component exactly 0 in at least ``ZERO_SHARE`` of the samples, or
    jumps between 0 and about the threshold (a dead-band that clips instead of subtracting)."""
    tally = SignatureTally()
    tally.add(values)
    return tally.signature()


class SignatureTally:
    """:func:`estimator_signature` of a series added window by window (each sample once, in
    order): per component its zeros and the jumps at the edges between 0 and not 0."""

    def __init__(self) -> None:
        self.count = 0
        self.zeros = np.zeros(len(WRENCH_NAMES), dtype=np.int64)
        self.jumps: list[list[np.ndarray]] = [[] for _ in WRENCH_NAMES]
        self.last: np.ndarray | None = None  # the sample before the next window's first

    def add(self, values: np.ndarray) -> None:
        if not len(values):
            return
        both = values if self.last is None else np.vstack([self.last, values])
        for k in range(len(WRENCH_NAMES)):
            x = both[:, k]
            zero = x == 0.0
            edges = zero[1:] != zero[:-1]
            self.jumps[k].append(np.abs(np.diff(x))[edges])
            self.zeros[k] += int(zero[0 if self.last is None else 1:].sum())
        self.count += len(values)
        self.last = values[-1:].copy()

    def signature(self) -> str:
        for k, name in enumerate(WRENCH_NAMES):
            share = self.zeros[k] / self.count if self.count else float("nan")
            if share >= ZERO_SHARE:
                return f"{name} exactly 0 in {share:.0%} of the samples"
            jumps = np.concatenate(self.jumps[k]) if self.jumps[k] else np.zeros(0)
            if len(jumps) >= 3 and np.median(jumps) >= 0.8 * DEAD_BAND[k]:
                return f"{name} steps of {np.median(jumps):.2g} between 0 and the threshold {DEAD_BAND[k]:g}"
        return ""


def choose_source(requested: str, session: Setup, have_wrench: bool, have_torque: bool) -> tuple[str, str]:
    """(``wrench`` or ``torque``, why) for a requested source; offline and live mode both call this."""
    if requested not in ("auto", "wrench", "torque"):
        raise ParameterError("source", "is unknown (auto, wrench or torque)", requested)
    if requested != "auto":
        return requested, f"forces.source={requested}"
    if session.force_torque_sensor:
        if not have_wrench:
            raise PipelineError(f"stage forces: the session says a force-torque sensor publishes {session.wrench_topic}, "
                                f"but the recording has no {catalogue.WRENCH.topic}")
        return "wrench", "the session's force_torque_sensor = true"
    if have_torque:
        return "torque", "the external joint torques (default)"
    return "wrench", f"no external joint torques ({catalogue.EXTERNAL_TORQUE.topic}) in the recording"


def align_wrench(frame_ns: np.ndarray, sample_ns: np.ndarray, values: np.ndarray) -> np.ndarray:
    """The measured samples at the frames: for each frame stamp the latest sample stamped at or
    before it (zero-order hold; before the first sample, the first). ``sample_ns`` ascending,
    ``values`` one row per sample; a scalar ``frame_ns`` gives one row. Offline and live mode
    both call this (why this rule: the module's docstring)."""
    if len(sample_ns) == 0:
        raise PipelineError("stage forces: no force samples to align to the frames")
    index = np.searchsorted(sample_ns, frame_ns, side="right") - 1
    return values[np.maximum(index, 0)]


def elbow_wrench(session: Setup, joints: np.ndarray, measured: np.ndarray, use: str,
                 flange: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
    """(force_y, force_z, torque_x) on the arm in the elbow frame from one sample: the joint
    angles and either the flange wrench (force, torque; flange coordinates) or the external
    joint torques. ``flange``: the joints' forward kinematics when already known. Offline and
    live mode both call this."""
    arm = session.arm
    p_f, R_f = arm.forward(joints) if flange is None else flange
    if use == "wrench":
        force, torque = R_f @ measured[:3], R_f @ measured[3:6]
    else:
        # tau = J^T w: the wrench at the flange (base frame) by least squares, as the driver's
        # force-torque broadcaster estimates it with the Jacobian's pseudo-inverse.
        w = np.linalg.lstsq(arm.jacobian(joints).T, measured, rcond=None)[0]
        force, torque = w[:3], w[3:]
    R_sh, elbow_s = session.humerus_from_flange(p_f, R_f)
    elbow_b = session.to_base(elbow_s)
    axes = elbow_axes(elbow_b, np.asarray(session.shoulder_in_base), session.R_base_shoulder @ R_sh[:, 2])
    return wrench_on_arm_in_elbow_frame(force, torque, p_f, elbow_b, axes)


# --- filtering -----------------------------------------------------------------------------


def _extension_sizes(n: int, rate_hz: float, cutoff_hz: float) -> tuple[int, int]:
    """(m, pad): the frames the end line is fitted over (the filter's time scale, 1 / cutoff),
    and the samples each end is extended by."""
    m = min(n, max(3, int(round(rate_hz / cutoff_hz))))
    return m, min(n - 1, 3 * m)


def _line_extension(m: int, pad: int):
    """An end's odd reflection about the straight line fitted over its first ``m`` frames."""
    def end_value(values: np.ndarray, t: np.ndarray) -> np.ndarray:
        A = np.column_stack([np.ones(len(t)), t - t[0]])
        return np.linalg.lstsq(A, values, rcond=None)[0][0]

    def extend(x: np.ndarray, t: np.ndarray, at_start: bool) -> np.ndarray:
        if at_start:
            return 2 * end_value(x[:m], t[:m]) - x[pad:0:-1]
        return 2 * end_value(x[::-1][:m], t[::-1][:m]) - x[-2:-pad - 2:-1]
    return extend


def zero_phase_lowpass(x: np.ndarray, time_s: np.ndarray, sos: np.ndarray, rate_hz: float, cutoff_hz: float) -> np.ndarray:
    """Forward and backward along axis 0, each end extended by its odd reflection about the
    straight line fitted over the filter's time scale (1 / cutoff). The usual reflection about
    the end sample itself pins the output to that one sample, noise and all (measured: 1.03 N at
    t = 0 of a torque-route session, 0.41 N elsewhere). The whole session at once: the stage
    feeds :func:`series_filter`'s, window by window."""
    n = len(x)
    m, pad = _extension_sizes(n, rate_hz, cutoff_hz)
    extend = _line_extension(m, pad)
    extended = np.concatenate([extend(x, time_s, True), x, extend(x, time_s, False)])
    return signal.sosfiltfilt(sos, extended, axis=0, padtype=None)[pad:pad + n]


class KalmanLowpass:
    """``method="kalman"`` one sample at a time: the wrench estimate of a constant-velocity
    tracker (:mod:`pipeline.kernels.kalman`)."""

    def __init__(self, session: Setup, rate_hz: float):
        self.tracker = kalman.KalmanTracker(1, rate_hz, session.wrench_noise, session.wrench_accel_psd, 3,
                                            names=("wrench_noise", "wrench_accel_psd"))

    def reset(self) -> None:
        self.tracker.reset()

    def __call__(self, x: np.ndarray) -> np.ndarray:
        return self.tracker(x)[0].copy()

    def describe(self) -> str:
        return self.tracker.describe()


def live_filter(p: Params, session: Setup, rate_hz: float) -> KalmanLowpass | CausalLowpass | None:
    """The per-sample elbow-wrench filter of ``p.method`` (causal or kalman; None: no filter),
    the stage's own recurrence: live mode's."""
    if p.method == "kalman":
        return KalmanLowpass(session, rate_hz)
    if p.method != "causal":
        raise ParameterError("method", "is not causal: live mode filters causally (causal or kalman)", p.method)
    return CausalLowpass(butter_sos(p.filter_order, p.cutoff_hz, rate_hz)) if p.cutoff_hz > 0 else None


def check_method(p: Params) -> None:
    if p.method not in METHODS:
        raise ParameterError("method", "is unknown (zero_phase, causal or kalman)", p.method)


def series_filter(p: Params, session: Setup, n: int, rate_hz: float) -> tuple[SeriesFilter, str]:
    """The filter of ``p.method`` for the elbow wrench of a session of ``n`` frames, fed window
    by window, and a description of it for the channel's attributes ("none" when ``cutoff_hz``
    is 0)."""
    check_method(p)
    if p.method == "kalman":
        kalman_filter = KalmanLowpass(session, rate_hz)
        return SeriesFilter("kalman", n, rate_hz, 0, per_sample=lambda x: (kalman_filter(x),)), kalman_filter.describe()
    if not p.cutoff_hz > 0:
        return SeriesFilter("none", n, rate_hz, 0), "none"
    sos = butter_sos(p.filter_order, p.cutoff_hz, rate_hz)
    described = f"butterworth order {p.filter_order} at {p.cutoff_hz:g} Hz, {p.method.replace('_', ' ')}"
    if p.method == "zero_phase":
        m, pad = _extension_sizes(n, rate_hz, p.cutoff_hz)
        return SeriesFilter("zero_phase", n, rate_hz, 0, sos, extend=_line_extension(m, pad), edge=max(m, pad + 1)), described
    return SeriesFilter("causal", n, rate_hz, 0, sos), described


def context_s(p: Params, rate_hz: float) -> float:
    """The context the stage's windows need at ``rate_hz`` (:func:`pipeline.kernels.streams.context_s`)."""
    if p.method != "zero_phase" or not p.cutoff_hz > 0:
        return streams.context_s(None, rate_hz, 0)
    return streams.context_s(lambda rate: butter_sos(p.filter_order, p.cutoff_hz, rate), rate_hz, 0)
