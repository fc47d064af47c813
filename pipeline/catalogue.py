"""Every channel the pipeline reads or writes, named once: topic, schema, names, units.

Stages, live mode (which records its results under :data:`LIVE_PREFIX` with the same schemas and
names), the views, the comparisons and the exports all take a channel's identity from here; no
other module spells a topic. A spec's ``names`` is ``None`` where the names come from the model
(coordinates, muscles, markers) or the source (EMG channels), and its ``units`` is ``None`` where
they follow the names (``rad`` or ``m`` per coordinate).

``clock`` says what a channel's messages are timed by:

- ``source``: the raw samples, as recorded;
- ``frame``: one message per kinematics frame (``/kinematics/q``'s clock);
- ``map``: the strain maps' cadence (``maps.cadence_hz``), a subset of the frames;
- ``event``: a message per event (a threshold crossing).

``view`` says how the generic view draws a channel the views do not draw specially (a plugin
stage's, see :func:`register`): ``""`` not at all, ``series`` each of its names as a scalar time
series.

A stage added by a plugin (``$PIPELINE_STAGES``, :mod:`stages`) names its channels with
:func:`register`, in its own module: that call is the channel's catalogue entry.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, Mapping

import numpy as np

import schemas
from pipeline.store.channel import Channel

LIVE_PREFIX = "/live"
VIEWS = ("", "series")  # a spec's ``view``

# The rotator-cuff elements whose tendon strain is estimated, in the order of every strain
# channel (the eight Millard muscles of the thoracoscapular model).
RC_ELEMENTS = ("Infraspinatus_I", "Infraspinatus_S", "Subscapularis_S", "Subscapularis_M", "Subscapularis_I",
               "Supraspinatus_P", "Supraspinatus_A", "TeresMinor")
MAP_LAYERS = RC_ELEMENTS + ("max",)
ELBOW_WRENCH_NAMES = ("force_y", "force_z", "torque_x")  # the elbow frame's components the model takes
GH_FORCE_NAMES = ("force_x", "force_y", "force_z", "angle", "limit")
SOLVER_NAMES = ("status", "iterations", "solve_time", "frame_time", "rank")
MAP_POSE_NAMES = ("plane_elv", "shoulder_elv", "axial_rot", "map_axial_rot", "map_strain_max", "strain_max",
                  "over_threshold", "outside_grid")
MAP_POSE_UNITS = ("deg", "deg", "deg", "deg", "%", "%", "flag", "flag")
CROSSING_NAMES = ("element", "direction", "strain", "threshold")
LIVE_FRAME_NAMES = ("latency", "waited", "queue", "skipped", "dropped_before", "source_gap", "matrices_ahead",
                    "prediction_error", "helper_late")
LIVE_FRAME_UNITS = ("ms", "ms", "count", "flag", "count", "s", "flag", "rad", "flag")
GUIDANCE_WAY_BACK_NAMES = ("target_plane_elv", "target_shoulder_elv", "distance", "direction_plane_elv",
                           "direction_shoulder_elv", "level", "contour_plane_elv", "contour_shoulder_elv",
                           "contour_distance", "from_path")
GUIDANCE_WAY_BACK_UNITS = ("deg", "deg", "deg", "1", "1", "1", "deg", "deg", "deg", "1")
GUIDANCE_FORCE_NAMES = ("force_x", "force_y", "force_z")
DECODE_ERROR_NAMES = ("topic", "count", "reason")
DECODE_ERROR_UNITS = ("index", "count", "index")
# A command sent to the robot (pipeline.live.commands): the LBRWrenchCommand's wrench (flange
# frame), the same force in the robot's base frame, the estimate's age and why it was sent.
GUIDANCE_COMMAND_NAMES = ("force_x", "force_y", "force_z", "torque_x", "torque_y", "torque_z",
                          "base_force_x", "base_force_y", "base_force_z", "estimate_age_ms", "cause")
GUIDANCE_COMMAND_UNITS = ("N", "N", "N", "N m", "N m", "N m", "N", "N", "N", "ms", "index")


@dataclass(frozen=True)
class ChannelSpec:
    """One channel's identity.

    Parameters
    ----------
    topic : str
        The MCAP topic.
    schema : str
        The schema's title (:mod:`schemas`).
    names : tuple of str or None
        The values of each message; None: the model's or the source's.
    units : tuple of str, str or None
        One per name, one for all, or None: they follow the names.
    clock : str
        ``source``, ``frame``, ``map`` or ``event`` (see the module's docstring).
    description : str
    view : str
        ``""`` or ``series`` (see the module's docstring).
    """

    topic: str
    schema: str
    names: tuple[str, ...] | None
    units: tuple[str, ...] | str | None
    clock: str
    description: str = ""
    view: str = ""

    def __post_init__(self) -> None:
        if self.view not in VIEWS:
            raise ValueError(f"channel {self.topic}: view {self.view!r} is not one of {list(VIEWS)}")
        if self.view == "series" and self.clock == "source":
            # The view's series are on the frame timeline too; raw samples have no frame.
            raise ValueError(f"channel {self.topic}: a series is drawn on the frames; a source channel has none")
        if self.view == "series" and (self.schema not in schemas.names()
                                      or schemas.load(self.schema).get("x-value") != "scalar"):
            raise ValueError(f"channel {self.topic}: a series is of numbers; {self.schema} is no schema of scalars")

    @property
    def live(self) -> "ChannelSpec":
        """The same channel as live mode records it (under :data:`LIVE_PREFIX`)."""
        # Not drawn as itself: the live view is handed live results under their offline topics.
        return dataclasses.replace(self, topic=LIVE_PREFIX + self.topic, description=f"live mode: {self.topic}",
                                   view="")

    def channel(self, log_time_ns: np.ndarray, values: np.ndarray, attrs: Mapping[str, Any] | None = None, *,
                names: tuple[str, ...] | None = None, units: tuple[str, ...] | str | None = None) -> Channel:
        """A :class:`Channel` of this spec; ``names``/``units`` where the spec leaves them open."""
        names = tuple(names) if names is not None else self.names
        units = units if units is not None else self.units
        if names is None or units is None:
            raise ValueError(f"channel {self.topic}: its names and units come from the model; give them")
        if isinstance(units, str):
            units = (units,) * len(names)
        return Channel(self.topic, self.schema, names, tuple(units), log_time_ns, values, dict(attrs or {}))


def _spec(topic, schema, names, units, clock, description=""):
    return ChannelSpec(topic, schema, names, units, clock, description)


# --- raw: from the sources --------------------------------------------------------------------
MARKERS = _spec("/markers", "pipeline.MarkerPositions", None, "m", "source", "marker positions")
EMG_RAW = _spec("/emg/raw", "pipeline.EMG", None, None, "source", "surface EMG as recorded")
REFERENCE_IK = _spec("/reference/ik", "pipeline.GeneralizedCoordinates", None, None, "source",
                     "the published inverse kinematics")
REFERENCE_RMR = {setting: _spec(f"/reference/rmr/{setting}", "pipeline.ActuatorControls", None, None, "source",
                                f"the published MATLAB RMR solution, {setting.replace('_', ' ')}")
                 for setting in ("with_gh", "without_gh")}
JOINT_POSITION = _spec("/robot/joint_position", "pipeline.GeneralizedCoordinates", None, "rad", "source",
                       "iiwa joint angles as measured")
WRENCH = _spec("/robot/wrench", "pipeline.Wrench", ("force_x", "force_y", "force_z", "torque_x", "torque_y", "torque_z"),
               ("N", "N", "N", "N m", "N m", "N m"), "source",
               "external wrench on the robot at the flange, flange coordinates")
EXTERNAL_TORQUE = _spec("/robot/external_torque", "pipeline.JointTorques", None, "N m", "source",
                        "the driver's estimate of the external joint torques")

# --- kinematics --------------------------------------------------------------------------------
Q_UNFILTERED = _spec("/kinematics/q_unfiltered", "pipeline.GeneralizedCoordinates", None, None, "frame",
                     "generalized coordinates as solved, before filtering")
Q = _spec("/kinematics/q", "pipeline.GeneralizedCoordinates", None, None, "frame", "filtered generalized coordinates")
QD = _spec("/kinematics/qd", "pipeline.GeneralizedCoordinates", None, None, "frame", "generalized speeds")
QDD = _spec("/kinematics/qdd", "pipeline.GeneralizedCoordinates", None, None, "frame", "generalized accelerations")
MARKER_RESIDUALS = _spec("/kinematics/marker_residuals", "pipeline.MarkerResiduals", None, None, "frame",
                         "marker residuals of the inverse kinematics")

# --- forces ------------------------------------------------------------------------------------
ELBOW_WRENCH = _spec("/forces/elbow_wrench", "pipeline.ElbowWrench", ELBOW_WRENCH_NAMES, ("N", "N", "N m"), "frame",
                     "the brace's wrench on the forearm, elbow frame")

# --- rmr ---------------------------------------------------------------------------------------
ACTIVATION = _spec("/rmr/activation", "pipeline.ActuatorControls", None, "activation", "frame", "muscle activations")
RESERVE_CONTROL = _spec("/rmr/reserve_control", "pipeline.ActuatorControls", None, "control", "frame",
                        "reserve actuator controls")
GH_FORCE = _spec("/rmr/gh_force", "pipeline.GlenohumeralReaction", GH_FORCE_NAMES, ("N", "N", "N", "deg", "deg"),
                 "frame", "glenohumeral joint reaction and its angle to the glenoid cone's axis")
ACCELERATION_RESIDUAL = _spec("/rmr/acceleration_residual", "pipeline.CoordinateErrors", None, None, "frame",
                              "accelerations not reproduced by the solution")
ACCELERATION_REMOVED = _spec("/rmr/acceleration_removed", "pipeline.CoordinateErrors", None, None, "frame",
                             "the part of the target accelerations outside the reachable set")
SOLVER = _spec("/rmr/solver", "pipeline.SolverStatus", SOLVER_NAMES, ("code", "count", "ms", "ms", "count"), "frame",
               "the frame's solve")

# --- strain ------------------------------------------------------------------------------------
TENDON_STRAIN = _spec("/strain/tendon_strain", "pipeline.TendonStrain", RC_ELEMENTS, "%", "frame",
                      "rotator-cuff tendon strain")
PASSIVE_STRAIN = _spec("/strain/passive_strain", "pipeline.TendonStrain", RC_ELEMENTS, "%", "frame",
                       "tendon strain of the pose at the activation floor")
SLACK = _spec("/strain/slack", "pipeline.ElementFlags", RC_ELEMENTS, "flag", "frame", "tendon slack")
MUSCULOTENDON_LENGTH = _spec("/strain/musculotendon_length", "pipeline.MusculotendonLength", RC_ELEMENTS, "m", "frame",
                             "musculotendon lengths")
PATH_REPAIR = _spec("/strain/path_repair", "pipeline.MusculotendonLength", RC_ELEMENTS, "mm", "frame",
                    "repaired path length minus OpenSim's")

# --- maps --------------------------------------------------------------------------------------
MAP_STRAIN = _spec("/maps/strain", "pipeline.StrainMap", MAP_LAYERS, "%", "map",
                   "strain maps: plane of elevation x shoulder elevation, per element and their max")
MAP_UNSAFE = _spec("/maps/unsafe", "pipeline.PoseMask", ("over_threshold",), "bitmask", "map",
                   "poses over the strain threshold, a bit per element")
MAP_POSE = _spec("/maps/pose", "pipeline.MapPose", MAP_POSE_NAMES, MAP_POSE_UNITS, "frame", "the pose on its map")
THRESHOLD_CROSSINGS = _spec("/maps/threshold_crossings", "pipeline.ThresholdCrossings", CROSSING_NAMES,
                            ("index", "sign", "%", "%"), "event", "threshold crossings of each element's strain")

# --- guidance ------------------------------------------------------------------------------------
GUIDANCE_MARGIN = _spec("/guidance/margin", "pipeline.StrainMargin", RC_ELEMENTS, "pp", "frame",
                        "each element's threshold minus its strain")
GUIDANCE_ZONE = _spec("/guidance/zone", "pipeline.ElementZones", RC_ELEMENTS, "zone", "frame",
                      "each element's zone: 0 safe, 1 warning, 2 over its threshold")
GUIDANCE_TIME_TO_THRESHOLD = _spec("/guidance/time_to_threshold", "pipeline.TimeToThreshold", RC_ELEMENTS, "s", "frame",
                                   "time until each element's threshold at the current velocity")
GUIDANCE_WAY_BACK = _spec("/guidance/way_back", "pipeline.WayBack", GUIDANCE_WAY_BACK_NAMES, GUIDANCE_WAY_BACK_UNITS,
                          "frame", "the way back (the path's last safe pose, else the nearest contour pose), the danger level, "
                          "and the active map's threshold contour pose nearest the arm")
GUIDANCE_FORCE = _spec("/guidance/restoring_force", "pipeline.RestoringForce", GUIDANCE_FORCE_NAMES, "N", "frame",
                       "the restoring force at the elbow (shoulder frame)")

# --- live mode's own -----------------------------------------------------------------------------
LIVE_FRAMES = _spec("/live/frames", "pipeline.LiveFrame", LIVE_FRAME_NAMES, LIVE_FRAME_UNITS, "frame",
                    "per frame: latency from arrival to result, wait in the queue, frames waiting, skipped muscle "
                    "solve, frames dropped before it, source silence, matrices built ahead from the predicted pose, "
                    "that prediction's error, and the helper late with them (built here)")
DECODE_ERRORS = _spec("/live/decode_errors", "pipeline.DecodeErrors", DECODE_ERROR_NAMES, DECODE_ERROR_UNITS, "event",
                      "samples that did not decode, per topic and reason, reported at most once a second per topic "
                      "(count: since the previous report)")
GUIDANCE_COMMAND = _spec("/live/guidance/command", "pipeline.WrenchCommand", GUIDANCE_COMMAND_NAMES,
                         GUIDANCE_COMMAND_UNITS, "event",
                         "each wrench command sent to the robot (--guide wrench), as sent: the wrench in the flange "
                         "frame, the force in the base frame, the estimate's age (NaN: none) and the cause (an index "
                         "into the channel's 'causes')")

ROBOT_RAW = (JOINT_POSITION, WRENCH, EXTERNAL_TORQUE)

ALL: dict[str, ChannelSpec] = {s.topic: s for s in (
    MARKERS, EMG_RAW, REFERENCE_IK, *REFERENCE_RMR.values(), *ROBOT_RAW,
    Q_UNFILTERED, Q, QD, QDD, MARKER_RESIDUALS, ELBOW_WRENCH,
    ACTIVATION, RESERVE_CONTROL, GH_FORCE, ACCELERATION_RESIDUAL, ACCELERATION_REMOVED, SOLVER,
    TENDON_STRAIN, PASSIVE_STRAIN, SLACK, MUSCULOTENDON_LENGTH, PATH_REPAIR,
    MAP_STRAIN, MAP_UNSAFE, MAP_POSE, THRESHOLD_CROSSINGS,
    GUIDANCE_MARGIN, GUIDANCE_ZONE, GUIDANCE_TIME_TO_THRESHOLD, GUIDANCE_WAY_BACK, GUIDANCE_FORCE,
    LIVE_FRAMES, DECODE_ERRORS, GUIDANCE_COMMAND)}
# A stage's output as live mode records it is its live twin (ChannelSpec.live), under
# LIVE_PREFIX: which outputs live mode records, each stage's live step says
# (pipeline.runner.live_step), so the twins are not listed here; spec() knows them.


def register(new: ChannelSpec) -> ChannelSpec:
    """Add a plugin stage's channel to :data:`ALL` (its live twin is known through it, as every
    stage output's); returns it. A topic already known as another channel is refused (ValueError
    naming it); registering the same spec again is nothing (a module imported twice)."""
    for s in (new, new.live):
        known = _known(s.topic)
        if known is not None and known != s:
            differ = ", ".join(f.name for f in dataclasses.fields(s) if getattr(s, f.name) != getattr(known, f.name))
            raise ValueError(f"channel {s.topic} is already in the catalogue with another {differ}")
    ALL[new.topic] = new
    return new


def _known(topic: str) -> ChannelSpec | None:
    if topic in ALL:
        return ALL[topic]
    offline = ALL.get(topic[len(LIVE_PREFIX):]) if topic.startswith(LIVE_PREFIX + "/") else None
    return offline.live if offline is not None and offline.clock != "source" else None


def spec(topic: str) -> ChannelSpec:
    """The spec of a topic, a live result's (its live twin) too (a KeyError names a topic the
    pipeline does not know)."""
    known = _known(topic)
    if known is None:
        raise KeyError(topic)
    return known


def offline_topic(topic: str) -> str:
    """A live result's topic without the live prefix (others unchanged)."""
    offline = topic[len(LIVE_PREFIX):]
    return offline if topic.startswith(LIVE_PREFIX + "/") and topic not in ALL and offline in ALL else topic
