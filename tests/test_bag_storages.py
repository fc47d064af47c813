"""Every bag a lab records, written by an independent rosbag2 implementation: rosbags' Writer and
its own CDR serializer and type system, from the message texts as the packages ship them (LBRState
of both lbr_fri_idl branches, with the .msg file's comments), in MCAP and sqlite3 storage,
uncompressed and zstd message- and file-compressed, with the conventions of the stack's rolling
branch and of its release humble-v2.1.2. Each must read exactly as the same session in the
project's own MCAP bag: the same raw channels to the bit, so the same figures downstream.

The suite runs a few of these in-process; ``make regression`` runs the whole matrix through the
command line (ingest, ``run --stage all``, ``validate session``, ``live --source replay:``), the
four exercises at K = 10 and 50 N/m, and a humble session over Zenoh at 200 Hz.
"""

from __future__ import annotations

import json
import sqlite3
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from pipeline.robot import messages
from pipeline.sources import ros2

from conftest import EVERY_FRAME_CLI, assert_one_line_error, run_cli
from pipeline import catalogue

# LBRState.msg as lbr_fri_idl ships it (its comments are the package's; they change no byte of the
# CDR, and a reader must parse past them). fri-1 has commanded_joint_position, fri-2 does not.
_LBR_HEADER = """# Message that holds states that are exposed through the
# Fast Robot Interface (FRI).
#  * sample_time [s]
#  * measured_joint_position [rad]
#  * external_torque [Nm]

"""
LBR_STATE_MSG = {branch: _LBR_HEADER + text for branch, text in messages.LBR_STATE_DEFINITIONS.items()}
STACK_OF = {"rolling": "fri-1", "humble-v2.1.2": "fri-2"}  # both branches, one per convention
RAW_TOPICS = (catalogue.JOINT_POSITION.topic, catalogue.WRENCH.topic, catalogue.EXTERNAL_TORQUE.topic)


def typestore(branch: str):
    """rosbags' own store of the three types: the standard ones as rosbags ships them for Jazzy,
    LBRState from the package's text."""
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    store = get_typestore(Stores.ROS2_JAZZY)
    store.register(get_types_from_msg(LBR_STATE_MSG[branch], messages.LBR_STATE))
    return store


def rewrite(own_bag: Path, out: Path, storage: str, compression: str, branch: str, humble_db3: bool = False) -> Path:
    """The messages of ``own_bag`` (the project's MCAP bag), decoded and encoded again by rosbags
    and written by rosbags' Writer in ``storage``/``compression``. ``humble_db3``: then made into
    a bag as Humble's rosbag2 writes sqlite3, which stores no message definitions (schema 3)."""
    from rosbags.rosbag2 import CompressionFormat, CompressionMode, Reader, StoragePlugin, Writer

    store = typestore(branch)
    plugin = StoragePlugin.SQLITE3 if storage == "sqlite3" else StoragePlugin.MCAP
    writer = Writer(out, version=9 if not humble_db3 else 8, storage_plugin=plugin)
    if compression != "none":
        writer.set_compression(CompressionMode[compression.upper()], CompressionFormat.ZSTD)
    with Reader(own_bag) as reader, writer:
        conns = {c.id: writer.add_connection(c.topic, c.msgtype, typestore=store) for c in reader.connections}
        for c, t, raw in reader.messages():
            writer.write(conns[c.id], t, store.serialize_cdr(store.deserialize_cdr(raw, c.msgtype), c.msgtype))
    if humble_db3:
        for db in out.glob("*.db3"):
            with sqlite3.connect(db) as con:
                con.execute("DROP TABLE message_definitions")
                con.execute("UPDATE schema SET schema_version = 3")
    return out


@pytest.fixture(scope="module")
def own(tmp_path_factory):
    """The project's own MCAP bags of one flexion session (K = 50 N/m, 4 s, default noise), one
    per convention: rolling at its 100 Hz, humble-v2.1.2 at its 200 Hz."""
    folder = tmp_path_factory.mktemp("own")
    bags = {}
    for stack in STACK_OF:
        bag = folder / f"own_{stack}.mcap"
        result = run_cli("simulate", "session", "--exercise", "flexion", "--stiffness", "50", "--duration", "4",
                         "--stack", stack, "--fri", STACK_OF[stack][-1], "--out", str(bag))
        assert result.returncode == 0, result.stderr
        bags[stack] = bag
    return bags


def _same_raw(bag: Path, own_bag: Path) -> dict:
    channels, meta, _ = ros2.read_session(bag)
    ref, ref_meta, _ = ros2.read_session(own_bag)
    got, expected = {c.topic: c for c in channels}, {c.topic: c for c in ref}
    assert set(got) == set(expected) == set(RAW_TOPICS)
    for topic in RAW_TOPICS:
        assert np.array_equal(got[topic].log_time_ns, expected[topic].log_time_ns), topic
        assert np.array_equal(got[topic].values, expected[topic].values), topic
    assert meta["recording"]["start_stamp_ns"] == ref_meta["recording"]["start_stamp_ns"]
    return meta["recording"]


@pytest.mark.parametrize("storage, compression, stack", [
    ("sqlite3", "none", "humble-v2.1.2"), ("sqlite3", "file", "rolling"), ("mcap", "message", "humble-v2.1.2")])
def test_an_independent_writers_bag_reads_as_the_projects_own(own, tmp_path, storage, compression, stack):
    bag = rewrite(own[stack], tmp_path / "bag", storage, compression, STACK_OF[stack])
    meta = _same_raw(bag, own[stack])
    conventions = json.loads(meta["stack_conventions"])
    if stack == "rolling":
        assert conventions == {"joint_names": "prefixed", "wrench_frame": "lbr_link_ee", "fri_send_period_ms": 10.0,
                               "stack": "rolling (2024-10 on)"}
    else:
        assert conventions == {"joint_names": "bare", "wrench_frame": "lbr/link_ee", "fri_send_period_ms": 5.0,
                               "stack": "a release tag (humble-v2.1.2 or earlier)"}
    assert meta["storage"] == f"{storage}{'' if compression == 'none' else f', zstd {compression}-compressed'}, 1 file"
    assert meta["lbr_state"] == STACK_OF[stack] and json.loads(meta["warnings"]) == []
    # a single storage file of the folder reads the same (no metadata.yaml needed)
    if compression == "none":
        _same_raw(next(bag.glob(f"*.{'db3' if storage == 'sqlite3' else 'mcap'}")), own[stack])


def test_a_humble_sqlite3_bag_without_definitions_is_decoded_with_the_stacks_own(own, tmp_path):
    bag = rewrite(own["humble-v2.1.2"], tmp_path / "humble", "sqlite3", "none", "fri-2", humble_db3=True)
    with sqlite3.connect(next(bag.glob("*.db3"))) as con:
        assert not con.execute("SELECT name FROM sqlite_master WHERE name = 'message_definitions'").fetchall()
    meta = _same_raw(bag, own["humble-v2.1.2"])
    assert meta["lbr_state"] == "fri-2"  # told by the payload's size
    (warning,) = json.loads(meta["warnings"])
    assert "stores no message definition for /lbr/force_torque_broadcaster/wrench, /lbr/joint_states, /lbr/state" in warning
    result = run_cli("ingest", "ros2", str(bag), "--out", str(tmp_path / "rec"))
    assert result.returncode == 0 and ": the bag stores no message definition for" in result.stderr, result.stderr
    shown = run_cli("info", str(tmp_path / "rec" / "humble.mcap"))
    assert shown.returncode == 0, shown.stderr
    assert "bag: humble (sqlite3, 1 file); stack: a release tag (humble-v2.1.2 or earlier)" in shown.stdout
    assert "session start: 2023-11-14T22:13:20.000Z (ROS time)" in shown.stdout  # the simulator's ROS clock


def test_the_simulators_storages_and_type_hashes(own, tmp_path):
    """`simulate session --storage --compression` writes rosbag2 folders that read as its own
    MCAP bag; the metadata carries the RIHS01 hashes real Jazzy bags carry (JointState's and
    WrenchStamped's as rosidl generates them)."""
    import yaml

    for storage, compression in (("sqlite3", "message"), ("mcap", "file")):
        bag = tmp_path / f"{storage}_{compression}"
        result = run_cli("simulate", "session", "--exercise", "flexion", "--stiffness", "50", "--duration", "4",
                         "--stack", "humble-v2.1.2", "--fri", "2", "--storage", storage, "--compression", compression,
                         "--out", str(bag))
        assert result.returncode == 0, result.stderr
        info = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
        assert (info["storage_identifier"], info["compression_mode"], info["ros_distro"]) == (storage, compression, "humble")
        hashes = {t["topic_metadata"]["type"]: t["topic_metadata"]["type_description_hash"]
                  for t in info["topics_with_message_count"]}
        assert hashes["sensor_msgs/msg/JointState"] == (
            "RIHS01_a13ee3a330e346c9d87b5aa18d24e11690752bd33a0350f11c5882bc9179260e")
        assert hashes["geometry_msgs/msg/WrenchStamped"] == (
            "RIHS01_8dc3deaf06b2ab281f9f9a742a8961c328ca7cec16e3fd6586d3a5c83fa78f77")
        assert hashes["lbr_fri_idl/msg/LBRState"] == typestore("fri-2").hash_rihs01(messages.LBR_STATE)
        _same_raw(bag, own["humble-v2.1.2"])
    # the project's own MCAP bag carries them in its channels' metadata, as rosbag2's mcap plugin does
    from mcap.reader import make_reader

    with open(own["rolling"], "rb") as f:
        channels = make_reader(f).get_summary().channels.values()
    assert {c.metadata["topic_type_hash"] for c in channels} == {
        messages.type_hash(t, "fri-1") for t in (messages.JOINT_STATE, messages.WRENCH_STAMPED, messages.LBR_STATE)}
    assert typestore("fri-1").hash_rihs01(messages.LBR_STATE) == messages.type_hash(messages.LBR_STATE, "fri-1")


def test_a_wrench_in_another_frame_is_a_warning_when_the_forces_come_from_the_torques(own, tmp_path):
    """The wrench topic is not the default force source (the driver's estimate); a frame that is
    not the flange there warns and leaves the wrench out, and the session setting wrench_frame
    names the lab's own frame."""
    from pipeline.robot.session import Session

    bag = tmp_path / "moved.mcap"
    result = run_cli("simulate", "session", "--exercise", "flexion", "--stiffness", "50", "--duration", "4",
                     "--out", str(bag))
    assert result.returncode == 0, result.stderr
    channels, meta, _ = ros2.read_session(bag, Session(wrench_frame="lbr_tool"))
    assert catalogue.WRENCH.topic not in {c.topic for c in channels}
    (warning,) = json.loads(meta["recording"]["warnings"])
    assert warning.startswith("topic /lbr/force_torque_broadcaster/wrench is in frame 'lbr_link_ee', expected lbr_tool")
    assert "not ingested, the forces come from /lbr/state" in warning
    config = tmp_path / "sensor.toml"
    config.write_text('force_torque_sensor = true\nwrench_frame = "lbr_tool"\n')
    result = run_cli("ingest", "ros2", str(bag), "--config", str(config), "--out", str(tmp_path / "rec"))
    assert_one_line_error(result, f"{bag}: topic /lbr/force_torque_broadcaster/wrench is in frame 'lbr_link_ee', "
                                  f"expected lbr_tool (the flange); set wrench_frame in the session config")


def test_bags_where_recordings_belong_and_other_files_where_bags_belong(own, tmp_path):
    folder = rewrite(own["rolling"], tmp_path / "bag", "sqlite3", "none", "fri-1")
    db3 = next(folder.glob("*.db3"))
    for target in (folder, db3, own["rolling"]):
        assert_one_line_error(run_cli("run", "--no-view", str(target)),
                              f"{target}: this is a ROS 2 bag, not a recording: run `pipeline ingest ros2 {target}` first")
    assert_one_line_error(run_cli("view", "--no-spawn", str(db3)), f"{db3}: this is a ROS 2 bag")
    parquet = own["rolling"].with_name("own_rolling.truth.parquet")
    assert_one_line_error(run_cli("ingest", "ros2", str(parquet)),
                          f"{parquet}: a Parquet file, not a ROS 2 bag (a .mcap or .db3 file, or a rosbag2 folder)")
    meta = folder / "metadata.yaml"
    meta.write_text(meta.read_text().replace("storage_identifier: sqlite3", "storage_identifier: rosbag_v2"))
    assert_one_line_error(run_cli("ingest", "ros2", str(folder)),
                          f"{meta}: storage_identifier is 'rosbag_v2'; MCAP and sqlite3 bags are read: convert it to an "
                          f"uncompressed MCAP bag with `ros2 bag convert")


def test_joint_angles_beyond_the_arms_limits_are_refused_naming_the_message(tmp_path):
    from pipeline.robot import simulate
    from pipeline.robot.session import Session
    from pipeline.models.shoulder import Glenohumeral
    from pipeline.models import data, model

    session = Session()
    settings = simulate.Settings(exercise="flexion", stiffness=50.0, duration=3.0)
    sim = simulate.simulate(session, Glenohumeral(data.path(model.MODEL_NO_LOAD)), settings)
    sim.joints_measured[7, 3] = 1e300
    bag = simulate.write_bag(sim, session, tmp_path / "far.mcap", settings)
    assert_one_line_error(run_cli("ingest", "ros2", str(bag), "--out", str(tmp_path / "rec")),
                          f"{bag}: topic /lbr/joint_states: message 7: joint A4 is at 1e+300 rad, beyond the iiwa7's "
                          f"limit of +-120 deg")


# --- the whole matrix, through the command line (make regression) -----------------------------


def _pipeline_figures(bag: Path, truth: Path, out: Path) -> dict:
    result = run_cli("ingest", "ros2", str(bag), "--out", str(out))
    assert result.returncode == 0, result.stderr
    rec = out / f"{ros2.recording_name(bag)}.mcap"
    result = run_cli("run", "--stage", "all", "--no-view", str(rec))
    assert result.returncode == 0, result.stderr
    report = run_cli("validate", "session", str(rec), "--truth", str(truth), "--json")
    assert report.returncode == 0, report.stderr
    return json.loads(report.stdout)


def _same_figures(a: dict, b: dict) -> None:
    for key, value in a.items():
        if isinstance(value, float):
            assert abs(value - b[key]) <= 1e-9, (key, value, b[key])


@pytest.mark.regression
@pytest.mark.parametrize("stack", list(STACK_OF))
def test_every_storage_runs_the_whole_pipeline_and_live_as_the_own_bag(own, tmp_path, stack):
    truth = own[stack].with_name(f"own_{stack}.truth.parquet")
    reference = _pipeline_figures(own[stack], truth, tmp_path / "own")
    assert reference["force_error_N_max"] <= 1.0 and reference["angle_error_deg_max"] <= 0.05, reference
    for storage in ("mcap", "sqlite3"):
        for compression in ("none", "message", "file"):
            name = f"own_{stack}"  # the name the truth is found by
            bag = rewrite(own[stack], tmp_path / storage / compression / name, storage, compression, STACK_OF[stack])
            truth_copy = bag.with_name(f"{name}.truth.parquet")
            truth_copy.write_bytes(truth.read_bytes())
            _same_figures(reference, _pipeline_figures(bag, truth_copy, tmp_path / storage / compression / "rec"))
            result = run_cli("live", "--source", f"replay:{bag}", "--duration", "2", "--viewer", "none",
                             *EVERY_FRAME_CLI, "--json")
            assert result.returncode == 0, result.stderr
            summary = json.loads(result.stdout)
            assert summary["frames"] >= 2 * summary["rate_hz"] and summary["skipped"] == summary["dropped"] == 0, summary


@pytest.mark.regression
@pytest.mark.parametrize("exercise", ["abduction", "adduction", "flexion", "extension"])
def test_each_exercise_from_an_independent_humble_sqlite3_bag_within_a_newton_and_005_deg(tmp_path, exercise):
    for k in ("10", "50"):
        own_bag = tmp_path / f"{exercise}_K{k}.mcap"
        result = run_cli("simulate", "session", "--exercise", exercise, "--stiffness", k, "--stack", "humble-v2.1.2",
                         "--out", str(own_bag))
        assert result.returncode == 0, result.stderr
        bag = rewrite(own_bag, tmp_path / "db3" / f"{exercise}_K{k}", "sqlite3", "none", "fri-1")
        bag.with_name(f"{exercise}_K{k}.truth.parquet").write_bytes(
            own_bag.with_name(f"{exercise}_K{k}.truth.parquet").read_bytes())
        report = _pipeline_figures(bag, bag.parent, tmp_path / "rec")
        assert report["force_error_N_max"] <= 1.0 and report["angle_error_deg_max"] <= 0.05, (exercise, k, report)


@pytest.mark.regression
def test_a_humble_session_over_zenoh_at_200_hz(own, tmp_path):
    """The released stack's conventions (A1.., lbr/link_ee) at its 200 Hz, played over Zenoh
    from an independent sqlite3 bag into `pipeline live`'s Zenoh source."""
    import os
    import signal
    import socket

    from pipeline.live.engine import LiveParams
    from pipeline.live.main import run_live
    from pipeline.live.zenoh_publish import publish_bag

    bag = rewrite(own["humble-v2.1.2"], tmp_path / "humble", "sqlite3", "message", "fri-2")
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        endpoint = f"tcp/127.0.0.1:{s.getsockname()[1]}"
    player = threading.Thread(target=lambda: publish_bag(bag, rate=1.0, connect=[endpoint], wait_for_subscribers=120.0),
                              daemon=True)
    player.start()
    stopper = threading.Thread(target=lambda: (player.join(240), time.sleep(1.0), os.kill(os.getpid(), signal.SIGINT)),
                               daemon=True)
    stopper.start()
    summary = run_live(f"zenoh:listen={endpoint}", record=tmp_path / "live.mcap",
                       live=LiveParams(max_lag_ms=1e9, queue_frames=100_000))
    assert summary.rate_hz == 200 and summary.frames == 801 and summary.skipped == 0, summary.as_dict()
