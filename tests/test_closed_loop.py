"""The closed loop without a patient: the simulated arm's mechanics (it follows the intent, the
robot's impedance holds it back, a force moves it the way it points), the validation's metrics on
series whose answers are known, and a short closed-loop run end to end with live mode in the loop
over Zenoh."""

from __future__ import annotations

import json

import numpy as np
import pytest

from pipeline.models import data, model
from pipeline.models.shoulder import Glenohumeral
from pipeline.reports.guidance_validation import _episode_metrics
from pipeline.robot.closed_loop import Arm, Episode, Patient, episodes

from conftest import run_cli


@pytest.fixture(scope="module")
def gh():
    return Glenohumeral(data.path(model.MODEL_NO_LOAD))


def _run(arm: Arm, seconds: float, force=np.zeros(3)) -> np.ndarray:
    for _ in range(int(seconds * 100)):
        arm.step(np.asarray(force, dtype=float))
    return arm.pose_deg


def test_the_arm_follows_the_intent_short_of_the_robots_impedance_and_yields_to_a_force(gh):
    ep = Episode((30.0, 30.0), (30.0, 90.0), 0.0, 40.0, hold_s=3.0)
    assert ep.move_s == pytest.approx(1.875 * 60 / 40)
    patient = Patient()
    free = _run(Arm(gh, patient, 1.0, ep, 100.0), ep.duration_s)
    held = _run(Arm(gh, patient, 300.0, ep, 100.0), ep.duration_s)
    assert abs(free[1] - 90.0) < 2.0  # a robot of 1 N/m: the patient gets there
    # 300 N/m against the patient's 100 N/m: about a quarter of the way (the sphere bends it).
    assert 35.0 < held[1] < 55.0
    # 10 N along the elevation's downward motion of the elbow lowers the arm by about F / (K_h + K_r).
    arm = Arm(gh, patient, 30.0, ep, 100.0)
    end = _run(arm, ep.duration_s)
    J = gh.elbow_jacobian(np.radians(end))[:, 1]
    pushed = _run(Arm(gh, patient, 30.0, ep, 100.0), ep.duration_s, -10.0 * J / np.linalg.norm(J))
    expected_deg = np.degrees(10.0 / 130.0 / np.linalg.norm(J))
    assert end[1] - pushed[1] == pytest.approx(expected_deg, rel=0.25)


def test_episodes_are_seeded_and_within_their_ranges():
    a, b = episodes(30, 4), episodes(30, 4)
    assert a == b and a != episodes(30, 5)
    for ep in a:
        assert 55 <= ep.start_deg[1] <= 75 and 80 <= ep.target_deg[1] <= 130 and 20 <= ep.peak_speed_deg_s <= 60
        want, rate = ep.intent(ep.lead_s + ep.move_s / 2)
        assert np.hypot(*rate) == pytest.approx(ep.peak_speed_deg_s, rel=1e-9)  # the peak, mid-way


def _series(t, strain, zone, theta=1.0):
    return {"t": t, "strain": strain[:, None], "zone": zone[:, None], "se": np.linspace(30, 80, len(t)),
            "thresholds": np.array([theta]), "horizon_s": 1.0}


def test_the_metrics_count_crossings_time_ahead_false_warnings_and_time_over():
    t = np.arange(0, 6, 0.01)
    strain = np.where((t > 2.0) & (t < 2.5), 1.2, 0.5)  # over from 2.01 to 2.49 s
    zone = np.zeros_like(t)
    zone[(t >= 1.6) & (t <= 2.0)] = 1  # warned 0.4 s ahead
    zone[strain > 1.0] = 2
    zone[(t >= 4.0) & (t < 4.1)] = 1  # a warning no crossing follows: 10 frames
    m = _episode_metrics(_series(t, strain, zone))
    assert m["crossings"] == 1 and m["warned_ahead_ms"] == [pytest.approx(410.0)]
    assert m["false_warning_frames"] == 10
    assert m["time_over_s"] == pytest.approx(0.49, abs=0.011) and m["peak_over_pp"] == pytest.approx(0.2)
    assert m["target_safe"] and m["elevation_gain_deg"] == pytest.approx(50.0)
    # Unwarned: 0 ms ahead; over at the end: the target is not safe.
    zone2 = np.where(strain > 1.0, 2.0, 0.0)
    strain3 = np.where(t > 5.8, 1.5, 0.5)
    assert _episode_metrics(_series(t, strain, zone2))["warned_ahead_ms"] == [0.0]
    assert not _episode_metrics(_series(t, strain3, np.where(strain3 > 1, 2.0, 0.0)))["target_safe"]


@pytest.mark.regression
@pytest.mark.alone  # a robot process on its own cycle clock and live at its pace: beside other tests both fall behind
def test_a_short_closed_loop_runs_live_in_the_loop_and_the_robot_applies_what_it_is_sent(tmp_path):
    """Two episodes with guidance off and wrench: each mode's live recording and the robot's
    index; the robot applied a force only when sent one, no more than the profile allows (8 N
    here, not its default 10); the
    validation measures every quantity and says which bound is not met (exit 1)."""
    out = tmp_path / "loop"
    result = run_cli("simulate", "closed-loop", "--episodes", "2", "--seed", "3", "--mode", "off", "--mode", "wrench",
                     "--threshold", "1.4", "--warning-margin", "0.2", "--max-force", "8", "--out", str(out))
    assert result.returncode == 0, result.stderr
    for f in ("closed-loop.json", "off.mcap", "wrench.mcap", "off.episodes.json", "wrench.episodes.json"):
        assert (out / f).is_file(), f
    applied = {m: [e["max_applied_n"] for e in json.loads((out / f"{m}.episodes.json").read_text())["episodes"]]
               for m in ("off", "wrench")}
    assert max(applied["off"]) == 0 and 1.0 < max(applied["wrench"]) <= 8.0 + 1e-9
    assert json.loads((out / "closed-loop.json").read_text())["max_force_n"] == 8.0
    result = run_cli("validate", "guidance", str(out), "--json")
    assert result.returncode == 1, result.stderr  # 2 episodes: the bound of 20 is not met, at least
    report = json.loads(result.stdout)
    assert report["criteria"]["episodes >= 20"] == {"value": 2, "met": False}
    off = report["modes"]["off"]
    assert off["crossings"] >= 1 and off["time_over_s"] > 0 and 0 <= off["warned_fraction"] <= 1
    assert 0 <= off["false_warning_fraction"] <= 1
    assert report["modes"]["wrench"]["time_over_s"] < 0.5 * off["time_over_s"]  # the force held the arm back
    # The off run's guidance again over its own inputs: with the recorded settings it warns as it
    # did; with a wider margin (and the recorded thresholds kept under it) on more frames.
    same = json.loads(run_cli("validate", "guidance", str(out), "--set", "guidance.renew_hz=50", "--json").stdout)
    assert same["replayed"] == {"settings": ["guidance.renew_hz=50"], "modes": ["off"]}
    assert same["modes"] == {"off": off} and same["criteria"]["reductions.time_over_s >= 0.8"]["met"] is None
    wider = json.loads(run_cli("validate", "guidance", str(out), "--set", "safety.warning_margin_pp=0.6", "--json").stdout)
    assert wider["modes"]["off"]["crossings"] == off["crossings"]  # still the 1.4 % threshold
    w = wider["modes"]["off"]
    assert w["warned_ahead_ms_p5"] > off["warned_ahead_ms_p5"] and w["false_warning_fraction"] > off["false_warning_fraction"]
