"""Strain-aware guidance, one frame at a time: how near each rotator-cuff tendon is to its
threshold, how soon the current movement would take it there, the way back on the active strain
map, and a restoring force at the elbow (docs/method/guidance.md).

Per frame, from the pose and velocity of the glenohumeral angles, the activations and the tendon
strain of the eight elements (:data:`pipeline.catalogue.RC_ELEMENTS`), against the patient's
safety profile (:class:`pipeline.safety.Safety`: the thresholds, ``warning_margin_pp``,
``horizon_s``, ``max_force_n``):

- **margin** (percentage points): threshold minus strain;
- **time to threshold** (s): the strain predicted along the current velocity, held constant over
  ``horizon_s``, the activations carried along at their current rate (smoothed over
  ``activation_rate_s``): the strain tables at the predicted poses and activations, at
  ``horizon_steps`` instants, and the first instant it reaches the threshold, linearly between
  them; 0 when the element is over it, NaN when the horizon ends first;
- **zone**: 2 (over) when the strain is above its threshold (as the maps' unsafe bits); 1
  (warning) when the margin is below ``warning_margin_pp`` or the threshold is reached within
  the horizon; 0 (safe) otherwise;
- **renewals**: the prediction and the contour below are the step's dearest parts; each is
  renewed ``renew_hz`` times a second, in turn, on frames chosen by their stamps (offline and
  live alike). Between renewals the time to threshold counts down from its last prediction and
  the way back is taken from the last contour, at the frame's own pose;
- **the threshold contour** of the active map (every element's map at the current axial rotation
  and activations, against its own threshold: a pose is unsafe where any element is over), found
  on the grid's edges by linear interpolation, and its point nearest the pose in the map's plane
  (plane of elevation, elevation, degrees) with its distance;
- **the way back**, the force's target: the path's latest pose where every element was safe, once
  the arm has left it (the arm was there with the activations it needed there, which a map at
  one activation cannot say; when a tendon is over from effort the map is often over
  everywhere); with no such pose since the last restart, the contour's nearest point (towards it
  from an unsafe pose, away from it from a safe one);
- **the strains seen** (``remember``): each element's highest strain at each grid node the arm
  has been nearest to, this session; the prediction takes the higher of it and the tables';
- **the restoring force** (N, shoulder frame, at the elbow): along the way back, as the elbow
  moves for it (the joint's own kinematics), of magnitude ``max_force_n`` times the frame's level
  of danger (0 when safe, rising to 1 as the margin falls to 0 or the time to threshold to 0, and
  held at 1 from an over frame until every element is safe again), changed at most
  ``max_force_n / ramp_s`` per second, so that it is continuous, never above ``max_force_n``, and
  back to exactly zero within ``ramp_s`` of the first safe frame. A frame with no activations
  (its solve skipped) ramps the force towards zero;
- **restarts**: frames further apart than ``max_gap_s`` (the session's) restart the guidance, as
  live mode does at such a gap.

:class:`Guide` holds the force between frames: offline, the stage steps it through a recording's
frames; live, the same object steps through the stream's. No I/O, no model loading: the strain
tables and the elbow's kinematics come in as arguments.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from pipeline.catalogue import GUIDANCE_WAY_BACK_NAMES, RC_ELEMENTS
from pipeline.kernels.tables import MIN_ACTIVATION, StrainTables
from pipeline.safety import Safety

SAFE, WARNING, OVER = 0.0, 1.0, 2.0
_N = len(RC_ELEMENTS)


@dataclass(frozen=True)
class Params:
    """How the guidance works it out; what it guards (thresholds, margin, horizon, force bound)
    is the patient's :class:`~pipeline.safety.Safety` profile."""

    # instants along the horizon at which the strain is predicted
    horizon_steps: int = field(default=10, metadata={"minimum": 1, "maximum": 1000})
    # the least time (s) from no force to the profile's largest
    ramp_s: float = field(default=0.25, metadata={"minimum": 0.001, "maximum": 10.0})
    # The prediction along the velocity and the threshold contour are each renewed this often
    # (Hz), in turn, on frames of their own: together they are four fifths of the step, which at
    # the robot's rate would leave the frame loop too little room (bench guidance). In between,
    # the time to threshold counts down from its prediction and the way back is the nearest point
    # of the last contour. Every frame has its own margin, zone, level and force.
    renew_hz: float = field(default=50.0, metadata={"minimum": 0, "above": True, "maximum": 10_000.0})
    # The activations' rate (smoothed over this time constant, s) carries them along the horizon
    # with the pose: a raise against the robot needs more effort the higher it goes, which the
    # strain at the current activations does not see coming. 0: activations held.
    activation_rate_s: float = field(default=0.05, metadata={"minimum": 0, "maximum": 10.0})
    # The session's own strains join the prediction: each element's highest strain seen at each
    # node of the strain tables' grid (the nearest to the frame's pose) since the session began.
    # Where the effort of being there is what raises the strain, the pose's last visit says so,
    # and a map at the current activations cannot. False: the tables alone.
    remember: bool = True


@dataclass
class FrameGuidance:
    """One frame's guidance rows (each overwritten by :meth:`Guide.step`)."""

    margin: np.ndarray = field(default_factory=lambda: np.full(_N, np.nan))  # pp
    zone: np.ndarray = field(default_factory=lambda: np.full(_N, np.nan))
    time_to_threshold: np.ndarray = field(default_factory=lambda: np.full(_N, np.nan))  # s
    way_back: np.ndarray = field(default_factory=lambda: np.full(len(GUIDANCE_WAY_BACK_NAMES), np.nan))
    force: np.ndarray = field(default_factory=lambda: np.zeros(3))  # N, shoulder frame


def contour_points(values: np.ndarray, pe: np.ndarray, se: np.ndarray) -> np.ndarray:
    """Points (n, 2: plane of elevation, elevation in deg) where ``values`` (n_pe, n_se; positive:
    unsafe) changes sign along the grid's edges, each by linear interpolation along its edge."""
    unsafe = values > 0
    points = []
    for axis in (0, 1):
        a = values[:-1, :] if axis == 0 else values[:, :-1]
        b = values[1:, :] if axis == 0 else values[:, 1:]
        i, j = np.nonzero(unsafe[:-1, :] != unsafe[1:, :] if axis == 0 else unsafe[:, :-1] != unsafe[:, 1:])
        frac = a[i, j] / (a[i, j] - b[i, j])
        if axis == 0:
            points.append(np.column_stack([pe[i] + frac * (pe[i + 1] - pe[i]), se[j]]))
        else:
            points.append(np.column_stack([pe[i], se[j] + frac * (se[j + 1] - se[j])]))
    return np.concatenate(points)


class Columns:
    """The strain tables' columns for one frame: each element's strain over l_MT at its
    activation (bilinear, as :meth:`StrainTables.strain_of` and the maps interpolate), and its
    running maximum, from rows laid out once so that a frame gathers eight contiguous rows."""

    def __init__(self, tables: StrainTables):
        self.tables = tables
        self.rows = np.ascontiguousarray(tables.strain.transpose(0, 2, 1), dtype=np.float64)  # (8, n_a, n_l)
        self.highest_rows = np.maximum.accumulate(self.rows, axis=2)
        self.start = tables.lmt_axis[:, 0].copy()
        self.step = tables.lmt_axis[:, 1] - tables.lmt_axis[:, 0]
        self.e = np.arange(_N)
        self.strain = np.empty((_N, tables.lmt_axis.shape[1]))
        self.highest = np.empty_like(self.strain)

    def at(self, activation: np.ndarray) -> None:
        """This frame's columns (``strain``, ``highest``: (8, n_l) %) at the activations (8,)."""
        t = self.tables
        fa = np.clip(np.maximum(activation, MIN_ACTIVATION), 0.0, 1.0) / t.grid.activation_step
        ia = np.minimum(fa.astype(int), len(t.activations) - 2)
        wa = (fa - ia)[:, None]
        e = self.e
        np.add((1 - wa) * self.rows[e, ia], wa * self.rows[e, ia + 1], out=self.strain)
        np.add((1 - wa) * self.highest_rows[e, ia], wa * self.highest_rows[e, ia + 1], out=self.highest)

    def strain_of(self, lmt: np.ndarray) -> np.ndarray:
        """Strain (%) at l_MT (k, 8) m, linear along each element's column."""
        n_l = self.strain.shape[1]
        fl = np.clip((lmt - self.start) / self.step, 0, n_l - 1.000001)
        il = fl.astype(int)
        wl = fl - il
        e = self.e
        return (1 - wl) * self.strain[e, il] + wl * self.strain[e, il + 1]

    def strain_at(self, lmt: np.ndarray, activation: np.ndarray) -> np.ndarray:
        """Strain (%) at l_MT (k, 8) m and activations (k, 8), bilinear in the tables (as
        :meth:`at` then :meth:`strain_of`, with an activation per row)."""
        t = self.tables
        n_l = self.strain.shape[1]
        fa = np.clip(np.maximum(activation, MIN_ACTIVATION), 0.0, 1.0) / t.grid.activation_step
        ia = np.minimum(fa.astype(int), len(t.activations) - 2)
        wa = fa - ia
        fl = np.clip((lmt - self.start) / self.step, 0, n_l - 1.000001)
        il = fl.astype(int)
        wl = fl - il
        rows, e = self.rows, self.e
        low = (1 - wl) * rows[e, ia, il] + wl * rows[e, ia, il + 1]
        high = (1 - wl) * rows[e, ia + 1, il] + wl * rows[e, ia + 1, il + 1]
        return (1 - wa) * low + wa * high

    def threshold_lengths(self, thresholds: np.ndarray) -> np.ndarray:
        """Per element, the musculotendon length (m) at which its strain first reaches its
        threshold; +inf where it never does, -inf where it does from the table's shortest length.
        Tendon strain rises with l_MT but for a dip of up to 0.02 pp near 1.9 % at high
        activations: the first length is taken (the columns' running maximum, interpolated
        between activations, which reaches it no later), so such a pose counts as over."""
        highest = self.highest
        first = (highest < thresholds[:, None]).sum(axis=1)  # first index at or above the threshold
        n_l = highest.shape[1]
        out = np.full(_N, np.inf)
        out[first == 0] = -np.inf
        k = np.nonzero((first > 0) & (first < n_l))[0]
        i = first[k]
        s0, s1 = highest[k, i - 1], highest[k, i]
        frac = (thresholds[k] - s0) / np.where(s1 > s0, s1 - s0, 1.0)
        out[k] = self.start[k] + (i - 1 + frac) * self.step[k]
        return out


class Guide:
    """The guidance of one session's frames, in order (:meth:`step`); holds the restoring force
    between them.

    Parameters
    ----------
    tables : StrainTables
        The recording model's strain tables (predictions and the active map).
    path_model : str
        The strain channel's path model (``repaired`` or ``opensim``).
    elbow_motion : callable ``(gh_rad (3,)) -> (3, 3)``
        How the elbow centre moves in the shoulder frame with each glenohumeral angle (m/rad,
        column per angle): the model's joint
        (:meth:`~pipeline.models.shoulder.Glenohumeral.elbow_jacobian`).
    p : Params
    safety : Safety
        The patient's profile: thresholds, warning margin, horizon and the largest force.
    max_gap_s : float
        Frames further apart than this are of two stretches of the stream: the guidance restarts
        between them (:meth:`restart`), as live mode restarts its estimators at such a gap (the
        session's ``max_gap_s``), so that offline and live restart on the same frames.
    """

    def __init__(self, tables: StrainTables, path_model: str, elbow_motion: Callable[[np.ndarray], np.ndarray],
                 p: Params, safety: Safety, max_gap_s: float = math.inf):
        self.tables, self.path_model, self.elbow_motion, self.p = tables, path_model, elbow_motion, p
        self.max_gap_s = max_gap_s
        self.safety = safety
        self.thresholds = np.asarray(safety.per_element(), dtype=float)
        k = p.horizon_steps
        self.tau = safety.horizon_s * np.arange(1, k + 1) / k  # (k,) s
        self.unsafe_by = np.empty((len(tables.pe), len(tables.se)))  # m: > 0 where some element is over
        self.columns = Columns(tables)
        self.out = FrameGuidance()
        self.still = np.zeros(3)
        self.seen = np.full((len(tables.ar), len(tables.pe), len(tables.se), _N), -np.inf)  # %
        self.axes = [(ax[0], ax[1] - ax[0], len(ax) - 1) for ax in (tables.ar, tables.pe, tables.se)]
        self.restart()

    def forget(self) -> None:
        """A new session: :meth:`restart`, and the strains seen forgotten."""
        self.seen.fill(-np.inf)
        self.restart()

    def _nodes(self, poses: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The grid's nearest node (ar, pe, se indices) of each pose (k, 3: pe, se, ar deg)."""
        out = []
        for (start, step, last), col in zip(self.axes, (2, 0, 1)):
            out.append(np.clip(np.rint((poses[:, col] - start) / step), 0, last).astype(np.intp))
        return out[0], out[1], out[2]

    def restart(self) -> None:
        """A new stream (or a gap in it): no force, no frame before, nothing predicted; the
        strains seen (``remember``) are the session's and stay (:meth:`forget` clears them)."""
        self.force = np.zeros(3)
        self.t_prev: float | None = None
        self.renewed_s = -np.inf  # when the last renewal was due
        self.renew_contour = False  # which renewal comes next: the prediction, then the contour
        self.predicted_ttt = np.full(_N, np.nan)  # s, as predicted at predicted_s
        self.predicted_s = np.nan
        self.contour = np.empty((0, 2))  # the last threshold contour's points (deg)
        self.last_safe = np.full(2, np.nan)  # the path's latest pose with every element safe (deg)
        self.holding = False  # over since the last safe frame: the level held at 1
        self.activation_prev, self.activation_prev_s = np.full(_N, np.nan), np.nan
        self.activation_rate = np.zeros(_N)  # 1/s, smoothed over activation_rate_s
        self.elbow_jacobian = np.zeros((3, 2))  # m/rad: the elbow's motion per (plane, elevation)

    def step(self, t_s: float, gh_deg: np.ndarray, gh_velocity_deg_s: np.ndarray, activation: np.ndarray,
             strain: np.ndarray) -> FrameGuidance:
        """The frame at ``t_s`` (s): angles (3, deg), their velocity (3, deg/s), the eight
        elements' activations and tendon strain (%). Returns the rows (overwritten next frame)."""
        out, p = self.out, self.p
        most_force = self.safety.max_force_n
        if self.t_prev is not None and t_s - self.t_prev > self.max_gap_s:
            self.restart()
        dt = 0.0 if self.t_prev is None else max(t_s - self.t_prev, 0.0)
        self.t_prev = t_s
        target = np.zeros(3)
        # One sum is finite only if every term is (NaN and +-inf propagate): 3 checks in one.
        if math.isfinite(float(activation.sum() + strain.sum() + gh_deg.sum())):
            velocity = gh_velocity_deg_s if math.isfinite(float(gh_velocity_deg_s.sum())) else self.still
            self._activation_rate(t_s, activation)
            if p.remember:
                node = self._nodes(gh_deg[None, :])
                seen = self.seen[node[0][0], node[1][0], node[2][0]]
                np.maximum(seen, strain, out=seen)
            level = self._assess(t_s, gh_deg, velocity, activation, strain)
            if level > 0 and np.isfinite(out.way_back[3]):
                target = most_force * level * self._elbow_direction(out.way_back[3:5])
        else:
            for row in (out.margin, out.zone, out.time_to_threshold, out.way_back):
                row.fill(np.nan)
        # At most max_force/ramp_s per second towards the target: inside the ball of max_force
        # (both ends are), continuous, and exactly zero ramp_s after the target is.
        change = target - self.force
        most = most_force / p.ramp_s * dt
        size = float(np.sqrt(change @ change))
        force = self.force + (change if size <= most else change * (most / size))
        norm = float(np.sqrt(force @ force))
        if norm > most_force:  # rounding at the bound
            force *= most_force / norm
        self.force = force
        out.force[:] = force
        return out

    def _assess(self, t_s: float, gh_deg: np.ndarray, velocity: np.ndarray, activation: np.ndarray,
                strain: np.ndarray) -> float:
        out, p, theta, safety = self.out, self.p, self.thresholds, self.safety
        np.subtract(theta, strain, out=out.margin)
        # A renewal is due every 1 / (2 renew_hz) s of the stamps (so offline and live renew on
        # the same frames), the prediction and the contour in turn; after a restart, both.
        first = not np.isfinite(self.renewed_s)
        if first or t_s - self.renewed_s >= 0.5 / p.renew_hz - 1e-9:
            self.renewed_s = t_s
            self.columns.at(activation)
            if first or not self.renew_contour:
                self._predict(t_s, gh_deg, velocity, activation, strain)
                self._renew_elbow_jacobian(gh_deg)
            if first or self.renew_contour:
                self._renew_contour(gh_deg)
            self.renew_contour = not self.renew_contour
        ttt = out.time_to_threshold
        np.subtract(self.predicted_ttt, t_s - self.predicted_s, out=ttt)  # NaN stays NaN
        np.maximum(ttt, 0.0, out=ttt)
        over = strain > theta
        ttt[over] = 0.0
        warned = (out.margin < safety.warning_margin_pp) | np.isfinite(ttt)
        out.zone[:] = np.where(over, OVER, np.where(warned, WARNING, SAFE))
        # The danger level: 0 safe, 1 at the threshold (by the margin, or by the time to it).
        by_margin = np.clip(1.0 - out.margin / safety.warning_margin_pp, 0.0, 1.0)
        by_time = np.where(np.isfinite(ttt), 1.0 - ttt / safety.horizon_s, 0.0)
        level = float(np.max(np.maximum(by_margin, by_time)))
        # From an over frame the level holds at 1 until every element is safe again: a force
        # falling with the margin would let the arm settle at the threshold, half its frames over.
        if over.any():
            self.holding = True
        elif level == 0.0:
            self.holding = False
        if self.holding:
            level = 1.0
        else:
            if level == 0.0:
                self.last_safe[:] = gh_deg[:2]
        self._way_back(gh_deg, bool(over.any()))
        out.way_back[5] = level
        return level

    def _activation_rate(self, t_s: float, activation: np.ndarray) -> None:
        """The activations' rate since the last frame that had them, smoothed (first order)."""
        smoothing, dt = self.p.activation_rate_s, t_s - self.activation_prev_s
        if smoothing > 0 and dt > 0:  # NaN before the first frame with activations
            gain = 1.0 - math.exp(-dt / smoothing)
            self.activation_rate += gain * ((activation - self.activation_prev) / dt - self.activation_rate)
        self.activation_prev[:] = activation
        self.activation_prev_s = t_s

    def _predict(self, t_s: float, gh_deg: np.ndarray, velocity: np.ndarray, activation: np.ndarray,
                 strain: np.ndarray) -> None:
        """The time to each threshold along the current velocity, the activations carried along
        by their rate: l_MT as the strain stage reads it (the cubic spline)."""
        theta = self.thresholds
        poses = gh_deg + self.tau[:, None] * velocity
        lengths = self.tables.lengths(poses, self.path_model)
        if self.p.activation_rate_s > 0:
            predicted = self.columns.strain_at(lengths, activation + self.tau[:, None] * self.activation_rate)
        else:
            predicted = self.columns.strain_of(lengths)  # (k, 8)
        if self.p.remember:
            np.maximum(predicted, self.seen[self._nodes(poses)], out=predicted)
        before = np.vstack([strain, predicted[:-1]])
        reached = predicted > theta
        first = np.where(reached.any(axis=0), reached.argmax(axis=0), -1)
        ttt = self.predicted_ttt
        ttt.fill(np.nan)
        cols = np.nonzero(first >= 0)[0]
        if len(cols):
            k = first[cols]
            s0, s1 = before[k, cols], predicted[k, cols]
            t0 = np.where(k > 0, self.tau[np.maximum(k - 1, 0)], 0.0)
            frac = np.clip((theta[cols] - s0) / np.where(s1 > s0, s1 - s0, 1.0), 0.0, 1.0)
            ttt[cols] = t0 + frac * (self.tau[k] - t0)
        self.predicted_s = t_s

    def _renew_contour(self, gh_deg: np.ndarray) -> None:
        """The active map's threshold contour at the current axial rotation and activations (the
        frame's columns). A node is unsafe where some element's l_MT is at least the length at
        which its strain reaches its threshold at its activation: the map's own test, without
        the map."""
        tables = self.tables
        lmt = tables.layer_lengths(float(gh_deg[2]), self.path_model)
        reach = self.columns.threshold_lengths(self.thresholds)
        np.max(lmt - reach[:, None, None], axis=0, out=self.unsafe_by)
        self.contour = contour_points(self.unsafe_by, tables.pe, tables.se)

    def _way_back(self, gh_deg: np.ndarray, inside: bool) -> None:
        """The way back (the force's target) and the last contour's point nearest the pose."""
        wb, points = self.out.way_back, self.contour
        if len(points):
            offset = points - gh_deg[:2]
            d2 = np.einsum("ij,ij->i", offset, offset)
            k = int(np.argmin(d2))
            distance = float(np.sqrt(d2[k]))
            wb[6:8], wb[8] = points[k], distance
        else:  # the whole layer on one side
            wb[6:9] = np.nan
        # The path's last safe pose, where there is one and the arm has left it: the arm was
        # there with the activations it needed there, which a map at one activation cannot say.
        offset = self.last_safe - gh_deg[:2]
        distance = float(np.sqrt(offset @ offset))
        if distance > 0:  # NaN (no safe pose since the restart) is not > 0
            wb[0:2], wb[2], wb[3:5], wb[9] = self.last_safe, distance, offset / distance, 1.0
        elif len(points) and wb[8] > 0:
            toward = (wb[6:8] - gh_deg[:2]) / wb[8]
            wb[0:3], wb[3:5], wb[9] = wb[6:9], toward if inside else -toward, 0.0
        else:
            wb[0:5], wb[9] = np.nan, np.nan

    def _renew_elbow_jacobian(self, gh_deg: np.ndarray) -> None:
        """How the elbow moves with the plane of elevation and the elevation (m/rad), renewed
        with the prediction: between renewals the pose moves by well under a degree, and the
        direction with it by less than a hundredth."""
        self.elbow_jacobian[:] = self.elbow_motion(np.radians(gh_deg))[:, :2]

    def _elbow_direction(self, direction: np.ndarray) -> np.ndarray:
        """The unit direction the elbow moves (shoulder frame) for the angles to move along
        ``direction`` (plane of elevation, elevation)."""
        move = self.elbow_jacobian @ direction
        size = float(np.sqrt(move @ move))
        return move / size if size > 0 else np.zeros(3)
