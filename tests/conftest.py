"""Shared fixtures. The dataset is found by the project's own locator: CI has it beside the
repository (../shared/data/thoracoscapular), so tests that need it fail loudly when it is not
there rather than skipping."""

from __future__ import annotations

import contextlib
import fcntl
import os
import shutil
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace
from typing import Callable, Iterator

import numpy as np
import pytest

from pipeline.models import data
from pipeline.store.channel import Channel
from pipeline.recording import Provenance, create


def _run_folder(tmp_path_factory) -> Path | None:
    """The folder the processes of one test run share: ``$PIPELINE_TEST_SHARED`` (`make test`
    sets it for both its parts), else that of one `pytest -n N` run's workers, else None."""
    if os.environ.get("PIPELINE_TEST_SHARED"):
        return Path(os.environ["PIPELINE_TEST_SHARED"])
    if "PYTEST_XDIST_WORKER" not in os.environ:
        return None
    return tmp_path_factory.getbasetemp().parent


@contextlib.contextmanager
def _locked(path: Path) -> Iterator[None]:
    with open(path, "a") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        yield


def shared(tmp_path_factory, name: str, build: Callable[[Path], None]) -> Path:
    """A session fixture's folder, made by ``build`` once for the whole run: by the first worker
    that asks when the suite runs in parallel (the others wait for it), else in this process."""
    run = _run_folder(tmp_path_factory)
    if run is None:
        folder = tmp_path_factory.mktemp(name)
        build(folder)
        return folder
    folder, done = run / name, run / f"{name}.done"
    with _locked(run / f"{name}.lock"):
        if not done.exists():
            shutil.rmtree(folder, ignore_errors=True)
            folder.mkdir()
            build(folder)
            done.touch()
    return folder


@pytest.fixture(scope="session", autouse=True)
def table_cache(tmp_path_factory) -> Path:
    """One strain-table cache for the run (every CLI run inherits it, and parallel workers share
    it), so the tables are built once and never into the user's own cache."""
    run = _run_folder(tmp_path_factory)
    cache = tmp_path_factory.mktemp("pipeline-cache") if run is None else run / "pipeline-cache"
    cache.mkdir(exist_ok=True)
    os.environ["PIPELINE_CACHE"] = str(cache)
    return cache


@pytest.fixture(scope="session")
def data_root() -> Path:
    return data.root()


@pytest.fixture(scope="session")
def ingested(tmp_path_factory, data_root):
    """A folder with ABD01, ABD21, ABD03 and SHRUG01/02 ingested once for the session."""
    from pipeline.sources import seth2019

    def build(out: Path) -> None:
        for trial in ("ABD01", "ABD21", "ABD03", "SHRUG01", "SHRUG02"):
            seth2019.ingest(trial, out)
    return shared(tmp_path_factory, "seth2019", build)


@pytest.fixture(scope="session")
def processed_abd01(tmp_path_factory, table_cache):
    """ABD01 through `pipeline run --stage all` (every stage, then its Rerun view), once."""
    from pipeline.recording import Recording

    def build(folder: Path) -> None:
        # The command as `pipeline run --stage all` runs it, and afterwards what that process
        # built and decoded (tests/test_run_counts.py holds it to one of each).
        code = ("import json, sys; from pipeline import cli, recording; from pipeline.models import model; code = cli.main(sys.argv[2:]); "
                "counts = {'loads': [[list(k), v] for k, v in model.LOADS.items()], 'decodes': dict(recording.DECODES)}; "
                "open(sys.argv[1], 'w').write(json.dumps(counts)); sys.exit(code)")
        env = {**os.environ, "PIPELINE_RECORDINGS": str(folder)}
        result = subprocess.run([sys.executable, "-c", code, str(folder / "counts.json"), "run", "--stage", "all"],
                                capture_output=True, text=True, env=env, timeout=600)
        assert result.returncode == 0, result.stderr
    return Recording.open(shared(tmp_path_factory, "abd01-processed", build) / "ABD01.mcap")


@pytest.fixture(scope="session")
def all_trials_ingested(tmp_path_factory, data_root):
    from pipeline.sources import seth2019

    def build(out: Path) -> None:
        for trial in seth2019.TRIALS:
            seth2019.ingest(trial, out)
    return shared(tmp_path_factory, "seth2019-all", build)


@pytest.fixture
def all_trials(all_trials_ingested, tmp_path):
    """All 18 trials, ingested once for the run, in a folder of the test's own (the
    whole-dataset validations run stages into them, each with its own settings)."""
    return Path(shutil.copytree(all_trials_ingested, tmp_path / "seth2019-all"))


def make_signal_recording(path: Path, n: int = 50, rate_hz: float = 100.0, seed: int = 0):
    """A small raw recording with one coordinate channel, made without the dataset."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) / rate_hz
    ch = Channel("/signal", "pipeline.GeneralizedCoordinates", ("a", "b"), ("rad", "m"),
                 np.round(t * 1e9).astype(np.int64), rng.normal(size=(n, 2)), {"sample_rate_hz": f"{rate_hz:g}"})
    prov = Provenance("ingest.test", "1", {"seed": seed}, "0" * 16, {}, {})
    return create(path, [ch], {"recording": {"dataset": "test", "trial": f"seed{seed}"}}, prov)


# `pipeline live` solving every frame however far behind it falls (a check of what it computes,
# not of its pace: beside other tests on two cores a 200 Hz replay at rate 1 falls behind).
EVERY_FRAME_CLI = ["--set", "live.max_lag_ms=1e9", "--set", "live.queue_frames=100000"]


def run_cli(*args: str, env: dict | None = None, cwd: Path | None = None) -> subprocess.CompletedProcess:
    """The real command, in a fresh interpreter, as a user runs it."""
    full_env = dict(os.environ)
    full_env.update(env or {})
    return subprocess.run([sys.executable, "-m", "pipeline", *args], capture_output=True, text=True,
                          env=full_env, cwd=cwd, timeout=600)


def refused(read, path, *fragments) -> str:
    """``read(path)`` raises the one-line PipelineError that starts with the path and holds
    each fragment; returns its message."""
    from pipeline.errors import PipelineError

    with pytest.raises(PipelineError) as info:
        read(path)
    message = str(info.value)
    assert "\n" not in message and message.startswith(f"{path}"), message
    for f in fragments:
        assert f in message, (f, message)
    return message


def cli_error(capsys, *argv: str) -> str:
    """Run ``pipeline ARGV`` here; its one stderr line, which must be an error with exit code 2."""
    from pipeline.cli import main

    try:
        code = main(list(argv))
    except SystemExit as exc:  # argparse's usage error
        code = exc.code
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    assert code == 2, (code, captured.err)
    assert len(lines) == 1 and lines[0].startswith("error: "), captured.err
    assert "Traceback" not in captured.err and "internal error" not in captured.err
    return lines[0]


def listing(folder: Path) -> list[str]:
    return sorted(str(p.relative_to(folder)) for p in folder.rglob("*"))


def assert_one_line_error(result: subprocess.CompletedProcess, *fragments: str) -> None:
    assert result.returncode == 2, (result.returncode, result.stderr)
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1, result.stderr
    assert lines[0].startswith("error: "), lines[0]
    assert "Traceback" not in result.stderr
    for f in fragments:
        assert f in lines[0], (f, lines[0])


def simulated_session(folder: Path, duration_s: float = 4.0, *options: str) -> tuple[Path, Path]:
    """A simulated abduction session (K = 30 N/m; ``options`` for `pipeline simulate session`)
    and its ingest: (the bag, the recording). Its truth is ``folder / "abd.truth.parquet"``."""
    bag = folder / "abd.mcap"
    result = run_cli("simulate", "session", "--exercise", "abduction", "--stiffness", "30", "--duration",
                     f"{duration_s:g}", *options, "--out", str(bag))
    assert result.returncode == 0, result.stderr
    result = run_cli("ingest", "ros2", str(bag), "--out", str(folder / "rec"))
    assert result.returncode == 0, result.stderr
    return bag, folder / "rec" / "abd.mcap"


@pytest.fixture(scope="session")
def patient(tmp_path_factory):
    """A patient's model with a longer upper arm than the generic model's (0.29 m against
    0.2467 m), a session naming it, and a 4 s abduction simulated with that arm (made once for
    the run: parallel workers share it)."""
    def build(folder: Path) -> None:
        result = run_cli("model", "scale", "--out", str(folder / "patient.osim"), "--mass", "75",
                         "--upper-arm-length", "0.29")
        assert result.returncode == 0, result.stderr
        (folder / "session.toml").write_text('model = "patient.osim"\n')  # relative to the session file's folder
        result = run_cli("simulate", "session", "--exercise", "abduction", "--stiffness", "30", "--duration", "4",
                         "--config", str(folder / "session.toml"), "--out", str(folder / "abd.mcap"))
        assert result.returncode == 0, result.stderr

    from pipeline.models import model

    folder = shared(tmp_path_factory, "live-patient", build)
    osim = folder / "patient.osim"
    return SimpleNamespace(folder=folder, osim=osim, sha=model.sha256_file(osim), config=folder / "session.toml",
                           bag=folder / "abd.mcap")


@pytest.fixture(scope="session")
def patient_tables(tmp_path_factory, patient):
    """The patient's strain tables, built once for the run into its shared cache: a scaled
    model's wrapping makes them minutes of work (469 s alone here, against 23 s for the generic
    model's), so two workers must not each build them, and the tests that need them run in
    `make regression`."""
    from pipeline.models import strain_tables

    shared(tmp_path_factory, "live-patient-tables", lambda _: strain_tables.load_or_build(patient.osim))
    return patient
