"""SIGKILL at random moments: of `pipeline run --stage all --force` (every recording readable,
each channel the previous run's or the new run's, nothing else) and of `pipeline live --record`
(the journal readable, missing at most the last second, finished by `pipeline recover`)."""

import os
import random
import signal
import subprocess
import sys
import time

import pytest

from pipeline import catalogue
from pipeline.runner import run as runner
from pipeline.recording import Recording
from stages import registry

from conftest import run_cli, simulated_session

RUN_KILLS = 20
LIVE_KILLS = 10
# The solver channel records each frame's solve time, so every run writes it anew: it is checked
# whole (it reads, and matches its stored digest), not against either run's.
TIMED = {catalogue.SOLVER.topic}


def _digests(path) -> dict[str, str]:
    rec = Recording.open(path)
    for topic in rec.topics:
        rec.read(topic)  # every message decodes, and a whole channel matches its stored digest
    return {t: rec.info(t).digest for t in rec.topics}


def _start(*args: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "pipeline", *args], stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL, start_new_session=True,
                            env={**os.environ, "PIPELINE_PROGRESS": ""})


def _kill(proc: subprocess.Popen) -> None:
    os.killpg(proc.pid, signal.SIGKILL)  # the whole group: the run's helper processes too
    proc.wait(timeout=60)


@pytest.mark.regression
def test_a_killed_run_leaves_the_previous_recording_or_a_complete_newer_one(tmp_path):
    _, path = simulated_session(tmp_path, 3.0)
    result = run_cli("run", str(path), "--stage", "all", "--no-view")
    assert result.returncode == 0, result.stderr
    before_bytes, before = path.read_bytes(), _digests(path)
    t0 = time.perf_counter()
    result = run_cli("run", str(path), "--stage", "all", "--force", "--no-view")
    full = time.perf_counter() - t0
    assert result.returncode == 0, result.stderr
    after = _digests(path)
    raw = {t for t in before if t.startswith("/robot/")}

    rng = random.Random(21)
    outcomes = {"previous": 0, "newer": 0}
    for _ in range(RUN_KILLS):
        path.write_bytes(before_bytes)
        proc = _start("run", str(path), "--stage", "all", "--force", "--no-view")
        time.sleep(rng.uniform(0.0, full))
        _kill(proc)
        if path.read_bytes() == before_bytes:
            outcomes["previous"] += 1
            continue
        outcomes["newer"] += 1
        now = _digests(path)  # readable, every channel whole
        assert set(now) == set(before)
        for topic, digest in now.items():
            assert topic in TIMED or digest in (before[topic], after[topic]), topic
        assert all(now[t] == before[t] for t in raw)  # raw channels never change
    print("kills:", outcomes, f"(an uninterrupted run takes {full:.1f} s)")
    assert sum(outcomes.values()) == RUN_KILLS
    # The next run finishes the job from whatever the kill left: every stage fresh after it.
    result = run_cli("run", str(path), "--stage", "all", "--no-view")
    assert result.returncode == 0, result.stderr
    now = _digests(path)
    assert all(t in TIMED or now[t] in (before[t], after[t]) for t in now)
    rec = Recording.open(path)
    stale = {s.name: runner.staleness(rec, s) for s in runner.plan(registry(), "all")
             if not s.applies_when or any(t in rec for t in s.applies_when)}
    assert not any(stale.values()), stale
    assert sorted(p.name for p in path.parent.iterdir() if p.name.startswith(".")) == []


@pytest.mark.regression
def test_a_killed_live_recording_keeps_all_but_its_last_second(tmp_path):
    _, rec_path = simulated_session(tmp_path, 8.0)
    rng = random.Random(10)
    for k in range(LIVE_KILLS):
        out = tmp_path / f"live-{k}.mcap"
        proc = _start("live", "--source", f"replay:{rec_path}", "--record", str(out), "--viewer", "none")
        deadline = time.monotonic() + 120
        try:
            while time.monotonic() < deadline and not (out.exists() and out.stat().st_size > 0):
                time.sleep(0.02)
            header = out.stat().st_size
            while time.monotonic() < deadline and out.stat().st_size <= header:
                time.sleep(0.01)
            started = time.monotonic()  # the stream began before this: the bound below errs lenient
            time.sleep(rng.uniform(1.2, 6.0))
            elapsed = time.monotonic() - started
        finally:
            _kill(proc)
        rec = Recording.open(out, recover=True)
        joints = rec.read("/robot/joint_position")
        assert joints.time[-1] >= elapsed - 1.0, (k, joints.time[-1], elapsed)
        result = run_cli("recover", str(out))
        assert result.returncode == 0, result.stderr
        done = Recording.open(out)
        assert not done.truncated and len(done.read("/robot/joint_position")) == len(joints)
