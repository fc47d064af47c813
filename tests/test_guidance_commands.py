"""What live mode tells the robot: each message received over Zenoh on its rmw_zenoh key and
decoded by an independent decoder (rosbags) from the lbr_fri_idl definitions of both branches and
from the shipped StrainGuidance.msg; the force bounded, in the flange frame, zero on a stale
estimate, a NaN, a stalled stream and every exit; every command sent recorded."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from pipeline import catalogue
from pipeline.live.commands import CAUSES, Commander, topics
from pipeline.live.zenoh_io import decode_attachment, open_session, subscription_key
from pipeline.robot import messages
from pipeline.robot.session import Session
from pipeline.safety import Safety

from conftest import run_cli, simulated_session

REPO = Path(__file__).resolve().parents[1]

SESSION = Session()
FRI_IDL_WRENCH_COMMAND = {  # lbr_fri_idl's msg/LBRWrenchCommand.msg, as on its two branches
    "fri-1": "float64[7] joint_position\nfloat64[6] wrench\n",
    "fri-2": "float64[7] joint_position\nfloat64[6] wrench\n",
}
JOINTS = np.radians([10.0, 35.0, -5.0, -60.0, 8.0, 40.0, 3.0])


def _port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _store(branch: str):
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    store = get_typestore(Stores.ROS2_JAZZY)  # std_msgs, geometry_msgs: rosbags' own
    types = get_types_from_msg(FRI_IDL_WRENCH_COMMAND[branch], messages.LBR_WRENCH_COMMAND)
    types.update(get_types_from_msg((REPO / "schemas/ros2/shoulder_strain_msgs/msg/StrainGuidance.msg").read_text(),
                                    messages.STRAIN_GUIDANCE))
    store.register(types)
    return store


class Listener:
    """A Zenoh peer listening on 127.0.0.1: the robot's side, keeping what arrives on the two topics."""

    def __init__(self, session: Session = SESSION):
        self.endpoint = f"tcp/127.0.0.1:{_port()}"
        self.z = open_session("peer", (), (self.endpoint,))
        self.got: dict[str, list] = {"advise": [], "wrench": []}
        self.keys: dict[str, set] = {"advise": set(), "wrench": set()}
        self.lock = threading.Lock()
        self.subs = [self.z.declare_subscriber(subscription_key(t), self._keep(name))
                     for name, t in topics(session).items()]

    def _keep(self, name):
        def on(sample):
            with self.lock:
                self.got[name].append((time.monotonic_ns(), sample.payload.to_bytes(),
                                       decode_attachment(sample.attachment.to_bytes())))
                self.keys[name].add(str(sample.key_expr))
        return on

    def wait(self, name: str, n: int, timeout: float = 10.0) -> list:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            with self.lock:
                if len(self.got[name]) >= n:
                    return list(self.got[name])
            time.sleep(0.005)
        with self.lock:
            return list(self.got[name])

    def close(self):
        for s in self.subs:
            s.undeclare()
        self.z.close()


@pytest.fixture
def listener():
    robot = Listener()
    yield robot
    robot.close()


def _values(force) -> dict:
    n = len(catalogue.RC_ELEMENTS)
    return {catalogue.GUIDANCE_FORCE.topic: np.asarray(force, dtype=float),
            catalogue.TENDON_STRAIN.topic: np.linspace(0.5, 1.2, n),
            catalogue.GUIDANCE_MARGIN.topic: np.full(n, 0.3), catalogue.GUIDANCE_ZONE.topic: np.array([0, 1] * 4, float),
            catalogue.GUIDANCE_TIME_TO_THRESHOLD.topic: np.array([np.nan, 0.4] * 4),
            catalogue.GUIDANCE_WAY_BACK.topic: np.array([40.0, 70.0, 5.0, 0.6, -0.8, 0.7])}


def _commander(listener, mode="wrench", period_s=0.005, **profile) -> Commander:
    c = Commander(mode, SESSION, Safety(**profile), period_s, connect=[listener.endpoint])
    c.start()
    time.sleep(0.5)  # the peers meet before the first put
    return c


@pytest.mark.parametrize("branch", ["fri-1", "fri-2"])
def test_a_frames_force_goes_out_bounded_in_the_flange_frame_and_decodes_with_the_stacks_definitions(listener, branch):
    c = _commander(listener, max_force_n=6.0)
    try:
        c.frame(123_456_789_000, time.monotonic_ns(), JOINTS, _values([0.0, 9.0, 0.0]))  # 9 N asked, 6 allowed
        wrench = listener.wait("wrench", 1)
        advise = listener.wait("advise", 1)
    finally:
        c.close()
    store = _store(branch)
    command = store.deserialize_cdr(wrench[0][1], messages.LBR_WRENCH_COMMAND)
    _, R_flange = SESSION.arm.forward(JOINTS)
    expected_base = SESSION.R_base_shoulder @ np.array([0.0, 6.0, 0.0])
    assert np.allclose(command.joint_position, JOINTS)
    assert np.allclose(command.wrench[:3], R_flange.T @ expected_base) and np.allclose(command.wrench[3:], 0)
    assert abs(np.linalg.norm(command.wrench[:3]) - 6.0) < 1e-9
    assert wrench[0][2][0] == 1  # the rmw_zenoh attachment's sequence, from 1
    key = next(iter(listener.keys["wrench"]))
    assert key == f"0/lbr/command/wrench/lbr_fri_idl::msg::dds_::LBRWrenchCommand_/{messages.type_hash(messages.LBR_WRENCH_COMMAND)}"
    guidance = store.deserialize_cdr(advise[0][1], messages.STRAIN_GUIDANCE)
    assert guidance.header.stamp.sec == 123 and guidance.header.stamp.nanosec == 456_789_000
    assert guidance.header.frame_id == "lbr_link_0" and list(guidance.elements) == list(catalogue.RC_ELEMENTS)
    assert list(guidance.zone) == [0, 1] * 4 and np.isnan(guidance.time_to_threshold_s[0])
    assert np.allclose([guidance.restoring_force.x, guidance.restoring_force.y, guidance.restoring_force.z], expected_base)
    assert guidance.force_commanded and guidance.way_back_distance_deg == 5.0
    assert list(guidance.threshold_pct) == [5.0] * 8


def test_no_force_from_a_stale_estimate_or_a_nan_and_advise_sends_no_command(listener):
    c = _commander(listener, max_estimate_age_ms=20.0)
    try:
        c.frame(1, time.monotonic_ns() - 30_000_000, JOINTS, _values([3.0, 0.0, 0.0]))  # 30 ms old
        c.frame(2, time.monotonic_ns(), JOINTS, _values([np.nan, 1.0, 0.0]))
        got = listener.wait("wrench", 2)
        sent = c.take_sent()
    finally:
        c.close()
    store = _store("fri-1")
    assert [np.abs(store.deserialize_cdr(p, messages.LBR_WRENCH_COMMAND).wrench).max() for _, p, _ in got[:2]] == [0, 0]
    assert [CAUSES[int(row[-1])] for _, row in sent] == ["stale", "frame"]
    assert sent[0][1][9] > 20.0  # the estimate's age, ms, as recorded
    advise = _commander(listener, mode="advise")
    try:
        advise.frame(3, time.monotonic_ns(), JOINTS, _values([3.0, 0.0, 0.0]))
        time.sleep(0.3)
    finally:
        advise.close()
    assert len(listener.got["wrench"]) == len(got) + 1  # the first commander's exit zero, none from advise
    assert not store.deserialize_cdr(listener.got["advise"][-1][1], messages.STRAIN_GUIDANCE).force_commanded


def test_the_watchdog_zeroes_a_stalled_stream_within_a_cycle_and_every_exit_sends_zero(listener):
    period = 0.01
    c = _commander(listener, period_s=period)
    try:
        last = time.monotonic_ns()
        c.frame(1, last, JOINTS, _values([0.0, 4.0, 0.0]))
        got = listener.wait("wrench", 3, timeout=2.0)  # the frame's, then the watchdog's
        stalled = len(got)
    finally:
        c.close()
    store = _store("fri-1")
    forces = [np.linalg.norm(store.deserialize_cdr(p, messages.LBR_WRENCH_COMMAND).wrench[:3]) for _, p, _ in got]
    assert abs(forces[0] - 4.0) < 1e-9 and all(f == 0 for f in forces[1:])
    # The first zero within one cycle after the missed frame was due (arrival here, not send).
    assert (got[1][0] - last) / 1e9 < 2 * period + 0.005
    # Once a period while it lasts, not faster.
    gaps = np.diff([t for t, _, _ in got[1:]]) / 1e9
    assert stalled >= 3 and gaps.min() > 0.5 * period
    final = listener.wait("wrench", stalled + 1, timeout=2.0)[-1]
    assert np.abs(store.deserialize_cdr(final[1], messages.LBR_WRENCH_COMMAND).wrench).max() == 0
    causes = [CAUSES[int(row[-1])] for _, row in c.take_sent()]
    assert causes[0] == "frame" and causes[-1] == "exit" and set(causes[1:-1]) == {"stalled"}


@pytest.fixture(scope="module")
def replay(tmp_path_factory):
    return simulated_session(tmp_path_factory.mktemp("commands"), 3.0)[0]


@pytest.mark.slow
def test_live_sends_each_frames_command_records_every_one_and_ends_on_zero(replay, tmp_path, listener):
    from pipeline.cli.live import live_settings
    from pipeline.live.engine import LiveParams
    from pipeline.live.main import run_live
    from pipeline.recording import Recording

    out = tmp_path / "live.mcap"
    _, stages = live_settings(["safety.threshold_pct=0.6", "safety.max_force_n=5"], ("guidance",))
    summary = run_live(f"replay:{replay}", record=out, live=LiveParams(max_lag_ms=1e9, queue_frames=100_000),
                       stage_params=stages, guide="wrench", publish=f"zenoh:connect={listener.endpoint}")
    got = listener.wait("wrench", summary.frames + 1, timeout=5.0)
    rec = Recording.open(out)
    recorded = rec.read(catalogue.GUIDANCE_COMMAND.topic)
    assert json.loads(recorded.attrs["causes"]) == list(CAUSES) and recorded.attrs["topic"] == "/lbr/command/wrench"
    # Every command sent is recorded; the peers met after the first few were sent.
    assert len(recorded) >= summary.frames + 1 and len(got) >= summary.frames - 50
    causes = [CAUSES[int(c)] for c in recorded.values[:, -1]]
    # A frame's command, stale when the frame waited (the stream's first frames queue while the
    # loop warms up; a loaded machine holds more back): never a force from those.
    assert causes[-1] == "exit" and causes.count("frame") + causes.count("stale") == summary.frames
    stale = np.array([c == "stale" for c in causes])
    assert (recorded.values[stale, :6] == 0).all() and (recorded.values[stale, 9] > 50.0).all()
    store = _store("fri-2")
    received = np.array([store.deserialize_cdr(p, messages.LBR_WRENCH_COMMAND).wrench for _, p, _ in got])
    assert np.allclose(received, recorded.values[-len(received):, :6])  # as sent, in order
    norms = np.linalg.norm(recorded.values[:, :3], axis=1)
    assert norms.max() <= 5.0 + 1e-9 and norms.max() > 1.0  # the thresholds put the abduction over
    assert norms[-1] == 0
    live_force = rec.read(catalogue.GUIDANCE_FORCE.live.topic).values
    assert np.allclose(np.linalg.norm(live_force, axis=1)[-10:], norms[-11:-1], atol=1e-9)


@pytest.mark.slow
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_a_signal_ends_live_with_a_zero_command_and_a_finished_recording(replay, tmp_path, listener, sig):
    out = tmp_path / "live.mcap"
    proc = subprocess.Popen([sys.executable, "-m", "pipeline", "live", "--source", f"replay:{replay}", "--rate", "0.2",
                             "--guide", "wrench", "--publish", f"zenoh:connect={listener.endpoint}", "--record",
                             str(out), "--set", "safety.threshold_pct=0.6"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        listener.wait("wrench", 20, timeout=240.0)
        proc.send_signal(sig)
        _, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, err
    store = _store("fri-1")
    last = store.deserialize_cdr(listener.got["wrench"][-1][1], messages.LBR_WRENCH_COMMAND)
    assert np.abs(last.wrench).max() == 0
    from pipeline.recording import Recording

    causes = Recording.open(out).read(catalogue.GUIDANCE_COMMAND.topic).values[:, -1]
    assert CAUSES[int(causes[-1])] == "exit"


LOST_S = (1.5, 1.65)  # bag time: every sample of these 150 ms is lost (3 x the session's max_gap_s)


def _lossy_robot(bag: Path, endpoint: str, done: threading.Event, commands: list) -> dict:
    """The robot's side: the bag's three topics put on Zenoh at its pace, but with joint samples
    lost (every 17th), duplicated (every 23rd, the same payload and sequence twice) and swapped
    with the next one (every 31st), and all of LOST_S lost; the wrench commands that arrive kept
    in ``commands``."""
    from pipeline.live.zenoh_io import encode_attachment, publisher_keys
    from pipeline.live.zenoh_publish import _matched
    from pipeline.sources import bag_storage

    keys = publisher_keys()
    stored = bag_storage.Bag(bag)
    z = open_session("peer", (endpoint,), ())
    counts = {"lost": 0, "duplicated": 0, "swapped": 0}
    sub = z.declare_subscriber(subscription_key(topics(SESSION)["wrench"]),
                               lambda sample: commands.append(sample.payload.to_bytes()))
    try:
        pubs = {t: z.declare_publisher(k) for t, k in keys.items() if t in stored.topics}
        deadline = time.monotonic() + 60
        while not all(_matched(p) for p in pubs.values()) and time.monotonic() < deadline:
            time.sleep(0.01)
        seq = dict.fromkeys(pubs, 0)
        joint = next(t for t in pubs if t.endswith("joint_states"))
        held, i, first, t0 = None, 0, None, time.monotonic()
        for m in stored.messages(list(pubs)):
            first = m.log_time if first is None else first
            bag_t = (m.log_time - first) / 1e9
            time.sleep(max(0.0, t0 + bag_t - time.monotonic()))
            if LOST_S[0] <= bag_t < LOST_S[1]:
                continue
            seq[m.topic] += 1
            put = (m.data, encode_attachment(seq[m.topic], time.time_ns(), b"\x01" * 16))
            if m.topic != joint:
                pubs[m.topic].put(put[0], attachment=put[1])
                continue
            i += 1
            if i % 17 == 5:
                counts["lost"] += 1
                continue
            if i % 31 == 11:
                held = put  # goes out after the next one
                counts["swapped"] += 1
                continue
            pubs[joint].put(put[0], attachment=put[1])
            if i % 23 == 7:
                pubs[joint].put(put[0], attachment=put[1])
                counts["duplicated"] += 1
            if held is not None:
                pubs[joint].put(held[0], attachment=held[1])
                held = None
        time.sleep(0.5)
        done.set()  # the session ends (SIGINT): its exit zero follows
        time.sleep(1.5)
    finally:
        done.set()
        sub.undeclare()
        z.close()
        stored.close()
    return counts


@pytest.mark.alone
@pytest.mark.slow
def test_lost_duplicated_and_reordered_samples_and_a_lost_stretch(replay, tmp_path):
    """Over Zenoh, a stream that loses, repeats and swaps joint samples and then loses 150 ms of
    everything: live goes on without a crash, the repeated and late samples are refused (no
    frame, no command of theirs), no force goes out from an estimate older than the profile's
    limit, the watchdog sends zero within a cycle of the stretch's first missed frame, and the
    guidance resumes after it."""
    import os

    from pipeline.cli.live import live_settings
    from pipeline.live.engine import LiveParams
    from pipeline.live.main import run_live
    from pipeline.recording import Recording

    endpoint = f"tcp/127.0.0.1:{_port()}"
    out, streamed, counts, received = tmp_path / "live.mcap", threading.Event(), {}, []
    robot = threading.Thread(target=lambda: counts.update(_lossy_robot(replay, endpoint, streamed, received)), daemon=True)
    robot.start()
    # The stream's end (the robot's last put and half a second) ends the session, as Ctrl-C would.
    threading.Thread(target=lambda: (streamed.wait(120), os.kill(os.getpid(), signal.SIGINT)), daemon=True).start()
    _, stages = live_settings(["safety.threshold_pct=0.6", "safety.max_force_n=5"], ("guidance",))
    summary = run_live(f"zenoh:listen={endpoint}", record=out, live=LiveParams(max_lag_ms=1e9, queue_frames=100_000),
                       stage_params=stages, guide="wrench")
    robot.join(10)
    assert counts["lost"] > 5 and counts["duplicated"] > 5 and counts["swapped"] > 5, counts
    # 3 s at 100 Hz, less the lost: each duplicate and each swapped-late sample refused.
    assert summary.out_of_order >= counts["duplicated"] + counts["swapped"], summary.as_dict()
    assert summary.frames <= 301 - counts["lost"] - 15 and summary.frames > 200, summary.as_dict()
    rec = Recording.open(out)
    commands = rec.read(catalogue.GUIDANCE_COMMAND.topic)
    causes = [CAUSES[int(c)] for c in commands.values[:, -1]]
    assert causes.count("frame") + causes.count("stale") == summary.frames and causes[-1] == "exit"
    force = np.linalg.norm(commands.values[:, :3], axis=1)
    age = commands.values[:, 9]
    assert force.max() > 1.0 and (age[force > 0] <= Safety().max_estimate_age_ms).all()
    # The lost stretch: the last frame's command before it, then zero within a cycle of the next
    # frame's due time, once a period while it lasts; frames' commands again after it.
    t = commands.log_time_ns / 1e9
    frames = np.array([c == "frame" for c in causes])
    gaps = np.diff(t[frames])
    k = int(np.argmax(gaps))
    assert 0.14 < gaps[k] < 0.3, gaps[k]
    before, after = t[frames][k], t[frames][k + 1]
    stalled = t[(t > before) & (t < after)]
    assert len(stalled) >= 5 and all(causes[i] == "stalled" for i in np.nonzero((t > before) & (t < after))[0])
    assert stalled[0] - before < 2 * 0.01 + 0.005 and (force[(t > before) & (t < after)] == 0).all()
    assert frames[t > after].sum() > 50  # the guidance went on after the gap
    # The stage over live's own inputs gives live's guidance again, restarting where live did.
    result = run_cli("validate", "replay", str(out), "--json")
    assert result.returncode == 0, result.stdout + result.stderr
    assert json.loads(result.stdout)["restarts"] == 1
    # The robot got them on the source's own session, the last one zero.
    store = _store("fri-1")
    assert len(received) >= summary.frames - 20
    assert np.abs(store.deserialize_cdr(received[-1], messages.LBR_WRENCH_COMMAND).wrench).max() == 0


ROUTER = """
import json, sys, time
import zenoh
conf = zenoh.Config()
conf.insert_json5("mode", '"router"')
conf.insert_json5("scouting/multicast/enabled", "false")
conf.insert_json5("listen/endpoints", json.dumps([sys.argv[1]]))
session = zenoh.open(conf)
print("up", flush=True)
time.sleep(3600)
"""


def _router(endpoint: str) -> subprocess.Popen:
    """A Zenoh router (zenohd's role, zenoh-python's own) listening on ``endpoint``."""
    proc = subprocess.Popen([sys.executable, "-c", ROUTER, endpoint], stdout=subprocess.PIPE, text=True)
    assert proc.stdout is not None and proc.stdout.readline().strip() == "up"
    return proc


@pytest.mark.alone
@pytest.mark.slow
def test_a_zenoh_router_restarted_mid_session_zeroes_the_force_and_live_resumes(replay, tmp_path):
    """Robot and live mode both clients of one router, which is killed in the middle of a session
    and started again 0.5 s later: the watchdog's zeros while it is down (recorded, a cycle after
    the first missed frame), no crash, the clients reconnect by themselves, frames and commands
    resume, and the robot's last command is the exit's zero."""
    import os

    from pipeline.cli.live import live_settings
    from pipeline.live.engine import LiveParams
    from pipeline.live.main import run_live
    from pipeline.live.zenoh_publish import publish_bag
    from pipeline.recording import Recording

    endpoint = f"tcp/127.0.0.1:{_port()}"
    routers = [_router(endpoint)]
    robot = open_session("client", (endpoint,), ())
    received: list = []
    commands = robot.declare_subscriber(subscription_key(topics(SESSION)["wrench"]),
                                        lambda s: received.append((time.monotonic(), s.payload.to_bytes())))
    outage: dict = {}

    def restart_router() -> None:
        end = time.monotonic() + 120
        while len(received) < 60 and time.monotonic() < end:  # the session under way, commands flowing
            time.sleep(0.005)
        outage["down"] = time.monotonic()
        routers[0].kill()
        routers[0].wait()
        time.sleep(0.5)
        routers.append(_router(endpoint))
        outage["up"] = time.monotonic()

    def play() -> None:
        try:
            publish_bag(replay, mode="client", connect=[endpoint], wait_for_subscribers=120.0)
        finally:
            time.sleep(1.0)
            os.kill(os.getpid(), signal.SIGINT)

    threading.Thread(target=restart_router, daemon=True).start()
    player = threading.Thread(target=play, daemon=True)
    player.start()
    out = tmp_path / "live.mcap"
    _, stages = live_settings(["safety.threshold_pct=0.6", "safety.max_force_n=5"], ("guidance",))
    try:
        summary = run_live(f"zenoh:mode=client;connect={endpoint}", record=out,
                           live=LiveParams(max_lag_ms=1e9, queue_frames=100_000), stage_params=stages, guide="wrench")
        player.join(10)
        time.sleep(0.3)
    finally:
        commands.undeclare()
        robot.close()
        for r in routers:
            r.kill()
    assert "up" in outage and summary.frames > 150, (outage, summary.as_dict())
    rec = Recording.open(out)
    sent = rec.read(catalogue.GUIDANCE_COMMAND.topic)
    causes = [CAUSES[int(c)] for c in sent.values[:, -1]]
    force = np.linalg.norm(sent.values[:, :3], axis=1)
    assert (sent.values[force > 0, 9] <= Safety().max_estimate_age_ms).all()
    t = sent.log_time_ns / 1e9
    frames = np.array([c == "frame" for c in causes])
    gaps = np.diff(t[frames])
    k = int(np.argmax(gaps))
    assert 0.45 < gaps[k] < 2.0, gaps[k]  # the outage, as the frames saw it
    between = (t > t[frames][k]) & (t < t[frames][k + 1])
    assert between.sum() >= 10 and {causes[i] for i in np.nonzero(between)[0]} == {"stalled"}
    assert (force[between] == 0).all() and t[between][0] - t[frames][k] < 2 * 0.01 + 0.005
    assert frames[t > t[frames][k + 1]].sum() > 50  # the frames resumed, each with its command
    store = _store("fri-2")
    assert any(at > outage["up"] for at, _ in received)  # commands reach the robot again
    assert np.abs(store.deserialize_cdr(received[-1][1], messages.LBR_WRENCH_COMMAND).wrench).max() == 0


@pytest.mark.slow
def test_an_error_in_the_frame_loop_ends_live_on_a_zero_command(replay, tmp_path, listener, monkeypatch):
    """A step that raises in the middle of a session (here the strain's, after 100 frames): live
    ends with the error, and the last command the robot got, and the last recorded, is zero."""
    from pipeline.cli.live import live_settings
    from pipeline.live.engine import LiveParams
    from pipeline.live.main import run_live
    from pipeline.recording import Recording
    from stages import strain

    calls = {"n": 0}
    real = strain.LiveStrain.__call__

    def failing(self, frame):
        calls["n"] += 1
        if calls["n"] == 100:
            raise RuntimeError("a step failed")
        return real(self, frame)

    monkeypatch.setattr(strain.LiveStrain, "__call__", failing)
    out = tmp_path / "live.mcap"
    _, stages = live_settings(["safety.threshold_pct=0.6"], ("guidance",))
    with pytest.raises(Exception, match="a step failed"):
        run_live(f"replay:{replay}", record=out, live=LiveParams(max_lag_ms=1e9, queue_frames=100_000),
                 stage_params=stages, guide="wrench", publish=f"zenoh:connect={listener.endpoint}")
    got = listener.wait("wrench", 60, timeout=5.0)
    time.sleep(0.3)
    last = _store("fri-1").deserialize_cdr(listener.got["wrench"][-1][1], messages.LBR_WRENCH_COMMAND)
    assert len(got) >= 50 and np.abs(last.wrench).max() == 0
    sent = Recording.open(out).read(catalogue.GUIDANCE_COMMAND.topic)
    assert CAUSES[int(sent.values[-1, -1])] == "exit" and np.abs(sent.values[-1, :6]).max() == 0
