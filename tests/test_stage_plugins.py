"""A stage added by a plugin (tests/plugin_effort.py: a kernel, a stage module and its catalogue
entry, nothing else) is in the catalogue, in the registry (``$PIPELINE_STAGES``, worker processes
too), in an offline run and in the Rerun views, offline and live; the .rrd files are read back
with Rerun's own reader."""

from __future__ import annotations

import dataclasses
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest

import stages
from pipeline import catalogue
from pipeline.errors import PipelineError
from pipeline.parallel import processes
from pipeline.views import offline
from pipeline.views.batch import BATCH_TOPICS, log_batch, series_topics

from conftest import cli_error

FRAME_NS = 10_000_000  # 100 Hz


@pytest.fixture
def effort():
    """The plugin, registered for the test; the catalogue as it was after it (other tests in this
    process see the built-in channels only)."""
    saved = dict(catalogue.ALL)
    import plugin_effort

    catalogue.register(plugin_effort.EFFORT)  # again: an earlier test may have taken it out
    yield plugin_effort
    catalogue.ALL.clear()
    catalogue.ALL.update(saved)


def read_rrd(path: Path):
    from rerun.chunk import RrdReader

    reader = RrdReader(path)
    entities = defaultdict(list)
    for chunk in reader.stream():
        entities[chunk.entity_path].append(chunk.to_record_batch())
    return reader, entities


def scalars(batches) -> tuple[list[int], np.ndarray]:
    """(frames, values) of an entity's Scalars, by frame."""
    rows = sorted((f, v[0]) for b in batches if "Scalars:scalars" in b.schema.names
                  for f, v in zip(b.column("frame").to_pylist(), b.column("Scalars:scalars").to_pylist()))
    return [f for f, _ in rows], np.array([v for _, v in rows], dtype=np.float64)


# --- the catalogue ------------------------------------------------------------------------------


def test_a_registered_channel_and_its_live_twin_are_in_the_catalogue(effort):
    spec = effort.EFFORT
    assert catalogue.spec(spec.topic) is spec and spec.view == "series"
    twin = catalogue.spec(catalogue.LIVE_PREFIX + spec.topic)
    assert twin == spec.live and (twin.schema, twin.names, twin.units, twin.clock) == \
        (spec.schema, spec.names, spec.units, spec.clock)
    assert twin.view == ""  # the live view gets live results under their offline topics
    assert catalogue.offline_topic(twin.topic) == spec.topic
    assert catalogue.register(spec) is spec  # the same again: a module imported twice


def test_a_topic_already_known_as_another_channel_is_refused(effort):
    spec = effort.EFFORT
    before = dict(catalogue.ALL)
    with pytest.raises(ValueError, match=f"channel {spec.topic} .* another units"):
        catalogue.register(dataclasses.replace(spec, units="1"))
    with pytest.raises(ValueError, match=f"channel {catalogue.Q.topic} .* another schema"):
        catalogue.register(dataclasses.replace(catalogue.Q, schema="pipeline.Scalars"))
    # A new topic whose live twin is taken (/live/frames is live mode's own channel).
    with pytest.raises(ValueError, match=f"channel {catalogue.LIVE_FRAMES.topic} "):
        catalogue.register(dataclasses.replace(spec, topic=catalogue.LIVE_FRAMES.topic[len(catalogue.LIVE_PREFIX):]))
    assert catalogue.ALL == before  # nothing half-registered


def test_a_spec_says_how_the_view_draws_it():
    assert all(s.view == "" for s in catalogue.ALL.values())  # the built-in ones are drawn specially
    with pytest.raises(ValueError, match="view 'plot'"):
        dataclasses.replace(catalogue.SOLVER, view="plot")
    with pytest.raises(ValueError, match="source channel"):
        dataclasses.replace(catalogue.WRENCH, view="series")
    with pytest.raises(ValueError, match="pipeline.MarkerPositions is no schema of scalars"):
        dataclasses.replace(catalogue.MARKER_RESIDUALS, view="series", schema="pipeline.MarkerPositions")


# --- the registry -------------------------------------------------------------------------------


def test_pipeline_stages_adds_the_plugin_after_the_built_in_stages(effort, monkeypatch):
    built_in = [s.name for s in stages.registry()]
    monkeypatch.setenv(stages.ENV_VAR, " plugin_effort, ")
    assert [s.name for s in stages.registry()] == built_in + ["effort"]
    assert stages.stage("effort") is effort.STAGE


def _stage_names() -> list[str]:
    return [s.name for s in stages.registry()]


@pytest.mark.slow  # a spawned interpreter: over 1.5 s
def test_a_worker_process_has_the_registry_its_parent_has(effort, monkeypatch):
    monkeypatch.setenv(stages.ENV_VAR, "plugin_effort")
    with processes.context().Pool(1) as pool:  # spawned, as the pipeline's helpers are
        assert pool.apply(_stage_names) == _stage_names()
    assert _stage_names()[-1] == "effort"


@pytest.mark.parametrize("value, fragment", [
    ("no_such_plugin", "module 'no_such_plugin' cannot be imported (ModuleNotFoundError: No module named 'no_such_plugin')"),
    ("plugin_effort,json", "module 'json' defines no STAGE"),
    ("stages.rmr", "module 'stages.rmr': stage 'rmr' is already registered (by stages.rmr)"),
])
def test_a_bad_plugin_is_one_line_naming_the_variable_and_the_module(effort, monkeypatch, capsys, value, fragment):
    monkeypatch.setenv(stages.ENV_VAR, value)
    with pytest.raises(PipelineError) as info:
        stages.registry()
    assert str(info.value) == f"${stages.ENV_VAR}: {fragment}"
    assert cli_error(capsys, "stages") == f"error: ${stages.ENV_VAR}: {fragment}"


# --- the views ----------------------------------------------------------------------------------


def test_log_batch_draws_a_series_channel_as_time_series(effort, tmp_path):
    """A batch of only the plugin's channel, starting at frame 10; and an event channel's series
    at the frames of its messages."""
    import rerun as rr

    spec = effort.EFFORT
    events = catalogue.register(dataclasses.replace(spec, topic=spec.topic + "_events", clock="event"))
    n, first = 6, 10
    t = (np.arange(first, first + n) * FRAME_NS).astype(np.int64)
    values = np.column_stack([np.arange(n) * 0.5, np.arange(n) ** 2.0])
    values[2, 1] = np.nan  # a frame without a solution
    frames_ref = catalogue.GH_FORCE.channel(t, np.zeros((n, 5)))  # the batch's clock
    batch = {spec.topic: spec.channel(t, values), events.topic: events.channel(t[[1, 4]], values[[1, 4]]),
             catalogue.GH_FORCE.topic: frames_ref}
    assert series_topics(batch) == [spec.topic, events.topic]
    out = tmp_path / "series.rrd"
    stream = rr.RecordingStream("test", recording_id="series")
    stream.save(out)
    log_batch(stream, batch, first)
    stream.flush()
    stream.disconnect()
    _, ent = read_rrd(out)
    for j, name in enumerate(spec.names):
        frames, got = scalars(ent[f"{spec.topic}/{name}"])
        assert frames == list(range(first, first + n))
        assert np.array_equal(got, values[:, j], equal_nan=True)
        frames, got = scalars(ent[f"{events.topic}/{name}"])
        assert frames == [first + 1, first + 4] and np.array_equal(got, values[[1, 4], j])


def test_a_channel_not_registered_as_a_series_is_not_drawn(effort):
    assert series_topics([catalogue.Q.topic, catalogue.QD.topic, effort.EFFORT.live.topic, "/not/known"]) == []
    assert not set(series_topics(catalogue.ALL)) & set(BATCH_TOPICS)


@pytest.fixture(scope="module")
def activation_recording(tmp_path_factory):
    """Six frames of the model's default pose with every muscle at 0.1: what the plugin reads
    and the view draws, made without running the stages."""
    from pipeline.models import data, model
    from pipeline.recording import Provenance, create

    model_file = data.path(data.SENTINEL)
    info = model.info(model_file)
    osim_model, state = model.load(model_file)
    coords = osim_model.getCoordinateSet()
    pose = np.array([coords.get(i).getValue(state) for i in range(coords.getSize())])
    t = np.arange(6, dtype=np.int64) * FRAME_NS
    rate = {"sample_rate_hz": "100"}
    q = catalogue.Q.channel(t, np.tile(pose, (6, 1)), rate, names=info.coordinates, units=info.coordinate_units())
    act = catalogue.ACTIVATION.channel(t, np.full((6, len(info.muscles)), 0.1), rate, names=info.muscles)
    path = tmp_path_factory.mktemp("effort") / "effort.mcap"
    create(path, [q, act], {"recording": {"dataset": "test", "trial": "effort", "model_file": data.SENTINEL}},
           Provenance("ingest.test", "1", {}, "0" * 16, {}, {}))
    return path


def test_the_plugin_runs_offline_and_its_series_is_in_the_view(effort, activation_recording, tmp_path, monkeypatch):
    """The registry's plugin stage in a run, then the run's view step: the series drawn, its plot
    in the layout, the view fresh by its provenance; without the plugin, stale."""
    import shutil

    from pipeline.recording import Recording
    from pipeline.runner import run as runner
    from pipeline.store import provenance

    path = tmp_path / "effort.mcap"
    shutil.copy(activation_recording, path)
    monkeypatch.setenv(stages.ENV_VAR, "plugin_effort")
    spec = effort.EFFORT
    results = runner.run(path, [stages.stage("effort")])
    assert [(r.stage, r.status) for r in results] == [("effort", "ran")]
    rec = Recording.open(path)
    n = len(rec.read(catalogue.Q.topic))
    assert np.allclose(rec.read(spec.topic).values, [[3.3, 0.33]] * n)  # 33 muscles at 0.1
    # VIEW is the built-in channels' view; the plugin's series is read by the view as it is now.
    assert spec.topic not in offline.VIEW.inputs and spec.topic in offline.view_sink().inputs
    result = offline.refresh(path)
    assert result is not None and result.status == "ran"
    out = offline.default_rrd_path(path)
    reader, ent = read_rrd(out)
    for j, name in enumerate(spec.names):
        frames, got = scalars(ent[f"{spec.topic}/{name}"])
        assert frames == list(range(n)) and np.allclose(got, rec.read(spec.topic).values[:, j])
    origins = [row.get("ViewBlueprint:space_origin") for chunk in reader.stream(store=reader.blueprints()[0])
               for row in chunk.to_record_batch().to_pylist()]
    assert [spec.topic] in origins, "no plot of the series in the layout"
    prov = provenance.read_sidecar(out)
    assert prov is not None and prov.inputs[spec.topic] == rec.info(spec.topic).digest
    assert offline.refresh(path).status == "fresh"
    # Without the plugin the view would not draw the channel: the file is no longer that view.
    catalogue.ALL.pop(spec.topic)
    assert runner.sink_staleness(Recording.open(path), offline.view_sink(), out) == f"input changed: {spec.topic}"


def test_the_live_view_draws_the_series_of_its_batches(effort, activation_recording, tmp_path):
    from pipeline.recording import Recording
    from pipeline.views.live import LiveView

    rec = Recording.open(activation_recording)
    q = rec.read(catalogue.Q.topic)
    spec = effort.EFFORT
    total = spec.channel(q.log_time_ns, effort.total_effort(rec.read(catalogue.ACTIVATION.topic).values))
    out = tmp_path / "live.rrd"
    live = LiveView(rec.recording_metadata, "none", scene_hz=None, save=out)
    for rows in (slice(0, 2), slice(2, 6)):  # two batches, frames counted by the kinematics
        live.log({catalogue.Q.topic: _rows(q, rows), spec.topic: _rows(total, rows)})
    live.close()
    _, ent = read_rrd(out)
    frames, got = scalars(ent[f"{spec.topic}/sum"])
    assert frames == list(range(len(q))) and np.allclose(got, total.column("sum"))


def _rows(c, rows: slice):
    from pipeline.store.channel import Channel

    return Channel(c.topic, c.schema, c.names, c.units, c.log_time_ns[rows], c.values[rows], c.attrs)


# --- live -----------------------------------------------------------------------------------------


@pytest.mark.slow  # a simulated session, a live replay and an offline run: about a minute
def test_the_plugin_runs_live_after_the_muscle_solve_and_offline_on_the_same_recording(effort, tmp_path, monkeypatch):
    """Written as kernel, stage and catalogue entry only, the plugin's live step runs in the frame
    loop after the muscle solve (its phase in the frame's account); its channel is recorded under
    /live with the kernel's values of each frame's activations and drawn by the live view; the
    offline run of the same recording computes the offline channel beside it."""
    from conftest import simulated_session
    from pipeline.live.engine import LiveParams
    from pipeline.live.main import run_live
    from pipeline.recording import Recording
    from pipeline.runner import run as runner

    folder = tmp_path / "session"
    folder.mkdir()
    bag, _ = simulated_session(folder, 3.0)
    monkeypatch.setenv(stages.ENV_VAR, "plugin_effort")
    out, view = tmp_path / "live.mcap", tmp_path / "live.rrd"
    every_frame = LiveParams(max_lag_ms=1e9, queue_frames=100_000)
    summary = run_live(f"replay:{bag}", record=out, rate=2.0, live=every_frame, save_view=view)
    assert summary.frames == 301 and summary.skipped == 0, summary.as_dict()
    phases = list(summary.typical_phases_ms)
    assert phases[phases.index("solve"):] == ["solve", "strain", "effort"]
    spec = effort.EFFORT
    rec = Recording.open(out)
    live_act, live_effort = rec.read(catalogue.ACTIVATION.live.topic), rec.read(spec.live.topic)
    assert len(live_effort) == summary.frames and np.array_equal(live_effort.log_time_ns, live_act.log_time_ns)
    assert np.array_equal(live_effort.values, effort.total_effort(live_act.values))
    assert live_effort.names == spec.names and live_effort.attrs["sample_rate_hz"] == "100"
    assert np.isfinite(live_effort.values).all() and live_effort.column("sum").min() > 0
    # The live view (fed under the offline topics) draws it at the frames it was given, in a plot
    # of its own (the recorder, which imports no stage but the maps, was told the entry).
    reader, ent = read_rrd(view)
    frames, got = scalars(ent[f"{spec.topic}/sum"])
    assert len(frames) > summary.frames // 2 and np.array_equal(got, live_effort.column("sum")[frames])
    origins = [row.get("ViewBlueprint:space_origin") for chunk in reader.stream(store=reader.blueprints()[0])
               for row in chunk.to_record_batch().to_pylist()]
    assert [spec.topic] in origins, "no plot of the series in the live view's layout"
    # Offline, the registry with the plugin: its stage after rmr, beside the live result.
    results = runner.run(out, runner.apply_overrides(stages.registry(), ["kinematics.method=kalman",
                                                                           "forces.method=kalman"]))
    assert [r.stage for r in results].index("effort") > [r.stage for r in results].index("rmr")
    rec = Recording.open(out)
    off_act, off_effort = rec.read(catalogue.ACTIVATION.topic), rec.read(spec.topic)
    assert np.array_equal(off_effort.values, effort.total_effort(off_act.values))
    # Live solves at the matrices' predicted pose: the same effort within the activations' difference.
    assert np.abs(off_effort.column("sum") - live_effort.column("sum")).max() < 0.05
