"""A simulated patient in the brace of a simulated robot, for testing the guidance without a patient
(``pipeline simulate closed-loop``): the arm moves as the patient's intent, the patient's arm
impedance, the robot's Cartesian impedance and the wrench the robot is commanded decide.

The model (each parameter stated, with its source where there is one):

- **The patient's intent**: from a start pose to a target (plane of elevation, elevation; axial
  rotation held), along a minimum-jerk path (Flash & Hogan 1985) whose peak angular speed is drawn
  up to ``max_speed_deg_s`` (60 deg/s: the issue's; therapy movements are slower), held 1 s
  at the target.
- **The patient's arm about that path**: an impedance at the elbow, ``stiffness_n_per_m``
  (100 N/m) with ``damping_ratio`` 0.7. Hand stiffness during reaching is 100 to 300 N/m (Gomi
  & Kawato 1997, Science 277:105); a patient after a tear moves guardedly and is taken at the
  low end. The patient does not react to warnings: with ``advise`` the arm moves as with
  ``off`` (a lab's cue would be theirs to model).
- **The elbow's apparent mass**: ``mass_kg`` (5 kg): the upper arm about the shoulder (2.7 % of
  a 75 kg body, de Leva 1996, about 0.9 kg at the elbow), the forearm in the brace and the
  robot's own apparent Cartesian inertia (4 kg, :class:`pipeline.robot.simulate.Settings`).
  Gravity is the patient's to carry (it is in their intent); velocity-product terms are left out
  (at 60 deg/s they are a few percent of the inertial ones).
- **The robot**: its Cartesian impedance about the episode's start pose (the session's
  positional stiffness, damping ratio 0.7 against the same mass), plus the commanded force at the
  elbow, applied two controller cycles after it arrives (the stack's command controller reads its
  buffer at its next update, and FRI sends it at the cycle after).

The elbow moves on the sphere the humerus allows; the state is (plane of elevation, elevation)
and their rates, integrated at twice the controller's rate (semi-implicit Euler) with the elbow's Jacobian of the
model's own joint (:meth:`pipeline.models.shoulder.Glenohumeral.elbow_jacobian`). Axial rotation
follows the intent exactly (the brace's force cannot turn it).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

from pipeline.errors import PipelineError
from pipeline.models.shoulder import Glenohumeral

SUBSTEPS = 2  # integration steps per controller cycle: 200 Hz at 100 Hz, 40 times the arm's fastest mode (5 rad/s)
COMMAND_DELAY_CYCLES = 2


@dataclass(frozen=True)
class Patient:
    mass_kg: float = 5.0
    stiffness_n_per_m: float = 100.0
    damping_ratio: float = 0.7
    max_speed_deg_s: float = 60.0

    def check(self) -> None:
        for name, value, low, high in (("mass_kg", self.mass_kg, 0.1, 100.0),
                                       ("stiffness_n_per_m", self.stiffness_n_per_m, 1.0, 5000.0),
                                       ("damping_ratio", self.damping_ratio, 0.0, 10.0),
                                       ("max_speed_deg_s", self.max_speed_deg_s, 1.0, 360.0)):
            if not (math.isfinite(value) and low <= value <= high):
                raise PipelineError(f"closed loop: patient {name} {value!r} is not within {low:g} to {high:g}")


@dataclass(frozen=True)
class Episode:
    """One intended movement: from ``start_deg`` to ``target_deg`` (plane of elevation,
    elevation) at axial rotation ``ar_deg``, at peak speed ``peak_speed_deg_s``, after
    ``lead_s`` still and before ``hold_s`` at the target."""

    start_deg: tuple[float, float]
    target_deg: tuple[float, float]
    ar_deg: float
    peak_speed_deg_s: float
    lead_s: float = 0.5
    hold_s: float = 1.0

    @property
    def move_s(self) -> float:
        # A minimum-jerk path's peak speed is 1.875 times its mean.
        amplitude = float(np.hypot(*np.subtract(self.target_deg, self.start_deg)))
        return max(1.875 * amplitude / self.peak_speed_deg_s, 0.3)

    @property
    def duration_s(self) -> float:
        return self.lead_s + self.move_s + self.hold_s

    def intent(self, t_s: float) -> tuple[np.ndarray, np.ndarray]:
        """The intended (plane of elevation, elevation) and their rates at ``t_s``, deg and deg/s."""
        a, b = np.asarray(self.start_deg), np.asarray(self.target_deg)
        s = min(max((t_s - self.lead_s) / self.move_s, 0.0), 1.0)
        blend = s ** 3 * (10 - 15 * s + 6 * s ** 2)
        rate = 30 * s ** 2 * (1 - s) ** 2 / self.move_s if 0.0 < s < 1.0 else 0.0
        return a + (b - a) * blend, (b - a) * rate

    def as_dict(self) -> dict:
        return asdict(self)


def episodes(n: int, seed: int, max_speed_deg_s: float = 60.0) -> list[Episode]:
    """``n`` seeded raises from the middle of the range, where the rotator cuff is least strained
    (55-75 deg of elevation, planes of elevation 0-40 deg), to 80-130 deg, at axial rotation -10
    to 10 deg, at peak speeds of 20 deg/s to ``max_speed_deg_s``. The tendons' strain rises
    towards the end of the range (the inferior subscapularis's above about 100 deg): with a
    threshold near 1.4 % some targets are safe and the others lie beyond it."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        pe = float(rng.uniform(0.0, 40.0))
        start = (pe, float(rng.uniform(55.0, 75.0)))
        target = (float(np.clip(pe + rng.uniform(-10.0, 10.0), 0.0, 50.0)), float(rng.uniform(80.0, 130.0)))
        out.append(Episode(start, target, float(rng.uniform(-10.0, 10.0)),
                           float(rng.uniform(min(20.0, max_speed_deg_s), max_speed_deg_s))))
    return out


class Arm:
    """The braced arm of one episode: :meth:`step` one controller cycle with the force the robot
    applies on top of its impedance; the pose (deg) and the force on the arm (shoulder frame)."""

    def __init__(self, gh: Glenohumeral, patient: Patient, robot_stiffness_n_per_m: float, episode: Episode,
                 rate_hz: float):
        patient.check()
        self.gh, self.patient, self.episode = gh, patient, episode
        self.arm = gh.elbow_in_humerus - gh.gh_in_humerus
        self.dt = 1.0 / (rate_hz * SUBSTEPS)
        m = patient.mass_kg
        self.K_h, self.B_h = patient.stiffness_n_per_m, 2 * patient.damping_ratio * math.sqrt(patient.stiffness_n_per_m * m)
        self.K_r = robot_stiffness_n_per_m
        self.D_r = 2 * 0.7 * math.sqrt(robot_stiffness_n_per_m * m)
        self.t_s = 0.0
        self.q = np.radians(np.asarray(episode.start_deg, dtype=float))  # (pe, se), rad
        self.qd = np.zeros(2)
        self.x0 = self.elbow(self.q)  # the robot's reference: the start pose
        self.force_on_arm = np.zeros(3)  # the robot's: impedance + commanded, shoulder frame

    def angles(self, q: np.ndarray) -> np.ndarray:
        return np.array([q[0], q[1], math.radians(self.episode.ar_deg)])

    def elbow(self, q: np.ndarray) -> np.ndarray:
        return self.gh.humerus_rotation(self.angles(q)) @ self.arm

    def step(self, commanded_n: np.ndarray) -> None:
        """One controller cycle (``SUBSTEPS`` integration steps) with ``commanded_n`` (N, shoulder
        frame, at the elbow) added to the robot's impedance."""
        for _ in range(SUBSTEPS):
            self.t_s += self.dt
            want, want_rate = self.episode.intent(self.t_s)
            q_ref, qd_ref = np.radians(want), np.radians(want_rate)
            x, J = self.elbow(self.q), self.gh.elbow_jacobian(self.angles(self.q))[:, :2]
            xd = J @ self.qd
            x_ref = self.elbow(q_ref)
            xd_ref = self.gh.elbow_jacobian(self.angles(q_ref))[:, :2] @ qd_ref
            robot = self.K_r * (self.x0 - x) - self.D_r * xd + commanded_n
            force = self.K_h * (x_ref - x) + self.B_h * (xd_ref - xd) + robot
            M = self.patient.mass_kg * (J.T @ J)
            self.qd = self.qd + np.linalg.solve(M, J.T @ force) * self.dt
            self.q = self.q + self.qd * self.dt
            self.force_on_arm = robot

    @property
    def pose_deg(self) -> np.ndarray:
        return np.degrees(self.angles(self.q))
