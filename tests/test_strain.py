"""Stages strain and maps: values against OpenSim's own equilibrium, the slack rule, and the
maps' agreement with the frame's strain."""

import json

import numpy as np
import pytest

from pipeline import catalogue
from pipeline.models import data, model, strain_tables
from pipeline.runner import run as runner
from pipeline.recording import Provenance, Recording, create
from stages import maps as maps_stage
from stages import strain as strain_stage


MODEL = "model/TSM_subject_noWeight.osim"


@pytest.fixture(scope="module")
def abd01(processed_abd01):
    return processed_abd01


def _synthetic(path, gh_deg, activation, rate_hz=100.0):
    """A recording with just the strain stage's inputs: the girdle at the model's defaults."""
    info = model.info(data.path(MODEL))
    mdl, state = model.load(data.path(MODEL))
    cs = mdl.getCoordinateSet()
    default = np.array([cs.get(i).getDefaultValue() for i in range(cs.getSize())])
    n = len(gh_deg)
    q = np.tile(default, (n, 1))
    for c, name in enumerate(strain_tables.GH_COORDINATES):
        q[:, info.coordinates.index(name)] = np.radians(gh_deg[:, c])
    a = np.full((n, len(info.muscles)), 0.02)
    for e, name in enumerate(strain_tables.RC_ELEMENTS):
        a[:, info.muscles.index(name)] = activation[:, e]
    t = np.round(np.arange(n) / rate_hz * 1e9).astype(np.int64)
    channels = [
        catalogue.Q.channel(t, q, {"sample_rate_hz": f"{rate_hz:g}"}, names=info.coordinates,
                            units=info.coordinate_units()),
        catalogue.ACTIVATION.channel(t, a, names=info.muscles),
    ]
    meta = {"recording": {"dataset": "test", "trial": "synthetic", "model_file": MODEL,
                          "model_sha256": model.sha256_file(data.path(MODEL))}}
    return create(path, channels, meta, Provenance("ingest.test", "1", {}, "0" * 16, {}, {}))


@pytest.mark.slow
def test_abd01_writes_strain_and_map_channels(abd01):
    for topic in strain_stage.STAGE.writes + maps_stage.STAGE.writes:
        assert topic in abd01, topic
    strain = abd01.read(catalogue.TENDON_STRAIN.topic)
    passive = abd01.read(catalogue.PASSIVE_STRAIN.topic)
    assert strain.names == strain_tables.RC_ELEMENTS and len(strain) == len(abd01.read(catalogue.Q.topic))
    # Activation only adds tendon load: active strain >= passive strain, and it is not all zero.
    assert (strain.values >= passive.values - 1e-9).all()
    assert strain.values.max() > 0.5
    maps = abd01.read(catalogue.MAP_STRAIN.topic)
    assert maps.values.shape[1:] == (9, 46, 37)
    assert 8 <= len(maps) / abd01.read(catalogue.Q.topic).time[-1] <= 22  # about 20 maps a second
    assert np.allclose(maps.values[:, -1], maps.values[:, :-1].max(axis=1))
    assert abd01.path.stat().st_size < 50e6


def test_abd01_strain_equals_opensim_equilibrium_at_sampled_frames(abd01, tmp_path):
    """With OpenSim's own paths the stage must reproduce OpenSim's full-model equilibrium at the
    frame's pose and activation; the repaired paths agree wherever no repair is in use."""
    path = tmp_path / "abd01.mcap"
    path.write_bytes(abd01.path.read_bytes())
    stage = strain_stage.STAGE.with_overrides({"path_model": "opensim"})
    rec = runner.run_stage(Recording.open(path), stage)
    q, act = rec.read(catalogue.Q.topic), rec.read(catalogue.ACTIVATION.topic)
    rows = np.linspace(0, len(q) - 1, 25).astype(int)
    gh = np.degrees(q.values[rows][:, [q.names.index(c) for c in strain_tables.GH_COORDINATES]])
    a = act.values[rows][:, [act.names.index(n) for n in strain_tables.RC_ELEMENTS]]
    direct = np.maximum(strain_tables.full_model_strain(data.path(MODEL), gh, a), 0.0)
    assert np.abs(rec.read(catalogue.TENDON_STRAIN.topic).values[rows] - direct).max() < 1e-6
    repaired = abd01.read(catalogue.TENDON_STRAIN.topic).values[rows]
    unrepaired = np.abs(abd01.read(catalogue.PATH_REPAIR.topic).values[rows]) < 0.2  # mm
    assert unrepaired.mean() > 0.8
    assert np.abs(repaired - direct)[unrepaired].max() < 0.05  # percentage points


def test_slack_tendons_show_zero_and_are_marked(tmp_path):
    # TeresMinor and Infraspinatus_I are slack with the arm low, externally rotated.
    gh = np.array([[16.0, 8.0, -70.0], [16.0, 8.0, -70.0], [60.0, 90.0, 0.0]])
    a = np.array([[0.01] * 8, [0.05] * 8, [0.3] * 8])
    rec = runner.run_stage(_synthetic(tmp_path / "s.mcap", gh, a), strain_stage.STAGE)
    strain, slack = rec.read(catalogue.TENDON_STRAIN.topic), rec.read(catalogue.SLACK.topic)
    tmin = strain_tables.RC_ELEMENTS.index("TeresMinor")
    assert slack.values[0, tmin] == 1 and strain.values[0, tmin] == 0.0
    raw = strain_tables.full_model_strain(data.path(MODEL), gh[:1], a[:1])[0]
    assert raw[tmin] < -1.0  # OpenSim's tendon is really shorter than its slack length there
    assert ((slack.values == 1) == (np.vstack([strain_tables.full_model_strain(data.path(MODEL), gh, a)]) < 0)).all()
    assert (strain.values[slack.values == 1] == 0).all() and (strain.values[slack.values == 0] > 0).all()


def test_map_value_at_the_pose_is_the_frames_strain(tmp_path):
    """At grid poses and grid activations the map shown under the current pose has the frame's
    own strain (max over elements), and threshold crossings are events."""
    tables, _, _ = strain_tables.load_or_build(data.path(MODEL))
    rng = np.random.default_rng(5)
    n = 40
    gh = np.column_stack([rng.choice(tables.pe[5:40], n), rng.choice(tables.se[3:30], n), rng.choice(tables.ar[5:40], n)])
    a = np.repeat(rng.choice(tables.activations[2:120], n)[:, None], 8, axis=1)
    rec = runner.run_stage(_synthetic(tmp_path / "m.mcap", gh, a), strain_stage.STAGE)
    rec = runner.run_stage(rec, runner.apply_overrides([maps_stage.STAGE], ["maps.cadence_hz=0", "safety.threshold_pct=2"])[0])
    strain = rec.read(catalogue.TENDON_STRAIN.topic).values
    pose = rec.read(catalogue.MAP_POSE.topic)
    assert np.abs(pose.column("map_strain_max") - strain.max(axis=1)).max() < 0.02
    maps = rec.read(catalogue.MAP_STRAIN.topic)
    assert len(maps) == n
    i, j = (np.searchsorted(tables.pe, gh[:, 0]), np.searchsorted(tables.se, gh[:, 1]))
    assert np.abs(maps.values[np.arange(n), :-1, i, j] - strain).max() < 0.02
    unsafe = rec.read(catalogue.MAP_UNSAFE.topic).values[np.arange(n), 0, i, j].astype(int)
    assert ((unsafe > 0) == (strain > 2.0 + 0.02).any(axis=1))[np.abs(strain - 2.0).min(axis=1) > 0.02].all()
    events = rec.read(catalogue.THRESHOLD_CROSSINGS.topic)
    over = strain > 2.0
    expected = int(over[0].sum() + np.abs(np.diff(over.astype(int), axis=0)).sum())
    assert len(events) == expected > 0
    assert set(events.column("direction")) <= {-1.0, 1.0}
