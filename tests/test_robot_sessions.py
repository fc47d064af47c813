"""Robot sessions end to end: simulated bag -> ingest ros2 -> kinematics, forces -> compared with
the simulator's ground truth; malformed bags; the thesis' appendix A check through the robot path;
the forces' one rule for aligning force samples to the frames."""

import hashlib
import json

import numpy as np
import pytest

from pipeline.models import data
from pipeline.recording import Recording
from pipeline.robot import messages

from conftest import assert_one_line_error, run_cli
from pipeline import catalogue


def _session(tmp_path, name, *extra, run_set=()):
    bag = tmp_path / f"{name}.mcap"
    result = run_cli("simulate", "session", "--exercise", "flexion", "--stiffness", "50", "--duration", "4",
                     "--out", str(bag), *extra)
    assert result.returncode == 0, result.stderr
    assert (tmp_path / f"{name}.truth.parquet").exists()
    result = run_cli("ingest", "ros2", str(bag), "--out", str(tmp_path / "rec"))
    assert result.returncode == 0, result.stderr
    rec = tmp_path / "rec" / f"{name}.mcap"
    for stage in ("kinematics", "forces"):
        result = run_cli("run", "--stage", stage, "--no-view", *[a for v in run_set for a in ("--set", v)], str(rec))
        assert result.returncode == 0, result.stderr
    report = run_cli("validate", "session", str(rec), "--truth", str(tmp_path), "--json")
    assert report.returncode == 0, report.stderr
    return rec, json.loads(report.stdout)


@pytest.mark.slow
def test_round_trip_without_noise_recovers_angles_and_forces(tmp_path):
    # Unfiltered: the route itself is exact (the default low-pass would also smooth the truth's
    # own first and last samples, where the simulator's rotational velocity is 0).
    rec, report = _session(tmp_path, "exact", "--no-noise", run_set=("forces.cutoff_hz=0",))
    assert report["frames"] == 401  # 4 s at the stack's default 100 Hz
    assert report["angle_error_deg_max"] < 0.1 and report["angle_error_deg_max"] < 1e-4  # exact up to the solver
    assert report["force_error_N_max"] < 0.05 and report["torque_error_Nm_max"] < 0.005
    assert report["peak_force_N"] > 2.0  # the impedance really pushed back
    meta = Recording.open(rec).recording_metadata
    assert json.loads(meta["simulation"])["exercise"] == "flexion"


@pytest.mark.regression  # 8-20 s: make regression, to keep make test under 10 minutes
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


JS = (messages.JOINT_STATE, messages.definition(messages.JOINT_STATE))
WS = (messages.WRENCH_STAMPED, messages.definition(messages.WRENCH_STAMPED))


@pytest.mark.slow
def test_malformed_bags_are_rejected_with_one_line(tmp_path):
    js, ws = JS, WS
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


@pytest.mark.slow
def test_appendix_a_upward_elbow_force_through_the_robot_path(tmp_path):
    """Static PE, SE, AR = 0, 90, 60 deg; a force along +Y (ground) on the elbow stepping 0, 20,
    50, 100, 200 N every 0.2 s, measured by the robot as the opposite wrench at its flange. From
    each step to the next the mean deltoid activation falls and pectoralis major rises (last frame
    of each step), and no activation moves faster than its dynamics allow."""
    from pipeline.robot.session import Session
    from pipeline.models.shoulder import Glenohumeral
    from pipeline.kernels.rmr import activation_bounds

    session = Session()
    gh = Glenohumeral(data.path("model/TSM_subject_noWeight.osim"))
    R_sh = gh.humerus_rotation(np.radians([0.0, 90.0, 60.0]))
    p_f, R_f = session.flange_from_humerus(R_sh, R_sh @ (gh.elbow_in_humerus - gh.gh_in_humerus))
    q = session.arm.inverse_from_scratch(p_f, R_f)
    rate, steps = 200, (0.0, 20.0, 50.0, 100.0, 200.0)
    n = int(0.2 * rate) * len(steps)
    times = [10**9 + i * 5_000_000 for i in range(n)]
    force_arm_base = [session.R_base_shoulder @ np.array([0.0, steps[min(i // 40, 4)], 0.0]) for i in range(n)]
    wrench = [np.concatenate([R_f.T @ -f, np.zeros(3)]) for f in force_arm_base]  # on the robot, flange frame
    bag = _bag(tmp_path, {"/lbr/joint_states": [(t, _joint_msg(t, q)) for t in times],
                          "/lbr/force_torque_broadcaster/wrench": [(t, _wrench_msg(t, w.tolist())) for t, w in zip(times, wrench)]},
               {"/lbr/joint_states": JS, "/lbr/force_torque_broadcaster/wrench": WS})
    assert run_cli("ingest", "ros2", str(bag), "--out", str(tmp_path / "rec")).returncode == 0
    rec_path = tmp_path / "rec" / "hand.mcap"
    # The steps as they are: the forces' low-pass (which matches the kinematics' band) would blur them.
    result = run_cli("run", "--stage", "rmr", "--no-view", "--set", "forces.cutoff_hz=0", str(rec_path))
    assert result.returncode == 0, result.stderr
    rec = Recording.open(rec_path)
    q_ch = rec.read(catalogue.Q_UNFILTERED.topic)
    assert np.allclose(np.degrees([q_ch.column(c)[0] for c in ("plane_elv", "shoulder_elv", "axial_rot")]), [0, 90, 60], atol=1e-4)
    elbow = rec.read(catalogue.ELBOW_WRENCH.topic)
    # +Y ground on an arm elevated 90 deg (in the model's frame, with its default thorax tilt, about
    # 10 deg from horizontal): nearly all of it perpendicular to the humerus, in (y_el, z_el).
    perpendicular = np.hypot(elbow.column("force_y"), elbow.column("force_z"))
    assert 0.97 * 200 < perpendicular[-1] <= 200.0 + 1e-6 and perpendicular[0] < 1e-9
    act = rec.read(catalogue.ACTIVATION.topic)
    deltoid = [act.names.index(m) for m in ("DeltoideusClavicle_A", "DeltoideusScapula_M", "DeltoideusScapula_P")]
    pectoralis = [act.names.index(m) for m in ("PectoralisMajorClavicle_S", "PectoralisMajorThorax_I", "PectoralisMajorThorax_M")]
    last = [40 * (k + 1) - 1 for k in range(len(steps))]
    d = act.values[last][:, deltoid].mean(axis=1)
    p = act.values[last][:, pectoralis].mean(axis=1)
    assert (np.diff(d) < 0).all() and (np.diff(p) > 0).all(), (d, p)
    a = act.values
    lower, upper = activation_bounds(a[:-1], 1.0 / rate, 0.010, 0.040)
    assert (a[1:] >= lower - 1e-6).all() and (a[1:] <= upper + 1e-6).all()


@pytest.mark.regression  # 15-30 s: make regression, to keep make test under 10 minutes
def test_rosbag2_folders_of_both_lbr_state_branches_run_all_stages_and_report(tmp_path):
    """Bags as the stack records them (rosbag2 folders split every 1.5 s, fri-1 and fri-2, 100 Hz,
    the estimator's wrench): ingest, `run --stage all`, the forces from the external torques
    within 1 N of the truth, and `report sessions` with exercise, stiffness and robot."""
    bags, recs = tmp_path / "bags", tmp_path / "recs"
    for k, fri in (("10", "1"), ("50", "2")):
        bag = bags / f"abduction_K{k}"
        result = run_cli("simulate", "session", "--exercise", "abduction", "--stiffness", k, "--duration", "3.5",
                         "--fri", fri, "--split-s", "1.5", "--out", str(bag))
        assert result.returncode == 0, result.stderr
        assert (bag / "metadata.yaml").is_file() and len(list(bag.glob("*.mcap"))) == 3
        result = run_cli("ingest", "ros2", str(bag), "--out", str(recs))
        assert result.returncode == 0, result.stderr
        assert "warning" not in result.stderr
        meta = Recording.open(recs / f"abduction_K{k}.mcap").recording_metadata
        assert meta["lbr_state"] == f"fri-{fri}" and meta["rate_hz"] == "100" and meta["robot"] == "iiwa7"
        assert meta["exercise"] == "abduction" and float(meta["stiffness_n_per_m"]) == float(k)
    result = run_cli("run", "--stage", "all", "--no-view", str(recs))
    assert result.returncode == 0, result.stderr
    for k in ("10", "50"):
        rec = recs / f"abduction_K{k}.mcap"
        assert Recording.open(rec).read(catalogue.ELBOW_WRENCH.topic).attrs["source"] == "torque"
        report = json.loads(run_cli("validate", "session", str(rec), "--truth", str(bags), "--json").stdout)
        assert 0.05 < report["force_error_N_max"] <= 1.0, report  # default noise is there, and within 1 N
        assert report["angle_error_deg_max"] < 0.1
    report = run_cli("report", "sessions", str(recs), "--json")
    assert report.returncode == 0, report.stderr
    rows = {r["stiffness_N_per_m"]: r for r in json.loads(report.stdout)}
    assert set(rows) == {10.0, 50.0} and all(r["exercise"] == "abduction" and r["robot"] == "iiwa7" for r in rows.values())
    assert rows[50.0]["peak_force_N"] > 3 * rows[10.0]["peak_force_N"] > 0
    assert all(r["peak_strain_pct"] > 0 for r in rows.values())
    table = run_cli("report", "sessions", str(recs))
    assert table.returncode == 0 and "?" not in table.stdout.split("robot sessions in")[-1].replace(str(recs), "")
    assert_one_line_error(run_cli("report", "sessions", str(tmp_path / "bags")), "no processed robot recordings")


@pytest.mark.regression  # 8-20 s: make regression, to keep make test under 10 minutes
def test_forces_default_to_the_external_torques_and_the_estimators_wrench_is_cut(tmp_path):
    """Without noise the default (external torques through J) is within 0.05 N; the driver's
    estimate on the wrench topic, forced, loses its 2 N dead-band and says so."""
    rec, report = _session(tmp_path, "both", "--no-noise")
    attrs = Recording.open(rec).read(catalogue.ELBOW_WRENCH.topic).attrs
    assert attrs["source"] == "torque" and attrs["wrench_topic"].startswith("driver estimate (dead-band)")
    assert report["force_error_N_max"] < 0.05
    wrench_run = run_cli("run", "--stage", "forces", "--no-view", "--set", "forces.source=wrench", str(rec))
    assert wrench_run.returncode == 0, wrench_run.stderr
    assert "warning: both.mcap forces: source wrench topic /lbr/force_torque_broadcaster/wrench" in wrench_run.stderr
    via_wrench = json.loads(run_cli("validate", "session", str(rec), "--truth", str(tmp_path), "--json").stdout)
    assert via_wrench["force_error_N_max"] > 1.0  # the dead-band's 2 N, less what the elbow frame spreads


@pytest.mark.slow
def test_bad_sessions_and_clock_edges_are_clear_errors(tmp_path):
    from pipeline.errors import PipelineError
    from pipeline.robot.session import Session
    for text, fragment in (('load = "2 kg"\n', "'load'"), ("shoulder_in_base = [0.1, 0.2]\n", "shoulder_in_base"),
                           ("max_gap_s = -1\n", "max_gap_s")):
        path = tmp_path / "s.toml"
        path.write_text(text)
        with pytest.raises(PipelineError, match=fragment):
            Session.from_toml(path)
    # A wrench that starts before the first joint state: the session clock starts with it.
    js, ws = JS, WS
    times = [10**9 + i * 5_000_000 for i in range(60)]
    q = [0.1, 0.5, 0.0, -1.2, 0.0, 0.8, 0.0]
    bag = _bag(tmp_path, {"/lbr/joint_states": [(t + 2_000_000, _joint_msg(t + 2_000_000, q)) for t in times],
                          "/lbr/force_torque_broadcaster/wrench": [(t, _wrench_msg(t, [0.0] * 6)) for t in times]},
               {"/lbr/joint_states": js, "/lbr/force_torque_broadcaster/wrench": ws})
    assert run_cli("ingest", "ros2", str(bag), "--out", str(tmp_path / "out")).returncode == 0
    rec = Recording.open(tmp_path / "out" / "hand.mcap")
    assert rec.read(catalogue.WRENCH.topic).log_time_ns[0] == 0 and rec.read(catalogue.JOINT_POSITION.topic).log_time_ns[0] == 2_000_000
    # A bag folder, as `ros2 bag record` writes it, is named as such.
    assert_one_line_error(run_cli("ingest", "ros2", str(tmp_path / "out")), "bag folder")


# --- the real stack's bags: rosbag2 folders, LBRState branches, robot_name, decoding, rate ----

STATE_FRI1 = (messages.LBR_STATE, messages.definition(messages.LBR_STATE, "fri-1"))
STATE_FRI2 = (messages.LBR_STATE, messages.definition(messages.LBR_STATE, "fri-2"))
Q0 = [0.1, 0.5, 0.0, -1.2, 0.0, 0.8, 0.0]


def _raw_bag(path, schemas, messages_):
    """A ROS 2 MCAP file from {topic: (type, definition)} and [(topic, t_ns, dict or raw CDR bytes)]
    (bytes: written as they are, e.g. a payload its definition cannot decode)."""
    from mcap.writer import Writer
    from mcap_ros2._dynamic import serialize_dynamic

    with open(path, "wb") as f:
        w = Writer(f)
        w.start(profile="ros2", library="test")
        ids, encoders = {}, {}
        for topic, (ros_type, text) in schemas.items():
            sid = w.register_schema(ros_type, "ros2msg", text.encode())
            ids[topic] = w.register_channel(topic, "cdr", sid)
            encoders[topic] = serialize_dynamic(ros_type, text)[ros_type]
        for seq, (topic, t_ns, msg) in enumerate(messages_):
            data = msg if isinstance(msg, bytes) else encoders[topic](msg)
            w.add_message(ids[topic], log_time=t_ns, data=data, publish_time=t_ns, sequence=seq)
        w.finish()
    return path


def _state_msg(q, tau):
    return {"sample_time": 0.01, "session_state": 4, "time_stamp_sec": 12, "time_stamp_nano_sec": 5,
            "measured_joint_position": list(q), "commanded_joint_position": list(q), "external_torque": list(tau)}


def _stack_messages(n, rate_hz=100.0, name="lbr", wrench=None, t0=10**18):
    """joint_states, wrench and state of a still arm, as the stack publishes them."""
    out = []
    for i in range(n):
        t = t0 + int(round(i * 1e9 / rate_hz))
        js = _joint_msg(t, Q0)
        js["name"] = [f"{name}_A{k + 1}" for k in range(7)]
        out.append((f"/{name}/joint_states", t, js))
        w = _wrench_msg(t, wrench[i] if wrench is not None else [0.0] * 6)
        w["header"]["frame_id"] = f"{name}_link_ee"
        out.append((f"/{name}/force_torque_broadcaster/wrench", t, w))
        out.append((f"/{name}/state", t + 40_000, _state_msg(Q0, [0.01 * k for k in range(7)])))
    return out


def _stack_schemas(name="lbr", state=STATE_FRI1):
    return {f"/{name}/joint_states": JS, f"/{name}/force_torque_broadcaster/wrench": WS, f"/{name}/state": state}


def _rosbag2(folder, schemas, messages_, per_file, metadata=True):
    """A rosbag2 folder: <folder>_0.mcap ... of ``per_file`` messages each, and metadata.yaml."""
    import yaml

    folder.mkdir(parents=True)
    names = []
    for k in range(0, len(messages_), per_file):
        names.append(f"{folder.name}_{k // per_file}.mcap")
        _raw_bag(folder / names[-1], schemas, messages_[k:k + per_file])
    if metadata:
        info = {"version": 8, "storage_identifier": "mcap", "relative_file_paths": names, "compression_format": "",
                "compression_mode": "", "message_count": len(messages_)}
        (folder / "metadata.yaml").write_text(yaml.safe_dump({"rosbag2_bagfile_information": info}))
    return folder


def test_rosbag2_folders_are_one_recording_and_their_files_are_checked(tmp_path):
    from pipeline.errors import PipelineError
    from pipeline.sources import ros2

    msgs = _stack_messages(300)
    bag = _rosbag2(tmp_path / "session_a", _stack_schemas(), msgs, per_file=250)
    channels, meta, prov = ros2.read_session(bag)
    rec = meta["recording"]
    assert json.loads(rec["source_files"]) == ["session_a_0.mcap", "session_a_1.mcap", "session_a_2.mcap", "session_a_3.mcap"]
    joints = next(c for c in channels if c.topic == catalogue.JOINT_POSITION.topic)
    assert len(joints) == 300 and joints.attrs["sample_rate_hz"] == "100" and rec["rate_hz"] == "100"
    assert rec["lbr_state"] == "fri-1" and rec["trial"] == "session_a"
    torque = next(c for c in channels if c.topic == catalogue.EXTERNAL_TORQUE.topic)
    assert np.allclose(torque.values[0], [0.01 * k for k in range(7)])  # LBRState's external_torque, not effort
    # The digest covers every file, in order.
    whole = b"".join((bag / f"session_a_{k}.mcap").read_bytes() for k in range(4))
    assert rec["source_bag_sha256"] == hashlib.sha256(whole).hexdigest() == prov.inputs["@bag"]
    # A listed file missing; a folder without metadata.yaml: rosbag2's own names are read in order.
    gone = _rosbag2(tmp_path / "gone", _stack_schemas(), msgs, per_file=250)
    (gone / "gone_1.mcap").unlink()
    with pytest.raises(PipelineError, match="lists gone_1.mcap, which is not in"):
        ros2.read_session(gone)
    bare = _rosbag2(tmp_path / "bare", _stack_schemas(), msgs, per_file=250, metadata=False)
    assert len(next(c for c in ros2.read_session(bare)[0] if c.topic == catalogue.JOINT_POSITION.topic)) == 300
    (bare / "bare_7.mcap").write_bytes((bare / "bare_0.mcap").read_bytes())  # a number missing
    with pytest.raises(PipelineError, match="bag folder without metadata.yaml"):
        ros2.read_session(bare)
    fri2 = _rosbag2(tmp_path / "f2", _stack_schemas(state=STATE_FRI2), msgs, per_file=400)
    assert ros2.read_session(fri2)[1]["recording"]["lbr_state"] == "fri-2"


def test_robot_name_is_recognised_from_the_topics_and_wrong_joint_names_are_one_line(tmp_path):
    from pipeline.robot.session import Session
    from pipeline.sources import ros2

    bag = _raw_bag(tmp_path / "lbr2.mcap", _stack_schemas("lbr2"), _stack_messages(50, name="lbr2"))
    channels, meta, _ = ros2.read_session(bag)
    assert meta["recording"]["robot_name"] == "lbr2" and meta["recording"]["robot_name_from"].startswith("the bag's topics")
    assert json.loads(meta["recording"]["session"])["state_topic"] == "/lbr2/state"
    assert len(next(c for c in channels if c.topic == catalogue.JOINT_POSITION.topic)) == 50
    assert next(c for c in channels if c.topic == catalogue.WRENCH.topic).attrs["frame"] == "lbr2_link_ee"
    # Joints named for another robot than the topics: one line naming the topic and the names found.
    msgs = _stack_messages(50)
    for topic, _, m in msgs:
        if topic.endswith("joint_states"):
            m["name"] = [f"arm_A{k + 1}" for k in range(7)]
    bag = _raw_bag(tmp_path / "names.mcap", _stack_schemas(), msgs)
    assert_one_line_error(run_cli("ingest", "ros2", str(bag), "--out", str(tmp_path / "out")),
                          "/lbr/joint_states", "no joint lbr_A1", "arm_A1, arm_A2")
    # Two robots in one bag: which one is for the config to say.
    both = _raw_bag(tmp_path / "two.mcap", {**_stack_schemas("left"), **_stack_schemas("right")},
                    _stack_messages(20, name="left") + _stack_messages(20, name="right"))
    with pytest.raises(Exception, match="several robots.*robot_name"):
        ros2.read_session(both, Session())


@pytest.mark.slow
def test_undecodable_messages_are_counted_and_warned_and_too_many_are_an_error(tmp_path):
    msgs = _stack_messages(300)
    from mcap_ros2._dynamic import serialize_dynamic

    short = serialize_dynamic(*STATE_FRI2)[messages.LBR_STATE](_state_msg(Q0, [0.0] * 7))
    assert len(short) == messages.LBR_STATE_SIZES["fri-2"]
    states = [k for k, m in enumerate(msgs) if m[0] == "/lbr/state"]
    bad = list(msgs)
    bad[states[100]] = ("/lbr/state", bad[states[100]][1], short)  # a fri-2 payload under the fri-1 definition
    bag = _raw_bag(tmp_path / "one_bad.mcap", _stack_schemas(), bad)
    result = run_cli("ingest", "ros2", str(bag), "--out", str(tmp_path / "out"))
    assert result.returncode == 0, result.stderr
    warning = [line for line in result.stderr.splitlines() if line.startswith("warning:")]
    assert len(warning) == 1 and "/lbr/state: 1 of 300 messages cannot be decoded" in warning[0]
    assert "payload of 316 bytes" in warning[0] and "fri-1" in warning[0]
    report = json.loads(Recording.open(tmp_path / "out" / "one_bad.mcap").recording_metadata["topic_report"])
    assert report["/lbr/state"]["undecodable"] == 1 and report["/lbr/joint_states"]["undecodable"] == 0
    for k in states[:10]:
        bad[k] = ("/lbr/state", bad[k][1], short)
    bag = _raw_bag(tmp_path / "many_bad.mcap", _stack_schemas(), bad)
    assert_one_line_error(run_cli("ingest", "ros2", str(bag), "--out", str(tmp_path / "out")),
                          "/lbr/state", "11 of 300 messages cannot be decoded", "more than 2%")


@pytest.mark.slow
def test_a_rate_unlike_the_configured_one_is_an_error(tmp_path):
    bag = _raw_bag(tmp_path / "fast.mcap", _stack_schemas(), _stack_messages(100, rate_hz=200.0))
    config = tmp_path / "s.toml"
    config.write_text("rate_hz = 100.0\n")
    assert_one_line_error(run_cli("ingest", "ros2", str(bag), "--config", str(config), "--out", str(tmp_path / "out")),
                          "/lbr/joint_states", "200 Hz", "rate_hz is 100 Hz")
    config.write_text("rate_hz = 199.0\n")  # within 2 %
    assert run_cli("ingest", "ros2", str(bag), "--config", str(config), "--out", str(tmp_path / "out")).returncode == 0


@pytest.mark.slow
def test_the_estimators_dead_band_is_recognised_and_warned_when_its_wrench_is_used(tmp_path):
    from pipeline.robot.session import Session
    from pipeline.kernels.forces import estimator_signature

    rng = np.random.default_rng(0)
    n = 300
    force = 3.0 * np.sin(np.linspace(0, 3 * np.pi, n))[:, None] * [1.0, 0.5, 0.2] + rng.normal(scale=0.2, size=(n, 3))
    deadband = np.where(np.abs(force) <= 2.0, 0.0, force - np.sign(force) * 2.0)
    wrench = np.column_stack([deadband, np.zeros((n, 3))])
    sensor = np.column_stack([force, rng.normal(scale=0.02, size=(n, 3))])
    assert "exactly 0" in estimator_signature(wrench) and estimator_signature(sensor) == ""
    clipped = np.where(np.abs(force) <= 2.0, 0.0, force)  # a dead-band that clips: steps of 2 N
    clipped_sig = estimator_signature(np.column_stack([clipped[:, :1], sensor[:, 1:]]))
    assert "exactly 0" in clipped_sig or "steps" in clipped_sig
    bag = _raw_bag(tmp_path / "est.mcap", _stack_schemas(), _stack_messages(n, wrench=wrench.tolist()))
    config = tmp_path / "s.toml"
    config.write_text("force_torque_sensor = true\n")
    out = tmp_path / "out"
    assert run_cli("ingest", "ros2", str(bag), "--config", str(config), "--out", str(out)).returncode == 0
    result = run_cli("run", "--stage", "forces", "--no-view", str(out / "est.mcap"))
    assert result.returncode == 0, result.stderr
    warning = [line for line in result.stderr.splitlines() if line.startswith("warning:")]
    assert len(warning) == 1 and "source wrench topic /lbr/force_torque_broadcaster/wrench" in warning[0]
    assert "force_torque_sensor = true" in warning[0] and "driver's estimate" in warning[0]
    attrs = Recording.open(out / "est.mcap").read(catalogue.ELBOW_WRENCH.topic).attrs
    assert attrs["source"] == "wrench" and attrs["wrench_topic"].startswith("driver estimate (dead-band)")
    assert Session.from_dict(json.loads(Recording.open(out / "est.mcap").recording_metadata["session"])).force_torque_sensor


def test_align_wrench_holds_the_latest_sample_at_or_before_each_frame():
    from pipeline.kernels.forces import align_wrench

    samples_ns = np.array([100, 200, 300])
    values = np.array([[1.0], [2.0], [3.0]])
    frames_ns = np.array([50, 100, 150, 199, 200, 299, 300, 1000])
    assert align_wrench(frames_ns, samples_ns, values)[:, 0].tolist() == [1.0, 1.0, 1.0, 1.0, 2.0, 2.0, 3.0, 3.0]
    assert align_wrench(np.int64(250), samples_ns, values).tolist() == [2.0]  # one frame, as live mode asks
    assert align_wrench(samples_ns, samples_ns, values) is not values and \
        np.array_equal(align_wrench(samples_ns, samples_ns, values), values)  # stamps that coincide: each its own


def _robot_channels(offset_ns: int, n: int = 120):
    """Joint angles at 100 Hz and external torques stamped ``offset_ns`` after each joint sample."""
    from pipeline import catalogue
    from pipeline.kernels.lbr import JOINTS

    t_ns = np.arange(n, dtype=np.int64) * 10_000_000
    phase = np.linspace(0.0, 2.0, n)[:, None]
    joints = np.array([0.2, 0.9, -0.1, -1.4, 0.3, 0.8, -0.2]) + 0.1 * np.sin(phase + np.arange(7))
    torque = 2.0 * np.cos(3 * phase + np.arange(7))
    rate = {"sample_rate_hz": "100"}
    return {catalogue.JOINT_POSITION.topic: catalogue.JOINT_POSITION.channel(t_ns, joints, rate, names=JOINTS),
            catalogue.EXTERNAL_TORQUE.topic: catalogue.EXTERNAL_TORQUE.channel(t_ns + offset_ns, torque, rate, names=JOINTS)}


@pytest.mark.parametrize("offset_ns", [0, 3_000_000, -4_000_000])
def test_forces_are_on_the_frames_clock_each_frame_with_the_latest_sample(offset_ns):
    """The forces stage computes each joint-angle frame from the force sample live mode would have
    (the latest at or before the frame): with stamps that coincide that is the frame's own."""
    from dataclasses import asdict

    from pipeline import catalogue
    from pipeline.kernels.forces import elbow_wrench
    from pipeline.robot.session import Session
    from pipeline.runner.stage import StageContext
    from stages import forces

    session = Session()
    channels = _robot_channels(offset_ns)
    joints, torque = channels[catalogue.JOINT_POSITION.topic], channels[catalogue.EXTERNAL_TORQUE.topic]
    ctx = StageContext(channels, {"session": json.dumps(asdict(session))})
    out = forces.run(ctx, forces.Params(cutoff_hz=0.0))[catalogue.ELBOW_WRENCH.topic]
    assert np.array_equal(out.log_time_ns, joints.log_time_ns)
    for i in (0, 1, 57, len(joints) - 1):
        # Stamped before its frame: the frame's own sample; after it: the one before (the first for frame 0).
        k = i if offset_ns <= 0 else max(i - 1, 0)
        assert torque.log_time_ns[k] <= joints.log_time_ns[i] or k == 0
        assert np.array_equal(out.values[i], elbow_wrench(session, joints.values[i], torque.values[k], "torque"))
    filtered = forces.run(ctx, forces.Params())[catalogue.ELBOW_WRENCH.topic]  # the low-pass on the same clock
    assert np.array_equal(filtered.log_time_ns, joints.log_time_ns) and filtered.attrs["filter"].startswith("butterworth")



def test_a_max_gap_shorter_than_the_sample_period_names_the_setting(tmp_path):
    # max_gap_s 1e-300 once named the bag's first step as "a gap"; now the range refuses it in the
    # session file, and a value within it but below the stream's period names the setting.
    from pipeline.errors import PipelineError
    from pipeline.robot.session import Session
    from pipeline.sources import ros2

    bag = _raw_bag(tmp_path / "s.mcap", _stack_schemas(), _stack_messages(20))
    with pytest.raises(PipelineError, match=r"samples every 0\.0100 s, longer than the session's max_gap_s 0\.005 s: "
                                            r"set max_gap_s in the session file"):
        ros2.read_session(bag, Session.from_dict({"max_gap_s": 0.005}))


def test_a_definition_that_does_not_parse_is_one_line_once_not_a_print_per_message(tmp_path):
    # The vendored rosidl parser prints every bad line to stderr before it raises, for every
    # message it is asked to decode: 300 lines of noise before the error.
    from mcap.writer import Writer
    from mcap_ros2._dynamic import serialize_dynamic

    schemas = _stack_schemas()
    encode = {t: serialize_dynamic(*s)[s[0]] for t, s in schemas.items()}
    stored = dict(schemas, **{"/lbr/joint_states": (JS[0], JS[1].replace("float64[] position", "float64[ position"))})
    bag = tmp_path / "bad_definition.mcap"
    with open(bag, "wb") as f:
        w = Writer(f)
        w.start(profile="ros2", library="test")
        ids = {t: w.register_channel(t, "cdr", w.register_schema(s[0], "ros2msg", s[1].encode())) for t, s in stored.items()}
        for seq, (topic, t_ns, msg) in enumerate(_stack_messages(100)):
            w.add_message(ids[topic], log_time=t_ns, data=encode[topic](msg), publish_time=t_ns, sequence=seq)
        w.finish()
    assert_one_line_error(run_cli("ingest", "ros2", str(bag), "--out", str(tmp_path / "out")),
                          "/lbr/joint_states", "100 of 100 messages cannot be decoded", "InvalidResourceName")
    assert not (tmp_path / "out").exists()


def test_ingest_writes_a_session_in_windows_as_it_would_whole(tmp_path, monkeypatch):
    """ingest ros2 holds one window of the session (its samples' values wait in an unlinked file
    beside the recording): windows of a third of a second give the recording one window gives,
    and what read_session returns whole."""
    from pipeline.sources import ros2

    bag = tmp_path / "abd"  # a rosbag2 folder, as Humble records: sqlite3, its payloads compressed
    result = run_cli("simulate", "session", "--exercise", "abduction", "--stiffness", "30", "--duration", "3",
                     "--storage", "sqlite3", "--compression", "message", "--out", str(bag))
    assert result.returncode == 0, result.stderr
    whole = ros2.ingest(bag, tmp_path / "whole")  # 3 s: one window
    monkeypatch.setattr(ros2, "WINDOW_S", 0.35)
    out = ros2.ingest(bag, tmp_path / "windows")
    a, b = Recording.open(whole), Recording.open(out)
    assert a.topics == b.topics and len(a.topics) == 3
    for topic in a.topics:
        assert a.info(topic).digest == b.info(topic).digest, topic
    assert dict(a.metadata) == dict(b.metadata)
    channels, meta, _ = ros2.read_session(bag)
    assert all(b.metadata["recording"][k] == v for k, v in meta["recording"].items())  # the clock's added
    for ch in channels:
        got = b.read(ch.topic)
        assert np.array_equal(ch.values, got.values) and np.array_equal(ch.log_time_ns, got.log_time_ns)
    assert sorted(p.name for p in (tmp_path / "windows").iterdir()) == [out.name]  # no spool left behind
