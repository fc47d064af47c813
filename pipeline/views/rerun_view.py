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
"""

from __future__ import annotations

import io
import json
import math
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .. import data, model
from ..errors import PipelineError
from ..recording import Recording
from ..strain_tables import GH_COORDINATES, RC_ELEMENTS

APPLICATION_ID = "shoulder-strain"
BONE_COLOR = (227, 218, 201)
FORCE_MM_PER_N = 0.2  # GH force arrow: 1 mm per 5 N
ELBOW_MM_PER_N = 2.0
MAP_UPSCALE = 4  # map pixels per grid node: large enough for the pose marker to sit on a cell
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

    def muscle_paths(self) -> list[np.ndarray]:
        s, osim = self.state, self.osim
        out = []
        for m in self.muscles:
            path = m.getGeometryPath().getCurrentPath(s)
            pts = []
            for i in range(path.getSize()):
                pt = path.get(i)
                wrap = osim.PathWrapPoint.safeDownCast(pt)
                if wrap is not None and i > 0 and osim.PathWrapPoint.safeDownCast(path.get(i - 1)) is not None:
                    # The arc over the wrap surface, stored in the wrap body's frame.
                    frame = wrap.getParentFrame()
                    arc = wrap.getWrapPath(s)
                    for k in range(arc.getSize()):
                        g = frame.findStationLocationInGround(s, arc.get(k))
                        pts.append((g[0], g[1], g[2]))
                g = pt.getLocationInGround(s)
                pts.append((g[0], g[1], g[2]))
            out.append(np.array(pts, dtype=np.float32))
        return out

    def point(self, marker) -> np.ndarray:
        g = marker.getLocationInGround(self.state)
        return np.array([g[0], g[1], g[2]])

    def frame_origin(self, frame) -> np.ndarray:
        p = frame.getPositionInGround(self.state)
        return np.array([p[0], p[1], p[2]])

    def humerus_z(self) -> np.ndarray:
        r = self.humerus.getTransformInGround(self.state).R().asMat33()
        return np.array([r.get(0, 2), r.get(1, 2), r.get(2, 2)])


def _cone_strips(apex: np.ndarray, axis: np.ndarray, half_angle: float, length: float = 0.035, n: int = 24):
    axis = axis / np.linalg.norm(axis)
    helper = np.array([1.0, 0.0, 0.0]) if abs(axis[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    u = np.cross(axis, helper)
    u /= np.linalg.norm(u)
    v = np.cross(axis, u)
    r = length * math.tan(half_angle)
    phi = np.linspace(0, 2 * math.pi, n + 1)
    rim = apex + length * axis + r * (np.outer(np.cos(phi), u) + np.outer(np.sin(phi), v))
    strips = [rim]
    for k in range(0, n, n // 4):
        strips.append(np.stack([apex, rim[k]]))
    return strips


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


def write_rrd(recording: Recording, out: Path | None = None, element: str | None = None) -> ViewSummary:
    """Write the Rerun recording of a processed recording (atomically: temp file, then rename)."""
    import rerun as rr

    out = Path(out) if out else default_rrd_path(recording.path)
    if "/kinematics/q" not in recording:
        raise PipelineError(f"{recording.path}: no /kinematics/q channel to view (run `pipeline run` first)")
    meta = recording.recording_metadata
    q = recording.read("/kinematics/q")
    ch = {t: recording.read(t) for t in ("/rmr/activation", "/rmr/gh_force", "/rmr/solver", "/strain/tendon_strain",
                                          "/strain/path_repair", "/maps/strain", "/maps/pose",
                                          "/maps/threshold_crossings", "/forces/elbow_wrench") if t in recording}
    strain = ch.get("/strain/tendon_strain")
    if element is None:
        peaks = np.nanmax(np.where(np.isfinite(strain.values), strain.values, -np.inf), axis=0) if strain is not None else None
        element = RC_ELEMENTS[int(np.argmax(peaks))] if peaks is not None and np.isfinite(peaks).any() else "max"
    if element not in RC_ELEMENTS + ("max",):
        raise PipelineError(f"option --element: unknown element {element!r} (one of {', '.join(RC_ELEMENTS)}, max)")
    n = len(q)
    t_s = q.time
    frame_idx = np.arange(n)
    model_file = data.path(meta["model_file"])
    poses = _Poses(model_file, meta.get("model_sha256"))

    poses.set(q.names, q.values[0])
    look_at = poses.frame_origin(poses.gh_frame)
    out.parent.mkdir(parents=True, exist_ok=True)
    stream = rr.RecordingStream(APPLICATION_ID, recording_id=f"{meta.get('trial', out.stem)}-{recording.metadata_digest()[:12]}")
    stream.set_log_time_enabled(False)  # two timelines only: the recording's time and the frame
    fd, tmp = tempfile.mkstemp(prefix=f".{out.stem}.", suffix=".rrd.partial", dir=out.parent)
    os.close(fd)
    try:
        stream.save(tmp, default_blueprint=blueprint(element, look_at))
        events = _log_recording(stream, rr, recording, meta, q, ch, poses, model_file, element, t_s, frame_idx)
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
    maps = len(ch["/maps/strain"]) if "/maps/strain" in ch else 0
    return ViewSummary(out, n, maps, events, element)


def _times(rr, t_s: np.ndarray, frames: np.ndarray):
    return [rr.TimeColumn("time", duration=t_s), rr.TimeColumn("frame", sequence=frames)]


def _log_recording(stream, rr, recording, meta, q, ch, poses, model_file, element, t_s, frame_idx) -> int:
    n = len(q)
    stream.log("/", rr.ViewCoordinates.RIGHT_HAND_Y_UP, static=True)  # OpenSim: y up, x forward
    stream.log("/recording", rr.TextDocument(
        f"{meta.get('dataset', '')} {meta.get('trial', recording.path.stem)} ({meta.get('task', '')}), "
        f"model {meta.get('model_file', '')}"), static=True)

    # Bones: static meshes, per-frame body transforms. Muscles: one strip each per frame.
    geometry = model_file.parent / "Geometry"
    for body, mesh_file, scale in poses.meshes:
        vertices, triangles = _mesh_arrays(geometry / mesh_file, scale)
        entity = f"/shoulder/bones/{body}/{Path(mesh_file).stem}"
        stream.log(entity, rr.Mesh3D(vertex_positions=vertices, triangle_indices=triangles,
                                     albedo_factor=BONE_COLOR + (255,)), static=True)
    body_names = sorted({b for b, _, _ in poses.meshes})
    bodies = [b for b in poses.bodies if b.getName() in body_names]
    translations = np.empty((len(bodies), n, 3))
    rotations = np.empty((len(bodies), n, 3, 3))
    act = ch.get("/rmr/activation")
    muscle_names = [m.getName() for m in poses.muscles]
    a_cols = [act.names.index(m) for m in muscle_names] if act is not None else None
    head, axis, elbow, gh_centre, hz = (np.empty((n, 3)) for _ in range(5))
    paths = []
    for i in range(n):
        poses.set(q.names, q.values[i])
        for b, body in enumerate(bodies):
            translations[b, i], rotations[b, i] = poses.body_pose(body)
        paths.append(poses.muscle_paths())
        head[i], axis[i] = poses.point(poses.head), poses.point(poses.glenoid) - poses.point(poses.head)
        elbow[i], gh_centre[i], hz[i] = poses.frame_origin(poses.elbow_frame), poses.frame_origin(poses.gh_frame), poses.humerus_z()
    # The bones' transforms go first: a viewer streams the file in order, and until a body's
    # transforms arrive its mesh is not drawn (written after the muscle paths, they left the 3-D
    # view empty for the first ~20 s in the web viewer).
    for b, body in enumerate(bodies):
        stream.send_columns(f"/shoulder/bones/{body.getName()}", indexes=_times(rr, q.time, frame_idx),
                            columns=rr.Transform3D.columns(translation=translations[b], mat3x3=rotations[b]))
    for i, strips in enumerate(paths):
        stream.set_time("time", duration=float(q.time[i]))
        stream.set_time("frame", sequence=i)
        colors = activation_colors(act.values[i, a_cols]) if act is not None else np.full((len(strips), 3), 150, np.uint8)
        stream.log("/shoulder/muscles", rr.LineStrips3D(strips, colors=colors, radii=0.0012, labels=muscle_names))

    events: list[tuple[int, str, str]] = []  # (frame, level, text)
    gh = ch.get("/rmr/gh_force")
    if gh is not None:
        force, angle, limit = gh.values[:, :3], gh.values[:, 3], gh.values[:, 4]
        inside = angle <= limit + 1e-9
        color = np.where(inside[:, None], [[40, 180, 70]], [[220, 40, 40]]).astype(np.uint8)
        stream.send_columns("/shoulder/gh_force", indexes=_times(rr, gh.time, frame_idx[:len(gh)]),
                            columns=rr.Arrows3D.columns(origins=head[:len(gh)], vectors=np.nan_to_num(force) * FORCE_MM_PER_N / 1000,
                                                        colors=color, radii=np.full(len(gh), 0.0015)))
        for i in range(len(gh)):
            stream.set_time("time", duration=float(gh.time[i]))
            stream.set_time("frame", sequence=i)
            lim = limit[i] if np.isfinite(limit[i]) else 0.0
            stream.log("/shoulder/glenoid_cone", rr.LineStrips3D(_cone_strips(head[i], axis[i], math.radians(lim)),
                                                                 colors=(90, 140, 230), radii=0.0005))
        for name, values in (("angle", angle), ("limit", limit)):
            stream.send_columns(f"/plots/gh_cone/{name}", indexes=_times(rr, gh.time, frame_idx[:len(gh)]),
                                columns=rr.Scalars.columns(scalars=values))
    wrench = ch.get("/forces/elbow_wrench")
    if wrench is not None:
        fy, fz = (np.interp(q.time, wrench.time, wrench.values[:, wrench.names.index(c)]) for c in ("force_y", "force_z"))
        x = gh_centre - elbow
        x /= np.linalg.norm(x, axis=1, keepdims=True)
        z = hz - np.sum(hz * x, axis=1, keepdims=True) * x
        z /= np.linalg.norm(z, axis=1, keepdims=True)
        y = np.cross(z, x)
        f = fy[:, None] * y + fz[:, None] * z
        stream.send_columns("/shoulder/elbow_force", indexes=_times(rr, q.time, frame_idx),
                            columns=rr.Arrows3D.columns(origins=elbow, vectors=f * ELBOW_MM_PER_N / 1000,
                                                        colors=np.tile([[240, 160, 20]], (n, 1)).astype(np.uint8)))

    # Time series.
    for c in GH_COORDINATES:
        stream.send_columns(f"/plots/gh_angles/{c}", indexes=_times(rr, q.time, frame_idx),
                            columns=rr.Scalars.columns(scalars=np.degrees(q.column(c))))
    if act is not None:
        for m in RC_ELEMENTS + tuple(x for x in LARGER_MUSCLES if x in act.names):
            stream.send_columns(f"/plots/activation/{m}", indexes=_times(rr, act.time, frame_idx[:len(act)]),
                                columns=rr.Scalars.columns(scalars=act.column(m)))
    strain = ch.get("/strain/tendon_strain")
    crossings = ch.get("/maps/threshold_crossings")
    if strain is not None:
        for e in RC_ELEMENTS:
            stream.send_columns(f"/plots/strain/{e}", indexes=_times(rr, strain.time, frame_idx[:len(strain)]),
                                columns=rr.Scalars.columns(scalars=strain.column(e)))
        pose_ch = ch.get("/maps/pose")
        thresholds = json.loads(pose_ch.attrs.get("threshold_pct", "[]")) if pose_ch is not None else []
        if thresholds:
            distinct = sorted(set(thresholds))
            for k, value in enumerate(distinct):
                name = "threshold" if len(distinct) == 1 else f"threshold_{value:g}"
                stream.log(f"/plots/strain/{name}", rr.SeriesLines(colors=(200, 60, 60), names=f"threshold {value:g} %",
                                                                   widths=1.0), static=True)
                stream.send_columns(f"/plots/strain/{name}", indexes=_times(rr, strain.time, frame_idx[:len(strain)]),
                                    columns=rr.Scalars.columns(scalars=np.full(len(strain), value)))
    solver = ch.get("/rmr/solver")
    if solver is not None:
        for name in ("status", "iterations", "solve_time"):
            stream.send_columns(f"/plots/solver/{name}", indexes=_times(rr, solver.time, frame_idx[:len(solver)]),
                                columns=rr.Scalars.columns(scalars=solver.column(name)))
        for i in np.nonzero(solver.column("status") != 0)[0]:
            events.append((int(i), "WARN", f"frame {i}: the RMR problem is not solved (status {int(solver.column('status')[i])})"))

    # Maps: RGB on a fixed scale, the pose marker every frame, a legend.
    maps = ch.get("/maps/strain")
    pose = ch.get("/maps/pose")
    if maps is not None and pose is not None:
        pe = np.array(json.loads(maps.attrs["plane_elv_deg"]))
        se = np.array(json.loads(maps.attrs["shoulder_elv_deg"]))
        vmax = max(1.0, math.ceil(float(maps.values[:, -1].max())))
        stream.log("/maps/legend", rr.EncodedImage(contents=_legend_png(vmax, pe, se), media_type="image/png"), static=True)
        t_index = {int(v): i for i, v in enumerate(q.log_time_ns)}
        shown = {"max": len(maps.names) - 1, element: maps.names.index(element)}
        for m in range(len(maps)):
            i = t_index.get(int(maps.log_time_ns[m]), 0)
            stream.set_time("time", duration=float(maps.time[m]))
            stream.set_time("frame", sequence=i)
            for name, j in shown.items():
                grid = maps.values[m, j].T[::-1]  # rows: shoulder elevation from the top down
                rgb = np.repeat(np.repeat(viridis_rgb(grid, vmax), MAP_UPSCALE, axis=0), MAP_UPSCALE, axis=1)
                stream.log(f"/maps/{name}/image", rr.Image(rgb))
        step_pe, step_se = pe[1] - pe[0], se[1] - se[0]
        px = ((np.clip(pose.column("plane_elv"), pe[0], pe[-1]) - pe[0]) / step_pe + 0.5) * MAP_UPSCALE
        py = ((se[-1] - np.clip(pose.column("shoulder_elv"), se[0], se[-1])) / step_se + 0.5) * MAP_UPSCALE
        xy = np.column_stack([px, py])
        for name in shown:
            stream.send_columns(f"/maps/{name}/pose", indexes=_times(rr, pose.time, frame_idx[:len(pose)]),
                                columns=rr.Points2D.columns(positions=xy, radii=np.full(len(pose), 2.5 * MAP_UPSCALE / 4),
                                                            colors=np.tile([[255, 40, 40]], (len(pose), 1)).astype(np.uint8)))
        outside = pose.column("outside_grid") > 0
        for a, b in _intervals(outside):
            events.append((a, "INFO", f"{q.time[a]:.2f}-{q.time[b]:.2f} s: pose outside the strain-map grid "
                                      f"(shown at the grid's edge)"))
    if crossings is not None:
        names = json.loads(crossings.attrs.get("elements", "[]")) or list(RC_ELEMENTS)
        t_index = {int(v): i for i, v in enumerate(q.log_time_ns)}
        for k in range(len(crossings)):
            e, direction, value, threshold = crossings.values[k]
            i = t_index.get(int(crossings.log_time_ns[k]), 0)
            word = "above" if direction > 0 else "back below"
            events.append((i, "WARN" if direction > 0 else "INFO",
                           f"{names[int(e)]} strain {value:.2f} % {word} its threshold {threshold:g} %"))
    repair = ch.get("/strain/path_repair")
    if repair is not None:
        for e, name in enumerate(repair.names):
            for a, b in _intervals(np.abs(repair.values[:, e]) > 0.5):
                events.append((a, "INFO", f"{q.time[a]:.2f}-{q.time[b]:.2f} s: wrap repair in use for {name} "
                                          f"(up to {np.abs(repair.values[a:b + 1, e]).max():.1f} mm from OpenSim's path)"))
    events.sort(key=lambda x: x[0])
    for i, level, text in events:
        stream.set_time("time", duration=float(q.time[i]))
        stream.set_time("frame", sequence=i)
        stream.log("/events", rr.TextLog(text, level=level))
    return len(events)


# --- viewer processes ------------------------------------------------------------------------


def rerun_executable() -> str:
    import shutil
    import sys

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
