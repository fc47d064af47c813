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
from pipeline.errors import PipelineError
from pipeline.kernels.rmr import STATUS_NAMES, Params, RmrFrameLoop, solve_frames
from pipeline.runner.stage import Stage, StageContext, Windows

__all__ = ["Params", "STAGE", "run"]

KINEMATICS = (catalogue.Q, catalogue.QD, catalogue.QDD)
OUTPUTS = (catalogue.ACTIVATION, catalogue.RESERVE_CONTROL, catalogue.GH_FORCE, catalogue.ACCELERATION_RESIDUAL,
           catalogue.ACCELERATION_REMOVED, catalogue.SOLVER)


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
    loop = ctx.state.get("loop") or RmrFrameLoop(ctx.meta, p, ctx.resources["rmr_model"])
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
)
