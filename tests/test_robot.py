"""iiwa 7 kinematics (the session's default arm): forward kinematics against the URDF geometry,
the Jacobian against finite differences, inverse kinematics round trips; the shoulder and the
session geometry. Every LBR model against its URDF: test_lbr_models.py."""

import re

import numpy as np
import pytest

from pipeline.kernels import lbr

IIWA7 = lbr.arm("iiwa7")


def test_zero_pose_is_the_stacked_link_lengths():
    p, R = IIWA7.forward(np.zeros(7))
    # With every angle 0 the arm stands straight up: the z offsets add up, the y offsets cancel.
    assert np.allclose(p, [0.0, 0.0, 0.1475 + 0.1925 + 0.2075 + 0.1925 + 0.2075 + 0.1925 + 0.091 + 0.035])
    assert np.allclose(R, np.eye(3))
    # A1 turns everything about the base z axis; A2 (about y) tips the arm forward.
    p1, _ = IIWA7.forward(np.array([0.0, np.pi / 2, 0, 0, 0, 0, 0]))
    assert np.allclose(p1, [0.2075 + 0.1925 + 0.2075 + 0.1925 + 0.091 + 0.035, 0.0, 0.1475 + 0.1925])  # along +x at A2


def test_jacobian_matches_finite_differences():
    rng = np.random.default_rng(0)
    for _ in range(5):
        q = rng.uniform(-1.5, 1.5, 7)
        J = IIWA7.jacobian(q)
        p0, R0 = IIWA7.forward(q)
        h = 1e-7
        for i in range(7):
            dq = np.zeros(7)
            dq[i] = h
            p1, R1 = IIWA7.forward(q + dq)
            assert np.allclose((p1 - p0) / h, J[:3, i], atol=1e-5)
            assert np.allclose(lbr.rotation_error(R1, R0) / h, J[3:, i], atol=1e-5)


def test_inverse_reaches_poses_and_follows_a_path_smoothly():
    rng = np.random.default_rng(1)
    q_true = np.array([0.3, 0.8, -0.2, -1.2, 0.4, 0.9, -0.3])
    p, R = IIWA7.forward(q_true)
    q, ok = IIWA7.inverse(p, R, q_true + rng.normal(scale=0.1, size=7))
    p2, R2 = IIWA7.forward(q)
    assert ok and np.allclose(p2, p, atol=1e-9) and np.allclose(R2, R, atol=1e-9)
    # Along a smooth flange path the solutions stay on one branch: small joint steps.
    q = q_true.copy()
    steps = []
    for s in np.linspace(0, 0.1, 50):
        target = p + np.array([0.0, s, -s / 2])
        q_next, ok = IIWA7.inverse(target, R, q)
        assert ok
        steps.append(np.abs(q_next - q).max())
        q = q_next
    assert max(steps) < 0.05


def test_glenohumeral_angles_round_trip_through_the_models_own_joint():
    from pipeline.models import data
    from pipeline.models.shoulder import Glenohumeral

    gh = Glenohumeral(data.path("model/TSM_subject_noWeight.osim"))
    rng = np.random.default_rng(4)
    # Across the exercises' range (SE 30-80 deg; PE and AR per exercise), from a rough guess.
    for _ in range(20):
        truth = np.radians([rng.uniform(-10, 100), rng.uniform(30, 80), rng.uniform(-90, 10)])
        R = gh.humerus_rotation(truth)
        found, err = gh.angles(R, truth + np.radians(rng.normal(scale=3, size=3)))
        assert err < 1e-9 and np.abs(found - truth).max() < 1e-8
    # The upper arm is the model's: GH centre to elbow centre.
    assert 0.2 < np.linalg.norm(gh.elbow_in_humerus - gh.gh_in_humerus) < 0.35


def test_glenohumeral_rotation_product_is_opensims_and_the_coarse_start_is_the_grid_best():
    from pipeline.models import data
    from pipeline.kernels.lbr import rotation_error
    from pipeline.models.shoulder import Glenohumeral

    gh = Glenohumeral(data.path("model/TSM_subject_noWeight.osim"))
    # This model's joint is a product of axis rotations, so the fast path is the one taken...
    assert gh._chain is not None
    rng = np.random.default_rng(7)
    for x in rng.uniform(gh.ranges[:, 0], gh.ranges[:, 1], size=(25, 3)):
        # ... and it is OpenSim's own forward map, away from the poses it was checked at.
        assert np.abs(gh.humerus_rotation(x) - gh._opensim_rotation(x)).max() < 1e-12
    # The first frame's start: the grid pose closest to the target, by rotation angle.
    truth = np.radians([47.0, 71.0, -38.0])
    R = gh.humerus_rotation(truth)
    start = gh.coarse_angles(R)
    grid = np.radians([(pe, se, ar) for pe in range(-30, 181, 30) for se in range(10, 171, 20) for ar in range(-90, 91, 30)])
    errors = [np.linalg.norm(rotation_error(R, gh.humerus_rotation(g))) for g in grid]
    assert np.allclose(start, grid[int(np.argmin(errors))])
    found, err = gh.angles(R, start)
    assert err < 1e-9 and np.abs(found - truth).max() < 1e-8


def test_session_geometry_round_trips_and_elbow_wrench_signs(tmp_path):
    from pipeline.robot.session import Session, elbow_axes, wrench_on_arm_in_elbow_frame
    from pipeline.models.shoulder import rotation_x

    s = Session()
    R_sh = rotation_x(30.0) @ np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1.0]])
    elbow = np.array([0.05, -0.2, 0.12])
    p_f, R_f = s.flange_from_humerus(R_sh, elbow)
    R_back, elbow_back = s.humerus_from_flange(p_f, R_f)
    assert np.allclose(R_back, R_sh) and np.allclose(elbow_back, elbow)
    # The shoulder frame's y (model up) is the base's z (up).
    assert np.allclose(s.R_base_shoulder @ [0, 1, 0], [0, 0, 1])
    # A pure force on the robot along y_el becomes the opposite force on the arm, and a force
    # applied off the elbow axis makes a torque about x_el of lever x force.
    axes = elbow_axes(np.zeros(3), np.array([0.0, 0.3, 0.0]), np.array([0.0, 0.0, 1.0]))
    assert np.allclose(axes, [[0, -1, 0], [1, 0, 0], [0, 0, 1]])  # x up the arm, y = z x x, z
    f = 10.0 * axes[:, 1]
    assert np.allclose(wrench_on_arm_in_elbow_frame(f, np.zeros(3), np.zeros(3), np.zeros(3), axes), [-10, 0, 0])
    lever = 0.05 * axes[:, 2]  # flange 5 cm along z_el from the elbow centre
    out = wrench_on_arm_in_elbow_frame(f, np.zeros(3), lever, np.zeros(3), axes)
    assert np.allclose(out, [-10.0, 0.0, np.cross(lever, -f) @ axes[:, 0]]) and abs(out[2]) > 0.4
    # Session files: TOML with the same names; unknown names and bad rotations are errors.
    good = tmp_path / "s.toml"
    good.write_text('shoulder_in_base = [-0.8, 0.1, 0.6]\nload = "2kg"\n')
    loaded = Session.from_toml(good)
    assert loaded.shoulder_in_base == (-0.8, 0.1, 0.6) and loaded.load == "2kg"
    from pipeline.errors import PipelineError

    bad = tmp_path / "bad.toml"
    bad.write_text("shoulder_position = [0, 0, 0]\n")
    with pytest.raises(PipelineError, match="unknown session setting 'shoulder_position'"):
        Session.from_toml(bad)
    bad.write_text("humerus_in_flange = [[1, 0, 0], [0, 1, 0], [0, 0, -1]]\n")
    with pytest.raises(PipelineError, match="humerus_in_flange"):
        Session.from_toml(bad)


# --- what the hostile run of round 21 found: session values and models in the simulator -------


@pytest.mark.parametrize("center, fragment", [
    ((1e308, 0.0, 0.0), "option --center: [1e+308, 0.0, 0.0] is far from the robot base, beyond 2 m"),
    ((0.0, 3.0, 0.0), "option --center: [0.0, 3.0, 0.0] is 3 m from the robot base, beyond 2 m"),
])
def test_a_calibration_centre_beyond_reach_is_the_options_error(center, fragment):
    # Was "the iiwa7 cannot reach the flange pose at [inf, ...]" after the model was loaded.
    from pipeline.errors import PipelineError
    from pipeline.robot import simulate

    with pytest.raises(PipelineError) as info:
        simulate.Calibration(center=center).check()
    assert str(info.value).startswith(fragment), str(info.value)


@pytest.mark.parametrize("content, fragment", [
    (b"<OpenSimDocument><Model><BodySet>garbage", "OpenSim cannot load the model"),
    (b"<OpenSimDocument><InverseKinematicsTool/></OpenSimDocument>", "not an OpenSim model"),
    (b"not xml at all", "not an OpenSim model (not valid XML"),
])
def test_simulate_reads_the_sessions_own_model_and_refuses_one_it_cannot(tmp_path, content, fragment):
    # `simulate session` with model = "garbage.osim" wrote a bag from the dataset's model.
    from types import SimpleNamespace

    from pipeline.errors import PipelineError
    from pipeline.robot import simulate
    from pipeline.robot.session import Session

    bad = tmp_path / "garbage.osim"
    bad.write_bytes(content)
    settings = simulate.Settings(exercise="abduction", stiffness=30.0, duration=3.0)
    with pytest.raises(PipelineError) as info:
        simulate.simulate(Session(model=str(bad)), SimpleNamespace(model_file=None), settings)
    assert str(info.value).startswith(f"session setting 'model': {bad}: ") and fragment in str(info.value), str(info.value)


def test_a_first_pose_out_of_reach_names_the_session_settings():
    from pipeline.models import data
    from pipeline.errors import PipelineError
    from pipeline.robot import simulate
    from pipeline.robot.session import Session
    from pipeline.models.shoulder import Glenohumeral

    gh = Glenohumeral(data.path("model/TSM_subject_noWeight.osim"))
    settings = simulate.Settings(exercise="abduction", stiffness=30.0, duration=3.0)
    with pytest.raises(PipelineError, match=r"cannot reach the abduction's first pose: the flange at .* follows from the "
                                            r"session's shoulder_in_base \[1\.9, 0\.0, 0\.0\] m, shoulder_rotation_x_deg 90, "
                                            r"flange_to_elbow"):
        simulate.simulate(Session(shoulder_in_base=(1.9, 0.0, 0.0)), gh, settings)


@pytest.mark.parametrize("change, fragment", [
    ({"duration": 1e308}, "option --duration: 1e+308 s is beyond 3600 s"),  # was an OverflowError
    ({"duration": 1e7}, "option --duration: 1e+07 s is beyond 3600 s"),  # was a hang
    ({"stiffness": 1e308}, "option --stiffness: 1e+308 N/m is beyond 5000 N/m"),
])
def test_simulation_settings_beyond_a_session_are_the_options_errors(change, fragment):
    from dataclasses import replace

    from pipeline.errors import PipelineError
    from pipeline.robot import simulate

    with pytest.raises(PipelineError, match=re.escape(fragment)):
        replace(simulate.Settings(), **change).check()
    with pytest.raises(PipelineError, match="option --duration: 1e\\+07 s is beyond 3600 s"):
        simulate.Calibration(center=(-0.8, 0.0, 0.55), duration=1e7).check()


@pytest.mark.parametrize("split_s", [1e-300, 0.5])
def test_a_split_below_a_second_is_refused_before_any_file(tmp_path, split_s):
    from pipeline.errors import PipelineError
    from pipeline.robot import bag_writer

    with pytest.raises(PipelineError, match=f"option --split-s: {split_s:g} s is shorter than 1 s"):
        bag_writer.write_rosbag2(tmp_path / "bag", [], iter(()), split_s=split_s)
    assert list(tmp_path.iterdir()) == []
