"""Stage ``forces``: the robot's measured wrench as the wrench on the arm in the elbow frame.

For each wrench sample: the iiwa's joint angles (interpolated to the sample's time) give the
flange pose by forward kinematics; the session's brace calibration gives the elbow centre and the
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
from pipeline.robot import iiwa
from pipeline.robot.session import Session, elbow_axes, wrench_on_arm_in_elbow_frame
from pipeline.stage import Stage, StageContext

JOINTS = "/robot/joint_position"
WRENCH = "/robot/wrench"
ELBOW_WRENCH = "/forces/elbow_wrench"
NAMES = ("force_y", "force_z", "torque_x")


@dataclass(frozen=True)
class Params:
    pass


def run(ctx: StageContext, p: Params) -> dict[str, Channel]:
    joints, wrench = ctx.channels[JOINTS], ctx.channels[WRENCH]
    if "session" not in ctx.meta:
        raise PipelineError("recording metadata: a robot recording needs its 'session' calibration (ingest ros2 writes it)")
    session = Session.from_dict(json.loads(ctx.meta["session"]))
    cols = [wrench.names.index(n) for n in ("force_x", "force_y", "force_z", "torque_x", "torque_y", "torque_z")]
    w = wrench.values[:, cols]
    q = np.column_stack([np.interp(wrench.time, joints.time, joints.values[:, k]) for k in range(7)])
    gh_base = np.asarray(session.shoulder_in_base)
    out = np.empty((len(wrench), 3))
    for i in range(len(wrench)):
        p_f, R_f = iiwa.forward(q[i])
        R_sh, elbow_s = session.humerus_from_flange(p_f, R_f)
        elbow_b = session.to_base(elbow_s)
        axes = elbow_axes(elbow_b, gh_base, session.R_base_shoulder @ R_sh[:, 2])
        out[i] = wrench_on_arm_in_elbow_frame(R_f @ w[i, :3], R_f @ w[i, 3:], p_f, elbow_b, axes)
        if i % 500 == 0:
            ctx.progress(i + 1, len(wrench))
    return {ELBOW_WRENCH: Channel(ELBOW_WRENCH, "pipeline.ElbowWrench", NAMES, ("N", "N", "N m"), wrench.log_time_ns, out,
                                  {"sample_rate_hz": wrench.attrs.get("sample_rate_hz", ""), "frame": "elbow",
                                   "description": "wrench of the robot on the arm, elbow frame (x_el towards the GH centre)"})}


STAGE = Stage(
    name="forces",
    reads=(JOINTS, WRENCH),
    writes=(ELBOW_WRENCH,),
    applies_when=(WRENCH,),
    params=Params(),
    run=run,
    description="robot sessions: the measured wrench as force_y, force_z, torque_x on the arm in the elbow frame",
)
