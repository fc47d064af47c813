"""Shoulder calibration: the glenohumeral centre in the robot's base frame from a calibration
movement (``pipeline calibrate shoulder BAG``).

With the brace on, the subject's arm is swung about the shoulder with the elbow straight: the
elbow centre (the arm's forward kinematics plus the brace's ``flange_to_elbow``) then moves on a
sphere about the GH centre. The fit:

1. algebraic least squares (|p|^2 = 2 c.p + d, linear in c and d = r^2 - |c|^2): a start that
   needs no guess;
2. geometric refinement of the distances |p - c| - r with scipy's ``least_squares`` and a robust
   loss (``soft_l1``, its scale 3 x the start's median absolute residual, at least 0.1 mm): a
   few samples where the shoulder shifted or the brace slipped do not pull the centre.

Reported: the centre and radius, the residual (RMS distance of the samples to the sphere, mm),
the angle range (the largest angle between two elbow directions seen from the centre, deg) and
the centre's uncertainty. The samples of a smooth movement are not independent (at 100 Hz,
neighbours carry the same error: soft tissue, the scapula's own motion), so the uncertainty is a
delete-a-block jackknife: the movement cut into ``JACKKNIFE_BLOCKS`` contiguous parts, the fit
repeated without each, the centre's standard error from their spread (the norm of its three
components, mm). It is large when the movement covers a small cap or a single plane (a circle's
centre is free along its axis), or when the residual varies along the movement. A movement
under ``MIN_RANGE_DEG`` is refused; an uncertainty above ``UNCERTAINTY_WARN_MM`` is a warning.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pipeline.store.atomic import replacing
from pipeline.errors import PipelineError
from pipeline.robot.session import Session

MIN_RANGE_DEG = 20.0
UNCERTAINTY_WARN_MM = 3.0
JACKKNIFE_BLOCKS = 10
_MAX_PAIRS_SAMPLES = 1500  # the angle range over at most this many samples (pairwise: n^2 / 2)


@dataclass(frozen=True)
class SphereFit:
    center_m: np.ndarray  # (3,) base frame
    radius_m: float
    residual_mm: float  # RMS distance of the samples to the sphere
    angle_range_deg: float
    center_uncertainty_mm: float
    samples: int
    warnings: tuple[str, ...] = field(default=())

    def as_dict(self) -> dict:
        return {"center_m": [round(float(x), 6) for x in self.center_m], "radius_m": round(self.radius_m, 6),
                "residual_mm": round(self.residual_mm, 4), "angle_range_deg": round(self.angle_range_deg, 3),
                "center_uncertainty_mm": round(self.center_uncertainty_mm, 3), "samples": self.samples,
                "warnings": list(self.warnings)}


def elbow_points(session: Session, joints: np.ndarray) -> np.ndarray:
    """(n, 3) elbow centres in the base frame from (n, 7) joint angles (rad)."""
    offset = np.asarray(session.flange_to_elbow, dtype=float)
    out = np.empty((len(joints), 3))
    for i, q in enumerate(joints):
        p, R = session.arm.forward(q)
        out[i] = p + R @ offset
    return out


def _algebraic(points: np.ndarray) -> tuple[np.ndarray, float]:
    A = np.column_stack([2.0 * points, np.ones(len(points))])
    b = (points ** 2).sum(axis=1)
    sol, *_ = np.linalg.lstsq(A, b, rcond=None)
    c = sol[:3]
    return c, math.sqrt(max(sol[3] + c @ c, 0.0))


def angle_range_deg(points: np.ndarray, center: np.ndarray) -> float:
    """The largest angle between two of the points' directions from ``center`` (deg)."""
    step = max(1, len(points) // _MAX_PAIRS_SAMPLES)
    u = points[::step] - center
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    return float(np.degrees(np.arccos(np.clip((u @ u.T).min(), -1.0, 1.0))))


def fit_sphere(points: np.ndarray, where: str = "calibration") -> SphereFit:
    """The robust sphere through ``points`` (n, 3; m), described above."""
    from scipy.optimize import least_squares

    points = np.asarray(points, dtype=float)
    if len(points) < 10 or not np.isfinite(points).all():
        raise PipelineError(f"{where}: {len(points)} elbow positions (finite ones needed, at least 10)")
    c0, r0 = _algebraic(points)
    start = np.linalg.norm(points - c0, axis=1) - r0
    scale = max(3.0 * float(np.median(np.abs(start))), 1e-4)

    def distances(x):
        return np.linalg.norm(points - x[:3], axis=1) - x[3]

    def jac(x):
        d = points - x[:3]
        n = np.linalg.norm(d, axis=1, keepdims=True)
        return np.column_stack([-d / n, -np.ones(len(points))])

    def solve(idx, x0):
        return least_squares(lambda x: distances(x)[idx], x0, jac=lambda x: jac(x)[idx], loss="soft_l1",
                             f_scale=scale, x_scale="jac").x

    everything = np.arange(len(points))
    x = solve(everything, np.r_[c0, r0])
    center, radius = x[:3], float(x[3])
    residual_mm = float(np.sqrt(np.mean(distances(x) ** 2)) * 1e3)
    # Delete-a-block jackknife over contiguous stretches of the movement: neighbouring samples
    # share their errors, so blocks, not samples, are the independent pieces.
    blocks = np.array_split(everything, JACKKNIFE_BLOCKS)
    centres = np.array([solve(np.setdiff1d(everything, b, assume_unique=True), x)[:3] for b in blocks])
    spread = centres - centres.mean(axis=0)
    uncertainty_mm = float(np.sqrt((len(blocks) - 1) / len(blocks) * (spread ** 2).sum()) * 1e3)
    span = angle_range_deg(points, center)
    if span < MIN_RANGE_DEG:
        raise PipelineError(f"{where}: the calibration movement spans {span:.1f} deg about the fitted centre, under "
                            f"{MIN_RANGE_DEG:g} deg: too small to place the shoulder; swing the arm further about the "
                            f"shoulder (40 deg or more, in two planes) and record again")
    warnings = []
    if not uncertainty_mm <= UNCERTAINTY_WARN_MM:
        warnings.append(f"the centre is uncertain by about {uncertainty_mm:.1f} mm (jackknife over {len(blocks)} parts "
                        f"of the movement; residual {residual_mm:.2f} mm, range {span:.0f} deg): swing the arm over a "
                        f"wider range, in two planes")
    return SphereFit(center, radius, residual_mm, span, uncertainty_mm, len(points), tuple(warnings))


def calibrate(bag: str | Path, session: Session | None = None) -> tuple[SphereFit, Session]:
    """The sphere fit of a calibration bag (file or rosbag2 folder), and the session it used
    (its robot model and robot_name as the ingest recognised them)."""
    from pipeline.sources import ros2
    from pipeline.robot.channels import JOINT_POSITION

    channels, meta, _ = ros2.read_session(bag, session)
    used = Session.from_metadata(meta["recording"], bag)
    joints = next(c for c in channels if c.topic == JOINT_POSITION)
    return fit_sphere(elbow_points(used, joints.values), str(bag)), used


def write_session_toml(out: str | Path, center: np.ndarray, config: str | Path | None, comment: str) -> Path:
    """The session TOML ``config`` (or an empty one) with ``shoulder_in_base`` replaced by
    ``center``, everything else kept as written; checked by reading it back. Atomic."""
    out = Path(out)
    text = Path(config).read_text() if config else ""
    line = f"shoulder_in_base = [{', '.join(f'{x:.5f}' for x in center)}]  # m, {comment}"
    lines = text.splitlines()
    pattern = re.compile(r"\s*shoulder_in_base\s*=")
    start = next((i for i, s in enumerate(lines) if pattern.match(s)), None)
    if start is None:  # a session TOML has top-level keys only (no tables): the end is safe
        lines.append(line)
    else:
        end, depth = start, 0
        for end in range(start, len(lines)):  # an array may span lines
            depth += lines[end].split("#", 1)[0].count("[") - lines[end].split("#", 1)[0].count("]")
            if depth <= 0:
                break
        lines[start:end + 1] = [line]
    new_text = "\n".join(lines) + "\n"
    with replacing(out) as tmp:
        tmp.write_text(new_text)
        check = Session.from_toml(tmp)
        if not np.allclose(check.shoulder_in_base, np.round(center, 5)):
            raise PipelineError(f"{out}: shoulder_in_base did not read back as written")
    return out
