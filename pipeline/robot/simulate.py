"""A KUKA iiwa session simulator: a synthetic 200 Hz session bag, as the robot would record it.

The subject moves the arm along a prescribed, smooth glenohumeral trajectory; the brace makes the
flange follow the elbow; the robot's Cartesian impedance controller, with the start pose as its
reference, pushes back. What the bag holds is what the driver publishes:

- ``/lbr/joint_states`` (sensor_msgs/JointState): the iiwa's joint angles (inverse kinematics of
  the 7-DoF arm, redundancy resolved smoothly by tracking from the previous frame) plus encoder
  noise; ``effort`` holds the external joint torques J^T w;
- ``/lbr/force_torque_broadcaster/wrench`` (geometry_msgs/WrenchStamped, frame ``lbr_link_ee``):
  the external wrench acting on the robot at the flange, in flange coordinates, with sensor noise
  and the driver's first-order low-pass;
- ``/lbr/state`` (lbr_fri_idl/LBRState, the fields robot.md lists): measured joint positions and
  the external joint torques J^T w with their own noise.

The ground truth (angles and the wrench on the arm in the elbow frame, before noise and
filtering) goes into ``<bag>.truth.parquet``.

Impedance law: F = K (x_ref - x) + D (0 - xdot) for the 6-D flange pose (rotation error as an
axis-angle vector), K = diag(K_pos I, K_rot I), D by double diagonalisation with damping ratio
``damping_ratio`` against the Cartesian inertia ``cartesian_inertia``. The iiwa's link inertias
are not in robot.md, so that inertia is a stated parameter (default 4 kg, 0.05 kg m^2 about each
axis: a typical apparent inertia of a 7 kg-class arm at its flange), not derived.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
from scipy import linalg

from ..errors import PipelineError
from . import lbr
from .session import Session, elbow_axes, wrench_on_arm_in_elbow_frame
from .shoulder import Glenohumeral

EXERCISES = {
    # plane_elv, axial_rot (deg), shoulder_elv from -> to (deg): robot.md's instructions
    "abduction": (0.0, 0.0, 30.0, 80.0),
    "adduction": (0.0, 0.0, 80.0, 30.0),
    "flexion": (90.0, -90.0, 30.0, 80.0),
    "extension": (90.0, -90.0, 80.0, 30.0),
}
JOINT_NAMES = tuple(f"lbr_{j}" for j in lbr.JOINTS)

# The fields of lbr_fri_idl/msg/LBRState that robot.md lists (the driver's message has more; a
# reader decodes each bag with the definition stored in it, so a subset reads the same way).
LBR_STATE_MSGDEF = """float64[7] measured_joint_position
float64[7] commanded_joint_position
float64[7] measured_torque
float64[7] commanded_torque
float64[7] external_torque
float64 sample_time
int8 session_state
int32 time_stamp_sec
int32 time_stamp_nano_sec
"""

# ROS 2 message definitions as a bag stores them: the type's own fields, then every nested type
# after a separator line.
_SEPARATOR = "=" * 80 + "\n"
_HEADER = "MSG: std_msgs/Header\nbuiltin_interfaces/Time stamp\nstring frame_id\n"
_TIME = "MSG: builtin_interfaces/Time\nint32 sec\nuint32 nanosec\n"
_WRENCH = "MSG: geometry_msgs/Wrench\ngeometry_msgs/Vector3 force\ngeometry_msgs/Vector3 torque\n"
_VECTOR3 = "MSG: geometry_msgs/Vector3\nfloat64 x\nfloat64 y\nfloat64 z\n"
JOINT_STATE_MSGDEF = _SEPARATOR.join([
    "std_msgs/Header header\nstring[] name\nfloat64[] position\nfloat64[] velocity\nfloat64[] effort\n", _HEADER, _TIME])
WRENCH_STAMPED_MSGDEF = _SEPARATOR.join([
    "std_msgs/Header header\ngeometry_msgs/Wrench wrench\n", _HEADER, _TIME, _WRENCH, _VECTOR3])


@dataclass(frozen=True)
class Settings:
    exercise: str = "abduction"
    stiffness: float = 30.0  # N/m, positional
    rotational_stiffness: float = 50.0  # N m/rad
    damping_ratio: float = 0.7
    cartesian_inertia: tuple[float, float] = (4.0, 0.05)  # kg, kg m^2
    duration: float = 10.0  # s
    rate_hz: float = 200.0
    seed: int = 0
    sway_deg: float = 2.0  # slow sway of the two angles the exercise keeps still
    joint_noise_rad: float = 2e-5  # encoder noise (1 sigma)
    force_noise_n: float = 0.3  # wrench sensor noise (1 sigma)
    torque_noise_nm: float = 0.02
    joint_torque_noise_nm: float = 0.1  # external joint torque estimate noise (1 sigma)
    wrench_filter_hz: float = 20.0  # the driver's first-order low-pass on the wrench (0: none)

    def check(self) -> None:
        if self.exercise not in EXERCISES:
            raise PipelineError(f"option --exercise: unknown exercise {self.exercise!r} (one of {', '.join(EXERCISES)})")
        if self.stiffness <= 0 or self.rotational_stiffness <= 0:
            raise PipelineError("option --stiffness: must be positive")
        if self.duration < 3.0:
            raise PipelineError(f"option --duration: {self.duration} s is too short (at least 3 s: 1 s holds at both ends)")


def trajectory(settings: Settings) -> tuple[np.ndarray, np.ndarray]:
    """(time s, angles deg (n, 3)): hold 1 s, a minimum-jerk sweep of shoulder elevation, hold
    1 s; the other two angles sway by ``sway_deg`` over the session (a subject is never still)."""
    pe0, ar0, se_a, se_b = EXERCISES[settings.exercise]
    n = int(round(settings.duration * settings.rate_hz)) + 1
    t = np.arange(n) / settings.rate_hz
    s = np.clip((t - 1.0) / (settings.duration - 2.0), 0.0, 1.0)
    blend = s ** 3 * (10 - 15 * s + 6 * s ** 2)
    se = se_a + (se_b - se_a) * blend
    phase = 2 * math.pi * t / settings.duration
    pe = pe0 + settings.sway_deg * np.sin(phase)
    ar = ar0 + settings.sway_deg * np.sin(phase + 1.0)
    return t, np.column_stack([pe, se, ar])


def damping_matrix(stiffness: np.ndarray, inertia: np.ndarray, ratio: float) -> np.ndarray:
    """Double diagonalisation (Albu-Schaeffer et al. 2003): with K = Q^-T diag(k) Q^-1 and
    Lambda = Q^-T Q^-1, D = Q^-T diag(2 ratio sqrt(k)) Q^-1."""
    k, V = linalg.eigh(stiffness, inertia)  # V^T Lambda V = I, V^T K V = diag(k)
    Q_inv = np.linalg.inv(V)
    return Q_inv.T @ np.diag(2.0 * ratio * np.sqrt(np.maximum(k, 0.0))) @ Q_inv


@dataclass
class Simulation:
    time: np.ndarray  # (n,) s
    angles_deg: np.ndarray  # (n, 3) truth
    joints: np.ndarray  # (n, 7) rad, noise-free
    wrench_on_robot: np.ndarray  # (n, 6) flange frame: force N, torque N m, noise-free
    elbow_wrench: np.ndarray  # (n, 3) force_y, force_z, torque_x on the arm, elbow frame (truth)
    joints_measured: np.ndarray
    wrench_measured: np.ndarray
    external_torque: np.ndarray  # (n, 7) J^T w (base-frame wrench), noise-free
    external_torque_measured: np.ndarray  # with sensor noise (the driver's external_torque estimate)


def simulate(session: Session, gh: Glenohumeral, settings: Settings) -> Simulation:
    settings.check()
    t, angles = trajectory(settings)
    n = len(t)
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
            q = lbr.inverse_from_scratch(p, R, seed=settings.seed)
        else:
            q, ok = lbr.inverse(p, R, joints[i - 1])
            if not ok:
                raise PipelineError(f"simulate: the iiwa cannot follow the {settings.exercise} at t = {t[i]:.3f} s "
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
    for i in range(n):
        x_err = np.concatenate([p_fl[0] - p_fl[i], lbr.rotation_error(R_fl[0], R_fl[i])])
        f_arm = K @ x_err - D @ np.concatenate([v[i], omega[i]])  # the robot's wrench on the arm
        w_robot = -f_arm  # what the robot senses: the arm's reaction
        external_torque[i] = lbr.jacobian(joints[i]).T @ w_robot
        wrench_on_robot[i] = np.concatenate([R_fl[i].T @ w_robot[:3], R_fl[i].T @ w_robot[3:]])
        axes = elbow_axes(elbows[i], gh_base, humerus_z[i])
        elbow_wrench[i] = wrench_on_arm_in_elbow_frame(w_robot[:3], w_robot[3:], p_fl[i], elbows[i], axes)
    noise = np.concatenate([rng.normal(scale=settings.force_noise_n, size=(n, 3)),
                            rng.normal(scale=settings.torque_noise_nm, size=(n, 3))], axis=1)
    measured = wrench_on_robot + noise
    if settings.wrench_filter_hz > 0:
        alpha = 1.0 - math.exp(-2 * math.pi * settings.wrench_filter_hz / settings.rate_hz)
        for i in range(1, n):
            measured[i] = measured[i - 1] + alpha * (measured[i] - measured[i - 1])
    joints_measured = joints + rng.normal(scale=settings.joint_noise_rad, size=joints.shape)
    torque_measured = external_torque + rng.normal(scale=settings.joint_torque_noise_nm, size=external_torque.shape)
    return Simulation(t, angles, joints, wrench_on_robot, elbow_wrench, joints_measured, measured, external_torque,
                      torque_measured)


def _stamp(t_ns: int) -> dict:
    return {"sec": int(t_ns // 1_000_000_000), "nanosec": int(t_ns % 1_000_000_000)}


def write_bag(sim: Simulation, session: Session, out: Path, settings: Settings | None = None,
              start_ns: int = 1_700_000_000_000_000_000) -> None:
    """The session as a ROS 2 MCAP bag (ros2msg schemas, CDR), written atomically. The
    simulator's settings go into an MCAP metadata record ``simulation`` (a real bag has none)."""
    import os
    import tempfile

    from mcap_ros2.writer import Writer

    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{out.stem}.", suffix=".mcap.partial", dir=out.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            writer = Writer(f)
            js = writer.register_msgdef("sensor_msgs/msg/JointState", JOINT_STATE_MSGDEF)
            ws = writer.register_msgdef("geometry_msgs/msg/WrenchStamped", WRENCH_STAMPED_MSGDEF)
            ls = writer.register_msgdef("lbr_fri_idl/msg/LBRState", LBR_STATE_MSGDEF)
            if settings is not None:
                writer.add_metadata("simulation", {k: json.dumps(v) for k, v in asdict(settings).items()})
            for i, t in enumerate(sim.time):
                t_ns = start_ns + int(round(t * 1e9))
                header = {"stamp": _stamp(t_ns), "frame_id": ""}
                writer.write_message(session.joint_states_topic, js, {
                    "header": header, "name": list(JOINT_NAMES), "position": sim.joints_measured[i].tolist(),
                    "velocity": [], "effort": sim.external_torque[i].tolist()}, log_time=t_ns, publish_time=t_ns, sequence=i)
                w = sim.wrench_measured[i]
                writer.write_message(session.wrench_topic, ws, {
                    "header": {"stamp": _stamp(t_ns), "frame_id": "lbr_link_ee"},
                    "wrench": {"force": dict(zip("xyz", w[:3].tolist())), "torque": dict(zip("xyz", w[3:].tolist()))}},
                    log_time=t_ns, publish_time=t_ns, sequence=i)
                writer.write_message(session.state_topic, ls, {
                    "measured_joint_position": sim.joints_measured[i].tolist(), "commanded_joint_position": sim.joints[i].tolist(),
                    "measured_torque": sim.external_torque_measured[i].tolist(), "commanded_torque": [0.0] * 7,
                    "external_torque": sim.external_torque_measured[i].tolist(), "sample_time": 1.0 / round(1.0 / (sim.time[1] - sim.time[0])),
                    "session_state": 4, "time_stamp_sec": int(t_ns // 1_000_000_000), "time_stamp_nano_sec": int(t_ns % 1_000_000_000)},
                    log_time=t_ns, publish_time=t_ns, sequence=i)
            writer.finish()
        os.chmod(tmp, 0o644)
        os.replace(tmp, out)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def truth_path(bag: Path) -> Path:
    bag = Path(bag)
    return bag.with_name(bag.stem + ".truth.parquet")


def write_truth(sim: Simulation, settings: Settings, session: Session, bag: Path) -> Path:
    import pandas as pd
    import pyarrow as pa
    import pyarrow.parquet as pq

    frame = pd.DataFrame({"time": sim.time, "plane_elv": sim.angles_deg[:, 0], "shoulder_elv": sim.angles_deg[:, 1],
                          "axial_rot": sim.angles_deg[:, 2], "force_y": sim.elbow_wrench[:, 0],
                          "force_z": sim.elbow_wrench[:, 1], "torque_x": sim.elbow_wrench[:, 2]})
    for k, name in enumerate(JOINT_NAMES):
        frame[name] = sim.joints[:, k]
    table = pa.Table.from_pandas(frame, preserve_index=False)
    table = table.replace_schema_metadata({"settings": json.dumps(asdict(settings)), "session": json.dumps(asdict(session)),
                                           "units": "time s; angles deg; force N (elbow frame, on the arm); torque N m; joints rad"})
    import os
    import tempfile

    out = truth_path(bag)
    fd, tmp = tempfile.mkstemp(prefix=f".{out.stem}.", suffix=".parquet.partial", dir=out.parent)
    os.close(fd)
    try:
        pq.write_table(table, tmp)
        os.chmod(tmp, 0o644)
        os.replace(tmp, out)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return out
