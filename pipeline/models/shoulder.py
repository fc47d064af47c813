"""Glenohumeral angles from a humerus orientation, with the model's own joint definition.

The robot measures the humerus (through the brace); the model needs plane_elv, shoulder_elv and
axial_rot. Their meaning is whatever the .osim's GlenoHumeral joint makes of them (its
SpatialTransform axes and functions), so no Euler sequence is assumed: the forward map is
OpenSim's own (the humerus orientation in ground with the rest of the model at its default pose),
evaluated as the product of the joint's own axis rotations once that product is checked against
OpenSim, and the inverse solves it numerically from the previous frame's angles.

Frames: the *shoulder frame* is the model's ground frame moved to the glenohumeral centre; the
session's calibration places it in the robot base.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
from scipy.optimize import least_squares

from pipeline.models import model
from pipeline.models.strain_tables import GH_COORDINATES
from pipeline.kernels.lbr import axis_rotation, rotation_error


NEWTON_TOL = 1e-10  # rad of remaining rotation error (6e-9 deg)
DIFFERENCE_STEP = 1e-7  # rad


class Glenohumeral:
    """The model's glenohumeral joint with the girdle, thorax and elbow at their defaults."""

    def __init__(self, model_file: str | Path):
        """On a private copy of the model at ``model_file`` (the simulator's, the calibration's)."""
        mdl = model.load_private(model_file)
        self._setup(mdl, mdl.initSystem())
        self.model_file: str | None = str(Path(model_file).resolve())  # what the simulator's arm is

    @classmethod
    def of(cls, mdl: Any, default_state: Any) -> "Glenohumeral":
        """On a model already loaded and initialised (a stage's or live mode's, shared): the
        angles are set and realised in a copy of ``default_state`` only, so the model and its
        default state stay as they were. Gives what a private copy gives, bit for bit."""
        gh = cls.__new__(cls)
        gh._setup(mdl, model._opensim().State(default_state))
        gh.model_file = None
        return gh

    def _setup(self, mdl: Any, state: Any) -> None:
        osim = model._opensim()
        self.model = mdl
        self.state = state
        cs = self.model.getCoordinateSet()
        self.coords = [cs.get(c) for c in GH_COORDINATES]
        self.ranges = np.array([(c.getRangeMin(), c.getRangeMax()) for c in self.coords])
        self.humerus = self.model.getBodySet().get("humerus")
        joints = self.model.getJointSet()
        gh_child = joints.get("GlenoHumeral").getChildFrame()
        elbow_parent = joints.get("elbow").getParentFrame()
        self.model.realizePosition(self.state)
        # Both stations in the humerus frame: the joint centre and the elbow centre.
        self.gh_in_humerus = _vec(gh_child.findTransformInBaseFrame().p())
        self.elbow_in_humerus = _vec(elbow_parent.findTransformInBaseFrame().p())
        self.gh_centre = self._station_in_ground(self.gh_in_humerus)  # fixed: the girdle does not move
        self._osim = osim
        self._jacobian: np.ndarray | None = None  # d(rotation error)/d(angles), kept between frames
        self._chain: tuple[np.ndarray, list[np.ndarray], np.ndarray] | None = None
        self._chain = self._rotation_chain()
        # coarse_angles' grid: angles (n, 3) and humerus rotations (n, 3, 3)
        self._grid: tuple[np.ndarray, np.ndarray] | None = None

    def _rotation_chain(self):
        """The joint's rotation as a product, if OpenSim agrees: humerus in ground =
        A Rot(a1, q1) Rot(a2, q2) Rot(a3, q3) B, A the parent frame in ground (the girdle at
        its defaults), a_i the SpatialTransform's rotation axes (each coordinate through a
        linear function of slope 1, intercept 0), B the humerus in the child frame. A realise of
        the whole model per evaluation costs 35 us, this 5 us, and the live frame's pose solve
        takes three. Checked against OpenSim at 40 poses (within 1e-12); None (use OpenSim) when
        the joint is of another form or the check fails."""
        osim = model._opensim()
        joint = osim.CustomJoint.safeDownCast(self.model.getJointSet().get("GlenoHumeral"))
        if joint is None:
            return None
        spatial = joint.getSpatialTransform()
        axes = []
        for i, name in enumerate(GH_COORDINATES):
            transform_axis = spatial.getTransformAxis(i)
            function = osim.LinearFunction.safeDownCast(transform_axis.getFunction())
            names = transform_axis.getCoordinateNamesInArray()
            if (function is None or names.getSize() != 1 or names.get(0) != name or function.getSlope() != 1.0
                    or function.getIntercept() != 0.0):
                return None
            axis = _vec(transform_axis.getAxis())
            axes.append(axis / np.linalg.norm(axis))
        for i in range(3, 6):  # no translation may depend on the angles
            if spatial.getTransformAxis(i).getCoordinateNamesInArray().getSize() != 0:
                return None
        A = _rotation_of(joint.getParentFrame().getTransformInGround(self.state))
        B = _rotation_of(joint.getChildFrame().findTransformInBaseFrame()).T
        self._chain = (A, axes, B)
        rng = np.random.default_rng(0)
        for x in rng.uniform(self.ranges[:, 0], self.ranges[:, 1], size=(40, 3)):
            if np.max(np.abs(self.humerus_rotation(x) - self._opensim_rotation(x))) > 1e-12:
                return None
        return self._chain

    def _station_in_ground(self, station: np.ndarray) -> np.ndarray:
        return _vec(self.humerus.findStationLocationInGround(self.state, self._vec3(station)))

    def _vec3(self, v):
        return model._opensim().Vec3(*map(float, v))

    def humerus_rotation(self, gh_rad: np.ndarray) -> np.ndarray:
        """Rotation (3, 3) of the humerus frame in the model's ground at the given angles (rad)."""
        if self._chain is not None:
            A, axes, B = self._chain
            R = A
            for axis, angle in zip(axes, gh_rad):
                R = R @ axis_rotation(axis, float(angle))
            return R @ B
        return self._opensim_rotation(gh_rad)

    def _opensim_rotation(self, gh_rad: np.ndarray) -> np.ndarray:
        for c, v in zip(self.coords, gh_rad):
            c.setValue(self.state, float(v), False)
        self.model.realizePosition(self.state)
        r = self.humerus.getTransformInGround(self.state).R().asMat33()
        return np.array([[r.get(i, j) for j in range(3)] for i in range(3)])

    def elbow_in_shoulder(self, gh_rad: np.ndarray) -> np.ndarray:
        """Elbow centre relative to the GH centre, in the shoulder frame (m)."""
        R = self.humerus_rotation(gh_rad)
        return R @ (self.elbow_in_humerus - self.gh_in_humerus)

    def elbow_jacobian(self, gh_rad: np.ndarray) -> np.ndarray:
        """How the elbow centre moves (shoulder frame) with each angle at ``gh_rad``: (3, 3), m/rad,
        column i for angle i. By the chain, analytically (d Rot(a, q)/dq = [a]x Rot(a, q)):
        column i is A R1..R(i-1) (a_i x R_i..R3 B arm); by forward differences without it."""
        arm = self.elbow_in_humerus - self.gh_in_humerus
        out = np.empty((3, 3))
        if self._chain is None:
            at = self.humerus_rotation(gh_rad) @ arm
            for i in range(3):
                step = np.array(gh_rad, dtype=float)
                step[i] += 1e-7
                out[:, i] = (self.humerus_rotation(step) @ arm - at) / 1e-7
            return out
        A, axes, B = self._chain
        rotations = [axis_rotation(a, float(q)) for a, q in zip(axes, gh_rad)]
        v = B @ arm
        tail = [v, v, v]  # R_i..R3 B arm, from the last angle back
        for i in (2, 1, 0):
            v = rotations[i] @ v
            tail[i] = v
        head = A
        for i in range(3):
            (x, y, z), (u, v, w) = axes[i], tail[i]
            out[:, i] = head @ np.array([y * w - z * v, z * u - x * w, x * v - y * u])  # a_i x tail (np.cross: 10 us)
            head = head @ rotations[i]
        return out

    def coarse_angles(self, R_target: np.ndarray) -> np.ndarray:
        """A starting point for :meth:`angles` with no previous frame: the best of a 30 deg grid.

        The grid's 504 humerus orientations are computed once (35 ms) and kept: a live stream's
        first frame, or its first after a gap, then takes a vector operation, not 504 model
        evaluations. Closest means the largest trace of ``R_target @ R.T`` (the smallest angle)."""
        if self._grid is None:
            x = np.radians([(pe, se, ar) for pe in range(-30, 181, 30) for se in range(10, 171, 20)
                            for ar in range(-90, 91, 30)])
            self._grid = (x, np.stack([self.humerus_rotation(v) for v in x]))
        x, R = self._grid
        return x[int(np.argmax(np.einsum("ij,nij->n", R_target, R)))].copy()

    def angles(self, R_target: np.ndarray, guess: np.ndarray) -> tuple[np.ndarray, float]:
        """The angles (rad) whose humerus orientation is closest to ``R_target`` (shoulder frame),
        starting from ``guess``; returns (angles, remaining rotation error in rad).

        Newton steps on the rotation error with the Jacobian kept from earlier frames (and
        Broyden-updated each step) while it still contracts the error tenfold a step (between
        200 Hz frames it does: one model evaluation a step, 0.2 ms a frame instead of scipy's
        2 ms); a forward-difference Jacobian when it does not; Levenberg-Marquardt when Newton fails to converge (near the
        singularity at zero elevation, say). Converged means NEWTON_TOL."""
        x = np.array(guess, dtype=float)
        r = rotation_error(R_target, self.humerus_rotation(x))
        err = float(np.linalg.norm(r))
        fresh = False
        for _ in range(12):
            if err < NEWTON_TOL:
                return x, err
            if self._jacobian is None:
                self._jacobian, fresh = self._difference_jacobian(R_target, x, r), True
            try:
                step = np.linalg.solve(self._jacobian, -r)
            except np.linalg.LinAlgError:
                break
            x_new = x + step
            r_new = rotation_error(R_target, self.humerus_rotation(x_new))
            err_new = float(np.linalg.norm(r_new))
            if err_new > 0.1 * err and err_new > NEWTON_TOL:
                if fresh:
                    if err_new >= err:
                        break
                else:
                    self._jacobian = None  # stale: recompute it at the current point
                    continue
            # Broyden's update keeps the kept Jacobian consistent with the step just taken.
            self._jacobian = self._jacobian + np.outer(r_new - r - self._jacobian @ step, step) / (step @ step)
            x, r, err, fresh = x_new, r_new, err_new, False
        if err < NEWTON_TOL:
            return x, err
        self._jacobian = None

        def residual(v):
            return rotation_error(R_target, self.humerus_rotation(v))

        sol = least_squares(residual, x, method="lm", xtol=1e-14, ftol=1e-14, gtol=1e-14, max_nfev=400)
        return sol.x, float(np.linalg.norm(sol.fun))

    def _difference_jacobian(self, R_target: np.ndarray, x: np.ndarray, r: np.ndarray) -> np.ndarray:
        J = np.empty((3, 3))
        for j in range(3):
            xj = x.copy()
            xj[j] += DIFFERENCE_STEP
            J[:, j] = (rotation_error(R_target, self.humerus_rotation(xj)) - r) / DIFFERENCE_STEP
        return J


def _rotation_of(transform) -> np.ndarray:
    # The transform stays referenced while its rotation is read (R() is a view into it).
    m = transform.R().asMat33()
    return np.array([[m.get(i, j) for j in range(3)] for i in range(3)])


def _vec(v) -> np.ndarray:
    return np.array([v[0], v[1], v[2]], dtype=float)


def rotation_x(deg: float) -> np.ndarray:
    a = math.radians(deg)
    return np.array([[1, 0, 0], [0, math.cos(a), -math.sin(a)], [0, math.sin(a), math.cos(a)]])
