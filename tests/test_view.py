"""Rerun views: the .rrd read back with rerun's own reader, and the web viewer in a real browser."""

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
import urllib.request
from collections import Counter, defaultdict
from pathlib import Path

import numpy as np
import pytest

from pipeline.runner import run as runner
from pipeline.errors import PipelineError
from pipeline.models.strain_tables import RC_ELEMENTS
from pipeline.views import offline as sink, style
from pipeline.views.batch import BATCH_TOPICS, FRAME_TOPICS
from pipeline.views.style import MAP_SCALE_PCT
from pipeline.views.live import LiveView

from conftest import assert_one_line_error, run_cli
from pipeline import catalogue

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
    path = sink.default_rrd_path(processed_abd01.path)
    assert path.exists()  # `pipeline run` writes it as its last step
    return path


@pytest.mark.slow
def test_rrd_has_the_entities_with_the_recordings_values(processed_abd01, rrd):
    rec = processed_abd01
    reader, ent = read_rrd(rrd)
    assert len(reader.recordings()) == 1 and len(reader.blueprints()) == 1
    n = len(rec.read(catalogue.Q.topic))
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
    act = rec.read(catalogue.ACTIVATION.topic)
    _, colors = column(ent["/shoulder/muscles"], "LineStrips3D:colors")
    k = int(np.nanargmax(act.values.max(axis=0)))
    i = int(np.nanargmax(act.values[:, k]))
    expected = style.activation_colors(act.values[i])
    packed = (expected[:, 0].astype(np.uint32) << 24) | (expected[:, 1].astype(np.uint32) << 16) | (expected[:, 2].astype(np.uint32) << 8) | 255
    assert list(colors[i]) == packed.tolist()
    # Time series equal the channels.
    for topic, entity in ((catalogue.ACTIVATION.topic, "/plots/activation"), (catalogue.TENDON_STRAIN.topic, "/plots/strain")):
        ch = rec.read(topic)
        for name in RC_ELEMENTS:
            frames, values = column(ent[f"{entity}/{name}"], "Scalars:scalars")
            assert len(values) == len(ch)
            assert np.allclose(np.array([v[0] for v in values], dtype=float), ch.column(name), equal_nan=True)
    q = rec.read(catalogue.Q.topic)
    _, pe = column(ent["/plots/gh_angles/plane_elv"], "Scalars:scalars")
    assert np.allclose([v[0] for v in pe], np.degrees(q.column("plane_elv")))
    # Maps: one image per stored map, the pose marker every frame.
    maps = rec.read(catalogue.MAP_STRAIN.topic)
    for name in ("max", "Supraspinatus_A"):
        _, images = column(ent[f"/maps/{name}/image"], "Image:buffer")
        assert len(images) == len(maps)
        _, pose = column(ent[f"/maps/{name}/pose"], "Points2D:positions")
        assert len(pose) == n
    assert any("map" in e for e in ent) and any("strain" in e for e in ent) and any("activation" in e for e in ent)
    # Events: one per threshold crossing, plus intervals of wrap repair and off-grid poses.
    _, text = column(ent["/events"], "TextLog:text")
    crossings = rec.read(catalogue.THRESHOLD_CROSSINGS.topic)
    assert sum("threshold" in t[0] for t in text) == len(crossings)
    assert any("off" in t[0] or "outside" in t[0] for t in text)  # ABD01 starts with the arm below the grid
    # Two timelines: the recording's time and the frame index.
    timelines = {c for b in ent["/plots/strain/Infraspinatus_I"] for c in b.schema.names if c in ("time", "frame", "log_time", "log_tick")}
    assert timelines == {"time", "frame"}


def _origins(container) -> list:
    out = []
    for c in container.contents:
        out += _origins(c) if hasattr(c, "contents") and not hasattr(c, "origin") else [str(c.origin)]
    return out


def test_the_physiotherapists_layout_comes_first_and_the_engineers_keeps_every_panel():
    bp = style.blueprint("Supraspinatus_A")
    tabs = bp.root_container
    assert type(tabs).__name__ == "Tabs" and tabs.active_tab == 0
    clinician, engineer = tabs.contents
    assert (clinician.name, engineer.name) == ("for the physiotherapist", "for the engineer")
    assert _origins(clinician) == ["/shoulder", "/recording", "/plots/strain", "/plots/force", "/maps/Supraspinatus_A",
                                   "/maps/legend", "/events"]
    assert {"/plots/solver", "/plots/gh_cone", "/plots/activation", "/maps/max"} <= set(_origins(engineer))
    assert not {"/plots/solver", "/plots/gh_cone"} & set(_origins(clinician))


def test_the_strain_axis_is_fixed_to_the_sessions_peak_and_thresholds_before_any_data():
    from pipeline.views.offline import strain_axis_top

    assert strain_axis_top(1.81, [5.0] * 8) == 5.5  # ABD01: the 5 % line in sight, with room above
    assert strain_axis_top(1.81, []) == 2.0 and strain_axis_top(3.1, [0.8, 1.0]) == 3.5
    assert strain_axis_top(None, []) is None
    bp = style.blueprint("max", None, (), 2.0)
    clinician, engineer = bp.root_container.contents
    views = [v for tab in (clinician, engineer) for v in _views(tab) if str(v.origin) == "/plots/strain"]
    assert len(views) == 2
    for v in views:
        assert v.properties["ScalarAxis"].range.as_arrow_array().to_pylist() == [[0.0, 2.0]]
    free = style.blueprint("max")
    assert all("ScalarAxis" not in v.properties for tab in free.root_container.contents for v in _views(tab)
               if str(v.origin) == "/plots/strain")


def _views(container) -> list:
    out = []
    for c in container.contents:
        out += _views(c) if hasattr(c, "contents") and not hasattr(c, "origin") else [c]
    return out


def test_thresholds_are_one_line_per_value_and_say_whose():
    from pipeline.views.batch import threshold_groups

    assert threshold_groups([5.0] * 8) == [(5.0, "every element")]
    assert threshold_groups([1.0] * 6 + [0.8, 1.0]) == [(1.0, "the others"), (0.8, "Supraspinatus A")]
    assert threshold_groups([]) == []


def test_the_unsafe_zones_edge_is_drawn_white_around_the_cells_over():
    from pipeline.views.map_canvas import _outline, unsafe_zone
    from pipeline.views.style import MAP_UPSCALE as U

    maps = np.zeros((1, 9, 6, 5))  # one map: 8 elements and the max, 6 x 5 nodes
    maps[0, 2, 2:4, 1:3] = 3.0  # element 2 over its 2 % in a 2 x 2 block
    maps[0, 8] = maps[0, :8].max(axis=0)
    thresholds = [5.0, 5.0, 2.0, 5.0, 5.0, 5.0, 5.0, 5.0]
    assert unsafe_zone(maps, 8, thresholds)[0].sum() == 4 and unsafe_zone(maps, 0, thresholds)[0].sum() == 0
    assert unsafe_zone(maps, 8, thresholds[:3]) is None
    unsafe = unsafe_zone(maps, 2, thresholds)
    rgb = np.zeros((1, 6 * U, 5 * U, 3), dtype=np.uint8)
    _outline(rgb, unsafe)
    white = (rgb[0] == 255).all(axis=-1)
    # The block's cells span rows 2U..4U and columns U..3U: its edge is white, its inside and the
    # far cells are not.
    assert white[2 * U, U + 1] and white[4 * U - 1, 2 * U] and white[2 * U + 1, U] and white[3 * U, 3 * U - 1]
    assert white[2 * U - 1, U + 1] and white[4 * U, 2 * U]  # the neighbours' side of the edge too
    assert not white[3 * U - 1, 2 * U] and not white[0, 0] and not white[-1, -1]
    assert white.sum() < 0.3 * white.size


def test_a_framed_map_has_its_cells_where_its_axes_say_and_the_pose_on_its_cell():
    from pipeline.views.map_canvas import MapCanvas
    from pipeline.views.style import MAP_UPSCALE as U, viridis_rgb

    pe, se = np.arange(-20.0, 161.0, 4.0), np.arange(0.0, 145.0, 4.0)  # the strain tables' grid
    maps = np.zeros((2, len(pe), len(se)))
    i, j = int(np.searchsorted(pe, 60.0)), int(np.searchsorted(se, 100.0))
    maps[1, i, j] = 6.0  # one hot node at (60, 100) deg on the second map
    canvas = MapCanvas(pe, se)
    images = canvas.images(maps, 6.0)
    assert images.shape == (2, canvas.height, canvas.width, 3) and images.dtype == np.uint8
    x, y = canvas.pixels(np.array([60.0]), np.array([100.0]))[0]
    hot, cold = viridis_rgb(np.array([6.0]), 6.0)[0], viridis_rgb(np.array([0.0]), 6.0)[0]
    assert (images[1, int(y), int(x)] == hot).all() and (images[0, int(y), int(x)] == cold).all()
    # The neighbouring cells (one node away, U pixels) are cold: the pixel maps to that node only.
    assert (images[1, int(y), int(x) + U] == cold).all() and (images[1, int(y) - U, int(x)] == cold).all()
    # The frame is not map: white margins with dark tick labels (text) left of and below the map.
    left = images[0, :, : int(x) - i * U - U // 2]
    assert (left == 255).all(axis=-1).mean() > 0.6 and (left.sum(axis=-1) < 200).any()
    assert (images[0, -1] == 255).all()  # the bottom row is margin
    # Poses off the grid are clipped to its edge; the marker is drawn over the map.
    edge = canvas.pixels(np.array([-90.0, 400.0]), np.array([-5.0, 170.0]))
    assert np.allclose(edge, canvas.pixels(np.array([-20.0, 160.0]), np.array([0.0, 144.0])))
    marked = images[:1].copy()
    canvas.mark(marked, np.array([[x, y]]))
    assert (marked[0, int(y), int(x)] == (230, 20, 20)).all() and (marked[0, int(y) - 8, int(x)] == 255).all()


@pytest.mark.slow
def test_the_view_has_the_header_the_element_colours_and_the_thresholds(processed_abd01, rrd):
    _, ent = read_rrd(rrd)
    _, text = column(ent["/recording"], "TextDocument:text")
    header = text[0][0]
    for fragment in ("**patient**: not recorded", "**exercise**: ", "ABD01", "**thresholds**: 5 % (every element)",
                     "**robot**: none (motion capture)"):
        assert fragment in header, header
    for k, e in enumerate(RC_ELEMENTS):
        _, colours = column(ent[f"/plots/strain/{e}"], "SeriesLines:colors")
        _, names = column(ent[f"/plots/strain/{e}"], "SeriesLines:names")
        r, g, b = style.ELEMENT_COLOURS[k]
        assert colours[0] == [(r << 24) | (g << 16) | (b << 8) | 255] and names[0] == [e.replace("_", " ")]
    assert len({tuple(c) for c in style.ELEMENT_COLOURS}) == 8
    _, values = column(ent["/plots/strain/threshold_5"], "Scalars:scalars")
    assert {v[0] for v in values} == {5.0}
    assert "/plots/force/magnitude" not in ent  # a motion-capture trial has no interaction force
    _, ring = column(ent["/maps/max/pose_ring"], "Points2D:positions")
    assert len(ring) == len(processed_abd01.read(catalogue.Q.topic))


@pytest.mark.regression  # 8-20 s: make regression, to keep make test under 10 minutes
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
    # Asked again with the same settings, the view is up to date and kept as it is (its digest
    # too); with another element it is written again.
    before = (out.read_bytes(), out.stat().st_mtime_ns)
    again = run_cli("view", str(processed_abd01.path), "--save", str(out), "--no-spawn", "--element", "TeresMinor")
    assert again.returncode == 0 and "up to date" in again.stderr, again.stderr
    assert (out.read_bytes(), out.stat().st_mtime_ns) == before
    other = run_cli("view", str(processed_abd01.path), "--save", str(out), "--no-spawn", "--element", "Supraspinatus_A")
    assert other.returncode == 0 and "wrote" in other.stderr and "/maps/Supraspinatus_A/image" in read_rrd(out)[1]


# --- the view as a sink: its freshness from provenance -----------------------------------------


@pytest.fixture(scope="module")
def pose_recording(tmp_path_factory):
    """A recording with only /kinematics/q (six frames of the model's default pose): all the view
    needs, made in a second without running the stages."""
    from pipeline import catalogue
    from pipeline.models import data, model
    from pipeline.recording import Provenance, create

    model_file = data.path(data.SENTINEL)
    info = model.info(model_file)
    osim_model, state = model.load(model_file)
    coords = osim_model.getCoordinateSet()
    pose = np.array([coords.get(i).getValue(state) for i in range(coords.getSize())])
    q = catalogue.Q.channel(np.arange(6, dtype=np.int64) * 10_000_000, np.tile(pose, (6, 1)), {"sample_rate_hz": "100"},
                            names=info.coordinates, units=info.coordinate_units())
    path = tmp_path_factory.mktemp("pose") / "pose.mcap"
    create(path, [q], {"recording": {"dataset": "test", "trial": "pose", "model_file": data.SENTINEL}},
           Provenance("ingest.test", "1", {}, "0" * 16, {}, {}))
    return path


def test_the_view_is_fresh_by_its_provenance(pose_recording, tmp_path):
    import dataclasses

    from pipeline.store import provenance
    from pipeline.recording import Recording

    rec = Recording.open(pose_recording)
    out = tmp_path / "pose.rrd"
    assert runner.sink_staleness(rec, sink.VIEW, out) == "never written"
    result, summary = runner.run_sink(rec, sink.VIEW, out)
    assert (result.stage, result.status, summary.frames, summary.element) == ("view", "ran", 6, "max")
    prov = provenance.read_sidecar(out)
    assert prov is not None and prov.code_version == sink.VIEW.code_version and prov.params == {"element": None}
    assert prov.inputs[catalogue.Q.topic] == rec.info(catalogue.Q.topic).digest and prov.inputs[catalogue.ACTIVATION.topic] == "absent"
    assert prov.inputs["@resource/model"].startswith("model:")
    assert runner.sink_staleness(rec, sink.VIEW, out) == ""
    # Another element shown is another view; a file altered since is no longer the one written.
    teres = dataclasses.replace(sink.VIEW, params=sink.ViewParams(element="TeresMinor"))
    assert runner.sink_staleness(rec, teres, out) == "parameters changed"
    out.write_bytes(out.read_bytes() + b"\0")
    assert runner.sink_staleness(rec, sink.VIEW, out) == "pose.rrd altered"
    with pytest.raises(PipelineError, match="option --element"):
        sink.ViewParams(element="Deltoid")


REFRESH = """
import json, sys
from pathlib import Path
from rich.progress import Progress
from pipeline.runner import run as runner
from pipeline.cli.view import refresh_view
from pipeline.recording import Recording
from pipeline.views.offline import VIEW, default_rrd_path
path = Path(sys.argv[1])
reason = runner.sink_staleness(Recording.open(path), VIEW, default_rrd_path(path))
with Progress(disable=True) as progress:
    rows = refresh_view(path, [], progress)
print(json.dumps({"reason": reason, "rows": [[r.stage, r.status] for r in rows], "code": VIEW.code_version}))
"""


@pytest.mark.slow
def test_editing_a_module_the_view_imports_makes_it_stale(pose_recording, tmp_path):
    """In a copy of the project (as test_code_version): `pipeline run`'s view step writes the view,
    leaves it fresh the second time, writes it again once a module of the view's import closure
    is edited, and not for an edit of one outside it (live mode's view)."""
    import shutil

    from pipeline.models import data

    root = Path(__file__).resolve().parents[1]
    copy = tmp_path / "project"
    for package in ("pipeline", "stages", "schemas"):
        shutil.copytree(root / package, copy / package, ignore=shutil.ignore_patterns("__pycache__"))
    recording = tmp_path / "pose.mcap"
    shutil.copy(pose_recording, recording)
    env = dict(os.environ, PYTHONPATH=str(copy), PIPELINE_DATA=str(data.root()))

    def refresh() -> dict:
        result = subprocess.run([sys.executable, "-c", REFRESH, str(recording)], cwd=copy, env=env, capture_output=True,
                                text=True, timeout=300)
        assert result.returncode == 0, result.stderr
        return json.loads(result.stdout.strip().splitlines()[-1])

    # The copy really is what runs: its view's code version is this checkout's (read now, not at
    # this session's import: the checkout may have changed since).
    version = subprocess.run([sys.executable, "-c", "from pipeline.views.offline import VIEW; print(VIEW.code_version)"],
                             cwd=root, capture_output=True, text=True, timeout=120)
    first = refresh()
    assert first["code"] == version.stdout.strip(), version.stderr
    assert (first["reason"], first["rows"]) == ("never written", [["view (.rrd)", "ran"]])
    assert refresh()["rows"] == [["view (.rrd)", "fresh"]]
    for edited, stale in (("pipeline/views/live.py", False), ("pipeline/views/scene.py", True)):
        path = copy / edited
        path.write_text(path.read_text() + "\n# an edit\n")
        after = refresh()
        if stale:
            assert after["reason"].startswith("code changed") and after["rows"] == [["view (.rrd)", "ran"]], edited
            assert refresh()["rows"] == [["view (.rrd)", "fresh"]]
        else:
            assert (after["reason"], after["rows"], after["code"]) == ("", [["view (.rrd)", "fresh"]], first["code"]), edited


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _bone_pixels(rgb: np.ndarray) -> int:
    r, g, b = (rgb[..., k].astype(int) for k in range(3))
    return int(((r > 110) & (r - b > 12) & (r - b < 70) & (g - b > 4) & (abs(r - g) < 30)).sum())


NEEDS_CHROMIUM = pytest.mark.skipif(not (shutil.which("chromium") and shutil.which("chromedriver")),
                                    reason="needs Debian's chromium and chromium-driver (.ci/run installs them)")


def _wait_for_http(url: str, server, deadline: float) -> None:
    while True:
        try:
            urllib.request.urlopen(url, timeout=2)
            return
        except OSError:
            assert server.poll() is None, server.stderr.read() if server.stderr else f"exit {server.returncode}"
            assert time.time() < deadline, "the web viewer did not come up"
            time.sleep(0.5)


def _watch_in_chromium(url: str, shot: Path, deadline: float, settle: bool = True):
    """Open the web viewer in headless chromium and screenshot it until the 3-D view shows bone,
    the map has colour and (``settle``) two screenshots agree; (bone pixels, map colours, polls)."""
    from PIL import Image
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    options = webdriver.ChromeOptions()
    options.binary_location = shutil.which("chromium")
    for flag in ("--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking", "--no-first-run",
                 f"--user-data-dir={tempfile.mkdtemp(prefix='chromium-')}", "--window-size=1600,1000"):
        options.add_argument(flag)
    driver = webdriver.Chrome(service=Service(shutil.which("chromedriver")), options=options)
    try:
        driver.get(url)
        # The viewer streams the recording from its gRPC server: for the first seconds the views
        # are empty (the empty 3-D view of an early screenshot). Wait until the 3-D view shows
        # bone and the map has colour, then until two screenshots agree (loading finished).
        t0, bones, maps, previous, polls = time.time(), 0, 0, None, []
        while time.time() < deadline:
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
            if bones > 5000 and maps > 30 and (settled or not settle):
                break
            previous = rgb.astype(int)
        return bones, maps, polls
    finally:
        driver.quit()


def _count(region: np.ndarray, colour, tol: int) -> int:
    return int((np.abs(region.astype(int) - np.array(colour)).max(axis=-1) <= tol).sum())


def _clinicians_tab_on(shot: Path) -> dict:
    """What the physiotherapist's tab shows on a screenshot (1600 px wide), region by region:
    each element's colour and the threshold's in the strain plot, the map's white frame with its
    dark tick labels, the robot arm's grey in the 3-D view, the force plot's line."""
    from PIL import Image

    rgb = np.asarray(Image.open(shot).convert("RGB"))
    h, w = rgb.shape[:2]
    strain = rgb[int(0.25 * h):int(0.78 * h), int(0.43 * w):int(0.76 * w)]
    map_view = rgb[int(0.08 * h):int(0.45 * h), int(0.76 * w):]
    return {"elements": [_count(strain, c, 10) for c in style.ELEMENT_COLOURS],
            "threshold": _count(strain, style.THRESHOLD_COLOUR, 20),
            "map_white": float((map_view == 255).all(axis=-1).mean()), "map_dark": int((map_view.sum(axis=-1) < 150).sum()),
            "arm": _count(rgb[int(0.06 * h):int(0.95 * h), :int(0.42 * w)], (140, 148, 158), 6),
            "force": _count(rgb[int(0.78 * h):int(0.95 * h), int(0.43 * w):int(0.76 * w)], style.FORCE_COLOUR, 15)}


def _screenshot_loaded_view(recording: Path, rrd: Path, name: str) -> dict:
    """Serve `pipeline view --web` to headless Chromium, wait until loading completes, and read
    the screenshot (:func:`_clinicians_tab_on`); the viewer must stop with the command."""
    web, grpc = _free_port(), _free_port()
    server = subprocess.Popen([sys.executable, "-m", "pipeline", "view", str(recording), "--web",
                               "--web-port", str(web), "--grpc-port", str(grpc), "--save", str(rrd)],
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    OUTPUT.mkdir(parents=True, exist_ok=True)
    shot = OUTPUT / f"viewer-{name}.png"
    try:
        deadline = time.time() + 120
        _wait_for_http(f"http://127.0.0.1:{web}/", server, deadline)
        bones, maps, polls = _watch_in_chromium(f"http://127.0.0.1:{web}/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A{grpc}%2Fproxy",
                                                shot, deadline + 60)
        (OUTPUT / f"viewer-{name}.json").write_text(json.dumps(polls, indent=1))
        assert bones > 5000, f"3-D view shows {bones} bone pixels; screenshot {shot}"
        assert maps > 30, f"map view has {maps} colours; screenshot {shot}"
        seen = _clinicians_tab_on(shot)
    finally:
        server.send_signal(signal.SIGINT)  # `pipeline view --web` stops its viewer on Ctrl-C (a SIGTERM would orphan it)
        try:
            server.wait(timeout=20)
        except subprocess.TimeoutExpired:
            server.kill()
            server.wait()
    assert not _rerun_processes_on(grpc), "the web viewer outlived `pipeline view`"
    # Every element's colour (its trace and its legend entry) and the threshold line; the map
    # framed by its axes (white margins, dark tick labels).
    assert min(seen["elements"]) > 100 and seen["threshold"] > 20, (seen, shot)
    assert 0.2 < seen["map_white"] < 0.6 and seen["map_dark"] > 500, (seen, shot)
    return seen


@pytest.mark.alone
@pytest.mark.slow
@NEEDS_CHROMIUM
def test_web_viewer_shows_abd01s_clinicians_tab_in_headless_chromium(rrd):
    seen = _screenshot_loaded_view(rrd.with_suffix(".mcap"), rrd, "ABD01")
    assert seen["arm"] < 50  # no robot in a motion-capture trial


@pytest.fixture(scope="module")
def robot_recording(tmp_path_factory) -> Path:
    """A 4 s simulated abduction (K = 30 N/m), ingested and run (its view written beside it)."""
    from conftest import simulated_session

    _, rec = simulated_session(tmp_path_factory.mktemp("robot-view"), 4.0)
    result = run_cli("run", str(rec))
    assert result.returncode == 0, result.stderr
    return rec


@pytest.mark.alone
@pytest.mark.slow
@NEEDS_CHROMIUM
def test_web_viewer_shows_a_robot_sessions_arm_and_force_in_headless_chromium(robot_recording):
    seen = _screenshot_loaded_view(robot_recording, robot_recording.with_suffix(".rrd"), "robot-session")
    assert seen["arm"] > 2000, seen  # the arm in the 3-D view
    assert seen["force"] > 500, seen  # the interaction force's trace


def _rerun_processes_on(port: int, wait_s: float = 10.0) -> list[int]:
    """Pids of rerun processes still listening for SDKs on `port` (after up to wait_s)."""
    deadline = time.time() + wait_s
    while True:
        found = []
        for proc in Path("/proc").iterdir():
            try:
                args = (proc / "cmdline").read_bytes().split(b"\0")
            except (OSError, ValueError):
                continue
            if any(a.endswith(b"rerun") for a in args[:1]) and b"--port" in args and str(port).encode() in args:
                try:
                    if (proc / "stat").read_text().split()[2] != "Z":
                        found.append(int(proc.name))
                except OSError:
                    pass
        if not found or time.time() > deadline:
            return found
        time.sleep(0.5)


@pytest.mark.slow
def test_robot_interaction_force_is_drawn_at_the_elbow_perpendicular_to_the_humerus(processed_abd01, tmp_path):
    from pipeline.store.channel import Channel
    from pipeline.recording import Provenance, Recording, append

    path = tmp_path / "robot.mcap"
    path.write_bytes(processed_abd01.path.read_bytes())
    rec = Recording.open(path)
    q = rec.read(catalogue.Q.topic)
    n = len(q)
    wrench = np.column_stack([np.full(n, 20.0), np.linspace(-10, 10, n), np.zeros(n)])  # N, N, N m
    rec = append(rec, [Channel(catalogue.ELBOW_WRENCH.topic, "pipeline.ElbowWrench", ("force_y", "force_z", "torque_x"),
                               ("N", "N", "N m"), q.log_time_ns, wrench)],
                 Provenance("forces.test", "1", {}, "0" * 16, {}, {}))
    counted: list[tuple[int, int]] = []
    _, summary = runner.run_sink(rec, sink.VIEW, tmp_path / "robot.rrd", lambda done, total: counted.append((done, total)))
    assert counted[0] == (0, n) and counted[-1] == (n, n)  # the view step counts the frames it logs
    _, ent = read_rrd(summary.rrd)
    _, origins = column(ent["/shoulder/elbow_force"], "Arrows3D:origins")
    _, vectors = column(ent["/shoulder/elbow_force"], "Arrows3D:vectors")
    assert len(vectors) == n
    v = np.array([x[0] for x in vectors]) / (style.ELBOW_MM_PER_N / 1000)
    assert np.allclose(np.linalg.norm(v, axis=1), np.hypot(wrench[:, 0], wrench[:, 1]), rtol=1e-4)
    # Perpendicular to the humerus: the arrow has no component along elbow -> humerus bones' GH.
    _, tr = column(ent["/shoulder/bones/humerus"], "Transform3D:translation")
    _, rot = column(ent["/shoulder/bones/humerus"], "Transform3D:mat3x3")
    elbow = np.array([x[0] for x in origins])
    humerus_origin = np.array([t[0] for t in tr])  # the GH joint centre is the humerus origin in this model
    axis = (humerus_origin - elbow) / np.linalg.norm(humerus_origin - elbow, axis=1, keepdims=True)
    assert np.abs(np.sum(v * axis, axis=1)).max() < 0.05 * np.linalg.norm(v, axis=1).max()


# --- live view: the same recording logged batch by batch --------------------------------------


def _batches(rec, size=None, bounds=None):
    """(first frame, channels) of consecutive batches of `size` frames (or between the frame
    `bounds`), as a live session delivers them: frame-aligned channels cut by rows, the others
    (maps, crossings) by time."""
    from pipeline.store.channel import Channel

    channels = {t: rec.read(t) for t in BATCH_TOPICS if t in rec}
    q = channels[catalogue.Q.topic]

    def rows(c, r):
        return Channel(c.topic, c.schema, c.names, c.units, c.log_time_ns[r], c.values[r], c.attrs)

    bounds = list(bounds) if bounds is not None else list(range(0, len(q), size)) + [len(q)]
    for a, b in zip(bounds[:-1], bounds[1:]):
        lo, hi = q.log_time_ns[a], q.log_time_ns[b - 1]
        batch = {}
        for topic, c in channels.items():
            if topic in FRAME_TOPICS:
                batch[topic] = rows(c, slice(a, b))
            else:
                r = np.nonzero((c.log_time_ns >= lo) & (c.log_time_ns <= hi))[0]
                if len(r):
                    batch[topic] = rows(c, r)
        yield a, batch


def _offline_element(ent) -> str:
    return next(e.split("/")[2] for e in ent if e.startswith("/maps/") and e.endswith("/image") and e != "/maps/max/image")


def _scalars(batches):
    frames, values = column(batches, "Scalars:scalars")
    return list(frames), np.array([v[0] for v in values], dtype=float)


@pytest.mark.regression  # 15-30 s: make regression, to keep make test under 10 minutes
def test_live_view_in_batches_logs_what_the_offline_file_holds(processed_abd01, rrd, tmp_path):
    rec = processed_abd01
    _, off = read_rrd(rrd)
    element = _offline_element(off)
    maps = rec.read(catalogue.MAP_STRAIN.topic)
    out = tmp_path / "live.rrd"
    live = LiveView(rec.recording_metadata, "none", element=element, scene_hz=None, save=out,
                    vmax_pct=MAP_SCALE_PCT)  # the offline file's colour scale
    q = rec.read(catalogue.Q.topic)
    n = len(q)
    # 10 batches, of 1 to 461 frames, some without a map, some ending inside an interval event
    # (ABD01: off the grid at 2.85-3.16 s and from 9.18 s, a wrap repair at 4.85-4.91 s).
    for first, batch in _batches(rec, bounds=[0, 1, 290, 300, 301, 488, 489, 950, 1000, 1001, n]):
        live.log(batch, first)
    live.close()
    assert live.scene_every == 1
    reader, ent = read_rrd(out)
    assert len(reader.recordings()) == 1 and len(reader.blueprints()) == 1
    # The same entities as offline (the events aside, which are found per batch).
    assert set(ent) == set(off)
    # Time series: exactly the channels, one value a frame.
    for topic, entity in ((catalogue.ACTIVATION.topic, "/plots/activation"), (catalogue.TENDON_STRAIN.topic, "/plots/strain")):
        ch = rec.read(topic)
        for name in RC_ELEMENTS:
            frames, values = _scalars(ent[f"{entity}/{name}"])
            assert frames == list(range(n))
            assert np.array_equal(values, ch.column(name), equal_nan=True)
    frames, pe = _scalars(ent["/plots/gh_angles/plane_elv"])
    assert frames == list(range(n)) and np.array_equal(pe, np.degrees(q.column("plane_elv")))
    # Maps: the offline file's images (same frames, same pixels) and pose markers.
    for name in ("max", element):
        live_frames, live_images = column(ent[f"/maps/{name}/image"], "Image:buffer")
        off_frames, off_images = column(off[f"/maps/{name}/image"], "Image:buffer")
        assert len(live_images) == len(off_images) == len(maps)
        assert list(live_frames) == list(off_frames) and live_images == off_images
        live_frames, live_pose = column(ent[f"/maps/{name}/pose"], "Points2D:positions")
        off_frames, off_pose = column(off[f"/maps/{name}/pose"], "Points2D:positions")
        assert len(live_pose) == len(off_pose) == n and live_pose == off_pose
    # The 3-D scene at every frame, as offline.
    for entity, component in (("/shoulder/bones/humerus", "Transform3D:translation"), ("/shoulder/muscles", "LineStrips3D:strips"),
                              ("/shoulder/gh_force", "Arrows3D:vectors"), ("/shoulder/glenoid_cone", "LineStrips3D:strips")):
        live_frames, live_values = column(ent[entity], component)
        off_frames, off_values = column(off[entity], component)
        assert list(live_frames) == list(off_frames) == list(range(n)) and live_values == off_values, entity
    # Events: the offline ones (an interval spanning batches is logged once, when it ends).
    live_frames, live_text = column(ent["/events"], "TextLog:text")
    off_frames, off_text = column(off["/events"], "TextLog:text")
    assert list(live_frames) == list(off_frames) and live_text == off_text
    assert any("outside" in t[0] for t in live_text)
    timelines = {c for b in ent["/plots/strain/Infraspinatus_I"] for c in b.schema.names if c in ("time", "frame", "log_time", "log_tick")}
    assert timelines == {"time", "frame"}
    # And so every row of every entity is the offline file's.
    assert _rows(ent) == _rows(off)


def _rows(ent) -> Counter:
    """The multiset of (entity, frame, time, component, value digest) of all rows (static: no frame)."""
    import hashlib

    rows = Counter()
    for entity, batches in ent.items():
        if entity == "/__properties":  # the recording's start time
            continue
        for b in batches:
            cols = {n: b.column(n).to_pylist() for n in b.schema.names if n != "rerun.controls.RowId"}
            frames, times = cols.pop("frame", [None] * b.num_rows), cols.pop("time", [None] * b.num_rows)
            for name, values in cols.items():
                for f, t, v in zip(frames, times, values):
                    if v is not None:
                        rows[entity, f, str(t), name, hashlib.sha1(json.dumps(v, default=str).encode()).hexdigest()] += 1
    return rows


@pytest.mark.alone
@pytest.mark.slow
def test_live_view_draws_the_scene_at_scene_hz_from_a_thread_of_its_own(processed_abd01, tmp_path):
    import threading

    rec = processed_abd01
    q = rec.read(catalogue.Q.topic)
    n, rate = len(q), float(q.attrs["sample_rate_hz"])
    out = tmp_path / "live20.rrd"
    live = LiveView(rec.recording_metadata, "none", scene_hz=20.0, save=out)
    batches = list(_batches(rec, 10))
    # The caller's pattern: a thread of its own calls log() with the frames since the last call.
    worker = threading.Thread(target=lambda: [live.log(batch) for _, batch in batches])
    worker.start()
    worker.join()
    live.close()
    every = int(round(rate / 20.0))
    assert live.scene_every == every == 5  # ABD01: 100 Hz
    _, ent = read_rrd(out)
    expected = list(range(0, n, every))
    for entity, component in (("/shoulder/bones/humerus", "Transform3D:translation"), ("/shoulder/bones/scapula", "Transform3D:mat3x3"),
                              ("/shoulder/muscles", "LineStrips3D:strips"), ("/shoulder/gh_force", "Arrows3D:vectors"),
                              ("/shoulder/glenoid_cone", "LineStrips3D:strips")):
        frames, _ = column(ent[entity], component)
        assert list(frames) == expected, entity
    # The numbers and the pose marker stay at every frame.
    frames, values = _scalars(ent["/plots/strain/Supraspinatus_A"])
    assert frames == list(range(n)) and np.array_equal(values, rec.read(catalogue.TENDON_STRAIN.topic).column("Supraspinatus_A"), equal_nan=True)
    frames, _ = column(ent["/maps/max/pose"], "Points2D:positions")
    assert list(frames) == list(range(n))
    # The cost of one batch of 10 frames (the caller logs every ~50 ms).
    wall, cpu = np.array(live.log_seconds) * 1000, np.array(live.log_cpu_seconds) * 1000
    timing = {"batches": len(wall), "frames_per_batch": 10, "scene_every": every,
              "wall_ms_p50": round(float(np.median(wall)), 2), "wall_ms_p90": round(float(np.percentile(wall, 90)), 2),
              "wall_ms_max": round(float(wall.max()), 2), "cpu_ms_p50": round(float(np.median(cpu)), 2),
              "cpu_ms_max": round(float(cpu.max()), 2)}
    OUTPUT.mkdir(parents=True, exist_ok=True)
    (OUTPUT / "live-view-timing.json").write_text(json.dumps(timing, indent=1))
    print("LiveView.log per 10-frame batch:", timing)
    assert timing["wall_ms_p50"] < 50  # well inside the ~50 ms between calls


def test_live_view_rejects_bad_options(processed_abd01):
    from pipeline.errors import PipelineError

    meta = processed_abd01.recording_metadata
    for kwargs, fragment in (({"mode": "window"}, "mode"), ({"mode": "none", "element": "Deltoid"}, "Deltoid"),
                             ({"mode": "none", "vmax_pct": 0.0}, "vmax_pct")):
        with pytest.raises(PipelineError, match=fragment):
            LiveView(meta, **kwargs)


@pytest.mark.alone
@pytest.mark.slow
@NEEDS_CHROMIUM
def test_live_web_view_streams_to_the_browser(processed_abd01):
    rec = processed_abd01
    web, grpc = _free_port(), _free_port()
    live = LiveView(rec.recording_metadata, "web", web_port=web, grpc_port=grpc, quiet=True)
    assert live.url == f"http://127.0.0.1:{web}/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A{grpc}%2Fproxy"
    OUTPUT.mkdir(parents=True, exist_ok=True)
    shot = OUTPUT / "viewer-live-ABD01.png"
    try:
        for first, batch in _batches(rec, 10):  # the proxy keeps the stream for a viewer that comes later
            if first >= 300:  # 3 s: enough to see, and the browser takes its time over many small chunks
                break
            live.log(batch)
        live.stream.flush()
        bones, maps, polls = _watch_in_chromium(live.url, shot, time.time() + 150, settle=False)
        (OUTPUT / "viewer-live-ABD01.json").write_text(json.dumps(polls, indent=1))
        assert bones > 5000, f"3-D view shows {bones} bone pixels; screenshot {shot}"
        assert maps > 30, f"map view has {maps} colours; screenshot {shot}"
    finally:
        live.close()
    assert live.process.poll() is not None and not _rerun_processes_on(grpc)  # close() stops the web server
