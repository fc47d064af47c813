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
from pathlib import Path

import numpy as np
import pytest

from pipeline.reports import bench
from pipeline import catalogue
from pipeline.runner import resources, run as runner
from pipeline.store.channel import Channel
from pipeline.kernels import forces as forces_kernel, kinematics as kin_kernel
from pipeline.live.engine import LiveEngine, LiveParams, LiveStages
from pipeline.live.main import run_live
from pipeline.live.sources import ReplaySource
from pipeline.recording import Provenance, Recording, create, own_attrs
from stages import registry

from conftest import EVERY_FRAME_CLI, assert_one_line_error, run_cli, simulated_session

# Live mode's stage settings (its defaults), for the offline run that is compared with it.
LIVE = ["kinematics.method=kalman", "forces.method=kalman", "strain.method=tables"]
CAUSAL = ["kinematics.method=causal", "forces.method=causal", "strain.method=tables"]
# Every frame solved, however busy the machine: no skipping, a queue that holds the session.
EVERY_FRAME = LiveParams(max_lag_ms=1e9, queue_frames=100_000)


@pytest.fixture(scope="module")
def session_recording(tmp_path_factory):
    """A 4 s simulated abduction session at the simulator's default rate (100 Hz, as the stack's
    default), ingested (raw robot channels only)."""
    return simulated_session(tmp_path_factory.mktemp("live-session"), 4.0)


# Where a live frame's time goes: the live steps' phases, in pipeline order.
PHASES = ("kinematics", "filter", "forces", "helper_wait", "submit", "matrices", "solve", "strain")


def _x(r) -> np.ndarray:
    """A live frame's activations then reserve controls."""
    return np.concatenate([r.values[catalogue.ACTIVATION.topic], r.values[catalogue.RESERVE_CONTROL.topic]])


def _strain(r) -> np.ndarray:
    return r.values[catalogue.TENDON_STRAIN.topic]


def _elbow_wrench_difference(rec) -> np.ndarray:
    """|live - offline| of the elbow wrench, offline's interpolated to live's frame times."""
    live_w, off_w = rec.read(catalogue.ELBOW_WRENCH.live.topic), rec.read(catalogue.ELBOW_WRENCH.topic)
    assert off_w.attrs["source"] == "torque" and np.abs(off_w.values).max() > 1.0
    off = np.column_stack([np.interp(live_w.time, off_w.time, off_w.values[:, k]) for k in range(3)])
    return np.abs(live_w.values - off)


def _offline(path, settings=LIVE):
    runner.run(path, runner.apply_overrides(registry(), settings))
    return Recording.open(path)


@pytest.mark.slow
def test_replay_gives_what_the_offline_stages_give_with_the_same_settings(session_recording, tmp_path):
    bag, ingested = session_recording
    out = tmp_path / "live.mcap"
    # No skipping (the comparison needs every frame solved), faster than real time: 200 frames/s,
    # which the loop keeps up with (at rate 4, 400 frames/s, it fell behind, and with frames
    # back to back a late helper missed the next frame too: 73 % built ahead, not 95 %).
    summary = run_live(f"replay:{bag}", record=out, rate=2.0, live=EVERY_FRAME)
    assert summary.frames == 401 and summary.skipped == 0 and summary.dropped == 0 and summary.rate_hz == 100
    rec = Recording.open(out)
    assert rec.provenance("live") is not None and rec.provenance("ingest.live") is not None
    assert rec.info(catalogue.JOINT_POSITION.topic).raw and not rec.info(catalogue.ACTIVATION.live.topic).raw
    # The raw channels are described as the ingest of the same bag describes them (rates,
    # source topics, frames), and hold the same samples.
    ingest = Recording.open(ingested)
    for topic in (catalogue.JOINT_POSITION.topic, catalogue.WRENCH.topic, catalogue.EXTERNAL_TORQUE.topic):
        live_raw, ingest_raw = rec.read(topic), ingest.read(topic)
        own = own_attrs(live_raw.attrs)
        assert own == own_attrs(ingest_raw.attrs), topic
        assert "source_topic" in own and "sample_rate_hz" in own and live_raw.attrs["stage"] == "ingest.live"
        assert np.array_equal(live_raw.values, ingest_raw.values)
    rec = _offline(out)
    live_a, off_a = rec.read(catalogue.ACTIVATION.live.topic), rec.read(catalogue.ACTIVATION.topic)
    assert np.array_equal(live_a.log_time_ns, off_a.log_time_ns)
    assert np.isfinite(live_a.values).all() and np.isfinite(off_a.values).all()
    # The same settings both ways (the Kalman estimator of the angles and of the elbow wrench):
    # the same pose and wrench, and activations that differ only as the muscle matrices' pose
    # does: live builds them ahead at the estimator's prediction, which the frame's own sample
    # then corrects by about the encoders' noise (measured, 100 Hz: activations median 2e-5, max
    # 1.6e-4; strain median 1e-4, max 5e-4 percentage points).
    diff = np.abs(live_a.values - off_a.values)
    print("activation live - offline:", np.median(diff), diff.max())
    assert np.median(diff) < 2e-4 and diff.max() < 2e-3
    live_s, off_s = rec.read(catalogue.TENDON_STRAIN.live.topic), rec.read(catalogue.TENDON_STRAIN.topic)
    diff = np.abs(live_s.values - off_s.values)
    print("strain live - offline, %:", np.median(diff), diff.max())
    assert np.median(diff) < 1e-3 and diff.max() < 1e-2
    assert live_s.values.max() > 0.5  # strains that could differ
    live_q, off_q = rec.read(catalogue.Q.live.topic), rec.read(catalogue.Q.topic)
    assert np.abs(live_q.values - off_q.values).max() < 1e-10
    # The elbow wrench from the same source (the external torques), estimated the same way.
    err = _elbow_wrench_difference(rec)
    print("elbow wrench live - offline, N:", np.median(err), err.max())
    assert err.max() < 1e-9
    # The maps stage's own channels, at the same instants.
    assert len(rec.read(catalogue.MAP_STRAIN.live.topic)) == len(rec.read(catalogue.MAP_STRAIN.topic))
    frames = rec.read(catalogue.LIVE_FRAMES.topic)
    assert len(frames) == 401 and (frames.column("skipped") == 0).all()
    assert (frames.column("latency") > 0).all()
    # Most frames' matrices were built ahead from the predicted pose, which was off by less than
    # the tolerance (the comparison above includes those frames).
    ahead = frames.column("matrices_ahead") > 0
    print("matrices ahead:", ahead.mean(), "helper late:", (frames.column("helper_late") > 0).mean(), "prediction error p50, max:", np.nanmedian(frames.column("prediction_error")[ahead]),
          np.nanmax(frames.column("prediction_error")[ahead]))
    # (Measured, 100 Hz at rate 2 on an otherwise idle machine: 57-72 % ahead, 14-22 % of the
    # frames finding the helper late, mostly in the first second, when the helper's job takes
    # longer than the loop's frame; at 200 Hz, before, over 90 %. A 4 s session at 100 Hz has
    # half the frames over which that first second is spread.)
    assert ahead.mean() > 0.5 and np.nanmax(frames.column("prediction_error")[ahead]) < LiveParams().prediction_tol_rad


@pytest.mark.slow
def test_live_says_each_tendons_peak_and_time_over_its_threshold_as_the_recording_has_them(session_recording, tmp_path):
    """The status (to a log, stderr not being a terminal) names the most strained element and its
    zone; the summary's peaks and times over a 0.5 % threshold are the live recording's."""
    bag, _ = session_recording
    out = tmp_path / "live.mcap"
    result = run_cli("live", "--source", f"replay:{bag}", "--rate", "4", *EVERY_FRAME_CLI,
                     "--set", "safety.threshold_pct=0.5", "--record", str(out), "--json")
    assert result.returncode == 0, result.stderr
    status = [line for line in result.stderr.splitlines() if line.startswith("live ") and " peak " in line]
    assert status and any(f"peak {e} " in status[0] for e in catalogue.RC_ELEMENTS), result.stderr
    got = json.loads(result.stdout)["strain"]
    strain = Recording.open(out).read(catalogue.TENDON_STRAIN.live.topic)
    assert np.isfinite(strain.values).all()
    peaks = strain.values.max(axis=0)
    assert [got["peak_strain_pct"][e] for e in catalogue.RC_ELEMENTS] == pytest.approx(peaks, abs=1e-4)
    # Each frame's interval to the next counted as the frame's state (the gaps are 10 ms).
    over = strain.values[:-1] > 0.5
    dt = np.diff(strain.time)[:, None]
    expected = (dt * over).sum(axis=0)
    assert [got["time_over_s"][e] for e in catalogue.RC_ELEMENTS] == pytest.approx(expected, abs=2e-3)
    assert got["time_over_any_s"] == pytest.approx(float((dt[:, 0] * over.any(axis=1)).sum()), abs=2e-3)
    assert any(0 < x < strain.time[-1] - strain.time[0] for x in expected)  # some element over for part of it
    assert set(got["threshold_pct"].values()) == {0.5}


@pytest.mark.alone
@pytest.mark.slow
def test_a_held_helper_never_holds_the_frame_loop(session_recording):
    """The helper's core held (here the helper is stopped, SIGSTOP, for 100 frames): the loop
    builds each frame's matrices itself, once ``helper_deadline_ms`` has passed, and
    takes the helper's matrices again once it runs. The numbers are the same either way."""
    _, rec_path = session_recording
    src = ReplaySource(rec_path)
    meta = dict(src.meta)
    tables = resources.provide("strain_tables", meta)
    # A deadline within the 10 ms frame period: on a busy machine the helper's job can take a
    # few ms, and this test is of what happens when it does not answer at all.
    deadline = 8.0
    live, alone = (LiveEngine(meta, LiveStages.default(), LiveParams(workers=w, helper_deadline_ms=deadline), src.rate_hz, tables)
                   for w in (1, 0))
    helper = live.helper_process().pid
    # Warm, as live mode is before a stream (run_live rehearses): a new helper's first second of
    # jobs takes longer than a frame, and the counts below would measure that instead.
    assert live.rehearse(200)
    rows, wrench, t0, period = [], None, src.samples[0][0], 1.0 / src.rate_hz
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
            rows.append((r.ahead, r.helper_late, took, _x(r), _x(ref), phases))
            # At the stream's own pace, as live: back to back, a cold helper falls behind the
            # loop and the ahead counts measure the machine, not the fallback.
            time.sleep(max(0.0, start + period - time.monotonic()))
    finally:
        release.cancel()
        os.kill(helper, signal.SIGCONT)
        live.close()
        alone.close()
    ahead = np.array([r[0] for r in rows])
    late = np.array([r[1] for r in rows])
    took = np.array([r[2] for r in rows])
    # Once it runs again the helper's matrices are taken again; a helper stopped for a second
    # is slow for its first few hundred ms after (measured in fresh-clone runs: 56 % of frames
    # 210-300 ahead, all of the last 45), so the count is of its use, not of its speed.
    assert ahead[:100].sum() > 60 and ahead[200:].sum() > 20 and ahead[280:].any()
    # Held: the first frame found the helper late, and the next, whose pose was sent behind the
    # late one's; then no pose was sent (two in flight) and no frame waited for it.
    held_late = 100 + np.flatnonzero(late[100:200])
    assert len(held_late) == 2 and held_late[1] == held_late[0] + 1 and held_late[0] <= 101
    assert ahead[101:200].sum() == 0  # (frame 100's matrices may have been built before the stop)
    assert took[100:200].max() < 1.0
    # Each frame's phases account for its time; the late frame waited no longer than the
    # helper's deadline (which counts from the request, a frame earlier) and then built its
    # matrices here, which the frames built ahead skipped.
    phases = [r[5] for r in rows]
    assert list(phases[0]) == list(PHASES) == list(live.phases)
    accounted = np.array([sum(p.values()) for p in phases]) / 1e3
    # (the median: a preemption between the call and its first mark can come at any frame)
    assert np.all(accounted <= took) and np.median(took - accounted) < 1e-4
    first_late = 100 + int(np.argmax(late[100:200]))
    assert phases[first_late]["helper_wait"] < deadline + 1.0
    built_here = np.array([p["matrices"] for p in phases])
    assert built_here[first_late] > 0.5 and np.median(built_here[150:200]) > 0.5
    assert np.median(built_here[:100][ahead[:100]]) < 0.05
    # The same numbers either way, up to the matrices' pose: ahead, the estimator's prediction
    # (corrected by the frame's own sample by about the encoders' noise), here the estimate.
    diff = np.abs(np.array([r[3] for r in rows]) - np.array([r[4] for r in rows]))
    print("activation ahead - here: median", np.median(diff), "max", diff.max())
    assert np.isfinite(diff).all() and np.median(diff) < 2e-4 and diff.max() < 5e-3


def test_a_rehearsal_leaves_no_trace_in_the_frames_that_follow(session_recording):
    """The frames run before the stream (live.rehearse_frames) are forgotten: an engine that
    rehearsed gives the same numbers, to the bit, as one that did not."""
    _, rec_path = session_recording
    src = ReplaySource(rec_path)
    meta = dict(src.meta)
    tables = resources.provide("strain_tables", meta)
    fresh, rehearsed, stopped = (LiveEngine(meta, LiveStages.default(), LiveParams(workers=0), src.rate_hz, tables)
                                 for _ in range(3))
    assert rehearsed.rehearse(40)
    assert rehearsed.solved_frames == 0 and rehearsed.steps[0].kin.worst_elbow_m == 0.0

    class StopAfter:  # SIGTERM arriving at the rehearsal's 50th frame
        calls = 0

        def is_set(self):
            self.calls += 1
            return self.calls > 50

    stop = StopAfter()
    assert stopped.rehearse(10_000, stop) and stop.calls < 60  # not 10,000 frames: it stopped
    rows, wrench, t0, period = [], None, src.samples[0][0], 1.0 / src.rate_hz
    for t, _, kind, values in src.samples:
        if kind == "wrench":
            wrench = values
        if kind != "joint_states":
            continue
        a, b, c = (e.frame((t - t0) / 1e9, values, wrench, None) for e in (fresh, rehearsed, stopped))
        assert np.array_equal(_x(a), _x(c)) and np.array_equal(_strain(a), _strain(c))
        rows.append((a.values[catalogue.Q.topic], b.values[catalogue.Q.topic], _x(a), _x(b), _strain(a), _strain(b)))
        if len(rows) == 60:
            break
    for k in range(0, 6, 2):
        assert np.array_equal(np.array([r[k] for r in rows]), np.array([r[k + 1] for r in rows]))
    assert np.isfinite(np.array([r[2] for r in rows])).all()


@pytest.mark.slow
def test_validate_live_reports_the_low_delay_estimators_lag(session_recording, tmp_path):
    bag, _ = session_recording
    out = tmp_path / "live.mcap"
    run_live(f"replay:{bag}", record=out, rate=4.0, live=EVERY_FRAME)
    result = run_cli("validate", "live", str(out), "--json")
    assert result.returncode == 0, result.stderr
    report = json.loads(result.stdout)
    assert report["kinematics_filter"] == "zero_phase" and report["frames_compared"] > 350
    # Live's Kalman estimator against the offline zero-phase filter: the pose within a frame
    # (10 ms), the activations and the peak strain within the 30 ms (the causal
    # Butterworth lagged by ~140 ms), and the activations differ by a little.
    lag = report["lag_ms"]
    print("lag ms:", lag)
    assert abs(lag["q"]) < 10 and abs(lag["activation"]) < 30 and abs(lag["strain"]) < 30
    assert abs(report["group_delay_s_at_1hz"]) < 0.005
    assert 0 < report["activation_mae"] < 0.02 and 0 < report["strain_mae_pct"] < 0.5


@pytest.mark.alone
@pytest.mark.slow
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
    joints = rec.read(catalogue.JOINT_POSITION.topic)
    assert joints.time[-1] >= elapsed - 1.0 - 0.1, (joints.time[-1], elapsed)
    assert len(rec.read(catalogue.ACTIVATION.live.topic)) >= 0.9 * len(joints) - 200
    result = run_cli("recover", str(out))
    assert result.returncode == 0, result.stderr
    done = Recording.open(out)
    assert not done.truncated and done.provenance("live") is not None
    assert "interrupted" in done.metadata["live"]
    assert len(done.read(catalogue.JOINT_POSITION.topic)) == len(joints)


@pytest.mark.alone
@pytest.mark.slow
def test_overload_skips_solves_by_the_stated_policy_and_counts_them(session_recording, tmp_path):
    _, rec_path = session_recording
    out = tmp_path / "fast.mcap"
    live = LiveParams(max_lag_ms=5.0)
    # 2000 frames/s of a 100 Hz session: several times what a frame costs on any machine here (at
    # 6x, 600 frames/s, an idle 2-core machine kept up on 2026-12-24 and skipped none).
    summary = run_live(f"replay:{rec_path}", record=out, rate=20.0, live=live)
    # Every frame is accounted for: processed (solved or skipped) or, if even the catch-up fell
    # behind (a busy machine), dropped by the bounded queue.
    assert summary.frames + summary.dropped == 401 and summary.skipped > 0
    assert summary.solved + summary.skipped == summary.frames
    rec = Recording.open(out)
    frames = rec.read(catalogue.LIVE_FRAMES.topic)
    skipped = frames.column("skipped") > 0
    assert skipped.sum() == summary.skipped and frames.column("dropped_before").sum() == summary.dropped
    status = rec.read(catalogue.SOLVER.live.topic).column("status")
    assert (status[skipped] == 3).all() and np.isnan(rec.read(catalogue.ACTIVATION.live.topic).values[skipped]).all()
    assert np.isfinite(rec.read(catalogue.Q.live.topic).values).all()  # every processed frame was filtered
    assert len(rec.read(catalogue.JOINT_POSITION.topic)) == 401  # raw samples are recorded, dropped or not
    # Bounded: no solved frame waited longer than the queue holds (queue_s of frames).
    assert summary.latency.max < 1000.0 * live.queue_s + 500


@pytest.mark.alone
@pytest.mark.slow
def test_a_silent_source_is_reported_and_picked_up_again(tmp_path, session_recording):
    _, rec_path = session_recording
    src = Recording.open(rec_path)
    gap_ns = 1_500_000_000
    channels = []
    for topic in (catalogue.JOINT_POSITION.topic, catalogue.WRENCH.topic, catalogue.EXTERNAL_TORQUE.topic):
        ch = src.read(topic)
        n = len(ch) // 2
        keep = np.r_[np.arange(100), np.arange(n, n + 100)]  # 1 s, a 1.5 s silence (plus the jump), 1 s
        t = ch.log_time_ns[keep].copy()
        t[100:] += gap_ns
        channels.append(Channel(topic, ch.schema, ch.names, ch.units, t, ch.values[keep],
                                {k: v for k, v in ch.attrs.items() if k not in ("stage", "role")}))
    gapped = tmp_path / "gapped.mcap"
    create(gapped, channels, {"recording": dict(src.recording_metadata)}, Provenance("ingest.test", "1", {}, "0" * 16, {}, {}))
    events = []
    summary = run_live(f"replay:{gapped}", rate=1.0, on_event=events.append)
    assert summary.frames == 200 and summary.stalls == 1
    silent = [e for e in events if "silent" in e]
    resumed = [e for e in events if "resumed" in e]
    assert len(silent) == 1 and len(resumed) == 1, events


@pytest.mark.regression  # two live runs and a revision's tree: a tool's check, kept out of make test's 10 minutes
@pytest.mark.slow
def test_bench_live_against_a_revision_runs_both_codes_side_by_side(session_recording):
    _, rec_path = session_recording
    head = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True,
                          cwd=Path(__file__).resolve().parent).stdout.strip()
    result = run_cli("bench", "live", "--source", f"replay:{rec_path}", "--duration", "1", "--json",
                     "--baseline-rev", "HEAD")
    assert result.returncode == 0, result.stderr
    report = json.loads(result.stdout)
    assert report["revision"] == head
    ours, theirs = report["ours"], report["baseline_revision"]
    assert ours["frames"] == theirs["frames"] == 100 and "baseline" not in ours  # 1 s at 100 Hz, one run each
    assert report["ratio_p99_ours_over_revision"] == pytest.approx(ours["p99_ms"] / theirs["p99_ms"])
    assert report["skipped"] == {"ours": ours["skipped"], "revision": theirs["skipped"]}


def test_bench_live_against_an_unknown_revision_is_one_line():
    result = run_cli("bench", "live", "--source", "replay:x.mcap", "--baseline-rev", "no-such-revision")
    assert_one_line_error(result, "option --baseline-rev no-such-revision: not a revision")


@pytest.mark.alone
@pytest.mark.slow
def test_bench_live_prints_the_interface_json(session_recording):
    _, rec_path = session_recording
    result = run_cli("bench", "live", "--source", f"replay:{rec_path}", "--duration", "2", "--json", "--no-baseline")
    assert result.returncode == 0, result.stderr
    report = json.loads(result.stdout)
    for key in ("frames", "skipped", "p50_ms", "p99_ms", "max_ms", "rss_mb_start", "rss_mb_end"):
        assert key in report, key
    assert report["frames"] == 200  # 2 s at 100 Hz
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
    from pipeline.live.queues import SampleQueue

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


def test_a_journal_cut_in_a_chunk_keeps_its_complete_chunks(tmp_path):
    """The journal is written as every recording is (FileWriter, protobuf frames, a chunk per
    channel per flush): a file cut in the middle of a chunk reads back, with recover=True, as
    the chunks before it; closed, it holds everything and its summary."""
    from pipeline.live.channels import Spec
    from pipeline.live.journal import Journal, is_journal

    joints = Spec.of(catalogue.JOINT_POSITION, {"sample_rate_hz": "100"}, [f"A{i}" for i in range(1, 8)], raw=True)
    gh = Spec.of(catalogue.GH_FORCE.live, {"frame": "ground"})
    unsafe = Spec.of(catalogue.MAP_UNSAFE.live, {"quantum": "1", "plane_elv_deg": "[0, 4]",
                                                 "shoulder_elv_deg": "[0, 4, 8]"}, grid_shape=(2, 3))
    path = tmp_path / "journal.mcap"
    journal = Journal(path, {"trial": "t"}, {"source": "test"}, [joints, gh, unsafe], flush_s=0.5)

    def write(frames):
        for k in frames:
            t = k * 10_000_000
            journal.write(joints.topic, t, np.arange(7) * 0.1 + k)
            journal.write(gh.topic, t, np.array([1.0, 2.0, 3.0, np.nan if k % 7 == 0 else 4.0, 5.0]))
            journal.write(unsafe.topic, t, np.full((1, 2, 3), float(k % 4)))

    write(range(50))
    journal.flush()
    write(range(50, 100))
    journal.flush()
    complete = path.stat().st_size
    write(range(100, 150))
    journal.flush()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(path.read_bytes()[:complete + 40])  # within the third flush's first chunk
    rec = Recording.open(cut, recover=True)
    assert rec.truncated and is_journal(rec)
    assert {t: rec.info(t).count for t in rec.topics} == {joints.topic: 100, gh.topic: 100, unsafe.topic: 100}
    assert np.array_equal(rec.read(joints.topic).values[99], np.arange(7) * 0.1 + 99)
    assert np.isnan(rec.read(gh.topic).values[0, 3]) and rec.read(gh.topic).values[1, 3] == 4.0
    assert (rec.read(unsafe.topic).values[3] == 3.0).all()
    journal.close({"frames": "150"})
    rec = Recording.open(path, recover=True)
    assert not rec.truncated and rec.info(joints.topic).count == 150
    assert rec.metadata["live/summary"] == {"frames": "150"} and rec.metadata["live"] == {"source": "test"}


def test_the_recorders_inbox_is_bounded_by_the_frames_it_holds_not_its_messages():
    from pipeline.live.recorder import Inbox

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


@pytest.mark.slow
def test_bad_live_options_are_one_line_errors(session_recording, tmp_path):
    _, rec_path = session_recording
    assert_one_line_error(run_cli("live", "--source", "tcp:nowhere"), "--source", "replay:FILE")
    assert_one_line_error(run_cli("live", "--source", f"replay:{tmp_path / 'none.mcap'}"), "no such file")
    assert_one_line_error(run_cli("live", "--source", f"replay:{rec_path}", "--set", "live.nope=1"), "live.nope",
                          "live mode has no parameter 'nope'")
    assert_one_line_error(run_cli("live", "--source", f"replay:{rec_path}", "--set", "live.workers=two"),
                          "live.workers=two", "expected an int")
    assert_one_line_error(run_cli("live", "--source", f"replay:{rec_path}", "--set", "kinematics.method=zero_phase"),
                          "kinematics.method")
    existing = tmp_path / "exists.mcap"
    existing.write_bytes(b"x")
    assert_one_line_error(run_cli("live", "--source", f"replay:{rec_path}", "--record", str(existing)), "exists")
    assert existing.read_bytes() == b"x"


def test_a_zenoh_source_that_receives_nothing_is_an_error_and_records_nothing(tmp_path):
    """Nobody publishes on the endpoint: live mode waits its --duration, then fails in one line
    naming the source and the topic (a non-zero exit), and leaves no recording."""
    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    record = tmp_path / "L.mcap"
    result = run_cli("live", "--source", f"zenoh:listen={endpoint}", "--duration", "2", "--record", str(record))
    assert_one_line_error(result, f"zenoh:listen={endpoint}", "no /lbr/joint_states samples arrived", "nothing was recorded")
    assert not record.exists() and list(tmp_path.iterdir()) == []


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.alone
@pytest.mark.slow
def test_a_session_over_zenoh_through_pipeline_live_matches_offline(session_recording, tmp_path):
    """The robot side as rmw_zenoh would be: a publisher playing the session bag's CDR payloads on
    loopback; `pipeline live --source zenoh:` subscribes, records, and is stopped by SIGINT."""
    bag, _ = session_recording
    port = _free_port()
    out = tmp_path / "zenoh.mcap"
    env = {**os.environ, "PIPELINE_PROGRESS": ""}
    # The publisher listens first: a peer that connects before anything listens backs off.
    publisher = subprocess.Popen([sys.executable, "-m", "pipeline.live.zenoh_publish", "publish", str(bag),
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
    assert summary["frames"] == 401 and summary["skipped"] == 0 and summary["dropped"] == 0, summary
    assert summary["rate_hz"] == 100 and summary["decode_errors"] == {}
    rec = _offline(out)
    assert rec.metadata["live"]["source"].startswith("zenoh:")
    assert len(rec.read(catalogue.WRENCH.topic)) == 401 and len(rec.read(catalogue.EXTERNAL_TORQUE.topic)) > 350
    # On the robot's clock: the stamps' ROS time, as the ingest of the same bag keeps it.
    ingested = Recording.open(session_recording[1])
    assert rec.clock == ingested.clock and rec.clock.name == "ROS time"
    assert np.array_equal(rec.read(catalogue.JOINT_POSITION.topic).log_time_ns, ingested.read(catalogue.JOINT_POSITION.topic).log_time_ns)
    live_a, off_a = rec.read(catalogue.ACTIVATION.live.topic), rec.read(catalogue.ACTIVATION.topic)
    assert np.array_equal(live_a.log_time_ns, off_a.log_time_ns)
    # The elbow wrench: the external torques, estimated the same way live and offline (but taken
    # live from the latest LBRState sample, which Zenoh may deliver after the frame).
    err = _elbow_wrench_difference(rec)
    print("elbow wrench live - offline, N:", np.median(err), err.max())
    assert np.median(err) < 0.5
    diff = np.abs(live_a.values - off_a.values)
    print("activation live - offline:", np.median(diff), diff.max())
    assert np.median(diff) < 0.01 and diff.max() < 0.1


# -- the stream's own rate, and what does not decode ----------------------------------------------


@pytest.fixture(scope="module")
def bags_by_rate(tmp_path_factory):
    """4 s simulated abductions at the controller rates 100 and 200 Hz (the real stack's
    messages: LBRState fri-1, the driver's wrench estimate)."""
    folder = tmp_path_factory.mktemp("rates")
    out = {}
    for rate_hz in (100, 200):
        bag = folder / f"abd{rate_hz}.mcap"
        result = run_cli("simulate", "session", "--exercise", "abduction", "--stiffness", "30", "--duration", "4",
                         "--rate-hz", str(rate_hz), "--out", str(bag))
        assert result.returncode == 0, result.stderr
        out[rate_hz] = bag
    return out


@pytest.mark.slow
def test_the_rate_is_recognised_from_the_stamps_and_checked_against_configuration(bags_by_rate):
    from pipeline.errors import PipelineError
    from pipeline.robot import rate as stream_rate
    from pipeline.robot.session import Session

    t = np.cumsum(np.r_[0, np.full(15, 10_000_000)])  # 100 Hz
    assert stream_rate.recognise(t, "/lbr/joint_states") == 100.0
    jitter = np.random.default_rng(1).normal(0, 1e5, 16).astype(np.int64)  # 0.1 ms of jitter: still 100
    assert stream_rate.recognise(t + jitter, "/lbr/joint_states") == 100.0
    assert stream_rate.recognise(t * 2, "/x") == 50.0  # not a stack rate: as measured
    assert stream_rate.recognise((t * 1.05).astype(np.int64), "/x") == pytest.approx(95.238, rel=1e-4)  # 5 % off
    assert stream_rate.recognise(np.r_[t[:8], t[8:] + 40_000_000], "/x") == 100.0  # one late cycle: median
    with pytest.raises(PipelineError, match=r"topic /lbr/joint_states: its stamps say 100 Hz, but live.rate_hz is 200 Hz"):
        stream_rate.recognise(t, "/lbr/joint_states", [("live.rate_hz", 200.0)])
    assert stream_rate.recognise(t, "/x", [("live.rate_hz", 101.0), ("the session's rate_hz", 0.0)]) == 100.0
    with pytest.raises(PipelineError, match="too few"):
        stream_rate.recognise(t[:2], "/x")
    # A replay's rate from its stamps; a configured rate that disagrees is a one-line error
    assert ReplaySource(bags_by_rate[200]).rate_hz == 200.0
    # (a bag: the ingest's reading checks it first, by the same rule and in the same words)
    with pytest.raises(PipelineError, match=r"topic /lbr/joint_states: its stamps say 200 Hz, but the session's rate_hz "
                                            r"is 100 Hz"):
        ReplaySource(bags_by_rate[200], Session(rate_hz=100.0))
    assert_one_line_error(run_cli("live", "--source", f"replay:{bags_by_rate[100]}", "--set", "live.rate_hz=200"),
                          "topic /lbr/joint_states", "100 Hz", "live.rate_hz is 200 Hz")


def _bad_state_publisher(endpoint: str, payload: bytes, n: int, every_s: float, after, put_times: list):
    """Puts ``n`` copies of ``payload`` on the LBRState key once ``after`` is set, every ``every_s``."""
    import zenoh

    from pipeline.live.zenoh_io import publisher_keys, zenoh_config

    with zenoh.open(zenoh_config("peer", connect=[endpoint])) as zs:
        pub = zs.declare_publisher(publisher_keys()["/lbr/state"], congestion_control=zenoh.CongestionControl.BLOCK)
        after.wait(120)
        for _ in range(n):
            put_times.append(time.monotonic())
            pub.put(payload)
            time.sleep(every_s)


@pytest.mark.alone
@pytest.mark.slow
@pytest.mark.parametrize("rate_hz", [100, 200])
def test_a_zenoh_stream_at_its_own_rate_and_its_undecodable_samples(bags_by_rate, rate_hz, tmp_path):
    """A 100 or 200 Hz session over Zenoh (the stack's real payloads, LBRState fri-1) with no
    rate configured: recognised from the stamps, the channels labelled with it, and the lag
    against offline that of the causal filter (the Butterworth, asked for) designed for it. At 100 Hz, LBRState payloads of
    a wrong size come too: each counted, warned about within a second, and recorded."""
    from pipeline.kernels.filters import butter_sos, group_delay_s
    from pipeline.live.ros2_messages import REASONS, Ros2Encoder
    from pipeline.live.zenoh_publish import publish_bag

    bag = bags_by_rate[rate_hz]
    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    out = tmp_path / "live.mcap"
    playing, put_times, events = threading.Event(), [], []
    wrong = Ros2Encoder({"state": "float64 sample_time\nfloat64[7] measured_joint_position\n"
                                  "float64[7] external_torque\nfloat64[22] rest\n"}).state(np.ones(7), np.ones(7))
    n_wrong = 30 if rate_hz == 100 else 0

    def on_event(text):
        events.append((time.monotonic(), text))
        if text.startswith("rate "):  # the stream's first stamps are in: its frames follow
            threading.Timer(1.0, playing.set).start()

    player = threading.Thread(target=lambda: publish_bag(bag, rate=1.0, connect=[endpoint], wait_for_subscribers=120.0),
                              daemon=True)
    bad = threading.Thread(target=_bad_state_publisher, args=(endpoint, wrong, n_wrong, 0.05, playing, put_times),
                           daemon=True)
    player.start()
    bad.start()
    stopper = threading.Thread(target=lambda: (player.join(240), time.sleep(1.0), os.kill(os.getpid(), signal.SIGINT)),
                               daemon=True)
    stopper.start()
    causal = LiveStages.default().replace(kinematics=kin_kernel.Params(method="causal"), forces=forces_kernel.Params(method="causal"))
    summary = run_live(f"zenoh:listen={endpoint}", record=out, live=EVERY_FRAME, stage_params=causal, on_event=on_event)
    bad.join(10)
    n_frames = int(4 * rate_hz) + 1
    assert summary.rate_hz == rate_hz and summary.frames == n_frames and summary.skipped == 0, summary.as_dict()
    rec = Recording.open(out)
    # every good sample decoded and recorded; the wrong ones counted, reported, recorded
    assert len(rec.read(catalogue.JOINT_POSITION.topic)) == n_frames and len(rec.read(catalogue.EXTERNAL_TORQUE.topic)) == n_frames
    for topic in (catalogue.JOINT_POSITION.topic, catalogue.Q.live.topic, catalogue.ACTIVATION.live.topic, catalogue.LIVE_FRAMES.topic):
        assert rec.read(topic).attrs["sample_rate_hz"] == str(rate_hz), topic
    assert rec.metadata["live"]["rate_hz"] == repr(float(rate_hz))
    errors = rec.read(catalogue.DECODE_ERRORS.topic)
    warnings = [(t, e) for t, e in events if e.startswith("warning:")]
    if n_wrong:
        assert summary.decode_errors == {"/lbr/state": {"size": n_wrong}}
        assert errors.column("count").sum() == n_wrong
        assert set(errors.column("topic")) == {2} and set(errors.column("reason")) == {REASONS.index("size")}
        assert json.loads(errors.attrs["topics"])[2] == "/lbr/state"
        # the first within a second of the first wrong payload; then at most one a second
        assert warnings and warnings[0][0] - put_times[0] < 1.0, (warnings[:1], put_times[:1])
        assert len(warnings) <= (put_times[-1] - put_times[0]) + 2
        assert sum(int(e.split(" ")[1]) for _, e in warnings) == n_wrong
        assert f"topic /lbr/state: a {len(wrong)}-byte LBRState, of neither lbr_fri_idl branch" in warnings[0][1]
        print(warnings[0][1])
    else:
        assert summary.decode_errors == {} and len(errors) == 0 and not warnings
    # the lag against offline: the causal filter's, designed for this rate
    result = run_cli("validate", "live", str(out), "--json")
    assert result.returncode == 0, result.stderr
    report = json.loads(result.stdout)
    sos = butter_sos(4, 3.0, rate_hz)
    # The movement is slow (under 1 Hz): its lag lies between the filter's group delay at 0 Hz
    # (138.6 ms) and at 1 Hz (145.6 ms), measured to about a frame (the parabola's refinement).
    low, high = group_delay_s(sos, rate_hz, "causal", at_hz=0.01), group_delay_s(sos, rate_hz, "causal", at_hz=1.0)
    frame = 1.0 / rate_hz
    lag_s = report["lag_ms"]["q"] / 1e3
    print(f"{rate_hz} Hz: lag {lag_s * 1e3:.1f} ms, group delay {low * 1e3:.1f}-{high * 1e3:.1f} ms")
    assert report["group_delay_s_at_1hz"] == pytest.approx(high, rel=1e-9)
    assert low - frame <= lag_s <= high + frame


@pytest.mark.alone
@pytest.mark.slow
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
    # The parser's one-line usage errors (the options' types), before any measuring.
    assert_one_line_error(run_cli("bench", "wakeups", "--duration", "0"), "argument --duration: 0 is not above 0")
    assert_one_line_error(run_cli("bench", "wakeups", "--holds-over", "-1"), "argument --holds-over: -1 is not above 0")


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
