"""Robot sessions end to end: simulated bag -> ingest ros2 -> kinematics, forces -> compared with
the simulator's ground truth; malformed bags; the thesis' appendix A check through the robot path."""

import json

import numpy as np
import pytest

from pipeline import data
from pipeline.recording import Recording

from conftest import assert_one_line_error, run_cli


def _session(tmp_path, name, *extra):
    bag = tmp_path / f"{name}.mcap"
    result = run_cli("simulate", "session", "--exercise", "flexion", "--stiffness", "50", "--duration", "4",
                     "--out", str(bag), *extra)
    assert result.returncode == 0, result.stderr
    assert (tmp_path / f"{name}.truth.parquet").exists()
    result = run_cli("ingest", "ros2", str(bag), "--out", str(tmp_path / "rec"))
    assert result.returncode == 0, result.stderr
    rec = tmp_path / "rec" / f"{name}.mcap"
    for stage in ("kinematics", "forces"):
        result = run_cli("run", "--stage", stage, "--no-view", str(rec))
        assert result.returncode == 0, result.stderr
    report = run_cli("validate", "session", str(rec), "--truth", str(tmp_path), "--json")
    assert report.returncode == 0, report.stderr
    return rec, json.loads(report.stdout)


def test_round_trip_without_noise_recovers_angles_and_forces(tmp_path):
    rec, report = _session(tmp_path, "exact", "--no-noise")
    assert report["frames"] == 801
    assert report["angle_error_deg_max"] < 0.1 and report["angle_error_deg_max"] < 1e-4  # exact up to the solver
    assert report["force_error_N_max"] < 0.05 and report["torque_error_Nm_max"] < 0.005
    assert report["peak_force_N"] > 2.0  # the impedance really pushed back
    meta = Recording.open(rec).recording_metadata
    assert json.loads(meta["simulation"])["exercise"] == "flexion"


def test_round_trip_with_default_noise_stays_within_a_degree_and_a_newton(tmp_path):
    _, report = _session(tmp_path, "noisy")
    assert report["angle_error_deg_max"] < 1.0 and report["force_error_N_max"] < 1.0
    assert report["force_error_N_max"] > 0.05  # the noise is there


def _bag(tmp_path, messages_by_topic, schemas):
    """A hand-made ROS 2 bag: {topic: [(t_ns, msg)]} with {topic: (datatype, msgdef)}."""
    from mcap_ros2.writer import Writer

    path = tmp_path / "hand.mcap"
    with open(path, "wb") as f:
        w = Writer(f)
        registered = {t: w.register_msgdef(*schemas[t]) for t in messages_by_topic}
        for topic, msgs in messages_by_topic.items():
            for i, (t_ns, msg) in enumerate(msgs):
                w.write_message(topic, registered[topic], msg, log_time=t_ns, publish_time=t_ns, sequence=i)
        w.finish()
    return path


def _joint_msg(t_ns, q):
    return {"header": {"stamp": {"sec": t_ns // 10**9, "nanosec": t_ns % 10**9}, "frame_id": ""},
            "name": [f"lbr_A{i + 1}" for i in range(7)], "position": list(q), "velocity": [], "effort": []}


def _wrench_msg(t_ns, w):
    return {"header": {"stamp": {"sec": t_ns // 10**9, "nanosec": t_ns % 10**9}, "frame_id": "lbr_link_ee"},
            "wrench": {"force": dict(zip("xyz", w[:3])), "torque": dict(zip("xyz", w[3:]))}}


def test_malformed_bags_are_rejected_with_one_line(tmp_path):
    from pipeline.robot.simulate import JOINT_STATE_MSGDEF, WRENCH_STAMPED_MSGDEF

    js = ("sensor_msgs/msg/JointState", JOINT_STATE_MSGDEF)
    ws = ("geometry_msgs/msg/WrenchStamped", WRENCH_STAMPED_MSGDEF)
    times = [10**9 + i * 5_000_000 for i in range(100)]
    q = [0.1, 0.5, 0.0, -1.2, 0.0, 0.8, 0.0]
    good = {"/lbr/joint_states": [(t, _joint_msg(t, q)) for t in times],
            "/lbr/force_torque_broadcaster/wrench": [(t, _wrench_msg(t, [0.0] * 6)) for t in times]}
    out = tmp_path / "out"
    # Wrong schema on a known topic.
    bag = _bag(tmp_path, good, {"/lbr/joint_states": ws, "/lbr/force_torque_broadcaster/wrench": ws})
    assert_one_line_error(run_cli("ingest", "ros2", str(bag), "--out", str(out)), "/lbr/joint_states",
                          "geometry_msgs/msg/WrenchStamped", "expected sensor_msgs/msg/JointState")
    # A missing topic.
    bag = _bag(tmp_path, {"/lbr/joint_states": good["/lbr/joint_states"]}, {"/lbr/joint_states": js})
    assert_one_line_error(run_cli("ingest", "ros2", str(bag), "--out", str(out)), "/lbr/force_torque_broadcaster/wrench", "missing")
    # A gap longer than max_gap_s, named by topic and time.
    gappy = dict(good)
    gappy["/lbr/joint_states"] = [m for k, m in enumerate(good["/lbr/joint_states"]) if not 40 <= k < 60]
    bag = _bag(tmp_path, gappy, {"/lbr/joint_states": js, "/lbr/force_torque_broadcaster/wrench": ws})
    assert_one_line_error(run_cli("ingest", "ros2", str(bag), "--out", str(out)), "/lbr/joint_states", "gap of 0.105 s",
                          "t = 0.195 s")
    # Duplicates and a few dropped samples are counted, not fatal.
    dup = dict(good)
    dup["/lbr/joint_states"] = good["/lbr/joint_states"][:50] + good["/lbr/joint_states"][49:70] + good["/lbr/joint_states"][72:]
    bag = _bag(tmp_path, dup, {"/lbr/joint_states": js, "/lbr/force_torque_broadcaster/wrench": ws})
    result = run_cli("ingest", "ros2", str(bag), "--out", str(out))
    assert result.returncode == 0, result.stderr
    report = json.loads(Recording.open(out / "hand.mcap").recording_metadata["topic_report"])["/lbr/joint_states"]
    assert report["duplicates"] == 1 and report["dropped"] == 2
    # Truncated: the file cut in half.
    whole = bag.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(whole[: len(whole) // 2])
    assert_one_line_error(run_cli("ingest", "ros2", str(cut), "--out", str(out)), "cut.mcap")
    assert not (out / "cut.mcap").exists()


def test_appendix_a_upward_elbow_force_through_the_robot_path(tmp_path):
    """Static PE, SE, AR = 0, 90, 60 deg; a force along +Y (ground) on the elbow stepping 0, 20,
    50, 100, 200 N every 0.2 s, measured by the robot as the opposite wrench at its flange. From
    each step to the next the mean deltoid activation falls and pectoralis major rises (last frame
    of each step), and no activation moves faster than its dynamics allow."""
    from pipeline.robot import lbr
    from pipeline.robot.session import Session
    from pipeline.robot.shoulder import Glenohumeral
    from pipeline.robot.simulate import JOINT_STATE_MSGDEF, WRENCH_STAMPED_MSGDEF
    from stages.rmr import activation_bounds

    session = Session()
    gh = Glenohumeral(data.path("model/TSM_subject_noWeight.osim"))
    R_sh = gh.humerus_rotation(np.radians([0.0, 90.0, 60.0]))
    p_f, R_f = session.flange_from_humerus(R_sh, R_sh @ (gh.elbow_in_humerus - gh.gh_in_humerus))
    q = lbr.inverse_from_scratch(p_f, R_f)
    rate, steps = 200, (0.0, 20.0, 50.0, 100.0, 200.0)
    n = int(0.2 * rate) * len(steps)
    times = [10**9 + i * 5_000_000 for i in range(n)]
    force_arm_base = [session.R_base_shoulder @ np.array([0.0, steps[min(i // 40, 4)], 0.0]) for i in range(n)]
    wrench = [np.concatenate([R_f.T @ -f, np.zeros(3)]) for f in force_arm_base]  # on the robot, flange frame
    bag = _bag(tmp_path, {"/lbr/joint_states": [(t, _joint_msg(t, q)) for t in times],
                          "/lbr/force_torque_broadcaster/wrench": [(t, _wrench_msg(t, w.tolist())) for t, w in zip(times, wrench)]},
               {"/lbr/joint_states": ("sensor_msgs/msg/JointState", JOINT_STATE_MSGDEF),
                "/lbr/force_torque_broadcaster/wrench": ("geometry_msgs/msg/WrenchStamped", WRENCH_STAMPED_MSGDEF)})
    assert run_cli("ingest", "ros2", str(bag), "--out", str(tmp_path / "rec")).returncode == 0
    rec_path = tmp_path / "rec" / "hand.mcap"
    result = run_cli("run", "--stage", "rmr", "--no-view", str(rec_path))
    assert result.returncode == 0, result.stderr
    rec = Recording.open(rec_path)
    q_ch = rec.read("/kinematics/q_unfiltered")
    assert np.allclose(np.degrees([q_ch.column(c)[0] for c in ("plane_elv", "shoulder_elv", "axial_rot")]), [0, 90, 60], atol=1e-4)
    elbow = rec.read("/forces/elbow_wrench")
    # +Y ground on an arm elevated 90 deg (in the model's frame, with its default thorax tilt, about
    # 10 deg from horizontal): nearly all of it perpendicular to the humerus, in (y_el, z_el).
    perpendicular = np.hypot(elbow.column("force_y"), elbow.column("force_z"))
    assert 0.97 * 200 < perpendicular[-1] <= 200.0 + 1e-6 and perpendicular[0] < 1e-9
    act = rec.read("/rmr/activation")
    deltoid = [act.names.index(m) for m in ("DeltoideusClavicle_A", "DeltoideusScapula_M", "DeltoideusScapula_P")]
    pectoralis = [act.names.index(m) for m in ("PectoralisMajorClavicle_S", "PectoralisMajorThorax_I", "PectoralisMajorThorax_M")]
    last = [40 * (k + 1) - 1 for k in range(len(steps))]
    d = act.values[last][:, deltoid].mean(axis=1)
    p = act.values[last][:, pectoralis].mean(axis=1)
    assert (np.diff(d) < 0).all() and (np.diff(p) > 0).all(), (d, p)
    a = act.values
    lower, upper = activation_bounds(a[:-1], 1.0 / rate, 0.010, 0.040)
    assert (a[1:] >= lower - 1e-6).all() and (a[1:] <= upper + 1e-6).all()


def test_report_sessions_shows_force_growing_with_stiffness(tmp_path):
    bags, recs = tmp_path / "bags", tmp_path / "recs"
    for k in ("10", "50"):
        bag = bags / f"abduction_K{k}.mcap"
        assert run_cli("simulate", "session", "--exercise", "abduction", "--stiffness", k, "--duration", "3.5",
                       "--out", str(bag)).returncode == 0
        assert run_cli("ingest", "ros2", str(bag), "--out", str(recs)).returncode == 0
    result = run_cli("run", "--stage", "all", "--no-view", str(recs))
    assert result.returncode == 0, result.stderr
    report = run_cli("report", "sessions", str(recs), "--json")
    assert report.returncode == 0, report.stderr
    rows = {r["stiffness_N_per_m"]: r for r in json.loads(report.stdout)}
    assert set(rows) == {10.0, 50.0} and all(r["exercise"] == "abduction" for r in rows.values())
    assert rows[50.0]["peak_force_N"] > 3 * rows[10.0]["peak_force_N"] > 0
    assert all(r["peak_strain_pct"] > 0 for r in rows.values())
    assert_one_line_error(run_cli("report", "sessions", str(tmp_path / "bags")), "no processed robot recordings")


def test_forces_from_external_joint_torques_match_the_wrench_path(tmp_path):
    """The same session through /lbr/state's external torques (J^T w, solved for w) gives the
    elbow wrench the wrench topic gives."""
    rec, _ = _session(tmp_path, "both", "--no-noise")
    torque_run = run_cli("run", "--stage", "forces", "--no-view", "--set", "forces.source=torque", str(rec))
    assert torque_run.returncode == 0, torque_run.stderr
    via_torque = Recording.open(rec).read("/forces/elbow_wrench")
    assert via_torque.attrs["source"] == "torque"
    report = json.loads(run_cli("validate", "session", str(rec), "--truth", str(tmp_path), "--json").stdout)
    assert report["force_error_N_max"] < 0.05 and report["torque_error_Nm_max"] < 0.005


def test_bad_sessions_and_clock_edges_are_clear_errors(tmp_path):
    from pipeline.errors import PipelineError
    from pipeline.robot.session import Session
    from pipeline.robot.simulate import JOINT_STATE_MSGDEF, WRENCH_STAMPED_MSGDEF

    for text, fragment in (('load = "2 kg"\n', "'load'"), ("shoulder_in_base = [0.1, 0.2]\n", "shoulder_in_base"),
                           ("max_gap_s = -1\n", "max_gap_s")):
        path = tmp_path / "s.toml"
        path.write_text(text)
        with pytest.raises(PipelineError, match=fragment):
            Session.from_toml(path)
    # A wrench that starts before the first joint state: the session clock starts with it.
    js = ("sensor_msgs/msg/JointState", JOINT_STATE_MSGDEF)
    ws = ("geometry_msgs/msg/WrenchStamped", WRENCH_STAMPED_MSGDEF)
    times = [10**9 + i * 5_000_000 for i in range(60)]
    q = [0.1, 0.5, 0.0, -1.2, 0.0, 0.8, 0.0]
    bag = _bag(tmp_path, {"/lbr/joint_states": [(t + 2_000_000, _joint_msg(t + 2_000_000, q)) for t in times],
                          "/lbr/force_torque_broadcaster/wrench": [(t, _wrench_msg(t, [0.0] * 6)) for t in times]},
               {"/lbr/joint_states": js, "/lbr/force_torque_broadcaster/wrench": ws})
    assert run_cli("ingest", "ros2", str(bag), "--out", str(tmp_path / "out")).returncode == 0
    rec = Recording.open(tmp_path / "out" / "hand.mcap")
    assert rec.read("/robot/wrench").log_time_ns[0] == 0 and rec.read("/robot/joint_position").log_time_ns[0] == 2_000_000
    # A bag folder, as `ros2 bag record` writes it, is named as such.
    assert_one_line_error(run_cli("ingest", "ros2", str(tmp_path / "out")), "bag folder")
