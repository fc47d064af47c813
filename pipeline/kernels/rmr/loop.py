"""The RMR frame loop: each frame's SOCP, bounded by the last solved frame's activations.

The method of Belli et al. (PLOS ONE 2023), docs/method/rmr.md: for each frame, the
muscle activations a (33) and reserve controls c (17) that minimise sum w x^2 while the model
reproduces the frame's accelerations, the glenohumeral reaction stays inside the glenoid cone,
and each activation stays within what first-order activation dynamics allows since the previous
frame.

How this implementation decides what the published text leaves open:

- The problem is solved exactly as the convex SOCP it is (Clarabel), not by SQP.
- The matrices come from one dynamics solve per frame (:mod:`.dynamics`); tests hold them to
  the published 51-solve construction.
- The model's AC point constraint leaves the 17 acceleration rows with rank 14, and filtered
  accelerations are not consistent with it. The targets are projected onto the reachable set
  (orthogonally, in coordinate units) and the independent combinations of rows are enforced;
  the removed part is kept per frame (:attr:`Solution.removed`).
- With the arm hanging (metadata ``arm_hanging``) the plane_elv and axial_rot rows are left out
  of the acceleration constraint, as published. The method text also locks the two
  coordinates, but the published MATLAB code sets the lock after the model's last
  ``initSystem``, where it has no effect (OpenSim 4.6: ``getLocked`` stays false); locking for
  real moves SHRUG01 from 4e-4 to 2e-2 mean activation error against the published solution,
  so the coordinates follow the kinematics as they did there.
- A frame the solver cannot solve is recorded as such (status), with NaN activations, and the
  next frame starts from the last solved one's bounds.

The offline stage (:mod:`stages.rmr`) and live mode both run frames through
:meth:`RmrFrameLoop.step`. The model comes in prepared (the runner's ``rmr_model`` resource); the
loop opens nothing, and worker processes build their own copy from its file and digest
(:mod:`.workers`).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Callable, Iterator

import numpy as np

from pipeline.errors import ParameterError

from pipeline.kernels.rmr.dynamics import FrameDynamics, FrameMatrices, PreparedModel, frame_matrices
from pipeline.kernels.rmr.solvers import (FAILED, SOLVED, ClarabelFrameSolver, FrameProblem, FrameResult, SlsqpFrameSolver)
from pipeline.kernels.rmr.workers import MatrixWorkers, default_workers

FREE_RESERVES = ("ground_thorax_rot_x", "ground_thorax_rot_y", "ground_thorax_rot_z",
                 "ground_thorax_tx", "ground_thorax_ty", "ground_thorax_tz", "elbow_flexion", "pro_sup")


@dataclass(frozen=True)
class Params:
    gh_constraint: bool = True
    # a cone's half angle, deg; 0: the glenoid cone of the model's markers in its default pose (19.03 deg)
    theta_max_deg: float = field(default=0.0, metadata={"minimum": 0, "maximum": 90.0})
    muscle_weight: float = field(default=1.0, metadata={"minimum": 0, "maximum": 1e6})
    # clavicle, scapula and glenohumeral reserves
    girdle_reserve_weight: float = field(default=10.0, metadata={"minimum": 0, "maximum": 1e6})
    # thorax, elbow and pro_sup: parts the study does not analyse
    free_reserve_weight: float = field(default=0.0, metadata={"minimum": 0, "maximum": 1e6})
    # s; up to 1e6 s: activations held where they are (a test of the solver without dynamics)
    tau_act: float = field(default=0.010, metadata={"minimum": 0, "above": True, "maximum": 1e6})
    tau_deact: float = field(default=0.040, metadata={"minimum": 0, "above": True, "maximum": 1e6})  # s
    # "clarabel" (exact SOCP) or "slsqp" (the seed method, 51 solves a frame)
    solver: str = field(default="clarabel", metadata={"choices": ("clarabel", "slsqp")})
    hanging_free_rows: tuple[str, ...] = ("plane_elv", "axial_rot")  # rows left out with the arm hanging
    # relative singular-value cut for the acceleration rows: 1e-2 already drops real rows
    rank_tol: float = field(default=1e-9, metadata={"minimum": 0, "maximum": 1e-2})


def activation_bounds(a_prev: np.ndarray, dt: float, tau_act: float, tau_deact: float):
    """Reachable activation range after dt from a_prev (first-order dynamics), in [0, 1]."""
    lower = a_prev - a_prev * (0.5 + 1.5 * a_prev) * dt / tau_deact
    upper = a_prev + (1.0 - a_prev) * dt / (tau_act * (0.5 + 1.5 * a_prev))
    return np.clip(lower, 0.0, 1.0), np.clip(upper, 0.0, 1.0)


def weights(fd: FrameDynamics, p: Params) -> np.ndarray:
    w = np.full(fd.n_x, p.muscle_weight)
    for j, coord in enumerate(fd.reserve_coordinates):
        w[fd.n_muscles + j] = p.free_reserve_weight if coord in FREE_RESERVES else p.girdle_reserve_weight
    return w


def gh_angle(F: np.ndarray, d_unit: np.ndarray) -> float:
    """Angle (rad) between the force the humerus puts on the glenoid and the glenoid axis."""
    return float(np.arccos(np.clip(d_unit @ F / max(np.linalg.norm(F), 1e-12), -1.0, 1.0)))


@dataclass
class Solution:
    """Per-frame results of :func:`solve_frames` (NaN where a frame has no solution)."""

    x: np.ndarray  # (n, 50) activations then reserve controls
    residual: np.ndarray  # (n, 17) achieved minus target acceleration
    removed: np.ndarray  # (n, 17) target part outside the reachable set
    gh: np.ndarray  # (n, 5) force on the glenoid (3, ground, N), angle and limit (deg)
    status: np.ndarray  # (n, 5) status, iterations, solve ms, frame ms, rank

    @classmethod
    def empty(cls, n: int, n_x: int, n_coords: int) -> "Solution":
        return cls(np.full((n, n_x), np.nan), np.full((n, n_coords), np.nan), np.zeros((n, n_coords)),
                   np.full((n, 5), np.nan), np.zeros((n, 5)))


class RmrFrameLoop:
    """Everything per recording that the frame loop reuses (model, solver, buffers).

    Parameters
    ----------
    hanging : bool
        The arm hangs (the recording's ``arm_hanging``): the rows of ``p.hanging_free_rows`` are left out.
    p : Params
    rmr_model : PreparedModel
        The model prepared for the solve (the ``rmr_model`` resource, a
        :class:`pipeline.runner.resources.LoadedModel`); shared, only a state of the loop's own changes.
    """

    def __init__(self, hanging: bool, p: Params, rmr_model: PreparedModel):
        if p.solver not in ("clarabel", "slsqp"):
            raise ParameterError("solver", "is unknown (clarabel or slsqp)", p.solver)
        self.rmr_model = rmr_model
        mdl = rmr_model.model
        self.fd = fd = FrameDynamics(rmr_model)
        self.p = p
        self.w = weights(fd, p)
        left_out = set(p.hanging_free_rows) if hanging else set()
        unknown = left_out - set(fd.coordinate_names)
        if unknown:
            raise ParameterError("hanging_free_rows", f"names unknown coordinate {sorted(unknown)[0]}")
        self.rows = np.array([i for i, c in enumerate(fd.coordinate_names) if c not in left_out])
        if p.theta_max_deg > 0:
            self.theta_max = math.radians(p.theta_max_deg)
        else:
            mdl.realizePosition(fd.state)
            self.theta_max = fd.glenoid_cone_angle()
        self.cos_theta = math.cos(self.theta_max)
        self.solver: ClarabelFrameSolver | None = None
        self.m_eq: int | None = None
        self.reset()

    def reset(self) -> None:
        """Forget the last solved frame: the next one's activations are bounded by [0, 1] only."""
        self.a_prev: np.ndarray | None = None
        self.x_prev: np.ndarray = np.zeros(self.fd.n_x)
        self.t_prev: float = 0.0

    def step(self, t: float, q: np.ndarray, qd: np.ndarray, qdd: np.ndarray, mats: FrameMatrices, out: Solution,
             k: int, started: float | None = None) -> bool:
        """Solve the next frame (its bounds follow from the last solved frame's activations) and
        write row ``k`` of ``out``; True when solved. Offline and live mode both call this."""
        started = time.perf_counter() if started is None else started
        nm, p = self.fd.n_muscles, self.p
        if self.a_prev is None:
            lower, upper = np.zeros(nm), np.ones(nm)
        else:
            lower, upper = activation_bounds(self.a_prev, t - self.t_prev, p.tau_act, p.tau_deact)
        x, result, res, rem, F, d_unit, rank = self.frame(t, q, qd, qdd, lower, upper, self.x_prev, mats)
        out.removed[k] = rem
        out.gh[k, 4] = math.degrees(self.theta_max)
        solved = result.status == SOLVED
        if solved:
            out.x[k] = x
            out.residual[k] = res
            out.gh[k, :4] = [*F, math.degrees(gh_angle(F, d_unit))]
            self.a_prev, self.x_prev, self.t_prev = x[:nm].copy(), x, t
        else:
            out.x[k] = np.nan
            out.residual[k] = np.nan
            out.gh[k, :4] = np.nan
        out.status[k] = [result.status, result.iterations, result.solve_time_s * 1e3,
                         (time.perf_counter() - started) * 1e3, rank]
        return solved

    def _solver(self, m_eq: int) -> ClarabelFrameSolver | SlsqpFrameSolver:
        if self.p.solver == "slsqp":
            return SlsqpFrameSolver(self.fd.n_x, self.fd.n_muscles, self.p.gh_constraint)
        if self.solver is None or self.m_eq != m_eq:
            self.solver = ClarabelFrameSolver(self.fd.n_x, self.fd.n_muscles, m_eq, self.p.gh_constraint, self.w)
            self.m_eq = m_eq
        return self.solver

    def matrices(self, t: float, q: np.ndarray, qd: np.ndarray, wrench: np.ndarray | None = None) -> FrameMatrices:
        """The frame's linearisation, here in this process (the seed: the published way)."""
        return frame_matrices(self.fd, t, q, qd, slow=self.p.solver == "slsqp", wrench=wrench)

    def frame(self, t: float, q: np.ndarray, qd: np.ndarray, qdd: np.ndarray, lower: np.ndarray, upper: np.ndarray,
              x_prev: np.ndarray | None, mats: FrameMatrices | None = None
              ) -> tuple[np.ndarray, FrameResult, np.ndarray, np.ndarray, np.ndarray, np.ndarray, int]:
        """Solve one frame; ``mats`` when a worker has already built its matrices. Returns x, the
        solver's result, the acceleration residual, the removed target part, the GH force, the
        glenoid axis (unit) and the rank of the acceleration rows."""
        fd, p = self.fd, self.p
        udot0, A_acc, F0, A_f, d = mats if mats is not None else self.matrices(t, q, qd)
        d_unit = d / np.linalg.norm(d)

        rows = self.rows
        A_r = A_acc[rows]
        t_r = qdd[rows] - udot0[rows]
        if not (np.isfinite(A_r).all() and np.isfinite(t_r).all() and np.isfinite(A_f).all() and np.isfinite(F0).all()):
            # The model gave no dynamics at this pose (a muscle path with no length, seen on a
            # perturbed model's IK): the frame has no solution, which its status says; the
            # frames after it are bounded by the last solved one, as after any unsolved frame.
            nan = np.full(fd.n_coords, np.nan)
            return (np.full(fd.n_x, np.nan), FrameResult(np.full(fd.n_x, np.nan), FAILED, 0, 0.0), nan, nan,
                    np.full(3, np.nan), d_unit, 0)
        U, S, _ = np.linalg.svd(A_r, full_matrices=False)
        rank = int(np.sum(S > p.rank_tol * S[0]))
        U_r = U[:, :rank]
        b_eq = U_r.T @ t_r
        removed = np.zeros(fd.n_coords)
        removed[rows] = t_r - U_r @ b_eq
        prob = FrameProblem(self.w, U_r.T @ A_r, b_eq, lower, upper,
                            A_f if p.gh_constraint else None, F0, d_unit, self.cos_theta)
        solver = self._solver(rank)
        if isinstance(solver, SlsqpFrameSolver):
            assert x_prev is not None, "the seed solver starts from the previous frame's solution"
            result = solver.solve(prob, x_prev)
        else:
            result = solver.solve(prob)
        x = result.x
        udot = udot0 + A_acc @ x
        F = F0 + A_f @ x
        return x, result, udot - qdd, removed, F, d_unit, rank


def solve_frames(loop: RmrFrameLoop, times: np.ndarray, q: np.ndarray, qd: np.ndarray, qdd: np.ndarray,
                 progress: Callable[[int, int], None] = lambda done, total: None, workers: int | None = None,
                 wrench: np.ndarray | None = None, reset: bool = True) -> Solution:
    """The frame loop: each frame's bounds follow from the last solved frame's activations.

    A frame's matrices depend only on its kinematics, not on the previous solution, so with
    ``workers`` > 0 other processes build them ahead while this one solves (the seed method
    stays in this process, as published). ``None``: one worker per core beyond this one's,
    at least one, when the machine has two or more cores. ``reset=False`` continues from the
    ``loop``'s last solved frame (the next window of a session).
    """
    n = len(times)
    p = loop.p
    if workers is None:
        workers = default_workers()
    source: Iterator[FrameMatrices]
    if p.solver == "slsqp" or workers <= 0 or n < 2:
        source = (loop.matrices(float(times[k]), q[k], qd[k], None if wrench is None else wrench[k]) for k in range(n))
    else:
        pool = MatrixWorkers.shared(loop.rmr_model, workers)
        source = pool.frames(times, q, qd, wrench)
    fd = loop.fd
    sol = Solution.empty(n, fd.n_x, fd.n_coords)
    if reset:
        loop.reset()
    for k in range(n):
        t0 = time.perf_counter()
        mats = next(source)
        loop.step(float(times[k]), q[k], qd[k], qdd[k], mats, sol, k, t0)
        if k % 20 == 0:
            progress(k, n)
    progress(n, n)
    return sol
