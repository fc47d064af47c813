"""Recordings keep the source's own clock: the file's log times are the session's epoch plus its
session time (a robot recording's: its bag's ROS time, to the nanosecond, read here with the
plain mcap library), while the store's readers give session time back, so the stages compute
what they always did; `info` and `report sessions` say when the session began."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from pipeline.store.channel import Channel
from pipeline.errors import PipelineError
from pipeline.live.channels import Spec
from pipeline.live.journal import Journal, finish
from pipeline.store.provenance import Provenance
from pipeline.recording import Recording, append, create, stage_writer
from pipeline.recording.clock import ROS_TIME, Clock, utc
from pipeline.sources import seth2019

from conftest import refused, run_cli, simulated_session
from pipeline import catalogue

EPOCH = 1_700_000_000_123_456_789  # a ROS time with nanoseconds
PROV = Provenance("ingest.test", "1", {}, "0" * 16, {}, {})


def _log_times(path: Path) -> dict[str, list[tuple[int, int]]]:
    """Every channel's (log time, publish time) as the mcap library reads the file."""
    out: dict[str, list[tuple[int, int]]] = {}
    with open(path, "rb") as f:
        for _, channel, message in make_reader(f).iter_messages(log_time_order=False):
            out.setdefault(channel.topic, []).append((message.log_time, message.publish_time))
    return out


def _channel(topic: str, t_ns: np.ndarray, seed: int = 0) -> Channel:
    values = np.random.default_rng(seed).normal(size=(len(t_ns), 2))
    return Channel(topic, "pipeline.GeneralizedCoordinates", ("a", "b"), ("rad", "m"), t_ns, values,
                   {"sample_rate_hz": "100"})


def _recording(path: Path, epoch: int | None = EPOCH, n: int = 50) -> Recording:
    meta = {"dataset": "test", "trial": "t"}
    if epoch is not None:
        meta.update(epoch_ns=str(epoch), clock=ROS_TIME)
    return create(path, [_channel("/one", np.arange(n) * 10_000_000)], {"recording": meta}, PROV)


def test_the_file_keeps_epoch_plus_session_time_and_the_readers_give_session_time(tmp_path):
    rec = _recording(tmp_path / "r.mcap")
    t = np.arange(50) * 10_000_000
    assert rec.clock == Clock(EPOCH, ROS_TIME) and rec.epoch_ns == EPOCH
    assert _log_times(rec.path)["/one"] == [(EPOCH + int(x), EPOCH + int(x)) for x in t]
    with open(rec.path, "rb") as f:
        stats = make_reader(f).get_summary().statistics
    assert (stats.message_start_time, stats.message_end_time) == (EPOCH, EPOCH + int(t[-1]))
    one = rec.read("/one")
    assert np.array_equal(one.log_time_ns, t) and one.time[0] == 0.0
    info = rec.info("/one")
    assert (info.start_ns, info.end_ns) == (0, int(t[-1]))
    part = rec.read("/one", 100_000_000, 200_000_000)  # a window in session time
    assert np.array_equal(part.log_time_ns, t[10:20])
    # A stage appended later is on the same clock, and the kept chunks as they were.
    derived = append(rec, [_channel("/two", t[::2], seed=1)], Provenance("stage", "1", {}, "1" * 16, {}, {}))
    times = _log_times(derived.path)
    assert times["/two"][0] == (EPOCH, EPOCH) and times["/one"] == _log_times(rec.path)["/one"]
    assert np.array_equal(derived.read("/two").log_time_ns, t[::2]) and derived.epoch_ns == EPOCH
    # A file kept in it is added at the session's start unless told when.
    with stage_writer(derived, "model") as writer:
        writer.attach("note.txt", "text/plain", b"x")
        kept = writer.commit(Provenance("model", "1", {}, "2" * 16, {}, {}))
    assert kept.attachment("note.txt").log_time == EPOCH


def test_a_robot_ingest_takes_its_start_stamp_as_the_epoch_and_says_it_is_ros_time(tmp_path):
    meta = {"recording": {"dataset": "robot", "start_stamp_ns": str(EPOCH)}}
    rec = create(tmp_path / "r.mcap", [_channel("/one", np.arange(3) * 10_000_000)], meta, PROV)
    assert rec.recording_metadata["epoch_ns"] == str(EPOCH) and rec.recording_metadata["clock"] == ROS_TIME
    assert _log_times(rec.path)["/one"][0][0] == EPOCH


def test_a_recording_without_an_epoch_reads_as_before(tmp_path):
    rec = _recording(tmp_path / "old.mcap", epoch=None)
    assert not rec.clock.known and rec.epoch_ns == 0 and "epoch_ns" not in rec.recording_metadata
    assert _log_times(rec.path)["/one"][1] == (10_000_000, 10_000_000)
    old = Recording.open(Path(__file__).parent / "data" / "recording-v1.mcap")  # the JSON-era store's
    assert not old.clock.known
    for topic in old.topics:
        ch = old.read(topic)
        assert ch.log_time_ns[0] == old.info(topic).start_ns


def test_the_epoch_is_held_to_the_metadata_digests_and_to_its_form(tmp_path):
    rec = _recording(tmp_path / "r.mcap")
    data = rec.path.read_bytes()
    at = data.index(str(EPOCH).encode())
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(data[:at] + b"16" + data[at + 2:])  # still a time in ns: only the digest tells
    refused(Recording.open, bad, "metadata record recording differs from its stored digest")
    for text in ("-5", "1e18", "9" * 20):
        with pytest.raises(PipelineError, match="recording.epoch_ns .* is not a time in ns"):
            create(tmp_path / "y.mcap", [], {"recording": {"epoch_ns": text}}, PROV)


def test_times_beyond_what_mcap_keeps_and_metadata_moving_the_epoch_are_refused(tmp_path):
    late = (1 << 63) - 10
    with pytest.raises(PipelineError, match="fall outside the log times an MCAP file keeps"):
        create(tmp_path / "r.mcap", [_channel("/one", np.arange(3) * 10)],
               {"recording": {"epoch_ns": str(late)}}, PROV)
    with pytest.raises(PipelineError, match="fall outside"):
        create(tmp_path / "r.mcap", [_channel("/one", np.arange(3) - 5)],
               {"recording": {"epoch_ns": "0", "clock": "stated epoch"}}, PROV)
    rec = _recording(tmp_path / "ok.mcap")
    records = {k: dict(v) for k, v in rec.metadata.items()}
    records["recording"]["epoch_ns"] = "5"
    with stage_writer(rec, "model") as writer:
        with pytest.raises(PipelineError, match="another epoch than the recording's"):
            writer.commit(Provenance("model", "1", {}, "2" * 16, {}, {}), records)


def test_a_seth2019_trial_keeps_its_emg_export_date(ingested):
    rec = Recording.open(ingested / "ABD01.mcap")
    assert rec.clock.utc() == "2010-01-13T18:28:50.515Z" and rec.clock.name.startswith("dataset date")
    assert rec.read(catalogue.MARKERS.topic).log_time_ns[0] == 0
    assert _log_times(rec.path)[catalogue.MARKERS.topic][0][0] == rec.epoch_ns
    # shrug01.exp has no header: a stated epoch, the session's date; a stamp that is no date is refused.
    stated = seth2019._clock("", Path("shrug01.exp"), 0)
    assert utc(int(stated["epoch_ns"])) == "2010-01-13T00:00:00.000Z" and stated["clock"].startswith("stated epoch")
    with pytest.raises(PipelineError, match=r"x.exp:3: header Source file name and timestamp '31-2-2010"):
        seth2019._clock("31-2-2010\t18:28:50:515", Path("x.exp"), 3)


def test_a_live_journal_is_on_the_streams_clock_and_finishes_on_it(tmp_path):
    from pipeline import catalogue

    joints = Spec.of(catalogue.JOINT_POSITION, {"sample_rate_hz": "100"}, [f"A{i}" for i in range(1, 8)], raw=True)
    path = tmp_path / "live.mcap"
    meta = {"dataset": "robot", "trial": "t", "epoch_ns": "7", "clock": "the replayed recording's"}
    journal = Journal(path, meta, {"source": "test"}, [joints], flush_s=0.5)
    journal.flush()  # before the first sample: nothing is written on an unknown clock
    journal.start(Clock(EPOCH, ROS_TIME))
    for k in range(20):
        journal.write(joints.topic, k * 10_000_000, np.arange(7) * 0.1 + k)
    journal.flush()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(path.read_bytes())  # as a killed writer leaves it
    rec = Recording.open(cut, recover=True)
    assert rec.truncated and rec.clock == Clock(EPOCH, ROS_TIME)
    assert rec.read(joints.topic).log_time_ns[-1] == 190_000_000
    journal.close({"frames": "20"})
    assert _log_times(path)[joints.topic][0] == (EPOCH, EPOCH)
    done = finish(path, "1", {}, "0" * 16)
    assert done.clock == Clock(EPOCH, ROS_TIME) and _log_times(path)[joints.topic][19][0] == EPOCH + 190_000_000
    assert np.array_equal(done.read(joints.topic).log_time_ns, np.arange(20) * 10_000_000)


def _bag_times(bag: Path) -> dict[str, list[tuple[int, int | None]]]:
    """Each topic's (log time, header stamp) as the bag holds them (None: no header)."""
    from mcap_ros2.decoder import DecoderFactory

    out: dict[str, list[tuple[int, int | None]]] = {}
    with open(bag, "rb") as f:
        for _, channel, message, decoded in make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages():
            header = getattr(decoded, "header", None)
            stamp = None if header is None else header.stamp.sec * 1_000_000_000 + header.stamp.nanosec
            out.setdefault(channel.topic, []).append((message.log_time, stamp))
    return out


@pytest.mark.regression  # 8-20 s: make regression, to keep make test under 10 minutes
def test_a_processed_robot_recording_is_on_its_bags_ros_time_to_the_nanosecond(tmp_path):
    from pipeline.live.main import run_live

    bag, rec_path = simulated_session(tmp_path, 3.0)
    result = run_cli("run", "--stage", "strain", "--window-s", "0.5", "--no-view", str(rec_path))
    assert result.returncode == 0, result.stderr
    in_bag, in_rec = _bag_times(bag), _log_times(rec_path)
    joints = [s for _, s in in_bag["/lbr/joint_states"]]
    wrench = [s for _, s in in_bag["/lbr/force_torque_broadcaster/wrench"]]
    assert [t for t, _ in in_rec[catalogue.JOINT_POSITION.topic]] == joints
    assert all(log == pub for log, pub in in_rec[catalogue.JOINT_POSITION.topic])
    assert [t for t, _ in in_rec[catalogue.WRENCH.topic]] == wrench
    # LBRState has no header: its receive time on the ROS clock, less one latency for all.
    late = {log - t for (log, _), (t, _) in zip(in_bag["/lbr/state"], in_rec[catalogue.EXTERNAL_TORQUE.topic])}
    assert len(late) == 1 and 0 <= late.pop() < 10_000_000
    for topic in (catalogue.Q.topic, catalogue.ELBOW_WRENCH.topic, catalogue.ACTIVATION.topic, catalogue.TENDON_STRAIN.topic):  # in windows
        assert [t for t, _ in in_rec[topic]] == joints, topic
    rec = Recording.open(rec_path)
    assert rec.epoch_ns == min(joints + wrench) and rec.read(catalogue.JOINT_POSITION.topic).log_time_ns[0] == 0

    # The same raw channels in a recording without a clock: the stages give the same results.
    plain = tmp_path / "plain" / "abd.mcap"
    meta = {k: v for k, v in rec.recording_metadata.items() if k not in ("epoch_ns", "clock", "start_stamp_ns")}
    raw = [rec.read(t) for t in (catalogue.JOINT_POSITION.topic, catalogue.WRENCH.topic, catalogue.EXTERNAL_TORQUE.topic)]
    create(plain, raw, {"recording": meta}, rec.provenance("ingest.ros2")).close()
    result = run_cli("run", "--stage", "strain", "--window-s", "0.5", "--no-view", str(plain))
    assert result.returncode == 0, result.stderr
    without = Recording.open(plain)
    assert _log_times(plain)[catalogue.ACTIVATION.topic][0][0] == 0
    for info in rec.channels():
        a, b = rec.read(info.topic), without.read(info.topic)
        assert np.array_equal(a.log_time_ns, b.log_time_ns), info.topic
        if info.topic != catalogue.SOLVER.topic:  # (its per-frame timings differ from run to run)
            assert np.array_equal(a.values, b.values, equal_nan=True), info.topic

    # `info` says when, on which clock, and what the session was.
    shown = run_cli("info", str(rec_path))
    assert shown.returncode == 0, shown.stderr
    assert "(robot abd: abduction, K = 30 N/m, iiwa7)" in shown.stdout
    assert f"session start: {utc(rec.epoch_ns)} (ROS time)" in shown.stdout
    start = json.loads(run_cli("info", "--json", str(rec_path)).stdout)["start"]
    assert start == {"utc": utc(rec.epoch_ns), "epoch_ns": rec.epoch_ns, "clock": ROS_TIME}
    assert "session start: unknown" in run_cli("info", str(plain)).stdout
    report = run_cli("report", "sessions", str(rec_path.parent), "--json")
    assert report.returncode == 0, report.stderr
    assert json.loads(report.stdout)[0]["start"] == start

    # Live, replaying the bag: its raw channels on the same clock as the ingest's.
    live = tmp_path / "live.mcap"
    run_live(f"replay:{bag}", record=live, rate=4.0)
    in_live = _log_times(live)
    for topic in (catalogue.JOINT_POSITION.topic, catalogue.WRENCH.topic, catalogue.EXTERNAL_TORQUE.topic):
        assert in_live[topic] == in_rec[topic], topic
    assert [t for t, _ in in_live[catalogue.ACTIVATION.live.topic]] == joints
    assert Recording.open(live).clock == rec.clock
