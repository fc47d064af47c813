"""Shoulder calibration: the GH centre from a calibration movement (a robust sphere fit of the
elbow positions), its refusals and warnings, and the session TOML it writes."""

import json
import math

import numpy as np
import pytest

from pipeline.errors import PipelineError
from pipeline.sources import calibration
from pipeline.robot import messages
from pipeline.robot.session import Session

from conftest import assert_one_line_error, run_cli

CENTER = (-0.78, 0.04, 0.53)


def _movement(center, seconds=20.0, rate_hz=100.0, elevation=(30.0, 70.0), plane=(0.0, 90.0), axial=-30.0):
    """Joint angles of an arm swung about ``center`` (base frame): shoulder elevation and plane of
    elevation swept together (two planes), the brace following the elbow. Returns (session, q)."""
    from pipeline.models.shoulder import rotation_x

    session = Session(shoulder_in_base=tuple(center))
    n = int(seconds * rate_hz) + 1
    t = np.arange(n) / rate_hz
    se = np.radians(elevation[0] + (elevation[1] - elevation[0]) * 0.5 * (1 - np.cos(2 * math.pi * t / (seconds / 2))))
    pe = np.radians(plane[0] + (plane[1] - plane[0]) * 0.5 * (1 - np.cos(2 * math.pi * t / seconds)))
    ar = math.radians(axial)
    arm = session.arm
    q, out = None, np.empty((n, 7))
    for i in range(n):
        # Y-X-Y rotation (plane, elevation, axial) as the model's GH joint; humerus along -y.
        R = _rot_y(pe[i]) @ rotation_x(math.degrees(-se[i])) @ _rot_y(ar - pe[i])
        elbow_s = R @ np.array([0.0, -0.3, 0.0])
        p, Rf = session.flange_from_humerus(R, elbow_s)
        if q is None:
            q = arm.inverse_from_scratch(p, Rf)
        else:
            q, ok = arm.inverse(p, Rf, q)
            assert ok, f"unreachable at t = {t[i]:.2f} s"
        out[i] = q
    return session, out


def _rot_y(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _calibration_bag(path, q, rate_hz=100.0, noise_rad=2e-5, seed=1):
    """A bag as the stack records it: joint_states and a fri-1 LBRState (external torques 0)."""
    from mcap_ros2.writer import Writer

    rng = np.random.default_rng(seed)
    qm = q + rng.normal(scale=noise_rad, size=q.shape)
    with open(path, "wb") as f:
        w = Writer(f)
        js = w.register_msgdef(messages.JOINT_STATE, messages.definition(messages.JOINT_STATE))
        ls = w.register_msgdef(messages.LBR_STATE, messages.definition(messages.LBR_STATE, "fri-1"))
        for i, row in enumerate(qm):
            t_ns = 10**18 + int(round(i * 1e9 / rate_hz))
            stamp = {"sec": t_ns // 10**9, "nanosec": t_ns % 10**9}
            w.write_message("/lbr/joint_states", js, {"header": {"stamp": stamp, "frame_id": ""},
                            "name": [f"lbr_A{k + 1}" for k in range(7)], "position": row.tolist(),
                            "velocity": [0.0] * 7, "effort": [0.0] * 7}, log_time=t_ns, publish_time=t_ns, sequence=i)
            w.write_message("/lbr/state", ls, {"sample_time": 1 / rate_hz, "measured_joint_position": row.tolist(),
                            "commanded_joint_position": row.tolist(), "external_torque": [0.0] * 7},
                            log_time=t_ns, publish_time=t_ns, sequence=i)
        w.finish()
    return path


def test_sphere_fit_recovers_centre_and_resists_outliers():
    rng = np.random.default_rng(0)
    c, r = np.array(CENTER), 0.33
    u = rng.normal(size=(800, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    u = u[u[:, 2] < -0.3]  # a cap below the shoulder, not a whole sphere
    pts = c + r * u + rng.normal(scale=0.5e-3, size=u.shape)
    pts[::25] += 0.02  # every 25th sample 20 mm off (a slipping brace)
    fit = calibration.fit_sphere(pts)
    assert np.linalg.norm(fit.center_m - c) < 1.5e-3 and abs(fit.radius_m - r) < 1.5e-3
    assert fit.angle_range_deg > 90
    # The algebraic start alone is pulled by the outliers: the robust refinement is what helps.
    c0, _ = calibration._algebraic(pts)
    assert np.linalg.norm(c0 - c) > 2 * np.linalg.norm(fit.center_m - c)


def test_a_single_plane_or_a_small_cap_is_warned_or_refused():
    c = np.array(CENTER)
    a = np.radians(np.linspace(-40, 40, 400))
    circle = c + 0.3 * np.column_stack([np.sin(a), np.zeros_like(a), -np.cos(a)])
    circle += np.random.default_rng(2).normal(scale=0.3e-3, size=circle.shape)
    fit = calibration.fit_sphere(circle)
    assert fit.warnings and "uncertain" in fit.warnings[0]
    u = np.column_stack([np.tan(a / 6), np.tan(a / 8), -np.ones_like(a)])  # a cap of +-6.7 x +-5 deg
    small = c + 0.3 * u / np.linalg.norm(u, axis=1, keepdims=True)
    small += np.random.default_rng(3).normal(scale=0.05e-3, size=small.shape)
    with pytest.raises(PipelineError, match=r"spans 1\d\.\d deg.*under 20 deg"):
        calibration.fit_sphere(small)


@pytest.mark.slow
def test_calibrate_shoulder_recovers_the_centre_from_a_20_s_movement(tmp_path):
    session, q = _movement(CENTER)
    bag = _calibration_bag(tmp_path / "cal.mcap", q)
    result = run_cli("calibrate", "shoulder", str(bag), "--json")
    assert result.returncode == 0, result.stderr
    report = json.loads(result.stdout)
    assert np.linalg.norm(np.array(report["center_m"]) - CENTER) < 5e-3
    assert report["residual_mm"] < 0.5 and 40 < report["angle_range_deg"] < 120
    assert set(report) >= {"center_m", "radius_m", "residual_mm", "angle_range_deg"}
    # --out: the config's other settings kept, shoulder_in_base replaced.
    config = tmp_path / "s.toml"
    config.write_text('# lab 2\nload = "2kg"\nshoulder_in_base = [-0.9, 0.0,\n  0.62]\nmax_gap_s = 0.08\n')
    out = tmp_path / "calibrated.toml"
    result = run_cli("calibrate", "shoulder", str(bag), "--config", str(config), "--out", str(out))
    assert result.returncode == 0, result.stderr
    written = Session.from_toml(out)
    assert written.load == "2kg" and written.max_gap_s == 0.08 and "# lab 2" in out.read_text()
    assert np.linalg.norm(np.array(written.shoulder_in_base) - CENTER) < 5e-3


def test_calibrate_shoulder_refuses_a_small_movement(tmp_path):
    _, q = _movement(CENTER, seconds=6.0, elevation=(40.0, 48.0), plane=(30.0, 38.0))
    bag = _calibration_bag(tmp_path / "small.mcap", q)
    assert_one_line_error(run_cli("calibrate", "shoulder", str(bag)), "small.mcap", "under 20 deg", "swing the arm further")


@pytest.mark.regression  # 8-20 s: make regression, to keep make test under 10 minutes
def test_the_simulators_calibration_movement_gives_back_its_centre(tmp_path):
    """`pipeline simulate calibration` (20 s, default noise, a rosbag2 folder) -> within 5 mm; its
    12 deg movement is refused."""
    center = (-0.82, 0.03, 0.57)
    bag = tmp_path / "cal"
    result = run_cli("simulate", "calibration", f"--center={','.join(map(str, center))}", "--split-s", "8",
                     "--out", str(bag))
    assert result.returncode == 0, result.stderr
    result = run_cli("calibrate", "shoulder", str(bag), "--json", "--out", str(tmp_path / "s.toml"))
    assert result.returncode == 0, result.stderr
    report = json.loads(result.stdout)
    assert np.linalg.norm(np.array(report["center_m"]) - center) < 5e-3, report
    assert report["angle_range_deg"] > 20 and not report["warnings"]
    assert np.allclose(Session.from_toml(tmp_path / "s.toml").shoulder_in_base, center, atol=5e-3)
    small = tmp_path / "small.mcap"
    assert run_cli("simulate", "calibration", f"--center={','.join(map(str, center))}", "--range-deg", "12",
                   "--out", str(small)).returncode == 0
    assert_one_line_error(run_cli("calibrate", "shoulder", str(small)), "small.mcap", "under 20 deg")
