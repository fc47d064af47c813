"""The low-delay estimator (pipeline/kernels/kalman.py) and its use by the kinematics and forces stages."""

from __future__ import annotations

import json

import numpy as np
import pytest

from pipeline.kernels import kalman
from pipeline.errors import PipelineError
from pipeline.robot.session import Session

from conftest import run_cli, simulated_session


def test_the_steady_gain_is_where_the_kalman_recursion_converges():
    # The covariance recursion of the time-varying filter, run long enough, ends at the gain the
    # Riccati equation gives directly.
    order, dt, noise, psd = 2, 0.01, 5e-5, 0.1
    F, Q = kalman.transition(order, dt), kalman.process_covariance(order, dt, psd)
    H = np.array([[1.0, 0.0, 0.0]])
    P = np.eye(3)
    for _ in range(20000):
        P = F @ P @ F.T + Q
        K = P @ H.T / (H @ P @ H.T + noise ** 2)
        P = (np.eye(3) - K @ H) @ P
    assert np.allclose(kalman.steady_gain(order, dt, noise, psd), K[:, 0], rtol=1e-6)


def test_process_covariance_of_white_jerk():
    # The textbook discretisation of white jerk (q dt^5/20, dt^4/8, dt^3/6; dt^3/3, dt^2/2; dt).
    dt, q = 0.01, 2.0
    expected = q * np.array([[dt**5 / 20, dt**4 / 8, dt**3 / 6], [dt**4 / 8, dt**3 / 3, dt**2 / 2],
                             [dt**3 / 6, dt**2 / 2, dt]])
    assert np.allclose(kalman.process_covariance(2, dt, q), expected, rtol=1e-12)


@pytest.mark.parametrize("rate_hz", [100.0, 200.0])
def test_a_constant_acceleration_tracker_has_no_lag_on_a_parabola(rate_hz):
    # No steady-state error for motion up to constant acceleration: q, qd and qdd all exact.
    t = np.arange(0, 4, 1 / rate_hz)
    x = 0.3 + 0.2 * t + 0.05 * t**2
    est = kalman.track(x[:, None], 2, rate_hz, 5e-5, 0.1)[:, :, 0]
    late = t > 2.0
    assert np.abs(est[0, late] - x[late]).max() < 1e-9
    assert np.abs(est[1, late] - (0.2 + 0.1 * t[late])).max() < 1e-7
    assert np.abs(est[2, late] - 0.1).max() < 1e-5
    # A Butterworth of the same noise reduction would lag by tens of ms; this one's delay at 1
    # Hz is a fraction of a millisecond and leads (its gain peaks a little above 1 first).
    kf = kalman.KalmanTracker(2, rate_hz, 5e-5, 0.1, 1)
    assert -0.005 < kf.group_delay_s(1.0) < 0.0
    assert 10.0 < kf.bandwidth_hz() < 25.0


def test_the_group_delay_is_what_a_sine_shows():
    rate_hz, f = 100.0, 2.0
    kf = kalman.KalmanTracker(1, rate_hz, 0.3, 1000.0, 1)
    t = np.arange(0, 20, 1 / rate_hz)
    y = kalman.track(np.sin(2 * np.pi * f * t)[:, None], 1, rate_hz, 0.3, 1000.0)[0, :, 0]
    h = kf.response(np.array([f]))[0]
    late = t > 5
    # The steady state is the input scaled and shifted as the response says.
    expected = abs(h) * np.sin(2 * np.pi * f * t + np.angle(h))
    assert np.abs(y[late] - expected[late]).max() < 1e-9
    assert kf.group_delay_s(f) > 0  # the constant-velocity model lags a little at 2 Hz


def test_noise_is_reduced_and_the_state_starts_at_rest():
    rng = np.random.default_rng(0)
    x = np.full((2000, 1), 0.5) + rng.normal(scale=5e-5, size=(2000, 1))
    est = kalman.track(x, 2, 100.0, 5e-5, 0.1)
    assert est[0, 0, 0] == x[0, 0] and est[1, 0, 0] == 0.0 and est[2, 0, 0] == 0.0
    assert np.std(est[0, 200:, 0] - 0.5) < 0.9 * 5e-5


def test_bad_designs_and_session_settings_are_one_line_errors():
    with pytest.raises(PipelineError, match="must be positive"):
        kalman.steady_gain(2, 0.01, 0.0, 0.1)
    with pytest.raises(PipelineError, match="order 5"):
        kalman.steady_gain(5, 0.01, 1e-5, 0.1)
    with pytest.raises(PipelineError, match="'angle_jerk_psd' must be positive"):
        Session.from_dict({"angle_jerk_psd": -1.0})


@pytest.fixture(scope="module")
def simulated(tmp_path_factory):
    folder = tmp_path_factory.mktemp("kalman")
    _, rec = simulated_session(folder, 6.0)
    return rec, folder / "abd.truth.parquet"


@pytest.mark.slow
def test_validate_estimators_ranks_the_three_by_delay_and_error(simulated):
    rec, truth = simulated
    result = run_cli("validate", "estimators", str(rec), "--truth", str(truth), "--json")
    assert result.returncode == 0, result.stderr
    est = json.loads(result.stdout)["estimators"]
    print(json.dumps(est, indent=1))
    zp, causal, kf = est["zero_phase"], est["causal"], est["kalman"]
    assert zp["lag_ms_q"] == 0.0 and zp["group_delay_ms_at_1hz"] == 0.0
    # The causal Butterworth lags by its ~140 ms; the Kalman estimator by none of it.
    assert 120 < causal["lag_ms_q"] < 160 and abs(kf["lag_ms_q"]) < 5
    assert abs(kf["lag_ms_force"]) < 30 < causal["lag_ms_force"]
    assert kf["angle_error_deg_mean"] < 0.01 < causal["angle_error_deg_mean"]
    assert kf["design"].startswith("kalman order 2") and kf["force_filter"].startswith("kalman order 1")
    # Its wider band passes more of the noise into the derivatives: bounded, not hidden.
    assert 0 < kf["acceleration_error_deg_s2_rms"] < 10
    assert kf["force_error_N_rms"] < 0.5
