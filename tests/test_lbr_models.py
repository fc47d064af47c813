"""The four LBR models against their URDF: forward kinematics against a chain built here the way a
URDF parser builds it (4 x 4 transforms: the joint's origin, then the rotation about its axis),
from the numbers of lbr_description/urdf/<model>/<model>_description.xacro and joint_limits.yaml
(lbr-stack/lbr_fri_ros2_stack, commit 218d723f), written out here as the xacro writes them; the
Jacobian against finite differences; the gravity torques against the gradient of the links'
potential energy; inverse kinematics round trips; an unknown model."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from pipeline.errors import PipelineError
from pipeline.kernels import lbr

# Per model: the joints' (origin xyz, origin rpy, axis) as the xacro's <joint> elements give them,
# the fixed joint_ee's origin, each link's (mass, inertial origin xyz) for links 1..7, and the
# joint_limits.yaml (upper = -lower, deg; velocity, deg/s).
AXES = ("0 0 1", "0 1 0", "0 0 1", "0 -1 0", "0 0 1", "0 1 0", "0 0 1")
URDF = {
    "iiwa7": {
        "origins": ("0.0 0.0 0.1475", "0.0 -0.0105 0.1925", "0.0 0.0105 0.2075", "0.0 0.0105 0.1925",
                    "0.0 -0.0105 0.2075", "0.0 -0.0707 0.1925", "0.0 0.0707 0.091"),
        "links": ((3.394011, "0.0 -0.034819 0.123299"), (4.031991, "0.0 0.039793 0.086944"),
                  (3.394011, "0.0 0.034819 0.123299"), (4.031989, "0.0 -0.039793 0.086944"),
                  (1.529239, "0.0 -0.029824 0.076267"), (2.403626, "0.0 0.07102 0.00495"),
                  (0.259474, "3.0000e-06 -2.0000e-06 1.3782e-02")),
        "upper": (170, 120, 170, 120, 170, 120, 175), "velocity": (98, 98, 100, 130, 140, 180, 180),
    },
    "iiwa14": {
        "origins": ("0.0 0.0 0.1475", "0.0 -0.01 0.2125", "0.0 0.01 0.228", "0.0 0.0105 0.192",
                    "0.0 -0.0105 0.2075", "0.0 -0.0707 0.1925", "0.0 0.0707 0.091"),
        "links": ((5.289529, "0.0 -0.033795 0.132404"), (5.688888, "0.000136 0.047548 0.076322"),
                  (3.461245, "0.0 0.034913 0.123108"), (4.122995, "0.0 -0.039793 0.086944"),
                  (1.563756, "0.0 -0.029824 0.076267"), (2.457878, "0.0 0.07102 0.00495"),
                  (0.265331, "3.0000e-06 -2.0000e-06 1.3782e-02")),
        "upper": (170, 120, 170, 120, 170, 120, 175), "velocity": (85, 85, 100, 75, 130, 135, 135),
    },
    "med7": {
        "origins": ("0.0 0.0 0.1475", "0.0 -0.0105 0.1925", "0.0 0.0105 0.2075", "0.0 0.0105 0.1925",
                    "0.0 -0.0105 0.2075", "0.0 -0.0707 0.1925", "0.0 0.0707 0.091"),
        "links": ((3.271499, "0.0 -0.034819  0.123299"), (3.886413, "0.0 0.039793 0.086944"),
                  (3.271499, "0.0 0.034819  0.123299"), (3.886411, "0.0 -0.039793  0.086944"),
                  (1.474048, "0.0 -0.029824 0.076267"), (2.316911, "-1.000e-06 7.102e-02 4.953e-03"),
                  (0.250108, "3.0000e-06 -2.0000e-06 1.3782e-02")),
        "upper": (170, 120, 170, 120, 170, 120, 175), "velocity": (98, 98, 100, 130, 140, 180, 180),
    },
    "med14": {
        "origins": ("0.0 0.0 0.147", "0.0 -0.01 0.2125", "0.0 0.01 0.228", "0.0 0.0105 0.192",
                    "0.0 -0.0105 0.2075", "0.0 -0.0707 0.1925", "0.0 0.0707 0.091"),
        "links": ((5.591419, "0.0 -0.033795  0.132404"), (6.013411, "0.000136 0.047546 0.076324"),
                  (3.65879, "0.0 0.034913 0.123108"), (4.358267, "0.0 -0.039793  0.086944"),
                  (1.653015, "0.0 -0.029824  0.076267"), (2.598211, "-1.000e-06 7.102e-02 4.953e-03"),
                  (0.280474, "3.0000e-06 -2.0000e-06 1.3782e-02")),
        "upper": (170, 120, 170, 120, 170, 120, 175), "velocity": (85, 85, 100, 75, 130, 135, 135),
    },
}
EE = "0 0 0.035"
MODELS = tuple(URDF)


def vec(text: str) -> np.ndarray:
    return np.array([float(x) for x in text.split()])


def origin(xyz, rpy=(0.0, 0.0, 0.0)) -> np.ndarray:
    """A URDF <origin>: translation, then URDF's fixed-axis roll-pitch-yaw."""
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("xyz", rpy).as_matrix()  # extrinsic x, y, z = Rz Ry Rx
    T[:3, 3] = xyz
    return T


def revolute(axis, angle) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(np.asarray(axis) / np.linalg.norm(axis) * angle).as_matrix()
    return T


def urdf_chain(joints, ee, q) -> tuple[list[np.ndarray], np.ndarray]:
    """The links' 4 x 4 poses (links 1..7) and the flange's, in link_0: T_child = T_parent @
    T_origin @ T_axis(q), as a URDF parser composes them."""
    T, links = np.eye(4), []
    for (xyz, rpy, axis), angle in zip(joints, q):
        T = T @ origin(xyz, rpy) @ revolute(axis, angle)
        links.append(T)
    return links, T @ origin(*ee)


def model_chain(name):
    u = URDF[name]
    return [(vec(o), (0.0, 0.0, 0.0), vec(a)) for o, a in zip(u["origins"], AXES)], (vec(EE),)


def potential_energy(name, q, g=9.81) -> float:
    """sum m g z_com over links 1..7, from the chain built here."""
    links, _ = urdf_chain(*model_chain(name), q)
    return sum(m * g * (T @ np.append(vec(com), 1.0))[2] for T, (m, com) in zip(links, URDF[name]["links"]))


def random_q(rng, arm) -> np.ndarray:
    return rng.uniform(-1.0, 1.0, 7) * arm.limits


@pytest.mark.parametrize("name", MODELS)
def test_forward_kinematics_is_the_urdf_chain(name):
    arm = lbr.arm(name)
    assert arm.name == name and arm.joints == ("A1", "A2", "A3", "A4", "A5", "A6", "A7")
    # Limits as joint_limits.yaml gives them, in rad and rad/s.
    assert np.allclose(arm.limits, np.radians(URDF[name]["upper"]), rtol=0, atol=1e-15)
    assert np.allclose(arm.velocity_limits, np.radians(URDF[name]["velocity"]), rtol=0, atol=1e-15)
    rng = np.random.default_rng(11)
    for _ in range(50):
        q = random_q(rng, arm)
        _, T = urdf_chain(*model_chain(name), q)
        p, R = arm.forward(q)
        assert np.abs(p - T[:3, 3]).max() < 1e-12 and np.abs(R - T[:3, :3]).max() < 1e-12


def test_the_models_differ_where_their_urdfs_do():
    # Straight up, the flange height is the sum of the origins' z: 1.266 m for the R800s, 1.306 m
    # for the R820s, whose med 14 has A1 0.5 mm lower.
    q = np.zeros(7)
    heights = {name: lbr.arm(name).forward(q)[0][2] for name in MODELS}
    assert heights["iiwa7"] == pytest.approx(0.1475 + 0.1925 + 0.2075 + 0.1925 + 0.2075 + 0.1925 + 0.091 + 0.035, abs=1e-15)
    assert heights["iiwa14"] == pytest.approx(0.1475 + 0.2125 + 0.228 + 0.192 + 0.2075 + 0.1925 + 0.091 + 0.035, abs=1e-15)
    assert heights["med14"] == pytest.approx(heights["iiwa14"] - 0.0005, abs=1e-15)
    # Bent, the iiwa 14 and the iiwa 7 part by centimetres: using one for the other is wrong.
    q = np.array([0.3, 0.8, -0.2, -1.2, 0.4, 0.9, -0.3])
    assert np.linalg.norm(lbr.arm("iiwa14").forward(q)[0] - lbr.arm("iiwa7").forward(q)[0]) > 0.02
    assert np.abs(lbr.arm("med7").forward(q)[0] - lbr.arm("iiwa7").forward(q)[0]).max() == 0.0


def test_a_chain_with_turned_origins_and_oblique_axes_is_the_urdf_chain_too():
    # No LBR has them, but the Arm takes any URDF chain: its fixed-rotation path is checked here.
    rng = np.random.default_rng(5)
    xyz = rng.uniform(-0.2, 0.2, (7, 3))
    rpy = rng.uniform(-np.pi, np.pi, (7, 3))
    axes = [(0.0, 0.0, -1.0), (1.0, 0.0, 0.0)] + [tuple(a / np.linalg.norm(a)) for a in rng.normal(size=(5, 3))]
    ee_xyz, ee_rpy = (0.01, -0.02, 0.05), (0.1, -0.4, 0.7)
    arm = lbr.Arm("test", tuple(map(tuple, xyz)), tuple(map(tuple, rpy)), tuple(axes), ee_xyz, ee_rpy,
                  (170.0,) * 7, (100.0,) * 7, (1.0, 2.0, 1.5, 1.2, 0.8, 0.5, 0.2), tuple(map(tuple, xyz[::-1])))
    joints = list(zip(xyz, rpy, axes))
    for _ in range(20):
        q = rng.uniform(-3, 3, 7)
        _, T = urdf_chain(joints, (ee_xyz, ee_rpy), q)
        p, R = arm.forward(q)
        assert np.abs(p - T[:3, 3]).max() < 1e-12 and np.abs(R - T[:3, :3]).max() < 1e-12
        J = arm.jacobian(q)
        for i in range(7):
            dq = np.zeros(7)
            dq[i] = 1e-6
            (p1, R1), (p0, R0) = arm.forward(q + dq), arm.forward(q - dq)
            assert np.abs((p1 - p0) / 2e-6 - J[:3, i]).max() < 1e-8
            assert np.abs(lbr.rotation_error(R1, R0) / 2e-6 - J[3:, i]).max() < 1e-8


@pytest.mark.parametrize("name", MODELS)
def test_jacobian_is_the_derivative_of_the_flange_pose(name):
    arm = lbr.arm(name)
    rng = np.random.default_rng(3)
    h = 1e-6
    for _ in range(10):
        q = random_q(rng, arm)
        J = arm.jacobian(q)
        assert J.shape == (6, 7)
        for i in range(7):
            dq = np.zeros(7)
            dq[i] = h
            (p1, R1), (p0, R0) = arm.forward(q + dq), arm.forward(q - dq)
            # central differences: error ~h^2, far below the 1e-8 checked
            assert np.abs((p1 - p0) / (2 * h) - J[:3, i]).max() < 1e-8
            assert np.abs(lbr.rotation_error(R1, R0) / (2 * h) - J[3:, i]).max() < 1e-8


@pytest.mark.parametrize("name", MODELS)
def test_gravity_torque_is_the_gradient_of_the_links_potential_energy(name):
    arm = lbr.arm(name)
    rng = np.random.default_rng(8)
    h = 1e-6
    for _ in range(10):
        q = random_q(rng, arm)
        tau = arm.gravity_torque(q)
        grad = np.array([(potential_energy(name, q + h * e) - potential_energy(name, q - h * e)) / (2 * h)
                         for e in np.eye(7)])
        assert np.abs(tau - grad).max() < 1e-7
    # Straight up nothing needs holding, up to the links' small off-axis centres of mass; tipped
    # 90 deg at A2 the shoulder joint holds the whole arm beyond it: tens of N m.
    assert np.abs(arm.gravity_torque(np.zeros(7))).max() < 0.01
    tipped = arm.gravity_torque(np.array([0.0, np.pi / 2, 0, 0, 0, 0, 0]))
    lever = sum(m * (T @ np.append(vec(com), 1.0))[0]
                for T, (m, com) in zip(urdf_chain(*model_chain(name), [0, np.pi / 2, 0, 0, 0, 0, 0])[0][1:],
                                       URDF[name]["links"][1:]))
    # About +y, holding the arm out along +x takes a negative torque: -(g sum m x).
    assert tipped[1] == pytest.approx(-9.81 * lever, rel=1e-12) and 40 < -tipped[1] < 120
    # g is the argument's: another direction, another torque.
    assert np.allclose(arm.gravity_torque(np.zeros(7), g=(0.0, 0.0, 0.0)), 0.0)


@pytest.mark.parametrize("name", MODELS)
def test_inverse_kinematics_round_trips(name):
    arm = lbr.arm(name)
    rng = np.random.default_rng(21)
    for k in range(5):
        q_true = rng.uniform(-0.7, 0.7, 7) * arm.limits
        q_true[3] = -abs(q_true[3]) - 0.3  # the elbow bent: away from the stretched singularity
        p, R = arm.forward(q_true)
        q, ok = arm.inverse(p, R, q_true + rng.normal(scale=0.05, size=7))
        p2, R2 = arm.forward(q)
        assert ok and np.abs(p2 - p).max() < 1e-9 and np.abs(R2 - R).max() < 1e-9
        if k >= 2:
            continue
        # With no previous frame: a solution within the limits, reaching the same pose.
        q0 = arm.inverse_from_scratch(p, R)
        p3, R3 = arm.forward(q0)
        assert (np.abs(q0) <= arm.limits).all() and np.abs(p3 - p).max() < 1e-9 and np.abs(R3 - R).max() < 1e-9


def test_an_unreachable_pose_names_the_model():
    with pytest.raises(PipelineError, match="the iiwa14 cannot reach"):
        lbr.arm("iiwa14").inverse_from_scratch(np.array([2.0, 0.0, 0.5]), np.eye(3), restarts=2)


def test_an_unknown_model_is_a_one_line_error(tmp_path):
    with pytest.raises(PipelineError) as err:
        lbr.arm("iiwa99")
    text = str(err.value)
    assert "\n" not in text and "'iiwa99'" in text
    assert all(name in text for name in MODELS)
    # The session setting: the same one line, from the CLI.
    session = tmp_path / "s.toml"
    session.write_text('robot = "iiwa99"\n')
    from pipeline.robot.session import Session

    with pytest.raises(PipelineError, match="iiwa99") as err:
        Session.from_toml(session)
    assert "\n" not in str(err.value) and "iiwa14" in str(err.value)


def test_sessions_use_their_own_arm():
    from pipeline.robot.session import Session

    assert Session(robot="iiwa14").arm is lbr.ARMS["iiwa14"] and Session().arm is lbr.ARMS["iiwa7"]


def test_the_forces_use_the_sessions_arm():
    from pipeline.robot.session import Session
    from pipeline.kernels.forces import elbow_wrench

    q = np.array([0.2, 0.9, -0.1, -1.4, 0.3, 0.8, -0.2])
    wrench_base = np.array([3.0, -2.0, 5.0, 0.2, -0.1, 0.3])  # on the robot at the flange, base frame
    for name in ("iiwa14", "med14"):
        session = Session(robot=name)
        arm = lbr.arm(name)
        _, R = arm.forward(q)
        torques = arm.jacobian(q).T @ wrench_base  # what this arm's joints feel
        in_flange = np.concatenate([R.T @ wrench_base[:3], R.T @ wrench_base[3:]])
        by_torque = elbow_wrench(session, q, torques, "torque")
        assert np.abs(by_torque - elbow_wrench(session, q, in_flange, "wrench")).max() < 1e-9
        # Taken as an iiwa 7 the same torques and angles give another wrench (0.08 N off here,
        # its links 4 cm shorter): the model is the session's.
        assert np.abs(by_torque - elbow_wrench(Session(), q, torques, "torque")).max() > 0.03


@pytest.mark.slow
def test_a_simulated_iiwa14_session_round_trips():
    """The simulator's iiwa 14 joints (encoder noise included) back through the kinematics stage's
    code: the truth angles within 0.1 deg in all four exercises, at the default shoulder
    placement (which also suits the R820s: A4 at least 64 deg from its stretched singularity)."""
    import json
    from dataclasses import asdict

    from pipeline.models import data, model
    from pipeline.robot.session import Session
    from pipeline.models.shoulder import Glenohumeral
    from pipeline.robot.simulate import EXERCISES, Settings, simulate
    from pipeline.runner import resources
    from pipeline.kernels.robot import RobotKinematics, robot_coordinates

    session = Session(robot="iiwa14")
    gh = Glenohumeral(data.path(model.MODEL_NO_LOAD))
    meta = {"session": json.dumps(asdict(session)), "model_file": model.MODEL_NO_LOAD}
    loaded = resources.provide("model", meta)  # what the runner gives the kinematics stage
    for exercise in EXERCISES:
        sim = simulate(session, gh, Settings(exercise=exercise, duration=4.0))
        assert np.degrees(np.abs(sim.joints[:, 3])).min() > 45.0  # far from the stretched arm
        kin = RobotKinematics(session, loaded, Glenohumeral.of(loaded.model, loaded.state))
        q, names = robot_coordinates(sim.joints_measured, kin, lambda *a: None)
        cols = [names.index(c) for c in ("plane_elv", "shoulder_elv", "axial_rot")]
        assert np.abs(np.degrees(q[:, cols]) - sim.angles_deg).max() < 0.1, exercise
    # The same joints taken as an iiwa 7's: the orientation is the same (same axes, no turned
    # origins), but the elbow lands 36 mm off, and the stage says so.
    wrong = RobotKinematics(Session(robot="iiwa7"), loaded, Glenohumeral.of(loaded.model, loaded.state))
    for joints in sim.joints_measured[::20]:
        wrong(joints)
    with pytest.raises(PipelineError, match="elbow centre by 3[0-9].[0-9] mm"):
        wrong.check()
