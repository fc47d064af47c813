"""The frame problem and its two solvers.

    minimise    sum_i w_i x_i^2
    subject to  A_eq x = b_eq                        (reachable, independent acceleration rows)
                l <= a <= u                          (activation dynamics)
                cos(theta_max) ||F0 + A_f x|| <= d . (F0 + A_f x)    (GH stability; d unit)

``ClarabelFrameSolver`` solves it as what it is, a convex second-order-cone programme, with
Clarabel's interior-point method through its own API: the matrices' sparsity pattern is fixed
when the solver is built (dense blocks, zeros kept), and every frame only replaces values.
``SlsqpFrameSolver`` is the seed method (the thesis' Python): scipy SLSQP with the cone as a
smooth inequality, the baseline of every speed claim and a second check of the formulation.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

SOLVED, INFEASIBLE, FAILED = 0, 1, 2
STATUS_NAMES = {SOLVED: "solved", INFEASIBLE: "infeasible", FAILED: "failed"}
SKIPPED = 3  # live mode's: the frame's solve was skipped (the loop fell behind); not a solver's outcome


@dataclass
class FrameProblem:
    weights: np.ndarray  # (n,)
    A_eq: np.ndarray  # (m, n)
    b_eq: np.ndarray  # (m,)
    lower: np.ndarray  # (n_muscles,)
    upper: np.ndarray  # (n_muscles,)
    A_f: np.ndarray | None = None  # (3, n); None: no GH constraint
    F0: np.ndarray | None = None
    d_unit: np.ndarray | None = None
    cos_theta: float = 1.0


@dataclass
class FrameResult:
    x: np.ndarray
    status: int
    iterations: int
    solve_time_s: float


class ClarabelFrameSolver:
    """Built once per recording for fixed sizes; ``solve`` updates values only."""

    def __init__(self, n: int, n_muscles: int, m_eq: int, gh: bool, weights: np.ndarray,
                 tol: float = 1e-8, max_iter: int = 100):
        import clarabel

        self.clarabel = clarabel
        self.n, self.nm, self.m_eq, self.gh = n, n_muscles, m_eq, gh
        rows_cone = 4 if gh else 0
        # Row blocks: [equalities (dense) ; a <= u ; -a <= -l ; cone (dense)].
        dense_eq = np.ones((m_eq, n))
        box = sp.vstack([sp.eye(n_muscles, n), -sp.eye(n_muscles, n)])
        blocks = [sp.csc_matrix(dense_eq), box]
        if gh:
            blocks.append(sp.csc_matrix(np.ones((4, n))))
        pattern = sp.vstack(blocks, format="csc")
        pattern.sort_indices()
        self.A = pattern.astype(float)
        # Where each dense block's entries sit in the CSC data vector (column-major order).
        rows, cols = self._coo_positions(self.A)
        self._eq_pos = self._positions(rows, cols, 0, m_eq)
        self._cone_pos = self._positions(rows, cols, m_eq + 2 * n_muscles, rows_cone) if gh else None
        self.b = np.zeros(self.A.shape[0])
        cones = [clarabel.ZeroConeT(m_eq), clarabel.NonnegativeConeT(2 * n_muscles)]
        if gh:
            cones.append(clarabel.SecondOrderConeT(4))
        settings = clarabel.DefaultSettings()
        settings.verbose = False
        settings.presolve_enable = False  # keeps the data updatable
        settings.input_sparse_dropzeros = False
        settings.equilibrate_enable = True
        # Refinement of each KKT solve doubles the time per iteration here and changes the
        # activations by < 4e-5; the termination tests still hold the solution to ``tol``.
        settings.iterative_refinement_enable = False
        settings.tol_gap_abs = tol
        settings.tol_gap_rel = tol
        settings.tol_feas = tol
        settings.max_iter = max_iter
        # A zero diagonal entry must still be in P's pattern for later updates.
        P = sp.csc_matrix((2.0 * np.asarray(weights, dtype=float), (np.arange(n), np.arange(n))), shape=(n, n))
        self._P = P
        self.solver = clarabel.DefaultSolver(P, np.zeros(n), self.A, self.b, cones, settings)

    @staticmethod
    def _coo_positions(A: sp.csc_matrix):
        rows = A.indices
        cols = np.repeat(np.arange(A.shape[1]), np.diff(A.indptr))
        return rows, cols

    @staticmethod
    def _positions(rows, cols, first_row: int, n_rows: int) -> np.ndarray:
        """pos[r, c]: index in the data vector of entry (first_row + r, c)."""
        pos = np.full((n_rows, cols.max() + 1), -1, dtype=np.int64)
        sel = (rows >= first_row) & (rows < first_row + n_rows)
        pos[rows[sel] - first_row, cols[sel]] = np.flatnonzero(sel)
        assert (pos >= 0).all()
        return pos

    def solve(self, prob: FrameProblem) -> FrameResult:
        nm, m_eq = self.nm, self.m_eq
        data = self.A.data
        data[self._eq_pos] = prob.A_eq
        b = self.b
        b[:m_eq] = prob.b_eq
        b[m_eq:m_eq + nm] = prob.upper
        b[m_eq + nm:m_eq + 2 * nm] = -prob.lower
        if self.gh:
            assert prob.A_f is not None and prob.F0 is not None and prob.d_unit is not None  # a GH problem has them
            # s = b - A x must lie in the cone: s = [d.F ; cos(theta) F] with F = F0 + A_f x.
            cone_rows = np.vstack([prob.d_unit @ prob.A_f, prob.cos_theta * prob.A_f])
            data[self._cone_pos] = -cone_rows
            b[m_eq + 2 * nm:] = np.concatenate([[prob.d_unit @ prob.F0], prob.cos_theta * prob.F0])
        self.solver.update(A=data, b=b)
        t0 = time.perf_counter()
        result = self.solver.solve()
        elapsed = time.perf_counter() - t0
        status = str(result.status)
        if status in ("Solved", "AlmostSolved"):
            code = SOLVED
        elif "Infeasible" in status:
            code = INFEASIBLE
        else:
            code = FAILED
        return FrameResult(np.asarray(result.x), code, int(result.iterations), elapsed)


class SlsqpFrameSolver:
    """The seed method, as the thesis' Python ran it: scipy SLSQP, ftol 1e-6, no analytic
    derivatives (scipy's finite differences), the GH constraint in its published form
    (angle / theta_max)^2 - 1 <= 0. It solves the same (feasible, projected) problem as
    :class:`ClarabelFrameSolver`, warm-started from the previous frame's solution."""

    def __init__(self, n: int, n_muscles: int, gh: bool, ftol: float = 1e-6, max_iter: int = 500):
        self.n, self.nm, self.gh, self.ftol, self.max_iter = n, n_muscles, gh, ftol, max_iter

    def solve(self, prob: FrameProblem, x0: np.ndarray) -> FrameResult:
        from scipy.optimize import minimize

        w = prob.weights
        constraints = [{"type": "eq", "fun": lambda x: prob.A_eq @ x - prob.b_eq}]
        if self.gh:
            A_f, F0, d = prob.A_f, prob.F0, prob.d_unit
            theta_max = float(np.arccos(prob.cos_theta))

            def stability(x):
                F = F0 + A_f @ x
                angle = np.arccos(np.clip(d @ F / max(np.linalg.norm(F), 1e-12), -1.0, 1.0))
                return np.array([1.0 - (angle / theta_max) ** 2])  # >= 0

            constraints.append({"type": "ineq", "fun": stability})
        bounds = [(lo, hi) for lo, hi in zip(prob.lower, prob.upper)] + [(None, None)] * (self.n - self.nm)
        x0 = np.clip(x0, [b[0] if b[0] is not None else -np.inf for b in bounds],
                     [b[1] if b[1] is not None else np.inf for b in bounds])
        t0 = time.perf_counter()
        res = minimize(lambda x: float(w @ (x * x)), x0, method="SLSQP", bounds=bounds, constraints=constraints,
                       options={"ftol": self.ftol, "maxiter": self.max_iter})
        elapsed = time.perf_counter() - t0
        code = SOLVED if res.success else (INFEASIBLE if res.status == 4 else FAILED)
        return FrameResult(np.asarray(res.x), code, int(res.nit), elapsed)
