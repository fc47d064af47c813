"""Stage ``forces``: the robot's measured wrench as the wrench on the arm in the elbow frame.

For each wrench sample (the wrench topic, or the external joint torques through the Jacobian:
tau = J^T w, solved for w by least squares): the iiwa's joint angles (interpolated to the
sample's time) give the flange pose by forward kinematics; the session's brace calibration gives the elbow centre and the
humerus; the measured external wrench on the robot (flange coordinates, about the flange origin)
is turned into the opposite wrench on the arm about the elbow centre, and expressed in the elbow
frame (x_el towards the GH centre, z_el the humerus z made perpendicular, y_el = z_el x x_el):
force_y, force_z and the torque about x_el. The RMR stage applies it to the model's humerus at
the elbow every frame (the force along the humerus and the other two torques are carried by the
joints, as in the thesis). Applies to robot recordings only.
"""

from __future__ import annotations

import json
from dataclasses import dataclass

import numpy as np

from pipeline.channel import Channel
from pipeline.errors import PipelineError
from pipeline.robot import lbr
from pipeline.robot.channels import EXTERNAL_TORQUE as TORQUE, JOINT_POSITION as JOINTS, WRENCH, WRENCH_NAMES
from pipeline.robot.session import Session, elbow_axes, wrench_on_arm_in_elbow_frame
from pipeline.stage import Stage, StageContext

ELBOW_WRENCH = "/forces/elbow_wrench"
NAMES = ("force_y", "force_z", "torque_x")


@dataclass(frozen=True)
class Params:
    source: str = "auto"  # "wrench" (the wrench topic), "torque" (external joint torques via J), auto: wrench if present


def elbow_wrench(session: Session, joints: np.ndarray, measured: np.ndarray, use: str,
                 flange: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
    """(force_y, force_z, torque_x) on the arm in the elbow frame from one sample: the joint
    angles and either the flange wrench (force, torque; flange coordinates) or the external
    joint torques. ``flange``: the joints' forward kinematics when already known. Offline and
    live mode both call this."""
    p_f, R_f = lbr.forward(joints) if flange is None else flange
    if use == "wrench":
        force, torque = R_f @ measured[:3], R_f @ measured[3:6]
    else:
        # tau = J^T w: the wrench at the flange (base frame) by least squares, as the driver's
        # force-torque broadcaster estimates it with the Jacobian's pseudo-inverse.
        w = np.linalg.lstsq(lbr.jacobian(joints).T, measured, rcond=None)[0]
        force, torque = w[:3], w[3:]
    R_sh, elbow_s = session.humerus_from_flange(p_f, R_f)
    elbow_b = session.to_base(elbow_s)
    axes = elbow_axes(elbow_b, np.asarray(session.shoulder_in_base), session.R_base_shoulder @ R_sh[:, 2])
    return wrench_on_arm_in_elbow_frame(force, torque, p_f, elbow_b, axes)


def run(ctx: StageContext, p: Params) -> dict[str, Channel]:
    if p.source not in ("auto", "wrench", "torque"):
        raise PipelineError(f"option --set forces.source={p.source}: expected auto, wrench or torque")
    joints = ctx.channels[JOINTS]
    if "session" not in ctx.meta:
        raise PipelineError("recording metadata: a robot recording needs its 'session' calibration (ingest ros2 writes it)")
    use = p.source if p.source != "auto" else ("wrench" if WRENCH in ctx.channels else "torque")
    source = ctx.channels.get(WRENCH if use == "wrench" else TORQUE)
    if source is None:
        raise PipelineError(f"stage forces with source={use} needs channel {WRENCH if use == 'wrench' else TORQUE}, "
                            f"which the recording lacks")
    session = Session.from_dict(json.loads(ctx.meta["session"]))
    period = float(np.median(np.diff(joints.time))) if len(joints) > 1 else 0.0
    if source.time[0] < joints.time[0] - 1.5 * period or source.time[-1] > joints.time[-1] + 1.5 * period:
        raise PipelineError(f"channel {source.topic}: {source.time[0]:.3f}..{source.time[-1]:.3f} s reaches beyond the "
                            f"joint angles' {joints.time[0]:.3f}..{joints.time[-1]:.3f} s (clocks not aligned?)")
    q = np.column_stack([np.interp(source.time, joints.time, joints.values[:, k]) for k in range(7)])
    out = np.empty((len(source), 3))
    order = [source.names.index(n) for n in WRENCH_NAMES] if use == "wrench" else None
    for i in range(len(source)):
        w = source.values[i]
        out[i] = elbow_wrench(session, q[i], w[order] if order else w, use)
        if i % 500 == 0:
            ctx.progress(i + 1, len(source))
    return {ELBOW_WRENCH: Channel(ELBOW_WRENCH, "pipeline.ElbowWrench", NAMES, ("N", "N", "N m"), source.log_time_ns, out,
                                  {"sample_rate_hz": source.attrs.get("sample_rate_hz", ""), "frame": "elbow", "source": use,
                                   "description": "wrench of the robot on the arm, elbow frame (x_el towards the GH centre)"})}


STAGE = Stage(
    name="forces",
    reads=(JOINTS,),
    optional_reads=(WRENCH, TORQUE),
    writes=(ELBOW_WRENCH,),
    applies_when=(WRENCH, TORQUE),
    params=Params(),
    run=run,
    description="robot sessions: the measured wrench as force_y, force_z, torque_x on the arm in the elbow frame",
)
