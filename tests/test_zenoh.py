"""The Zenoh transport of the live mode: rmw_zenoh key expressions, CDR decoding without ROS, and a
loopback run (a bag played on 127.0.0.1, received sample for sample as the bag reader reads it)."""

from __future__ import annotations

import json
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from pipeline.errors import PipelineError
from pipeline.live.ros2_messages import (KINDS, DecodeError, Ros2Decoder, Ros2Encoder, dds_type_name, decoder,
                                         definitions_from_bag)
from pipeline.live.zenoh_io import (PLACEHOLDER_HASH, KeyExpressions, ZenohSource, decode_attachment,
                                    encode_attachment, publisher_key, publisher_keys)
from pipeline.live.zenoh_publish import publish_bag
from pipeline.robot import messages
from pipeline.kernels.lbr import JOINTS
from pipeline.robot.session import Session
from pipeline.robot.simulate import Simulation, write_bag

SESSION = Session()
KIND_OF = {SESSION.joint_states_topic: "joint_states", SESSION.wrench_topic: "wrench", SESSION.state_topic: "state"}
REPO = Path(__file__).resolve().parents[1]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def bag(tmp_path_factory) -> Path:
    """A 2 s, 100 Hz session bag written by the simulator's bag writer (the same messages as
    `pipeline simulate session`: LBRState of branch fri-1), from random numbers instead of a
    simulation: this is about the bytes, not the biomechanics."""
    rng = np.random.default_rng(7)
    n = 201
    t = np.arange(n) / 100.0

    def r(*shape):
        return rng.normal(size=(n, *shape))

    sim = Simulation(time=t, angles_deg=r(3), joints=r(7), wrench_on_robot=r(6), elbow_wrench=r(3),
                     joints_measured=r(7), wrench_measured=r(6) * 5, external_torque=r(7),
                     external_torque_measured=r(7))
    out = tmp_path_factory.mktemp("zenoh") / "session.mcap"
    write_bag(sim, SESSION, out)
    return out


@pytest.fixture(scope="module")
def expected(bag) -> dict[str, list[tuple[int | None, np.ndarray]]]:
    """What mcap_ros2 decodes from the bag, as (stamp, values) in log-time order (the ingest's
    reading, pipeline/sources/ros2.py)."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    out = {k: [] for k in KINDS}
    with open(bag, "rb") as f:
        decoded = list(make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages(log_time_order=True))
    for _schema, channel, _message, m in decoded:
        kind = KIND_OF[channel.topic]
        if kind == "joint_states":
            names = list(m.name)
            stamp = m.header.stamp.sec * 1_000_000_000 + m.header.stamp.nanosec
            out[kind].append((stamp, np.array([m.position[names.index(f"lbr_{j}")] for j in JOINTS])))
        elif kind == "wrench":
            w = m.wrench
            stamp = m.header.stamp.sec * 1_000_000_000 + m.header.stamp.nanosec
            out[kind].append((stamp, np.array([w.force.x, w.force.y, w.force.z, w.torque.x, w.torque.y, w.torque.z])))
        else:
            out[kind].append((None, np.array([*m.measured_joint_position, *m.external_torque])))
    return out


def raw_messages(bag: Path) -> list[tuple[str, bytes]]:
    from mcap.reader import make_reader

    with open(bag, "rb") as f:
        return [(KIND_OF[ch.topic], m.data) for _s, ch, m in make_reader(f).iter_messages(log_time_order=True)]


def assert_same(got, want):
    assert [kind for kind in KINDS if len(got[kind]) != len(want[kind])] == [], \
        {k: (len(got[k]), len(want[k])) for k in KINDS}
    for kind in KINDS:
        for (gs, gv), (ws, wv) in zip(got[kind], want[kind]):
            assert gs == ws
            assert gv.dtype == float and np.array_equal(gv, wv)


# -- key expressions ------------------------------------------------------------------------------


def test_key_expressions_follow_rmw_zenoh():
    keys = KeyExpressions()
    assert keys.joint_states == "*/lbr/joint_states/*/*"
    assert keys.wrench == "*/lbr/force_torque_broadcaster/wrench/*/*"
    assert keys.state == "*/lbr/state/*/*"
    assert KeyExpressions.from_session(Session(joint_states_topic="/r1/js"), domain=3).joint_states == "3/r1/js/*/*"
    assert publisher_key("/lbr/joint_states", "sensor_msgs/msg/JointState") == (
        "0/lbr/joint_states/sensor_msgs::msg::dds_::JointState_/"
        "RIHS01_a13ee3a330e346c9d87b5aa18d24e11690752bd33a0350f11c5882bc9179260e")
    assert publisher_keys(domain=2)["/lbr/state"] == f"2/lbr/state/lbr_fri_idl::msg::dds_::LBRState_/{PLACEHOLDER_HASH}"
    assert dds_type_name("geometry_msgs/msg/WrenchStamped") == "geometry_msgs::msg::dds_::WrenchStamped_"
    with pytest.raises(PipelineError, match="topic"):
        publisher_key("/lbr/*", "sensor_msgs/msg/JointState")
    # the wildcard matches exactly what rmw_zenoh appends, not a sub-topic, not the graph tokens
    import zenoh

    sub = zenoh.KeyExpr(keys.joint_states)
    assert sub.intersects(zenoh.KeyExpr(publisher_keys()["/lbr/joint_states"]))
    assert not sub.intersects(zenoh.KeyExpr("0/lbr/joint_states/extra/sensor_msgs::msg::dds_::JointState_/RIHS01_0"))
    assert not zenoh.KeyExpr("*/**").intersects(zenoh.KeyExpr(
        "@ros2_lv/0/abc/0/11/MP/%/%/node/%lbr%joint_states/sensor_msgs::msg::dds_::JointState_/RIHS01_0/::,10:,:,:,,"))
    seq, t_ns, gid = decode_attachment(encode_attachment(5, 1_700_000_000_000_000_123, bytes(range(16))))
    assert (seq, t_ns, gid) == (5, 1_700_000_000_000_000_123, bytes(range(16)))
    assert decode_attachment(b"short") is None and decode_attachment(None) is None


# -- decoding -------------------------------------------------------------------------------------


def test_decoder_reads_what_the_bag_reader_reads(bag, expected):
    dec = Ros2Decoder()
    got = {k: [] for k in KINDS}
    for kind, payload in raw_messages(bag):
        got[kind].append(dec.decode(kind, payload))
    assert_same(got, expected)
    # the module-level decoder is the same thing
    kind, payload = raw_messages(bag)[0]
    assert np.array_equal(decoder(kind)(payload)[1], got[kind][0][1])
    assert set(definitions_from_bag(bag)) == set(KINDS)


def test_decoder_errors_name_the_topic():
    enc, dec = Ros2Encoder(), Ros2Decoder()
    q = np.arange(7.0)
    # names without the lbr_ prefix, in any order
    stamp, values = dec.decode("joint_states", enc.joint_state(12, q[::-1], names=[f"A{i}" for i in range(7, 0, -1)]))
    assert stamp == 12 and np.array_equal(values, q)
    with pytest.raises(PipelineError, match=r"topic /lbr/joint_states: joint lbr_A7 \(A7\) is missing"):
        dec.decode("joint_states", enc.joint_state(0, q[:6], names=[f"lbr_A{i}" for i in range(1, 7)]))
    with pytest.raises(PipelineError, match="/lbr/force_torque_broadcaster/wrench: in frame 'world'"):
        dec.decode("wrench", enc.wrench(0, np.zeros(6), frame_id="world"))
    assert dec.decode("wrench", enc.wrench(3, np.arange(6.0), frame_id=""))[0] == 3
    for bad in (b"", b"\x00\x01\x00\x00\x05", b"\x00\x01\x00\x00" + b"\xff" * 40, b"\x00\x07\x00\x00" + bytes(60)):
        with pytest.raises(PipelineError, match="topic /lbr/joint_states: "):
            dec.decode("joint_states", bad)
    with pytest.raises(PipelineError, match="unknown message kind"):
        dec.decode("pose", b"")
    # LBRState: both lbr_fri_idl branches, each by its own payload size (lbr_state auto), the
    # fields where each branch has them (fri-2 has no commanded_joint_position)
    for fri, size in (("fri-1", 372), ("fri-2", 316)):
        payload = Ros2Encoder(fri=fri).state(q, q + 10, sample_time=0.01, session_state=4,
                                            measured_torque=(q + 20).tolist())
        assert len(payload) == size and dec.state_branch(payload) == fri
        stamp, values = dec.decode("state", payload)
        assert stamp is None and np.array_equal(values, np.r_[q, q + 10])
        assert list(dec.message("state", payload).measured_torque) == list(q + 20)
    fri2 = Ros2Encoder(fri="fri-2").state(q, q + 10)
    with pytest.raises(DecodeError, match=r"topic /lbr/state: a 316-byte LBRState, but the session's lbr_state fri-1 "
                                          r"gives 372 bytes") as info:
        Ros2Decoder(Session(lbr_state="fri-1")).decode("state", fri2)
    assert info.value.reason == "size"
    # the repository's old 9-field subset (304 bytes) is neither branch: refused, not misread
    old = Ros2Encoder({"state": "float64 sample_time\nint32 time_stamp_sec\nuint32 time_stamp_nano_sec\n"
                                "float64[7] measured_joint_position\nfloat64[7] commanded_joint_position\n"
                                "float64[7] measured_torque\nfloat64[7] commanded_torque\nfloat64[7] external_torque\n"
                                "float64[7] ipo_joint_position\n"}).state(q, q)
    with pytest.raises(DecodeError, match=r"topic /lbr/state: a 3\d\d-byte LBRState, of neither lbr_fri_idl branch "
                                          r"\(fri-1 372, fri-2 316 bytes\)"):
        dec.decode("state", old)
    # another robot_name: its joint prefix and its flange frame
    r2 = Session(robot_name="r2")
    enc2, dec2 = Ros2Encoder(session=r2), Ros2Decoder(r2)
    assert np.array_equal(dec2.decode("joint_states", enc2.joint_state(1, q))[1], q)
    assert dec2.decode("wrench", enc2.wrench(2, np.arange(6.0)))[0] == 2
    with pytest.raises(DecodeError, match=r"topic /r2/joint_states: joint r2_A1 \(A1\) is missing"):
        dec2.decode("joint_states", enc.joint_state(0, q))
    with pytest.raises(DecodeError, match="in frame 'lbr_link_ee', expected r2_link_ee"):
        dec2.decode("wrench", enc.wrench(0, np.zeros(6)))


def test_joint_state_decoding_is_fast():
    enc, dec = Ros2Encoder(), Ros2Decoder()
    payload = enc.encode("joint_states", {"header": {"stamp": {"sec": 1, "nanosec": 2}}, "name": [f"lbr_{j}" for j in JOINTS],
                                          "position": list(range(7)), "effort": list(range(7))})
    fn = dec.decoder("joint_states")
    best = float("inf")
    for _ in range(5):
        t0 = time.perf_counter()
        for _ in range(2000):
            fn(payload)
        best = min(best, (time.perf_counter() - t0) / 2000)
    assert best < 50e-6, f"{best * 1e6:.1f} us per JointState"


# -- over Zenoh -----------------------------------------------------------------------------------


def collect():
    got = {k: [] for k in KINDS}
    arrivals = []

    def on_sample(kind, stamp_ns, values, arrival_ns):
        got[kind].append((stamp_ns, values))
        arrivals.append(arrival_ns)

    return got, arrivals, on_sample


def wait_for(cond, timeout=10.0):
    deadline = time.monotonic() + timeout
    while not cond():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.01)
    return True


@pytest.mark.alone
def test_loopback_delivers_every_sample_as_the_bag_has_it(bag, expected):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    got, arrivals, on_sample = collect()
    n = {k: len(v) for k, v in expected.items()}
    with ZenohSource(listen=[endpoint], record_transit=True).start(on_sample) as src:
        report = {}
        player = threading.Thread(target=lambda: report.update(r=publish_bag(
            bag, rate=4.0, connect=[endpoint], wait_for_subscribers=15.0)), daemon=True)
        player.start()
        player.join(30.0)
        assert not player.is_alive() and "r" in report
        assert wait_for(lambda: src.received == n, 5.0), src.received
        assert (src.errors, src.first_error, src.missed) == (0, None, dict.fromkeys(KINDS, 0))
        assert all(len(src.transit_ns[k]) == n[k] for k in KINDS)
    r = report["r"]
    assert r.messages == {t: n[k] for t, k in KIND_OF.items()}
    assert 0.45 < r.seconds < 3.0  # 2 s of bag at rate 4 (0.5 s), paced
    assert_same(got, expected)
    assert arrivals == sorted(arrivals)


def test_decoding_errors_are_counted_not_raised(bag):
    import zenoh

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    good = dict(raw_messages(bag)[:3])
    enc = Ros2Encoder()
    got, _arrivals, on_sample = collect()
    calls = []

    def flaky(kind, stamp_ns, values, arrival_ns):
        calls.append(kind)
        if kind == "state":
            raise RuntimeError("downstream failed")
        on_sample(kind, stamp_ns, values, arrival_ns)

    keys = publisher_keys()
    with ZenohSource(listen=[endpoint]).start(flaky) as src:
        conf = zenoh.Config()
        conf.insert_json5("mode", '"peer"')
        conf.insert_json5("scouting/multicast/enabled", "false")
        conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
        conf.insert_json5("listen/endpoints", "[]")
        with zenoh.open(conf) as zs:
            js = zs.declare_publisher(keys[SESSION.joint_states_topic], congestion_control=zenoh.CongestionControl.BLOCK)
            ws = zs.declare_publisher(keys[SESSION.wrench_topic], congestion_control=zenoh.CongestionControl.BLOCK)
            st = zs.declare_publisher(keys[SESSION.state_topic], congestion_control=zenoh.CongestionControl.BLOCK)
            other = zs.declare_publisher("0/lbr/joint_states/std_msgs::msg::dds_::String_/RIHS01_0",
                                         congestion_control=zenoh.CongestionControl.BLOCK)
            assert wait_for(lambda: all(p.matching_status.matching for p in (js, ws, st, other)))
            js.put(b"\x00\x01\x00\x00\x05")  # truncated
            # (order holds per key, not across keys: each subscriber has its own thread)
            assert wait_for(lambda: src.errors == 1, 5.0)
            ws.put(enc.wrench(1, np.zeros(6), frame_id="world"))  # wrong frame
            other.put(good["joint_states"])  # right topic, another type
            assert wait_for(lambda: src.errors == 3, 5.0), src.errors
            js.put(good["joint_states"])
            ws.put(good["wrench"])
            st.put(good["state"])
            assert wait_for(lambda: len(calls) == 3, 5.0), (calls, src.errors, src.first_error)
    assert src.errors == 4
    assert src.first_error.startswith("topic /lbr/joint_states: cannot decode 5 bytes as sensor_msgs/msg/JointState")
    assert src.received == dict.fromkeys(KINDS, 1)
    assert [len(got[k]) for k in KINDS] == [1, 1, 0]
    # by topic and reason (the downstream failure is not a decoding error)
    assert src.decode_errors == {(SESSION.joint_states_topic, "malformed"): 1, (SESSION.wrench_topic, "content"): 1,
                                 (SESSION.joint_states_topic, "type"): 1}


def _peer(endpoint: str):
    import zenoh

    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    conf.insert_json5("listen/endpoints", "[]")
    return zenoh.open(conf)


def test_real_size_lbr_states_of_both_branches_decode_and_other_sizes_are_counted():
    """The driver's LBRState as its two lbr_fri_idl branches serialise it (372 and 316 bytes),
    interleaved on one key: every sample decodes, by the branch its size says. A 304-byte one
    (neither) is counted, with its reason, and handed to on_error."""
    import zenoh

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    rng = np.random.default_rng(3)
    encoders = {fri: Ros2Encoder(fri=fri) for fri in messages.LBR_STATE_SIZES}
    sent = []
    for i in range(60):
        fri = ("fri-1", "fri-2")[i % 2]
        q, tau = rng.normal(size=7), rng.normal(size=7)
        sent.append((encoders[fri].state(q, tau, sample_time=0.01, time_stamp_sec=1_700_000_000 + i), np.r_[q, tau]))
    wrong = Ros2Encoder({"state": "float64 sample_time\nfloat64[7] measured_joint_position\n"
                                  "float64[7] external_torque\nfloat64[22] rest\n"}).state(np.ones(7), np.ones(7))
    got, _arrivals, on_sample = collect()
    reported = []
    with ZenohSource(listen=[endpoint]).start(on_sample, lambda *a: reported.append(a)) as src:
        with _peer(endpoint) as zs:
            st = zs.declare_publisher(publisher_keys()[SESSION.state_topic], congestion_control=zenoh.CongestionControl.BLOCK)
            assert wait_for(lambda: st.matching_status.matching)
            for k, (payload, _) in enumerate(sent):
                st.put(payload)
                if k % 20 == 0:
                    st.put(wrong)
            assert wait_for(lambda: src.received["state"] == 60 and src.errors == 3, 5.0), (src.received, src.errors)
    assert [len(p) for p, _ in sent[:2]] == [372, 316] and len(wrong) not in (316, 320, 372, 376)
    assert len(got["state"]) == 60
    for (stamp, values), (_, want) in zip(got["state"], sent):
        assert stamp is None and np.array_equal(values, want)
    assert src.decode_errors == {(SESSION.state_topic, "size"): 3}
    assert [(r[0], r[1]) for r in reported] == [(SESSION.state_topic, "size")] * 3
    assert f"a {len(wrong)}-byte LBRState, of neither lbr_fri_idl branch (fri-1 372, fri-2 316 bytes)" in reported[0][2]


def test_client_without_a_router_is_a_clear_error():
    with pytest.raises(PipelineError, match="zenoh: cannot open a client session"):
        ZenohSource(connect=[f"tcp/127.0.0.1:{free_port()}"], mode="client").start(lambda *a: None)
    with pytest.raises(PipelineError, match="zenoh mode 'router'"):
        ZenohSource(mode="router")


@pytest.mark.alone
def test_publish_command_plays_a_bag_to_a_connecting_source(bag, expected):
    """The command line in another process, listening; the source connects (the live-mode set-up)."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    proc = subprocess.Popen([sys.executable, "-m", "pipeline.live.zenoh_io", "publish", str(bag), "--listen", endpoint,
                             "--rate", "4", "--duration", "1", "--wait", "20"], cwd=REPO,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    got, _arrivals, on_sample = collect()
    want = {"joint_states": 101, "wrench": 100, "state": 100}
    try:
        # a peer that finds nothing listening yet keeps trying in the background
        with ZenohSource(connect=[endpoint]).start(on_sample) as src:
            out, err = proc.communicate(timeout=30)
            assert proc.returncode == 0, err
            assert wait_for(lambda: src.received == want, 5.0), src.received
    finally:
        if proc.poll() is None:
            proc.kill()
    # 1 s of bag (log time) at 100 Hz: 101 joint_states; the wrench and state of the last cycle
    # were received (logged) 20 and 40 us after it, beyond the second
    assert "published 301 messages" in out
    assert_same(got, {k: v[:want[k]] for k, v in expected.items()})
