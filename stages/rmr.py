"""Stage ``rmr``: the Rapid Muscle Redundancy solve, frame by frame.

A thin adapter: the window's kinematics (and the elbow wrench, when the recording has one) in,
the frame loop of :mod:`pipeline.kernels.rmr` (the method, and how this implementation decides
what the published text leaves open, are in :mod:`pipeline.kernels.rmr.loop`), the solution out
as the catalogue's ``/rmr/*`` channels. The model prepared for the solve is the runner's
``rmr_model`` resource; the frame loop is kept from window to window (each frame is bounded by
the last solved one's activations).
"""

from __future__ import annotations

import json

import numpy as np

from pipeline import catalogue
from pipeline.store.channel import Channel
from pipeline.errors import OptionError, PipelineError, parameters_of
from pipeline.kernels.rmr import SKIPPED, STATUS_NAMES, AheadWorker, FrameMatrices, Params, RmrFrameLoop, Solution, \
    frame_matrices, solve_frames
from pipeline.runner.live_step import Live, LiveChannel, LiveContext, LiveFrame, Step
from pipeline.runner.stage import Stage, StageContext, Windows

__all__ = ["Params", "STAGE", "run"]

KINEMATICS = (catalogue.Q, catalogue.QD, catalogue.QDD)
OUTPUTS = (catalogue.ACTIVATION, catalogue.RESERVE_CONTROL, catalogue.GH_FORCE, catalogue.ACCELERATION_RESIDUAL,
           catalogue.ACCELERATION_REMOVED, catalogue.SOLVER)
ACTIVATION, RESERVE_CONTROL, GH_FORCE, SOLVER = (s.topic for s in (catalogue.ACTIVATION, catalogue.RESERVE_CONTROL,
                                                                   catalogue.GH_FORCE, catalogue.SOLVER))


def _wrench(ctx: StageContext, frames: Channel) -> np.ndarray | None:
    """The elbow wrench on the kinematics' clock (a robot's streams need not share sample
    times), or None without the channel (the wrench is then zero)."""
    if catalogue.ELBOW_WRENCH.topic not in ctx.channels:
        return None
    w = ctx.channels[catalogue.ELBOW_WRENCH.topic]  # with the window's context: samples either side of its frames
    order = [w.names.index(n) for n in catalogue.ELBOW_WRENCH_NAMES]
    return np.column_stack([np.interp(frames.time, w.time, w.values[:, j]) for j in order])


def run(ctx: StageContext, p: Params) -> dict[str, Channel]:
    # The window's own frames: the runner adds context either side, which the wrench's
    # interpolation needs and the frame loop must not solve twice.
    q_ch, qd_ch, qdd_ch = (ctx.own(spec.topic) for spec in KINEMATICS)
    # One frame loop for the session: a window continues from the last solved frame of the one before.
    loop = ctx.state.get("loop") or RmrFrameLoop(ctx.meta.get("arm_hanging") == "true", p, ctx.resources["rmr_model"])
    ctx.state["loop"] = loop
    fd = loop.fd
    if q_ch.names != fd.coordinate_names:
        raise PipelineError(f"channel {catalogue.Q.topic}: coordinates differ from the model's")
    nm = fd.n_muscles
    sol = solve_frames(loop, q_ch.time, q_ch.values, qd_ch.values, qdd_ch.values, ctx.progress,
                       wrench=_wrench(ctx, q_ch), reset=ctx.window is None or ctx.window.first)
    t_ns = q_ch.log_time_ns
    common = {"sample_rate_hz": q_ch.attrs.get("sample_rate_hz", ""), "solver": p.solver}
    coords, units = q_ch.names, qdd_ch.units
    out = [
        catalogue.ACTIVATION.channel(t_ns, sol.x[:, :nm], {
            **common, "description": "muscle activations (NaN where the frame is not solved)"},
            names=fd.actuator_names[:nm]),
        catalogue.RESERVE_CONTROL.channel(t_ns, sol.x[:, nm:], {
            **common, "description": "reserve actuator controls (times optimal force)",
            "optimal_force": json.dumps(fd.optimal_force.tolist())}, names=fd.actuator_names[nm:]),
        catalogue.GH_FORCE.channel(t_ns, sol.gh, {
            **common, "frame": "ground", "gh_constraint": str(p.gh_constraint).lower(),
            "description": "force of the humerus on the glenoid, and its angle to the glenoid axis"}),
        catalogue.ACCELERATION_RESIDUAL.channel(t_ns, sol.residual, {
            **common, "description": "achieved minus target acceleration"}, names=coords, units=units),
        catalogue.ACCELERATION_REMOVED.channel(t_ns, sol.removed, {
            **common, "description": "part of the target acceleration outside the reachable set (projected out)"},
            names=coords, units=units),
        catalogue.SOLVER.channel(t_ns, sol.status, {**common, "status_codes": json.dumps(STATUS_NAMES)}),
    ]
    return {ch.topic: ch for ch in out}


# --- live: one frame's solve, its matrices built ahead ----------------------------------------------

def _live_needs(p: Params) -> None:
    if p.solver != "clarabel":
        raise OptionError.setting("rmr.solver", "live mode needs the clarabel solver (slsqp takes ~30 ms a frame)")


class LiveRmr(Step):
    """One frame's solve (:meth:`pipeline.kernels.rmr.RmrFrameLoop.step`), its matrices built
    *before the frame arrives*, at the kinematics' prediction of its pose (``predict_next``:
    the Kalman filter's a-priori state; the Butterworth's output for the raw samples' linear
    extrapolation), by a helper process (:class:`pipeline.kernels.rmr.AheadWorker`) while the
    frame loop finishes the previous frame and waits for the next.

    The frame's own sample moves the estimate from the prediction by about the encoders' noise
    (Kalman: p50 3e-5 rad, which moves activations by p50 2e-5; Butterworth: below 1e-8 rad).
    A pose more than ``live.prediction_tol_rad`` from the prediction (or its speeds more than 300
    times that, in rad/s) has its matrices built afresh, here, as does a frame whose helper is
    not done within ``live.helper_deadline_ms``. The elbow wrench enters through its basis (the
    matrices are linear in it); the SOCP solver is built once and updated every frame."""

    phases = ("helper_wait", "submit", "matrices", "solve")

    def __init__(self, ctx: LiveContext, p: Params):
        options = ctx.options
        self.model = ctx.resource("rmr_model")
        with parameters_of("rmr"):
            self.loop = RmrFrameLoop(ctx.meta.get("arm_hanging") == "true", p, self.model)
        fd = self.fd = self.loop.fd
        coordinates = ctx.shared.get("coordinates")
        if coordinates is not None and tuple(coordinates) != fd.coordinate_names:
            raise PipelineError("live mode: the model's coordinates differ between kinematics and RMR")
        self.predict = ctx.shared.get("predict_next")  # the kinematics' estimator's, if it predicts
        self.default_pose = ctx.shared.get("default_pose", np.zeros(fd.n_coords))
        self.tol, self.deadline_ms = options.prediction_tol_rad, options.helper_deadline_ms
        self.worker = AheadWorker(self.model, fd.n_coords, fd.n_x) if options.workers > 0 else None
        self.rate_hz: float | None = None
        self.prediction: tuple[float, np.ndarray, np.ndarray] | None = None  # (t, q, qd) of the next frame
        self.sol = Solution.empty(1, fd.n_x, fd.n_coords)
        nm = self.nm = fd.n_muscles
        self.unsolved = (np.full(nm, np.nan), np.full(fd.n_x - nm, np.nan), np.full(len(catalogue.GH_FORCE_NAMES), np.nan))
        self.zero_wrench = np.zeros(len(catalogue.ELBOW_WRENCH_NAMES))
        ctx.shared.update(actuators=fd.actuator_names, n_muscles=nm,
                          helper_process=self.worker.worker.proc if self.worker is not None else None)

    def design(self, rate_hz: float) -> None:
        self.rate_hz = rate_hz
        self.prediction = None

    def warm_up(self) -> None:
        fd, nm = self.fd, self.nm
        q0, zeros = self.default_pose.copy(), np.zeros(fd.n_coords)
        mats = frame_matrices(fd, 0.0, q0, zeros, wrench=np.ones(3))
        self.loop.frame(0.0, q0, zeros, zeros, np.zeros(nm), np.ones(nm), np.zeros(fd.n_x), mats)
        if self.worker is not None:
            for _ in range(3):  # the helper's first frames are slow too
                self.worker.submit(0.0, q0, zeros)
                self.worker.result()

    def __call__(self, frame: LiveFrame) -> None:
        v = frame.values
        q, qd, qdd = v[catalogue.Q.topic], v[catalogue.QD.topic], v[catalogue.QDD.topic]
        elbow = v.get(catalogue.ELBOW_WRENCH.topic, self.zero_wrench)
        mats = self._matrices_ahead(frame, q, qd, elbow)
        frame.ahead = mats is not None
        frame.mark()
        self._submit_next(frame)
        frame.mark()
        if mats is None:
            mats = frame_matrices(self.fd, frame.t_s, q, qd, wrench=elbow)
        frame.mark()
        sol, nm = self.sol, self.nm
        frame.solved = self.loop.step(frame.t_s, q, qd, qdd, mats, sol, 0)
        x = sol.x[0].copy()
        v[ACTIVATION], v[RESERVE_CONTROL] = x[:nm], x[nm:]
        v[GH_FORCE], v[SOLVER] = sol.gh[0].copy(), sol.status[0].copy()
        frame.mark()

    def skip(self, frame: LiveFrame) -> None:
        # The estimator saw the frame; the next solved frame's activation bounds span the gap.
        self.prediction = None
        frame.mark()
        self._submit_next(frame)
        frame.mark()
        v = frame.values
        v[ACTIVATION], v[RESERVE_CONTROL], v[GH_FORCE] = self.unsolved
        v[SOLVER] = np.array([SKIPPED, 0, 0, frame.waited_ms, 0], dtype=float)

    def _submit_next(self, frame: LiveFrame) -> None:
        """Have the helper start on the next frame's matrices, at the predicted pose."""
        worker = self.worker
        if frame.predict_next and worker is not None and self.predict is not None and worker.ready():
            predicted = self.predict()
            if predicted is not None:
                assert self.rate_hz is not None
                self.prediction = (frame.t_s + 1.0 / self.rate_hz, predicted[0], predicted[1])
                worker.submit(*self.prediction)  # its matrices, on the other core, now

    def _matrices_ahead(self, frame: LiveFrame, q: np.ndarray, qd: np.ndarray, elbow: np.ndarray
                        ) -> FrameMatrices | None:
        """The frame's matrices from the prediction, if it predicted this pose and the helper has
        them within the deadline of the request (else None; ``frame.helper_late`` says which)."""
        pred, worker = self.prediction, self.worker
        if pred is None or worker is None or self.rate_hz is None or abs(pred[0] - frame.t_s) > 0.25 / self.rate_hz:
            self.prediction = None  # the helper's result, when it comes, is collected (and ignored) by the next submit
            return None
        frame.prediction_error = float(np.max(np.abs(q - pred[1])))
        if frame.prediction_error > self.tol or np.max(np.abs(qd - pred[2])) > 300.0 * self.tol:
            self.prediction = None
            return None
        # Never wait long for the other core. On this VM it is sometimes held for 10-100 ms (the
        # helper's 1.3 ms job then takes that long in its own CPU time, with no fault or switch
        # in the guest), and the loop waiting for it was most stalls of over 20 ms in 60 s runs.
        # The deadline counts from the request, about 3 jobs' time: a helper that late is held,
        # while one asked moments ago (frames back to back) is worth waiting for, as building
        # the matrices here costs ~3 ms. While the helper is busy no new prediction is
        # submitted, so only this frame waits.
        got = worker.result(self.deadline_ms)
        self.prediction = None
        if got is None:
            frame.helper_late = True
            return None
        udot0, A_acc, F0, A_f, E_udot, E_F, axis = got
        return FrameMatrices(udot0 + E_udot @ elbow, A_acc, F0 + E_F @ elbow, A_f, axis)

    def restart(self) -> None:
        self.prediction = None

    def forget(self) -> None:
        self.prediction = None
        self.loop.reset()

    def close(self) -> None:
        worker, self.worker = self.worker, None
        if worker is not None:
            # The last frame asked for the next one's matrices: take that reply first (waiting
            # at most a second), so the helper does not send it into a closed pipe.
            if worker.in_flight:
                try:
                    worker.result(1000.0)
                except PipelineError:
                    pass
            worker.close()


def _live_channels(ctx: LiveContext, p: Params, rate_hz: float) -> list[LiveChannel]:
    rate = {"sample_rate_hz": f"{rate_hz:g}"}
    solver = {**rate, "solver": p.solver}
    actuators, nm = ctx.shared["actuators"], ctx.shared["n_muscles"]
    return [LiveChannel(catalogue.ACTIVATION, solver, actuators[:nm]),
            LiveChannel(catalogue.RESERVE_CONTROL, solver, actuators[nm:]),
            LiveChannel(catalogue.GH_FORCE, {**rate, "frame": "ground"}),
            LiveChannel(catalogue.SOLVER, rate)]


STAGE = Stage(
    name="rmr",
    reads=tuple(spec.topic for spec in KINEMATICS),
    optional_reads=(catalogue.ELBOW_WRENCH.topic,),  # written by the robot sessions' forces stage
    writes=tuple(spec.topic for spec in OUTPUTS),
    params=Params(),
    run=run,
    resources=("rmr_model",),
    description="muscle activations and reserves per frame (RMR: SOCP with activation dynamics and the GH cone)",
    # Frames in order, each bounded by the last solved one's activations: the frame loop is kept
    # from window to window; 1 s of context gives the wrench samples either side of a window.
    windows=Windows(seconds=60.0, context_s=1.0),
    live=Live(build=LiveRmr, channels=_live_channels, needs=_live_needs),
)
