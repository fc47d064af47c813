"""The model's coordinates from a robot's joint angles, one frame at a time: the arm's forward
kinematics to the flange, the session's brace calibration to the humerus, the model's own
glenohumeral joint to its three angles. Offline (the kinematics stage on a robot recording) and
live mode run the same object; it takes the session and the model's joint as typed inputs."""

from __future__ import annotations

import math
from typing import Callable, Protocol

import numpy as np

from pipeline import catalogue
from pipeline.errors import ModelMismatch
from pipeline.kernels.elbow import Setup
from pipeline.kernels.kinematics import Model

Progress = Callable[[int, int], None]

ROBOT_ELBOW_TOLERANCE_M = 0.03  # flange-implied elbow centre vs the model's: beyond it the brace calibration is wrong


class Shoulder(Protocol):
    """The model's glenohumeral joint as the robot's kinematics solve it
    (:class:`pipeline.models.shoulder.Glenohumeral`)."""

    gh_in_humerus: np.ndarray
    elbow_in_humerus: np.ndarray

    def coarse_angles(self, R_target: np.ndarray) -> np.ndarray: ...

    def angles(self, R_target: np.ndarray, guess: np.ndarray) -> tuple[np.ndarray, float]: ...

    def humerus_rotation(self, gh_rad: np.ndarray) -> np.ndarray: ...


class BraceMismatch(ModelMismatch):
    """The arm's pose and the brace calibration put the elbow where the model's arm cannot be:
    the calibration, or the model (a patient's with another upper arm), is not this session's
    (``rotation_deg``, ``elbow_m``: the worst misfit over the frames)."""

    def __init__(self, rotation_deg: float, elbow_m: float):
        self.rotation_deg, self.elbow_m = rotation_deg, elbow_m
        super().__init__(f"channel {catalogue.JOINT_POSITION.topic}: the brace calibration does not fit the model "
                         f"(humerus orientation off by {rotation_deg:.2f} deg, elbow centre by {elbow_m * 1000:.1f} mm; "
                         f"check the session's flange_to_elbow and humerus_in_flange, and that the model's upper arm "
                         f"is the patient's: `pipeline model scale --upper-arm-length`)")


class RobotKinematics:
    """The model's 17 coordinates from the arm's joint angles, one frame at a time: the forward
    kinematics of the session's LBR model to the flange, the session's brace calibration to the
    humerus, the model's own glenohumeral joint to plane_elv, shoulder_elv and axial_rot (solved
    from the previous frame); every other coordinate at the model's default (the robot sees
    neither the scapula nor the thorax). Offline (:func:`robot_coordinates`) and live mode use
    this same object.

    ``session``: the recording's (its brace calibration and LBR model); ``model``: the
    recording's model; ``gh``: its glenohumeral joint (:meth:`pipeline.models.shoulder.Glenohumeral.of`
    the model, on a copy of its default state), on which the angles are solved."""

    def __init__(self, session: Setup, model: Model, gh: Shoulder):
        self.session = session
        self.forward = self.session.arm.forward  # the session's LBR model; bound once, called every frame
        self.gh = gh
        info = model.info
        self.coordinates = info.coordinates
        cs = model.model.getCoordinateSet()
        self.defaults = np.array([cs.get(i).getDefaultValue() for i in range(cs.getSize())])
        self.cols = [info.coordinates.index(c) for c in ("plane_elv", "shoulder_elv", "axial_rot")]
        self.arm = self.gh.elbow_in_humerus - self.gh.gh_in_humerus
        self.guess: np.ndarray | None = None
        self.previous: np.ndarray | None = None
        self.flange: tuple[np.ndarray, np.ndarray] | None = None  # the last frame's flange pose (base frame), for the forces
        self.worst_rotation_deg, self.worst_elbow_m = 0.0, 0.0

    def reset(self) -> None:
        """Forget the previous frames (after a gap in the stream)."""
        self.guess, self.previous = None, None

    def __call__(self, joints: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        self.flange = self.forward(joints)
        R_sh, elbow = self.session.humerus_from_flange(*self.flange)
        if self.guess is None:
            start = self.gh.coarse_angles(R_sh)
        elif self.previous is None:
            start = self.guess
        else:
            start = 2.0 * self.guess - self.previous  # the motion is smooth at 200 Hz: extrapolate
        self.previous = self.guess
        self.guess, residual = self.gh.angles(R_sh, start)
        q = self.defaults.copy() if out is None else out
        if out is not None:
            q[:] = self.defaults
        q[self.cols] = self.guess
        # The brace calibration must agree with the model: the elbow the flange implies against
        # the model's elbow at the fitted angles.
        self.worst_rotation_deg = max(self.worst_rotation_deg, math.degrees(residual))
        self.worst_elbow_m = max(self.worst_elbow_m, float(np.linalg.norm(elbow - R_sh @ self.arm)))
        return q

    def check(self) -> None:
        if self.worst_rotation_deg > 1.0 or self.worst_elbow_m > ROBOT_ELBOW_TOLERANCE_M:
            raise BraceMismatch(self.worst_rotation_deg, self.worst_elbow_m)


def robot_coordinates(joints: np.ndarray, kin: RobotKinematics, progress: Progress
                      ) -> tuple[np.ndarray, tuple[str, ...]]:
    """``kin`` over every frame."""
    q = np.empty((len(joints), len(kin.coordinates)))
    for i, qj in enumerate(joints):
        kin(qj, q[i])
        if i % 200 == 0:
            progress(i + 1, len(joints))
    kin.check()
    return q, kin.coordinates
