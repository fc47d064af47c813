"""A KUKA LBR session simulator: a synthetic session bag as the lbr_fri_ros2_stack records it.

The subject moves the arm along a prescribed, smooth glenohumeral trajectory; the brace makes the
flange follow the elbow; the robot's Cartesian impedance controller, with the start pose as its
reference, pushes back. The robot model is the session's (``session.robot``, kinematics and
gravity from :mod:`pipeline.kernels.lbr`). What the bag holds is what the stack publishes, at
``rate_hz`` (the controller_manager's update_rate, 100 Hz by default); its settings and the
reasons are in the source (lbr-stack/lbr_fri_ros2_stack 218d723, lbr-stack/lbr_fri_idl fri-1
e422bff / fri-2 a54bc11, the FRI SDK's friClientIf.h):

- ``/<robot_name>/joint_states`` (sensor_msgs/JointState; joint_state_broadcaster): header stamp
  the cycle's time on the ROS clock, frame_id "", names ``<robot_name>_A1`` ..; position the
  measured joint positions (encoder noise); velocity as the driver fills it
  (SystemInterface::compute_hw_velocity_: the measured positions' backward difference over the
  controller's own time stamps); effort the *measured* joint torque (the ``effort`` interface is
  ``measured_torque``), which holds gravity: gravity_torque(q) + the external torque, 10 Hz
  filtered by the driver like the external torque.
- ``/<robot_name>/state`` (lbr_fri_idl/LBRState of branch ``fri``, 372 bytes fri-1 / 316 fri-2;
  lbr_state_broadcaster): sample_time 1/rate; session_state 4 COMMANDING_ACTIVE,
  connection_quality 3 EXCELLENT, safety_state 0 NORMAL_OPERATION, operation_mode 2
  AUTOMATIC_MODE, drive_state 2 ACTIVE (the FRI enum: 1 is TRANSITIONING), client_command_mode 1
  POSITION (the stack's default client_command_mode), overlay_type 1 JOINT (a joint position
  overlay), control_mode 1 CART_IMP_CONTROL_MODE (the robot application's Cartesian impedance);
  time_stamp_sec/_nano_sec on the KUKA controller's own clock (Unix time of an unsynchronised
  clock: ``controller_clock_offset_s`` from the ROS clock, drifting by
  ``controller_clock_drift_ppm``); measured_joint_position; commanded_joint_position (fri-1) and
  ipo_joint_position the impedance reference (the start pose: the client holds it); the
  driver's filtered measured_torque and external_torque; commanded_torque the noise-free
  measured torque (quasi-static: the controller commands what it then measures);
  tracking_performance 1.0. No header: the bag's log time (the recorder's receive time,
  ``receive_latency_s`` after the cycle) is its only ROS-clock time.
- ``/<robot_name>/force_torque_broadcaster/wrench`` (geometry_msgs/WrenchStamped, frame
  ``<robot_name>_link_ee``, the cycle's joint_states stamp): the driver's estimate
  (:mod:`pipeline.kernels.estimator`: damped pseudo-inverse, dead-band subtracted, one cycle late)
  from the filtered external torques, not a sensor.

Sign convention: external_torque = J^T w, w the wrench on the robot at the flange (base frame),
as the driver's estimator reads it; KUKA's external torque is the measured torque less the
robot's model torque, so measured = gravity_torque(q) + external (both with one noise sample:
the external torque is computed from the measured one). The robot's own dynamics (inertia,
Coriolis) are not modelled: the movements are slow, and the model torque removes them in the
external torque anyway.

Noise: encoder (``joint_noise_rad``) and joint torque (``joint_torque_noise_nm``) noise, both
1 sigma. ``--no-noise`` means exact sensors and no torque filter (a driver configured with a
cutoff above its rate); the estimator stays the driver's: its dead-band and lag remain.

The ground truth (angles and the wrench on the arm in the elbow frame, before noise and
filtering) goes into the truth file (:func:`truth_path`).

Impedance law: F = K (x_ref - x) + D (0 - xdot) for the 6-D flange pose (rotation error as an
axis-angle vector), K = diag(K_pos I, K_rot I), D by double diagonalisation with damping ratio
``damping_ratio`` against the Cartesian inertia ``cartesian_inertia``. The LBR's link inertias
are not in robot.md, so that inertia is a stated parameter (default 4 kg, 0.05 kg m^2 about each
axis: a typical apparent inertia of a 7 kg-class arm at its flange), not derived.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field, replace
from functools import cache
from pathlib import Path

import numpy as np
from scipy import linalg

from pipeline.store.atomic import replacing
from pipeline.errors import PipelineError
from pipeline.robot import bag_writer, messages
from pipeline.kernels import estimator, lbr
from pipeline.robot.limits import MAX_DURATION_S, MIN_RANGE_DEG
from pipeline.robot.limits import MAX_STIFFNESS_N_PER_M as MAX_STIFFNESS
from pipeline.robot.session import SETTINGS, Session, _Bad, elbow_axes, wrench_on_arm_in_elbow_frame
from pipeline.robot.stack import RELEASES
from pipeline.models.shoulder import Glenohumeral

EXERCISES = {
    # plane_elv, axial_rot (deg), shoulder_elv from -> to (deg): robot.md's instructions
    "abduction": (0.0, 0.0, 30.0, 80.0),
    "adduction": (0.0, 0.0, 80.0, 30.0),
    "flexion": (90.0, -90.0, 30.0, 80.0),
    "extension": (90.0, -90.0, 80.0, 30.0),
}
FRI_BRANCHES = ("fri-1", "fri-2")

# KUKA FRI enums (friClientIf.h) as a Cartesian impedance session with the stack's defaults sets them.
SESSION_STATE_COMMANDING_ACTIVE = 4
CONNECTION_QUALITY_EXCELLENT = 3
SAFETY_STATE_NORMAL_OPERATION = 0
OPERATION_MODE_AUTOMATIC = 2
DRIVE_STATE_ACTIVE = 2
CLIENT_COMMAND_MODE_POSITION = 1
OVERLAY_TYPE_JOINT = 1
CONTROL_MODE_CART_IMP = 1

# Kept for modules that still import them (tests/test_robot_sessions.py); the texts are messages.py's.
JOINT_STATE_MSGDEF = messages.joined(messages.JOINT_STATE)
WRENCH_STAMPED_MSGDEF = messages.joined(messages.WRENCH_STAMPED)
LBR_STATE_MSGDEF = messages.definition(messages.LBR_STATE, "fri-1")

START_NS = 1_700_000_000_000_000_000  # the ROS clock at the session's first cycle


@dataclass(frozen=True)
class Settings:
    exercise: str = "abduction"
    stiffness: float = 30.0  # N/m, positional
    rotational_stiffness: float = 50.0  # N m/rad
    damping_ratio: float = 0.7
    cartesian_inertia: tuple[float, float] = (4.0, 0.05)  # kg, kg m^2
    duration: float = 10.0  # s
    rate_hz: float = 100.0  # the controller_manager's update_rate
    fri: str = "fri-1"  # the lbr_fri_idl branch the driver was built with
    stack: str = "rolling"  # the lbr_fri_ros2_stack release whose conventions the bag has (robot.stack)
    seed: int = 0
    sway_deg: float = 2.0  # slow sway of the two angles the exercise keeps still
    joint_noise_rad: float = 2e-5  # encoder noise (1 sigma)
    joint_torque_noise_nm: float = 0.1  # joint torque sensor noise (1 sigma)
    torque_filter_hz: float = estimator.TORQUE_CUTOFF_HZ  # the driver's torque low-pass (0: none)
    ft_damping: float = estimator.DAMPING
    ft_thresholds: tuple[float, ...] = estimator.THRESHOLDS
    ft_update_hz: float = estimator.UPDATE_RATE_HZ
    controller_clock_offset_s: float = -2_678_400.123  # the KUKA clock, 31 days behind the ROS clock
    controller_clock_drift_ppm: float = 20.0
    receive_latency_s: float = 0.0004  # cycle -> the recorder's receive time

    def check(self) -> None:
        if self.exercise not in EXERCISES and self.exercise != "calibration":
            raise PipelineError(f"option --exercise: unknown exercise {self.exercise!r} (one of {', '.join(EXERCISES)})")
        # Written as "not (good)" so that a nan, which compares false with everything, fails too.
        if not (math.isfinite(self.stiffness) and self.stiffness > 0 and self.rotational_stiffness > 0):
            raise PipelineError("option --stiffness: must be positive")
        if not self.stiffness <= MAX_STIFFNESS:
            raise PipelineError(f"option --stiffness: {self.stiffness:g} N/m is beyond {MAX_STIFFNESS:g} N/m "
                                "(the robot's Cartesian impedance goes to 5000 N/m)")
        if not math.isfinite(self.duration):
            raise PipelineError(f"option --duration: {self.duration} is not a finite number")
        if not self.duration >= 3.0:
            raise PipelineError(f"option --duration: {self.duration} s is too short (at least 3 s: 1 s holds at both ends)")
        if not self.duration <= MAX_DURATION_S:
            raise PipelineError(f"option --duration: {self.duration:g} s is beyond {MAX_DURATION_S:g} s (a session)")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise PipelineError(f"option --seed: {self.seed!r}, expected a whole number of at least 0")
        if not 1.0 <= self.rate_hz <= 10_000.0:
            raise PipelineError(f"option --rate-hz: {self.rate_hz} Hz is not a controller rate (the stack runs 100 to 1000 Hz)")
        if self.fri not in FRI_BRANCHES:
            raise PipelineError(f"option --fri: {self.fri!r}, expected 1 or 2")
        if self.stack not in RELEASES:
            raise PipelineError(f"option --stack: {self.stack!r}, expected one of {', '.join(RELEASES)}")

    def without_noise(self) -> "Settings":
        return replace(self, joint_noise_rad=0.0, joint_torque_noise_nm=0.0, torque_filter_hz=0.0)


def trajectory(settings: Settings) -> tuple[np.ndarray, np.ndarray]:
    """(time s, angles deg (n, 3)): hold 1 s, a minimum-jerk sweep of shoulder elevation, hold
    1 s; the other two angles sway by ``sway_deg`` over the session (a subject is never still)."""
    pe0, ar0, se_a, se_b = EXERCISES[settings.exercise]
    t = _times(settings.duration, settings.rate_hz)
    s = np.clip((t - 1.0) / (settings.duration - 2.0), 0.0, 1.0)
    blend = s ** 3 * (10 - 15 * s + 6 * s ** 2)
    se = se_a + (se_b - se_a) * blend
    phase = 2 * math.pi * t / settings.duration
    pe = pe0 + settings.sway_deg * np.sin(phase)
    ar = ar0 + settings.sway_deg * np.sin(phase + 1.0)
    return t, np.column_stack([pe, se, ar])


def _times(duration: float, rate_hz: float) -> np.ndarray:
    return np.arange(int(round(duration * rate_hz)) + 1) / rate_hz


def damping_matrix(stiffness: np.ndarray, inertia: np.ndarray, ratio: float) -> np.ndarray:
    """Double diagonalisation (Albu-Schaeffer et al. 2003): with K = Q^-T diag(k) Q^-1 and
    Lambda = Q^-T Q^-1, D = Q^-T diag(2 ratio sqrt(k)) Q^-1."""
    k, V = linalg.eigh(stiffness, inertia)  # V^T Lambda V = I, V^T K V = diag(k)
    Q_inv = np.linalg.inv(V)
    return Q_inv.T @ np.diag(2.0 * ratio * np.sqrt(np.maximum(k, 0.0))) @ Q_inv


@dataclass
class Simulation:
    time: np.ndarray  # (n,) s, from the first cycle
    angles_deg: np.ndarray  # (n, 3) truth
    joints: np.ndarray  # (n, 7) rad, noise-free
    wrench_on_robot: np.ndarray  # (n, 6) flange frame: force N, torque N m, noise-free
    elbow_wrench: np.ndarray  # (n, 3) force_y, force_z, torque_x on the arm, elbow frame (truth)
    joints_measured: np.ndarray  # (n, 7) rad, encoder noise
    wrench_measured: np.ndarray  # (n, 6) the driver's estimate as published (ee frame)
    external_torque: np.ndarray  # (n, 7) J^T w (base-frame wrench on the robot), noise-free
    external_torque_measured: np.ndarray  # (n, 7) as the driver holds it: noise, 10 Hz filter
    # As the driver holds them; None: derived when writing (external torque, a difference, ...).
    measured_torque: np.ndarray | None = None  # (n, 7) gravity + external, noise, filter
    velocity: np.ndarray | None = None  # (n, 7) rad/s, the driver's backward difference
    commanded_torque: np.ndarray | None = None  # (n, 7)
    reference_joints: np.ndarray | None = None  # (7,) the impedance reference (commanded, ipo)
    gravity_torque: np.ndarray | None = None  # (n, 7) of the true joints, noise-free
    elbow_in_base: np.ndarray | None = None  # (n, 3) m, truth
    extra: dict = field(default_factory=dict)  # what the truth file's metadata adds (calibration centre)


def _first_pose(session: Session, settings: Settings, p: np.ndarray, R: np.ndarray) -> np.ndarray:
    """The arm's posture at the movement's first pose; out of reach, the error says which of the
    session's settings placed the flange there (they are the user's to correct, not the arm)."""
    try:
        return session.arm.inverse_from_scratch(p, R, seed=settings.seed)
    except PipelineError:
        raise PipelineError(
            f"simulate: the {session.robot} cannot reach the {settings.exercise or 'movement'}'s first pose: the flange "
            f"at {np.round(p, 3).tolist()} m ({float(np.linalg.norm(p)):.2f} m from the base) follows from the "
            f"session's shoulder_in_base {list(session.shoulder_in_base)} m, shoulder_rotation_x_deg "
            f"{session.shoulder_rotation_x_deg:g}, flange_to_elbow {list(session.flange_to_elbow)} m and "
            f"humerus_in_flange; check them") from None


def _patients_arm(session: Session, gh: Glenohumeral) -> Glenohumeral:
    """The arm of the session's own model when it names one (``model``), else ``gh``: ingest
    makes that model the bag's recording's, so the simulated arm must be it for the truth to be
    the recording's. Checked as ingest checks it, so a model that cannot be read is refused here
    (naming the file), not after the bag is written."""
    if not session.model or gh.model_file == str(Path(session.model).resolve()):
        return gh
    return _arm_of(str(Path(session.model).resolve()))


@cache
def _arm_of(path: str) -> Glenohumeral:
    from pipeline.models import model_input

    try:
        model_input.check_usable(Path(path))
    except PipelineError as exc:
        raise PipelineError(f"session setting 'model': {exc}") from None
    return Glenohumeral(path)


def simulate(session: Session, gh: Glenohumeral, settings: Settings,
             path: tuple[np.ndarray, np.ndarray] | None = None) -> Simulation:
    """The session along ``path`` (time s, GH angles deg), default the exercise's :func:`trajectory`;
    the arm is the session's own model when it names one (:func:`_patients_arm`)."""
    settings.check()
    gh = _patients_arm(session, gh)
    t, angles = trajectory(settings) if path is None else path
    n = len(t)
    arm = session.arm
    rng = np.random.default_rng(settings.seed)
    K = np.diag([settings.stiffness] * 3 + [settings.rotational_stiffness] * 3)
    m, j = settings.cartesian_inertia
    D = damping_matrix(K, np.diag([m] * 3 + [j] * 3), settings.damping_ratio)
    joints = np.empty((n, 7))
    p_fl = np.empty((n, 3))
    R_fl = np.empty((n, 3, 3))
    elbows = np.empty((n, 3))
    humerus_z = np.empty((n, 3))
    for i in range(n):
        R_sh = gh.humerus_rotation(np.radians(angles[i]))
        elbow_s = R_sh @ (gh.elbow_in_humerus - gh.gh_in_humerus)
        p, R = session.flange_from_humerus(R_sh, elbow_s)
        if i == 0:
            q = _first_pose(session, settings, p, R)
        else:
            q, ok = arm.inverse(p, R, joints[i - 1])
            if not ok:
                raise PipelineError(f"simulate: the {session.robot} cannot follow the {settings.exercise} at t = {t[i]:.3f} s "
                                    f"(pose beyond reach or joint limits)")
        joints[i], p_fl[i], R_fl[i] = q, p, R
        elbows[i] = session.to_base(elbow_s)
        humerus_z[i] = session.R_base_shoulder @ R_sh[:, 2]
    gh_base = np.asarray(session.shoulder_in_base)
    # Impedance force on the arm (base frame, at the flange), from the pose and its rate.
    dt = 1.0 / settings.rate_hz
    v = np.gradient(p_fl, dt, axis=0)
    omega = np.zeros((n, 3))
    for i in range(1, n - 1):
        omega[i] = lbr.rotation_error(R_fl[i + 1], R_fl[i - 1]) / (2 * dt)
    wrench_on_robot = np.empty((n, 6))
    elbow_wrench = np.empty((n, 3))
    external_torque = np.empty((n, 7))
    gravity = np.empty((n, 7))
    for i in range(n):
        x_err = np.concatenate([p_fl[0] - p_fl[i], lbr.rotation_error(R_fl[0], R_fl[i])])
        f_arm = K @ x_err - D @ np.concatenate([v[i], omega[i]])  # the robot's wrench on the arm
        w_robot = -f_arm  # what the robot senses: the arm's reaction
        external_torque[i] = arm.jacobian(joints[i]).T @ w_robot
        gravity[i] = arm.gravity_torque(joints[i])
        wrench_on_robot[i] = np.concatenate([R_fl[i].T @ w_robot[:3], R_fl[i].T @ w_robot[3:]])
        axes = elbow_axes(elbows[i], gh_base, humerus_z[i])
        elbow_wrench[i] = wrench_on_arm_in_elbow_frame(w_robot[:3], w_robot[3:], p_fl[i], elbows[i], axes)

    # The controller: encoders and torque sensors. One sample more at the front: the cycle
    # before the recording started, from which the driver's first velocity is differenced.
    enc = rng.normal(scale=settings.joint_noise_rad, size=(n + 1, 7)) if settings.joint_noise_rad else np.zeros((n + 1, 7))
    q_meas = np.vstack([joints[:1], joints]) + enc
    torque_noise = rng.normal(scale=settings.joint_torque_noise_nm, size=(n, 7)) if settings.joint_torque_noise_nm else 0.0
    external_raw = external_torque + torque_noise
    measured_raw = gravity + external_raw

    # The driver: torque filters (state interface), velocity, the estimator's thread.
    ext_filter = estimator.ExponentialFilter(settings.torque_filter_hz, dt)
    meas_filter = estimator.ExponentialFilter(settings.torque_filter_hz, dt)
    external_f = np.array([ext_filter.step(x) for x in external_raw])
    measured_f = np.array([meas_filter.step(x) for x in measured_raw])
    dt_controller = dt * (1.0 + settings.controller_clock_drift_ppm * 1e-6)
    velocity = np.diff(q_meas, axis=0) / dt_controller
    ft = estimator.FTEstimator(arm, dt, cutoff_hz=0.0, damping=settings.ft_damping, thresholds=settings.ft_thresholds,
                               update_every=max(1, int(round(settings.rate_hz / settings.ft_update_hz))))
    wrench_estimate = np.array([ft.step(q_meas[i + 1], external_f[i]) for i in range(n)])
    return Simulation(t, np.asarray(angles, dtype=float), joints, wrench_on_robot, elbow_wrench, q_meas[1:], wrench_estimate,
                      external_torque, external_f, measured_torque=measured_f, velocity=velocity,
                      commanded_torque=gravity + external_torque, reference_joints=joints[0].copy(),
                      gravity_torque=gravity, elbow_in_base=elbows)


# --- the calibration movement --------------------------------------------------------------

@dataclass(frozen=True)
class Calibration:
    center: tuple[float, float, float]  # m, the GH centre in the robot base frame
    duration: float = 20.0  # s
    range_deg: float = 40.0  # peak to peak of elevation and plane of elevation
    plane_elv_deg: float = 30.0  # the comfortable pose the swing is about
    shoulder_elv_deg: float = 55.0
    axial_rot_deg: float = 0.0
    axial_sway_deg: float = 5.0
    stiffness: float = 5.0  # N/m: the robot compliant, following the arm
    rotational_stiffness: float = 5.0  # N m/rad

    def check(self) -> None:
        if len(self.center) != 3 or not all(map(math.isfinite, self.center)):
            raise PipelineError("option --center: expected X,Y,Z in m")
        # The centre becomes the session's shoulder_in_base: the same range (within the arm's reach).
        try:
            SETTINGS["shoulder_in_base"].parse(list(self.center))
        except _Bad as bad:
            raise PipelineError(f"option --center{bad}") from None
        if not MIN_RANGE_DEG <= self.range_deg <= 90.0:
            raise PipelineError(f"option --range-deg: {self.range_deg} deg, expected {MIN_RANGE_DEG:g} to 90")
        if not math.isfinite(self.duration):
            raise PipelineError(f"option --duration: {self.duration} is not a finite number")
        if not self.duration >= 5.0:
            raise PipelineError(f"option --duration: {self.duration} s is too short for a calibration (at least 5 s)")
        if not self.duration <= MAX_DURATION_S:
            raise PipelineError(f"option --duration: {self.duration:g} s is beyond {MAX_DURATION_S:g} s (a calibration)")


def calibration_path(cal: Calibration, rate_hz: float) -> tuple[np.ndarray, np.ndarray]:
    """Hold 1 s, then elevation and plane of elevation swing over ``range_deg`` (peak to peak) at
    two frequencies (a Lissajous figure, so the elbow covers a patch of the sphere, not one arc),
    the amplitude faded in and out over ``fade`` s; axial rotation sways; hold 1 s."""
    t = _times(cal.duration, rate_hz)
    moving = cal.duration - 2.0
    s = np.clip((t - 1.0) / moving, 0.0, 1.0)
    fade = 1.5
    ramp = np.clip(np.minimum(s, 1.0 - s) * moving / fade, 0.0, 1.0)
    envelope = ramp ** 3 * (10 - 15 * ramp + 6 * ramp ** 2)  # minimum-jerk fade: smooth velocity
    tau = s * moving
    half = cal.range_deg / 2.0
    cycles = max(1.0, round(moving / 6.0))  # a slow swing: about 6 s a period
    se = cal.shoulder_elv_deg + half * envelope * np.sin(2 * math.pi * cycles * tau / moving)
    pe = cal.plane_elv_deg + half * envelope * np.sin(2 * math.pi * (cycles + 0.5) * tau / moving)
    ar = cal.axial_rot_deg + cal.axial_sway_deg * envelope * np.sin(2 * math.pi * tau / moving)
    return t, np.column_stack([pe, se, ar])


def simulate_calibration(session: Session, gh: Glenohumeral, cal: Calibration,
                         settings: Settings) -> tuple[Simulation, Session, Settings]:
    """The arm swung about the shoulder with the brace on, the shoulder at ``cal.center``: the
    simulation, and the session and settings it was made with (to write the bag and truth)."""
    cal.check()
    x, y, z = (float(c) for c in cal.center)
    session = replace(session, shoulder_in_base=(x, y, z))
    settings = replace(settings, exercise="calibration", stiffness=cal.stiffness, duration=cal.duration,
                       rotational_stiffness=cal.rotational_stiffness)
    settings.check()
    sim = simulate(session, gh, settings, calibration_path(cal, settings.rate_hz))
    sim.extra = {"center_m": list(map(float, cal.center)), "calibration": asdict(cal)}
    return sim, session, settings


# --- the bag -------------------------------------------------------------------------------

def topics(session: Session, fri: str = "fri-1") -> list[bag_writer.Topic]:
    return [bag_writer.Topic(topic, ros_type, messages.definition(ros_type, fri), type_hash=messages.type_hash(ros_type, fri))
            for topic, ros_type in ((session.joint_states_topic, messages.JOINT_STATE),
                                    (session.wrench_topic, messages.WRENCH_STAMPED),
                                    (session.state_topic, messages.LBR_STATE))]


def _stamp(t_ns: int) -> dict:
    return {"sec": int(t_ns // 1_000_000_000), "nanosec": int(t_ns % 1_000_000_000)}


def bag_messages(sim: Simulation, session: Session, settings: Settings, start_ns: int = START_NS):
    """The session's messages in receive (log-time) order, cycle by cycle."""
    n = len(sim.time)
    rate = 1.0 / float(np.median(np.diff(sim.time))) if n > 1 else settings.rate_hz
    measured = sim.measured_torque if sim.measured_torque is not None else sim.external_torque_measured
    if sim.velocity is not None:
        velocity = sim.velocity
    else:
        velocity = np.gradient(sim.joints_measured, sim.time, axis=0) if n > 1 else np.zeros_like(sim.joints_measured)
    commanded_torque = sim.commanded_torque if sim.commanded_torque is not None else measured
    reference = sim.reference_joints if sim.reference_joints is not None else sim.joints[0]
    latency = int(round(settings.receive_latency_s * 1e9))
    ctrl_start = start_ns + int(round(settings.controller_clock_offset_s * 1e9))
    drift = 1.0 + settings.controller_clock_drift_ppm * 1e-6
    release = RELEASES[settings.stack]
    names = list(session.joints or release.joint_names(session.robot_name))
    frame = session.wrench_frame or release.frame(session.robot_name)
    for i in range(n):
        t_ns = start_ns + int(round(sim.time[i] * 1e9))
        ctrl_ns = ctrl_start + int(round(sim.time[i] * drift * 1e9))
        header = {"stamp": _stamp(t_ns), "frame_id": ""}
        yield bag_writer.Message(session.joint_states_topic, {
            "header": header, "name": names, "position": sim.joints_measured[i].tolist(),
            "velocity": velocity[i].tolist(), "effort": measured[i].tolist()}, t_ns + latency, t_ns + latency, i)
        w = sim.wrench_measured[i]
        yield bag_writer.Message(session.wrench_topic, {
            "header": {"stamp": _stamp(t_ns), "frame_id": frame},
            "wrench": {"force": dict(zip("xyz", w[:3].tolist())), "torque": dict(zip("xyz", w[3:].tolist()))}},
            t_ns + latency + 20_000, t_ns + latency + 20_000, i)
        state = {
            "sample_time": 1.0 / round(rate), "session_state": SESSION_STATE_COMMANDING_ACTIVE,
            "connection_quality": CONNECTION_QUALITY_EXCELLENT, "safety_state": SAFETY_STATE_NORMAL_OPERATION,
            "operation_mode": OPERATION_MODE_AUTOMATIC, "drive_state": DRIVE_STATE_ACTIVE,
            "client_command_mode": CLIENT_COMMAND_MODE_POSITION, "overlay_type": OVERLAY_TYPE_JOINT,
            "control_mode": CONTROL_MODE_CART_IMP,
            "time_stamp_sec": int(ctrl_ns // 1_000_000_000), "time_stamp_nano_sec": int(ctrl_ns % 1_000_000_000),
            "measured_joint_position": sim.joints_measured[i].tolist(),
            "measured_torque": measured[i].tolist(), "commanded_torque": commanded_torque[i].tolist(),
            "external_torque": sim.external_torque_measured[i].tolist(), "ipo_joint_position": reference.tolist(),
            "tracking_performance": 1.0}
        if settings.fri == "fri-1":
            state["commanded_joint_position"] = reference.tolist()
        yield bag_writer.Message(session.state_topic, state, t_ns + latency + 40_000, t_ns + latency + 40_000, i)


def simulation_record(settings: Settings, session: Session, sim: Simulation | None = None) -> dict[str, str]:
    """The MCAP metadata record ``simulation``: the settings, the robot, and (a calibration) the centre."""
    values = dict(asdict(settings), robot=session.robot, robot_name=session.robot_name)
    if sim is not None and "center_m" in sim.extra:
        values["center_m"] = sim.extra["center_m"]
    return {k: json.dumps(v) for k, v in values.items()}


def write_bag(sim: Simulation, session: Session, out: Path, settings: Settings | None = None,
              start_ns: int = START_NS, split_s: float = 0.0, storage: str = "mcap", compression: str = "none") -> Path:
    """The session as a ROS 2 bag, written atomically: ``out`` a .mcap file, or a rosbag2 folder
    (an existing directory or a name without .mcap; ``split_s`` > 0 splits it into several
    files; sqlite3 ``storage`` and zstd ``compression`` message or file are folders too). The
    simulator's settings go into an MCAP metadata record ``simulation`` in every file and into a
    folder's metadata.yaml custom_data (a real bag has neither). Without ``settings`` (a bag from
    hand-made arrays), the defaults."""
    record = simulation_record(settings, session, sim) if settings is not None else {}
    settings = settings or Settings()
    custom = {bag_writer.SIMULATION_KEY: json.dumps({k: json.loads(v) for k, v in record.items()})} if record else None
    return bag_writer.write(Path(out), topics(session, settings.fri), bag_messages(sim, session, settings, start_ns),
                            {"simulation": record} if record else {}, split_s, storage, compression, custom,
                            RELEASES[settings.stack].ros_distro)


def truth_path(bag: Path) -> Path:
    """``BAG.truth.parquet`` beside the bag: ``x.mcap`` -> ``x.truth.parquet``; a rosbag2 folder
    ``x`` -> ``x.truth.parquet`` beside the folder."""
    bag = Path(bag)
    name = bag.name[: -len(".mcap")] if not bag_writer.is_folder_target(bag) else bag.name
    return bag.with_name(name + ".truth.parquet")


def write_truth(sim: Simulation, settings: Settings, session: Session, bag: Path) -> Path:
    import pandas as pd
    import pyarrow as pa
    import pyarrow.parquet as pq

    frame = pd.DataFrame({"time": sim.time, "plane_elv": sim.angles_deg[:, 0], "shoulder_elv": sim.angles_deg[:, 1],
                          "axial_rot": sim.angles_deg[:, 2], "force_y": sim.elbow_wrench[:, 0],
                          "force_z": sim.elbow_wrench[:, 1], "torque_x": sim.elbow_wrench[:, 2]})
    for k, name in enumerate(session.joint_names):
        frame[name] = sim.joints[:, k]
    if sim.elbow_in_base is not None:
        for k, axis in enumerate("xyz"):
            frame[f"elbow_{axis}"] = sim.elbow_in_base[:, k]
    meta = {"settings": json.dumps(asdict(settings)), "session": json.dumps(asdict(session)),
            "units": "time s; angles deg; force N (elbow frame, on the arm); torque N m; joints rad; elbow m (base frame)"}
    meta.update({k: json.dumps(v) for k, v in sim.extra.items()})
    table = pa.Table.from_pandas(frame, preserve_index=False).replace_schema_metadata(meta)
    out = truth_path(bag)
    with replacing(out, ".parquet.partial") as tmp:
        pq.write_table(table, tmp)
    return out
