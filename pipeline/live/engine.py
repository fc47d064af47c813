"""One live frame: the offline stages' own per-frame code, run causally, in this process and one
helper process.

A frame is one joint-angle sample of the robot, at the stream's own rate (recognised from its
stamps, :mod:`pipeline.live.rate`: 100 Hz by the stack's default, 200, 500 or 1000 Hz as
configured); the filter, the differentiators and the prediction are designed for that rate
(:meth:`LiveEngine.design`). For each frame, in order:

1. robot kinematics (:class:`pipeline.kernels.kinematics.RobotKinematics`): iiwa forward
   kinematics, the brace calibration, the model's glenohumeral angles solved from the previous
   frame;
2. the kinematics' estimator (:func:`pipeline.kernels.kinematics.live_filter`,
   ``kinematics.method``): by
   default the low-delay Kalman estimator (:mod:`pipeline.kernels.kalman`, the session's noise and band),
   or the causal Butterworth and backward differentiators; the same recurrences as the stage's
   method of that name offline;
3. the elbow wrench from the latest force sample of the source the forces stage would choose
   (:func:`pipeline.kernels.forces.choose_source`: the external joint torques unless the session
   has a force-torque sensor; :func:`pipeline.kernels.forces.elbow_wrench`), estimated causally
   by the forces stage's ``method`` (:func:`pipeline.kernels.forces.live_filter`: Kalman by
   default);
4. the RMR frame (:meth:`pipeline.kernels.rmr.RmrFrameLoop.step`). Its matrices are built *before the
   frame arrives*, at the estimator's prediction of its pose (``predict_next``: the Kalman
   filter's a-priori state; the Butterworth's output for the raw samples' linear
   extrapolation), by a helper process (:class:`pipeline.kernels.rmr.AheadWorker`) while this one
   finishes the previous frame and waits for the next; this process keeps only what needs the
   frame's own samples. The frame's own sample moves the estimate from the prediction by about
   the encoders' noise (Kalman: p50 3e-5 rad, which moves activations by p50 2e-5; Butterworth:
   below 1e-8 rad, its feed-through is small). Each frame checks: a pose more than
   ``prediction_tol_rad`` (or its speeds more than 300 times that, in rad/s) from the prediction
   has its matrices built afresh, here. The elbow wrench enters through its basis (the
   matrices are linear in it); the SOCP solver is built once and updated with each frame's values;
5. tendon strain from the strain tables (:func:`pipeline.kernels.strain.table_strain`, as
   ``strain.method=tables`` offline).

A *skipped* frame (the runner falls behind) does 1-3 only: the estimator needs every sample,
the muscle solve does not (the next solved frame's activation bounds span the gap).

The kernels are the offline stages' own code (``stages/`` are adapters over them); the models
and tables come from :mod:`pipeline.runner.resources`, provided once, here, when the engine is built.
"""

from __future__ import annotations

import dataclasses
import threading
import time
from dataclasses import dataclass, field
from typing import Any, Mapping

import numpy as np

from pipeline.runner import resources
from pipeline.errors import PipelineError
from pipeline.kernels import forces as forces_kernel
from pipeline.kernels import kinematics as kin_kernel
from pipeline.kernels import maps as maps_kernel
from pipeline.kernels import rmr as rmr_kernel
from pipeline.kernels import strain as strain_kernel
from pipeline.models.strain_tables import GH_COORDINATES, RC_ELEMENTS

from pipeline.live.outputs import FrameOutputs


@dataclass(frozen=True)
class LiveParams:
    """How live mode runs (``--set live.NAME=VALUE``)."""

    # the robot's rate as configured, a check (2 %) of its stamps' rate; 0: the stamps'. Hz, at most
    # 10 kHz (the stack runs 100 to 1000 Hz)
    rate_hz: float = field(default=0.0, metadata={"minimum": 0, "maximum": 10_000.0})
    # The lag budget: past it a frame waiting behind newer ones skips its solve. After a hold of H
    # ms the longest-waiting frame has waited H plus the frame in progress (up to ~8 ms: helper
    # deadline, matrices here, solve): 192-208 ms measured for H = 200 at 100 and 200 Hz.
    # At most 1e9 ms: "never skip" (a replay that solves every frame).
    max_lag_ms: float = field(default=250.0, metadata={"minimum": 0, "above": True, "maximum": 1e9})
    # bounded queue, s of frames at the stream's rate; beyond it the oldest are dropped
    queue_s: float = field(default=2.0, metadata={"minimum": 0, "above": True, "maximum": 3600.0})
    # the bound in frames instead (0: queue_s at the stream's rate); 1e7 is close to 3 h at 1 kHz
    queue_frames: int = field(default=0, metadata={"minimum": 0, "maximum": 10_000_000})
    # wait this long for the wrench sample of a frame's own stamp
    wrench_wait_ms: float = field(default=1.0, metadata={"minimum": 0, "maximum": 1000.0})
    stall_s: float = field(default=0.5, metadata={"minimum": 0, "above": True, "maximum": 3600.0})  # a source silent this long is reported
    # the live MCAP's chunks are flushed at least this often (wall clock)
    flush_s: float = field(default=0.5, metadata={"minimum": 0, "above": True, "maximum": 3600.0})
    view_hz: float = field(default=20.0, metadata={"minimum": 0, "above": True, "maximum": 1000.0})  # 3-D scene and maps in the live viewer
    # 1: matrices built ahead from the predicted pose by a helper process; 0: per frame, here. The
    # engine has one helper: a larger number would be taken as 1 without saying so.
    workers: int = field(default=1, metadata={"minimum": 0, "maximum": 1})
    # Predicted pose this close (and its speeds 300x this, rad/s): the matrices built for it are
    # used. The Kalman estimator's prediction is its a-priori state, which the sample then corrects
    # by about the encoders' noise: p50 3e-5 rad (speeds 2e-3 rad/s), which moves activations by
    # p50 3e-5 (the matrices are smooth in the pose). 5e-4 rad is 10 sigma of that noise: only a
    # surprise (a restart, a knock) has its matrices built afresh. The Butterworth's predictions
    # are off by 1e-8 rad at most.
    prediction_tol_rad: float = field(default=5e-4, metadata={"minimum": 0, "maximum": 3.1416})  # at most pi
    # the helper's matrices not in this long after they were asked for: built here
    helper_deadline_ms: float = field(default=4.0, metadata={"minimum": 0, "above": True, "maximum": 1000.0})
    pin_cpus: bool = True  # frame loop alone on one core, helper and recorder on the others (Linux)
    # the recorder yields its core to the helper (it buffers; the helper is on the clock); a nice value
    recorder_nice: int = field(default=10, metadata={"minimum": -20, "maximum": 19})
    # the recorder handles what has come in at most this often (0: each batch at once)
    recorder_every_ms: float = field(default=20.0, metadata={"minimum": 0, "maximum": 10_000.0})
    # frame loop and helper at this SCHED_FIFO priority (Linux, if permitted; SCHED_FIFO's are 1 to 99); 0: off
    realtime_priority: int = field(default=10, metadata={"minimum": 0, "maximum": 99})
    # PM QoS CPU latency held while live (0: idle cores poll, not halt); -1: leave it
    cpu_latency_us: int = field(default=0, metadata={"minimum": -1, "maximum": 1_000_000})
    # synthetic frames run (and forgotten) on the loop's core before the stream: 40 are enough to
    # warm it; 10000 are about a minute, beyond which a rehearsal delays the start for nothing
    rehearse_frames: int = field(default=40, metadata={"minimum": 0, "maximum": 10_000})


LIVE_METHODS = ("kalman", "causal")  # the stages' causal estimators: the low-delay one, and the Butterworth


@dataclass(frozen=True)
class StageParams:
    """The offline stages' parameters that live mode uses (the kernels' own ``Params``, which
    the stages take too), with live mode's defaults."""

    kinematics: kin_kernel.Params = kin_kernel.Params(method="kalman")
    forces: forces_kernel.Params = forces_kernel.Params(method="kalman")
    rmr: rmr_kernel.Params = rmr_kernel.Params()
    strain: strain_kernel.Params = strain_kernel.Params(method="tables")
    maps: maps_kernel.Params = maps_kernel.Params()

    def check(self) -> None:
        if self.kinematics.method not in LIVE_METHODS:
            raise PipelineError(f"option --set kinematics.method={self.kinematics.method}: live mode estimates causally "
                                f"(kalman or causal)")
        if self.forces.method not in LIVE_METHODS:
            raise PipelineError(f"option --set forces.method={self.forces.method}: live mode filters the elbow wrench "
                                f"causally (kalman or causal)")
        if self.strain.method != "tables":
            raise PipelineError("option --set strain.method: live mode takes strain from the tables (method=tables)")
        if self.rmr.solver != "clarabel":
            raise PipelineError("option --set rmr.solver: live mode needs the clarabel solver (slsqp takes ~30 ms a frame)")

    def as_dict(self) -> dict[str, Any]:
        return {f.name: dataclasses.asdict(getattr(self, f.name)) for f in dataclasses.fields(self)}


N_RC = len(RC_ELEMENTS)

# Where a frame's time goes, in order: what :attr:`LiveEngine.marks` brackets. A stall's phases
# say which part stretched (the runner keeps them for slow frames only).
PHASES = ("kinematics", "filter", "forces", "helper_wait", "submit", "matrices", "solve", "strain")


class LiveEngine:
    """Everything a live session reuses frame after frame: models, filter, solver, tables.

    ``meta``: the recording's metadata (its model and session); ``rate_hz``: the stream's rate
    if known (a replay's), else None until :meth:`design` is called with the rate the stream's
    stamps show; ``tables``: the strain tables (default: the ``strain_tables`` resource)."""

    def __init__(self, meta: Mapping[str, str], params: StageParams, live: LiveParams, rate_hz: float | None,
                 tables: Any = None):
        params.check()
        self.meta, self.params, self.live = meta, params, live
        # The models and tables, provided once for the session (each resource is built once per
        # process): the kinematics' model, the one prepared for the muscle solve.
        self.model: resources.LoadedModel = resources.provide("model", meta)
        self.rmr_model: resources.LoadedModel = resources.provide("rmr_model", meta)
        self.tables = tables if tables is not None else resources.provide("strain_tables", meta)
        self.kin = kin_kernel.RobotKinematics(meta, self.model)
        self.rate_hz: float | None = None
        self.filter: kin_kernel.KalmanFilter | kin_kernel.CausalFilter | None = None
        self.wrench_filter: Any = None
        self.group_delay_s = float("nan")
        self.session = self.kin.session
        # The forces' source as the offline stage chooses it (the source's topics: set_topics).
        self.force_source, self.force_source_why = forces_kernel.choose_source(params.forces.source, self.session,
                                                                               True, True)
        self.loop = rmr_kernel.RmrFrameLoop(meta, params.rmr, self.rmr_model)
        fd = self.loop.fd
        if self.kin.coordinates != fd.coordinate_names:
            raise PipelineError("live mode: the model's coordinates differ between kinematics and RMR")
        self.fd = fd
        self.rc = [fd.actuator_names.index(n) for n in RC_ELEMENTS]
        self.gh_cols = [self.kin.coordinates.index(c) for c in GH_COORDINATES]
        self.path_model = params.strain.path_model
        self.worker: rmr_kernel.AheadWorker | None = None
        if live.workers > 0:
            self.worker = rmr_kernel.AheadWorker(self.rmr_model, fd.n_coords, fd.n_x)
        self._prediction: tuple[float, np.ndarray, np.ndarray] | None = None  # (t, q, qd) of the next frame, as predicted
        self._q_raw_prev: np.ndarray | None = None
        self.prediction_error = float("nan")
        self._strain_rows = np.empty((3, N_RC))  # strain, slack, l_MT
        self.warm_up()
        self._sol = rmr_kernel.Solution.empty(1, fd.n_x, fd.n_coords)
        self._zero_wrench = np.zeros(3)
        # Monotonic ns at the start of the last frame and at the end of each of its PHASES;
        # a phase a frame did not run takes no time. A list of ints: no allocation per mark.
        self.marks = [0] * (len(PHASES) + 1)
        self.phase_totals_ns = [0] * len(PHASES)  # over the solved frames: what a frame typically takes
        self.solved_frames = 0
        if rate_hz is not None:
            self.design(rate_hz)

    def design(self, rate_hz: float) -> None:
        """The estimators for frames at ``rate_hz``: the kinematics' (:func:`pipeline.kernels.kinematics.live_filter`)
        and the elbow wrench's (:func:`pipeline.kernels.forces.live_filter`), as the stages' methods; the
        state starts afresh."""
        self.rate_hz = float(rate_hz)
        self.filter = kin_kernel.live_filter(self.params.kinematics, self.meta, rate_hz, len(self.kin.coordinates))
        self.wrench_filter = forces_kernel.live_filter(self.params.forces, self.session, rate_hz)
        self.group_delay_s = self.filter.group_delay_s(1.0)
        self.restart()

    def describe_filter(self) -> str:
        """The kinematics' estimator, in words (once designed)."""
        if self.filter is None:
            raise PipelineError("live mode: the estimator needs the stream's rate (LiveEngine.design)")
        return self.filter.describe()

    def helper_process(self) -> Any:
        """The matrix helper's process (None without one)."""
        return self.worker.worker.proc if self.worker is not None else None

    def set_topics(self, have_wrench: bool, have_torque: bool) -> None:
        """Which force topics the source has: the forces' source is chosen as offline."""
        self.force_source, self.force_source_why = forces_kernel.choose_source(
            self.params.forces.source, self.session, have_wrench, have_torque)

    def warm_up(self) -> None:
        """Do once, before the stream, what the first frame would otherwise pay for: the tables'
        spline coefficients (~0.2 s), the solver's first solve, the first model realisations, the
        pose search's grid (35 ms)."""
        fd, nm = self.fd, self.fd.n_muscles
        q0 = self.kin.defaults.copy()
        zeros = np.zeros(fd.n_coords)
        mats = rmr_kernel.frame_matrices(fd, 0.0, q0, zeros, wrench=np.ones(3))
        self.loop.frame(0.0, q0, zeros, zeros, np.zeros(nm), np.ones(nm), np.zeros(fd.n_x), mats)
        rows = self._strain_rows
        strain_kernel.table_strain(self.tables, np.degrees(q0[self.gh_cols]), np.full(N_RC, 0.1), self.path_model,
                                   rows[0], None, rows[1], rows[2], None)
        self.kin.gh.coarse_angles(np.eye(3))  # builds its grid: the first frame's pose search
        if self.worker is not None:
            for _ in range(3):  # the helper's first frames are slow too
                self.worker.submit(0.0, q0, zeros)
                self.worker.result()

    def rehearse(self, frames: int = 40, stop: threading.Event | None = None) -> bool:
        """Run ``frames`` whole frames of a slow synthetic abduction (the helper predicting, the
        solver solving), then forget them: the state the stream starts from is as before.
        Called on the loop's own core at its own priority, just before the stream, so that the
        first real frames find the code, data and caches warm there, as frames later do. False
        if the session's robot cannot reach the pose (then nothing was run). At the designed rate.
        A set ``stop`` (SIGINT/SIGTERM) ends it at the next frame: a user who stops live mode
        while it warms up is not kept waiting for the rehearsal."""
        if self.rate_hz is None:
            raise PipelineError("live mode: the rehearsal needs the stream's rate (LiveEngine.design)")
        gh, session = self.kin.gh, self.session
        arm = session.arm
        t = np.arange(frames) / self.rate_hz
        angles = np.column_stack([np.zeros(frames), 45.0 + 5.0 * np.sin(2 * np.pi * 0.5 * t), np.zeros(frames)])
        joints = np.empty((frames, 7))
        for i in range(frames):
            if stop is not None and stop.is_set():
                frames = i
                break
            R_sh = gh.humerus_rotation(np.radians(angles[i]))
            p, R = session.flange_from_humerus(R_sh, R_sh @ (gh.elbow_in_humerus - gh.gh_in_humerus))
            try:
                joints[i], ok = (arm.inverse_from_scratch(p, R, restarts=8), True) if i == 0 else arm.inverse(p, R, joints[i - 1])
            except PipelineError:
                ok = False
            if not ok:
                return False
        wrench, torque = np.array([0.0, 0.0, 2.0, 0.0, 0.0, 0.0]), np.zeros(7)
        for i in range(frames):
            if stop is not None and stop.is_set():
                break
            self.frame(float(t[i]), joints[i], wrench, torque)
        # Forget it all: filter, pose search, prediction, activation history, counts.
        self.restart()
        self.loop.reset()
        self.kin.worst_rotation_deg, self.kin.worst_elbow_m = 0.0, 0.0
        self.phase_totals_ns = [0] * len(PHASES)
        self.solved_frames = 0
        self.prediction_error = float("nan")
        return True

    def close(self) -> None:
        worker = self.worker
        if worker is not None:
            # The last frame asked for the next one's matrices: take that reply first (waiting
            # at most a second), so the helper does not send it into a closed pipe.
            if worker.in_flight:
                try:
                    worker.result(1000.0)
                except PipelineError:
                    pass
            worker.close()
            self.worker = None

    def restart(self) -> None:
        """After a gap in the stream: start the filter afresh (its state is of another time)."""
        if self.filter is not None:
            self.filter.reset()
        if self.wrench_filter is not None:
            self.wrench_filter.reset()
        self.kin.reset()
        self._q_raw_prev = None
        self._drop_prediction()

    def frame(self, t_s: float, joints: np.ndarray, wrench: np.ndarray | None, torque: np.ndarray | None,
              solve: bool = True, predict_next: bool = True) -> FrameOutputs:
        """One frame. ``solve``: False to skip the muscle solve and strain (the runner's overload
        policy). ``predict_next``: have the helper start on the next frame's matrices."""
        estimator, rate_hz = self.filter, self.rate_hz
        if estimator is None or rate_hz is None:
            raise PipelineError("live mode: a frame needs the stream's rate (LiveEngine.design)")
        marks, clock = self.marks, time.monotonic_ns
        marks[0] = clock()
        q_raw = self.kin(joints)
        self.kin.check()
        marks[1] = clock()
        q, qd, qdd = estimator(q_raw)
        marks[2] = clock()
        measured = wrench if self.force_source == "wrench" else torque
        if measured is not None:
            elbow = forces_kernel.elbow_wrench(self.session, joints, measured, self.force_source, self.kin.flange)
            if self.wrench_filter is not None:
                elbow = self.wrench_filter(elbow)
        else:
            elbow = self._zero_wrench
        result = FrameOutputs(q, elbow)
        marks[3] = clock()
        mats = self._matrices_ahead(t_s, q, qd, elbow, result) if solve else None
        if not solve:
            self._drop_prediction()
        result.ahead = mats is not None
        marks[4] = clock()
        worker = self.worker
        if (predict_next and worker is not None and worker.ready() and self._q_raw_prev is not None
                and estimator.count >= 3):
            q_next, qd_next = estimator.predict_next(q_raw, self._q_raw_prev)
            self._prediction = (t_s + 1.0 / rate_hz, q_next, qd_next)
            worker.submit(*self._prediction)  # its matrices, on the other core, now
        self._q_raw_prev = q_raw
        marks[5] = clock()
        if not solve:
            marks[6] = marks[7] = marks[8] = marks[5]
            result.skipped = True
            return result
        if mats is None:
            mats = rmr_kernel.frame_matrices(self.fd, t_s, q, qd, wrench=elbow)
        marks[6] = clock()
        sol = self._sol
        result.solved = self.loop.step(t_s, q, qd, qdd, mats, sol, 0)
        result.x, result.gh, result.status = sol.x[0].copy(), sol.gh[0].copy(), sol.status[0].copy()
        marks[7] = clock()
        rows = self._strain_rows
        strain_kernel.table_strain(self.tables, np.degrees(q[self.gh_cols]), result.x[self.rc], self.path_model,
                                   rows[0], None, rows[1], rows[2], None)
        result.strain = rows[0].copy()
        marks[8] = clock()
        totals = self.phase_totals_ns
        for i in range(len(totals)):
            totals[i] += marks[i + 1] - marks[i]
        self.solved_frames += 1
        return result

    def phases_ms(self) -> dict[str, float]:
        """The last frame's time in each of :data:`PHASES`, ms."""
        m = self.marks
        return {name: round((m[i + 1] - m[i]) / 1e6, 3) for i, name in enumerate(PHASES)}

    def typical_phases_ms(self) -> dict[str, float]:
        """A solved frame's mean time in each of :data:`PHASES` so far, ms."""
        n = max(self.solved_frames, 1)
        return {name: round(total / n / 1e6, 4) for name, total in zip(PHASES, self.phase_totals_ns)}

    def _drop_prediction(self) -> None:
        # The helper's result, when it comes, is collected (and ignored) by the next submit.
        self._prediction = None

    def _matrices_ahead(self, t_s: float, q: np.ndarray, qd: np.ndarray, elbow: np.ndarray,
                        result: FrameOutputs) -> rmr_kernel.FrameMatrices | None:
        """The frame's matrices from the prediction, if it predicted this pose and the helper has
        them within ``helper_deadline_ms`` of the request (else None; ``result.helper_late``
        says which)."""
        pred, worker = self._prediction, self.worker
        assert self.rate_hz is not None
        if pred is None or worker is None or abs(pred[0] - t_s) > 0.25 / self.rate_hz:
            self._drop_prediction()
            return None
        self.prediction_error = float(np.max(np.abs(q - pred[1])))
        tol = self.live.prediction_tol_rad
        if self.prediction_error > tol or np.max(np.abs(qd - pred[2])) > 300.0 * tol:
            self._drop_prediction()
            return None
        # Never wait long for the other core. On this VM it is sometimes held for 10-100 ms (the
        # helper's 1.3 ms job then takes that long in its own CPU time, with no fault or switch
        # in the guest), and the loop waiting for it was most stalls of over 20 ms in 60 s runs.
        # The deadline counts from the request, about 3 jobs' time: a helper that late is held,
        # while one asked moments ago (frames back to back, at rate 2) is worth waiting for, as
        # building the matrices here costs ~3 ms. While the helper is busy no new prediction is
        # submitted, so only this frame waits.
        got = worker.result(self.live.helper_deadline_ms)
        self._prediction = None
        if got is None:
            result.helper_late = True
            return None
        udot0, A_acc, F0, A_f, E_udot, E_F, axis = got
        return rmr_kernel.FrameMatrices(udot0 + E_udot @ elbow, A_acc, F0 + E_F @ elbow, A_f, axis)

    def provenance_params(self) -> dict[str, Any]:
        return {"live": dataclasses.asdict(self.live), "rate_hz": self.rate_hz, "forces_source": self.force_source,
                **self.params.as_dict()}
