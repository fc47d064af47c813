"""Stage ``kinematics``: markers -> OpenSim inverse kinematics -> Butterworth low-pass -> q, qd, qdd.

The maths is :mod:`pipeline.kernels.kinematics` (IK, the filters, a robot's joints), which live
mode runs too; this adapter picks the source channel, calls the kernels on it with the
recording's model (the runner's ``model`` resource) and builds the output channels.

The source (``source``): ``ik`` solves IK on the markers, or, on a robot recording (joints and
no markers), turns the robot's joint angles into the model's coordinates; ``reference`` takes q
from the recording's published IK instead of solving IK, so that comparisons with the published
MATLAB solutions use identical kinematics (it is filtered the same way); ``robot`` asks for the
joints. All three are declared inputs, so the provenance records which were there.

``frames=N`` keeps the first N frames of every output. The whole trial is solved and filtered
first, so those frames have exactly the values of a whole run: a zero-phase filter's output at
frame k depends on every frame after k, and an unsolved frame's interpolation on the next solved
one, so no shorter input would give them.
"""

from __future__ import annotations

from typing import Collection, Mapping

import json

import numpy as np

from pipeline import catalogue
from pipeline.store.channel import Channel
from pipeline.errors import PipelineError
from pipeline.kernels import kinematics as kernel
from pipeline.robot.session import Session
from pipeline.runner.stage import Stage, StageContext

Params = kernel.Params  # the stage's parameters (cli, bench and validate take them from here)

# The channels, as the catalogue names them (validate and bench take the topics from here).
MARKERS = catalogue.MARKERS.topic
ROBOT = catalogue.JOINT_POSITION.topic  # robot sessions (ingest ros2)
REFERENCE_IK = catalogue.REFERENCE_IK.topic
Q_UNFILTERED = catalogue.Q_UNFILTERED.topic
Q = catalogue.Q.topic
QD = catalogue.QD.topic
QDD = catalogue.QDD.topic
RESIDUALS = catalogue.MARKER_RESIDUALS.topic

SOURCES = {"ik": catalogue.MARKERS, "reference": catalogue.REFERENCE_IK, "robot": catalogue.JOINT_POSITION}


def _source_kind(present: Collection[str], params: Params) -> str:
    """The source's kind: ``ik`` on a recording with joints and no markers is the robot's."""
    if params.source not in SOURCES:
        raise PipelineError(f"stage kinematics: unknown source {params.source!r} (ik, reference or robot)")
    kind = "robot" if params.source == "ik" and ROBOT in present and MARKERS not in present else params.source
    topic = SOURCES[kind].topic
    if topic not in present:
        raise PipelineError(f"stage kinematics with source={params.source} needs channel {topic}, which the recording lacks")
    return kind


def _source(ctx: StageContext, params: Params) -> tuple[str, Channel]:
    kind = _source_kind(ctx.channels, params)
    return kind, ctx.channels[SOURCES[kind].topic]


def _enough_markers(markers: Channel, params: Params) -> None:
    """IK solves a frame from ``min_markers`` markers or more: a setting above the marker set,
    or a marker set no frame of which has that many, leaves every frame unsolved, which is said
    here, naming the setting or the channel, before the solver spends any time."""
    total = len(markers.names)
    if params.min_markers > total:
        raise PipelineError(f"option --set kinematics.min_markers={params.min_markers}: more than the {total} markers "
                            f"of channel {markers.topic} (at most {total}, or every frame is left unsolved)")
    present = (~np.isnan(markers.values[:, :, 0])).sum(axis=1)
    most = int(present.max()) if len(present) else 0
    if most < params.min_markers:
        source = markers.attrs.get("source")
        raise PipelineError(f"channel {markers.topic}{f' (from {source})' if source else ''}: no frame has the "
                            f"{params.min_markers} markers IK needs (kinematics.min_markers); at most {most} of its "
                            f"{total} markers have a value in any frame")


def _marker_weights(meta: Mapping[str, str]) -> dict[str, float]:
    """The IK weight of each marker, as the ingest recorded them (the dataset's IKSetup)."""
    weights = json.loads(meta.get("ik_marker_weights", "{}"))
    if not weights:
        raise PipelineError("stage kinematics: the recording's metadata has no ik_marker_weights (re-ingest it)")
    return weights


def run(ctx: StageContext, params: Params) -> dict[str, Channel]:
    kind, source = _source(ctx, params)
    topic = source.topic
    if kind == "ik":
        _enough_markers(source, params)
    if params.method == "kalman" and kind != "robot":
        raise PipelineError(f"stage kinematics: method=kalman is for robot sessions (its noise is the encoders'); "
                            f"channel {topic} is not a robot's")
    if params.frames < 0:
        raise PipelineError(f"stage kinematics: frames={params.frames} must be 0 (all) or positive")
    n = len(source)
    if n < 3 * (2 * params.filter_order + 1):
        raise PipelineError(f"channel {topic}: {n} frames are too few to filter (need {3 * (2 * params.filter_order + 1)})")
    time_s = source.time
    t_ns = source.log_time_ns
    rate = 1.0 / float(np.median(np.diff(time_s)))
    if params.method != "kalman":  # a bad filter is said before the IK, not after it
        kernel.check_filter(params, rate)
    model = ctx.resources["model"]
    session = Session.from_metadata(ctx.meta) if kind == "robot" else None  # the kernels take it parsed

    marker_names: tuple[str, ...]
    if session is not None:
        q_raw, coordinates = kernel.robot_coordinates(source.values, session, model, ctx.progress)
        errors, flags, marker_names = np.zeros((n, 0)), np.zeros(n, dtype=int), ()
        used = np.zeros(n)
    elif kind == "ik":
        q_raw, errors, flags, coordinates = kernel.solve_ik(source, model, _marker_weights(ctx.meta), params,
                                                            ctx.progress, model_file=ctx.meta.get("model_file", ""))
        marker_names = source.names
        used = (~np.isnan(source.values[:, :, 0])).sum(axis=1)
    else:
        q_raw = source.values
        coordinates = source.names
        markers = ctx.channels.get(MARKERS)  # no IK: the residuals channel only carries flags
        marker_names = markers.names if markers is not None else ()
        errors, flags = np.full((n, len(marker_names)), np.nan), np.zeros(n, dtype=int)
        used = np.zeros(n)

    if tuple(coordinates) != model.info.coordinates:
        raise PipelineError(f"channel {topic}: coordinates differ from the model's {ctx.meta['model_file']}")
    units = model.info.coordinate_units()
    q_filled = kernel.fill_unsolved(q_raw, time_s)
    est = kernel.estimate(q_filled, time_s, rate, params, session)
    keep = slice(None) if params.frames == 0 else slice(0, params.frames)  # the whole trial computed, N frames kept

    def attrs(derivatives: int, what: str) -> dict[str, str]:
        return {"sample_rate_hz": f"{rate:g}", "description": what, "filter": params.method,
                "group_delay_s_at_1hz": repr(est.delay(1.0, derivatives)), **est.design}

    rot = np.array([u == "rad" for u in units])
    t_kept = t_ns[keep]
    res_names, res_units, res_values = kernel.residuals(errors, used, flags, marker_names)
    return {
        Q_UNFILTERED: catalogue.Q_UNFILTERED.channel(
            t_kept, q_filled[keep], {"sample_rate_hz": f"{rate:g}", "source": kind,
                                     "description": "inverse kinematics before filtering (unsolved frames interpolated, see flags)"},
            names=coordinates, units=units),
        Q: catalogue.Q.channel(t_kept, est.q[keep], attrs(0, "filtered generalized coordinates"),
                               names=coordinates, units=units),
        QD: catalogue.QD.channel(t_kept, est.qd[keep], attrs(1, "generalized speeds"),
                                 names=coordinates, units=tuple(np.where(rot, "rad/s", "m/s"))),
        QDD: catalogue.QDD.channel(t_kept, est.qdd[keep], attrs(2, "generalized accelerations"),
                                   names=coordinates, units=tuple(np.where(rot, "rad/s^2", "m/s^2"))),
        RESIDUALS: catalogue.MARKER_RESIDUALS.channel(
            t_kept, res_values[keep],
            {"sample_rate_hz": f"{rate:g}", "markers": json.dumps(list(marker_names)),
             "flag_bits": json.dumps({"marker_missing": kernel.FLAG_MARKER_MISSING,
                                      "too_few_markers": kernel.FLAG_TOO_FEW_MARKERS,
                                      "solver_failed": kernel.FLAG_SOLVER_FAILED}),
             "description": "per-frame IK marker errors (distance model marker to measured, m)"},
            names=res_names, units=res_units),
    }


STAGE = Stage(
    name="kinematics",
    reads=(),
    optional_reads=(MARKERS, REFERENCE_IK, ROBOT),
    writes=(Q_UNFILTERED, Q, QD, QDD, RESIDUALS),
    params=Params(),
    run=run,
    resources=("model",),
    check=_source_kind,
    description="OpenSim IK of the markers (or the reference IK, or the robot's joints), Butterworth low-pass, q, qd, qdd",
)
