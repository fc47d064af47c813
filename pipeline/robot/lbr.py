"""KUKA LBR kinematics: forward kinematics, the geometric Jacobian and a smooth inverse
kinematics for the 7-DoF arms the lbr_fri_ros2_stack drives.

Joint origins and axes are those of the public URDF (lbr_description), as listed in
../shared/docs/robot.md: every joint is revolute, its origin a pure translation from the previous
link, its axis one of the link's own axes. Angles in rad, lengths in m, frames right-handed.
An :class:`Arm` holds one model's numbers; :func:`arm` finds one by the stack's model name.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..errors import PipelineError

JOINTS = ("A1", "A2", "A3", "A4", "A5", "A6", "A7")
# iiwa 7 R800
ORIGINS = np.array([
    (0.0, 0.0, 0.1475),
    (0.0, -0.0105, 0.1925),
    (0.0, 0.0105, 0.2075),
    (0.0, 0.0105, 0.1925),
    (0.0, -0.0105, 0.2075),
    (0.0, -0.0707, 0.1925),
    (0.0, 0.0707, 0.091),
])
AXES = np.array([(0, 0, 1), (0, 1, 0), (0, 0, 1), (0, -1, 0), (0, 0, 1), (0, 1, 0), (0, 0, 1)], dtype=float)
FLANGE = np.array([0.0, 0.0, 0.035])
LIMITS = np.radians([170.0, 120.0, 170.0, 120.0, 170.0, 120.0, 175.0])


def axis_rotation(axis: np.ndarray, angle: float) -> np.ndarray:
    """Rotation by ``angle`` (rad) about the unit ``axis`` (Rodrigues)."""
    x, y, z = axis
    c, s = math.cos(angle), math.sin(angle)
    C = 1.0 - c
    return np.array([[c + x * x * C, x * y * C - z * s, x * z * C + y * s],
                     [y * x * C + z * s, c + y * y * C, y * z * C - x * s],
                     [z * x * C - y * s, z * y * C + x * s, c + z * z * C]])


def forward(q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Flange pose in the robot base: (position (3,), rotation (3, 3))."""
    p, R = np.zeros(3), np.eye(3)
    for origin, axis, angle in zip(ORIGINS, AXES, q):
        p = p + R @ origin
        R = R @ axis_rotation(axis, float(angle))
    return p + R @ FLANGE, R


def jacobian(q: np.ndarray) -> np.ndarray:
    """Geometric Jacobian (6, 7) of the flange in the base frame: rows linear velocity, then
    angular velocity."""
    p, R = np.zeros(3), np.eye(3)
    points, axes = [], []
    for origin, axis, angle in zip(ORIGINS, AXES, q):
        p = p + R @ origin
        points.append(p.copy())
        axes.append(R @ axis)
        R = R @ axis_rotation(axis, float(angle))
    tip = p + R @ FLANGE
    J = np.empty((6, 7))
    for i, (pi, zi) in enumerate(zip(points, axes)):
        J[:3, i] = np.cross(zi, tip - pi)
        J[3:, i] = zi
    return J


def rotation_error(R_target: np.ndarray, R: np.ndarray) -> np.ndarray:
    """Axis-angle vector (base frame) that rotates R onto R_target."""
    E = R_target @ R.T
    w = np.array([E[2, 1] - E[1, 2], E[0, 2] - E[2, 0], E[1, 0] - E[0, 1]])
    # atan2 keeps full precision near 0 (where acos of the trace loses half the digits) and near pi.
    angle = math.atan2(np.linalg.norm(w) / 2.0, (np.trace(E) - 1.0) / 2.0)
    if angle < 1e-15:
        return w / 2.0
    if math.pi - angle < 1e-6:  # near pi the antisymmetric part vanishes: use the symmetric one
        axis = np.sqrt(np.maximum((np.diag(E) + 1.0) / 2.0, 0.0))
        axis *= np.sign(w + (w == 0))
        return angle * axis / np.linalg.norm(axis)
    return angle * w / (2.0 * math.sin(angle))


@dataclass(frozen=True)
class IkSettings:
    damping: float = 1e-3  # damped least squares: keeps steps bounded near singularities
    nullspace_gain: float = 0.2  # pull towards q_rest in the null space: smooth, repeatable redundancy
    tolerance: float = 1e-10  # m and rad
    max_iterations: int = 200
    max_step: float = 0.2  # rad per iteration


def inverse(p_target: np.ndarray, R_target: np.ndarray, q_start: np.ndarray, q_rest: np.ndarray | None = None,
            settings: IkSettings = IkSettings()) -> tuple[np.ndarray, bool]:
    """Joint angles reaching the flange pose, from ``q_start`` (the previous frame's solution, so a
    trajectory's solutions stay on one smooth branch). The redundancy (the elbow's swivel) is
    resolved by a null-space pull towards ``q_rest`` (default ``q_start``). Angles are kept in
    (-pi, pi]; ``converged`` is False when the pose is not reached or a joint is beyond its limit."""
    q = np.array(q_start, dtype=float)
    rest = q.copy() if q_rest is None else np.asarray(q_rest, dtype=float)
    for _ in range(settings.max_iterations):
        p, R = forward(q)
        err = np.concatenate([p_target - p, rotation_error(R_target, R)])
        size = np.abs(err).max()
        if size < settings.tolerance:
            return q, bool((np.abs(q) <= LIMITS).all())
        J = jacobian(q)
        # Far from the target: damped steps plus the null-space pull. Close to it: plain Newton
        # steps, since damping and the pull together would hold the error at ~1e-7.
        near = size < 1e-6
        JJt = J @ J.T + (1e-12 if near else settings.damping ** 2) * np.eye(6)
        J_pinv = J.T @ np.linalg.solve(JJt, np.eye(6))
        step = J_pinv @ err
        if not near:
            step += (np.eye(7) - J_pinv @ J) @ (settings.nullspace_gain * (rest - q))
            biggest = np.abs(step).max()
            if biggest > settings.max_step:  # linearisation holds for small steps only
                step *= settings.max_step / biggest
        q = np.mod(q + step + math.pi, 2 * math.pi) - math.pi
    return q, False


def inverse_from_scratch(p_target: np.ndarray, R_target: np.ndarray, restarts: int = 40, seed: int = 0,
                         settings: IkSettings = IkSettings()) -> np.ndarray:
    """A solution for a first pose, with no previous frame: restarts from seeded random postures
    and keeps the one furthest from the joint limits (the most room for the motion to come)."""
    rng = np.random.default_rng(seed)
    best, margin = None, -np.inf
    for _ in range(restarts):
        q0 = rng.uniform(-0.8, 0.8, 7) * LIMITS
        q, ok = inverse(p_target, R_target, q0, q0, settings)
        if ok:
            m = float(np.min(1.0 - np.abs(q) / LIMITS))
            if m > margin:
                best, margin = q, m
    if best is None:
        raise PipelineError(f"the iiwa cannot reach the flange pose at {np.round(p_target, 3).tolist()} m "
                            f"within its joint limits (check the session's shoulder_in_base and humerus_in_flange)")
    return best


@dataclass(frozen=True)
class Arm:
    """One LBR model's kinematics. Methods as the module's functions, with this arm's numbers."""

    name: str
    origins: tuple  # (7, 3) m, each joint's origin in the previous link
    axes: tuple  # (7, 3) unit axes in the joint's own link
    flange: tuple  # (3,) m, the flange in link 7
    limits: tuple  # (7,) rad, symmetric position limits

    def forward(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return forward(q)

    def jacobian(self, q: np.ndarray) -> np.ndarray:
        return jacobian(q)

    def inverse(self, p_target, R_target, q_start, q_rest=None, settings: IkSettings = IkSettings()):
        return inverse(p_target, R_target, q_start, q_rest, settings)

    def inverse_from_scratch(self, p_target, R_target, restarts: int = 40, seed: int = 0,
                             settings: IkSettings = IkSettings()):
        return inverse_from_scratch(p_target, R_target, restarts, seed, settings)


ARMS = {"iiwa7": Arm("iiwa7", tuple(map(tuple, ORIGINS)), tuple(map(tuple, AXES)), tuple(FLANGE), tuple(LIMITS))}


def arm(name: str) -> Arm:
    """The arm of the stack's model name (iiwa7, iiwa14, med7, med14)."""
    try:
        return ARMS[name]
    except KeyError:
        raise PipelineError(f"robot model {name!r}: unknown (one of {', '.join(ARMS)})") from None
