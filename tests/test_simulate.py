"""The session simulator writes what the real lbr_fri_ros2_stack writes: full LBRState of both
lbr_fri_idl branches, joint_states with the measured torque, the driver's force-torque estimate
with its stamp, LBRState on the controller's clock, rosbag2 folders; and the estimator itself."""

from __future__ import annotations

import cmath
import json
import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import yaml

from pipeline.models import data
from pipeline.models import model as model_files
from pipeline.errors import PipelineError
from pipeline.robot import bag_writer, messages, simulate
from pipeline.kernels import estimator, lbr
from pipeline.robot.session import Session
from pipeline.models.shoulder import Glenohumeral

from conftest import assert_one_line_error, run_cli

SESSION = Session()


@pytest.fixture(scope="module")
def gh() -> Glenohumeral:
    return Glenohumeral(data.path(model_files.MODEL_NO_LOAD))


@pytest.fixture(scope="module")
def noisy(gh):
    settings = simulate.Settings(exercise="abduction", stiffness=30.0, duration=3.0)
    return simulate.simulate(SESSION, gh, settings), settings


@pytest.fixture(scope="module")
def exact(gh):
    settings = simulate.Settings(exercise="flexion", stiffness=50.0, duration=3.0).without_noise()
    return simulate.simulate(SESSION, gh, settings), settings


def _raw(path: Path) -> list[tuple]:
    """(topic, schema name, schema text, log time, payload) of every message, in file order."""
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        reader = make_reader(f)
        header = reader.get_header()
        assert header.profile == "ros2"
        out = []
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            assert schema.encoding == "ros2msg" and channel.message_encoding == "cdr"
            out.append((channel.topic, schema.name, schema.data.decode(), message.log_time, bytes(message.data)))
    return out


def _decoded(path: Path) -> dict[str, list]:
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    out: dict[str, list] = {}
    with open(path, "rb") as f:
        for _s, channel, message, m in make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages():
            out.setdefault(channel.topic, []).append((message.log_time, m))
    return out


@pytest.mark.parametrize("fri, size", [("fri-1", 372), ("fri-2", 316)])
def test_lbr_state_has_the_stacks_payload_size_and_every_schema_its_stored_text(tmp_path, noisy, fri, size):
    sim, settings = noisy
    settings = replace(settings, fri=fri)
    bag = simulate.write_bag(sim, SESSION, tmp_path / "s.mcap", settings)
    rows = _raw(bag)
    state = [r for r in rows if r[0] == SESSION.state_topic]
    assert len(state) == len(sim.time) and {len(r[4]) for r in state} == {size}
    assert messages.lbr_state_variant(size) == fri
    texts = {r[1]: r[2] for r in rows}
    assert texts == {t: messages.definition(t, fri) for t in (messages.JOINT_STATE, messages.WRENCH_STAMPED, messages.LBR_STATE)}
    m = _decoded(bag)[SESSION.state_topic][0][1]
    assert (m.session_state, m.connection_quality, m.safety_state, m.drive_state, m.client_command_mode,
            m.overlay_type, m.control_mode) == (4, 3, 0, 2, 1, 1, 1)
    assert m.sample_time == pytest.approx(0.01) and m.tracking_performance == 1.0
    assert hasattr(m, "commanded_joint_position") == (fri == "fri-1")


def test_joint_states_and_wrench_share_each_cycles_stamp_and_lbr_state_runs_on_the_controllers_clock(tmp_path, noisy):
    sim, settings = noisy
    decoded = _decoded(simulate.write_bag(sim, SESSION, tmp_path / "s.mcap", settings))

    def stamps(topic):
        return np.array([m.header.stamp.sec * 10 ** 9 + m.header.stamp.nanosec for _, m in decoded[topic]])

    js, ws = stamps(SESSION.joint_states_topic), stamps(SESSION.wrench_topic)
    assert len(js) == len(sim.time) == 301 and np.array_equal(js, ws)
    assert np.all(np.diff(js) == 10_000_000)  # 100 Hz, the stack's default update_rate
    assert {m.header.frame_id for _, m in decoded[SESSION.wrench_topic]} == {"lbr_link_ee"}
    assert {m.header.frame_id for _, m in decoded[SESSION.joint_states_topic]} == {""}
    assert list(decoded[SESSION.joint_states_topic][0][1].name) == [f"lbr_A{k}" for k in range(1, 8)]
    state = decoded[SESSION.state_topic]
    ctrl = np.array([m.time_stamp_sec * 10 ** 9 + m.time_stamp_nano_sec for _, m in state], dtype=np.int64)
    log = np.array([t for t, _ in state])
    assert np.all(log > js)  # received after the cycle it reports
    offset = (ctrl - js) / 1e9
    assert np.all(np.abs(offset - settings.controller_clock_offset_s) < 1e-3)  # another epoch: a month off
    # ... and another rate: the controller's clock drifts against the ROS clock (20 ppm).
    assert (ctrl[-1] - ctrl[0]) - (js[-1] - js[0]) == pytest.approx(3.0 * 20e-6 * 1e9, abs=2)


def test_effort_is_the_measured_torque_gravity_plus_external(tmp_path, exact, noisy):
    arm = SESSION.arm
    for sim, settings in (exact, noisy):
        decoded = _decoded(simulate.write_bag(sim, SESSION, tmp_path / "s.mcap", settings))
        effort = np.array([m.effort for _, m in decoded[SESSION.joint_states_topic]])
        external = np.array([m.external_torque for _, m in decoded[SESSION.state_topic]])
        measured = np.array([m.measured_torque for _, m in decoded[SESSION.state_topic]])
        gravity = np.array([arm.gravity_torque(q) for q in sim.joints])
        assert np.array_equal(effort, measured)
        # Filtered alike (10 Hz; none without noise), so their difference is the gravity torque,
        # filtered as the driver filters: one noise sample in both, which cancels.
        lowpass = estimator.ExponentialFilter(settings.torque_filter_hz, 1.0 / settings.rate_hz)
        assert np.abs(effort - external - np.array([lowpass.step(g) for g in gravity])).max() < 1e-9
        assert np.abs(gravity).max() > 5.0  # effort is not the external torque
    sim, _ = exact
    assert np.abs(sim.external_torque_measured - sim.external_torque).max() < 1e-12  # no noise, no filter
    sim, _ = noisy
    lowpass = estimator.ExponentialFilter(10.0, 0.01)
    noise = sim.external_torque_measured - np.array([lowpass.step(x) for x in sim.external_torque])
    alpha = lowpass.alpha  # 0.1 N m of white noise through the filter: 0.1 sqrt(alpha / (2 - alpha))
    assert noise.std() == pytest.approx(0.1 * math.sqrt(alpha / (2 - alpha)), rel=0.1)


def test_velocity_is_the_drivers_backward_difference_over_the_controllers_stamps(tmp_path, noisy):
    sim, settings = noisy
    decoded = _decoded(simulate.write_bag(sim, SESSION, tmp_path / "s.mcap", settings))
    pos = np.array([m.position for _, m in decoded[SESSION.joint_states_topic]])
    vel = np.array([m.velocity for _, m in decoded[SESSION.joint_states_topic]])
    state = decoded[SESSION.state_topic]
    ctrl = np.array([m.time_stamp_sec + m.time_stamp_nano_sec * 1e-9 for _, m in state])
    assert np.abs(vel[1:] - np.diff(pos, axis=0) / np.diff(ctrl)[:, None]).max() < 1e-4
    assert np.abs(vel).max() > 0.1  # the arm really moves


def test_the_wrench_topic_is_the_drivers_estimate_from_the_state_one_cycle_late(tmp_path, noisy):
    sim, settings = noisy
    decoded = _decoded(simulate.write_bag(sim, SESSION, tmp_path / "s.mcap", settings))
    w = np.array([[m.wrench.force.x, m.wrench.force.y, m.wrench.force.z, m.wrench.torque.x, m.wrench.torque.y,
                   m.wrench.torque.z] for _, m in decoded[SESSION.wrench_topic]])
    state = [m for _, m in decoded[SESSION.state_topic]]
    ft = estimator.FTEstimator(SESSION.arm, 0.01, lag_cycles=0)
    again = np.array([ft.compute(np.array(m.measured_joint_position), np.array(m.external_torque)) for m in state])
    assert np.abs(w[1:] - again[:-1]).max() < 1e-9
    assert (w == 0).mean() > 0.2  # the dead-band's zeros: small forces cut
    assert np.abs(w - sim.wrench_on_robot).max() > 1.0  # ... and the estimate is not the truth


def _arm_pose():
    arm = lbr.arm("iiwa7")
    q = np.radians([10.0, 40.0, -5.0, -70.0, 15.0, 50.0, 20.0])
    return arm, q, arm.jacobian(q), arm.forward(q)[1]


def _in_ee(R, w):
    return np.concatenate([R.T @ w[:3], R.T @ w[3:]])


def test_the_estimators_dead_band_zeroes_small_wrenches_and_subtracts_its_threshold_from_larger_ones():
    arm, q, J, R = _arm_pose()
    ft = estimator.FTEstimator(arm, 0.01, damping=0.0, lag_cycles=0)
    small = np.array([1.9, -1.5, 0.8, 0.45, -0.3, 0.2])  # inside 2 N / 0.5 N m, in the base frame
    assert np.array_equal(ft.step(q, J.T @ small), np.zeros(6))
    big = np.array([5.0, -3.0, 1.0, 0.8, -0.2, -2.0])
    expected = _in_ee(R, np.array([3.0, -1.0, 0.0, 0.3, 0.0, -1.5]))  # the band subtracted in the base frame
    assert np.abs(estimator.FTEstimator(arm, 0.01, damping=0.0, lag_cycles=0).step(q, J.T @ big) - expected).max() < 1e-9


def test_the_estimator_recovers_the_wrench_exactly_without_band_filter_damping_and_lag():
    arm, q, J, R = _arm_pose()
    ft = estimator.FTEstimator(arm, 0.01, cutoff_hz=0.0, damping=0.0, thresholds=(0.0,) * 6, lag_cycles=0)
    rng = np.random.default_rng(3)
    for _ in range(5):
        w = rng.normal(scale=[10, 10, 10, 2, 2, 2])
        assert np.abs(ft.step(q, J.T @ w) - _in_ee(R, w)).max() < 1e-9
    # The driver's damping (0.2) biases it: the Jacobian's small singular values shrink.
    damped = estimator.FTEstimator(arm, 0.01, damping=0.2, thresholds=(0.0,) * 6, lag_cycles=0)
    w = np.array([10.0, 0, 0, 0, 0, 0])
    assert np.abs(damped.step(q, J.T @ w) - _in_ee(R, w)).max() > 0.1


def test_the_estimators_10_hz_filter_has_its_step_response_and_minus_3_db_at_the_cutoff():
    arm, q, J, R = _arm_pose()
    alpha = estimator.exponential_alpha(10.0, 0.01)
    w = 2 * math.pi * 10.0 * 0.01
    assert abs(alpha / (1 - (1 - alpha) * cmath.exp(-1j * w))) == pytest.approx(1 / math.sqrt(2), abs=1e-12)
    ft = estimator.FTEstimator(arm, 0.01, cutoff_hz=10.0, damping=0.0, thresholds=(0.0,) * 6, lag_cycles=0)
    w1 = np.array([0.0, 0.0, 10.0, 0.0, 0.0, 0.0])
    out = [ft.step(q, np.zeros(7))] + [ft.step(q, J.T @ w1) for _ in range(30)]
    z = np.array([(R @ o[:3])[2] for o in out])  # back in the base frame
    k = np.arange(1, 31)
    assert np.abs(z[1:] - 10.0 * (1 - (1 - alpha) ** k)).max() < 1e-9
    t63 = int(np.argmax(z >= 10.0 * (1 - math.exp(-1))))  # first cycle past 63 %
    assert t63 == 2  # time constant ~ 1.2 cycles at 100 Hz: the first-order 10 Hz lag


def test_the_estimator_is_one_cycle_late():
    arm, q, J, R = _arm_pose()
    ft = estimator.FTEstimator(arm, 0.01, damping=0.0, thresholds=(0.0,) * 6)  # lag_cycles=1, the driver's thread
    w0, w1 = np.array([5.0, 0, 0, 0, 0, 0]), np.array([0, 8.0, 0, 0, 0, 1.0])
    out = [ft.step(q, J.T @ (w0 if k < 5 else w1)) for k in range(8)]
    assert np.abs(out[0] - _in_ee(R, w0)).max() < 1e-9  # settled on the first sample
    assert np.abs(out[5] - _in_ee(R, w0)).max() < 1e-9  # the new torques are not in yet
    assert np.abs(out[6] - _in_ee(R, w1)).max() < 1e-9
    # At 200 Hz the thread still computes at 100 Hz: the estimate holds for two cycles.
    slow = estimator.FTEstimator(arm, 0.005, damping=0.0, thresholds=(0.0,) * 6, update_every=2)
    out = [slow.step(q, J.T @ (w0 if k < 5 else w1)) for k in range(9)]
    changed = [k for k in range(1, 9) if np.abs(out[k] - out[k - 1]).max() > 1e-9]
    assert changed == [7]


def test_a_rosbag2_folder_lists_its_files_in_order_with_their_counts_and_holds_the_single_files_messages(tmp_path, noisy):
    sim, settings = noisy
    single = _raw(simulate.write_bag(sim, SESSION, tmp_path / "one.mcap", settings))
    folder = simulate.write_bag(sim, SESSION, tmp_path / "bag", settings, split_s=1.0)
    info = yaml.safe_load((folder / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert info["version"] == 8 and info["storage_identifier"] == "mcap"
    names = [f"bag_{k}.mcap" for k in range(4)]  # 3 s split every 1 s: 0-1, 1-2, 2-3, and the last cycle at 3 s
    assert info["relative_file_paths"] == names and [f["path"] for f in info["files"]] == names
    assert sorted(p.name for p in folder.iterdir()) == sorted(names + ["metadata.yaml"])
    joined = []
    for f in info["files"]:
        rows = _raw(folder / f["path"])
        assert f["message_count"] == len(rows) > 0
        logs = [r[3] for r in rows]
        assert f["starting_time"]["nanoseconds_since_epoch"] == min(logs)
        assert f["duration"]["nanoseconds"] == max(logs) - min(logs)
        joined += rows
    assert info["message_count"] == len(joined) == len(single) == 3 * 301
    counts = {t["topic_metadata"]["name"]: t["message_count"] for t in info["topics_with_message_count"]}
    assert counts == {SESSION.joint_states_topic: 301, SESSION.wrench_topic: 301, SESSION.state_topic: 301}
    assert {t["topic_metadata"]["type"] for t in info["topics_with_message_count"]} == {
        messages.JOINT_STATE, messages.WRENCH_STAMPED, messages.LBR_STATE}
    qos = yaml.safe_load(info["topics_with_message_count"][0]["topic_metadata"]["offered_qos_profiles"])
    assert qos[0]["reliability"] == 1 and qos[0]["durability"] == 2
    assert info["starting_time"]["nanoseconds_since_epoch"] == min(r[3] for r in single)
    assert info["duration"]["nanoseconds"] == max(r[3] for r in single) - min(r[3] for r in single)
    assert joined == single  # same messages, same bytes, same order
    # The simulator's settings in every file; the truth beside the folder.
    from mcap.reader import make_reader

    for name in names:
        with open(folder / name, "rb") as f:
            records = {m.name: m.metadata for m in make_reader(f).iter_metadata()}
        assert json.loads(records["simulation"]["stiffness"]) == 30.0 and json.loads(records["simulation"]["robot"]) == "iiwa7"
    assert simulate.truth_path(folder) == tmp_path / "bag.truth.parquet"
    assert simulate.truth_path(tmp_path / "one.mcap") == tmp_path / "one.truth.parquet"


def test_a_failed_rosbag2_write_leaves_nothing_and_a_foreign_folder_is_not_replaced(tmp_path, noisy):
    sim, settings = noisy
    topics = simulate.topics(SESSION)

    def failing():
        for k, m in enumerate(simulate.bag_messages(sim, SESSION, settings)):
            if k == 500:
                raise RuntimeError("disk full")
            yield m

    with pytest.raises(RuntimeError):
        bag_writer.write_rosbag2(tmp_path / "bag", topics, failing(), split_s=1.0)
    assert list(tmp_path.iterdir()) == []
    foreign = tmp_path / "notes"
    foreign.mkdir()
    (foreign / "keep.txt").write_text("mine")
    with pytest.raises(PipelineError, match="not a rosbag2 folder"):
        simulate.write_bag(sim, SESSION, foreign, settings)
    assert (foreign / "keep.txt").read_text() == "mine"
    # A bag folder is replaced whole.
    first = simulate.write_bag(sim, SESSION, tmp_path / "bag", settings, split_s=1.0)
    simulate.write_bag(sim, SESSION, first, settings)
    assert sorted(p.name for p in first.iterdir()) == ["bag_0.mcap", "metadata.yaml"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bag", "notes"]


def test_a_calibration_movement_swings_the_elbow_on_a_sphere_about_the_given_centre(tmp_path, gh):
    center = (-0.75, 0.05, 0.5)
    cal = simulate.Calibration(center=center, duration=8.0, range_deg=40.0)
    sim, session, settings = simulate.simulate_calibration(SESSION, gh, cal, simulate.Settings())
    r = np.linalg.norm(sim.elbow_in_base - np.array(center), axis=1)
    assert r.max() - r.min() < 1e-9 and 0.2 < r.mean() < 0.4
    assert np.ptp(sim.angles_deg[:, 0]) > 35.0 and np.ptp(sim.angles_deg[:, 1]) > 35.0  # both angles swing
    assert session.shoulder_in_base == center and settings.exercise == "calibration"
    # The flange, from the recorded joints, moves on a sphere of its own about the centre: the bag
    # is all a sphere fit needs.
    p = np.array([session.arm.forward(q)[0] + session.arm.forward(q)[1] @ np.array(session.flange_to_elbow)
                  for q in sim.joints])
    assert np.abs(np.linalg.norm(p - np.array(center), axis=1) - r).max() < 1e-6
    bag = simulate.write_bag(sim, session, tmp_path / "cal.mcap", settings)
    truth = simulate.write_truth(sim, settings, session, bag)
    import pyarrow.parquet as pq

    assert json.loads(pq.read_schema(truth).metadata[b"center_m"]) == list(center)
    from mcap.reader import make_reader

    with open(bag, "rb") as f:
        record = {m.name: m.metadata for m in make_reader(f).iter_metadata()}["simulation"]
    assert json.loads(record["center_m"]) == list(center) and json.loads(record["exercise"]) == "calibration"


@pytest.mark.slow
def test_cli_writes_a_split_rosbag2_folder_of_another_robot_and_fri_branch(tmp_path):
    out = tmp_path / "flex14"
    result = run_cli("simulate", "session", "--exercise", "flexion", "--stiffness", "30", "--duration", "3",
                     "--robot", "iiwa14", "--fri", "2", "--split-s", "1.5", "--out", str(out))
    assert result.returncode == 0, result.stderr
    info = yaml.safe_load((out / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert info["relative_file_paths"] == ["flex14_0.mcap", "flex14_1.mcap", "flex14_2.mcap"]
    assert (tmp_path / "flex14.truth.parquet").is_file()
    rows = _raw(out / "flex14_0.mcap")
    assert {len(r[4]) for r in rows if r[0] == "/lbr/state"} == {316}
    from mcap.reader import make_reader

    with open(out / "flex14_0.mcap", "rb") as f:
        record = {m.name: m.metadata for m in make_reader(f).iter_metadata()}["simulation"]
    assert json.loads(record["robot"]) == "iiwa14" and json.loads(record["rate_hz"]) == 100.0
    bad = run_cli("simulate", "calibration", "--center", "1,2", "--out", str(tmp_path / "c"))
    assert_one_line_error(bad, "--center")


def test_the_robot_channels_are_the_catalogues():
    """The robot's raw channels as the ingest and live mode record them are the catalogue's
    specs, with the LBR's joints where the catalogue leaves the names to the source."""
    from pipeline import catalogue
    from pipeline.robot import channels

    assert list(channels.RAW) == [s.topic for s in catalogue.ROBOT_RAW]
    for spec in catalogue.ROBOT_RAW:
        raw = channels.RAW[spec.topic]
        assert (raw.topic, raw.schema) == (spec.topic, spec.schema)
        assert raw.names == (spec.names or lbr.JOINTS) and len(raw.units) == len(raw.names)
        assert raw.attrs(200.0, "/lbr/state")["description"] == spec.description
    assert channels.RAW[channels.WRENCH].units == ("N", "N", "N", "N m", "N m", "N m")
    assert channels.RAW[channels.JOINT_POSITION].units == ("rad",) * 7
    assert channels.RAW[channels.WRENCH].attrs(None, None) == {
        "frame": "lbr_link_ee", "description": "external wrench on the robot at the flange, flange coordinates"}
    assert channels.WRENCH_NAMES == catalogue.WRENCH.names
