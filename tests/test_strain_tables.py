"""Strain tables: the factorised table against OpenSim's own equilibrium in the full model, the
path repair against OpenSim's paths, and the map figure."""

import json

import numpy as np
import pytest

from pipeline.models import data, strain_tables

from conftest import assert_one_line_error, run_cli

MODEL = "model/TSM_subject_noWeight.osim"


@pytest.fixture(scope="module")
def tables(table_cache):
    result = run_cli("maps", "build", "--json", env={"PIPELINE_CACHE": str(table_cache)})
    assert result.returncode == 0, result.stderr
    report = json.loads(result.stdout)
    assert report["poses"] == [46, 37, 48] and report["activations"] == 201
    assert report["megabytes"] < 50
    again = json.loads(run_cli("maps", "build", "--json", env={"PIPELINE_CACHE": str(table_cache)}).stdout)
    assert not again["built"] and again["cache"] == report["cache"]
    return strain_tables.read(report["cache"])


@pytest.mark.slow
@pytest.mark.parametrize("path_model", ["opensim", "repaired"])
def test_table_equals_the_full_model_at_random_grid_points(tables, path_model):
    """Same path model on both sides: OpenSim's paths directly, or the repaired lengths fed to
    OpenSim's equilibrium through the one-muscle sliders."""
    rng = np.random.default_rng(11)
    n = 2000
    i, j, k = (rng.integers(0, len(ax), n) for ax in (tables.pe, tables.se, tables.ar))
    a = tables.activations[rng.integers(0, len(tables.activations), n)]
    poses = np.column_stack([tables.pe[i], tables.se[j], tables.ar[k]])
    lmt = tables.nodes(path_model)[i, j, k].astype(float)
    if path_model == "opensim":
        direct = strain_tables.full_model_strain(data.path(MODEL), poses, a)
    else:
        from pipeline.models import model

        sliders = model.load_rotator_cuff_sliders(data.path(MODEL))
        direct = np.array([strain_tables.equilibrium_strain(sliders, lmt[r], np.full(8, a[r])) for r in range(n)])
    direct = np.maximum(direct, 0.0)
    from_table = np.column_stack([tables.strain_at(e, lmt[:, e], a) for e in range(8)])
    assert np.abs(from_table - direct).max() <= 0.02  # percentage points
    assert direct.max() > 1.0  # the comparison is not of zeros


def test_repair_keeps_opensim_where_it_is_smooth_and_replaces_jumps(tables):
    # The three elements without two wraps in series are never touched.
    for e, name in enumerate(strain_tables.RC_ELEMENTS):
        if name.startswith(("Supraspinatus", "TeresMinor")):
            assert not tables.replaced[..., e].any(), name
            assert np.array_equal(tables.lmt_repaired[..., e], tables.lmt[..., e])
    kept = ~tables.replaced
    assert np.array_equal(tables.lmt_repaired[kept], tables.lmt[kept])
    assert kept.mean() > 0.95
    # A known artefact: Subscapularis_I along shoulder elevation at PE 100, AR -90 jumps onto a
    # branch 35 mm longer between SE 84 and 124 deg (0.25 deg scan); the repair stays on the
    # smooth branch, within a few mm of the lengths either side of the jump.
    e = strain_tables.RC_ELEMENTS.index("Subscapularis_I")
    i, k = list(tables.pe).index(100.0), list(tables.ar).index(-90.0)
    se = tables.se
    line_os, line_rep = tables.lmt[i, :, k, e], tables.lmt_repaired[i, :, k, e]
    inside = (se >= 88) & (se <= 120)
    assert (line_os[inside] - line_rep[inside]).max() > 0.02  # OpenSim's branch is far longer there
    assert np.abs(np.diff(line_rep)).max() < 0.004  # no jump along the repaired line (4 deg steps)


def test_slack_tendons_have_zero_strain_and_maps_compose(tables):
    assert (tables.strain >= 0).all()
    for e, slack in enumerate(tables.slack_length):
        short = tables.lmt_axis[e] < slack  # the tendon alone would be longer than the path
        assert (tables.strain[e][short] == 0).all()
    layer = tables.layer(30.0, np.full(8, 0.3))
    assert layer.shape == (9, 46, 37)
    assert np.array_equal(layer[-1], layer[:-1].max(axis=0))
    # More activation, more tendon strain, at every pose of the layer.
    assert (tables.layer(30.0, np.full(8, 0.8))[:-1] >= layer[:-1] - 1e-6).all()


def test_spline_path_model_is_exact_at_nodes(tables):
    rng = np.random.default_rng(3)
    i, j, k = (rng.integers(0, len(ax), 300) for ax in (tables.pe, tables.se, tables.ar))
    poses = np.column_stack([tables.pe[i], tables.se[j], tables.ar[k]])
    for path_model in ("opensim", "repaired"):
        assert np.abs(tables.lengths(poses, path_model) - tables.nodes(path_model)[i, j, k]).max() < 1e-6


def test_spline_lengths_are_scipys_cubic_spline_between_nodes_and_beyond_the_grid(tables):
    from scipy import ndimage

    rng = np.random.default_rng(8)
    axes = (tables.pe, tables.se, tables.ar)
    # Between nodes, on the edges and up to 15 deg beyond them (the edge value).
    poses = np.column_stack([rng.uniform(ax[0] - 15, ax[-1] + 15, 400) for ax in axes])
    poses[:50, 0] = tables.pe[-1]
    idx = np.stack([(poses[:, d] - ax[0]) / (ax[1] - ax[0]) for d, ax in enumerate(axes)])
    for path_model in ("opensim", "repaired"):
        nodes = tables.nodes(path_model).astype(np.float64)
        # Each element's own spline, filtered and evaluated by scipy ("nearest" beyond the edges:
        # map_coordinates' own prefilter pads the grid first, a different spline near them).
        reference = np.column_stack([
            ndimage.map_coordinates(ndimage.spline_filter(nodes[..., e], order=3, mode="nearest"), idx, order=3,
                                    mode="nearest", prefilter=False) for e in range(nodes.shape[3])])
        ours = tables.lengths(poses, path_model)
        assert np.abs(ours - reference).max() < 1e-12
        assert np.ptp(reference, axis=0).min() > 0.005  # the poses span lengths that differ


@pytest.mark.slow
def test_render_writes_a_labelled_png(tables, table_cache, tmp_path):
    out = tmp_path / "map.png"
    result = run_cli("maps", "render", "--ar", "0", "--activation", "0.3", "--element", "max", "--out", str(out),
                     "--mark", "30,60", env={"PIPELINE_CACHE": str(table_cache)})
    assert result.returncode == 0, result.stderr
    from PIL import Image

    image = np.asarray(Image.open(out).convert("RGB"))
    assert image.shape[0] > 300 and len(np.unique(image.reshape(-1, 3), axis=0)) > 100  # a heat map, not blank
    bad = run_cli("maps", "render", "--ar", "0", "--activation", "0.3", "--element", "Deltoid",
                  env={"PIPELINE_CACHE": str(table_cache)})
    assert_one_line_error(bad, "option --element")


@pytest.mark.slow
@pytest.mark.regression
def test_wrap_census_finds_the_jumps_and_none_after_repair(tables):
    result = run_cli("maps", "wraps", "--json")
    assert result.returncode == 0, result.stderr
    report = json.loads(result.stdout)
    before, after = report["before"], report["after"]
    assert report["lines"] == 224 and report["step_deg"] == 0.25
    for name in ("Infraspinatus_I", "Infraspinatus_S", "Subscapularis_S", "Subscapularis_M", "Subscapularis_I"):
        assert before[name]["steps"] > 50 and before[name]["max_mm"] > 20, name
    for name in ("Supraspinatus_P", "Supraspinatus_A", "TeresMinor"):
        assert before[name]["steps"] == 0 and before[name]["steps_over_0_3mm"] == 0, name
    assert after["unexplained"] == 0
    for name, e in after["elements"].items():
        assert e["max_step_mm"] < 1.0, name
        assert e["within_0_5mm_kept"] > 0.995, name


def test_the_element_order_is_the_catalogues():
    from pipeline import catalogue
    from pipeline.models import model

    assert strain_tables.RC_ELEMENTS == catalogue.RC_ELEMENTS == model.ROTATOR_CUFF
    assert catalogue.MAP_LAYERS == catalogue.RC_ELEMENTS + ("max",)


def test_path_lengths_on_the_shared_strain_model_are_those_of_a_private_copy():
    """OpenSim's wrap objects seed each path from their previous call, kept in the model: the
    lengths on the shared strain model (a state of their own) must still be a function of the
    pose alone, in any order, and equal those of a fresh private model, bit for bit."""
    from pipeline.models import model

    path = data.path(MODEL)
    # A line through a two-wrap artefact (Subscapularis_I, PE 100, AR -90) at 0.25 deg, then random poses.
    line = np.column_stack([np.full(200, 100.0), 70.0 + 0.25 * np.arange(200), np.full(200, -90.0)])
    rng = np.random.default_rng(7)
    poses = np.vstack([line, np.column_stack([rng.uniform(-20, 160, 300), rng.uniform(0, 144, 300),
                                              rng.uniform(-90, 98, 300)])])
    sm = model.load_for_strain(path)
    shared = strain_tables.PathLengths(sm.model, sm.state)
    backwards = shared(poses[::-1])[::-1]
    forwards = shared(poses)
    private = model.load_private(path)  # a copy of its own: the reference, never shared
    fresh = strain_tables.PathLengths(private, private.initSystem())(poses)
    assert np.array_equal(forwards, backwards) and np.array_equal(forwards, fresh)
    # The artefact is in it: a step no smooth path makes in 0.25 deg (at most 0.12 mm, wraps.py).
    assert np.abs(np.diff(forwards[:200, strain_tables.RC_ELEMENTS.index("Subscapularis_I")])).max() > 0.001


def test_processes_asking_for_the_same_tables_at_once_build_them_once(tmp_path, monkeypatch):
    """A study's workers (or a test run's) share one cache: whoever takes the folder's lock first
    builds, the others wait and read what it wrote; a forced build still builds."""
    import threading

    monkeypatch.setenv("PIPELINE_CACHE", str(tmp_path))
    monkeypatch.setattr(strain_tables, "_LOADED", {})  # as separate processes: nothing in memory
    grid = strain_tables.Grid(plane_elv=(0.0, 8.0, 4.0), shoulder_elv=(20.0, 28.0, 4.0), axial_rot=(0.0, 8.0, 4.0),
                              activation_step=0.25)
    builds, real_build = [], strain_tables.build
    monkeypatch.setattr(strain_tables, "build", lambda *a, **k: builds.append(1) or real_build(*a, **k))
    got: list = []

    def ask():
        strain_tables._LOADED.clear()
        got.append(strain_tables.load_or_build(data.path(MODEL), grid))

    threads = [threading.Thread(target=ask) for _ in range(3)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert len(builds) == 1 and sorted(built for _, _, built in got) == [False, False, True]
    assert all(np.array_equal(tables.strain, got[0][0].strain) for tables, _, _ in got)
    assert list(tmp_path.rglob("*")) == [tmp_path / "strain-tables", got[0][1]]  # no lock or partial file left
    strain_tables._LOADED.clear()
    assert strain_tables.load_or_build(data.path(MODEL), grid, force=True)[2] and len(builds) == 2
