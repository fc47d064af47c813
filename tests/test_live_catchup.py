"""Catch-up rather than skip: a hold of the frame loop (as the machine's host holds both cores)
leaves a backlog that is worked off at full speed, every frame solved with its own samples; the
lag budget (``live.max_lag_ms``) is where skipping starts. And `bench live`'s account of the
host's holds: which holds, what they did to the frames, the worst frame away from them."""

from __future__ import annotations

import json
import time

import numpy as np
import pytest

from pipeline.reports import bench
from pipeline.live import sources
from pipeline.live.engine import LiveParams
from pipeline.live.queues import ForceSamples
from pipeline.live.main import SLOW_FRAME_MS, run_live
from pipeline.recording import Recording

from conftest import run_cli

# The loop held this long: a host hold of its size (36-127 ms in live runs here). With one of
# the host's own (up to ~130 ms, every 120 s) landing in the same backlog, the longest wait is
# still ~240 ms, inside the default budget (250 ms); 150 ms would not be.
HOLD_S = 0.1
HOLD_AFTER_S = 1.5  # stream time: the filter settled, the helper predicting


@pytest.fixture(scope="module")
def session_bag(tmp_path_factory):
    """A 4 s simulated abduction at 100 Hz (the stack's default rate)."""
    bag = tmp_path_factory.mktemp("catchup") / "abd.mcap"
    result = run_cli("simulate", "session", "--exercise", "abduction", "--stiffness", "30", "--duration", "4",
                     "--out", str(bag))
    assert result.returncode == 0, result.stderr
    return bag


@pytest.fixture
def joints_before_forces(monkeypatch):
    """The replay delivers each frame's joint angles before its wrench and robot state (Zenoh
    may): the loop then takes the frame's wrench from the queue, and in a backlog the later
    frames' force samples with it."""
    monkeypatch.setattr(sources, "_ORDER", {"joint_states": 0, "wrench": 1, "state": 2})


def _held_once(hold_s: float):
    """An on_status callback (it runs on the loop's thread) that holds the loop once, and what
    it saw: the stream time of the frame before the hold, the hold's start and end (monotonic s)."""
    held: dict = {}

    def on_status(status: dict) -> None:
        if not held and status["t"] > HOLD_AFTER_S:
            held["t_s"], held["start"] = status["t"], time.monotonic()
            time.sleep(hold_s)
            held["end"] = time.monotonic()

    return on_status, held


@pytest.mark.alone
@pytest.mark.slow
def test_a_held_loop_works_off_its_backlog_solving_every_frame_with_its_own_samples(session_bag, tmp_path,
                                                                                     joints_before_forces):
    reference = tmp_path / "reference.mcap"
    run_live(f"replay:{session_bag}", record=reference, rate=2.0, live=LiveParams(max_lag_ms=1e9, queue_frames=100_000))
    held_path = tmp_path / "held.mcap"
    on_status, held = _held_once(HOLD_S)
    summary = run_live(f"replay:{session_bag}", record=held_path, rate=1.0, on_status=on_status)  # default budget
    assert held["end"] - held["start"] >= HOLD_S
    # Every frame solved: none skipped, none dropped, whatever the backlog.
    assert summary.frames == 401 and summary.skipped == 0 and summary.dropped == 0 and summary.solved == 401
    rec, ref = Recording.open(held_path), Recording.open(reference)
    frames = rec.read("/live/frames")
    t, latency = frames.time, frames.column("latency")
    assert (frames.column("skipped") == 0).all()
    assert (rec.read("/live/rmr/solver").column("status") != 3).all()
    assert np.isfinite(rec.read("/live/rmr/activation").values).all()
    # The catch-up's latency, per frame: the first frame after the hold waited through it, the
    # later ones less (they arrived later; the loop gains a period less its frame time in a
    # backlog, where the helper cannot build ahead: 1.5-8 ms a frame at 100 Hz on the machines
    # it ran on), so the latency falls along the backlog, if not at every frame.
    after = t > held["t_s"] + 1e-6
    first = int(np.argmax(after))
    assert latency[first] > 0.8 * HOLD_S * 1e3
    backlog = (t > held["t_s"]) & (t <= held["t_s"] + HOLD_S)
    n_backlog = int(backlog.sum())
    gain_ms = -np.polyfit(np.arange(n_backlog), latency[backlog], 1)[0]
    assert n_backlog >= 8 and gain_ms > 0.5, np.round(latency[backlog], 1)
    # Back under a generous bound soon after (the criterion, 5 ms within 0.5 s, is the
    # benchmark's: this machine is shared while tests run).
    settled = t > held["t_s"] + HOLD_S + 0.5
    print("latency after the hold, ms:", np.round(latency[first:first + 25], 1), "then max", latency[settled].max())
    assert latency[settled].max() < 50.0
    # Each backlog frame had its own wrench and torques: the elbow wrench, frame for frame,
    # is the unheld run's (the same deterministic arithmetic), and so are the activations (to
    # the solver's tolerance: matrices built ahead or here).
    assert np.array_equal(rec.read("/live/forces/elbow_wrench").values, ref.read("/live/forces/elbow_wrench").values)
    diff = np.abs(rec.read("/live/rmr/activation").values - ref.read("/live/rmr/activation").values)
    print("activation held - unheld: median", np.median(diff), "max", diff.max())
    assert np.median(diff) < 1e-6 and diff.max() < 1e-3


@pytest.mark.alone
@pytest.mark.slow
def test_past_the_lag_budget_the_same_hold_skips_solves_and_counts_them(session_bag):
    on_status, held = _held_once(2 * HOLD_S)  # longer: with a small budget a host hold only adds skips
    summary = run_live(f"replay:{session_bag}", rate=1.0, live=LiveParams(max_lag_ms=20.0), on_status=on_status)
    # The hold's backlog (20 frames) waited past 20 ms while newer frames waited: skipped, but
    # for a frame every 20 ms of arrivals (every second at 100 Hz), solved so that results keep
    # coming. Counted, each among the slow frames.
    assert summary.frames == 401 and summary.solved + summary.skipped == 401
    skipped = [f for f in summary.slow_frames if f.skipped]
    assert len(skipped) == summary.skipped
    backlog = [f for f in skipped if held["start"] - 0.02 <= f.arrival_s <= held["end"] + 0.1]
    print("skipped:", summary.skipped, "of them in the hold's backlog:", len(backlog))
    assert len(backlog) >= 6


def test_force_samples_wait_for_their_own_frames():
    # A backlog: five frames' wrenches (10 ms apart) taken from the queue at once.
    samples = ForceSamples(maxlen=100)
    for k in range(5):
        samples.add(k * 10, np.array([float(k)]))
    assert samples.at(-5) is None  # none yet not newer than the frame
    assert [samples.at(k * 10)[0] for k in range(5)] == [0.0, 1.0, 2.0, 3.0, 4.0]
    assert samples.at(55)[0] == 4.0  # the latest, until a newer frame's comes
    # Arrival-stamped samples (the robot state over Zenoh): one stamped up to half a frame after
    # the frame is its own cycle's; the next cycle's waits.
    late = ForceSamples(maxlen=100)
    late.add(12, np.array([1.0]))
    late.add(22, np.array([2.0]))
    assert late.at(10, ahead_ns=5)[0] == 1.0 and late.at(20, ahead_ns=5)[0] == 2.0


def test_host_holds_are_the_spans_every_core_was_held_with_the_frames_around_them():
    # cpu 0 held 10.000-10.050 s and (a 1.5 ms blink of the probe later) 10.0515-10.0715: one
    # hold; cpu 1 10.010-10.055. Both: 10.010-10.055, 45 ms. At 20 s both overlap 5 ms only (not
    # a hold of the machine); at 30 s cpu 1 alone is held.
    probes = [{"cpu": 0, "held": [(10.000, 50.0), (10.0515, 20.0), (20.0, 30.0)]},
              {"cpu": 1, "held": [(10.010, 45.0), (20.025, 30.0), (30.0, 100.0)]}]
    # The frames slower than 5 ms (arrival s, latency ms, skipped): one in progress when the
    # hold began, its backlog worked off (one skipped), one more 75 ms after the last, one
    # within 0.5 s of the hold's end but after the latency was back under 5 ms, then some away.
    slow = [(9.990, 6.0, False), (10.005, 60.0, False), (10.015, 50.0, False), (10.025, 42.0, False),
            (10.035, 35.0, True), (10.045, 26.0, False), (10.055, 18.0, False), (10.065, 9.0, False),
            (10.140, 6.0, False), (10.400, 7.0, False), (10.600, 12.0, False), (20.010, 15.0, False),
            (30.000, 8.0, False)]
    report = bench.host_holds(slow, probes, t0_s=5.0, fast_max_ms=4.2)
    (hold,) = report["host_holds"]
    assert hold["at_s"] == 5.01 and hold["held_ms"] == 45.0 and hold["cpu_held_ms"] == {0: 71.5, 1: 45.0}
    assert hold["slow_frames"] == 9 and hold["skipped"] == 1 and hold["max_ms"] == 60.0
    # Back under 5 ms once the frame at 10.140 s was done, 10.146 s: 91 ms after the hold's end.
    assert hold["recovered_ms"] == 91.0
    # Away from it: the 15 ms frame at 20 s (the 5 ms overlap is no hold of the machine).
    assert report["max_ms_outside_holds"] == 15.0
    # No frame slower than 5 ms away from the holds: the fastest frames' worst is the answer.
    assert bench.host_holds(slow[:10], probes, 5.0, fast_max_ms=4.2)["max_ms_outside_holds"] == 6.0
    assert bench.host_holds(slow[1:10], probes, 5.0, fast_max_ms=4.2)["max_ms_outside_holds"] == 4.2
    assert bench.host_holds([], probes, 5.0, fast_max_ms=None)["max_ms_outside_holds"] is None
    # Recovered when the last slow frame was done (0 if before the hold's end); a hold no frame
    # noticed: max_ms None; a skipped frame counts as slow, its latency whatever it was.
    one = bench.host_holds([(10.005, 60.0, False)], probes, 5.0, 3.0)["host_holds"][0]
    assert one["recovered_ms"] == 10.0 and one["slow_frames"] == 1
    assert bench.host_holds([(10.005, 30.0, False)], probes, 5.0, 3.0)["host_holds"][0]["recovered_ms"] == 0.0
    assert bench.host_holds([], probes, 5.0, 3.0)["host_holds"][0]["max_ms"] is None
    assert bench.host_holds([(10.070, 3.0, True)], probes, 5.0, 3.0)["host_holds"][0]["recovered_ms"] == 18.0
    # A hold before the run's start or after its end (the probes start before the models load)
    # is not the run's: its frames are the run's, held to the bound away from holds.
    assert bench.host_holds(slow, probes, t0_s=10.06, fast_max_ms=4.2)["host_holds"] == []
    assert bench.host_holds(slow, probes, 5.0, 4.2, end_s=10.0) == {"host_holds": [], "max_ms_outside_holds": 60.0}
    # Frames kept under a lower bound than the one asked for count as fast ones: at 10 ms, the
    # hold's slow frames are those over 10 ms, the recovery ends with the frame at 10.055 s.
    at_10 = bench.host_holds(slow, probes, 5.0, 4.2, under_ms=10.0)
    assert at_10["host_holds"][0]["slow_frames"] == 6 and at_10["host_holds"][0]["recovered_ms"] == 18.0
    assert at_10["max_ms_outside_holds"] == 15.0
    assert bench.host_holds(slow[:10], probes, 5.0, 4.2, under_ms=10.0)["max_ms_outside_holds"] == 6.0  # 9.99 s
    # Without probes, or with a single core's: no hold of every core, or that core's holds.
    assert bench.host_holds(slow, [], 5.0, 4.2) == {"host_holds": [], "max_ms_outside_holds": 60.0}
    assert [h["held_ms"] for h in bench.host_holds([], probes[1:], 5.0, 4.2)["host_holds"]] == [45.0, 30.0, 100.0]


@pytest.mark.alone
@pytest.mark.slow
def test_bench_live_reports_the_host_holds_and_the_worst_frame_away_from_them(session_bag):
    result = run_cli("bench", "live", "--source", f"replay:{session_bag}", "--duration", "2", "--json",
                     "--no-baseline")
    assert result.returncode == 0, result.stderr
    report = json.loads(result.stdout)
    for key in ("frames", "skipped", "p50_ms", "p99_ms", "max_ms", "rss_mb_start", "rss_mb_end"):
        assert key in report, key
    assert report["frames"] == 200
    holds = report["host_holds"]
    assert isinstance(holds, list)
    brief = {k: report[k] for k in ("p50_ms", "max_ms", "max_ms_outside_holds", "host_holds", "stalls")}
    for h in holds:  # one may have begun as the loop started (the host's last up to ~130 ms)
        assert -0.2 <= h["at_s"] <= 3 and h["held_ms"] > bench.MACHINE_HOLD_MS and h["recovered_ms"] >= 0, brief
    outside = report["max_ms_outside_holds"]
    assert 0 < outside <= report["max_ms"], brief
    if not holds:  # every frame is away from a hold: the worst of them is the run's worst
        assert outside == pytest.approx(report["max_ms"], abs=0.01)
    print("host holds:", holds, "max outside:", outside, "max:", report["max_ms"], "slow frame bound", SLOW_FRAME_MS)
