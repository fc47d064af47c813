"""The Foxglove view (`pipeline view REC --foxglove`): its image and scene channels decode with
Foxglove's own schemas (the foxglove-schemas-protobuf classes, and mcap_protobuf from the schema
in the file), say what the recording and the model say, on the session's clock; its copies of the
recording's channels are message for message the recording's."""

from __future__ import annotations

import io
import json
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

from pipeline import catalogue
from pipeline.recording import Recording

from conftest import assert_one_line_error, run_cli, simulated_session

pytestmark = pytest.mark.slow
FOXGLOVE_TYPES = {"/foxglove/bones": SceneUpdate, "/foxglove/scene": SceneUpdate,
                  "/foxglove/transforms": FrameTransforms}


def _write(rec: Path, out: Path, *options: str) -> str:
    result = run_cli("view", str(rec), "--foxglove", "--save", str(out), *options)
    assert result.returncode == 0, result.stderr
    return result.stderr


def _decoded(path: Path) -> tuple[dict, dict]:
    """Per topic: the schema name and the messages, each as (log time, publish time, message parsed
    with Foxglove's class (foxglove topics) and with mcap_protobuf from the file's schema)."""
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        schemas = {c.topic: summary.schemas[c.schema_id].name for c in summary.channels.values()}
        messages = defaultdict(list)
        for _, channel, message, from_file in reader.iter_decoded_messages(log_time_order=True):
            kind = FOXGLOVE_TYPES.get(channel.topic) or (CompressedImage if channel.topic.startswith("/foxglove/maps/") else None)
            ours = kind.FromString(message.data) if kind is not None else None
            messages[channel.topic].append((message.log_time, message.publish_time, ours, from_file))
    return schemas, messages


def _ns(stamp) -> int:
    return stamp.seconds * 1_000_000_000 + stamp.nanos


def _matrix(q) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    return Rotation.from_quat([q.x, q.y, q.z, q.w]).as_matrix()


def test_abd01s_foxglove_view_decodes_with_foxglove_schemas_and_shows_the_recording(processed_abd01, tmp_path):
    from PIL import Image

    from pipeline.views.scene import Scene
    from pipeline.views.style import MAP_SCALE_PCT, viridis_rgb

    rec = processed_abd01
    out = tmp_path / "abd01.foxglove.mcap"
    said = _write(rec.path, out, "--element", "Infraspinatus_I")
    assert "map shown: Infraspinatus_I and max" in said
    schemas, messages = _decoded(out)
    assert {t: schemas[t] for t in (*FOXGLOVE_TYPES, "/foxglove/maps/max", "/foxglove/maps/Infraspinatus_I")} == {
        "/foxglove/bones": "foxglove.SceneUpdate", "/foxglove/scene": "foxglove.SceneUpdate",
        "/foxglove/transforms": "foxglove.FrameTransforms", "/foxglove/maps/max": "foxglove.CompressedImage",
        "/foxglove/maps/Infraspinatus_I": "foxglove.CompressedImage"}
    for topic in schemas:
        if topic.startswith("/foxglove/"):  # the file's own schema and Foxglove's class read the same message
            for _, _, ours, from_file in messages[topic]:
                assert ours.SerializeToString() == from_file.SerializeToString()

    # The session's clock: log time = publish time = header stamp = the epoch plus the frame's time.
    epoch = rec.clock.epoch_ns
    assert epoch > 1_000_000_000 * 1_000_000_000 // 1000  # a real date (the dataset's), not session time
    q = rec.read(catalogue.Q.topic)
    frame_ns = set((q.log_time_ns + epoch).tolist())
    tf = messages["/foxglove/transforms"]
    assert 0.25 * len(q) < len(tf) < 0.35 * len(q)  # at most 30 scenes a second of 100 Hz frames
    for log, publish, msg, _ in tf:
        assert log == publish == _ns(msg.transforms[0].timestamp) and log in frame_ns
    # The transforms are the model's bodies where OpenSim puts them at that frame.
    from pipeline.models import model_input

    scene = Scene(model_input.path_of(rec.recording_metadata), rec.recording_metadata.get("model_sha256"))
    log, _, msg, _ = tf[len(tf) // 2]
    i = int(np.searchsorted(q.log_time_ns + epoch, log))
    geo = scene.sample(q.names, q.values[i:i + 1])
    by_child = {t.child_frame_id: t for t in msg.transforms}
    assert (by_child["ground"].parent_frame_id, set(by_child) - {"ground"}) == ("world", {b.getName() for b in scene.bodies})
    for b, body in enumerate(scene.bodies):
        t = by_child[body.getName()]
        assert t.parent_frame_id == "ground"
        assert np.allclose([t.translation.x, t.translation.y, t.translation.z], geo.translations[b, 0], atol=1e-12)
        assert np.allclose(_matrix(t.rotation), geo.rotations[b, 0], atol=1e-9)

    # The bones once, at the first frame, each mesh locked to its body's frame.
    (log, _, bones, _), = messages["/foxglove/bones"]
    assert log == int(q.log_time_ns[0]) + epoch
    assert {e.frame_id for e in bones.entities} == {b.getName() for b in scene.bodies}
    for e in bones.entities:
        tri = e.triangles[0]
        assert e.frame_locked and len(tri.indices) % 3 == 0 and max(tri.indices) < len(tri.points) > 100

    # Each scene frame: 33 muscles coloured by activation, the GH force arrow.
    act = rec.read(catalogue.ACTIVATION.topic)
    scenes = messages["/foxglove/scene"]
    assert [m[0] for m in scenes] == [m[0] for m in tf]
    log, _, update, _ = scenes[len(scenes) // 2]
    entities = {e.id: e for e in update.entities}
    assert set(entities) == {"muscles", "gh_force"}
    muscles = entities["muscles"].lines
    assert len(muscles) == len(scene.muscle_names) == 33 and all(len(m.points) >= 2 for m in muscles)
    j = int(np.searchsorted(act.log_time_ns + epoch, log))
    k = scene.muscle_names.index("DeltoideusScapula_M")
    red = muscles[k].color.r * 255
    assert abs(red - (175 + (220 - 175) * min(1.0, act.column("DeltoideusScapula_M")[j]))) < 1.0

    # The map images: PNGs at most 10 a second, their cells the recording's map on the fixed scale.
    maps = rec.read(catalogue.MAP_STRAIN.topic)
    pe, se = np.array(json.loads(maps.attrs["plane_elv_deg"])), np.array(json.loads(maps.attrs["shoulder_elv_deg"]))
    for name in ("max", "Infraspinatus_I"):
        images = messages[f"/foxglove/maps/{name}"]
        assert 0.4 * len(maps) < len(images) <= 0.55 * len(maps)  # 20 maps a second, 10 shown
        log, _, image, _ = images[3]
        assert image.format == "png" and _ns(image.timestamp) == log
        picture = np.asarray(Image.open(io.BytesIO(image.data)).convert("RGB"))
        m = int(np.searchsorted(maps.log_time_ns + epoch, log))
        assert maps.log_time_ns[m] + epoch == log
        grid = maps.values[m, maps.names.index(name)]
        from pipeline.views.map_canvas import MapCanvas

        canvas = MapCanvas(pe, se)
        assert picture.shape == (canvas.height, canvas.width, 3)
        # A cell far from the pose marker and inside the grid: the colour of its value.
        pose = rec.read(catalogue.MAP_POSE.topic)
        at = int(np.searchsorted(pose.log_time_ns, maps.log_time_ns[m]))
        marker = canvas.pixels(pose.column("plane_elv")[at:at + 1], pose.column("shoulder_elv")[at:at + 1])[0]
        far = [(a, b) for a in range(2, len(pe) - 2, 7) for b in range(2, len(se) - 2, 7)
               if np.hypot(*(canvas.pixels(pe[a:a + 1], se[b:b + 1])[0] - marker)) > 20]
        checked = 0
        for a, b in far:
            x, y = canvas.pixels(pe[a:a + 1], se[b:b + 1])[0]
            cell = picture[int(y), int(x)]
            if (cell == 255).all():
                continue  # on the unsafe zone's edge
            assert (cell == viridis_rgb(np.array([grid[a, b]]), MAP_SCALE_PCT)[0]).all(), (name, a, b)
            checked += 1
        assert checked > 10
        # The pose marker: red at the frame's pose.
        assert tuple(picture[int(marker[1]), int(marker[0])]) == (230, 20, 20)

    # The plots: the recording's channels, message for message, with their schemas.
    strain = rec.read(catalogue.TENDON_STRAIN.topic)
    copied = messages[catalogue.TENDON_STRAIN.topic]
    assert schemas[catalogue.TENDON_STRAIN.topic] == strain.schema and len(copied) == len(strain)
    assert [m[0] for m in copied] == (strain.log_time_ns + epoch).tolist()
    row = copied[len(copied) // 2][3]
    assert np.allclose([getattr(row, f.name) for f in row.DESCRIPTOR.fields], strain.values[len(copied) // 2])
    for topic in (catalogue.MAP_STRAIN.topic, catalogue.MAP_UNSAFE.topic):
        assert topic not in schemas  # shown as images instead
    assert catalogue.MARKERS.topic in schemas and catalogue.EMG_RAW.topic in schemas

    # Written once: a second call finds it up to date.
    again = run_cli("view", str(rec.path), "--foxglove", "--save", str(out), "--element", "Infraspinatus_I")
    assert again.returncode == 0 and "up to date" in again.stderr


def test_a_robot_sessions_foxglove_view_draws_the_arm_to_the_brace(tmp_path):
    from pipeline.robot.session import Session

    _, rec_path = simulated_session(tmp_path, 3.0)
    result = run_cli("run", str(rec_path))
    assert result.returncode == 0, result.stderr
    rec = Recording.open(rec_path)
    session = Session.from_metadata(rec.recording_metadata)
    out = tmp_path / "abd.foxglove.mcap"
    _write(rec_path, out)
    _, messages = _decoded(out)
    scenes = messages["/foxglove/scene"]
    assert scenes
    bases, reach = [], []
    for _, _, update, _ in scenes:
        entities = {e.id: e for e in update.entities}
        assert {"muscles", "gh_force", "elbow_force", "robot_arm"} <= set(entities)
        arm = np.array([[p.x, p.y, p.z] for p in entities["robot_arm"].lines[0].points])
        assert arm.shape == (9, 3)  # base, seven joints, flange
        bases.append(arm[0])
        elbow = entities["elbow_force"].arrows[0].pose.position if entities["elbow_force"].arrows else None
        if elbow is not None:
            reach.append(np.linalg.norm(arm[-1] - [elbow.x, elbow.y, elbow.z]))
    # The base stands still (the shoulder is fixed in a robot session), where the session puts it
    # from the shoulder; the flange is the brace's distance from the elbow (within its fit).
    bases = np.array(bases)
    assert np.ptp(bases, axis=0).max() < 1e-9
    assert reach and abs(np.median(reach) - np.linalg.norm(session.flange_to_elbow)) < 0.02
    # The Rerun view `run` wrote beside the recording draws the same arm, at every frame.
    from test_view import column, read_rrd

    _, ent = read_rrd(rec_path.with_suffix(".rrd"))
    frames, strips = column(ent["/shoulder/robot_arm"], "LineStrips3D:strips")
    q = rec.read(catalogue.Q.topic)
    assert len(strips) == len(q)
    epoch = rec.clock.epoch_ns
    first_scene = int(np.searchsorted(q.log_time_ns + epoch, scenes[0][0]))
    arm = np.array([[p.x, p.y, p.z] for p in {e.id: e for e in scenes[0][2].entities}["robot_arm"].lines[0].points])
    assert np.allclose(np.array(strips[list(frames).index(first_scene)][0]), arm, atol=1e-6)  # float32 in Rerun


def test_foxglove_view_options_that_cannot_work_are_one_line_errors(processed_abd01, tmp_path):
    rec = str(processed_abd01.path)
    assert_one_line_error(run_cli("view", rec, "--foxglove", "--web"), "--web", "Foxglove")
    assert_one_line_error(run_cli("view", rec, "--foxglove", "--save", str(tmp_path / "v.rrd")), "--save", ".mcap")
    assert_one_line_error(run_cli("view", rec, "--foxglove", "--save", str(tmp_path / "a.mcap"), "--element", "Deltoid"),
                          "--element", "Deltoid")
    assert not list(tmp_path.iterdir())
