"""A recording as a Rerun recording (.rrd): the shoulder, the muscles and the strain maps on one
timeline, with a saved layout (blueprint).

Timelines: ``time`` (the recording's own clock, s) and ``frame`` (index of the kinematics frame).

Entity paths (documented in the README; colours are fixed so every recording looks alike):

- ``/shoulder/bones/<body>``: the model's bone meshes (Geometry/*.vtp, scaled as in the model),
  each placed by its body's pose in ground per frame; bone colour.
- ``/shoulder/muscles``: one line strip per muscle, its path through the wrap points, coloured
  by activation (grey at 0 to red at 1, :func:`activation_colors`).
- ``/shoulder/gh_force``: the force of the humerus on the glenoid, an arrow from the humeral head
  centre (1 mm per 5 N); green inside the cone, red outside.
- ``/shoulder/glenoid_cone``: the stability cone (apex the humeral head centre, axis towards the
  glenoid centre, half-angle the solver's limit).
- ``/shoulder/elbow_force``: robot sessions: the interaction force at the elbow (1 mm per 0.5 N).
- ``/plots/gh_angles/<coordinate>``, ``/plots/activation/<muscle>``, ``/plots/strain/<element>``
  (and ``/plots/strain/threshold``), ``/plots/gh_cone/{angle,limit}``, ``/plots/solver/...``:
  time series.
- ``/maps/<element>`` and ``/maps/max``: the active strain map (RGB, viridis on a fixed scale,
  rows shoulder elevation descending, columns plane of elevation) with ``.../pose`` marking the
  current pose; ``/maps/legend``: the colour scale and axes (Rerun's colour-mapped images show
  no legend, so one is rendered).
- ``/events``: infeasible frames, threshold crossings, wrap repairs in use, frames off the grid.

A view is written in two parts: :func:`log_static` once (view coordinates, description, bone
meshes) and :func:`log_batch` per batch of consecutive frames (everything timed). Offline,
:func:`write_rrd` logs the recording window by window (bounded memory; the file is the one a
single batch gives), the 3-D scene sampled ahead in worker processes; live, :class:`LiveView`
logs the frames as they come, to a viewer over gRPC and/or an .rrd, the 3-D scene at a reduced
rate.
"""

from __future__ import annotations

import io
import json
import math
import os
import tempfile
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Mapping

import numpy as np

from .. import data, model, processes
from ..channel import Channel
from ..errors import PipelineError
from ..stage import Window
from ..recording import Recording
from ..strain_tables import GH_COORDINATES, RC_ELEMENTS, Grid

APPLICATION_ID = "shoulder-strain"
BONE_COLOR = (227, 218, 201)
FORCE_MM_PER_N = 0.2  # GH force arrow: 1 mm per 5 N
ELBOW_MM_PER_N = 2.0
MAP_UPSCALE = 4  # map pixels per grid node: large enough for the pose marker to sit on a cell
MAP_BLOCK = 100  # maps coloured and sent at a time: 8 MB of RGB (184 x 148) per map entity
LARGER_MUSCLES = ("DeltoideusClavicle_A", "DeltoideusScapula_M", "DeltoideusScapula_P", "PectoralisMajorClavicle_S",
                  "PectoralisMajorThorax_M", "LatissimusDorsi_M", "TeresMajor", "TrapeziusScapula_M",
                  "SerratusAnterior_M", "BIC_long", "TRIlong")


def activation_colors(a: np.ndarray) -> np.ndarray:
    """RGB (uint8) for activations 0..1: light grey at 0, red at 1 (NaN: dark grey)."""
    a = np.asarray(a, dtype=float)
    low, high = np.array([175.0, 175.0, 190.0]), np.array([220.0, 30.0, 30.0])
    t = np.clip(np.nan_to_num(a, nan=0.0), 0.0, 1.0)[..., None]
    rgb = low + (high - low) * t
    rgb[np.isnan(a)] = (90.0, 90.0, 90.0)
    return rgb.astype(np.uint8)


def viridis_rgb(values: np.ndarray, vmax: float) -> np.ndarray:
    from matplotlib import colormaps

    return (colormaps["viridis"](np.clip(values / vmax, 0.0, 1.0))[..., :3] * 255).astype(np.uint8)


@dataclass(frozen=True)
class ViewSummary:
    rrd: Path
    frames: int
    maps: int
    events: int
    element: str


def _mesh_arrays(path: Path, scale: np.ndarray):
    osim = model._opensim()
    pm = osim.PolygonalMesh()
    pm.loadFile(str(path))
    vertices = np.array([[pm.getVertexPosition(i)[k] for k in range(3)] for i in range(pm.getNumVertices())]) * scale
    faces = []
    for f in range(pm.getNumFaces()):
        ids = [pm.getFaceVertex(f, j) for j in range(pm.getNumVerticesForFace(f))]
        faces.extend([ids[0], ids[j], ids[j + 1]] for j in range(1, len(ids) - 1))  # fan: polygons to triangles
    return vertices, np.array(faces, dtype=np.uint32)


class _Poses:
    """Per-frame geometry from the model: body poses, muscle paths, GH centre and cone axis."""

    def __init__(self, model_file: Path, sha: str | None):
        osim = model._opensim()
        self.osim = osim
        self.model = model.load_private(model_file)
        self.state = self.model.initSystem()
        self.bodies = [self.model.getBodySet().get(i) for i in range(self.model.getBodySet().getSize())]
        ms = self.model.getMuscles()
        self.muscles = [ms.get(i) for i in range(ms.getSize())]
        mk = self.model.getMarkerSet()
        self.head, self.glenoid = mk.get("HumHead_Center"), mk.get("Glenoid_Center")
        joints = self.model.getJointSet()
        self.elbow_frame = joints.get("elbow").getParentFrame()
        self.gh_frame = joints.get("GlenoHumeral").getChildFrame()
        self.humerus = self.model.getBodySet().get("humerus")
        cs = self.model.getCoordinateSet()
        self.coordinates = {cs.get(i).getName(): cs.get(i) for i in range(cs.getSize())}
        self.meshes = []
        for c in self.model.getComponentsList():
            if c.getConcreteClassName() == "Mesh":
                mesh = osim.Mesh.safeDownCast(c)
                self.meshes.append((mesh.getFrame().getName(), mesh.get_mesh_file(),
                                    np.array([mesh.get_scale_factors()[k] for k in range(3)])))

    def set(self, names, q) -> None:
        for n, v in zip(names, q):
            self.coordinates[n].setValue(self.state, float(v), False)
        self.model.realizePosition(self.state)

    def body_pose(self, body):
        t = body.getTransformInGround(self.state)
        r = t.R().asMat33()
        p = t.p()
        return np.array([p[0], p[1], p[2]]), np.array([[r.get(i, j) for j in range(3)] for i in range(3)])

    def path_points(self, out: list) -> list[int]:
        """Append every muscle's current path (m, ground) to ``out``, as (x, y, z) tuples, muscle
        after muscle: the path points with, between two wrap points, the arc over the wrap
        surface. Returns the number of points of each muscle's path."""
        s, wrap_cast = self.state, self.osim.PathWrapPoint.safeDownCast
        lengths = []
        for m in self.muscles:
            path = m.getGeometryPath().getCurrentPath(s)
            before = len(out)
            after_wrap = False  # the previous point is a wrap point: this one ends an arc
            for i in range(path.getSize()):
                pt = path.get(i)
                wrap = wrap_cast(pt)
                if wrap is not None and after_wrap:
                    # The arc over the wrap surface, stored in the wrap body's frame.
                    frame = wrap.getParentFrame()
                    arc = wrap.getWrapPath(s)
                    for k in range(arc.getSize()):
                        g = frame.findStationLocationInGround(s, arc.get(k))
                        out.append((g[0], g[1], g[2]))
                after_wrap = wrap is not None
                g = pt.getLocationInGround(s)
                out.append((g[0], g[1], g[2]))
            lengths.append(len(out) - before)
        return lengths

    def point(self, marker) -> np.ndarray:
        g = marker.getLocationInGround(self.state)
        return np.array([g[0], g[1], g[2]])

    def frame_origin(self, frame) -> np.ndarray:
        p = frame.getPositionInGround(self.state)
        return np.array([p[0], p[1], p[2]])

    def humerus_z(self) -> np.ndarray:
        r = self.humerus.getTransformInGround(self.state).R().asMat33()
        return np.array([r.get(0, 2), r.get(1, 2), r.get(2, 2)])


def _strips_array(points: np.ndarray, lengths: np.ndarray):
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


CONE_STRIPS = (25, 2, 2, 2, 2)  # points of the strips of a cone: the rim, then four lines from the apex to it


def _cones(apex: np.ndarray, axis: np.ndarray, half_angle: np.ndarray, length: float = 0.035, n: int = 24) -> np.ndarray:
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


def _legend_png(vmax: float, pe: np.ndarray, se: np.ndarray) -> bytes:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig = plt.figure(figsize=(4.0, 1.5), dpi=100)
    ax = fig.add_axes([0.06, 0.62, 0.88, 0.2])
    ax.imshow(np.linspace(0, vmax, 256)[None, :], aspect="auto", cmap="viridis", extent=(0, vmax, 0, 1))
    ax.set_yticks([])
    ax.set_title("tendon strain (%)", fontsize=11, pad=3)
    ax.tick_params(labelsize=10)
    fig.text(0.06, 0.2, f"x: plane of elevation {pe[0]:g} to {pe[-1]:g} deg", fontsize=9)
    fig.text(0.06, 0.05, f"y: shoulder elevation {se[0]:g} to {se[-1]:g} deg (up); red: current pose", fontsize=9)
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    plt.close(fig)
    return buf.getvalue()


def _intervals(mask: np.ndarray) -> list[tuple[int, int]]:
    """(start, end) index pairs (inclusive) of the runs of True."""
    out, start = [], None
    for i, m in enumerate(mask):
        if m and start is None:
            start = i
        if not m and start is not None:
            out.append((start, i - 1))
            start = None
    if start is not None:
        out.append((start, len(mask) - 1))
    return out


def blueprint(element: str, look_at: np.ndarray | None = None):
    import rerun.blueprint as rrb

    eye = None
    if look_at is not None:
        # From the front, right and a little above the shoulder (OpenSim: x anterior, y up, z right).
        eye = rrb.EyeControls3D(position=look_at + np.array([0.42, 0.08, 0.5]), look_target=look_at + np.array([0.0, -0.12, 0.0]),
                                eye_up=(0.0, 1.0, 0.0))
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Spatial3DView(name="shoulder", origin="/shoulder", eye_controls=eye),
            rrb.Vertical(
                rrb.TimeSeriesView(name="glenohumeral angles (deg)", origin="/plots/gh_angles"),
                rrb.TimeSeriesView(name="activation", origin="/plots/activation"),
                rrb.TimeSeriesView(name="tendon strain (%)", origin="/plots/strain"),
                rrb.TimeSeriesView(name="GH force angle vs cone limit (deg)", origin="/plots/gh_cone"),
                rrb.TimeSeriesView(name="solver", origin="/plots/solver"),
            ),
            rrb.Vertical(
                rrb.Spatial2DView(name=f"strain map: {element}", origin=f"/maps/{element}"),
                rrb.Spatial2DView(name="strain map: max of the 8", origin="/maps/max"),
                rrb.Spatial2DView(name="strain scale", origin="/maps/legend"),
                rrb.TextLogView(name="events", origin="/events"),
                row_shares=[4, 4, 1.8, 3],
            ),
            column_shares=[4, 3, 2.2],
        ),
        rrb.TimePanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        rrb.BlueprintPanel(state="collapsed"),
        auto_views=False,
    )


def default_rrd_path(recording: Path) -> Path:
    return Path(recording).with_suffix(".rrd")


WINDOW_S = 30.0  # recording time (s) logged at a time: the view holds one window's channels, not the session's


def write_rrd(recording: Recording, out: Path | None = None, element: str | None = None) -> ViewSummary:
    """Write the Rerun recording of a processed recording (atomically: temp file, then rename).

    The session is read and logged window by window (:data:`WINDOW_S` of recording time), so
    memory is bounded by a window, not the session; the file holds what logging the whole
    session as one batch gives. What needs the whole session (the colour scale's top, the
    default ``element``: the one with the highest peak strain) comes from a first pass over the
    windows of only those channels. With more than one window, worker processes sample the 3-D
    scene of the next window while this one logs (:class:`_SceneSampler`).
    """
    import rerun as rr

    out = Path(out) if out else default_rrd_path(recording.path)
    if "/kinematics/q" not in recording:
        raise PipelineError(f"{recording.path}: no /kinematics/q channel to view (run `pipeline run` first)")
    if element is not None:
        _check_element(element)
    meta = recording.recording_metadata
    topics = [t for t in BATCH_TOPICS if t in recording]
    windows = _windows(recording, WINDOW_S)
    scene = _Scene(data.path(meta["model_file"]), meta.get("model_sha256"))
    sampler = _SceneSampler(scene, min(MAX_SCENE_WORKERS, processes.cores() - 1) if len(windows) > 1 else 0)
    try:
        # The first window's scene is under way while the first pass reads the session.
        ahead = [_read_window(recording, ["/kinematics/q"], *windows[0])["/kinematics/q"]]
        ahead_jobs = [sampler.submit(ahead[0].names, ahead[0].values)]
        peak_map, peak_element = _session_peaks(recording, windows, element is None)
        if element is None:
            element = peak_element
        q0 = ahead[0]
        look_at = scene.look_at(q0.names, q0.values[0]) if len(q0) else None
        out.parent.mkdir(parents=True, exist_ok=True)
        stream = rr.RecordingStream(APPLICATION_ID, recording_id=f"{meta.get('trial', out.stem)}-{recording.metadata_digest()[:12]}")
        stream.set_log_time_enabled(False)  # two timelines only: the recording's time and the frame
        fd, tmp = tempfile.mkstemp(prefix=f".{out.stem}.", suffix=".rrd.partial", dir=out.parent)
        os.close(fd)
        try:
            stream.save(tmp, default_blueprint=blueprint(element, look_at))
            log_static(stream, meta, recording.path.stem, scene)
            state, wrench = BatchState(), None
            if "/forces/elbow_wrench" in recording:
                wrench = _Neighbours(recording, "/forces/elbow_wrench", windows)
            frame, events = 0, 0
            for k, (start, end) in enumerate(windows):
                if k + 1 < len(windows):  # the next window's scene, sampled while this one is logged
                    q_next = _read_window(recording, ["/kinematics/q"], *windows[k + 1])["/kinematics/q"]
                    ahead.append(q_next)
                    ahead_jobs.append(sampler.submit(q_next.names, q_next.values))
                q, jobs = ahead.pop(0), ahead_jobs.pop(0)
                ch = _read_window(recording, [t for t in topics if t not in ("/kinematics/q", "/forces/elbow_wrench")], start, end)
                if wrench is not None:
                    ch["/forces/elbow_wrench"] = wrench.window(k)
                # Every frame gets the 3-D scene; the colour scale tops at the session's peak map value.
                events += log_batch(stream, {"/kinematics/q": q, **ch}, frame, element=element, vmax=peak_map,
                                    scene=scene, scene_every=1, state=state, final=k == len(windows) - 1,
                                    geometry=sampler.result(jobs))
                frame += len(q)
            stream.flush()
            stream.disconnect()
            os.chmod(tmp, 0o644)
            os.replace(tmp, out)
        except BaseException:
            try:
                stream.disconnect()
            finally:
                Path(tmp).unlink(missing_ok=True)
            raise
    finally:
        sampler.close()
    maps = recording.info("/maps/strain").count if "/maps/strain" in recording else 0
    return ViewSummary(out, frame, maps, events, element)


def _windows(recording: Recording, window_s: float) -> list[tuple[int | None, int | None]]:
    """The [start, end) bounds (ns; None: open) of the windows of a view: ``window_s`` of the
    kinematics' clock each from its first frame, the first window open at the start and the last
    at the end, so that every message of every channel falls in exactly one."""
    info = recording.info("/kinematics/q")
    if not info.count:
        return [(None, None)]
    return [(None if w.first else w.start_ns, w.end_ns) for w in Window.split(info.start_ns, info.end_ns, window_s)]


def _read_window(recording: Recording, topics, start: int | None, end: int | None) -> dict[str, Channel]:
    return {t: recording.read(t, start, end) for t in topics}


def _session_peaks(recording: Recording, windows, want_element: bool) -> tuple[float | None, str]:
    """The first pass of :func:`write_rrd`, over the windows of the maps and the strains only:
    (the colour scale's top, :func:`_auto_vmax` of the session's maps; the element with the
    highest peak tendon strain, "max" when there is none)."""
    top = None  # the peak of the "max" map so far (%)
    peaks = None  # each element's peak strain so far (%)
    for start, end in windows:
        if "/maps/strain" in recording:
            maps = recording.read("/maps/strain", start, end)
            if len(maps):
                value = float(maps.values[:, -1].max())
                if math.isnan(value):
                    raise PipelineError(f"{recording.path}: channel /maps/strain: NaN in the max map")
                top = value if top is None else max(top, value)
        if want_element and "/strain/tendon_strain" in recording:
            strain = recording.read("/strain/tendon_strain", start, end)
            if len(strain):
                v = strain.values
                window_peaks = np.where(np.isfinite(v), v, -np.inf).max(axis=0)
                peaks = window_peaks if peaks is None else np.maximum(peaks, window_peaks)
    vmax = None if top is None else max(1.0, math.ceil(top))
    element = RC_ELEMENTS[int(np.argmax(peaks))] if peaks is not None and np.isfinite(peaks).any() else "max"
    return vmax, element


class _Neighbours:
    """A channel read window by window, each window's messages with the channel's last message
    before the window and its first after it: what ``np.interp`` over the whole channel uses at
    the window's edges (the elbow wrench, interpolated at the scene frames)."""

    def __init__(self, recording: Recording, topic: str, windows):
        self.recording, self.topic, self.windows = recording, topic, windows
        self.before: Channel | None = None  # the last message of the windows read so far
        self.ahead: dict[int, Channel] = {}  # a window read ahead, for its first message

    def _read(self, k: int) -> Channel:
        if k in self.ahead:
            return self.ahead.pop(k)
        return self.recording.read(self.topic, *self.windows[k])

    def window(self, k: int) -> Channel:
        """Window k's messages, with the neighbours (windows in increasing order)."""
        own = self._read(k)
        after = None
        for j in range(k + 1, len(self.windows)):  # the next window with a message (usually the next)
            c = self._read(j)
            if len(c):
                self.ahead[j] = c
                after = _rows_of(c, slice(0, 1))
                break
        parts = [c for c in (self.before, own, after) if c is not None and len(c)]
        if len(own):
            self.before = _rows_of(own, slice(len(own) - 1, None))
        if len(parts) <= 1:
            return parts[0] if parts else own
        return Channel(own.topic, own.schema, own.names, own.units, np.concatenate([c.log_time_ns for c in parts]),
                       np.concatenate([c.values for c in parts]), own.attrs)


def _rows_of(c: Channel, rows) -> Channel:
    return Channel(c.topic, c.schema, c.names, c.units, c.log_time_ns[rows], c.values[rows], c.attrs)


# The channels a batch may hold (any may be missing); the frame-aligned ones (all but the maps,
# the crossings and the elbow wrench) hold one row per kinematics frame, from the batch's first.
BATCH_TOPICS = ("/kinematics/q", "/rmr/activation", "/rmr/gh_force", "/rmr/solver", "/strain/tendon_strain",
                "/strain/path_repair", "/maps/strain", "/maps/pose", "/maps/threshold_crossings",
                "/forces/elbow_wrench")
FRAME_TOPICS = tuple(t for t in BATCH_TOPICS if t not in ("/maps/strain", "/maps/threshold_crossings", "/forces/elbow_wrench"))


def _check_element(element: str) -> None:
    if element not in RC_ELEMENTS + ("max",):
        raise PipelineError(f"option --element: unknown element {element!r} (one of {', '.join(RC_ELEMENTS)}, max)")


def _auto_vmax(maps) -> float | None:
    """The offline colour scale's top: the peak of the max map, rounded up to a whole percent."""
    if maps is None or not len(maps):
        return None
    return max(1.0, math.ceil(float(maps.values[:, -1].max())))


def _times(rr, t_s: np.ndarray, frames: np.ndarray, rounded: bool = False):
    """The time columns of rows at times ``t_s`` (s) and ``frames``. Rerun truncates an array of
    seconds to whole ns, but rounds the seconds of ``set_time``: ``rounded`` gives what
    ``set_time`` gave the rows that were once logged one by one (the muscles, the cone, the map
    images), so that their times stay what they were."""
    if rounded:
        t_s = np.round(np.asarray(t_s, dtype=np.float64) * 1e9).astype(np.int64).astype("timedelta64[ns]")
    return [rr.TimeColumn("time", duration=t_s), rr.TimeColumn("frame", sequence=frames)]


@dataclass
class _Geometry:
    """The 3-D scene's geometry at k frames (m: metres, in ground)."""

    translations: np.ndarray  # (bodies, k, 3)
    rotations: np.ndarray  # (bodies, k, 3, 3)
    points: np.ndarray  # (points, 3) float32: the muscle paths, frame after frame, muscle after muscle
    lengths: np.ndarray  # (k, muscles): points of each path
    head: np.ndarray  # (k, 3) humeral head centre
    axis: np.ndarray  # (k, 3) head centre -> glenoid centre
    elbow: np.ndarray  # (k, 3)
    gh_centre: np.ndarray  # (k, 3)
    humerus_z: np.ndarray  # (k, 3)

    @staticmethod
    def concat(parts: list["_Geometry"]) -> "_Geometry":
        """The geometry of consecutive runs of frames, as one."""
        if len(parts) == 1:
            return parts[0]
        return _Geometry(np.concatenate([g.translations for g in parts], axis=1),
                         np.concatenate([g.rotations for g in parts], axis=1),
                         *(np.concatenate([getattr(g, f) for g in parts])
                           for f in ("points", "lengths", "head", "axis", "elbow", "gh_centre", "humerus_z")))


class _Scene:
    """The model side of the 3-D scene: the bodies that have meshes, the muscles, and the
    geometry at given poses (an OpenSim model of its own; ~1 ms a pose)."""

    def __init__(self, model_file: Path, sha: str | None = None):
        self.model_file, self.sha = Path(model_file), sha
        self.poses = _Poses(self.model_file, sha)
        with_mesh = {b for b, _, _ in self.poses.meshes}
        self.bodies = [b for b in self.poses.bodies if b.getName() in with_mesh]
        self.muscle_names = [m.getName() for m in self.poses.muscles]

    def look_at(self, names=None, q=None) -> np.ndarray:
        """The GH joint centre at pose q (no pose: the model's default pose)."""
        if names is None:
            self.poses.model.realizePosition(self.poses.state)
        else:
            self.poses.set(names, q)
        return self.poses.frame_origin(self.poses.gh_frame)

    def sample(self, names, rows: np.ndarray) -> _Geometry:
        """The geometry at the poses ``rows`` (k, coordinates; rad and m, in the order ``names``)."""
        p, k = self.poses, len(rows)
        translations = np.empty((len(self.bodies), k, 3))
        rotations = np.empty((len(self.bodies), k, 3, 3))
        head, axis, elbow, gh_centre, hz = (np.empty((k, 3)) for _ in range(5))
        points: list = []
        lengths = np.zeros((k, len(p.muscles)), dtype=np.int64)
        for i, q in enumerate(rows):
            p.set(names, q)
            for b, body in enumerate(self.bodies):
                translations[b, i], rotations[b, i] = p.body_pose(body)
            lengths[i] = p.path_points(points)
            head[i], axis[i] = p.point(p.head), p.point(p.glenoid) - p.point(p.head)
            elbow[i], gh_centre[i], hz[i] = p.frame_origin(p.elbow_frame), p.frame_origin(p.gh_frame), p.humerus_z()
        return _Geometry(translations, rotations, np.array(points, dtype=np.float32).reshape(-1, 3), lengths,
                         head, axis, elbow, gh_centre, hz)


# --- the scene sampled ahead in worker processes ----------------------------------------------

MAX_SCENE_WORKERS = 3  # processes that sample the 3-D scene beside this one: one per further core, at most this
SCENE_BLOCK = 250  # frames per job: small, so that the workers and this process share even a short window


def _worker_main() -> None:
    """A scene worker (run by ``python -c``, so the caller's ``__main__`` is not imported again,
    as multiprocessing's spawn would): reads a pickled ``(model_file, sha)`` on stdin, writes
    ``"ready"`` once its model is loaded, then for each pickled ``(names, rows)`` job until stdin
    closes writes the pickled :class:`_Geometry` (or the exception) to what was stdout. Anything
    else written to fd 1 (OpenSim's log) goes to stderr."""
    import pickle
    import signal
    import sys

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the caller's to handle: it closes stdin
    results = os.fdopen(os.dup(1), "wb")
    os.dup2(2, 1)
    sys.stdout = sys.stderr
    jobs = sys.stdin.buffer

    def reply(obj) -> None:
        pickle.dump(obj, results, protocol=pickle.HIGHEST_PROTOCOL)
        results.flush()

    try:
        model_file, sha = pickle.load(jobs)
        scene = _Scene(Path(model_file), sha)
        reply("ready")
        while True:
            names, rows = pickle.load(jobs)
            try:
                result = scene.sample(names, rows)
            except Exception as exc:  # the caller samples the block itself, and meets the error there
                result = exc
            reply(result)
    except (EOFError, BrokenPipeError):  # the caller is done, or gone
        return


class _Job:
    """A block of poses to sample: taken by a worker or by the caller, done when ``future`` is."""

    def __init__(self, names: tuple[str, ...], rows: np.ndarray):
        from concurrent.futures import Future

        self.names, self.rows = names, rows
        self.taken = False
        self.future: Future = Future()


class _Worker:
    """A scene worker process, given one job at a time (so that it never blocks on writing a
    result while a job is written to it), and the thread that reads its results."""

    def __init__(self, sampler: "_SceneSampler"):
        import pickle
        import subprocess
        import sys

        self.sampler = sampler
        self.idle = False  # ready for a job: set once its model is loaded, and after each result
        self.job: _Job | None = None
        root = str(Path(__file__).resolve().parents[2])  # the folder that holds the pipeline package
        with processes.single_threaded_blas():  # as every helper: its BLAS must not spin threads
            env = dict(os.environ, PYTHONPATH=os.pathsep.join([root, *filter(None, [os.environ.get("PYTHONPATH")])]))
            self.proc = subprocess.Popen([sys.executable, "-c", "from pipeline.views.rerun_view import _worker_main; _worker_main()"],
                                         stdin=subprocess.PIPE, stdout=subprocess.PIPE, env=env)
        try:
            pickle.dump((str(sampler.scene.model_file), sampler.scene.sha), self.proc.stdin)
            self.proc.stdin.flush()
        except OSError:  # it exited at once: its reader sees the end, it never gets a job
            pass
        self.reader = threading.Thread(target=self._read, name="scene-worker", daemon=True)
        self.reader.start()

    def send(self, job: _Job) -> None:
        import pickle

        try:
            pickle.dump((job.names, job.rows), self.proc.stdin, protocol=pickle.HIGHEST_PROTOCOL)
            self.proc.stdin.flush()
        except (OSError, ValueError) as exc:  # the worker is gone: its reader fails the job too
            if not job.future.done():
                job.future.set_exception(exc)

    def _read(self) -> None:
        import pickle

        while True:
            try:
                result = pickle.load(self.proc.stdout)
            except Exception as exc:  # EOF: the worker exited or was killed; the caller samples its job
                with self.sampler.lock:
                    self.idle, job, self.job = False, self.job, None
                if job is not None and not job.future.done():
                    job.future.set_exception(exc)
                return
            with self.sampler.lock:
                self.idle, job, self.job = True, self.job, None
            if job is not None:
                (job.future.set_exception if isinstance(result, BaseException) else job.future.set_result)(result)
            self.sampler.feed(self)

    def close(self) -> None:
        try:
            self.proc.stdin.close()  # no more jobs: the worker exits
        except OSError:
            pass
        try:
            self.proc.wait(timeout=10)
        except Exception:
            self.proc.kill()
            self.proc.wait()
        self.reader.join(timeout=10)


class _SceneSampler:
    """The 3-D scene's geometry at the poses of coming batches, sampled ahead: :meth:`submit`
    queues the poses of a batch in blocks of :data:`SCENE_BLOCK` frames, :meth:`result` returns
    its geometry.

    ``workers`` processes (each with its own OpenSim model: the model's calls hold the GIL, so
    threads would not run side by side) take the queued blocks one at a time while the caller
    logs the batch before; :meth:`result` samples here the blocks no worker has taken (while the
    workers start, or with none), or that a worker failed on (died, or raised: the error then
    comes from here). The model is deterministic: the geometry is what :meth:`_Scene.sample`
    gives here.
    """

    def __init__(self, scene: _Scene, workers: int):
        self.scene = scene
        self.lock = threading.Lock()
        self.queue: deque[_Job] = deque()  # jobs no one has taken
        self.workers: list[_Worker] = []
        for _ in range(workers):
            try:
                self.workers.append(_Worker(self))
            except OSError:  # no process to be had: the blocks are sampled here
                break

    def submit(self, names, rows: np.ndarray) -> list[_Job]:
        """Queue the poses ``rows`` (k, coordinates) for sampling; the jobs for :meth:`result`."""
        names, rows = tuple(names), np.asarray(rows)
        jobs = [_Job(names, rows[a:a + SCENE_BLOCK]) for a in range(0, len(rows), SCENE_BLOCK)]
        with self.lock:
            self.queue.extend(jobs)
        for w in self.workers:
            self.feed(w)
        return jobs

    def feed(self, worker: _Worker) -> None:
        """Give an idle worker the next queued job."""
        with self.lock:
            if not worker.idle or not self.queue:
                return
            job = self.queue.popleft()
            job.taken, worker.idle, worker.job = True, False, job
        worker.send(job)

    def result(self, jobs: list[_Job]) -> _Geometry | None:
        """The geometry of the jobs of a batch (None: no frames). The jobs no worker has taken are
        sampled here from the last back (the workers take them from the first on), then the
        workers' results are collected."""
        geos: dict[int, _Geometry] = {}
        for k in range(len(jobs) - 1, -1, -1):
            job = jobs[k]
            with self.lock:
                mine = not job.taken
                if mine:
                    self.queue.remove(job)
                    job.taken = True
            if mine:
                geos[k] = self.scene.sample(job.names, job.rows)
        for k, job in enumerate(jobs):
            if k not in geos:
                try:
                    geos[k] = job.future.result()
                except Exception:  # the worker died or failed: the model is here too
                    geos[k] = self.scene.sample(job.names, job.rows)
        return _Geometry.concat([geos[k] for k in range(len(jobs))]) if jobs else None

    def close(self) -> None:
        with self.lock:
            self.queue.clear()
        for w in self.workers:
            w.close()
        self.workers = []


def log_static(stream, meta: Mapping[str, str], name: str, scene: _Scene | None) -> None:
    """The one-time part of a view: view coordinates, the recording's description and the bone
    meshes (static; their poses come per frame from :func:`log_batch`)."""
    import rerun as rr

    stream.log("/", rr.ViewCoordinates.RIGHT_HAND_Y_UP, static=True)  # OpenSim: y up, x forward
    stream.log("/recording", rr.TextDocument(
        f"{meta.get('dataset', '')} {meta.get('trial', name)} ({meta.get('task', '')}), "
        f"model {meta.get('model_file', '')}"), static=True)
    if scene is None:
        return
    geometry = scene.model_file.parent / "Geometry"
    for body, mesh_file, scale in scene.poses.meshes:
        vertices, triangles = _mesh_arrays(geometry / mesh_file, scale)
        entity = f"/shoulder/bones/{body}/{Path(mesh_file).stem}"
        stream.log(entity, rr.Mesh3D(vertex_positions=vertices, triangle_indices=triangles,
                                     albedo_factor=BONE_COLOR + (255,)), static=True)


@dataclass
class BatchState:
    """What :func:`log_batch` keeps between the batches of one stream: the static entities
    already logged (map legend, threshold line styles), the thresholds and the map grid last
    seen (a batch without ``/maps/strain`` places the pose marker on that grid)."""

    static_logged: set[str] = field(default_factory=set)
    thresholds: list = field(default_factory=list)
    grid: tuple[np.ndarray, np.ndarray] | None = None  # (plane_elv_deg, shoulder_elv_deg)
    legend: tuple | None = None  # (vmax, grid) of the legend logged
    runs: dict = field(default_factory=dict)  # interval events still open at the last batch's end: key -> _Run


@dataclass
class _Run:
    """An interval of frames (off the grid, a wrap repair in use): first and last frame and time,
    peak value."""

    start: int
    t_start: float
    end: int
    t_end: float
    peak: float = 0.0


def _runs(state: BatchState, key, mask: np.ndarray, values: np.ndarray | None, frame_offset: int,
          times: np.ndarray, final: bool) -> list[_Run]:
    """The finished runs of True in a batch's mask: a run that reaches the batch's end stays open
    (in ``state``) unless ``final``, and continues a run left open by the previous batch."""
    done = []
    left = state.runs.pop(key, None)
    if left is not None and (left.end + 1 != frame_offset or not (len(mask) and mask[0])):
        done.append(left)  # ended with the previous batch
        left = None
    for a, b in _intervals(mask):
        peak = float(values[a:b + 1].max()) if values is not None else 0.0
        run = _Run(frame_offset + a, float(times[a]), frame_offset + b, float(times[b]), peak)
        if a == 0 and left is not None:
            run.start, run.t_start, run.peak = left.start, left.t_start, max(left.peak, peak)
        if b == len(mask) - 1 and not final:
            state.runs[key] = run
        else:
            done.append(run)
    return done


def _run_text(key, run: _Run) -> str:
    kind, name = key
    if kind == "outside":
        return f"{run.t_start:.2f}-{run.t_end:.2f} s: pose outside the strain-map grid (shown at the grid's edge)"
    return (f"{run.t_start:.2f}-{run.t_end:.2f} s: wrap repair in use for {name} "
            f"(up to {run.peak:.1f} mm from OpenSim's path)")


def _log_legend(stream, state: BatchState, vmax: float, pe: np.ndarray, se: np.ndarray) -> None:
    """The map legend (static), unless the one logged already shows this scale and grid."""
    import rerun as rr

    key = (float(vmax), tuple(pe.tolist()), tuple(se.tolist()))
    if state.legend != key:
        stream.log("/maps/legend", rr.EncodedImage(contents=_legend_png(vmax, pe, se), media_type="image/png"), static=True)
        state.legend = key


def scene_frames(frame_offset: int, n: int, scene_every: int) -> np.ndarray:
    """The batch-local indexes of the frames of a batch of ``n`` frames, the first of them frame
    ``frame_offset``, that get the 3-D scene: those whose index is a multiple of ``scene_every``."""
    local = np.arange(n)
    return local[(frame_offset + local) % max(1, int(scene_every)) == 0]


def log_batch(stream, channels: Mapping[str, Channel], frame_offset: int = 0, *, element: str = "max",
              vmax: float | None = None, scene: _Scene | None = None, scene_every: int = 1,
              state: BatchState | None = None, final: bool = True, geometry: _Geometry | None = None) -> int:
    """Log a batch of consecutive frames: ``channels`` (any of :data:`BATCH_TOPICS`) hold only
    the batch's frames, the first of them being frame ``frame_offset`` of the recording.

    Every frame gets its numbers (time series, sent as columns) and its map pose marker; the
    3-D scene (bone transforms, muscle strips, GH force arrow and cone, elbow force) is drawn
    at the frames whose index is a multiple of ``scene_every`` (1: every frame), and only with
    ``scene`` and ``/kinematics/q``; ``geometry``: the scene's geometry at those frames
    (:func:`scene_frames`), sampled beforehand (None: sampled here). Map images are drawn at
    the frames that have one, on a colour scale from 0 to ``vmax`` (None: this batch's peak).

    Events are logged with the batch that has them; an interval (pose off the grid, a wrap
    repair in use) that reaches the batch's end is held open in ``state`` and logged, at its
    first frame and with its whole extent, by the batch in which it ends (or, ``final``, by
    this one: offline, the last window's batch; live, ``final=False`` and a last empty final
    batch at the end). Returns the number of events logged.
    """
    import rerun as rr

    state = state if state is not None else BatchState()
    q = channels.get("/kinematics/q")
    act = channels.get("/rmr/activation")
    gh = channels.get("/rmr/gh_force")
    solver = channels.get("/rmr/solver")
    strain = channels.get("/strain/tendon_strain")
    repair = channels.get("/strain/path_repair")
    maps = channels.get("/maps/strain")
    pose = channels.get("/maps/pose")
    crossings = channels.get("/maps/threshold_crossings")
    wrench = channels.get("/forces/elbow_wrench")
    # The frames' clock: the kinematics, else any other frame-aligned channel.
    ref = next((c for c in (q, act, strain, pose, solver, gh, repair) if c is not None and len(c)), None)
    t_index = {int(v): frame_offset + i for i, v in enumerate(ref.log_time_ns)} if ref is not None else {}
    events: list[tuple[int, float, str, str]] = []  # (frame, time, level, text)

    indexes: dict[str, list] = {}

    def index(c) -> list:
        """The time columns of a frame-aligned channel (built once per channel and batch)."""
        if c.topic not in indexes:
            indexes[c.topic] = _times(rr, c.time, frame_offset + np.arange(len(c)))
        return indexes[c.topic]

    def at(t_ns: int, own_s: float) -> tuple[int, float]:
        """(frame, time) of a message timed t_ns: its frame (else, as offline, the batch's first)."""
        i = t_index.get(int(t_ns), frame_offset)
        return i, (float(ref.time[i - frame_offset]) if ref is not None else own_s)

    # The 3-D scene at the scene frames. Bone transforms go first: a viewer streams the file in
    # order, and until a body's transforms arrive its mesh is not drawn (written after the muscle
    # paths, they left the 3-D view empty for the first ~20 s in the web viewer).
    n = len(q) if q is not None else 0
    sel = scene_frames(frame_offset, n, scene_every) if scene is not None else np.arange(0)
    geo = (geometry if geometry is not None else scene.sample(q.names, q.values[sel])) if len(sel) else None
    if geo is not None:
        scene_index = _times(rr, q.time[sel], frame_offset + sel)
        for b, body in enumerate(scene.bodies):
            stream.send_columns(f"/shoulder/bones/{body.getName()}", indexes=scene_index,
                                columns=rr.Transform3D.columns(translation=geo.translations[b], mat3x3=geo.rotations[b]))
        # One row a scene frame: every muscle's strip, its colour by activation, its name. Sent as
        # columns: logging the frames one by one cost more than sampling them.
        n_muscles = len(scene.muscle_names)
        colors = np.full((len(sel), n_muscles, 3), 150, np.uint8)
        if act is not None:
            with_act = sel < len(act)
            a_cols = [act.names.index(m) for m in scene.muscle_names]
            colors[with_act] = activation_colors(act.values[sel[with_act]][:, a_cols])
        stream.send_columns("/shoulder/muscles", indexes=_times(rr, q.time[sel], frame_offset + sel, rounded=True), columns=[
            *rr.LineStrips3D.columns(strips=_strips_array(geo.points, geo.lengths.ravel()), colors=colors.reshape(-1, 3),
                                     labels=scene.muscle_names * len(sel)).partition(np.full(len(sel), n_muscles)),
            *rr.LineStrips3D.columns(radii=np.full(len(sel), 0.0012, np.float32))])

    if gh is not None and len(gh):
        force, angle, limit = gh.values[:, :3], gh.values[:, 3], gh.values[:, 4]
        if geo is not None:
            keep = sel < len(gh)
            g = sel[keep]
            if len(g):
                inside = angle[g] <= limit[g] + 1e-9
                color = np.where(inside[:, None], [[40, 180, 70]], [[220, 40, 40]]).astype(np.uint8)
                gh_index = _times(rr, gh.time[g], frame_offset + g)
                stream.send_columns("/shoulder/gh_force", indexes=gh_index,
                                    columns=rr.Arrows3D.columns(origins=geo.head[keep],
                                                                vectors=np.nan_to_num(force[g]) * FORCE_MM_PER_N / 1000,
                                                                colors=color, radii=np.full(len(g), 0.0015)))
                lim = np.where(np.isfinite(limit[g]), limit[g], 0.0)
                cones = _cones(geo.head[keep], geo.axis[keep], np.array([math.radians(x) for x in lim]))
                strips = _strips_array(cones.reshape(-1, 3), np.tile(CONE_STRIPS, len(g)))
                stream.send_columns("/shoulder/glenoid_cone", indexes=_times(rr, gh.time[g], frame_offset + g, rounded=True), columns=[
                    *rr.LineStrips3D.columns(strips=strips).partition(np.full(len(g), len(CONE_STRIPS))),
                    *rr.LineStrips3D.columns(colors=np.tile([[90, 140, 230]], (len(g), 1)).astype(np.uint8),
                                             radii=np.full(len(g), 0.0005, np.float32))])
        for name, values in (("angle", angle), ("limit", limit)):
            stream.send_columns(f"/plots/gh_cone/{name}", indexes=index(gh),
                                columns=rr.Scalars.columns(scalars=values))
    if wrench is not None and len(wrench) and geo is not None:
        ts = q.time[sel]
        fy, fz = (np.interp(ts, wrench.time, wrench.values[:, wrench.names.index(c)]) for c in ("force_y", "force_z"))
        x = geo.gh_centre - geo.elbow
        x /= np.linalg.norm(x, axis=1, keepdims=True)
        z = geo.humerus_z - np.sum(geo.humerus_z * x, axis=1, keepdims=True) * x
        z /= np.linalg.norm(z, axis=1, keepdims=True)
        y = np.cross(z, x)
        f = fy[:, None] * y + fz[:, None] * z
        stream.send_columns("/shoulder/elbow_force", indexes=_times(rr, ts, frame_offset + sel),
                            columns=rr.Arrows3D.columns(origins=geo.elbow, vectors=f * ELBOW_MM_PER_N / 1000,
                                                        colors=np.tile([[240, 160, 20]], (len(sel), 1)).astype(np.uint8)))

    # Time series, every frame.
    if n:
        for c in GH_COORDINATES:
            stream.send_columns(f"/plots/gh_angles/{c}", indexes=index(q),
                                columns=rr.Scalars.columns(scalars=np.degrees(q.column(c))))
    if act is not None and len(act):
        for m in RC_ELEMENTS + tuple(x for x in LARGER_MUSCLES if x in act.names):
            stream.send_columns(f"/plots/activation/{m}", indexes=index(act),
                                columns=rr.Scalars.columns(scalars=act.column(m)))
    if pose is not None:
        state.thresholds = json.loads(pose.attrs.get("threshold_pct", "[]"))
    if strain is not None and len(strain):
        for e in RC_ELEMENTS:
            stream.send_columns(f"/plots/strain/{e}", indexes=index(strain),
                                columns=rr.Scalars.columns(scalars=strain.column(e)))
        distinct = sorted(set(state.thresholds))
        for value in distinct:
            name = "threshold" if len(distinct) == 1 else f"threshold_{value:g}"
            entity = f"/plots/strain/{name}"
            if entity not in state.static_logged:
                stream.log(entity, rr.SeriesLines(colors=(200, 60, 60), names=f"threshold {value:g} %", widths=1.0), static=True)
                state.static_logged.add(entity)
            stream.send_columns(entity, indexes=index(strain),
                                columns=rr.Scalars.columns(scalars=np.full(len(strain), value)))
    if solver is not None and len(solver):
        for name in ("status", "iterations", "solve_time"):
            stream.send_columns(f"/plots/solver/{name}", indexes=index(solver),
                                columns=rr.Scalars.columns(scalars=solver.column(name)))
        status = solver.column("status")
        for i in np.nonzero(status != 0)[0]:
            events.append((frame_offset + int(i), float(ref.time[i]), "WARN",
                           f"frame {frame_offset + int(i)}: the RMR problem is not solved (status {int(status[i])})"))

    # Maps: RGB on a fixed scale at the frames that have one, the pose marker every frame, a legend.
    if maps is not None:
        state.grid = (np.array(json.loads(maps.attrs["plane_elv_deg"])), np.array(json.loads(maps.attrs["shoulder_elv_deg"])))
    shown = {"max": None, element: None}
    if maps is not None and len(maps):
        pe, se = state.grid
        top = vmax if vmax is not None else _auto_vmax(maps)
        _log_legend(stream, state, top, pe, se)
        shown = {"max": len(maps.names) - 1, element: maps.names.index(element)}
        frames, times = np.array([at(t, s)[0] for t, s in zip(maps.log_time_ns, maps.time)]), maps.time
        for a in range(0, len(maps), MAP_BLOCK):  # images of a block of maps at a time: bounded memory
            b = min(a + MAP_BLOCK, len(maps))
            map_index = _times(rr, times[a:b], frames[a:b], rounded=True)
            for name, j in shown.items():
                grids = maps.values[a:b, j].transpose(0, 2, 1)[:, ::-1]  # rows: shoulder elevation from the top down
                rgb = viridis_rgb(grids, top)  # each node MAP_UPSCALE x MAP_UPSCALE pixels:
                m, h, w = rgb.shape[:3]
                rgb = np.broadcast_to(rgb[:, :, None, :, None], (m, h, MAP_UPSCALE, w, MAP_UPSCALE, 3)).reshape(
                    m, h * MAP_UPSCALE, w * MAP_UPSCALE, 3)
                # The format of one image, as rr.Image gives it, repeated: the rows are what logging each gave.
                fmt = rr.Image(rgb[0]).format.as_arrow_array()
                stream.send_columns(f"/maps/{name}/image", indexes=map_index, columns=rr.Image.columns(
                    buffer=rgb.reshape(b - a, -1), format=fmt.take(np.zeros(b - a, dtype=np.int64))))
    if pose is not None and len(pose) and state.grid is not None:
        pe, se = state.grid
        step_pe, step_se = pe[1] - pe[0], se[1] - se[0]
        px = ((np.clip(pose.column("plane_elv"), pe[0], pe[-1]) - pe[0]) / step_pe + 0.5) * MAP_UPSCALE
        py = ((se[-1] - np.clip(pose.column("shoulder_elv"), se[0], se[-1])) / step_se + 0.5) * MAP_UPSCALE
        xy = np.column_stack([px, py])
        for name in shown:
            stream.send_columns(f"/maps/{name}/pose", indexes=index(pose),
                                columns=rr.Points2D.columns(positions=xy, radii=np.full(len(pose), 2.5 * MAP_UPSCALE / 4),
                                                            colors=np.tile([[255, 40, 40]], (len(pose), 1)).astype(np.uint8)))
        for run in _runs(state, ("outside", None), pose.column("outside_grid") > 0, None, frame_offset, ref.time, final):
            events.append((run.start, run.t_start, "INFO", _run_text(("outside", None), run)))
    if crossings is not None and len(crossings):
        names = json.loads(crossings.attrs.get("elements", "[]")) or list(RC_ELEMENTS)
        for k in range(len(crossings)):
            e, direction, value, threshold = crossings.values[k]
            i, t = at(crossings.log_time_ns[k], float(crossings.time[k]))
            word = "above" if direction > 0 else "back below"
            events.append((i, t, "WARN" if direction > 0 else "INFO",
                           f"{names[int(e)]} strain {value:.2f} % {word} its threshold {threshold:g} %"))
    if repair is not None and len(repair):
        for e, name in enumerate(repair.names):
            size = np.abs(repair.values[:, e])
            for run in _runs(state, ("repair", name), size > 0.5, size, frame_offset, ref.time, final):
                events.append((run.start, run.t_start, "INFO", _run_text(("repair", name), run)))
    if final:  # intervals left open by earlier batches whose channel this batch does not have
        for key, run in sorted(state.runs.items(), key=lambda kv: kv[1].start):
            events.append((run.start, run.t_start, "INFO", _run_text(key, run)))
        state.runs.clear()
    events.sort(key=lambda x: x[0])
    for i, t, level, text in events:
        stream.set_time("time", duration=t)
        stream.set_time("frame", sequence=int(i))
        stream.log("/events", rr.TextLog(text, level=level))
    return len(events)


# --- live view -------------------------------------------------------------------------------

LIVE_VMAX_PCT = 10.0  # live colour scale top (%): the peak is not known in advance; twice the maps' default 5 % threshold


class LiveView:
    """A view that grows while a session runs: the same entities and layout as :func:`write_rrd`,
    logged batch by batch (:meth:`log`) to a Rerun viewer and/or an .rrd file.

    ``mode``: ``"spawn"`` starts the native viewer (``rerun --port P``, analytics off through
    :func:`viewer_env`) and streams to it over gRPC; ``"web"`` starts ``rerun --serve-web``
    with no file (its gRPC proxy receives the stream, its web viewer shows it: :attr:`url`);
    ``"none"``: no viewer. ``save`` also (``"none"``: only) writes the stream to an .rrd.

    The numbers go in at every frame, the 3-D scene at ``scene_hz`` (every ``scene_every``-th
    frame, from the kinematics' ``sample_rate_hz`` or frame spacing; ``scene_hz=None``: every
    frame), the maps at the frames that have one, on a fixed 0..``vmax_pct`` colour scale.

    Thread-safe for one producer: :meth:`log` and :meth:`close` may be called from different
    threads; :meth:`log` is meant for a thread of the caller's own, off its hot loop (it costs
    ~1 ms per 3-D scene frame for the model poses, plus the logging calls; the sending is done
    by Rerun's own threads and does not block).
    """

    MODES = ("spawn", "web", "none")

    def __init__(self, meta: Mapping[str, str], mode: str = "spawn", element: str = "max",
                 vmax_pct: float = LIVE_VMAX_PCT, scene_hz: float | None = 20.0, save: Path | None = None, *,
                 scene_every: int | None = None, recording_id: str | None = None, web_port: int | None = None,
                 grpc_port: int | None = None, quiet: bool = False, startup_timeout_s: float = 30.0):
        import rerun as rr

        if mode not in self.MODES:
            raise PipelineError(f"live view: unknown mode {mode!r} (one of {', '.join(self.MODES)})")
        _check_element(element)
        if not vmax_pct > 0:
            raise PipelineError(f"live view: vmax_pct must be positive, got {vmax_pct!r}")
        self.mode, self.element, self.vmax = mode, element, float(vmax_pct)
        self.scene_hz = scene_hz
        self.scene_every = int(scene_every) if scene_every else (1 if not scene_hz else None)  # None: at the first batch
        self.save = Path(save) if save is not None else None
        self.url: str | None = None
        self.process = None  # the viewer process (spawn, web)
        self.log_seconds: deque[float] = deque(maxlen=100_000)  # wall time of each log() call
        self.log_cpu_seconds: deque[float] = deque(maxlen=100_000)  # and its CPU time on the calling thread
        self._lock = threading.Lock()
        self._closed = False
        self._next_frame = 0
        self._state = BatchState()
        self._state.grid = (Grid().axis("plane_elv"), Grid().axis("shoulder_elv"))  # until the first map gives its own
        self.scene = _Scene(data.path(meta["model_file"]), meta.get("model_sha256"))
        look_at = self.scene.look_at()  # the model's default pose: no frame yet

        sinks = []
        try:
            if mode in ("spawn", "web"):
                grpc_port = grpc_port or _free_port()
                self.process, self.url = _start_viewer(mode, grpc_port, web_port, startup_timeout_s)
                sinks.append(rr.GrpcSink(f"rerun+http://127.0.0.1:{grpc_port}/proxy"))
            if self.save is not None:
                self.save.parent.mkdir(parents=True, exist_ok=True)
                sinks.append(rr.FileSink(str(self.save)))
            # A flush tick near the scene rate: chunks reach the viewer every ~50 ms.
            self.stream = rr.RecordingStream(APPLICATION_ID, recording_id=recording_id,
                                             batcher_config=rr.ChunkBatcherConfig(flush_tick=0.05))
            self.stream.set_log_time_enabled(False)  # two timelines only: the recording's time and the frame
            self.stream.set_sinks(*sinks, default_blueprint=blueprint(element, look_at))  # no sink: data dropped
            log_static(self.stream, meta, meta.get("trial", "live"), self.scene)
            # The legend now (re-drawn if the first map has another grid), and matplotlib's
            # colour map loaded: the first batches cost what the others do.
            _log_legend(self.stream, self._state, self.vmax, *self._state.grid)
            viridis_rgb(np.zeros((1, 1)), self.vmax)
        except BaseException:
            self._stop_process()
            raise
        if self.url and not quiet:
            import sys

            print(f"live web viewer: {self.url}", file=sys.stderr, flush=True)

    def log(self, channels: Mapping[str, Channel], frame_offset: int | None = None) -> int:
        """Log a batch of consecutive frames (see :func:`log_batch`); ``frame_offset`` is the
        index of the batch's first frame (None: right after the last batch). Returns the number
        of events logged; after :meth:`close`, does nothing."""
        t0, c0 = time.perf_counter(), time.thread_time()
        with self._lock:
            if self._closed:
                return 0
            ref = next((channels[t] for t in FRAME_TOPICS if t in channels), None)
            if frame_offset is None:
                frame_offset = self._next_frame
            q = channels.get("/kinematics/q")
            if self.scene_every is None and q is not None:
                self.scene_every = _scene_every(q, self.scene_hz)
            events = log_batch(self.stream, channels, frame_offset, element=self.element, vmax=self.vmax,
                               scene=self.scene, scene_every=self.scene_every or 1, state=self._state, final=False)
            self._next_frame = frame_offset + (len(ref) if ref is not None else 0)
            self.log_seconds.append(time.perf_counter() - t0)
            self.log_cpu_seconds.append(time.thread_time() - c0)
            return events

    def close(self, stop_viewer: bool | None = None) -> None:
        """Flush and close the stream (and the .rrd). The viewer process is stopped when
        ``stop_viewer`` (default: a web server is stopped, a native viewer window stays)."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            log_batch(self.stream, {}, self._next_frame, element=self.element, state=self._state)  # open intervals
            try:
                self.stream.flush(timeout_sec=10.0)
            except Exception:  # a viewer gone away: what was not sent is lost, the file is still closed
                pass
            self.stream.disconnect()
            if stop_viewer if stop_viewer is not None else self.mode == "web":
                self._stop_process()

    def _stop_process(self) -> None:
        if self.process is not None and self.process.poll() is None:
            self.process.terminate()
            try:
                self.process.wait(timeout=10)
            except Exception:
                self.process.kill()

    def __enter__(self) -> "LiveView":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _scene_every(q, scene_hz: float | None) -> int | None:
    """Frames per 3-D scene update at scene_hz, from the rate of the kinematics (None: not yet known)."""
    if not scene_hz:
        return 1
    try:
        rate = float(q.attrs["sample_rate_hz"])
    except (KeyError, ValueError):
        dt = np.diff(q.time)
        if not len(dt) or not np.median(dt) > 0:
            return None
        rate = 1.0 / float(np.median(dt))
    return max(1, int(round(rate / scene_hz)))


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _start_viewer(mode: str, grpc_port: int, web_port: int | None, timeout_s: float):
    """Start a viewer process listening for SDKs on 127.0.0.1:grpc_port; (process, web URL or None)
    once it listens."""
    import subprocess
    from urllib.parse import quote

    from ..strain_tables import cache_dir

    log = cache_dir() / "rerun-config" / f"live-{mode}-viewer.log"  # not a pipe: a full pipe would block the viewer
    log.parent.mkdir(parents=True, exist_ok=True)
    if mode == "web":
        web_port = web_port or _free_port()
        args = ["--serve-web", "--bind", "127.0.0.1", "--web-viewer-port", str(web_port), "--port", str(grpc_port),
                "--hide-welcome-screen"]
    else:
        args = ["--bind", "127.0.0.1", "--port", str(grpc_port), "--expect-data-soon"]
    with open(log, "w") as sink:
        # The native viewer is the user's window: its own session, it outlives this process.
        proc = subprocess.Popen([rerun_executable(), *args], env=viewer_env(), stdin=subprocess.DEVNULL,
                                stdout=subprocess.DEVNULL, stderr=sink, start_new_session=mode == "spawn")
    proc.log_path = log
    what = "the Rerun web viewer" if mode == "web" else "the Rerun viewer"
    try:
        for port in (grpc_port, web_port) if mode == "web" else (grpc_port,):
            _wait_listening(proc, port, timeout_s, what)
        if mode == "spawn":
            # The native viewer listens before it opens its window: one that cannot (no display,
            # no GPU) exits a moment later; let that be an error here rather than a silent stream
            # into nothing.
            for _ in range(15):
                time.sleep(0.1)
                _wait_listening(proc, grpc_port, timeout_s, what)
    except BaseException:
        if proc.poll() is None:
            proc.terminate()
            proc.wait(timeout=10)
        raise
    url = None
    if mode == "web":
        url = f"http://127.0.0.1:{web_port}/?url=" + quote(f"rerun+http://127.0.0.1:{grpc_port}/proxy", safe="")
    return proc, url


def _wait_listening(proc, port: int, timeout_s: float, what: str) -> None:
    import socket

    deadline = time.monotonic() + timeout_s
    while True:
        if proc.poll() is not None:
            last = proc.log_path.read_text(errors="replace").strip().splitlines()[-1:] if proc.log_path.exists() else []
            raise PipelineError(f"{what} stopped (exit {proc.returncode}){': ' + last[0] if last else ''}")
        try:
            socket.create_connection(("127.0.0.1", port), timeout=0.5).close()
            return
        except OSError:
            pass
        if time.monotonic() > deadline:
            raise PipelineError(f"{what} did not listen on port {port} within {timeout_s:g} s (log: {proc.log_path})")
        time.sleep(0.1)


# --- viewer processes ------------------------------------------------------------------------


def rerun_executable() -> str:
    """The viewer binary itself: the ``rerun`` script in the venv is a Python wrapper that runs
    it as a child, which a terminate() of the wrapper leaves running."""
    import importlib.util
    import shutil
    import sys

    spec = importlib.util.find_spec("rerun_cli")
    binary = Path(spec.origin).parent / "rerun" if spec is not None and spec.origin else None
    if binary is not None and binary.is_file() and os.access(binary, os.X_OK):
        return str(binary)
    beside = Path(sys.executable).parent / "rerun"
    found = str(beside) if beside.exists() else shutil.which("rerun")
    if not found:
        raise PipelineError("the Rerun viewer (`rerun`, from rerun-sdk) is not installed; reinstall with `make venv`")
    return found


def viewer_env() -> dict[str, str]:
    """The environment for viewer processes: Rerun's analytics off, through a private config
    folder (the viewer reads ``$XDG_CONFIG_HOME/rerun/analytics.json``), so the user's own
    Rerun configuration is neither read nor changed."""
    from ..strain_tables import cache_dir

    home = cache_dir() / "rerun-config"
    config = home / "rerun" / "analytics.json"
    config.parent.mkdir(parents=True, exist_ok=True)
    config.write_text(json.dumps({"analytics_enabled": False, "analytics_id": "0" * 32, "metadata": {},
                                  "config_file_path": str(config), "data_dir_path": str(home / "rerun" / "analytics")}))
    env = dict(os.environ)
    env["XDG_CONFIG_HOME"] = str(home)
    env["XDG_DATA_HOME"] = str(home)
    return env


def spawn_native(rrd: Path):
    import subprocess

    return subprocess.Popen([rerun_executable(), str(rrd)], env=viewer_env(), stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL, start_new_session=True)


def serve_web(rrd: Path, web_port: int = 9090, grpc_port: int = 9876):
    """Serve the web viewer and the recording on 127.0.0.1; returns (process, viewer URL)."""
    import subprocess
    from urllib.parse import quote

    from ..strain_tables import cache_dir

    log = cache_dir() / "rerun-config" / "web-viewer.log"  # not a pipe: a full pipe would block the viewer
    log.parent.mkdir(parents=True, exist_ok=True)
    with open(log, "w") as sink:
        proc = subprocess.Popen([rerun_executable(), "--serve-web", str(rrd), "--bind", "127.0.0.1",
                                 "--web-viewer-port", str(web_port), "--port", str(grpc_port), "--hide-welcome-screen"],
                                env=viewer_env(), stdout=subprocess.DEVNULL, stderr=sink)
    proc.log_path = log
    url = f"http://127.0.0.1:{web_port}/?url=" + quote(f"rerun+http://127.0.0.1:{grpc_port}/proxy", safe="")
    return proc, url
