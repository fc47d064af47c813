"""Windowed stages: a session processed in windows equals the same session processed whole, and a
kill in the middle of a windowed stage leaves the recording as it was."""

import random
import shutil
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from pipeline.recording import Recording

from conftest import run_cli, simulated_session
from pipeline import catalogue

# Timing columns of the solver channel: how long a frame took, not what it is.
TIMING = {catalogue.SOLVER.topic: ("solve_time", "frame_time")}


def assert_same_channels(a: Recording, b: Recording, skip_topics=()) -> int:
    """Every channel of ``a`` equals ``b``'s bit for bit (timings aside); returns how many."""
    assert set(a.topics) == set(b.topics)
    compared = 0
    for topic in a.topics:
        if topic in skip_topics:
            continue
        x, y = a.read(topic), b.read(topic)
        assert np.array_equal(x.log_time_ns, y.log_time_ns), topic
        assert dict(x.attrs) == dict(y.attrs), topic
        keep = [i for i, n in enumerate(x.names) if n not in TIMING.get(topic, ())]
        assert np.array_equal(x.values[:, keep], y.values[:, keep], equal_nan=True), topic
        compared += 1
    return compared


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    folder = tmp_path_factory.mktemp("windowed-session")
    _, rec = simulated_session(folder, 8.0)
    return rec


def _run(path, *options):
    result = run_cli("run", str(path), "--stage", "all", "--no-view", *options)
    assert result.returncode == 0, result.stderr
    return Recording.open(path)


@pytest.mark.regression  # 8-20 s: make regression, to keep make test under 10 minutes
def test_a_session_in_windows_equals_it_whole(session, tmp_path):
    whole, windowed = tmp_path / "whole.mcap", tmp_path / "windowed.mcap"
    shutil.copy(session, whole)
    shutil.copy(session, windowed)
    a = _run(whole, "--window-s", "1000")
    # 0.7 s: 12 windows whose edges fall between frames, maps and solver iterations alike.
    b = _run(windowed, "--window-s", "0.7")
    assert len(a.read(catalogue.Q.topic)) == 801
    assert assert_same_channels(a, b) == len(a.topics) >= 20
    assert len(b.read(catalogue.MAP_STRAIN.topic)) == 161  # the 20 Hz cadence counts from the session's start


@pytest.mark.slow
def test_abd01_in_windows_equals_it_whole(processed_abd01, ingested, tmp_path):
    path = tmp_path / "ABD01.mcap"
    shutil.copy(ingested / "ABD01.mcap", path)
    windowed = _run(path, "--window-s", "0.5")
    assert windowed.info(catalogue.Q.topic).end_ns - windowed.info(catalogue.Q.topic).start_ns > 5e9  # > 10 windows
    assert assert_same_channels(processed_abd01, windowed) == len(windowed.topics)


@pytest.mark.regression  # 15-30 s: make regression, to keep make test under 10 minutes
def test_a_kill_in_the_middle_of_a_windowed_stage_leaves_the_recording_intact(session, tmp_path):
    path = tmp_path / "rec.mcap"
    shutil.copy(session, path)
    _run(path)  # everything fresh; rmr is then re-run with other weights
    before = path.read_bytes()
    rng = random.Random(3)
    for attempt in range(3):
        proc = subprocess.Popen([sys.executable, "-m", "pipeline", "run", str(path), "--stage", "rmr", "--no-view",
                                 "--window-s", "0.5", "--set", f"rmr.muscle_weight={1.1 + attempt}"],
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        # Wait for the stage's spool (its first windows written), then kill it some time later.
        deadline = time.monotonic() + 120
        while not any(p.name.endswith(".spool.partial") for p in tmp_path.iterdir()):
            assert proc.poll() is None and time.monotonic() < deadline, "rmr never started writing"
            time.sleep(0.02)
        time.sleep(rng.uniform(0.2, 1.5))
        assert proc.poll() is None, "the stage finished before the kill"
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        assert path.read_bytes() == before
        rec = Recording.open(path)
        assert rec.provenance("rmr").params["muscle_weight"] == 1.0
        assert np.isfinite(rec.read(catalogue.ACTIVATION.topic).values).all()
    # The next writer clears what the killed ones left, and completes.
    rec = _run(path, "--set", "rmr.muscle_weight=2.0", "--window-s", "0.5")
    assert rec.provenance("rmr").params["muscle_weight"] == 2.0
    assert not [p.name for p in tmp_path.iterdir() if p.name.endswith(".partial")]
