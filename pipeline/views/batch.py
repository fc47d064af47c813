"""Logging a view: :func:`log_static` once (view coordinates, description, bone meshes), then
:func:`log_batch` per batch of consecutive frames (everything timed), one function per kind of
data: the 3-D scene (:mod:`pipeline.views.shapes`), the time series, the strain maps and their
pose marker, the events (:mod:`pipeline.views.events`). Offline and live log through the same
functions, so that a live view holds what the offline file holds.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Hashable, Iterable, Mapping

import numpy as np

from pipeline import catalogue
from pipeline.store.channel import Channel
from pipeline.models.strain_tables import GH_COORDINATES, RC_ELEMENTS
from pipeline.views import events as ev
from pipeline.views import shapes
from pipeline.views.scene import Geometry, Scene, mesh_arrays
from pipeline.views.map_canvas import POSE_DOT, POSE_DOT_PX, POSE_RING, POSE_RING_PX, MapCanvas, unsafe_zone
from pipeline.views.style import (BONE_COLOR, ELEMENT_COLOURS, FORCE_COLOUR, LARGER_MUSCLES, MAP_BLOCK, MAP_SCALE_PCT,
                                  THRESHOLD_COLOUR, legend_png)
from pipeline.views.timeline import scene_frames, times

# The channels a batch may hold (any may be missing); the frame-aligned ones (all but the maps,
# the crossings and the elbow wrench) hold one row per kinematics frame, from the batch's first.
BATCH_TOPICS = tuple(s.topic for s in (
    catalogue.Q, catalogue.ACTIVATION, catalogue.GH_FORCE, catalogue.SOLVER, catalogue.TENDON_STRAIN,
    catalogue.PATH_REPAIR, catalogue.MAP_STRAIN, catalogue.MAP_POSE, catalogue.THRESHOLD_CROSSINGS,
    catalogue.ELBOW_WRENCH, catalogue.JOINT_POSITION))
FRAME_TOPICS = tuple(t for t in BATCH_TOPICS if t not in (
    catalogue.MAP_STRAIN.topic, catalogue.THRESHOLD_CROSSINGS.topic, catalogue.ELBOW_WRENCH.topic,
    catalogue.JOINT_POSITION.topic))


def series_topics(topics: Iterable[str]) -> list[str]:
    """Those of ``topics`` drawn as generic time series: the catalogue's ``view="series"``
    channels (a plugin stage's) that :data:`BATCH_TOPICS` do not draw specially; looked up now,
    as a plugin registers its channels when the stage registry is imported."""
    return [t for t in topics if t not in BATCH_TOPICS and (s := catalogue.ALL.get(t)) is not None and s.view == "series"]


@dataclass
class BatchState:
    """What :func:`log_batch` keeps between the batches of one stream: the static entities
    already logged (map legend, threshold line styles), the thresholds and the map grid last
    seen (a batch without ``/maps/strain`` places the pose marker on that grid)."""

    static_logged: set[str] = field(default_factory=set)
    thresholds: list = field(default_factory=list)
    grid: tuple[np.ndarray, np.ndarray] | None = None  # (plane_elv_deg, shoulder_elv_deg)
    legend: tuple | None = None  # (vmax, grid) of the legend logged
    runs: dict[Hashable, ev.Run] = field(default_factory=dict)  # interval events still open at the last batch's end
    session: Any = None  # a robot session's settings (pipeline.robot.session.Session): the arm is drawn
    _canvas: MapCanvas | None = None

    def canvas(self) -> MapCanvas:
        """The frame of the maps of :attr:`grid` (drawn again only when the grid changes)."""
        assert self.grid is not None
        c = self._canvas
        if c is None or not (np.array_equal(c.pe, self.grid[0]) and np.array_equal(c.se, self.grid[1])):
            c = self._canvas = MapCanvas(*self.grid)
        return c


def header_markdown(meta: Mapping[str, str], name: str) -> str:
    """Whose session, when, which exercise and stiffness, the model and the thresholds: the
    view's header (what a recording does not say: "not recorded")."""
    from pipeline import safety
    from pipeline.recording.clock import of_recording as clock_of
    from pipeline.robot.session import session_labels

    labels = session_labels(meta)
    session = json.loads(meta.get("session", "{}")) if meta.get("dataset") == "robot" else {}
    clock = clock_of(meta)
    when = clock.utc()[:19].replace("T", " ") + " UTC" if clock.known else "not recorded"
    stiffness = f"{labels['stiffness_N_per_m']:g} N/m" if labels["stiffness_N_per_m"] else "not recorded"
    shown = "; ".join(f"{v:g} % ({who})" for v, who in threshold_groups(list(safety.of_metadata(meta).per_element())))
    rows = [("patient", session.get("patient") or "not recorded"), ("session", when),
            ("exercise", labels["exercise"] or meta.get("task_label") or "not recorded"),
            ("robot", f"{labels['robot']}, stiffness {stiffness}" if labels["robot"] else "none (motion capture)"),
            ("recording", f"{meta.get('trial', name)}, model {meta.get('model_name') or meta.get('model_file', '')}"),
            ("thresholds", shown)]
    return "\n".join(f"**{k}**: {v}  " for k, v in rows)


def log_static(stream: Any, meta: Mapping[str, str], name: str, scene: Scene | None) -> None:
    """The one-time part of a view: view coordinates, the recording's description and the bone
    meshes (static; their poses come per frame from :func:`log_batch`)."""
    import rerun as rr

    stream.log("/", rr.ViewCoordinates.RIGHT_HAND_Y_UP, static=True)  # OpenSim: y up, x forward
    stream.log("/recording", rr.TextDocument(header_markdown(meta, name), media_type=rr.MediaType.MARKDOWN), static=True)
    if scene is None:
        return
    geometry = scene.geometry_dir
    for body, mesh_file, scale in scene.poses.meshes:
        vertices, triangles = mesh_arrays(geometry / mesh_file, scale)
        entity = f"/shoulder/bones/{body}/{Path(mesh_file).stem}"
        stream.log(entity, rr.Mesh3D(vertex_positions=vertices, triangle_indices=triangles,
                                     albedo_factor=BONE_COLOR + (255,)), static=True)


def log_legend(stream: Any, state: BatchState, vmax: float, pe: np.ndarray, se: np.ndarray) -> None:
    """The map legend (static), unless the one logged already shows this scale and grid."""
    import rerun as rr

    key = (float(vmax), tuple(pe.tolist()), tuple(se.tolist()))
    if state.legend != key:
        stream.log("/maps/legend", rr.EncodedImage(contents=legend_png(vmax, pe, se), media_type="image/png"), static=True)
        state.legend = key


class _Clock:
    """A batch's frames: their clock (the kinematics, else any other frame-aligned channel), the
    time columns of its channels (built once per channel and batch), and the frame of a message."""

    def __init__(self, frame_offset: int, ref: Channel | None):
        self.frame_offset, self.ref = frame_offset, ref
        self.t_index = {int(v): frame_offset + i for i, v in enumerate(ref.log_time_ns)} if ref is not None else {}
        self._indexes: dict[str, list] = {}

    def index(self, c: Channel) -> list:
        """The time columns of a frame-aligned channel."""
        if c.topic not in self._indexes:
            self._indexes[c.topic] = times(c.time, self.frame_offset + np.arange(len(c)))
        return self._indexes[c.topic]

    def at(self, t_ns: int, own_s: float) -> tuple[int, float]:
        """(frame, time) of a message timed t_ns: its frame (else, as offline, the batch's first)."""
        i = self.t_index.get(int(t_ns), self.frame_offset)
        return i, (float(self.ref.time[i - self.frame_offset]) if self.ref is not None else own_s)

    @property
    def time(self) -> np.ndarray:
        assert self.ref is not None, "a batch with frame-aligned channels has a clock"
        return self.ref.time


def log_batch(stream: Any, channels: Mapping[str, Channel], frame_offset: int = 0, *, element: str = "max",
              vmax: float = MAP_SCALE_PCT, scene: Scene | None = None, scene_every: int = 1,
              state: BatchState | None = None, final: bool = True, geometry: Geometry | None = None) -> int:
    """Log a batch of consecutive frames: ``channels`` (any of :data:`BATCH_TOPICS`, and any
    :func:`series_topics`) hold only the batch's frames, the first of them being frame
    ``frame_offset`` of the recording.

    Every frame gets its numbers (time series, sent as columns) and its map pose marker; the
    3-D scene (bone transforms, muscle strips, GH force arrow and cone, elbow force) is drawn
    at the frames whose index is a multiple of ``scene_every`` (1: every frame), and only with
    ``scene`` and ``/kinematics/q``; ``geometry``: the scene's geometry at those frames
    (:func:`scene_frames`), sampled beforehand (None: sampled here). Map images are drawn at
    the frames that have one, on a colour scale from 0 to ``vmax`` (every view's, by default).

    Events are logged with the batch that has them; an interval (pose off the grid, a wrap
    repair in use) that reaches the batch's end is held open in ``state`` and logged, at its
    first frame and with its whole extent, by the batch in which it ends (or, ``final``, by
    this one: offline, the last window's batch; live, ``final=False`` and a last empty final
    batch at the end). Returns the number of events logged.
    """
    state = state if state is not None else BatchState()
    q = channels.get(catalogue.Q.topic)
    act = channels.get(catalogue.ACTIVATION.topic)
    gh = channels.get(catalogue.GH_FORCE.topic)
    solver = channels.get(catalogue.SOLVER.topic)
    strain = channels.get(catalogue.TENDON_STRAIN.topic)
    repair = channels.get(catalogue.PATH_REPAIR.topic)
    maps = channels.get(catalogue.MAP_STRAIN.topic)
    pose = channels.get(catalogue.MAP_POSE.topic)
    crossings = channels.get(catalogue.THRESHOLD_CROSSINGS.topic)
    wrench = channels.get(catalogue.ELBOW_WRENCH.topic)
    clock = _Clock(frame_offset, next((c for c in (q, act, strain, pose, solver, gh, repair) if c is not None and len(c)), None))
    events: list[ev.Event] = []

    # The 3-D scene at the scene frames (its geometry sampled here unless given).
    sel, geo = np.arange(0), None
    if scene is not None and q is not None:
        sel = scene_frames(frame_offset, len(q), scene_every)
        if len(sel):
            geo = geometry if geometry is not None else scene.sample(q.names, q.values[sel])
            shapes.log_bodies(stream, scene, q, act, sel, frame_offset, geo)
    if gh is not None and len(gh):
        if geo is not None:
            shapes.log_gh_force(stream, gh, sel, frame_offset, geo)
        _log_gh_cone(stream, clock, gh)
    if wrench is not None and len(wrench) and geo is not None and q is not None:
        shapes.log_elbow_force(stream, wrench, q, sel, frame_offset, geo)
    joints = channels.get(catalogue.JOINT_POSITION.topic)
    if joints is not None and len(joints) and geo is not None and q is not None and state.session is not None:
        shapes.log_robot_arm(stream, state.session, joints, q, sel, frame_offset, geo)

    # Time series, every frame.
    if q is not None and len(q):
        _log_gh_angles(stream, clock, q)
    if act is not None and len(act):
        _log_activation(stream, clock, act)
    if pose is not None:
        state.thresholds = json.loads(pose.attrs.get("threshold_pct", "[]"))
    if strain is not None and len(strain):
        _log_strain(stream, clock, strain, state)
    if wrench is not None and len(wrench) and q is not None and len(q):
        _log_force(stream, clock, wrench, q, state)
    if solver is not None and len(solver):
        _log_solver(stream, clock, solver)
        events += ev.solver_events(solver.column("status"), frame_offset, clock.time)
    for topic in series_topics(channels):
        if len(channels[topic]):
            _log_series(stream, clock, channels[topic])

    # Maps: RGB on a fixed scale at the frames that have one, the pose marker every frame, a legend.
    shown = _log_maps(stream, clock, maps, state, element, vmax)
    if pose is not None and len(pose) and state.grid is not None:
        _log_pose(stream, clock, pose, state, shown)
        events += ev.outside_events(state.runs, pose.column("outside_grid") > 0, frame_offset, clock.time, final)
    if crossings is not None and len(crossings):
        events += ev.crossing_events(crossings, clock.at)
    if repair is not None and len(repair):
        events += ev.repair_events(state.runs, repair, frame_offset, clock.time, final)
    if final:  # intervals left open by earlier batches whose channel this batch does not have
        events += ev.closing_events(state.runs)
    return ev.log_events(stream, events)


def _scalars(stream: Any, entity: str, index: list, values: np.ndarray) -> None:
    import rerun as rr

    stream.send_columns(entity, indexes=index, columns=rr.Scalars.columns(scalars=values))


def _log_gh_cone(stream: Any, clock: _Clock, gh: Channel) -> None:
    """The GH force's angle to the glenoid axis and the cone's limit (deg)."""
    for name, values in (("angle", gh.values[:, 3]), ("limit", gh.values[:, 4])):
        _scalars(stream, f"/plots/gh_cone/{name}", clock.index(gh), values)


def _log_gh_angles(stream: Any, clock: _Clock, q: Channel) -> None:
    for c in GH_COORDINATES:
        _scalars(stream, f"/plots/gh_angles/{c}", clock.index(q), np.degrees(q.column(c)))


def _log_activation(stream: Any, clock: _Clock, act: Channel) -> None:
    """The rotator cuff's activations and those of the larger muscles the model has."""
    for m in RC_ELEMENTS + tuple(x for x in LARGER_MUSCLES if x in act.names):
        _scalars(stream, f"/plots/activation/{m}", clock.index(act), act.column(m))


def _style(stream: Any, state: BatchState, entity: str, colour: tuple[int, int, int], name: str, width: float) -> None:
    """A series' colour, label and width, logged once per stream (static)."""
    import rerun as rr

    if entity not in state.static_logged:
        stream.log(entity, rr.SeriesLines(colors=colour, names=name, widths=width), static=True)
        state.static_logged.add(entity)


def _log_strain(stream: Any, clock: _Clock, strain: Channel, state: BatchState) -> None:
    """Each element's tendon strain in its own colour and name, and its threshold: one line when
    every element has the same, else each element's in its colour."""
    for k, e in enumerate(RC_ELEMENTS):
        _style(stream, state, f"/plots/strain/{e}", ELEMENT_COLOURS[k], e.replace("_", " "), 2.0)
        _scalars(stream, f"/plots/strain/{e}", clock.index(strain), strain.column(e))
    for value, label in threshold_groups(list(state.thresholds)):
        entity = f"/plots/strain/threshold_{value:g}".replace(".", "_")
        _style(stream, state, entity, THRESHOLD_COLOUR, f"threshold {value:g} % ({label})", 1.0)
        _scalars(stream, entity, clock.index(strain), np.full(len(strain), value))


def threshold_groups(thresholds: list[float]) -> list[tuple[float, str]]:
    """The distinct thresholds and whose they are, the most common first: ``every element``,
    or ``the others`` beside those named (one line per value, not per element)."""
    if not thresholds:
        return []
    values = sorted(set(thresholds), key=lambda v: (-thresholds.count(v), v))
    out = []
    for i, v in enumerate(values):
        names = [e.replace("_", " ") for e, t in zip(RC_ELEMENTS, thresholds) if t == v]
        label = "every element" if len(values) == 1 else "the others" if i == 0 and len(names) > 2 else ", ".join(names)
        out.append((v, label))
    return out


def _log_force(stream: Any, clock: _Clock, wrench: Channel, q: Channel, state: BatchState) -> None:
    """The interaction force's magnitude at the elbow (N) at every frame, the wrench interpolated
    there as the 3-D arrow is (a window's wrench holds its neighbours' edge samples: each frame
    is logged once, by its own window)."""
    entity = "/plots/force/magnitude"
    _style(stream, state, entity, FORCE_COLOUR, "force on the arm (N)", 2.0)
    fy, fz = (np.interp(q.time, wrench.time, wrench.column(c)) for c in ("force_y", "force_z"))
    _scalars(stream, entity, clock.index(q), np.hypot(fy, fz))


def _log_solver(stream: Any, clock: _Clock, solver: Channel) -> None:
    for name in ("status", "iterations", "solve_time"):
        _scalars(stream, f"/plots/solver/{name}", clock.index(solver), solver.column(name))


def _log_series(stream: Any, clock: _Clock, c: Channel) -> None:
    """Each of a channel's values at ``<topic>/<name>``; a channel not on the frames (map,
    event) at the frame of each message, as the maps are."""
    if catalogue.ALL[c.topic].clock == "frame":
        index = clock.index(c)
    else:
        index = times(c.time, np.array([clock.at(t, s)[0] for t, s in zip(c.log_time_ns, c.time)], dtype=np.int64))
    for j, name in enumerate(c.names):
        _scalars(stream, f"{c.topic}/{name}", index, c.values[:, j])


def _log_maps(stream: Any, clock: _Clock, maps: Channel | None, state: BatchState, element: str,
              vmax: float) -> dict[str, int | None]:
    """The batch's maps (``element``'s and the max) as framed images with their axes in degrees
    and the unsafe zone's edge (:class:`~pipeline.views.map_canvas.MapCanvas`), a block of maps
    at a time (bounded memory); the legend. Returns the maps shown: name -> layer (None: no map
    in this batch)."""
    import rerun as rr

    if maps is not None:
        state.grid = (np.array(json.loads(maps.attrs["plane_elv_deg"])), np.array(json.loads(maps.attrs["shoulder_elv_deg"])))
    shown: dict[str, int | None] = {"max": None, element: None}
    if maps is None or not len(maps) or state.grid is None:
        return shown
    pe, se = state.grid
    top = vmax
    log_legend(stream, state, top, pe, se)
    canvas = state.canvas()
    shown = {"max": len(maps.names) - 1, element: maps.names.index(element)}
    frames, map_times = np.array([clock.at(t, s)[0] for t, s in zip(maps.log_time_ns, maps.time)]), maps.time
    for a in range(0, len(maps), MAP_BLOCK):
        b = min(a + MAP_BLOCK, len(maps))
        map_index = times(map_times[a:b], frames[a:b], rounded=True)
        for name, j in shown.items():
            assert j is not None
            rgb = canvas.images(maps.values[a:b, j], top, unsafe_zone(maps.values[a:b], j, state.thresholds))
            # The format of one image, as rr.Image gives it, repeated: the rows are what logging each gave.
            image_format = rr.Image(rgb[0]).format
            assert image_format is not None
            fmt = image_format.as_arrow_array()
            stream.send_columns(f"/maps/{name}/image", indexes=map_index, columns=rr.Image.columns(
                buffer=rgb.reshape(b - a, -1), format=fmt.take(np.zeros(b - a, dtype=np.int64))))
    return shown


def _log_pose(stream: Any, clock: _Clock, pose: Channel, state: BatchState, shown: Mapping[str, int | None]) -> None:
    """The pose marker on each shown map, every frame (clipped to the grid's edge)."""
    import rerun as rr

    xy = state.canvas().pixels(pose.column("plane_elv"), pose.column("shoulder_elv"))
    n = len(pose)
    for name in shown:
        # A red dot in a white ring: seen on the dark and the bright end of the scale alike.
        # Drawn in that order (draw order: the dot above the ring, both above the image).
        for entity, radius, colour, order in (("pose_ring", POSE_RING_PX, POSE_RING, 20.0),
                                              ("pose", POSE_DOT_PX, POSE_DOT, 30.0)):
            stream.send_columns(f"/maps/{name}/{entity}", indexes=clock.index(pose),
                                columns=rr.Points2D.columns(positions=xy, radii=np.full(n, radius),
                                                            colors=np.tile([colour], (n, 1)).astype(np.uint8),
                                                            draw_order=np.full(n, order, np.float32)))