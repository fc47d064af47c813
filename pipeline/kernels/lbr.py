"""KUKA LBR kinematics and statics for the four 7-DoF arms the lbr_fri_ros2_stack drives: forward
kinematics, the geometric Jacobian, a smooth inverse kinematics and the joint torques that hold
the links against gravity.

An :class:`Arm` holds one model's numbers as its URDF gives them; :data:`ARMS` has them by the
stack's model name and :func:`arm` finds one (a session's arm is ``session.arm``).

Where the numbers come from: the public repository lbr-stack/lbr_fri_ros2_stack, branch rolling,
commit 218d723f817c61314988833611effddc5333ca6c (2024-10-23; the xacro files last changed in
88945b67, the joint limits in 769ae8e7):

- ``lbr_description/urdf/<model>/<model>_description.xacro``: each joint's ``<origin xyz rpy>``
  and ``<axis>``, the fixed ``joint_ee`` (link 7 to ``link_ee``, the flange), and each link's
  ``<inertial>``: ``<mass>`` and the centre of mass ``<origin xyz>`` in the link's own frame (every
  inertial ``rpy`` is 0). The links' masses are the repository's, scaled by its
  ``scripts/normalize_mass.py`` to KUKA's total masses.
- ``lbr_description/urdf/<model>/joint_limits.yaml``: ``lower``/``upper`` (deg, symmetric in every
  model) and ``velocity`` (deg/s). Its ``effort`` (200 N m for every joint of every model) is not
  KUKA's rating and is not used here.

In all four models every origin ``rpy`` is 0 and every axis is +-z or +-y of its link; the iiwa 14
and med 14 (R820) differ from the R800s in A2 and A3's origins, the med 14 also in A1's (0.147 m
against 0.1475 m). The iiwa 7 numbers are the ones docs/method/robot.md lists (checked).
Angles in rad, lengths in m, masses in kg, torques in N m, frames right-handed; the base is
``link_0``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np

from pipeline.errors import PipelineError

JOINTS = ("A1", "A2", "A3", "A4", "A5", "A6", "A7")
GRAVITY = (0.0, 0.0, -9.81)  # m/s^2, base frame: link_0 stands on the floor, z up


def axis_rotation(axis: np.ndarray | Sequence[float], angle: float) -> np.ndarray:
    """Rotation by ``angle`` (rad) about the unit ``axis`` (Rodrigues)."""
    x, y, z = axis
    c, s = math.cos(angle), math.sin(angle)
    C = 1.0 - c
    return np.array([[c + x * x * C, x * y * C - z * s, x * z * C + y * s],
                     [y * x * C + z * s, c + y * y * C, y * z * C - x * s],
                     [z * x * C - y * s, z * y * C + x * s, c + z * z * C]])


def rpy_rotation(rpy) -> np.ndarray:
    """URDF's fixed-axis roll, pitch, yaw (rad): Rz(yaw) Ry(pitch) Rx(roll)."""
    r, p, y = rpy
    return axis_rotation((0.0, 0.0, 1.0), y) @ axis_rotation((0.0, 1.0, 0.0), p) @ axis_rotation((1.0, 0.0, 0.0), r)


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


def _times(cols: list, M) -> list:
    """``R @ M`` with R as its three columns (lists) and M a fixed 3 x 3 (rows): plain floats,
    since numpy's per-call cost is larger than the arithmetic of a 3 x 3."""
    return [[cols[0][r] * M[0][j] + cols[1][r] * M[1][j] + cols[2][r] * M[2][j] for r in range(3)] for j in range(3)]


def _fixed(M: np.ndarray):
    """A fixed rotation as nested tuples, or None when it is the identity (nothing to multiply)."""
    return None if np.allclose(M, np.eye(3), atol=1e-15, rtol=0) else tuple(map(tuple, M.tolist()))


@dataclass(frozen=True, eq=False)
class Arm:
    """One LBR model: its URDF numbers (as the xacro gives them) and its kinematics.

    A joint's child frame is the parent's, translated by the origin ``xyz``, rotated by the origin
    ``rpy``, then rotated by the joint angle about ``axis`` (the URDF convention). The flange is
    ``link_ee``: link 7 translated by ``flange_xyz`` and rotated by ``flange_rpy``."""

    name: str
    origin_xyz: tuple  # 7 x (x, y, z), m, each joint's origin in its parent link
    origin_rpy: tuple  # 7 x (roll, pitch, yaw), rad
    axes: tuple  # 7 x unit axis in the joint's frame
    flange_xyz: tuple  # (3,) m, link_ee in link 7
    flange_rpy: tuple  # (3,) rad
    limit_deg: tuple  # (7,) symmetric position limits: lower = -limit, upper = +limit
    velocity_limit_deg_s: tuple  # (7,)
    link_mass: tuple  # (7,) kg, links 1..7 (link 0, the base, never moves)
    link_com: tuple  # 7 x (x, y, z), m, each link's centre of mass in its own frame
    joints: tuple = JOINTS
    limits: np.ndarray = field(init=False, repr=False)  # (7,) rad, |q| <= limits
    velocity_limits: np.ndarray = field(init=False, repr=False)  # (7,) rad/s
    _steps: tuple = field(init=False, repr=False)
    _flange: tuple = field(init=False, repr=False)

    def __post_init__(self):
        # The chain, prepared once for forward/jacobian: per joint the origin, a fixed rotation
        # before the joint's (origin rpy, or None), the pair of columns the joint rotates (a
        # rotation about axis k turns columns k+1 and k+2 and keeps column k, which is the
        # joint's axis in the base), its sign, and a fixed rotation after it. An axis that is not
        # a link axis is taken as z of a frame G (pre = rpy G, post = G^T): one code path.
        steps = []
        for xyz, rpy, axis in zip(self.origin_xyz, self.origin_rpy, self.axes):
            a = np.asarray(axis, dtype=float)
            if abs(np.linalg.norm(a) - 1.0) > 1e-12:
                raise PipelineError(f"robot model {self.name}: joint axis {axis} is not a unit vector")
            F = rpy_rotation(rpy)
            k = int(np.argmax(np.abs(a)))
            if abs(abs(a[k]) - 1.0) < 1e-15:
                pre, post, sign = F, np.eye(3), float(np.sign(a[k]))
            else:
                x = np.cross(a, [1.0, 0.0, 0.0] if abs(a[0]) < 0.9 else [0.0, 1.0, 0.0])
                x /= np.linalg.norm(x)
                G = np.column_stack([x, np.cross(a, x), a])
                pre, post, sign, k = F @ G, G.T, 1.0, 2
            steps.append((tuple(map(float, xyz)), _fixed(pre), k, (k + 1) % 3, (k + 2) % 3, sign, _fixed(post)))
        object.__setattr__(self, "_steps", tuple(steps))
        object.__setattr__(self, "_flange", (tuple(map(float, self.flange_xyz)), _fixed(rpy_rotation(self.flange_rpy))))
        object.__setattr__(self, "limits", np.radians(np.array(self.limit_deg, dtype=float)))
        object.__setattr__(self, "velocity_limits", np.radians(np.array(self.velocity_limit_deg_s, dtype=float)))
        self.limits.flags.writeable = False
        self.velocity_limits.flags.writeable = False

    def _frames(self, q, points=None, axes=None, links=None):
        """Walk the chain: the flange's (position, columns of R). Fills, when given, the joints'
        positions and base-frame axes (for the Jacobian) and the links' frames (for gravity)."""
        p = [0.0, 0.0, 0.0]
        cols = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]
        for (o, pre, k, i, j, sign, post), angle in zip(self._steps, q):
            c0, c1, c2 = cols
            p = [p[r] + c0[r] * o[0] + c1[r] * o[1] + c2[r] * o[2] for r in range(3)]
            if pre is not None:
                cols = _times(cols, pre)
            c, s = math.cos(angle), sign * math.sin(angle)
            cols = cols[:]  # a new list: a link frame kept for gravity must not change under it
            ci, cj = cols[i], cols[j]
            cols[i] = [c * ci[0] + s * cj[0], c * ci[1] + s * cj[1], c * ci[2] + s * cj[2]]
            cols[j] = [c * cj[0] - s * ci[0], c * cj[1] - s * ci[1], c * cj[2] - s * ci[2]]
            if points is not None:
                points.append(p)
                ck = cols[k]
                axes.append([sign * ck[0], sign * ck[1], sign * ck[2]])
            if post is not None:
                cols = _times(cols, post)
            if links is not None:
                links.append((p, cols))
        o, post = self._flange
        c0, c1, c2 = cols
        p = [p[r] + c0[r] * o[0] + c1[r] * o[1] + c2[r] * o[2] for r in range(3)]
        if post is not None:
            cols = _times(cols, post)
        return p, cols

    def forward(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Flange (link_ee) pose in the base: (position (3,), rotation (3, 3))."""
        p, (c0, c1, c2) = self._frames(q.tolist() if isinstance(q, np.ndarray) else q)
        return np.array(p), np.array([[c0[0], c1[0], c2[0]], [c0[1], c1[1], c2[1]], [c0[2], c1[2], c2[2]]])

    def link_origins(self, q: np.ndarray) -> np.ndarray:
        """The arm as a chain of points in the base (9, 3; m): the base's origin, the seven
        joints' origins, the flange (what a view draws of the arm)."""
        points: list = []
        p, _ = self._frames(q.tolist() if isinstance(q, np.ndarray) else q, points, [])
        return np.array([[0.0, 0.0, 0.0], *points, p])

    def jacobian(self, q: np.ndarray) -> np.ndarray:
        """Geometric Jacobian (6, 7) of the flange in the base frame: rows linear velocity, then
        angular velocity."""
        points: list[list[float]] = []
        axes: list[list[float]] = []
        tip, _ = self._frames(q.tolist() if isinstance(q, np.ndarray) else q, points, axes)
        rows: list[list[float]] = [[], [], [], [], [], []]
        for (px, py, pz), (zx, zy, zz) in zip(points, axes):
            dx, dy, dz = tip[0] - px, tip[1] - py, tip[2] - pz
            rows[0].append(zy * dz - zz * dy)
            rows[1].append(zz * dx - zx * dz)
            rows[2].append(zx * dy - zy * dx)
            rows[3].append(zx)
            rows[4].append(zy)
            rows[5].append(zz)
        return np.array(rows)

    def gravity_torque(self, q: np.ndarray, g=GRAVITY) -> np.ndarray:
        """The joint torques (7,) that hold the links still against gravity ``g`` (base frame,
        m/s^2): the gradient of the links' potential energy, -sum_k m_k g . c_k. What the
        measured torque is when nothing else acts (no payload: the brace is not in the URDF)."""
        points: list[list[float]] = []
        axes: list[list[float]] = []
        links: list[tuple[list[float], list[list[float]]]] = []
        self._frames(q.tolist() if isinstance(q, np.ndarray) else q, points, axes, links)
        fx, fy, fz = -float(g[0]), -float(g[1]), -float(g[2])  # per kg, the force that holds a link up
        # About joint i, the links from i outwards: sum m_k (c_k - p_i) x f = (S_i - M_i p_i) x f,
        # S_i = sum m_k c_k and M_i = sum m_k over k >= i: accumulated from the tip inwards.
        tau = [0.0] * 7
        Sx = Sy = Sz = M = 0.0
        for i in range(6, -1, -1):
            (p, (c0, c1, c2)), (x, y, z), m = links[i], self.link_com[i], self.link_mass[i]
            Sx += m * (p[0] + c0[0] * x + c1[0] * y + c2[0] * z)
            Sy += m * (p[1] + c0[1] * x + c1[1] * y + c2[1] * z)
            Sz += m * (p[2] + c0[2] * x + c1[2] * y + c2[2] * z)
            M += m
            o, a = points[i], axes[i]
            lx, ly, lz = Sx - M * o[0], Sy - M * o[1], Sz - M * o[2]
            tau[i] = a[0] * (ly * fz - lz * fy) + a[1] * (lz * fx - lx * fz) + a[2] * (lx * fy - ly * fx)
        return np.array(tau)

    def inverse(self, p_target: np.ndarray, R_target: np.ndarray, q_start: np.ndarray, q_rest: np.ndarray | None = None,
                settings: IkSettings = IkSettings()) -> tuple[np.ndarray, bool]:
        """Joint angles reaching the flange pose, from ``q_start`` (the previous frame's solution,
        so a trajectory's solutions stay on one smooth branch). The redundancy (the elbow's
        swivel) is resolved by a null-space pull towards ``q_rest`` (default ``q_start``). Angles
        are kept in (-pi, pi]; ``converged`` is False when the pose is not reached or a joint is
        beyond its limit."""
        q = np.array(q_start, dtype=float)
        rest = q.copy() if q_rest is None else np.asarray(q_rest, dtype=float)
        eye6, eye7 = np.eye(6), np.eye(7)
        for _ in range(settings.max_iterations):
            p, R = self.forward(q)
            err = np.concatenate([p_target - p, rotation_error(R_target, R)])
            size = np.abs(err).max()
            if size < settings.tolerance:
                return q, bool((np.abs(q) <= self.limits).all())
            J = self.jacobian(q)
            # Far from the target: damped steps plus the null-space pull. Close to it: plain
            # Newton steps, since damping and the pull together would hold the error at ~1e-7.
            near = size < 1e-6
            J_pinv = J.T @ np.linalg.solve(J @ J.T + (1e-12 if near else settings.damping ** 2) * eye6, eye6)
            step = J_pinv @ err
            if not near:
                step += (eye7 - J_pinv @ J) @ (settings.nullspace_gain * (rest - q))
                biggest = np.abs(step).max()
                if biggest > settings.max_step:  # linearisation holds for small steps only
                    step *= settings.max_step / biggest
            q = np.mod(q + step + math.pi, 2 * math.pi) - math.pi
        return q, False

    def inverse_from_scratch(self, p_target: np.ndarray, R_target: np.ndarray, restarts: int = 40, seed: int = 0,
                             settings: IkSettings = IkSettings()) -> np.ndarray:
        """A solution for a first pose, with no previous frame: restarts from seeded random
        postures and keeps the one furthest from the joint limits (the most room for the motion
        to come)."""
        rng = np.random.default_rng(seed)
        best, margin = None, -np.inf
        for _ in range(restarts):
            q0 = rng.uniform(-0.8, 0.8, 7) * self.limits
            q, ok = self.inverse(p_target, R_target, q0, q0, settings)
            if ok:
                m = float(np.min(1.0 - np.abs(q) / self.limits))
                if m > margin:
                    best, margin = q, m
        if best is None:
            raise PipelineError(f"the {self.name} cannot reach the flange pose at {np.round(p_target, 3).tolist()} m "
                                f"within its joint limits (check the session's shoulder_in_base, shoulder_rotation_x_deg, "
                                f"flange_to_elbow and humerus_in_flange)")
        return best


_ZERO_RPY = ((0.0, 0.0, 0.0),) * 7
# Every model's joint axes (identical in the four xacro files) and position limits (identical in
# the four joint_limits.yaml).
_AXES = ((0.0, 0.0, 1.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0), (0.0, -1.0, 0.0), (0.0, 0.0, 1.0), (0.0, 1.0, 0.0),
         (0.0, 0.0, 1.0))
_LIMIT_DEG = (170.0, 120.0, 170.0, 120.0, 170.0, 120.0, 175.0)
_R800_VELOCITY = (98.0, 98.0, 100.0, 130.0, 140.0, 180.0, 180.0)  # iiwa7, med7 joint_limits.yaml
_R820_VELOCITY = (85.0, 85.0, 100.0, 75.0, 130.0, 135.0, 135.0)  # iiwa14, med14 joint_limits.yaml


def _lbr(name, origin_xyz, velocity, mass, com) -> Arm:
    return Arm(name, origin_xyz, _ZERO_RPY, _AXES, (0.0, 0.0, 0.035), (0.0, 0.0, 0.0), _LIMIT_DEG, velocity,
               mass, com)


ARMS = {
    "iiwa7": _lbr(  # LBR iiwa 7 R800
        "iiwa7",
        ((0.0, 0.0, 0.1475), (0.0, -0.0105, 0.1925), (0.0, 0.0105, 0.2075), (0.0, 0.0105, 0.1925),
         (0.0, -0.0105, 0.2075), (0.0, -0.0707, 0.1925), (0.0, 0.0707, 0.091)),
        _R800_VELOCITY,
        (3.394011, 4.031991, 3.394011, 4.031989, 1.529239, 2.403626, 0.259474),
        ((0.0, -0.034819, 0.123299), (0.0, 0.039793, 0.086944), (0.0, 0.034819, 0.123299),
         (0.0, -0.039793, 0.086944), (0.0, -0.029824, 0.076267), (0.0, 0.07102, 0.00495),
         (3.0e-06, -2.0e-06, 1.3782e-02))),
    "iiwa14": _lbr(  # LBR iiwa 14 R820
        "iiwa14",
        ((0.0, 0.0, 0.1475), (0.0, -0.01, 0.2125), (0.0, 0.01, 0.228), (0.0, 0.0105, 0.192),
         (0.0, -0.0105, 0.2075), (0.0, -0.0707, 0.1925), (0.0, 0.0707, 0.091)),
        _R820_VELOCITY,
        (5.289529, 5.688888, 3.461245, 4.122995, 1.563756, 2.457878, 0.265331),
        ((0.0, -0.033795, 0.132404), (0.000136, 0.047548, 0.076322), (0.0, 0.034913, 0.123108),
         (0.0, -0.039793, 0.086944), (0.0, -0.029824, 0.076267), (0.0, 0.07102, 0.00495),
         (3.0e-06, -2.0e-06, 1.3782e-02))),
    "med7": _lbr(  # LBR Med 7 R800
        "med7",
        ((0.0, 0.0, 0.1475), (0.0, -0.0105, 0.1925), (0.0, 0.0105, 0.2075), (0.0, 0.0105, 0.1925),
         (0.0, -0.0105, 0.2075), (0.0, -0.0707, 0.1925), (0.0, 0.0707, 0.091)),
        _R800_VELOCITY,
        (3.271499, 3.886413, 3.271499, 3.886411, 1.474048, 2.316911, 0.250108),
        ((0.0, -0.034819, 0.123299), (0.0, 0.039793, 0.086944), (0.0, 0.034819, 0.123299),
         (0.0, -0.039793, 0.086944), (0.0, -0.029824, 0.076267), (-1.0e-06, 7.102e-02, 4.953e-03),
         (3.0e-06, -2.0e-06, 1.3782e-02))),
    "med14": _lbr(  # LBR Med 14 R820
        "med14",
        ((0.0, 0.0, 0.147), (0.0, -0.01, 0.2125), (0.0, 0.01, 0.228), (0.0, 0.0105, 0.192),
         (0.0, -0.0105, 0.2075), (0.0, -0.0707, 0.1925), (0.0, 0.0707, 0.091)),
        _R820_VELOCITY,
        (5.591419, 6.013411, 3.65879, 4.358267, 1.653015, 2.598211, 0.280474),
        ((0.0, -0.033795, 0.132404), (0.000136, 0.047546, 0.076324), (0.0, 0.034913, 0.123108),
         (0.0, -0.039793, 0.086944), (0.0, -0.029824, 0.076267), (-1.0e-06, 7.102e-02, 4.953e-03),
         (3.0e-06, -2.0e-06, 1.3782e-02))),
}


def arm(name: str) -> Arm:
    """The arm of the stack's model name (iiwa7, iiwa14, med7, med14)."""
    try:
        return ARMS[name]
    except KeyError:
        raise PipelineError(f"robot model {name!r}: unknown (known: {', '.join(ARMS)})") from None


# The iiwa 7's, for code that has no session. Code with a session uses session.arm: these would
# give an iiwa 14 or a med 14 wrong poses.
_IIWA7 = ARMS["iiwa7"]
forward, jacobian, gravity_torque = _IIWA7.forward, _IIWA7.jacobian, _IIWA7.gravity_torque
inverse, inverse_from_scratch = _IIWA7.inverse, _IIWA7.inverse_from_scratch
