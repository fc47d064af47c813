"""The lbr_fri_ros2_stack's force-torque estimate, reproduced: what its
``/<robot_name>/force_torque_broadcaster/wrench`` topic holds when no real sensor publishes it.

Read in the public repository lbr-stack/lbr_fri_ros2_stack at commit
218d723f817c61314988833611effddc5333ca6c (2024-10-23):

- ``lbr_fri_ros2/src/interfaces/state.cpp``: every FRI cycle the state interface passes KUKA's
  external and measured joint torques through an exponential filter
  (``lbr_fri_ros2/src/filters.cpp``, ``control_toolbox::filters::exponentialSmoothing``:
  y = alpha x + (1 - alpha) y_prev) with alpha = cos(w) - 1 + sqrt(cos(w)^2 - 4 cos(w) + 3),
  w = 2 pi T f_c, the cutoff clamped to 1/T. The cutoffs are the hardware parameters
  ``external_torque_cutoff_frequency`` and ``measured_torque_cutoff_frequency``, both 10 Hz in
  ``lbr_description/ros2_control/lbr_system_config.yaml``. The filtered values are what the
  state interfaces hold, so ``/lbr/state`` (external_torque, measured_torque) and the
  joint_states' effort carry them too, not only the estimator.
- ``lbr_fri_ros2/src/ft_estimator.cpp`` (FTEstimatorImpl::compute): J = the KDL Jacobian of the
  chain ``lbr_link_0`` -> ``lbr_link_ee`` at the measured joint positions (base frame, reference
  point the tip, rows linear then angular); its damped pseudo-inverse (``pinv.hpp``: SVD, each
  singular value s replaced by s / (s^2 + lambda^2), lambda = ``damping`` 0.2);
  f_raw = pinv(J)^T tau_ext; a dead-band per component, in the *base* frame, that is subtracted
  (|f| < th -> 0, else f - sign(f) th; th = force_x/y/z_th 2 N and torque_x/y/z_th 0.5 N m);
  then force and torque each rotated into the tip frame (``Matrix3d::Map`` of KDL's row-major
  rotation reads it transposed, so f_tip = R^T f_base). ``get_f_ext_tf`` is what
  ``lbr_ros2_control/src/system_interface.cpp`` exports as the ``estimated_ft_sensor``, which the
  force_torque_sensor_broadcaster publishes in frame ``lbr_link_ee``
  (``lbr_ros2_control/config/lbr_controllers.yaml``) with the cycle's stamp.
- Sign: tau_ext = J^T F with F the wrench acting *on the robot* (force at the flange origin,
  torque about it); so the published wrench is the external wrench on the robot, in the ee
  frame. (KUKA: the external torque is the measured torque less the robot's own model torque;
  the stack's admittance demo moves the flange along +pinv(J)^T tau_ext, which complies only
  with this sign.)
- Lag: the estimator runs in its own thread (FTEstimator, ``estimated_ft_sensor.update_rate``
  100 Hz); ``SystemInterface::read`` hands it this cycle's q and tau_ext and takes back the result
  of its last computation, made from an earlier cycle's inputs: one cycle late at 100 Hz. At a
  higher controller rate the thread still runs at 100 Hz, so the estimate changes every
  rate/100 cycles (``update_every``).

Where the stack starts from zeros (before the first FRI packet), this module starts settled on
the first sample: a bag is recorded from a driver that has run for a while.
"""

from __future__ import annotations

import math

import numpy as np

# force_x/y/z_th (N), torque_x/y/z_th (N m): lbr_system_config.yaml
THRESHOLDS = (2.0, 2.0, 2.0, 0.5, 0.5, 0.5)
DAMPING = 0.2  # estimated_ft_sensor.damping
TORQUE_CUTOFF_HZ = 10.0  # external_torque_cutoff_frequency, measured_torque_cutoff_frequency
UPDATE_RATE_HZ = 100.0  # estimated_ft_sensor.update_rate


def exponential_alpha(cutoff_hz: float, sample_time: float) -> float:
    """The smoothing factor lbr_fri_ros2's ExponentialFilter uses for a cutoff (Hz) and period (s)."""
    cutoff_hz = min(cutoff_hz, 1.0 / sample_time)
    c = math.cos(2.0 * math.pi * sample_time * cutoff_hz)
    return c - 1.0 + math.sqrt(c * c - 4.0 * c + 3.0)


class ExponentialFilter:
    """The driver's first-order torque filter, y = alpha x + (1 - alpha) y_prev, per component;
    cutoff 0 passes the input through (the driver has no 'off': it is our --no-noise)."""

    def __init__(self, cutoff_hz: float, sample_time: float):
        self.alpha = exponential_alpha(cutoff_hz, sample_time) if cutoff_hz > 0 else 1.0
        self._y: np.ndarray | None = None

    def step(self, x: np.ndarray) -> np.ndarray:
        x = np.asarray(x, dtype=float)
        self._y = x.copy() if self._y is None else self.alpha * x + (1.0 - self.alpha) * self._y
        return self._y.copy()


def damped_pinv(J: np.ndarray, damping: float) -> np.ndarray:
    """pinv.hpp: V diag(s / (s^2 + damping^2)) U^T (the plain pseudo-inverse for damping 0)."""
    U, s, Vt = np.linalg.svd(J, full_matrices=False)
    return Vt.T @ np.diag(s / (s * s + damping * damping)) @ U.T


def deadband(x: np.ndarray, thresholds) -> np.ndarray:
    """Zero within the threshold, the threshold subtracted beyond it (per component)."""
    x = np.asarray(x, dtype=float)
    th = np.asarray(thresholds, dtype=float)
    return np.where(np.abs(x) <= th, 0.0, x - np.sign(x) * th)


class FTEstimator:
    """The driver's wrench estimate, cycle by cycle: :meth:`step` takes one cycle's measured joint
    positions (rad) and external joint torques (N m, as the driver holds them) and returns the
    wrench (force N, torque N m; on the robot, about and in the ee frame) the driver publishes in
    that cycle.

    ``cutoff_hz`` filters the torques first (0: they come filtered already, as the state
    interface hands them over); ``lag_cycles`` 1 is the driver's thread, 0 computes in the
    cycle; ``update_every`` cycles between two computations (controller rate / 100 Hz).
    """

    def __init__(self, arm, sample_time: float, cutoff_hz: float = 0.0, damping: float = DAMPING,
                 thresholds=THRESHOLDS, lag_cycles: int = 1, update_every: int = 1):
        if lag_cycles not in (0, 1):
            raise ValueError("lag_cycles: 0 or 1")
        self.arm = arm
        self.damping = float(damping)
        self.thresholds = np.asarray(thresholds, dtype=float)
        self.lag_cycles = lag_cycles
        self.update_every = max(1, int(update_every))
        self._filter = ExponentialFilter(cutoff_hz, sample_time)
        self._latest: np.ndarray | None = None
        self._cycle = 0

    def compute(self, joints: np.ndarray, external_torque: np.ndarray) -> np.ndarray:
        """FTEstimatorImpl::compute for one set of inputs, no filter and no lag."""
        J = self.arm.jacobian(np.asarray(joints, dtype=float))
        f_base = deadband(damped_pinv(J, self.damping).T @ np.asarray(external_torque, dtype=float), self.thresholds)
        _, R = self.arm.forward(np.asarray(joints, dtype=float))
        return np.concatenate([R.T @ f_base[:3], R.T @ f_base[3:]])

    def step(self, joints: np.ndarray, external_torque: np.ndarray) -> np.ndarray:
        tau = self._filter.step(external_torque)
        due = self._cycle % self.update_every == 0
        self._cycle += 1
        if self.lag_cycles == 0:
            if due or self._latest is None:
                self._latest = self.compute(joints, tau)
            return self._latest.copy()
        if self._latest is None:  # settled: the thread ran on inputs like these before the recording
            self._latest = self.compute(joints, tau)
        out = self._latest.copy()
        if due:
            self._latest = self.compute(joints, tau)
        return out
