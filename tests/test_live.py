"""Live mode: a replayed simulated session through `pipeline live`, against an offline run of the
same causal settings; the live MCAP surviving SIGKILL; overload, stalls and the bench interface."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from pipeline import bench, resources, runner
from pipeline.channel import Channel
from pipeline.live.engine import PHASES, LiveEngine, LiveParams, StageParams
from pipeline.live.runner import run_live
from pipeline.live.sources import ReplaySource
from pipeline.recording import Provenance, Recording, create, own_attrs
from stages import registry

from conftest import assert_one_line_error, run_cli

CAUSAL = ["kinematics.method=causal", "strain.method=tables"]
# Every frame solved, however busy the machine: no skipping, a queue that holds the session.
EVERY_FRAME = LiveParams(max_lag_ms=1e9, queue_frames=100_000)


@pytest.fixture(scope="module")
def session_recording(tmp_path_factory):
    """A 4 s simulated abduction session at 200 Hz, ingested (raw robot channels only)."""
    folder = tmp_path_factory.mktemp("live-session")
    bag = folder / "abd.mcap"
    result = run_cli("simulate", "session", "--exercise", "abduction", "--stiffness", "30", "--duration", "4",
                     "--out", str(bag))
    assert result.returncode == 0, result.stderr
    result = run_cli("ingest", "ros2", str(bag), "--out", str(folder / "rec"))
    assert result.returncode == 0, result.stderr
    return bag, folder / "rec" / "abd.mcap"


def _offline_causal(path):
    runner.run(path, runner.apply_overrides(registry(), CAUSAL))
    return Recording.open(path)


def test_replay_gives_what_the_offline_stages_give_with_the_same_causal_settings(session_recording, tmp_path):
    bag, ingested = session_recording
    out = tmp_path / "live.mcap"
    # No skipping (the comparison needs every frame solved), faster than real time.
    summary = run_live(f"replay:{bag}", record=out, rate=4.0, live=EVERY_FRAME)
    assert summary.frames == 801 and summary.skipped == 0 and summary.dropped == 0
    rec = Recording.open(out)
    assert rec.provenance("live") is not None and rec.provenance("ingest.live") is not None
    assert rec.info("/robot/joint_position").raw and not rec.info("/live/rmr/activation").raw
    # The raw channels are described as the ingest of the same bag describes them (rates,
    # source topics, frames), and hold the same samples.
    ingest = Recording.open(ingested)
    for topic in ("/robot/joint_position", "/robot/wrench", "/robot/external_torque"):
        live_raw, ingest_raw = rec.read(topic), ingest.read(topic)
        own = own_attrs(live_raw.attrs)
        assert own == own_attrs(ingest_raw.attrs), topic
        assert "source_topic" in own and "sample_rate_hz" in own and live_raw.attrs["stage"] == "ingest.live"
        assert np.array_equal(live_raw.values, ingest_raw.values)
    rec = _offline_causal(out)
    live_a, off_a = rec.read("/live/rmr/activation"), rec.read("/rmr/activation")
    assert np.array_equal(live_a.log_time_ns, off_a.log_time_ns)
    assert np.isfinite(live_a.values).all() and np.isfinite(off_a.values).all()
    # The kinematics agree to rounding (1e-13); the SOCP then to its tolerance, which near a
    # degenerate optimum can move an activation by ~1e-4 (measured: median 1.5e-9, max 1.5e-4).
    diff = np.abs(live_a.values - off_a.values)
    assert np.median(diff) < 1e-7 and diff.max() < 1e-3
    live_s, off_s = rec.read("/live/strain/tendon_strain"), rec.read("/strain/tendon_strain")
    diff = np.abs(live_s.values - off_s.values)
    assert np.median(diff) < 1e-6 and diff.max() < 1e-3
    assert live_s.values.max() > 0.5  # strains that could differ
    live_q, off_q = rec.read("/live/kinematics/q"), rec.read("/kinematics/q")
    assert np.abs(live_q.values - off_q.values).max() < 1e-10
    assert np.array_equal(rec.read("/live/forces/elbow_wrench").values, rec.read("/forces/elbow_wrench").values)
    # The maps stage's own channels, at the same instants.
    assert len(rec.read("/live/maps/strain")) == len(rec.read("/maps/strain"))
    frames = rec.read("/live/frames")
    assert len(frames) == 801 and (frames.column("skipped") == 0).all()
    assert (frames.column("latency") > 0).all()
    # Nearly every frame's matrices were built ahead from the predicted pose, which was off by
    # far less than the tolerance (the comparison above includes those frames).
    ahead = frames.column("matrices_ahead") > 0
    assert ahead.mean() > 0.9 and np.nanmax(frames.column("prediction_error")[ahead]) < 1e-8


def test_a_held_helper_never_holds_the_frame_loop(session_recording):
    """The helper's core held (here the helper is stopped, SIGSTOP, for 100 frames): the loop
    builds each frame's matrices itself, once ``helper_deadline_ms`` has passed, and
    takes the helper's matrices again once it runs. The numbers are the same either way."""
    _, rec_path = session_recording
    src = ReplaySource(rec_path)
    meta = dict(src.meta)
    tables = resources.provide("strain_tables", meta)
    live, alone = (LiveEngine(meta, StageParams(), LiveParams(workers=w), src.rate_hz, tables) for w in (1, 0))
    helper = live.worker.proc.pid
    rows, wrench, t0 = [], None, src.samples[0][0]
    # Should the loop wait for the stopped helper after all, this frees it, and the frame's
    # time shows it.
    release = threading.Timer(30.0, lambda: os.kill(helper, signal.SIGCONT))
    try:
        for t, _, kind, values in src.samples:
            if kind == "wrench":
                wrench = values
            if kind != "joint_states":
                continue
            if len(rows) == 100:
                os.kill(helper, signal.SIGSTOP)
                release.start()
            elif len(rows) == 200:
                os.kill(helper, signal.SIGCONT)
            elif len(rows) == 300:
                break
            start = time.monotonic()
            r = live.frame((t - t0) / 1e9, values, wrench, None)
            took = time.monotonic() - start
            phases = live.phases_ms()
            ref = alone.frame((t - t0) / 1e9, values, wrench, None)
            rows.append((r.ahead, r.helper_late, took, r.x, ref.x, phases))
    finally:
        release.cancel()
        os.kill(helper, signal.SIGCONT)
        live.close()
        alone.close()
    ahead = np.array([r[0] for r in rows])
    late = np.array([r[1] for r in rows])
    took = np.array([r[2] for r in rows])
    assert ahead[:100].sum() > 90 and ahead[210:].mean() > 0.9
    # Held: one frame found the helper late, and no frame waited for it.
    assert late[100:200].sum() == 1 and ahead[101:200].sum() == 0 and took[100:200].max() < 1.0
    # Each frame's phases account for its time; the late frame waited no longer than the
    # helper's deadline (which counts from the request, a frame earlier) and then built its
    # matrices here, which the frames built ahead skipped.
    phases = [r[5] for r in rows]
    assert list(phases[0]) == list(PHASES)
    accounted = np.array([sum(p.values()) for p in phases]) / 1e3
    # (the median: a preemption between the call and its first mark can come at any frame)
    assert np.all(accounted <= took) and np.median(took - accounted) < 1e-4
    first_late = 100 + int(np.argmax(late[100:200]))
    deadline = LiveParams().helper_deadline_ms
    assert phases[first_late]["helper_wait"] < deadline + 1.0
    built_here = np.array([p["matrices"] for p in phases])
    assert built_here[first_late] > 0.5 and np.median(built_here[150:200]) > 0.5
    assert np.median(built_here[:100][ahead[:100]]) < 0.05
    diff = np.abs(np.array([r[3] for r in rows]) - np.array([r[4] for r in rows]))
    assert np.isfinite(diff).all() and np.median(diff) < 1e-7 and diff.max() < 1e-3


def test_a_rehearsal_leaves_no_trace_in_the_frames_that_follow(session_recording):
    """The frames run before the stream (live.rehearse_frames) are forgotten: an engine that
    rehearsed gives the same numbers, to the bit, as one that did not."""
    _, rec_path = session_recording
    src = ReplaySource(rec_path)
    meta = dict(src.meta)
    tables = resources.provide("strain_tables", meta)
    fresh, rehearsed = (LiveEngine(meta, StageParams(), LiveParams(workers=0), src.rate_hz, tables) for _ in range(2))
    assert rehearsed.rehearse(40)
    assert rehearsed.solved_frames == 0 and rehearsed.kin.worst_elbow_m == 0.0
    rows, wrench, t0 = [], None, src.samples[0][0]
    for t, _, kind, values in src.samples:
        if kind == "wrench":
            wrench = values
        if kind != "joint_states":
            continue
        a, b = (e.frame((t - t0) / 1e9, values, wrench, None) for e in (fresh, rehearsed))
        rows.append((a.q, b.q, a.x, b.x, a.strain, b.strain))
        if len(rows) == 60:
            break
    for k in range(0, 6, 2):
        assert np.array_equal(np.array([r[k] for r in rows]), np.array([r[k + 1] for r in rows]))
    assert np.isfinite(np.array([r[2] for r in rows])).all()


def test_validate_live_reports_what_causality_costs(session_recording, tmp_path):
    bag, _ = session_recording
    out = tmp_path / "live.mcap"
    run_live(f"replay:{bag}", record=out, rate=4.0, live=EVERY_FRAME)
    result = run_cli("validate", "live", str(out), "--json")
    assert result.returncode == 0, result.stderr
    report = json.loads(result.stdout)
    assert report["kinematics_filter"] == "zero_phase" and report["frames_compared"] > 700
    # The causal filter lags: about its group delay, and the activations differ by a little.
    assert 0.05 < report["lag_s_shoulder_elv"] < 0.3
    assert report["lag_s_shoulder_elv"] == pytest.approx(report["group_delay_s_at_1hz"], rel=0.5)
    assert 0 < report["activation_mae"] < 0.05 and 0 < report["strain_mae_pct"] < 1.0


def test_a_killed_live_process_leaves_a_readable_recording_missing_at_most_a_second(session_recording, tmp_path):
    _, rec_path = session_recording
    out = tmp_path / "killed.mcap"
    proc = subprocess.Popen([sys.executable, "-m", "pipeline", "live", "--source", f"replay:{rec_path}",
                             "--record", str(out)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True, env={**os.environ, "PIPELINE_PROGRESS": ""})
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and not (out.exists() and out.stat().st_size > 0):
            time.sleep(0.02)
        assert out.exists(), "the live recording never appeared"
        header = out.stat().st_size
        while time.monotonic() < deadline and out.stat().st_size <= header:
            time.sleep(0.01)
        # The stream started before its first chunk reached the file: timing from here
        # underestimates what was streamed, so the loss bound below is never too strict.
        started = time.monotonic()
        time.sleep(2.5)
        elapsed = time.monotonic() - started
        os.killpg(proc.pid, signal.SIGKILL)  # the whole process group: frame loop, helper and sink
    finally:
        proc.wait(timeout=30)
    result = run_cli("info", str(out))
    assert result.returncode == 0, result.stderr
    assert "interrupted" in result.stdout and "pipeline recover" in result.stdout
    rec = Recording.open(out, recover=True)
    assert rec.truncated
    joints = rec.read("/robot/joint_position")
    assert joints.time[-1] >= elapsed - 1.0 - 0.1, (joints.time[-1], elapsed)
    assert len(rec.read("/live/rmr/activation")) >= 0.9 * len(joints) - 200
    result = run_cli("recover", str(out))
    assert result.returncode == 0, result.stderr
    done = Recording.open(out)
    assert not done.truncated and done.provenance("live") is not None
    assert "interrupted" in done.metadata["live"]
    assert len(done.read("/robot/joint_position")) == len(joints)


def test_overload_skips_solves_by_the_stated_policy_and_counts_them(session_recording, tmp_path):
    _, rec_path = session_recording
    out = tmp_path / "fast.mcap"
    live = LiveParams(max_lag_ms=5.0)
    summary = run_live(f"replay:{rec_path}", record=out, rate=3.0, live=live)
    # Every frame is accounted for: processed (solved or skipped) or, if even the catch-up fell
    # behind (a busy machine), dropped by the bounded queue.
    assert summary.frames + summary.dropped == 801 and summary.skipped > 0
    assert summary.solved + summary.skipped == summary.frames
    rec = Recording.open(out)
    frames = rec.read("/live/frames")
    skipped = frames.column("skipped") > 0
    assert skipped.sum() == summary.skipped and frames.column("dropped_before").sum() == summary.dropped
    status = rec.read("/live/rmr/solver").column("status")
    assert (status[skipped] == 3).all() and np.isnan(rec.read("/live/rmr/activation").values[skipped]).all()
    assert np.isfinite(rec.read("/live/kinematics/q").values).all()  # every processed frame was filtered
    assert len(rec.read("/robot/joint_position")) == 801  # raw samples are recorded, dropped or not
    # Bounded: no solved frame waited longer than the queue holds (2 s at 200 Hz).
    assert summary.latency.max < 1000.0 * live.queue_frames / 200 + 500


def test_a_silent_source_is_reported_and_picked_up_again(tmp_path, session_recording):
    _, rec_path = session_recording
    src = Recording.open(rec_path)
    gap_ns = 1_500_000_000
    channels = []
    for topic in ("/robot/joint_position", "/robot/wrench", "/robot/external_torque"):
        ch = src.read(topic)
        n = len(ch) // 2
        keep = np.r_[np.arange(200), np.arange(n, n + 200)]  # 1 s, a 1.5 s silence (plus the jump), 1 s
        t = ch.log_time_ns[keep].copy()
        t[200:] += gap_ns
        channels.append(Channel(topic, ch.schema, ch.names, ch.units, t, ch.values[keep],
                                {k: v for k, v in ch.attrs.items() if k not in ("stage", "role")}))
    gapped = tmp_path / "gapped.mcap"
    create(gapped, channels, {"recording": dict(src.recording_metadata)}, Provenance("ingest.test", "1", {}, "0" * 16, {}, {}))
    events = []
    summary = run_live(f"replay:{gapped}", rate=1.0, on_event=events.append)
    assert summary.frames == 400 and summary.stalls == 1
    silent = [e for e in events if "silent" in e]
    resumed = [e for e in events if "resumed" in e]
    assert len(silent) == 1 and len(resumed) == 1, events


def test_bench_live_prints_the_interface_json(session_recording):
    _, rec_path = session_recording
    result = run_cli("bench", "live", "--source", f"replay:{rec_path}", "--duration", "2", "--json", "--no-baseline")
    assert result.returncode == 0, result.stderr
    report = json.loads(result.stdout)
    for key in ("frames", "skipped", "p50_ms", "p99_ms", "max_ms", "rss_mb_start", "rss_mb_end"):
        assert key in report, key
    assert report["frames"] == 400
    assert 0 < report["p50_ms"] <= report["p99_ms"] <= report["max_ms"]
    assert report["rss_mb_end"] > 100
    # The probes beside it measured the same stretch of time, one on each core.
    probes = report["machine_wakeups"]
    assert [p["cpu"] for p in probes] == sorted(os.sched_getaffinity(0))
    for probe in probes:
        assert probe["wakeups"] > 500 and 0 < probe["p50_ms"] <= probe["max_ms"]
    for stall in report["stalls"]:  # slow or skipped frames, each with the cores' held time
        assert stall["frames"] >= 1 and stall["max_ms"] > 0 and set(stall["cpu_held_ms"]) == {str(p["cpu"]) for p in probes}
    # A solved frame's typical phases: each present, the solve the largest of the loop's own.
    typical = report["typical_phases_ms"]
    assert list(typical) == list(PHASES) and all(v >= 0 for v in typical.values())
    assert max(typical, key=typical.get) in ("solve", "matrices") and 0.1 < typical["solve"] < 20
    # What scheduling it could take is reported, not assumed.
    assert report["scheduling"] == "normal" or set(report["scheduling"].split()) <= {"pinned", "fifo:10", "cpu_latency:0"}


def test_stalls_are_lined_up_with_the_time_each_core_was_held():
    # Frames arriving at 1.000, 1.010 and 1.030 s and done 30, 20 and 10 ms later: one stall,
    # 1.000-1.040 s. A wake-up of cpu 0 due at 0.995 s came 25 ms late: held 1.000-1.020 of it.
    # cpu 1's 3 ms at 1.5 s is in neither stall; the frame at 2.0 s is a stall of its own.
    slow = [(1.010, 20.0, False, {"solve": 15.0, "send": 1.0}), (1.000, 30.0, False, {"solve": 2.5}),
            (1.030, 10.0, True), (2.000, 12.0, False, {"gc": 11.0})]
    probes = [{"cpu": 0, "held": [(0.995, 25.0)]}, {"cpu": 1, "held": [(1.5, 3.0)]}]
    first, second = bench.attribute_stalls(slow, probes, t0_s=0.5, typical={"solve": 1.0, "strain": 0.5})
    assert first["t_s"] == 0.5 and first["length_ms"] == 40.0 and first["max_ms"] == 30.0
    assert first["frames"] == 3 and first["skipped"] == 1 and first["cpu_held_ms"] == {0: 20.0, 1: 0.0}
    assert first["phases_ms"] == {"solve": 17.5, "send": 1.0} and second["phases_ms"] == {"gc": 11.0}
    # Against typical frames (solve 1 ms, strain 0.5 ms), over the two solved frames: 17.5 ms
    # of solving where 2 were typical, no strain where 1 was; 17.5 of 3 ms in all.
    assert first["slowdown"] == {"solve": 8.75, "strain": 0.0, "all": 5.83}
    assert second["slowdown"] == {"solve": 0.0, "strain": 0.0, "all": 0.0}
    assert second["t_s"] == 1.5 and second["length_ms"] == 12.0 and second["cpu_held_ms"] == {0: 0.0, 1: 0.0}


def test_the_sample_queue_counts_the_frames_waiting_through_puts_drops_and_takes():
    from pipeline.live.runner import SampleQueue

    q = SampleQueue(max_frames=2)  # 6 samples at most
    kinds = ["wrench", "joint_states", "state"] * 3  # 9 samples, 3 frames: the oldest 3 dropped
    for i, kind in enumerate(kinds):
        q.put(kind, i, [0.0], i)
    def scanned():
        return sum(1 for item in q.items if item[0] == "joint_states")
    assert q.dropped_frames == 1 and q.joint_frames_waiting() == scanned() == 2
    assert q.get(0)[0] == "wrench" and q.joint_frames_waiting() == 2
    assert q.get(0)[0] == "joint_states" and q.joint_frames_waiting() == scanned() == 1
    assert [item[0] for item in q.pop_force_samples()] == ["state", "wrench", "state"]
    assert q.joint_frames_waiting() == scanned() == 1 and len(q) == 1
    assert q.get(0)[0] == "joint_states" and q.joint_frames_waiting() == 0 and q.get(0) is None


def test_the_recorders_inbox_is_bounded_by_the_frames_it_holds_not_its_messages():
    from pipeline.live.sink import Inbox

    inbox = Inbox(max_items=100)
    inbox.put(("batch", [("frame",)] * 60))
    inbox.put(("batch", [("frame",)] * 40))  # 100 items in two messages: full
    third = threading.Thread(target=inbox.put, args=(("batch", [("frame",)] * 5),), daemon=True)
    third.start()
    third.join(0.2)
    assert third.is_alive() and inbox.items == 100  # the reader waits (and so, then, the loop)
    # The recorder takes what waits, oldest first, up to its limit (at least one message), and
    # the reader goes on.
    assert [len(m[1]) for m in inbox.take(timeout_s=1.0, max_items=50)] == [60] and inbox.items == 40
    third.join(1.0)
    assert not third.is_alive() and inbox.items == 45
    inbox.put(None)
    assert [len(m[1]) for m in inbox.take(1.0, max_items=45)] == [40, 5] and inbox.items == 1
    assert inbox.take(1.0, max_items=45) == [None] and inbox.items == 0  # None: the pipe's end
    assert inbox.take(0.01, max_items=45) == []


def test_bad_live_options_are_one_line_errors(session_recording, tmp_path):
    _, rec_path = session_recording
    assert_one_line_error(run_cli("live", "--source", "tcp:nowhere"), "--source", "replay:FILE")
    assert_one_line_error(run_cli("live", "--source", f"replay:{tmp_path / 'none.mcap'}"), "no such file")
    assert_one_line_error(run_cli("live", "--source", f"replay:{rec_path}", "--set", "live.nope=1"), "live.nope",
                          "live mode has no parameter 'nope'")
    assert_one_line_error(run_cli("live", "--source", f"replay:{rec_path}", "--set", "live.workers=two"),
                          "live.workers=two", "expected a int")
    assert_one_line_error(run_cli("live", "--source", f"replay:{rec_path}", "--set", "kinematics.method=zero_phase"),
                          "kinematics.method")
    existing = tmp_path / "exists.mcap"
    existing.write_bytes(b"x")
    assert_one_line_error(run_cli("live", "--source", f"replay:{rec_path}", "--record", str(existing)), "exists")
    assert existing.read_bytes() == b"x"


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_a_session_over_zenoh_through_pipeline_live_matches_offline(session_recording, tmp_path):
    """The robot side as rmw_zenoh would be: a publisher playing the session bag's CDR payloads on
    loopback; `pipeline live --source zenoh:` subscribes, records, and is stopped by SIGINT."""
    bag, _ = session_recording
    port = _free_port()
    out = tmp_path / "zenoh.mcap"
    env = {**os.environ, "PIPELINE_PROGRESS": ""}
    # The publisher listens first: a peer that connects before anything listens backs off.
    publisher = subprocess.Popen([sys.executable, "-m", "pipeline.live.zenoh_io", "publish", str(bag),
                                  "--listen", f"tcp/127.0.0.1:{port}", "--rate", "1.0", "--wait", "240"],
                                 stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    time.sleep(2.0)
    live = subprocess.Popen([sys.executable, "-m", "pipeline", "live", "--source", f"zenoh:connect=tcp/127.0.0.1:{port}",
                             "--record", str(out), "--set", "live.max_lag_ms=1e9", "--set", "live.queue_frames=100000",
                             "--set", "live.wrench_wait_ms=50", "--json"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    _, pub_err = publisher.communicate(timeout=400)
    publisher = subprocess.CompletedProcess(publisher.args, publisher.returncode, "", pub_err)
    assert publisher.returncode == 0, publisher.stderr
    time.sleep(1.0)
    live.send_signal(signal.SIGINT)  # a clean stop, as Ctrl-C
    stdout, stderr = live.communicate(timeout=180)
    assert live.returncode == 0, stderr
    summary = json.loads(stdout)
    assert summary["frames"] == 801 and summary["skipped"] == 0 and summary["dropped"] == 0, summary
    rec = _offline_causal(out)
    assert rec.metadata["live"]["source"].startswith("zenoh:")
    assert len(rec.read("/robot/wrench")) == 801 and len(rec.read("/robot/external_torque")) > 700
    live_a, off_a = rec.read("/live/rmr/activation"), rec.read("/rmr/activation")
    assert np.array_equal(live_a.log_time_ns, off_a.log_time_ns)
    # Zenoh keeps order per topic, not across topics: a frame whose wrench sample came more than
    # live.wrench_wait_ms after its joint angles used the one before (5 ms older), which the
    # offline run does not. Those frames are counted; the rest agree as a replay does.
    same_wrench = np.all(rec.read("/live/forces/elbow_wrench").values == rec.read("/forces/elbow_wrench").values, axis=1)
    # (live.wrench_wait_ms is raised here: this test is about the numbers, not the latency;
    # at the default 1 ms, 75-87 % of frames matched on a busy 2-core machine.)
    assert same_wrench.mean() > 0.5, same_wrench.mean()
    diff = np.abs(live_a.values - off_a.values)
    assert np.median(diff[same_wrench]) < 1e-6, np.median(diff[same_wrench])
    assert diff.max() < 0.05


def test_bench_wakeups_measures_every_core():
    result = run_cli("bench", "wakeups", "--duration", "1", "--json")
    assert result.returncode == 0, result.stderr
    runs = json.loads(result.stdout)["runs"]
    assert [r["cpu_latency_us"] for r in runs] == [-1, 0]
    assert runs[0]["cpu_latency_held"] is False  # -1 asks nothing
    for c in runs[0]["cpus"] + runs[1]["cpus"]:
        # 1 ms sleeps for 1 s: several hundred wake-ups, each at least a little late.
        assert 300 < c["wakeups"] <= 1000
        assert 0 < c["p50_ms"] <= c["p99_ms"] <= c["max_ms"]
        assert 0 <= c["late_over_15ms"] <= c["late_over_5ms"] <= c["wakeups"]
    for run in runs:
        assert sorted(c["cpu"] for c in run["cpus"]) == sorted(os.sched_getaffinity(0))
        # Episodes of holds over 10 ms (on a quiet second, likely none), each a core's longest.
        assert run["holds_over_ms"] == 10.0 and isinstance(run["episodes"], list)
        for e in run["episodes"]:
            assert e["holds"] >= 1 and max(e["max_ms"].values()) > 10.0 and e["utc"].endswith("Z")
    bad = run_cli("bench", "wakeups", "--duration", "0")
    assert bad.returncode == 2 and "option --duration 0" in bad.stderr and "Traceback" not in bad.stderr
    assert_one_line_error(run_cli("bench", "wakeups", "--holds-over", "-1"), "option --holds-over -1", "must be positive")


def test_holds_are_grouped_into_episodes_with_their_wall_clock_time():
    # cpu 0 held 12 ms at 10.000 s and 30 ms at 10.100; cpu 1 20 ms at 10.050; 4 ms at 10.5 is
    # under the threshold; then 11 ms on cpu 1 at 130.0 s, 120 s later: a second episode.
    probes = [{"cpu": 0, "held": [(10.000, 12.0), (10.100, 30.0), (10.5, 4.0)]},
              {"cpu": 1, "held": [(10.050, 20.0), (130.0, 11.0)]}]
    first, second = bench.hold_episodes(probes, over_ms=10.0)
    assert first["t_s"] == 10.0 and first["holds"] == 3 and first["length_ms"] == 130.0
    assert first["max_ms"] == {0: 30.0, 1: 20.0}
    assert second["t_s"] == 130.0 and second["holds"] == 1 and second["max_ms"] == {0: 0.0, 1: 11.0}
    # The wall clock: 120 s apart there too.
    def seconds(utc):
        h, m, sec = utc[11:-1].split(":")
        return int(h) * 3600 + int(m) * 60 + float(sec)
    assert abs((seconds(second["utc"]) - seconds(first["utc"])) % 86400 - 120.0) < 0.11
    assert bench.hold_episodes(probes, over_ms=40.0) == []
