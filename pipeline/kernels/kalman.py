"""A steady-state Kalman filter on a kinematic-chain model: the low-delay estimator of robot
sessions (joint-encoder angles, and the elbow wrench from the joint torques).

Model, per channel: the state is the signal and its first ``order`` derivatives; the highest
derivative is driven by white noise of power spectral density ``psd`` (for ``order`` 2 the
constant-acceleration model with white jerk, units^2 / s^5; for ``order`` 1 constant velocity
with white acceleration, units^2 / s^3); each sample measures the signal with white noise of
standard deviation ``noise`` (units). Both are stated in the session settings
(:class:`pipeline.robot.session.Session`).

Why this and not a wider Butterworth: a causal low-pass delays what it passes (the 3 Hz
Butterworth of the marker trials by ~140 ms, a 15 Hz one still by ~26 ms at 100 Hz), while a
tracker on an order-2 model has no steady-state lag for motions up to constant acceleration and
delivers speed and acceleration from the same state, with no differentiator of its own. The
sensors' noise is time-invariant, so the gain is the steady state's (the discrete algebraic
Riccati equation, solved once): each sample then costs one small matrix product for all
channels together, and the filter is linear time-invariant, with a frequency response
(:meth:`KalmanTracker.response`) and a group delay like any filter's.

The estimate of sample k uses samples up to k (the a-posteriori state). The prediction of
sample k+1 from samples up to k (:meth:`KalmanTracker.predict`, the a-priori state) is what
live mode builds the next frame's muscle matrices at, before that sample arrives.
"""

from __future__ import annotations

import math

import numpy as np
from scipy import linalg

from pipeline.errors import PipelineError


def transition(order: int, dt: float) -> np.ndarray:
    """The state transition over ``dt`` s: Taylor terms of the chain (signal, d/dt, ...)."""
    m = order + 1
    F = np.eye(m)
    for i in range(m):
        for j in range(i + 1, m):
            F[i, j] = dt ** (j - i) / math.factorial(j - i)
    return F


def process_covariance(order: int, dt: float, psd: float) -> np.ndarray:
    """The state noise over ``dt`` of white noise of density ``psd`` on the highest derivative's
    rate (the exact discretisation: integral of F(s) G G^T F(s)^T over one period)."""
    m = order + 1
    Q = np.empty((m, m))
    for i in range(m):
        for j in range(m):
            a, b = m - i, m - j
            Q[i, j] = psd * dt ** (a + b - 1) / ((a + b - 1) * math.factorial(a - 1) * math.factorial(b - 1))
    return Q


# What the noise and the psd are called where they are set, for the errors; a caller passes
# the session settings' names (angle_noise_rad, angle_jerk_psd; wrench_noise, wrench_accel_psd).
NAMES = ("noise", "psd")


def steady_gain(order: int, dt: float, noise: float, psd: float, names: tuple[str, str] = NAMES) -> np.ndarray:
    """The steady-state Kalman gain (order + 1,) for a measurement of the signal alone. A design
    the Riccati equation has no finite solution for (a noise or psd so far out that the
    covariances overflow or vanish in double precision) is a one-line error naming ``names``."""
    if order not in (1, 2, 3):
        raise PipelineError(f"kalman: order {order} must be 1, 2 or 3")
    if not (noise > 0 and psd > 0 and dt > 0):
        raise PipelineError(f"kalman: {names[0]} ({noise:g}), {names[1]} ({psd:g}) and the period ({dt:g} s) "
                            "must be positive")
    F, Q = transition(order, dt), process_covariance(order, dt, psd)
    H = np.zeros((1, order + 1))
    H[0, 0] = 1.0
    R = np.array([[noise * noise]])
    unsolved = (f"kalman order {order} at {1 / dt:g} Hz: {names[0]} {noise:g} with {names[1]} {psd:g} has no "
                "steady-state gain (the Riccati equation has no finite solution); set them to the sensors' values")
    if not (np.all(np.isfinite(Q)) and np.isfinite(R[0, 0]) and R[0, 0] > 0 and np.any(Q > 0)):
        raise PipelineError(unsolved)
    with np.errstate(all="ignore"):
        try:
            P = linalg.solve_discrete_are(F.T, H.T, Q, R)  # the a-priori covariance
        except (np.linalg.LinAlgError, ValueError):
            raise PipelineError(unsolved) from None
        gain = (P @ H.T / (H @ P @ H.T + R))[:, 0]
    if not np.all(np.isfinite(gain)):
        raise PipelineError(unsolved)
    return gain


class KalmanTracker:
    """The filter over ``n`` channels at once, one sample at a time.

    ``rate_hz``: samples per second; ``noise``, ``psd``: as the module says, one value for every
    channel. The first sample starts the state at rest (its derivatives zero), as the causal
    Butterworth starts in the steady state of its first sample."""

    def __init__(self, order: int, rate_hz: float, noise: float, psd: float, n: int, names: tuple[str, str] = NAMES):
        self.order, self.rate_hz, self.noise, self.psd, self.n = order, float(rate_hz), float(noise), float(psd), n
        self.dt = 1.0 / self.rate_hz
        self.F = transition(order, self.dt)
        self.gain = steady_gain(order, self.dt, noise, psd, names)
        # The a-posteriori state, and a scratch row: no allocation per sample beyond the outputs.
        self.state = np.zeros((order + 1, n))
        self._prior = np.zeros((order + 1, n))
        self.count = 0
        self._described: str | None = None

    def reset(self) -> None:
        self.state[:] = 0.0
        self.count = 0

    def __call__(self, z: np.ndarray) -> np.ndarray:
        """The state after sample ``z`` (n,): rows signal, d/dt, ... (a view: copy to keep)."""
        if self.count == 0:
            self.state[:] = 0.0
            self.state[0] = z
        else:
            np.matmul(self.F, self.state, out=self._prior)
            innovation = z - self._prior[0]
            np.multiply.outer(self.gain, innovation, out=self.state)
            self.state += self._prior
        self.count += 1
        return self.state

    def predict(self) -> np.ndarray:
        """The state the next sample will be expected at (the a-priori estimate; a new array)."""
        return self.F @ self.state

    def response(self, f_hz: np.ndarray, derivative: int = 0) -> np.ndarray:
        """Complex frequency response from the measured signal to the estimate of its
        ``derivative``-th derivative, at ``f_hz``: (z I - A)^-1 z K, A = (I - K H) F."""
        m = self.order + 1
        A = (np.eye(m) - np.outer(self.gain, np.eye(m)[0])) @ self.F
        z = np.exp(2j * np.pi * np.atleast_1d(np.asarray(f_hz, dtype=float)) * self.dt)
        M = z[:, None, None] * np.eye(m) - A
        return np.linalg.solve(M, (z[:, None] * self.gain)[:, :, None])[:, derivative, 0]

    def group_delay_s(self, at_hz: float = 1.0, derivative: int = 0) -> float:
        """The group delay at ``at_hz`` (s; negative: it leads) of the estimate of the signal or
        its ``derivative``-th derivative (an ideal differentiator's +90 degrees per order add no delay)."""
        df = 1e-4
        phase = np.unwrap(np.angle(self.response(np.array([at_hz - df, at_hz + df]), derivative)))
        return float(-(phase[1] - phase[0]) / (2 * np.pi * 2 * df))

    def bandwidth_hz(self) -> float:
        """Where the signal estimate's gain first falls below 1/sqrt(2) (its -3 dB point)."""
        f = np.linspace(0.01, 0.5 * self.rate_hz, 5000)
        below = np.abs(self.response(f)) < 1 / math.sqrt(2)
        return float(f[np.argmax(below)]) if below.any() else 0.5 * self.rate_hz

    def describe(self) -> str:
        """One line for channel attributes and live mode's start: the design and its delay
        (worked out once: the design does not change)."""
        if self._described is None:
            self._described = (f"kalman order {self.order}, noise {self.noise:g}, psd {self.psd:g}, at "
                               f"{self.rate_hz:g} Hz: -3 dB at {self.bandwidth_hz():.1f} Hz, group delay at 1 Hz "
                               f"{self.group_delay_s() * 1e3:.1f} ms")
        return self._described


def track(x: np.ndarray, order: int, rate_hz: float, noise: float, psd: float) -> np.ndarray:
    """:class:`KalmanTracker` over a whole series (samples along axis 0): (order + 1, n, ...)."""
    x = np.asarray(x, dtype=float)
    flat = x.reshape(len(x), -1)
    kf = KalmanTracker(order, rate_hz, noise, psd, flat.shape[1])
    out = np.empty((order + 1,) + flat.shape)
    for k in range(len(flat)):
        out[:, k] = kf(flat[k])
    return out.reshape((order + 1,) + x.shape)
