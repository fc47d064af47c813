"""Stage ``forces``: the robot's measured wrench as the wrench on the arm in the elbow frame.

The maths is :mod:`pipeline.kernels.forces` (the source's choice, the dead-band's signature, the
frames' alignment, the elbow wrench, the filters), which live mode runs too; this adapter reads
the robot's channels, calls the kernels and builds the output channel, on the joint angles'
clock (the kinematics' frames). The channel says which source it used (``source``, and why) and
what the wrench topic looks like (``wrench_topic``); when the wrench topic is used and shows the
driver's dead-band, the stage warns.

The RMR stage applies it to the model's humerus at the elbow every frame (the force along the
humerus and the other two torques are carried by the joints, as in the thesis). Applies to robot
recordings only.
"""

from __future__ import annotations

import json

import numpy as np

from pipeline import catalogue
from pipeline.store.channel import Channel
from pipeline.errors import PipelineError
from pipeline.kernels import forces as kernel
from pipeline.robot.session import Session
from pipeline.runner.stage import Stage, StageContext

Params = kernel.Params  # the stage's parameters (cli, bench and validate take them from here)

# The channels, as the catalogue names them (validate takes the topics from here).
JOINTS = catalogue.JOINT_POSITION.topic
WRENCH = catalogue.WRENCH.topic
TORQUE = catalogue.EXTERNAL_TORQUE.topic
ELBOW_WRENCH = catalogue.ELBOW_WRENCH.topic


def _wrench_topic(ctx: StageContext, use: str, why: str) -> tuple[str, list[str]]:
    """What the wrench topic looks like (for the channel's attributes), and the warning when the
    stage uses it and it is the driver's estimate."""
    if WRENCH not in ctx.channels:
        return "absent", []
    w_ch = ctx.channels[WRENCH]
    signature = kernel.estimator_signature(w_ch.values[:, [w_ch.names.index(n) for n in kernel.WRENCH_NAMES]])
    if not (signature and use == "wrench"):
        return (f"{kernel.ESTIMATE}: {signature}" if signature else "no dead-band seen"), []
    text = (f"source wrench topic {w_ch.attrs.get('source_topic', WRENCH)} ({why}), which looks like the "
            f"driver's estimate, not a sensor ({signature}): forces within its dead-band of 2 N are cut "
            f"(--set forces.source=torque uses the external joint torques)")
    ctx.warn(text)
    return f"{kernel.ESTIMATE}: {signature}", [text]


CLOCK_SLACK_S = 0.25


def run(ctx: StageContext, p: Params) -> dict[str, Channel]:
    joints = ctx.channels[JOINTS]
    session = Session.from_metadata(ctx.meta)
    kernel.check_method(p)
    use, why = kernel.choose_source(p.source, session, WRENCH in ctx.channels, TORQUE in ctx.channels)
    source = ctx.channels.get(WRENCH if use == "wrench" else TORQUE)
    if source is None:
        raise PipelineError(f"stage forces with source={use} needs channel {WRENCH if use == 'wrench' else TORQUE}, "
                            f"which the recording lacks")
    period = float(np.median(np.diff(joints.time))) if len(joints) > 1 else 0.0
    # Samples beyond the frames are harmless (each frame holds the latest one at or before it),
    # but far beyond them the two clocks are not one: a stream stamped on arrival overruns by a
    # few periods when its publisher falls behind; misaligned clocks are off by seconds.
    slack = max(1.5 * period, CLOCK_SLACK_S)
    if source.time[0] < joints.time[0] - slack or source.time[-1] > joints.time[-1] + slack:
        raise PipelineError(f"channel {source.topic}: {source.time[0]:.3f}..{source.time[-1]:.3f} s reaches beyond the "
                            f"joint angles' {joints.time[0]:.3f}..{joints.time[-1]:.3f} s (clocks not aligned?)")
    wrench_topic, warnings = _wrench_topic(ctx, use, why)
    values = source.values[:, [source.names.index(n) for n in kernel.WRENCH_NAMES]] if use == "wrench" else source.values
    # One rule for offline and live: each frame takes the latest sample at or before its stamp.
    measured = kernel.align_wrench(joints.log_time_ns, source.log_time_ns, values)
    out = np.empty((len(joints), 3))
    for i in range(len(joints)):
        out[i] = kernel.elbow_wrench(session, joints.values[i], measured[i], use)
        if i % 500 == 0:
            ctx.progress(i + 1, len(joints))
    rate = float(joints.attrs.get("sample_rate_hz") or 0.0) or (1.0 / float(np.median(np.diff(joints.time))))
    out, filtered = kernel.smooth(out, joints.time, rate, p, session)
    attrs = {"sample_rate_hz": f"{rate:g}", "frame": "elbow", "source": use, "source_why": why,
             "wrench_topic": wrench_topic, "filter": filtered,
             "description": "wrench of the robot on the arm, elbow frame (x_el towards the GH centre)"}
    if warnings:
        attrs["warnings"] = json.dumps(warnings)
    return {ELBOW_WRENCH: catalogue.ELBOW_WRENCH.channel(joints.log_time_ns, out, attrs)}


STAGE = Stage(
    name="forces",
    reads=(JOINTS,),
    optional_reads=(WRENCH, TORQUE),
    writes=(ELBOW_WRENCH,),
    applies_when=(WRENCH, TORQUE),
    params=Params(),
    version="3",
    run=run,
    description="robot sessions: the measured wrench as force_y, force_z, torque_x on the arm in the elbow frame",
)
