"""The Foxglove view's messages, built with Foxglove's own protobuf classes (the
``foxglove-schemas-protobuf`` package: the schemas Foxglove's panels draw): the bone meshes, the
frame transforms, the per-frame scene (muscles, forces, the robot arm) and the map images.

Foxglove draws in a z-up world; OpenSim's ground is y up: a fixed transform ``world`` ->
``ground`` (+90 deg about x) is sent with every frame's transforms, and each body's pose is
``ground`` -> body, as the model gives it.
"""

from __future__ import annotations

import io
from typing import Any, Sequence

import numpy as np
from foxglove_schemas_protobuf.ArrowPrimitive_pb2 import ArrowPrimitive
from foxglove_schemas_protobuf.Color_pb2 import Color
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
from foxglove_schemas_protobuf.LinePrimitive_pb2 import LinePrimitive
from foxglove_schemas_protobuf.Point3_pb2 import Point3
from foxglove_schemas_protobuf.Pose_pb2 import Pose
from foxglove_schemas_protobuf.Quaternion_pb2 import Quaternion
from foxglove_schemas_protobuf.SceneEntity_pb2 import SceneEntity
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from foxglove_schemas_protobuf.TriangleListPrimitive_pb2 import TriangleListPrimitive
from foxglove_schemas_protobuf.Vector3_pb2 import Vector3
from google.protobuf import descriptor_pb2
from google.protobuf.timestamp_pb2 import Timestamp

WORLD, GROUND = "world", "ground"
_Y_UP_TO_Z_UP = (np.sin(np.pi / 4), 0.0, 0.0, np.cos(np.pi / 4))  # x, y, z, w: +90 deg about x
MUSCLE_WIDTH_M = 0.0024
ARM_WIDTH_M = 0.02  # an LBR's links are 10-13 cm across: drawn as a thin line, so that it hides no bone
ARM_COLOUR = (0.55, 0.58, 0.62, 0.8)
BONE_RGBA = (227 / 255, 218 / 255, 201 / 255, 1.0)


def schema_data(message_type: Any) -> bytes:
    """The MCAP schema of a protobuf message type: a FileDescriptorSet of its file and every file
    it imports, imports first (what Foxglove and ``mcap_protobuf`` read)."""
    files: list[Any] = []
    seen: set[str] = set()

    def add(fd: Any) -> None:
        if fd.name in seen:
            return
        seen.add(fd.name)
        for dep in fd.dependencies:
            add(dep)
        files.append(fd)

    add(message_type.DESCRIPTOR.file)
    fds = descriptor_pb2.FileDescriptorSet()
    for fd in files:
        fd.CopyToProto(fds.file.add())
    return fds.SerializeToString()


def stamp(ns: int) -> Timestamp:
    return Timestamp(seconds=int(ns) // 1_000_000_000, nanos=int(ns) % 1_000_000_000)


def _rgba(rgb: Sequence[float], a: float = 1.0) -> Color:
    return Color(r=float(rgb[0]), g=float(rgb[1]), b=float(rgb[2]), a=a)


def bones(t_ns: int, meshes: Sequence[tuple[str, str, np.ndarray, np.ndarray]]) -> SceneUpdate:
    """The bone meshes, once: an entity per mesh (``body``, ``name``, vertices (m, body frame),
    triangles) locked to its body's frame, which the transforms move."""
    update = SceneUpdate()
    for body, name, vertices, triangles in meshes:
        entity = update.entities.add(timestamp=stamp(t_ns), frame_id=body, id=f"bones/{body}/{name}", frame_locked=True)
        tri = entity.triangles.add(pose=Pose(orientation=Quaternion(w=1.0)), color=_rgba(BONE_RGBA[:3]))
        tri.points.extend(Point3(x=float(x), y=float(y), z=float(z)) for x, y, z in vertices)
        tri.indices.extend(int(i) for i in triangles.ravel())
    return update


def transforms(t_ns: int, bodies: Sequence[str], translations: np.ndarray, quaternions: np.ndarray) -> FrameTransforms:
    """One frame's transforms: ``world`` -> ``ground`` and ``ground`` -> each body (translations
    (bodies, 3; m), quaternions (bodies, 4; x, y, z, w))."""
    ts = stamp(t_ns)
    out = FrameTransforms()
    x, y, z, w = _Y_UP_TO_Z_UP
    out.transforms.add(timestamp=ts, parent_frame_id=WORLD, child_frame_id=GROUND, translation=Vector3(),
                       rotation=Quaternion(x=x, y=y, z=z, w=w))
    for b, body in enumerate(bodies):
        p, r = translations[b], quaternions[b]
        out.transforms.add(timestamp=ts, parent_frame_id=GROUND, child_frame_id=body,
                           translation=Vector3(x=float(p[0]), y=float(p[1]), z=float(p[2])),
                           rotation=Quaternion(x=float(r[0]), y=float(r[1]), z=float(r[2]), w=float(r[3])))
    return out


def arrow(entity: Any, origin: np.ndarray, vector_m: np.ndarray, rgb: Sequence[float]) -> None:
    """An arrow from ``origin`` along ``vector_m`` (m, ground) into ``entity`` (none when the
    vector is zero or not finite)."""
    length = float(np.linalg.norm(vector_m))
    if not np.isfinite(length) or length < 1e-6:
        return
    q = _rotation_from_x(vector_m / length)
    head = min(0.3 * length, 0.02)
    entity.arrows.add(pose=Pose(position=Vector3(x=float(origin[0]), y=float(origin[1]), z=float(origin[2])),
                                orientation=Quaternion(x=q[0], y=q[1], z=q[2], w=q[3])),
                      shaft_length=length - head, shaft_diameter=0.004, head_length=head, head_diameter=0.01,
                      color=_rgba(rgb))


def _rotation_from_x(u: np.ndarray) -> tuple[float, float, float, float]:
    """The shortest rotation taking +x to the unit vector ``u`` (x, y, z, w)."""
    x = np.array([1.0, 0.0, 0.0])
    c = float(np.dot(x, u))
    if c < -1.0 + 1e-12:
        return (0.0, 0.0, 1.0, 0.0)  # half a turn about z
    axis = np.cross(x, u)
    w = 1.0 + c
    n = np.sqrt(w * w + axis.dot(axis))
    return (float(axis[0] / n), float(axis[1] / n), float(axis[2] / n), float(w / n))


def line(entity: Any, points: np.ndarray, rgba: Sequence[float], width_m: float) -> None:
    """A line strip through ``points`` (k, 3; m, ground) into ``entity``."""
    prim = entity.lines.add(type=LinePrimitive.LINE_STRIP, thickness=width_m, scale_invariant=False,
                            pose=Pose(orientation=Quaternion(w=1.0)), color=_rgba(rgba[:3], rgba[3]))
    prim.points.extend(Point3(x=float(x), y=float(y), z=float(z)) for x, y, z in points)


def entity(update: SceneUpdate, t_ns: int, name: str) -> SceneEntity:
    """An entity of the frame's scene, in ``ground`` (each frame's replaces the one before)."""
    return update.entities.add(timestamp=stamp(t_ns), frame_id=GROUND, id=name)


def png(image: np.ndarray) -> bytes:
    """An RGB image (h, w, 3; uint8) as PNG (Pillow: matplotlib's own image library)."""
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(image).save(buf, format="png", compress_level=6)
    return buf.getvalue()


def map_image(t_ns: int, name: str, image: np.ndarray) -> CompressedImage:
    return CompressedImage(timestamp=stamp(t_ns), frame_id=f"map/{name}", data=png(image), format="png")


MESSAGE_TYPES = (SceneUpdate, FrameTransforms, CompressedImage)
