"""The model side of the 3-D scene: the OpenSim geometry (bone meshes, body poses, muscle paths
through their wrap points, the glenohumeral centre and the glenoid's axis) at given poses.

:class:`Scene` holds an OpenSim model of its own and samples :class:`Geometry` at rows of
``/kinematics/q`` (~1 ms a pose). Its model is a private copy (:func:`pipeline.models.model.load_private`)
because the scene initialises its own system and poses its own state frame after frame: the
shared model of :func:`pipeline.models.model.load` (the stages' ``model`` resource) and its state are
used by the stages of the same process, whose states another ``initSystem`` would invalidate.
Worker processes (:mod:`pipeline.views.sampler`) build the same private copy from the model's
file; OpenSim is deterministic, so their geometry is this process's to the bit.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from pipeline.models import data, model


def mesh_arrays(path: Path, scale: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A mesh file's vertices (scaled as in the model; m) and its faces as triangles."""
    osim = model._opensim()
    pm = osim.PolygonalMesh()
    pm.loadFile(str(path))
    vertices = np.array([[pm.getVertexPosition(i)[k] for k in range(3)] for i in range(pm.getNumVertices())]) * scale
    faces: list[list[int]] = []
    for f in range(pm.getNumFaces()):
        ids = [pm.getFaceVertex(f, j) for j in range(pm.getNumVerticesForFace(f))]
        faces.extend([ids[0], ids[j], ids[j + 1]] for j in range(1, len(ids) - 1))  # fan: polygons to triangles
    return vertices, np.array(faces, dtype=np.uint32)


class Poses:
    """Per-frame geometry from the model: body poses, muscle paths, GH centre and cone axis."""

    def __init__(self, model_file: Path):
        osim = model._opensim()
        self.osim = osim
        self.model = model.load_private(model_file)  # see the module's docstring: initialised and posed here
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
        self.meshes: list[tuple[str, str, np.ndarray]] = []  # (frame name, mesh file, scale factors)
        for c in self.model.getComponentsList():
            if c.getConcreteClassName() == "Mesh":
                mesh = osim.Mesh.safeDownCast(c)
                self.meshes.append((mesh.getFrame().getName(), mesh.get_mesh_file(),
                                    np.array([mesh.get_scale_factors()[k] for k in range(3)])))

    def set(self, names: Sequence[str], q: np.ndarray) -> None:
        for n, v in zip(names, q):
            self.coordinates[n].setValue(self.state, float(v), False)
        self.model.realizePosition(self.state)

    def body_pose(self, body: Any) -> tuple[np.ndarray, np.ndarray]:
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

    def point(self, marker: Any) -> np.ndarray:
        g = marker.getLocationInGround(self.state)
        return np.array([g[0], g[1], g[2]])

    def frame_origin(self, frame: Any) -> np.ndarray:
        p = frame.getPositionInGround(self.state)
        return np.array([p[0], p[1], p[2]])

    def humerus_z(self) -> np.ndarray:
        r = self.humerus.getTransformInGround(self.state).R().asMat33()
        return np.array([r.get(0, 2), r.get(1, 2), r.get(2, 2)])


@dataclass
class Geometry:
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

    FIELDS = ("translations", "rotations", "points", "lengths", "head", "axis", "elbow", "gh_centre", "humerus_z")

    @staticmethod
    def concat(parts: list["Geometry"]) -> "Geometry":
        """The geometry of consecutive runs of frames, as one."""
        if len(parts) == 1:
            return parts[0]
        return Geometry(np.concatenate([g.translations for g in parts], axis=1),
                        np.concatenate([g.rotations for g in parts], axis=1),
                        *(np.concatenate([getattr(g, f) for g in parts])
                          for f in ("points", "lengths", "head", "axis", "elbow", "gh_centre", "humerus_z")))


class Scene:
    """The bodies that have meshes, the muscles, and the geometry at given poses (an OpenSim
    model of its own, built from the model's file; see the module's docstring)."""

    def __init__(self, model_file: Path, sha: str | None = None):
        self.model_file, self.sha = Path(model_file), sha
        self.poses = Poses(self.model_file)
        with_mesh = {b for b, _, _ in self.poses.meshes}
        self.bodies = [b for b in self.poses.bodies if b.getName() in with_mesh]
        self.muscle_names = [m.getName() for m in self.poses.muscles]

    @property
    def geometry_dir(self) -> Path:
        """Where the model's bone meshes are: beside it, else the dataset's (a scaled or
        perturbed model, kept in the model store, names the dataset's meshes and scales them)."""
        beside = self.model_file.parent / "Geometry"
        return beside if beside.is_dir() else data.root() / "model" / "Geometry"

    def look_at(self, names: Sequence[str] | None = None, q: np.ndarray | None = None) -> np.ndarray:
        """The GH joint centre at pose q (no pose: the model's default pose)."""
        if names is None or q is None:
            self.poses.model.realizePosition(self.poses.state)
        else:
            self.poses.set(names, q)
        return self.poses.frame_origin(self.poses.gh_frame)

    def sample(self, names: Sequence[str], rows: np.ndarray) -> Geometry:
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
        return Geometry(translations, rotations, np.array(points, dtype=np.float32).reshape(-1, 3), lengths,
                        head, axis, elbow, gh_centre, hz)


def robot_arm(session: Any, joints: np.ndarray, gh_centre: np.ndarray) -> np.ndarray:
    """Robot sessions: the arm's chain of points (:meth:`pipeline.kernels.lbr.Arm.link_origins`)
    at k frames, in the model's ground (k, 9, 3; m). The session's shoulder frame sits at the
    glenohumeral centre with the ground's axes (docs/method/robot.md): a base point p is at
    ``gh_centre + R_base_shoulder^T (p - shoulder_in_base)``."""
    arm, R = session.arm, session.R_base_shoulder
    base = np.stack([arm.link_origins(j) for j in joints])  # (k, 9, 3), base frame
    return gh_centre[:, None, :] + (base - np.asarray(session.shoulder_in_base)) @ R
