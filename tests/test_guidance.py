"""The guidance kernel and stage: margins and zones against the thresholds, the time to a
threshold against a fine walk along the same velocity, the way back against the maps' own unsafe
poses, and the restoring force's bound, ramp, direction and return to zero."""

import json

import numpy as np
import pytest

from pipeline import catalogue
from pipeline.kernels import guidance
from pipeline.kernels.maps import map_layer
from pipeline.models import data, strain_tables
from pipeline.models.shoulder import Glenohumeral
from pipeline.recording import Recording
from pipeline.runner import run as runner
from pipeline.safety import Safety
from stages import guidance as guidance_stage

from conftest import run_cli

MODEL = "model/TSM_subject_noWeight.osim"
N = len(catalogue.RC_ELEMENTS)


@pytest.fixture(scope="module")
def tables():
    return strain_tables.load_or_build(data.path(MODEL))[0]


@pytest.fixture(scope="module")
def joint():
    return Glenohumeral(data.path(MODEL))


@pytest.fixture(scope="module")
def elbow_at(joint):
    arm = joint.elbow_in_humerus - joint.gh_in_humerus
    return lambda q: joint.humerus_rotation(q) @ arm


@pytest.fixture(scope="module")
def elbow_motion(joint):
    return joint.elbow_jacobian


def test_the_elbows_motion_is_that_of_opensims_own_elbow_centre(joint):
    """The joint's analytic Jacobian against central differences of the elbow centre as OpenSim
    places it in ground (the model realised at each pose, not our chain)."""
    rng = np.random.default_rng(5)
    elbow = joint.elbow_in_humerus
    h = 1e-6
    for q in rng.uniform(joint.ranges[:, 0], joint.ranges[:, 1], size=(8, 3)):
        expected = np.empty((3, 3))
        for i in range(3):
            up, down = q.copy(), q.copy()
            up[i] += h
            down[i] -= h
            at = []
            for x in (up, down):
                for c, v in zip(joint.coords, x):
                    c.setValue(joint.state, float(v), False)
                joint.model.realizePosition(joint.state)
                at.append(joint._station_in_ground(elbow))
            expected[:, i] = (at[0] - at[1]) / (2 * h)
        got = joint.elbow_jacobian(q)
        assert np.abs(got - expected).max() < 1e-7 * max(1.0, np.abs(expected).max()), q
        assert np.abs(expected).max() > 0.05  # a 0.3 m arm moves by cm per rad


def test_renewals_alternate_and_count_down_between_them(tables, elbow_motion):
    """At 200 Hz with renew_hz 50 each frame after the first renews one part in turn; the time to
    threshold between renewals is the last prediction less the time since; with renew_hz at half
    the rate or more, every frame renews one part, and a prediction renewed at the same pose and
    velocity is the first one again."""
    a = np.full(N, 0.2)
    pose, velocity = np.array([30.0, 40.0, 10.0]), np.array([5.0, 40.0, 0.0])
    now = _strain(tables, pose, a)[0]
    theta = tuple(now + 0.3)
    slow = guidance.Guide(tables, "repaired", elbow_motion, guidance.Params(renew_hz=50.0), _profile(theta))
    first = slow.step(0.0, pose, velocity, a, now).time_to_threshold.copy()
    assert np.isfinite(first).any() and np.isfinite(slow.contour).all()
    predicted_at, contour_at = [], []
    for k in range(1, 9):
        before = (slow.predicted_s, slow.contour)
        out = slow.step(k * 0.005, pose, velocity, a, now)
        if slow.predicted_s != before[0]:
            predicted_at.append(k)
        if slow.contour is not before[1]:
            contour_at.append(k)
        if k == 1:  # not renewed: counted down
            assert np.allclose(out.time_to_threshold[np.isfinite(first)], np.maximum(first - 0.005, 0)[np.isfinite(first)])
    assert contour_at == [2, 6] and predicted_at == [4, 8]  # the first frame did both
    fast = guidance.Guide(tables, "repaired", elbow_motion, guidance.Params(renew_hz=1000.0), _profile(theta))
    for k in range(2):
        fast.step(k * 0.005, pose, velocity, a, now)
    again = fast.step(0.01, pose, velocity, a, now).time_to_threshold
    assert fast.predicted_s == 0.01
    assert np.allclose(again, first, equal_nan=True)  # the same pose and velocity: predicted afresh


def _profile(theta, **settings):
    """A safety profile with each element's own threshold (%)."""
    return Safety(thresholds_pct=tuple(zip(catalogue.RC_ELEMENTS, map(float, theta))), **settings)


def _strain(tables, pose, a):
    lmt = tables.lengths(np.atleast_2d(pose), "repaired")
    return tables.strain_of(np.broadcast_to(np.arange(N), lmt.shape), lmt, np.broadcast_to(a, lmt.shape))


def test_margin_zone_and_time_to_threshold_against_a_fine_walk(tables, elbow_motion):
    a = np.full(N, 0.2)
    pose, velocity = np.array([30.0, 40.0, 10.0]), np.array([5.0, 40.0, 0.0])  # elevating at 40 deg/s
    now = _strain(tables, pose, a)[0]
    # Each element's threshold a little above its strain now, so that some are reached ahead.
    ahead = _strain(tables, pose + 0.6 * velocity, a)[0]
    theta = np.where(ahead > now + 0.05, (now + ahead) / 2, now + 3.0)
    p = guidance.Params(horizon_steps=10)
    out = guidance.Guide(tables, "repaired", elbow_motion, p, _profile(theta, warning_margin_pp=0.01, horizon_s=1.0)).step(
        0.0, pose, velocity, a, now)
    assert np.allclose(out.margin, theta - now)
    fine_t = np.linspace(0, 1.0, 2001)
    walk = _strain(tables, pose + fine_t[:, None] * velocity, a)  # (2001, 8)
    for e in range(N):
        over = np.nonzero(walk[:, e] > theta[e])[0]
        if len(over):
            # Within the horizon: the kernel's instant within its step's linear interpolation.
            assert abs(out.time_to_threshold[e] - fine_t[over[0]]) < 0.03, e
            assert out.zone[e] == guidance.WARNING
        else:
            assert np.isnan(out.time_to_threshold[e]) and out.zone[e] == guidance.SAFE, e
    assert np.isfinite(out.time_to_threshold).sum() >= 2  # the walk reaches some thresholds, not all
    assert np.isnan(out.time_to_threshold).sum() >= 1
    # Over a threshold now: time 0 and zone over.
    over = guidance.Guide(tables, "repaired", elbow_motion, guidance.Params(), _profile(now - 0.1)).step(
        0.0, pose, velocity, a, now)
    assert (over.zone == guidance.OVER).all() and (over.time_to_threshold == 0).all() and (over.margin < 0).all()


def test_the_way_back_is_on_the_maps_own_threshold_contour(tables, elbow_motion):
    rng = np.random.default_rng(3)
    checked = 0
    for _ in range(40):
        a = rng.uniform(0.02, 0.5, N)
        pose = np.array([rng.uniform(0, 120), rng.uniform(20, 120), rng.uniform(-40, 40)])
        now = _strain(tables, pose, a)[0]
        theta = np.full(N, 50.0)  # one element's threshold near its strain here: its contour is near
        theta[rng.integers(N)] = now.max() + rng.uniform(-0.3, 0.3)
        out = guidance.Guide(tables, "repaired", elbow_motion, guidance.Params(), _profile(theta)).step(
            0.0, pose, np.zeros(3), a, now)
        if not np.isfinite(out.way_back[6]):
            continue
        assert out.way_back[9] == 0.0 and np.array_equal(out.way_back[:3], out.way_back[6:9])  # no path behind
        # The maps' own unsafe mask at this layer (their interpolation of the map, not ours).
        maps = np.empty((N + 1, len(tables.pe), len(tables.se)), dtype=np.float32)
        unsafe = np.empty((len(tables.pe), len(tables.se)))
        map_layer(tables, pose[2], a, "repaired", theta, maps, unsafe)
        target = out.way_back[6:8]
        i = np.searchsorted(tables.pe, target[0]) - 1
        j = np.searchsorted(tables.se, target[1]) - 1
        cell = unsafe[max(i, 0):i + 2, max(j, 0):j + 2] > 0
        assert cell.any() and not cell.all(), (pose, target)  # a safe and an unsafe node around it
        # No node of the other side is nearer than the contour point (up to a grid step).
        inside = out.zone.max() == guidance.OVER
        pe, se = np.meshgrid(tables.pe, tables.se, indexing="ij")
        other = (unsafe == 0) if inside else (unsafe > 0)
        d_other = np.sqrt((pe[other] - pose[0]) ** 2 + (se[other] - pose[1]) ** 2).min()
        assert out.way_back[8] <= d_other + 1e-9
        assert abs(out.way_back[8] - np.hypot(*(target - pose[:2]))) < 1e-9
        assert abs(np.hypot(*out.way_back[3:5]) - 1) < 1e-9
        checked += 1
    assert checked >= 20


def test_the_restoring_force_is_bounded_ramped_points_back_and_returns_to_zero(tables, elbow_at, elbow_motion):
    a = np.full(N, 0.15)
    pose = np.array([40.0, 100.0, 0.0])
    now = _strain(tables, pose, a)[0]
    theta = np.full(N, 50.0)
    worst = int(np.argmax(now))
    theta[worst] = now[worst] - 0.1  # over: the full level
    p, profile = guidance.Params(ramp_s=0.2), _profile(theta, max_force_n=8.0)
    g = guidance.Guide(tables, "repaired", elbow_motion, p, profile)
    dt, forces = 0.005, []
    for k in range(100):
        forces.append(g.step(k * dt, pose, np.zeros(3), a, now).force.copy())
    f = np.array(forces)
    norm = np.linalg.norm(f, axis=1)
    assert norm[0] == 0 and norm.max() <= profile.max_force_n + 1e-12
    steps = np.linalg.norm(np.diff(f, axis=0), axis=1)
    assert steps.max() <= profile.max_force_n / p.ramp_s * dt + 1e-9
    assert abs(norm[-1] - profile.max_force_n) < 1e-9  # full force after the ramp
    # The force moves the elbow the way back: towards the contour, where strain falls.
    direction = g.out.way_back[3:5]
    q = np.radians(pose)
    move = elbow_at(q + np.radians(np.r_[direction, 0.0]) * 1e-3) - elbow_at(q)
    assert f[-1] @ move > 0
    back = pose + np.r_[direction, 0.0] * (g.out.way_back[2] + 2.0)
    assert _strain(tables, back, a)[0][worst] < theta[worst] < now[worst]
    # Safe again: exactly zero within ramp_s; frames without activations ramp it down too.
    g.thresholds = np.full(N, 50.0)
    after = [np.linalg.norm(g.step(0.5 + k * dt, pose, np.zeros(3), a, now).force) for k in range(1, 60)]
    assert after[int(0.2 / dt)] == 0.0 and max(after) < profile.max_force_n
    g.thresholds = np.asarray(profile.per_element())
    for k in range(60):
        g.step(1.0 + k * dt, pose, np.zeros(3), a, now)
    none = g.step(1.3 + dt, pose, np.zeros(3), np.full(N, np.nan), now)
    assert np.isnan(none.margin).all() and np.isnan(none.zone).all()
    assert np.linalg.norm(none.force) < profile.max_force_n


def test_rising_activations_are_carried_along_the_horizon(tables, elbow_motion):
    """The arm still, every activation rising at 0.4/s: the time to threshold is when the strain at
    this pose and the activations then reaches it (a fine walk), within the renewals' 20 ms; with
    the activations held (activation_rate_s 0) a still arm reaches no threshold."""
    pose, rate = np.array([40.0, 80.0, 0.0]), np.full(N, 0.4)
    a0, dt, frames = np.full(N, 0.1), 0.005, 80  # 0.4 s: the smoothing (50 ms) settled
    end = a0 + rate * (frames - 1) * dt
    ahead = _strain(tables, pose, end + 0.3 * rate)[0]
    now = _strain(tables, pose, end)[0]
    theta = (now + ahead) / 2  # reached about 0.15 s after the last frame
    assert (ahead > now + 0.02).all()
    guides = {s: guidance.Guide(tables, "repaired", elbow_motion, guidance.Params(activation_rate_s=s),
                                _profile(theta, warning_margin_pp=0.001)) for s in (0.05, 0.0)}
    for k in range(frames):
        a = a0 + rate * k * dt
        strain = _strain(tables, pose, a)[0]
        outs = {s: g.step(k * dt, pose, np.zeros(3), a, strain) for s, g in guides.items()}
    fine_t = np.linspace(0, 1.0, 4001)
    walk = np.array([_strain(tables, pose, end + t * rate)[0] for t in fine_t])
    for e in range(N):
        expected = fine_t[np.nonzero(walk[:, e] > theta[e])[0][0]]
        assert abs(outs[0.05].time_to_threshold[e] - expected) < 0.02, (e, outs[0.05].time_to_threshold[e], expected)
        assert outs[0.05].zone[e] == guidance.WARNING
    assert np.isnan(outs[0.0].time_to_threshold).all() and (outs[0.0].zone == guidance.SAFE).all()


def test_over_everywhere_the_force_goes_back_along_the_path_and_holds_until_safe(tables, elbow_at, elbow_motion):
    """Over at every pose of the layer at these activations (no contour): the way back is the
    path's last safe pose, and the force points there; just under the threshold again the level
    stays 1 (no settling at the threshold); safe, the force is back to zero within ramp_s."""
    safe_pose, pose = np.array([30.0, 50.0, 0.0]), np.array([35.0, 100.0, 0.0])
    low, high = np.full(N, 0.01), np.full(N, 0.8)
    layer = tables.layer_lengths(0.0, "repaired")  # (8, n_pe, n_se)
    lowest = np.array([tables.strain_of(np.full(layer[e].size, e), layer[e].ravel(), np.full(layer[e].size, 0.8)).min()
                       for e in range(N)])
    calm = _strain(tables, safe_pose, low)[0]
    e = int(np.argmax(lowest - calm))  # the element most over everywhere at 0.8 and least at rest
    theta = np.full(N, 50.0)
    theta[e] = lowest[e] - 0.1
    assert calm[e] < theta[e] - 0.5
    p, profile = guidance.Params(ramp_s=0.1, activation_rate_s=0.0), _profile(theta, max_force_n=6.0, warning_margin_pp=0.3)
    g = guidance.Guide(tables, "repaired", elbow_motion, p, profile)
    dt, t = 0.005, 0.0
    for _ in range(10):
        g.step(t, safe_pose, np.zeros(3), low, calm)
        t += dt
    assert g.out.way_back[5] == 0.0 and np.linalg.norm(g.out.force) == 0.0
    over = _strain(tables, pose, high)[0]
    for _ in range(40):
        out = g.step(t, pose, np.zeros(3), high, over)
        t += dt
    assert out.zone[e] == guidance.OVER and len(g.contour) == 0 and np.isnan(out.way_back[6:9]).all()
    assert out.way_back[9] == 1.0 and np.allclose(out.way_back[:2], safe_pose[:2]) and abs(out.way_back[2] - np.hypot(*(safe_pose - pose)[:2])) < 1e-9
    q = np.radians(pose)
    move = elbow_at(q + np.radians(np.r_[out.way_back[3:5], 0.0]) * 1e-3) - elbow_at(q)
    assert abs(np.linalg.norm(out.force) - 6.0) < 1e-9 and out.force @ move / np.linalg.norm(move) > 0.999 * 6.0
    # Just under the threshold (within the warning margin, no time to it: still): held at 1.
    near = over.copy()
    near[e] = theta[e] - 0.1
    for _ in range(10):
        out = g.step(t, pose, np.zeros(3), high, near)
        t += dt
    assert out.zone[e] == guidance.WARNING and out.way_back[5] == 1.0 and abs(np.linalg.norm(out.force) - 6.0) < 1e-9
    # Safe: zero within ramp_s, and the hold released (a warning now has its own level).
    after = []
    for _ in range(30):
        after.append(np.linalg.norm(g.step(t, safe_pose, np.zeros(3), low, calm).force))
        t += dt
    assert after[int(0.1 / dt)] == 0.0 and not g.holding
    near_again = calm.copy()
    near_again[e] = theta[e] - 0.15
    assert g.step(t, safe_pose, np.zeros(3), low, near_again).way_back[5] == pytest.approx(0.5)


def test_with_a_safe_pose_behind_the_way_back_is_the_path_and_the_contour_is_kept_beside_it(tables, elbow_motion):
    """Over at a pose whose map has a contour, after a safe pose: the target is the path's (the
    safe pose, from_path 1), the contour's nearest point is in its own columns, and a restart
    (a gap in the stream) forgets the path but not the strains seen."""
    a = np.full(N, 0.2)
    pose_a, pose_b = np.array([60.0, 40.0, 0.0]), np.array([10.0, 110.0, 0.0])
    at_a, at_b = _strain(tables, pose_a, a)[0], _strain(tables, pose_b, a)[0]
    worst = int(np.argmax(at_b - at_a))  # Subscapularis_M: 1.1 pp more at pose_b
    theta = np.full(N, 50.0)
    theta[worst] = at_b[worst] - 0.1
    assert at_a[worst] < theta[worst] - 0.2
    g = guidance.Guide(tables, "repaired", elbow_motion, guidance.Params(), _profile(theta, warning_margin_pp=0.05),
                       max_gap_s=0.05)
    g.step(0.0, pose_a, np.zeros(3), a, at_a)
    for k in range(1, 6):
        out = g.step(k * 0.005, pose_b, np.zeros(3), a, at_b)
    assert out.zone[worst] == guidance.OVER and len(g.contour) > 0
    assert out.way_back[9] == 1.0 and np.array_equal(out.way_back[:2], pose_a[:2])
    assert np.allclose(out.way_back[3:5], (pose_a - pose_b)[:2] / np.hypot(*(pose_a - pose_b)[:2]))
    assert np.isfinite(out.way_back[6:9]).all() and out.way_back[8] < out.way_back[2]  # the contour is nearer
    seen = g.seen.copy()
    out = g.step(0.2, pose_b, np.zeros(3), a, at_b)  # 175 ms after the last frame: a restart
    assert out.way_back[9] == 0.0 and np.array_equal(out.way_back[:3], out.way_back[6:9])
    assert np.array_equal(g.seen, seen) and np.isfinite(seen).sum() == 2 * N  # two nodes seen, kept
    g.forget()
    assert np.isneginf(g.seen).all()


def test_the_stage_over_a_trial_follows_its_strain(processed_abd01, tmp_path):
    """Offline over ABD01 (strain up to 1.8 %) with thresholds of 1.5 %: zones follow the strain
    channel, the force stays within its bound and its ramp, and is zero after ramp_s of safety."""
    import shutil
    path = shutil.copy(processed_abd01.path, tmp_path / "ABD01.mcap")
    stage = runner.apply_overrides([guidance_stage.STAGE], ["safety.threshold_pct=1.5", "safety.max_force_n=6",
                                                            "guidance.ramp_s=0.2"])[0]
    rec = runner.run_stage(Recording.open(path), stage)
    strain = rec.read(catalogue.TENDON_STRAIN.topic).values
    zone = rec.read(catalogue.GUIDANCE_ZONE.topic)
    force = rec.read(catalogue.GUIDANCE_FORCE.topic)
    assert json.loads(zone.attrs["threshold_pct"]) == [1.5] * N
    assert ((zone.values == guidance.OVER) == (strain > 1.5)).all()
    assert (zone.values == guidance.OVER).sum() > 50 and (zone.values == guidance.SAFE).sum() > 50
    norm = np.linalg.norm(force.values, axis=1)
    assert norm.max() <= 6 + 1e-12 and norm.max() > 5
    dt = np.diff(force.time)
    assert (np.linalg.norm(np.diff(force.values, axis=0), axis=1) <= 6 / 0.2 * dt + 1e-9).all()
    safe = (zone.values == guidance.SAFE).all(axis=1)
    run = 0
    for k in range(len(safe)):
        run = run + 1 if safe[k] else 0
        if run > 21:  # 0.2 s at 100 Hz: the ramp is over
            assert norm[k] == 0, k


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    from conftest import simulated_session

    return simulated_session(tmp_path_factory.mktemp("guidance-session"), 4.0)


@pytest.mark.slow
def test_bench_guidance_runs_live_without_and_with_the_stage(session):
    from conftest import run_cli

    _, rec_path = session
    result = run_cli("bench", "guidance", "--source", f"replay:{rec_path}", "--duration", "2", "--rate", "2", "--json")
    assert result.returncode == 0, result.stderr
    report = json.loads(result.stdout)
    without, with_ = report["without"][0], report["with"][0]
    assert without["frames"] == with_["frames"] == 200
    assert "guidance" in with_["phases_p99_ms"] and "guidance" not in without["phases_p99_ms"]
    assert 0 < report["guidance_phase_p50_ms"] <= report["guidance_phase_p99_ms"] == with_["phases_p99_ms"]["guidance"]
    assert report["added_ms"]["p99_ms"] == pytest.approx(with_["p99_ms"] - without["p99_ms"])


@pytest.mark.slow
def test_live_records_the_guidance_the_offline_stage_gives_on_its_own_inputs(session, tmp_path, monkeypatch):
    """A live replay records the five guidance channels; the offline stage over live's own inputs
    gives them again to 1e-9 (`validate replay`), and not with another ramp; over the raw
    channels, through the offline chain, it agrees as far as its inputs do (live solves its
    muscles from matrices built ahead, so activations and strain differ by about 1e-4)."""
    from pipeline.live import replay
    from pipeline.live.engine import LiveParams
    from pipeline.live.main import run_live
    from pipeline.runner.run import apply_overrides
    from stages import registry

    bag, _ = session
    out = tmp_path / "live.mcap"
    thresholds = "0.9"  # every element's; the simulated abduction's strains: 0.2-1.3 % (p5-p95)
    summary = run_live(f"replay:{bag}", record=out, rate=2.0, live=LiveParams(max_lag_ms=1e9, queue_frames=100_000),
                       stage_params=_live_stages([f"safety.threshold_pct={thresholds}"]))
    assert summary.skipped == 0
    result = run_cli("validate", "replay", str(out), "--json")
    assert result.returncode == 0, result.stderr
    report = json.loads(result.stdout)
    assert report["met"] and report["max_abs_difference"] <= 1e-9 and report["only_one_has"] == 0, report
    assert all(c["values_compared"] > 100 for c in report["channels"].values()), report
    recorded = replay._recorded_params
    monkeypatch.setattr(replay, "_recorded_params",
                        lambda rec: {**recorded(rec), "guidance": {**recorded(rec)["guidance"], "ramp_s": 0.1}})
    other = replay.guidance(str(out))["channels"]
    assert other[catalogue.GUIDANCE_FORCE.live.topic]["max_abs_difference"] > 0.1
    assert other[catalogue.GUIDANCE_MARGIN.live.topic]["max_abs_difference"] <= 1e-9  # the ramp moves only the force
    settings = {"kinematics.method": "kalman", "forces.method": "kalman", "strain.method": "tables",
                "safety.threshold_pct": thresholds}
    runner.run(out, apply_overrides(registry(), [f"{k}={v}" for k, v in settings.items()]))
    rec = Recording.open(out)
    for spec in (catalogue.GUIDANCE_MARGIN, catalogue.GUIDANCE_ZONE, catalogue.GUIDANCE_TIME_TO_THRESHOLD,
                 catalogue.GUIDANCE_WAY_BACK, catalogue.GUIDANCE_FORCE):
        live, offline = rec.read(spec.live.topic), rec.read(spec.topic)
        assert live.names == offline.names and np.array_equal(live.log_time_ns, offline.log_time_ns), spec.topic
    live_m, off_m = rec.read(catalogue.GUIDANCE_MARGIN.live.topic), rec.read(catalogue.GUIDANCE_MARGIN.topic)
    assert np.abs(live_m.values - off_m.values).max() < 1e-2
    zone = rec.read(catalogue.GUIDANCE_ZONE.live.topic).values
    assert (zone == guidance.OVER).any() and (zone != guidance.OVER).any()
    force = np.linalg.norm(rec.read(catalogue.GUIDANCE_FORCE.live.topic).values, axis=1)
    assert 0 < force.max() <= Safety().max_force_n + 1e-12


def _live_stages(settings):
    from pipeline.cli.live import live_settings

    return live_settings(settings, ("guidance",))[1]


def test_live_runs_the_guidance_only_when_asked():
    from pipeline.errors import PipelineError
    from pipeline.live.engine import LiveStages

    assert "guidance" not in [s.name for s in LiveStages.default().stages]
    names = [s.name for s in LiveStages.default(("guidance",)).stages]
    assert names[-2:] == ["guidance", "maps"] or names[-1] == "guidance"
    with pytest.raises(PipelineError, match="no opt-in live stage 'rmr'"):
        LiveStages.default(("rmr",))
