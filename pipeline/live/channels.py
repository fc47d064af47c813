"""The channels of a live recording: the robot's raw topics as they arrived, and live mode's
results under ``/live/`` with the same names, schemas and units as the offline stages' channels.

Live mode records the results a therapist acts on (filtered pose, elbow wrench, activations and
reserves, GH force, solver status, tendon strain, maps) and how each frame was handled; the
intermediate channels (q before filtering, qd, qdd, residuals, l_MT, passive strain) are left to
the offline run, which recomputes them exactly (the recording's encoding is most of the
recorder's work, and it shares the machine with the frame loop).

Live results keep their own prefix so that ``pipeline run`` on a live recording writes the offline
reference beside them rather than over them: the recording then holds both what the therapist
saw and what the offline pipeline makes of the same raw data (``pipeline validate live``).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from typing import Mapping

from pipeline.robot.channels import RAW
from pipeline.strain_tables import RC_ELEMENTS
from stages import maps as maps_stage

PREFIX = "/live"
FRAMES = "/live/frames"
FRAME_NAMES = ("latency", "waited", "queue", "skipped", "dropped_before", "source_gap", "matrices_ahead",
               "prediction_error", "helper_late")
FRAME_UNITS = ("ms", "ms", "count", "flag", "count", "s", "flag", "rad", "flag")
# Samples that did not decode, reported per topic at most once a second: which topic (an index
# into the channel's "topics"), how many since its last report, why (an index into "reasons").
DECODE_ERRORS = "/live/decode_errors"
DECODE_ERROR_NAMES = ("topic", "count", "reason")
DECODE_ERROR_UNITS = ("index", "count", "index")


@dataclass(frozen=True)
class Spec:
    """A channel's identity, fixed before its first message (an MCAP channel record)."""

    topic: str
    schema: str
    names: tuple[str, ...]
    units: tuple[str, ...]
    attrs: Mapping[str, str] = field(default_factory=dict)
    raw: bool = False

    def offline_topic(self) -> str:
        return self.topic[len(PREFIX):] if self.topic.startswith(PREFIX + "/") else self.topic


def live_topic(offline: str) -> str:
    return PREFIX + offline


def specs(coordinates: tuple[str, ...], coordinate_units: tuple[str, ...], actuators: tuple[str, ...],
          n_muscles: int, rate_hz: float, tables, stage_params, raw_attrs: Mapping[str, Mapping[str, str]],
          source_topics: tuple[str, ...] = (), reasons: tuple[str, ...] = ()) -> list[Spec]:
    """Every channel of a live recording, in writing order. ``raw_attrs``: the source's raw
    channels (of :data:`pipeline.robot.channels.RAW`) and their attributes; ``rate_hz``: the
    stream's frame rate, as recognised from its stamps; ``source_topics`` and ``reasons``: the
    indices of :data:`DECODE_ERRORS` (the channel is there when a source decodes topics)."""
    rate = {"sample_rate_hz": f"{rate_hz:g}"}
    gc = "pipeline.GeneralizedCoordinates"
    kp, sp, mp = stage_params.kinematics, stage_params.strain, stage_params.maps
    filt = {**rate, "filter": "causal", "cutoff_hz": repr(kp.cutoff_hz), "filter_order": str(kp.filter_order)}
    out = [Spec(t, RAW[t].schema, RAW[t].names, RAW[t].units, dict(raw_attrs[t]), raw=True)
           for t in RAW if t in raw_attrs]
    strain_common = {**rate, "path_model": sp.path_model, "girdle": "default", "method": "tables"}
    grid_axes = {"plane_elv_deg": json.dumps(tables.pe.tolist()), "shoulder_elv_deg": json.dumps(tables.se.tolist())}
    map_common = {"path_model": sp.path_model, "threshold_pct": json.dumps(list(mp.threshold_pct)),
                  "elements": json.dumps(list(RC_ELEMENTS))}
    derived = [
        Spec("/kinematics/q", gc, coordinates, coordinate_units, filt),
        Spec("/forces/elbow_wrench", "pipeline.ElbowWrench", ("force_y", "force_z", "torque_x"), ("N", "N", "N m"),
             {**rate, "frame": "elbow"}),
        Spec("/rmr/activation", "pipeline.ActuatorControls", actuators[:n_muscles], ("activation",) * n_muscles,
             {**rate, "solver": "clarabel"}),
        Spec("/rmr/reserve_control", "pipeline.ActuatorControls", actuators[n_muscles:],
             ("control",) * (len(actuators) - n_muscles), {**rate, "solver": "clarabel"}),
        Spec("/rmr/gh_force", "pipeline.GlenohumeralReaction", ("force_x", "force_y", "force_z", "angle", "limit"),
             ("N", "N", "N", "deg", "deg"), {**rate, "frame": "ground"}),
        Spec("/rmr/solver", "pipeline.SolverStatus", ("status", "iterations", "solve_time", "frame_time", "rank"),
             ("code", "count", "ms", "ms", "count"), rate),
        Spec("/strain/tendon_strain", "pipeline.TendonStrain", RC_ELEMENTS, ("%",) * 8, strain_common),
        Spec("/maps/pose", "pipeline.MapPose", maps_stage.POSE_NAMES, maps_stage.POSE_UNITS, map_common),
        Spec("/maps/strain", "pipeline.StrainMap", maps_stage.MAP_NAMES, ("%",) * len(maps_stage.MAP_NAMES),
             {**map_common, **grid_axes, "quantum": repr(mp.quantum_pct), "rate_hz": repr(mp.rate_hz)}),
        Spec("/maps/unsafe", "pipeline.PoseMask", ("over_threshold",), ("bitmask",),
             {**map_common, **grid_axes, "quantum": "1", "bits": json.dumps(list(RC_ELEMENTS))}),
        Spec("/maps/threshold_crossings", "pipeline.ThresholdCrossings", ("element", "direction", "strain", "threshold"),
             ("index", "sign", "%", "%"), map_common),
    ]
    out += [Spec(live_topic(s.topic), s.schema, s.names, s.units, {**s.attrs, "description": f"live mode: {s.topic}"})
            for s in derived]
    out.append(Spec(FRAMES, "pipeline.LiveFrame", FRAME_NAMES, FRAME_UNITS,
                    {**rate, "description": "per frame: latency from arrival to result, wait in the queue, frames "
                                            "waiting, skipped muscle solve, frames dropped before it, source silence, "
                                            "matrices built ahead from the predicted pose, that prediction's error, and "
                                            "the helper late with them (built here)"}))
    if source_topics:
        out.append(Spec(DECODE_ERRORS, "pipeline.DecodeErrors", DECODE_ERROR_NAMES, DECODE_ERROR_UNITS,
                        {"topics": json.dumps(list(source_topics)), "reasons": json.dumps(list(reasons)),
                         "description": "samples that did not decode, per topic and reason, reported at most once a "
                                        "second per topic (count: since the previous report)"}))
    return out
