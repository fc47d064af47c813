"""The model-uncertainty study (pipeline study perturb): the draws, the perturbed models, the
acceptance rule, and real Dask clusters (a LocalCluster, and a scheduler with two workers as
separate processes, one of them killed mid-run)."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from conftest import assert_one_line_error, run_cli
from pipeline.models import data, model, model_input
from pipeline.reports.study import driver, perturbed

SHORT_TRIALS = ("SHRUG21", "SHRUG02")  # the two shortest (433 and 444 frames)


def _markers() -> tuple[str, ...]:
    return model.info(data.path(model.MODEL_NO_LOAD)).markers


def test_offsets_lie_in_the_ball_leave_the_glenohumeral_markers_and_depend_on_seed_and_index_only():
    names = _markers()
    a = perturbed.offsets(names, seed=7, index=3, max_radius_m=0.01)
    assert a.shape == (len(names), 3)
    fixed = [i for i, n in enumerate(names) if n in model_input.GH_MARKERS]
    assert len(fixed) == 3 and not a[fixed].any()
    moved = np.delete(a, fixed, axis=0)
    assert (np.linalg.norm(moved, axis=1) <= 0.01).all() and (np.abs(moved) > 0).all()
    # The same draw whatever was drawn before it; other indices and seeds differ.
    perturbed.offsets(names, seed=7, index=2, max_radius_m=0.01)
    assert np.array_equal(perturbed.offsets(names, 7, 3, 0.01), a)
    assert not np.array_equal(perturbed.offsets(names, 7, 4, 0.01), a)
    assert not np.array_equal(perturbed.offsets(names, 8, 3, 0.01), a)


def test_offsets_are_uniform_in_the_ball():
    # Uniform in a ball of radius r: P(|d| <= s) = (s/r)^3, so the mean radius is 3r/4 and an
    # octant holds 1/8; a sampler uniform on the sphere, or in the cube, fails one of these.
    names = [f"m{i}" for i in range(20000)]
    d = perturbed.offsets(names, seed=1, index=0, max_radius_m=0.02)
    r = np.linalg.norm(d, axis=1)
    assert r.max() <= 0.02
    assert abs(r.mean() - 0.015) < 2e-4
    assert abs(np.mean(r <= 0.01) - 0.125) < 0.01
    assert abs(np.mean((d > 0).all(axis=1)) - 0.125) < 0.01


def test_a_perturbed_model_moves_each_marker_by_its_offset_and_nothing_else(tmp_path):
    osim = model.opensim()
    d = perturbed.make(5, seed=11, max_radius_m=0.01, folder=tmp_path)
    names = _markers()
    shift = perturbed.offsets(names, 11, 5, 0.01)
    for load, generic_rel in ((k, v) for k, v in model_input.DATASET_MODELS.items()):
        generic = osim.Model(str(data.path(generic_rel)))
        moved = osim.Model(str(d.files[load]))
        assert moved.getTotalMass(moved.initSystem()) == pytest.approx(generic.getTotalMass(generic.initSystem()), abs=1e-12)
        for i, name in enumerate(names):
            g = generic.getMarkerSet().get(name)
            m = moved.getMarkerSet().get(name)
            assert m.getParentFrameName() == g.getParentFrameName()
            delta = np.array([m.get_location().get(k) - g.get_location().get(k) for k in range(3)])
            np.testing.assert_allclose(delta, shift[i], atol=1e-12)
    # Made again from the same draw: kept as it is.
    before = d.files["2kg"].stat().st_mtime_ns
    assert perturbed.make(5, seed=11, max_radius_m=0.01, folder=tmp_path).files == d.files
    assert d.files["2kg"].stat().st_mtime_ns == before


@pytest.mark.parametrize("order_seed", range(5))
def test_the_kept_models_are_the_first_passing_draws_whatever_order_tasks_finish_in(order_seed):
    # Drive the acceptance rule with outcomes arriving in a random order: the draws started are
    # always the shortest prefix holding N passes, and the kept ones the first N passes.
    trials = ("A", "B", "C")
    s = driver.Settings(models=4, seed=0, trials=trials, max_rmse_m=0.01)
    rng = np.random.default_rng(order_seed)
    truth = {d: {t: (0.012 if d % 3 == 1 else 0.008) + 0.0001 * i for i, t in enumerate(trials)} for d in range(50)}
    draws = driver.Draws(s)
    pending: list[tuple[int, str]] = []
    while True:
        while draws.wanted():
            pending += [(draws.started, t) for t in trials]
            draws.started += 1
        if not pending:
            break
        d, t = pending.pop(int(rng.integers(len(pending))))
        draws.rms.setdefault(d, {})[t] = truth[d][t]
    passing = [d for d in range(50) if np.mean(list(truth[d].values())) <= 0.01]
    assert draws.accepted() == passing[:4] == [0, 2, 3, 5]
    assert draws.started == passing[3] + 1
    assert draws.rejected() == [1, 4]


def test_study_options_are_checked_before_anything_starts(tmp_path):
    out = tmp_path / "study"
    for args, fragment in (
        (["--models", "0"], "--models: 0 is not above 0"), (["--models", "1_0"], "--models: '1_0' is not a whole number"),
        (["--models", "2", "--max-radius", "nan"], "--max-radius nan"),
        (["--models", "2", "--max-rmse", "0"], "--max-rmse 0"),
        (["--models", "2", "--trials", "ABD99"], "ABD99"),
        (["--models", "2", "--trials", "all", "ABD01"], "'all' stands alone"),
        (["--models", "2", "--scheduler", "udp://x"], "--scheduler 'udp://x'"),
        (["--models", "2", "--scheduler", "tcp://127.0.0.1:1", "--workers", "2"], "--workers"),
    ):
        r = run_cli("study", "perturb", "--seed", "1", "--out", str(out), *args)
        assert_one_line_error(r, fragment)
        assert not out.exists()


def test_a_scheduler_nobody_runs_is_a_one_line_error(tmp_path):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    r = run_cli("study", "perturb", "--models", "1", "--seed", "1", "--trials", "SHRUG21",
                "--scheduler", f"tcp://127.0.0.1:{port}", "--out", str(tmp_path / "s"))
    assert_one_line_error(r, f"tcp://127.0.0.1:{port}", "no Dask scheduler answers")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _dask(*args: str, log: Path) -> subprocess.Popen:
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1")
    # The `dask` command of this environment; a session of its own, so that a kill takes the
    # whole process.
    return subprocess.Popen([str(Path(sys.executable).parent / "dask"), *args], stdout=log.open("w"),
                            stderr=subprocess.STDOUT, env=env, start_new_session=True)


@pytest.mark.regression
def test_a_study_on_a_scheduler_survives_a_killed_worker_and_matches_a_local_run(tmp_path):
    study = ["study", "perturb", "--models", "2", "--seed", "4", "--trials", *SHORT_TRIALS, "--json"]
    local = run_cli(*study, "--scheduler", "local", "--workers", "2", "--out", str(tmp_path / "local"))
    assert local.returncode == 0, local.stderr
    report = json.loads(local.stdout)
    assert report["models_accepted"] == 2 and report["failed"] == []

    port = _free_port()
    address = f"tcp://127.0.0.1:{port}"
    procs = [_dask("scheduler", "--host", "127.0.0.1", "--port", str(port), "--no-dashboard", log=tmp_path / "scheduler.log")]
    try:
        time.sleep(2)
        workers = [_dask("worker", address, "--nthreads", "1", "--no-nanny", "--no-dashboard", "--name", f"w{i}",
                         log=tmp_path / f"worker{i}.log") for i in range(2)]
        procs += workers
        out = tmp_path / "remote"
        run = subprocess.Popen([sys.executable, "-m", "pipeline", *study, "--scheduler", address, "--out", str(out)],
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        # Mid-run: once the first task's recording is there (both workers busy), and before the end.
        deadline = time.monotonic() + 300
        while not list((out / "recordings").glob("draw-*/*.mcap")) and time.monotonic() < deadline:
            time.sleep(0.2)
        time.sleep(3)
        assert run.poll() is None and not (out / "study.json").exists(), "the study ended before the kill"
        os.killpg(workers[0].pid, signal.SIGKILL)
        stdout, stderr = run.communicate(timeout=900)
        assert run.returncode == 0, stderr
    finally:
        for p in procs:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(p.pid, signal.SIGKILL)
            p.wait()
    remote = json.loads(stdout)
    assert remote["failed"] == [] and remote["models_accepted"] == 2
    a, b = pd.read_parquet(report["table"]), pd.read_parquet(remote["table"])
    assert {"model", "trial", "time", "muscle", "activation"} <= set(a.columns)
    assert report["frames"] == 2 * (433 + 444) and len(a) == report["frames"] * 33
    pd.testing.assert_frame_equal(a, b)


@pytest.mark.regression  # 15-30 s: make regression, to keep make test under 10 minutes
def test_run_on_a_local_cluster_gives_each_recording_what_a_run_here_gives(ingested, tmp_path):
    import shutil

    from pipeline import catalogue
    from pipeline.recording import Recording

    here, there = tmp_path / "here", tmp_path / "there"
    for folder in (here, there):
        folder.mkdir()
        for trial in ("SHRUG01", "SHRUG02"):
            shutil.copyfile(ingested / f"{trial}.mcap", folder / f"{trial}.mcap")
    common = ["run", "--stage", "rmr", "--frames", "40", "--no-view"]
    r = run_cli(*common, str(here))
    assert r.returncode == 0, r.stderr
    r = run_cli(*common, "--scheduler", "local", "--workers", "2", str(there))
    assert r.returncode == 0, r.stderr
    for trial in ("SHRUG01", "SHRUG02"):
        a = Recording.open(here / f"{trial}.mcap").read(catalogue.ACTIVATION.topic)
        b = Recording.open(there / f"{trial}.mcap").read(catalogue.ACTIVATION.topic)
        assert len(a) == 40 and np.array_equal(a.values, b.values, equal_nan=True)
