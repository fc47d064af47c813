"""The Rerun view written window by window: the same file as one batch, read in bounded windows."""

import dataclasses
import time

import numpy as np
import pytest

from pipeline.runner import run as runner
from pipeline.models.strain_tables import RC_ELEMENTS
from pipeline.views import sampler as scene_sampler
from pipeline.views import offline as sink, style
from pipeline.views.batch import FRAME_TOPICS

from test_view import _rows, column, read_rrd
from pipeline import catalogue


class _Reads(runner.Decoded):
    """The runner's reader with no budget (every read is one of the recording), logging the reads
    (topic, start, end, messages): what the view asks of the store. The view sees the recording
    only through its SinkContext, which reads through this."""

    def __init__(self):
        super().__init__(budget_bytes=0)
        self.reads = []

    def read(self, rec, topic, start_ns=None, end_ns=None):
        c = super().read(rec, topic, start_ns, end_ns)
        self.reads.append((topic, start_ns, end_ns, len(c)))
        return c


def _write(monkeypatch, rec, out, window_s, workers=sink.MAX_SCENE_WORKERS, element=None):
    monkeypatch.setattr(sink, "WINDOW_S", window_s)
    monkeypatch.setattr(sink, "MAX_SCENE_WORKERS", workers)
    reads = _Reads()
    view = dataclasses.replace(sink.VIEW, params=sink.ViewParams(element=element))
    _, summary = runner.run_sink(rec, view, out, decoded=reads)
    return summary, reads.reads


def _events(ent):
    frames, text = column(ent["/events"], "TextLog:text")
    return sorted(zip(frames, (t[0] for t in text)))


@pytest.mark.regression  # 15-30 s: make regression, to keep make test under 10 minutes
def test_half_second_windows_write_what_one_window_writes(processed_abd01, tmp_path, monkeypatch):
    rec = processed_abd01
    q = rec.read(catalogue.Q.topic)
    n, rate = len(q), float(q.attrs["sample_rate_hz"])
    one, one_reads = _write(monkeypatch, rec, tmp_path / "one.rrd", 1e6)
    many, many_reads = _write(monkeypatch, rec, tmp_path / "many.rrd", 0.5)
    assert {r[1:3] for r in one_reads} == {(None, None)}
    # ABD01 (10.9 s): 22 windows of 0.5 s, each channel read once per window (the maps and strains
    # once more, for the colour scale's top and the default element), none more than a window.
    windows = {r[1:3] for r in many_reads if r[0] == catalogue.Q.topic}
    assert len(windows) == int(np.ceil((q.log_time_ns[-1] - q.log_time_ns[0] + 1) / 0.5e9)) == 22
    assert all(start is not None or end is not None for _, start, end, _ in many_reads)
    assert max(count for topic, *_, count in many_reads if topic in FRAME_TOPICS) <= int(0.5 * rate) + 1
    assert sum(count for topic, *_, count in many_reads if topic == catalogue.Q.topic) == n
    # The maps are read once: their colour scale is fixed, so the first pass reads the strains alone.
    assert sum(count for topic, *_, count in many_reads if topic == catalogue.MAP_STRAIN.topic) == len(rec.read(catalogue.MAP_STRAIN.topic))
    assert sum(count for topic, *_, count in many_reads if topic == catalogue.TENDON_STRAIN.topic) == 2 * n
    # The whole session's choices, from the first pass over the windows.
    strain = rec.read(catalogue.TENDON_STRAIN.topic).values
    assert many.element == one.element == RC_ELEMENTS[int(np.argmax(np.nanmax(np.where(np.isfinite(strain), strain, -np.inf), axis=0)))]
    assert (many.frames, many.maps, many.events) == (one.frames, one.maps, one.events) == (n, len(rec.read(catalogue.MAP_STRAIN.topic)), one.events)
    assert one.events >= 3  # threshold crossings, a wrap repair, two spells off the grid
    # The same rows, entity by entity (the scene of the many windows sampled by a worker process,
    # that of the one window here).
    _, ent_one = read_rrd(one.rrd)
    _, ent_many = read_rrd(many.rrd)
    assert set(ent_many) == set(ent_one)
    assert _rows(ent_many) == _rows(ent_one)
    # Intervals that span windows come out once, whole: off the grid at 2.85-3.16 s (across the
    # window edge at 3.0 s) and from 9.18 s to the end (across four edges).
    events = _events(ent_many)
    assert events == _events(ent_one)
    outside = [t for _, t in events if "outside" in t]
    assert len(outside) == 2 and outside[0].startswith("2.85-3.16 s") and outside[1].startswith("9.18-")
    frames, _ = column(ent_many["/shoulder/muscles"], "LineStrips3D:strips")
    assert list(frames) == list(range(n))


@pytest.mark.slow
def test_the_elbow_force_is_interpolated_across_window_edges_and_gaps(processed_abd01, tmp_path, monkeypatch):
    from pipeline.store.channel import Channel
    from pipeline.recording import Provenance, Recording, append

    path = tmp_path / "robot.mcap"
    path.write_bytes(processed_abd01.path.read_bytes())
    rec = Recording.open(path)
    q = rec.read(catalogue.Q.topic)
    # A wrench at another rate and phase than the frames (every 7th frame, 3 ms late), with a
    # 2.2 s gap longer than a window: the scene frames near each window's edges, and all those
    # in the gap, are interpolated between messages of other windows.
    t = q.log_time_ns[::7] + 3_000_000
    t = t[(t < 4_000_000_000) | (t > 6_200_000_000)]
    wrench = np.column_stack([np.sin(t / 1e9) * 20, np.cos(t / 3e9) * 10, np.zeros(len(t))])
    rec = append(rec, [Channel(catalogue.ELBOW_WRENCH.topic, "pipeline.ElbowWrench", ("force_y", "force_z", "torque_x"),
                               ("N", "N", "N m"), t, wrench)],
                 Provenance("forces.test", "1", {}, "0" * 16, {}, {}))
    one, _ = _write(monkeypatch, rec, tmp_path / "one.rrd", 1e6, element="TeresMinor")
    many, reads = _write(monkeypatch, rec, tmp_path / "many.rrd", 0.5, workers=0, element="TeresMinor")
    assert max(count for topic, *_, count in reads if topic == catalogue.ELBOW_WRENCH.topic) <= int(0.5 * 100 / 7) + 2
    _, ent_one = read_rrd(one.rrd)
    _, ent_many = read_rrd(many.rrd)
    frames, vectors = column(ent_many["/shoulder/elbow_force"], "Arrows3D:vectors")
    assert list(frames) == list(range(len(q)))
    _, one_vectors = column(ent_one["/shoulder/elbow_force"], "Arrows3D:vectors")
    assert vectors == one_vectors
    # In the gap, the force is interpolated between the messages either side of it (as the
    # robot test: its size is that of the interpolated (force_y, force_z)).
    i = int(np.searchsorted(q.log_time_ns, 5_000_000_000))
    v = np.array(vectors[i][0]) / (style.ELBOW_MM_PER_N / 1000)
    fy, fz = (np.interp(q.time[i], t / 1e9, wrench[:, k]) for k in (0, 1))
    assert np.isclose(np.linalg.norm(v), np.hypot(fy, fz), rtol=1e-4)
    assert _rows(ent_many) == _rows(ent_one)


@pytest.mark.slow
def test_a_scene_worker_gives_this_process_geometry_and_a_dead_one_is_taken_over(processed_abd01):
    from pipeline.models import data
    from pipeline.views.scene import Scene

    meta = processed_abd01.recording_metadata
    q = processed_abd01.read(catalogue.Q.topic)
    rows = q.values[:2 * scene_sampler.SCENE_BLOCK + 17]
    scene = Scene(data.path(meta["model_file"]), meta.get("model_sha256"))
    here = scene.sample(q.names, rows)
    sampler = scene_sampler.SceneSampler(scene, 1)
    fields = ("translations", "rotations", "points", "lengths", "head", "axis", "elbow", "gh_centre", "humerus_z")
    try:
        worker = sampler.workers[0]
        deadline = time.monotonic() + 120
        while not worker.idle:  # until its model is loaded
            assert worker.proc.is_alive() and time.monotonic() < deadline
            time.sleep(0.05)
        jobs = sampler.submit(q.names, rows)
        assert jobs[0].taken and not jobs[-1].taken  # the worker has the first block, the rest are queued
        geo = sampler.result(jobs)
        assert jobs[0].future.done() and not jobs[-1].future.done()  # the last block was sampled here
        for f in fields:
            assert np.array_equal(getattr(geo, f), getattr(here, f)), f
        # A worker killed with a block in hand: that block is sampled here.
        jobs = sampler.submit(q.names, rows)
        assert jobs[0].taken
        worker.proc.kill()
        geo = sampler.result(jobs)
        worker.proc.join(10)
        assert worker.proc.exitcode != 0 and isinstance(jobs[0].future.exception(), Exception)
        for f in fields:
            assert np.array_equal(getattr(geo, f), getattr(here, f)), f
    finally:
        sampler.close()
    assert not worker.proc.is_alive() and not sampler.dispatcher.is_alive()
