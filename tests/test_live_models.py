"""Live mode with a session's own model (`model = "patient.osim"`, a scaled model): the live
stages and strain tables use it, the live recording keeps it (as an ingest's does) so that
`pipeline run` recomputes the session from the recording alone, `recover` keeps it, and offline
over the same bag with the same session gives live's activations."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from pipeline.models import model_input
from pipeline.errors import PipelineError
from pipeline.recording import RECORDING_META, Recording

from conftest import EVERY_FRAME_CLI, assert_one_line_error, run_cli
from pipeline import catalogue

# Live mode's stage settings (its defaults), for the offline runs compared with it.
LIVE = ["kinematics.method=kalman", "forces.method=kalman", "strain.method=tables"]


def _keeps_the_patients_model(rec: Recording, patient) -> None:
    meta = rec.recording_metadata
    assert meta["model_file"] == model_input.ATTACHED and meta["model_name"] == "patient.osim"
    assert meta["model_sha256"] == patient.sha
    assert rec.attachment(model_input.ATTACHMENT).data == patient.osim.read_bytes()


def _run_offline(path) -> Recording:
    result = run_cli("run", str(path), "--stage", "all", "--no-view", *(a for s in LIVE for a in ("--set", s)))
    assert result.returncode == 0, result.stderr
    return Recording.open(path)


@pytest.mark.regression
@pytest.mark.slow
@pytest.mark.usefixtures("patient_tables")
def test_live_with_the_patients_model_is_recorded_with_it_and_agrees_with_offline(patient, tmp_path):
    live_path = tmp_path / "live.mcap"
    result = run_cli("live", "--source", f"replay:{patient.bag}", "--config", str(patient.config), "--record",
                     str(live_path), "--rate", "2", *EVERY_FRAME_CLI, "--json")
    assert result.returncode == 0, result.stderr
    summary = json.loads(result.stdout)
    assert summary["frames"] == 401 and summary["skipped"] == 0 and summary["dropped"] == 0
    _keeps_the_patients_model(Recording.open(live_path), patient)
    # From the recording alone: the model store's copy gone, `pipeline run` restores it from
    # the recording, and solves with it.
    (model_input.store() / f"{patient.sha}.osim").unlink()
    rerun = _run_offline(live_path)
    assert rerun.provenance("kinematics").inputs["@resource/model"] == f"model:{patient.sha}"
    # Offline over the same bag with the same session.
    result = run_cli("ingest", "ros2", str(patient.bag), "--config", str(patient.config), "--out", str(tmp_path / "rec"))
    assert result.returncode == 0, result.stderr
    offline = _run_offline(tmp_path / "rec" / "abd.mcap")
    assert offline.recording_metadata["model_sha256"] == patient.sha
    live_a, off_a = rerun.read(catalogue.ACTIVATION.live.topic), offline.read(catalogue.ACTIVATION.topic)
    assert np.array_equal(live_a.log_time_ns, off_a.log_time_ns)
    assert np.array_equal(rerun.read(catalogue.ACTIVATION.topic).values, off_a.values)  # the same inputs, the same model
    # As for the generic model (tests/test_live.py): live's matrices are built ahead at the
    # estimator's prediction, which the frame's own sample corrects by about the encoders' noise.
    diff = np.abs(live_a.values - off_a.values)
    print("activation live - offline (patient's model):", np.median(diff), diff.max())
    assert np.isfinite(live_a.values).all() and np.median(diff) < 1e-4 and diff.max() < 2e-3
    live_s, off_s = rerun.read(catalogue.TENDON_STRAIN.live.topic), offline.read(catalogue.TENDON_STRAIN.topic)
    assert np.median(np.abs(live_s.values - off_s.values)) < 1e-3


@pytest.mark.regression  # live builds the model's tables before the first frame shows the misfit
@pytest.mark.slow
@pytest.mark.usefixtures("patient_tables")
def test_a_session_model_that_does_not_fit_the_bag_is_one_line_naming_the_setting(patient, tmp_path):
    # The generic arm's bag: its elbow is 43 mm from where the patient's longer arm puts it.
    bag = tmp_path / "generic.mcap"
    result = run_cli("simulate", "session", "--exercise", "abduction", "--stiffness", "30", "--duration", "3",
                     "--out", str(bag))
    assert result.returncode == 0, result.stderr
    out = tmp_path / "live.mcap"
    result = run_cli("live", "--source", f"replay:{bag}", "--config", str(patient.config), "--record", str(out))
    # Found at the first frame: after the stream's own lines (its rate), the error's one line.
    assert result.returncode == 2 and "Traceback" not in result.stderr, result.stderr
    last = result.stderr.strip().splitlines()[-1]
    assert last.startswith(f"error: session setting 'model': {patient.osim}: ") and "brace calibration does not fit" in last
    assert not out.exists()


def _until_robot_samples_are_written(path, deadline: float) -> None:
    while time.monotonic() < deadline:
        if path.exists():
            try:
                journal = Recording.open(path, recover=True)
            except PipelineError:  # the first chunk half-written
                journal = None
            if journal is not None:
                written = RECORDING_META in journal.metadata and any(i.raw and i.count for i in journal.channels())
                journal.close()
                if written:
                    return
        time.sleep(0.1)
    raise AssertionError(f"{path}: no robot samples were written before the deadline")


@pytest.mark.regression
@pytest.mark.slow
@pytest.mark.usefixtures("patient_tables")
def test_recover_keeps_the_patients_model(patient, tmp_path):
    out = tmp_path / "killed.mcap"
    proc = subprocess.Popen([sys.executable, "-m", "pipeline", "live", "--source", f"replay:{patient.bag}",
                             "--config", str(patient.config), "--record", str(out)], stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL, start_new_session=True,
                            env={**os.environ, "PIPELINE_PROGRESS": ""})
    try:
        # Killed once the first robot samples are in the file (the strain tables may be built
        # first). Read for them, not for the file's size: the model's attachment and the channel
        # records make the file grow before the stream has started.
        _until_robot_samples_are_written(out, deadline=time.monotonic() + 900)
    finally:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(timeout=60)
    assert Recording.open(out, recover=True).truncated
    result = run_cli("recover", str(out))
    assert result.returncode == 0, result.stderr
    done = Recording.open(out)
    assert not done.truncated and "interrupted" in done.metadata["live"]
    _keeps_the_patients_model(done, patient)


@pytest.mark.regression
@pytest.mark.slow
@pytest.mark.usefixtures("patient_tables")
def test_live_over_zenoh_keeps_the_patients_model(patient, tmp_path):
    """As tests/test_live.py's Zenoh session: a publisher playing the bag's CDR payloads on
    loopback, `pipeline live --source zenoh:` with the session, stopped by SIGINT."""
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    out = tmp_path / "zenoh.mcap"
    env = {**os.environ, "PIPELINE_PROGRESS": ""}
    # Subscribers come after the strain tables (built first if not cached): the publisher waits.
    publisher = subprocess.Popen([sys.executable, "-m", "pipeline.live.zenoh_publish", "publish", str(patient.bag),
                                  "--listen", f"tcp/127.0.0.1:{port}", "--rate", "1.0", "--wait", "900"],
                                 stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, env=env)
    time.sleep(2.0)
    live = subprocess.Popen([sys.executable, "-m", "pipeline", "live", "--source", f"zenoh:connect=tcp/127.0.0.1:{port}",
                             "--config", str(patient.config), "--record", str(out), *EVERY_FRAME_CLI,
                             "--set", "live.wrench_wait_ms=50", "--json"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    _, pub_err = publisher.communicate(timeout=1200)
    assert publisher.returncode == 0, pub_err
    time.sleep(1.0)
    live.send_signal(signal.SIGINT)
    stdout, stderr = live.communicate(timeout=180)
    assert live.returncode == 0, stderr
    assert json.loads(stdout)["frames"] == 401
    rec = Recording.open(out)
    assert rec.metadata["live"]["source"].startswith("zenoh:")
    _keeps_the_patients_model(rec, patient)


@pytest.mark.regression  # the patient's strain tables take minutes to build (the same as the live tests', built once)
@pytest.mark.slow
@pytest.mark.usefixtures("patient_tables")
def test_advise_with_the_patients_model_simulates_and_processes_every_session_on_it(patient, tmp_path):
    from pipeline.recording import Recording

    def advise(*model: str) -> dict:
        result = run_cli("advise", "stiffness", "--exercise", "extension", "--element", "Infraspinatus_I", "--threshold", "3.0",
                         "--stiffness", "30", "--duration", "3", "--workers", "1", "--out", str(tmp_path / f"a{len(model)}"),
                         "--json", *model)
        assert result.returncode == 0, result.stderr
        return json.loads(result.stdout)

    theirs, generic = advise("--model", str(patient.osim)), advise()
    rec = Recording.open(theirs["table"][0]["recording"])
    assert rec.recording_metadata["model_sha256"] == patient.sha  # ingested and run on the patient's model
    # A longer upper arm moved through the same exercise: another session, other strains.
    assert theirs["table"][0]["peak_strain_pct"] != generic["table"][0]["peak_strain_pct"]
    assert_one_line_error(run_cli("advise", "stiffness", "--exercise", "extension", "--element", "Infraspinatus_I", "--threshold",
                                  "3", "--model", str(tmp_path / "none.osim")), "--model", "no such file")
