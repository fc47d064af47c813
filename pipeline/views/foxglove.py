"""The Foxglove view as a sink: a processed recording written as one MCAP file that Foxglove opens
with everything drawn (:data:`FOXGLOVE`, run by :func:`pipeline.runner.run.run_sink`; written by
``pipeline view REC --foxglove``).

The file holds the recording's own channels, message for message (the protobuf frames Foxglove's
plots read; the map grids are left out, shown as images instead), and, in Foxglove's schemas
(:mod:`pipeline.views.foxglove_messages`):

- :data:`BONES`: the bone meshes (``foxglove.SceneUpdate``), once, at the session's first frame;
- :data:`TRANSFORMS`: every scene frame's body poses (``foxglove.FrameTransforms``);
- :data:`SCENE`: every scene frame's muscles coloured by activation, the glenohumeral force (green
  inside the stability cone, red outside), the interaction force at the elbow and, for a robot
  session, the arm (``foxglove.SceneUpdate``);
- :data:`MAP_IMAGES`: the maps of ``element`` and of the max, framed with their axes in degrees,
  the unsafe zone's edge and the pose (``foxglove.CompressedImage``, PNG), on the fixed scale of
  every view (:data:`pipeline.views.style.MAP_SCALE_PCT`).

Every message's log and publish time, and its header stamp, is the session's own clock (the
recording's epoch plus the frame's time, :mod:`pipeline.recording.clock`): a robot session shows
its ROS time, a dataset trial its date. The scene is drawn at most ``scene_hz`` frames a second
and the maps at most ``map_hz`` (Foxglove need not redraw 33 muscles at 100-1000 Hz; the plots keep
every frame). The session is written window by window, each window's messages in time order, so
memory is bounded by a window.

Why a file beside the recording, not channels in it: these messages are pictures of the data
(PNG images, meshes), not data; the recording, the source of truth, keeps numbers only.
"""

from __future__ import annotations

import dataclasses
import json
import os
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from pipeline import catalogue
from pipeline.errors import PipelineError
from pipeline.kernels.maps import map_frames
from pipeline.recording import clock as recording_clock
from pipeline.recording import frames as recording_frames
from pipeline.runner.stage import Sink, SinkContext
from pipeline.store import encoding
from pipeline.views.offline import _Neighbours, _windows, session_peaks
from pipeline.views.style import ELBOW_MM_PER_N, FORCE_MM_PER_N, MAP_SCALE_PCT, activation_colors, check_element

Q = catalogue.Q.topic
BONES, TRANSFORMS, SCENE = "/foxglove/bones", "/foxglove/transforms", "/foxglove/scene"
MAP_IMAGES = "/foxglove/maps/{name}"
WINDOW_S = 30.0
# The channels copied into the file: every channel the catalogue knows (the recording's own and
# live mode's twins of the stage outputs), but the map grids, which the images show.
_GRIDS = (catalogue.MAP_STRAIN.topic, catalogue.MAP_UNSAFE.topic)


@dataclass(frozen=True)
class FoxgloveParams:
    """``element``: the element whose map is drawn beside the max (None: the one with the
    highest peak tendon strain); ``scene_hz`` and ``map_hz``: at most so many 3-D scenes and
    map images a second (0: every frame, every map)."""

    element: str | None = None
    scene_hz: float = field(default=30.0, metadata={"minimum": 0, "maximum": 1000.0})
    map_hz: float = field(default=10.0, metadata={"minimum": 0, "maximum": 1000.0})

    def __post_init__(self) -> None:
        if self.element is not None:
            check_element(self.element)


@dataclass(frozen=True)
class FoxgloveSummary:
    path: Path
    frames: int
    scenes: int
    images: int
    channels: int
    element: str


def default_path(recording: Path) -> Path:
    """Where a recording's Foxglove view goes: beside it, ``.foxglove.mcap``."""
    return Path(recording).with_suffix(".foxglove.mcap")


class _Out:
    """The MCAP file being written: schemas and channels registered on first use; a window's
    messages gathered and written in time order."""

    def __init__(self, stream: Any):
        from mcap.writer import CompressionType, Writer

        self.writer = Writer(stream, chunk_size=1 << 20, compression=CompressionType.ZSTD)
        self.writer.start(profile="", library="shoulder-strain-pipeline")
        self.schemas: dict[tuple[str, bytes], int] = {}
        self.channels: dict[str, int] = {}
        self.pending: list[tuple[int, int, bytes]] = []  # (log time ns, channel id, message)

    def channel(self, topic: str, schema_name: str, schema: bytes, metadata: dict[str, str] | None = None) -> int:
        if topic not in self.channels:
            key = (schema_name, schema)
            if key not in self.schemas:
                self.schemas[key] = self.writer.register_schema(schema_name, encoding.SCHEMA_ENCODING, schema)
            self.channels[topic] = self.writer.register_channel(topic, encoding.MESSAGE_ENCODING, self.schemas[key],
                                                                metadata or {})
        return self.channels[topic]

    def add(self, channel_id: int, log_time_ns: int, data: bytes) -> None:
        self.pending.append((int(log_time_ns), channel_id, data))

    def flush(self) -> None:
        self.pending.sort(key=lambda m: (m[0], m[1]))
        for t, cid, data in self.pending:
            self.writer.add_message(cid, log_time=t, data=data, publish_time=t)
        self.pending.clear()

    def finish(self, metadata: dict[str, dict[str, str]]) -> None:
        self.flush()
        for name, record in metadata.items():
            self.writer.add_metadata(name, record)
        self.writer.finish()


def write(ctx: SinkContext, params: FoxgloveParams, out: Path) -> FoxgloveSummary:
    """Write the Foxglove view of a processed recording to ``out`` (atomically); see the module's
    docstring."""
    from pipeline.views import foxglove_messages as fm
    from pipeline.views.scene import Scene

    out = Path(out)
    if Q not in ctx.topics:
        raise PipelineError(f"{ctx.recording_path}: no {Q} channel to view (run `pipeline run` first)")
    epoch = recording_clock.of_recording(ctx.meta).epoch_ns
    windows = _windows(ctx, WINDOW_S)
    element = params.element or session_peaks(ctx, windows)[0]
    loaded = ctx.resources["model"]
    scene = Scene(loaded.file, loaded.sha256)
    from pipeline.robot.session import Session

    session = Session.of_recording(ctx.meta, ctx.recording_path)
    out.parent.mkdir(parents=True, exist_ok=True)
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{out.name[:200]}.", suffix=".partial", dir=out.parent)
    except OSError as exc:
        raise PipelineError(f"{out}: cannot be written there ({exc.strerror or exc})") from None
    try:
        with os.fdopen(fd, "wb") as stream:
            o = _Out(stream)
            counts = _write_windows(ctx, params, o, scene, session, element, windows, epoch, fm)
            o.finish({"recording": dict(ctx.meta)})
        os.chmod(tmp, 0o644)
        os.replace(tmp, out)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    frames, scenes, images = counts
    return FoxgloveSummary(out, frames, scenes, images, len(o.channels), element)


def _write_windows(ctx: SinkContext, params: FoxgloveParams, o: _Out, scene: Any, session: Any, element: str,
                   windows: list, epoch: int, fm: Any) -> tuple[int, int, int]:
    from scipy.spatial.transform import Rotation

    from pipeline.views.map_canvas import MapCanvas, unsafe_zone
    from pipeline.views.scene import robot_arm
    from pipeline.views.shapes import elbow_force, joints_at

    copied = [t for t in ctx.topics if t not in _GRIDS]
    codecs: dict[str, tuple[encoding.FrameCodec, int]] = {}
    bodies = [b.getName() for b in scene.bodies]
    tf_id = o.channel(TRANSFORMS, "foxglove.FrameTransforms", fm.schema_data(fm.FrameTransforms))
    scene_id = o.channel(SCENE, "foxglove.SceneUpdate", fm.schema_data(fm.SceneUpdate))
    map_names = ("max", element) if element != "max" else ("max",)
    image_ids = {n: o.channel(MAP_IMAGES.format(name=n), "foxglove.CompressedImage", fm.schema_data(fm.CompressedImage))
                 for n in map_names}
    wrench = _Neighbours(ctx, catalogue.ELBOW_WRENCH.topic, windows) if catalogue.ELBOW_WRENCH.topic in ctx.topics else None
    joints = (_Neighbours(ctx, catalogue.JOINT_POSITION.topic, windows)
              if session is not None and catalogue.JOINT_POSITION.topic in ctx.topics else None)
    has_maps = catalogue.MAP_STRAIN.topic in ctx.topics and catalogue.MAP_POSE.topic in ctx.topics
    scene_period: int | None = None
    map_period: int | None = None
    origin_s: float | None = None
    canvas: MapCanvas | None = None
    frames = scenes = images = 0
    total = ctx.info(Q).count
    for k, (start, end) in enumerate(windows):
        for topic in copied:  # the recording's channels, as they are
            ch = ctx.read(topic, start, end)
            if topic not in codecs:
                codec = encoding.codec(ch.schema, ch.names, None)
                codecs[topic] = (codec, o.channel(topic, ch.schema, codec.schema_data(), dict(ctx.info(topic).metadata)))
            codec, cid = codecs[topic]
            if len(ch):
                data = recording_frames.encode(ch, codec)
                for t, row in zip(ch.log_time_ns + epoch, data):
                    o.add(cid, t, row.tobytes())
        q = ctx.read(Q, start, end)
        if not len(q):
            continue
        if origin_s is None:
            origin_s = float(q.time[0])
            meshes = [(body, Path(mesh_file).stem, *_mesh(scene, mesh_file, scale)) for body, mesh_file, scale in scene.poses.meshes]
            o.add(o.channel(BONES, "foxglove.SceneUpdate", fm.schema_data(fm.SceneUpdate)), int(q.log_time_ns[0]) + epoch,
                  fm.bones(int(q.log_time_ns[0]) + epoch, meshes).SerializeToString())
        sel, scene_period = map_frames(q.time, params.scene_hz, origin_s, scene_period)
        if len(sel):
            geo = scene.sample(q.names, q.values[sel])
            t_ns = q.log_time_ns[sel] + epoch
            quats = Rotation.from_matrix(geo.rotations.reshape(-1, 3, 3)).as_quat().reshape(len(bodies), len(sel), 4)
            act = ctx.read(catalogue.ACTIVATION.topic, start, end) if catalogue.ACTIVATION.topic in ctx.topics else None
            gh = ctx.read(catalogue.GH_FORCE.topic, start, end) if catalogue.GH_FORCE.topic in ctx.topics else None
            colours = _muscle_colours(act, sel, scene.muscle_names)
            force = elbow_force(wrench.window(k), q.time[sel], geo) if wrench is not None else None
            arm = robot_arm(session, joints_at(joints.window(k), q.time[sel]), geo.gh_centre) if joints is not None else None
            ends = np.concatenate([[0], np.cumsum(geo.lengths.ravel())])
            for i, t in enumerate(t_ns):
                o.add(tf_id, t, fm.transforms(int(t), bodies, geo.translations[:, i], quats[:, i]).SerializeToString())
                update = fm.SceneUpdate()
                muscles = fm.entity(update, int(t), "muscles")
                n_m = len(scene.muscle_names)
                for m in range(n_m):
                    a, b = ends[i * n_m + m], ends[i * n_m + m + 1]
                    fm.line(muscles, geo.points[a:b], (*(colours[i, m] / 255.0), 1.0), fm.MUSCLE_WIDTH_M)
                if gh is not None and sel[i] < len(gh):
                    g = gh.values[sel[i]]
                    inside = g[3] <= g[4] + 1e-9
                    fm.arrow(fm.entity(update, int(t), "gh_force"), geo.head[i], np.nan_to_num(g[:3]) * FORCE_MM_PER_N / 1000,
                             (40 / 255, 180 / 255, 70 / 255) if inside else (220 / 255, 40 / 255, 40 / 255))
                if force is not None:
                    fm.arrow(fm.entity(update, int(t), "elbow_force"), geo.elbow[i], force[i] * ELBOW_MM_PER_N / 1000,
                             (240 / 255, 160 / 255, 20 / 255))
                if arm is not None:
                    fm.line(fm.entity(update, int(t), "robot_arm"), arm[i], fm.ARM_COLOUR, fm.ARM_WIDTH_M)
                o.add(scene_id, t, update.SerializeToString())
            scenes += len(sel)
        if has_maps:
            maps = ctx.read(catalogue.MAP_STRAIN.topic, start, end)
            if len(maps):
                pose = ctx.read(catalogue.MAP_POSE.topic, start, end)
                if canvas is None:
                    canvas = MapCanvas(np.array(json.loads(maps.attrs["plane_elv_deg"])),
                                       np.array(json.loads(maps.attrs["shoulder_elv_deg"])))
                thresholds = json.loads(pose.attrs.get("threshold_pct", "[]"))
                take, map_period = map_frames(maps.time, params.map_hz, origin_s, map_period)
                at = np.clip(np.searchsorted(pose.log_time_ns, maps.log_time_ns[take]), 0, len(pose) - 1)
                xy = canvas.pixels(pose.column("plane_elv")[at], pose.column("shoulder_elv")[at])
                for name in map_names:
                    j = maps.names.index(name)
                    pictures = canvas.images(maps.values[take, j], MAP_SCALE_PCT, unsafe_zone(maps.values[take], j, thresholds))
                    canvas.mark(pictures, xy)
                    for t, picture in zip(maps.log_time_ns[take] + epoch, pictures):
                        o.add(image_ids[name], t, fm.map_image(int(t), name, picture).SerializeToString())
                images += len(take) * len(map_names)
        o.flush()
        frames += len(q)
        ctx.progress(frames, total)
    return frames, scenes, images


def _mesh(scene: Any, mesh_file: str, scale: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    from pipeline.views.scene import mesh_arrays

    return mesh_arrays(scene.geometry_dir / mesh_file, scale)


def _muscle_colours(act: Any, sel: np.ndarray, muscles: list[str]) -> np.ndarray:
    """RGB (k, muscles; uint8) of the muscles at the scene frames: by activation, grey without."""
    colours = np.full((len(sel), len(muscles), 3), 150, np.uint8)
    if act is not None and len(act):
        with_act = sel < len(act)
        cols = [act.names.index(m) for m in muscles]
        colours[with_act] = activation_colors(act.values[sel[with_act]][:, cols])
    return colours


FOXGLOVE = Sink(
    name="foxglove",
    reads=(Q,),
    optional_reads=tuple(t for t in catalogue.ALL if t not in _GRIDS and t != Q) + _GRIDS,
    params=FoxgloveParams(),
    write=write,
    resources=("model",),
    requires=Q,
    description="the Foxglove view (.foxglove.mcap): the recording's channels, the 3-D scene and the map images",
)


def foxglove_sink(params: FoxgloveParams | None = None) -> Sink:
    """:data:`FOXGLOVE` as it reads now (also the live twins and the plugins' channels registered
    at this call), with ``params``."""
    live = tuple(catalogue.LIVE_PREFIX + t for t, s in catalogue.ALL.items() if s.clock != "source")
    extra = tuple(t for t in catalogue.ALL if t not in FOXGLOVE.inputs) + live
    sink = dataclasses.replace(FOXGLOVE, optional_reads=FOXGLOVE.optional_reads + extra)
    return dataclasses.replace(sink, params=params) if params is not None else sink
