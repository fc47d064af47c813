"""The elbow frame and the robot's wrench on the arm in it: the geometry a brace on the elbow
gives the forces kernel, offline and live, and the simulator.

:class:`Setup` says what the forces kernel takes from a session (structurally: a
:class:`pipeline.robot.session.Session` is one), so that the kernel reads no session file and
imports no session module."""

from __future__ import annotations

from typing import Protocol

import numpy as np

from pipeline.kernels.lbr import Arm


class Setup(Protocol):
    """The robot, the brace and the wrench source as the forces kernel uses them."""

    @property
    def shoulder_in_base(self) -> tuple[float, float, float]: ...  # m

    @property
    def wrench_topic(self) -> str: ...

    @property
    def force_torque_sensor(self) -> bool: ...

    @property
    def wrench_noise(self) -> float: ...  # N, N m (1 sigma)

    @property
    def wrench_accel_psd(self) -> float: ...  # N^2/s^3

    @property
    def arm(self) -> Arm: ...

    @property
    def R_base_shoulder(self) -> np.ndarray: ...

    def to_base(self, p_shoulder: np.ndarray) -> np.ndarray: ...

    def humerus_from_flange(self, p_flange: np.ndarray, R_flange: np.ndarray) -> tuple[np.ndarray, np.ndarray]: ...


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    # np.cross's generality costs ~20 us a call, on the live frame's path twice; same arithmetic.
    return np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])


def elbow_axes(elbow: np.ndarray, gh_centre: np.ndarray, humerus_z: np.ndarray) -> np.ndarray:
    """The elbow frame's axes as columns (x_el, y_el, z_el), in the frame of the inputs."""
    x = (gh_centre - elbow) / np.linalg.norm(gh_centre - elbow)
    z = humerus_z - np.dot(humerus_z, x) * x
    z /= np.linalg.norm(z)
    return np.column_stack([x, _cross(z, x), z])


def wrench_on_arm_in_elbow_frame(force_on_robot: np.ndarray, torque_on_robot: np.ndarray, p_flange: np.ndarray,
                                 elbow: np.ndarray, axes: np.ndarray) -> np.ndarray:
    """(force_y, force_z, torque_x) of the wrench the robot applies to the arm, in the elbow frame.

    The robot measures the external wrench acting on it at the flange (force, torque about the
    flange origin, all in one frame with the positions and axes); the arm receives the opposite,
    which about the elbow centre has the torque -tau - (p_flange - elbow) x f.
    """
    f_arm = -np.asarray(force_on_robot)
    tau_arm = -np.asarray(torque_on_robot) + _cross(np.asarray(p_flange) - np.asarray(elbow), f_arm)
    return np.array([f_arm @ axes[:, 1], f_arm @ axes[:, 2], tau_arm @ axes[:, 0]])
