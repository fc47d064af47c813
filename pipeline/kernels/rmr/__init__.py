"""The Rapid Muscle Redundancy solve, frame by frame: kernels shared by the ``rmr`` stage and live mode.

- :mod:`.dynamics`: one frame's linearisation (:class:`FrameDynamics`, :func:`frame_matrices`);
- :mod:`.solvers`: the frame problem and its two solvers (Clarabel's SOCP, the seed's SLSQP);
- :mod:`.loop`: the frame loop (:class:`RmrFrameLoop`, :func:`solve_frames`) and its parameters;
- :mod:`.workers`: the matrices built by worker processes (:class:`MatrixWorkers` offline,
  :class:`AheadWorker` live).

No I/O: the prepared model comes in as an argument (:class:`PreparedModel`, which the runner's
``rmr_model`` resource is); only worker processes build their own copy of it.
"""

from pipeline.kernels.rmr.dynamics import FrameDynamics, FrameMatrices, PreparedModel, frame_matrices
from pipeline.kernels.rmr.loop import (FREE_RESERVES, Params, RmrFrameLoop, Solution, activation_bounds, gh_angle, solve_frames, weights)
from pipeline.kernels.rmr.solvers import (FAILED, INFEASIBLE, SKIPPED, SOLVED, STATUS_NAMES, ClarabelFrameSolver, FrameProblem, SlsqpFrameSolver)
from pipeline.kernels.rmr.workers import AHEAD_OUTPUTS, AheadWorker, MatrixWorkers, default_workers

__all__ = ["AHEAD_OUTPUTS", "FAILED", "SKIPPED", "FREE_RESERVES", "INFEASIBLE", "SOLVED", "STATUS_NAMES", "AheadWorker",
           "ClarabelFrameSolver", "FrameDynamics", "FrameMatrices", "FrameProblem", "MatrixWorkers", "Params",
           "PreparedModel", "RmrFrameLoop", "SlsqpFrameSolver", "Solution", "activation_bounds", "default_workers",
           "frame_matrices", "gh_angle", "solve_frames", "weights"]
