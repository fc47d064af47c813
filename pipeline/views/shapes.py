"""The 3-D scene of a batch of frames, logged as columns: bone transforms, muscle strips coloured
by activation, the glenohumeral force arrow and its stability cone, the elbow force.

Every function here takes the batch's scene frames ``sel`` (batch-local indexes) and their
:class:`~pipeline.views.scene.Geometry`, and sends one row per scene frame. Sent as columns:
logging the frames one by one cost more than sampling them.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from pipeline.store.channel import Channel
from pipeline.views.scene import Geometry, Scene, robot_arm
from pipeline.views.style import ELBOW_MM_PER_N, FORCE_MM_PER_N, activation_colors
from pipeline.views.timeline import times

CONE_STRIPS = (25, 2, 2, 2, 2)  # points of the strips of a cone: the rim, then four lines from the apex to it


def strips_array(points: np.ndarray, lengths: np.ndarray) -> Any:
    """Line strips as Rerun's arrow array: ``points`` (n, 3; m) the strips' points one strip after
    the other, ``lengths`` each strip's number of points (what ``rr.LineStrips3D`` makes of a
    list of arrays, without its loop over the strips)."""
    import pyarrow as pa
    from rerun.components import LineStrip3DBatch

    dtype = LineStrip3DBatch._ARROW_DATATYPE
    offsets = np.zeros(len(lengths) + 1, dtype=np.int32)
    np.cumsum(lengths, out=offsets[1:])
    flat = pa.array(np.ascontiguousarray(points, dtype=np.float32).reshape(-1))
    return pa.ListArray.from_arrays(pa.array(offsets), pa.FixedSizeListArray.from_arrays(flat, type=dtype.value_type),
                                    type=dtype)


def cones(apex: np.ndarray, axis: np.ndarray, half_angle: np.ndarray, length: float = 0.035, n: int = 24) -> np.ndarray:
    """The line strips of k stability cones: apex (k, 3; m), axis (k, 3; any length), half-angle
    (k; rad), drawn ``length`` (m) deep; (k, n + 9, 3) points (m): the rim (n + 1 points, closed),
    then the four lines from the apex to the rim at 0, 90, 180 and 270 deg (:data:`CONE_STRIPS`).
    The arithmetic is that of one cone at a time, in the same order, so the points are the same
    to the bit."""
    k = len(apex)
    # np.linalg.norm of one vector is sqrt(v.dot(v)): the same dot, vector by vector.
    axis = axis / np.sqrt(np.array([a.dot(a) for a in axis]))[:, None]
    helper = np.where((np.abs(axis[:, 0]) < 0.9)[:, None], [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]])
    u = np.cross(axis, helper)
    u /= np.sqrt(np.array([a.dot(a) for a in u]))[:, None]
    v = np.cross(axis, u)
    r = length * np.array([math.tan(h) for h in half_angle])  # math.tan: numpy's own tan may differ in the last bit
    phi = np.linspace(0, 2 * math.pi, n + 1)
    rim = (apex + length * axis)[:, None, :] + r[:, None, None] * (np.cos(phi)[None, :, None] * u[:, None, :]
                                                                   + np.sin(phi)[None, :, None] * v[:, None, :])
    spokes = np.stack([np.broadcast_to(apex[:, None, :], (k, 4, 3)), rim[:, 0:n:n // 4]], axis=2)  # (k, 4, 2, 3)
    return np.concatenate([rim, spokes.reshape(k, 8, 3)], axis=1)


def log_bodies(stream: Any, scene: Scene, q: Channel, act: Channel | None, sel: np.ndarray,
               frame_offset: int, geo: Geometry) -> None:
    """The bone transforms, then one row a scene frame of every muscle's strip, its colour by
    activation and its name. Bone transforms go first: a viewer streams the file in order, and
    until a body's transforms arrive its mesh is not drawn (written after the muscle paths, they
    left the 3-D view empty for the first ~20 s in the web viewer)."""
    import rerun as rr

    scene_index = times(q.time[sel], frame_offset + sel)
    for b, body in enumerate(scene.bodies):
        stream.send_columns(f"/shoulder/bones/{body.getName()}", indexes=scene_index,
                            columns=rr.Transform3D.columns(translation=geo.translations[b], mat3x3=geo.rotations[b]))
    n_muscles = len(scene.muscle_names)
    colors = np.full((len(sel), n_muscles, 3), 150, np.uint8)
    if act is not None:
        with_act = sel < len(act)
        a_cols = [act.names.index(m) for m in scene.muscle_names]
        colors[with_act] = activation_colors(act.values[sel[with_act]][:, a_cols])
    stream.send_columns("/shoulder/muscles", indexes=times(q.time[sel], frame_offset + sel, rounded=True), columns=[
        *rr.LineStrips3D.columns(strips=strips_array(geo.points, geo.lengths.ravel()), colors=colors.reshape(-1, 3),
                                 labels=scene.muscle_names * len(sel)).partition(np.full(len(sel), n_muscles)),
        *rr.LineStrips3D.columns(radii=np.full(len(sel), 0.0012, np.float32))])


def log_gh_force(stream: Any, gh: Channel, sel: np.ndarray, frame_offset: int, geo: Geometry) -> None:
    """At the scene frames that have a glenohumeral force: the arrow from the humeral head centre
    (green inside the cone, red outside) and the stability cone."""
    import rerun as rr

    force, angle, limit = gh.values[:, :3], gh.values[:, 3], gh.values[:, 4]
    keep = sel < len(gh)
    g = sel[keep]
    if not len(g):
        return
    inside = angle[g] <= limit[g] + 1e-9
    color = np.where(inside[:, None], [[40, 180, 70]], [[220, 40, 40]]).astype(np.uint8)
    gh_index = times(gh.time[g], frame_offset + g)
    stream.send_columns("/shoulder/gh_force", indexes=gh_index,
                        columns=rr.Arrows3D.columns(origins=geo.head[keep],
                                                    vectors=np.nan_to_num(force[g]) * FORCE_MM_PER_N / 1000,
                                                    colors=color, radii=np.full(len(g), 0.0015)))
    lim = np.where(np.isfinite(limit[g]), limit[g], 0.0)
    points = cones(geo.head[keep], geo.axis[keep], np.array([math.radians(x) for x in lim]))
    strips = strips_array(points.reshape(-1, 3), np.tile(CONE_STRIPS, len(g)))
    stream.send_columns("/shoulder/glenoid_cone", indexes=times(gh.time[g], frame_offset + g, rounded=True), columns=[
        *rr.LineStrips3D.columns(strips=strips).partition(np.full(len(g), len(CONE_STRIPS))),
        *rr.LineStrips3D.columns(colors=np.tile([[90, 140, 230]], (len(g), 1)).astype(np.uint8),
                                 radii=np.full(len(g), 0.0005, np.float32))])


def elbow_force(wrench: Channel, t_s: np.ndarray, geo: Geometry) -> np.ndarray:
    """Robot sessions: the interaction force at the elbow (k, 3; N, ground) at times ``t_s`` of
    the scene frames whose geometry is ``geo``, perpendicular to the humerus (the elbow frame's
    y and z; the wrench interpolated)."""
    fy, fz = (np.interp(t_s, wrench.time, wrench.values[:, wrench.names.index(c)]) for c in ("force_y", "force_z"))
    x = geo.gh_centre - geo.elbow
    x /= np.linalg.norm(x, axis=1, keepdims=True)
    z = geo.humerus_z - np.sum(geo.humerus_z * x, axis=1, keepdims=True) * x
    z /= np.linalg.norm(z, axis=1, keepdims=True)
    y = np.cross(z, x)
    return fy[:, None] * y + fz[:, None] * z


def log_elbow_force(stream: Any, wrench: Channel, q: Channel, sel: np.ndarray, frame_offset: int,
                    geo: Geometry) -> None:
    """Robot sessions: the interaction force at the elbow (:func:`elbow_force`) as an arrow."""
    import rerun as rr

    ts = q.time[sel]
    f = elbow_force(wrench, ts, geo)
    stream.send_columns("/shoulder/elbow_force", indexes=times(ts, frame_offset + sel),
                        columns=rr.Arrows3D.columns(origins=geo.elbow, vectors=f * ELBOW_MM_PER_N / 1000,
                                                    colors=np.tile([[240, 160, 20]], (len(sel), 1)).astype(np.uint8)))


ARM_RADIUS_M = 0.01  # an LBR's links are 10-13 cm across: drawn as a thin line, so that it hides no bone


def joints_at(joints: Channel, t_s: np.ndarray) -> np.ndarray:
    """The arm's joint angles (k, 7; rad) interpolated at times ``t_s``."""
    return np.column_stack([np.interp(t_s, joints.time, joints.values[:, c]) for c in range(joints.values.shape[1])])


def log_robot_arm(stream: Any, session: Any, joints: Channel, q: Channel, sel: np.ndarray, frame_offset: int,
                  geo: Geometry) -> None:
    """Robot sessions: the arm (:func:`pipeline.views.scene.robot_arm`) at the scene frames, one
    line through its base, joints and flange."""
    import rerun as rr

    ts = q.time[sel]
    points = robot_arm(session, joints_at(joints, ts), geo.gh_centre)
    stream.send_columns("/shoulder/robot_arm", indexes=times(ts, frame_offset + sel, rounded=True), columns=[
        *rr.LineStrips3D.columns(strips=strips_array(points.reshape(-1, 3), np.full(len(sel), points.shape[1]))),
        *rr.LineStrips3D.columns(colors=np.tile([[140, 148, 158]], (len(sel), 1)).astype(np.uint8),
                                 radii=np.full(len(sel), ARM_RADIUS_M, np.float32))])
