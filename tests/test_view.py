"""Rerun views: the .rrd read back with rerun's own reader, and the web viewer in a real browser."""

import json
import os
import shutil
import socket
import subprocess
import sys
import tempfile
import time
import urllib.request
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest

from pipeline.strain_tables import RC_ELEMENTS
from pipeline.views import rerun_view

from conftest import assert_one_line_error, run_cli

OUTPUT = Path(os.environ.get("PIPELINE_TEST_OUTPUT", Path(__file__).resolve().parents[1] / "test-output"))


def read_rrd(path):
    from rerun.chunk import RrdReader

    reader = RrdReader(path)
    entities = defaultdict(list)
    for chunk in reader.stream():
        entities[chunk.entity_path].append(chunk.to_record_batch())
    return reader, entities


def column(batches, name, timeline="frame"):
    """(frame indices, values) of one component column over all chunks of an entity, by frame."""
    frames, values = [], []
    for b in batches:
        if name not in b.schema.names:
            continue
        frames += b.column(timeline).to_pylist() if timeline in b.schema.names else [None] * b.num_rows
        values += b.column(name).to_pylist()
    order = np.argsort(np.array([f if f is not None else -1 for f in frames]), kind="stable")
    return np.array(frames, dtype=object)[order], [values[i] for i in order]


@pytest.fixture(scope="module")
def rrd(processed_abd01):
    path = rerun_view.default_rrd_path(processed_abd01.path)
    assert path.exists()  # `pipeline run` writes it as its last step
    return path


def test_rrd_has_the_entities_with_the_recordings_values(processed_abd01, rrd):
    rec = processed_abd01
    reader, ent = read_rrd(rrd)
    assert len(reader.recordings()) == 1 and len(reader.blueprints()) == 1
    n = len(rec.read("/kinematics/q"))
    # Bones: one static mesh each, one transform per frame.
    for body in ("thorax", "clavicle", "scapula", "humerus"):
        frames, tr = column(ent[f"/shoulder/bones/{body}"], "Transform3D:translation")
        assert len(tr) == n and list(frames) == list(range(n))
        assert len(column(ent[f"/shoulder/bones/{body}/{body}"], "Mesh3D:vertex_positions")[1]) == 1
    # The humerus moves with the arm: its transform changes over the abduction.
    _, tr = column(ent["/shoulder/bones/humerus"], "Transform3D:translation")
    assert np.ptp(np.array([t[0] for t in tr]), axis=0).max() > 0.01
    # Muscles: 33 strips a frame, coloured by activation.
    _, strips = column(ent["/shoulder/muscles"], "LineStrips3D:strips")
    assert len(strips) == n and all(len(s) == 33 for s in strips)
    act = rec.read("/rmr/activation")
    _, colors = column(ent["/shoulder/muscles"], "LineStrips3D:colors")
    k = int(np.nanargmax(act.values.max(axis=0)))
    i = int(np.nanargmax(act.values[:, k]))
    expected = rerun_view.activation_colors(act.values[i])
    packed = (expected[:, 0].astype(np.uint32) << 24) | (expected[:, 1].astype(np.uint32) << 16) | (expected[:, 2].astype(np.uint32) << 8) | 255
    assert list(colors[i]) == packed.tolist()
    # Time series equal the channels.
    for topic, entity in (("/rmr/activation", "/plots/activation"), ("/strain/tendon_strain", "/plots/strain")):
        ch = rec.read(topic)
        for name in RC_ELEMENTS:
            frames, values = column(ent[f"{entity}/{name}"], "Scalars:scalars")
            assert len(values) == len(ch)
            assert np.allclose(np.array([v[0] for v in values], dtype=float), ch.column(name), equal_nan=True)
    q = rec.read("/kinematics/q")
    _, pe = column(ent["/plots/gh_angles/plane_elv"], "Scalars:scalars")
    assert np.allclose([v[0] for v in pe], np.degrees(q.column("plane_elv")))
    # Maps: one image per stored map, the pose marker every frame.
    maps = rec.read("/maps/strain")
    for name in ("max", "Supraspinatus_A"):
        _, images = column(ent[f"/maps/{name}/image"], "Image:buffer")
        assert len(images) == len(maps)
        _, pose = column(ent[f"/maps/{name}/pose"], "Points2D:positions")
        assert len(pose) == n
    assert any("map" in e for e in ent) and any("strain" in e for e in ent) and any("activation" in e for e in ent)
    # Events: one per threshold crossing, plus intervals of wrap repair and off-grid poses.
    _, text = column(ent["/events"], "TextLog:text")
    crossings = rec.read("/maps/threshold_crossings")
    assert sum("threshold" in t[0] for t in text) == len(crossings)
    assert any("off" in t[0] or "outside" in t[0] for t in text)  # ABD01 starts with the arm below the grid
    # Two timelines: the recording's time and the frame index.
    timelines = {c for b in ent["/plots/strain/Infraspinatus_I"] for c in b.schema.names if c in ("time", "frame", "log_time", "log_tick")}
    assert timelines == {"time", "frame"}


def test_view_writes_the_file_and_exits(processed_abd01, tmp_path):
    out = tmp_path / "abd01.rrd"
    result = run_cli("view", str(processed_abd01.path), "--save", str(out), "--no-spawn", "--element", "TeresMinor")
    assert result.returncode == 0, result.stderr
    _, ent = read_rrd(out)
    assert "/maps/TeresMinor/image" in ent and "/maps/max/image" in ent
    assert not list(tmp_path.glob(".*partial"))
    assert_one_line_error(run_cli("view", str(processed_abd01.path), "--save", str(tmp_path / "x.rrd"), "--no-spawn",
                                  "--element", "Deltoid"), "option --element", "Deltoid")
    assert not (tmp_path / "x.rrd").exists()
    assert_one_line_error(run_cli("view", str(tmp_path / "missing.mcap"), "--no-spawn"), "missing.mcap")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _bone_pixels(rgb: np.ndarray) -> int:
    r, g, b = (rgb[..., k].astype(int) for k in range(3))
    return int(((r > 110) & (r - b > 12) & (r - b < 70) & (g - b > 4) & (abs(r - g) < 30)).sum())


@pytest.mark.skipif(not (shutil.which("chromium") and shutil.which("chromedriver")),
                    reason="needs Debian's chromium and chromium-driver (.ci/run installs them)")
def test_web_viewer_shows_bones_and_maps_in_headless_chromium(rrd):
    from PIL import Image
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    web, grpc = _free_port(), _free_port()
    server = subprocess.Popen([sys.executable, "-m", "pipeline", "view", str(rrd.with_suffix(".mcap")), "--web",
                               "--web-port", str(web), "--grpc-port", str(grpc), "--save", str(rrd)],
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    driver = None
    OUTPUT.mkdir(parents=True, exist_ok=True)
    shot = OUTPUT / "viewer-ABD01.png"
    try:
        deadline = time.time() + 120
        while True:
            try:
                urllib.request.urlopen(f"http://127.0.0.1:{web}/", timeout=2)
                break
            except OSError:
                assert server.poll() is None, server.stderr.read()
                assert time.time() < deadline, "the web viewer did not come up"
                time.sleep(0.5)
        options = webdriver.ChromeOptions()
        options.binary_location = shutil.which("chromium")
        for flag in ("--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking", "--no-first-run",
                     f"--user-data-dir={tempfile.mkdtemp(prefix='chromium-')}", "--window-size=1600,1000"):
            options.add_argument(flag)
        driver = webdriver.Chrome(service=Service(shutil.which("chromedriver")), options=options)
        driver.get(f"http://127.0.0.1:{web}/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A{grpc}%2Fproxy")
        # The viewer streams the recording from its gRPC server: for the first seconds the views
        # are empty (the empty 3-D view of an early screenshot). Wait until the 3-D view shows
        # bone and the map has colour, then until two screenshots agree (loading finished).
        t0, bones, maps, previous, polls = time.time(), 0, 0, None, []
        while time.time() < deadline + 60:
            time.sleep(2)
            driver.save_screenshot(str(shot))
            rgb = np.asarray(Image.open(shot).convert("RGB"))
            h, w = rgb.shape[:2]
            view3d = rgb[int(0.06 * h):int(0.95 * h), :int(0.42 * w)]
            map_view = rgb[int(0.08 * h):int(0.62 * h), int(0.78 * w):]
            bones = _bone_pixels(view3d)
            maps = len(np.unique(map_view.reshape(-1, 3) // 8, axis=0))
            settled = previous is not None and np.mean(np.abs(rgb.astype(int) - previous) > 8) < 0.002
            polls.append({"s": round(time.time() - t0, 1), "bone_pixels": bones, "map_colours": maps, "settled": bool(settled)})
            if bones > 5000 and maps > 30 and settled:
                break
            previous = rgb.astype(int)
        (OUTPUT / "viewer-ABD01.json").write_text(json.dumps(polls, indent=1))
        assert bones > 5000, f"3-D view shows {bones} bone pixels; screenshot {shot}"
        assert maps > 30, f"map view has {maps} colours; screenshot {shot}"
    finally:
        if driver is not None:
            driver.quit()
        server.terminate()
        server.wait(timeout=20)


def test_robot_interaction_force_is_drawn_at_the_elbow_perpendicular_to_the_humerus(processed_abd01, tmp_path):
    from pipeline.channel import Channel
    from pipeline.recording import Provenance, Recording, append

    path = tmp_path / "robot.mcap"
    path.write_bytes(processed_abd01.path.read_bytes())
    rec = Recording.open(path)
    q = rec.read("/kinematics/q")
    n = len(q)
    wrench = np.column_stack([np.full(n, 20.0), np.linspace(-10, 10, n), np.zeros(n)])  # N, N, N m
    rec = append(rec, [Channel("/forces/elbow_wrench", "pipeline.ElbowWrench", ("force_y", "force_z", "torque_x"),
                               ("N", "N", "N m"), q.log_time_ns, wrench)],
                 Provenance("forces.test", "1", {}, "0" * 16, {}, {}))
    summary = rerun_view.write_rrd(rec, tmp_path / "robot.rrd")
    _, ent = read_rrd(summary.rrd)
    _, origins = column(ent["/shoulder/elbow_force"], "Arrows3D:origins")
    _, vectors = column(ent["/shoulder/elbow_force"], "Arrows3D:vectors")
    assert len(vectors) == n
    v = np.array([x[0] for x in vectors]) / (rerun_view.ELBOW_MM_PER_N / 1000)
    assert np.allclose(np.linalg.norm(v, axis=1), np.hypot(wrench[:, 0], wrench[:, 1]), rtol=1e-4)
    # Perpendicular to the humerus: the arrow has no component along elbow -> humerus bones' GH.
    _, tr = column(ent["/shoulder/bones/humerus"], "Transform3D:translation")
    _, rot = column(ent["/shoulder/bones/humerus"], "Transform3D:mat3x3")
    elbow = np.array([x[0] for x in origins])
    humerus_origin = np.array([t[0] for t in tr])  # the GH joint centre is the humerus origin in this model
    axis = (humerus_origin - elbow) / np.linalg.norm(humerus_origin - elbow, axis=1, keepdims=True)
    assert np.abs(np.sum(v * axis, axis=1)).max() < 0.05 * np.linalg.norm(v, axis=1).max()
