"""`pipeline validate live`: the lag of live behind offline (q, summed rotator-cuff activation,
peak strain), the stages run in memory on the simulator's true motion (`runner.evaluate`), and
both live and offline results against that truth (`--truth`)."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pandas as pd
import pytest

from pipeline.runner import run as runner
from pipeline.store.channel import Channel
from pipeline.errors import PipelineError
from pipeline.live.compare import lag_s, load_truth
from pipeline.recording import Provenance, Recording, create
from stages import registry

from conftest import assert_one_line_error, run_cli
from pipeline import catalogue

BLOCK_KEYS = ("activation_mae", "activation_mae_rotator_cuff", "strain_peak_error_pp", "strain_peak_error_pp_max")


def _sweep_deg(t: np.ndarray) -> np.ndarray:
    """A minimum-jerk rise from 30 to 80 deg over 4 s after a 1 s hold, held 1 s, and back."""
    def mj(x):
        x = np.clip(x, 0.0, 1.0)
        return 10 * x ** 3 - 15 * x ** 4 + 6 * x ** 5
    return 30.0 + 50.0 * (mj((t - 1.0) / 4.0) - mj((t - 6.0) / 4.0))


@pytest.mark.parametrize("rate_hz", [100, 200])
@pytest.mark.parametrize("shift_s", [0.0374, -0.0236, 0.1333])
def test_lag_s_recovers_a_known_shift_in_sign_and_size(rate_hz, shift_s):
    t = np.arange(0.0, 11.0, 1.0 / rate_hz)
    reference, delayed = _sweep_deg(t), _sweep_deg(t - shift_s)  # later when shift_s > 0
    # Not a whole number of frames: the parabola's refinement finds the fraction too.
    assert lag_s(reference, delayed, 1.0 / rate_hz) == pytest.approx(shift_s, abs=1e-4)
    gappy = delayed.copy()
    gappy[300:340] = np.nan  # frames live did not solve
    assert lag_s(reference, gappy, 1.0 / rate_hz) == pytest.approx(shift_s, abs=1e-4)
    assert np.isnan(lag_s(reference, np.full_like(delayed, np.nan), 1.0 / rate_hz))


@pytest.fixture(scope="module")
def live_session(tmp_path_factory):
    """A 6 s simulated abduction (K = 10 N/m, 100 Hz) and its truth, recorded live at 4 times
    its pace with every frame solved and none dropped. The live recording has the bag's stem, so the bag's
    folder is a --truth folder for it."""
    folder = tmp_path_factory.mktemp("validate-live")
    bag = folder / "abd.mcap"
    result = run_cli("simulate", "session", "--exercise", "abduction", "--stiffness", "10", "--duration", "6",
                     "--out", str(bag))
    assert result.returncode == 0, result.stderr
    (folder / "live").mkdir()
    record = folder / "live" / "abd.mcap"
    # Every frame solved and none dropped: at 4 times the pace a frame has 2.5 ms, about what it
    # takes here, so after a hold of the machine the queue must be free to grow (a bounded one
    # dropped 75 frames once, which moved the measured lag).
    result = run_cli("live", "--source", f"replay:{bag}", "--record", str(record), "--rate", "4",
                     "--set", "live.max_lag_ms=1e9", "--set", "live.queue_frames=1000000")
    assert result.returncode == 0, result.stderr
    return bag, folder / "abd.truth.parquet", record


@pytest.mark.slow
def test_evaluate_in_memory_equals_run_stage_on_a_recording(live_session, tmp_path):
    _, _, record = live_session
    work = tmp_path / "work.mcap"
    shutil.copy(record, work)
    stages = {s.name: s for s in registry()}
    runner.run(work, [s for s in runner.plan(registry(), "rmr") if s.name != "rmr"])  # kinematics, forces
    full = Recording.open(work)
    n = 25  # the sweep's first frames: enough for activation dynamics to carry over frames
    topics = (catalogue.Q.topic, catalogue.QD.topic, catalogue.QDD.topic, catalogue.ELBOW_WRENCH.topic)
    tiny = {}
    for topic in topics:
        ch = full.read(topic)
        tiny[topic] = Channel(ch.topic, ch.schema, ch.names, ch.units, ch.log_time_ns[:n], ch.values[:n], ch.attrs)
    meta = dict(full.recording_metadata)
    prov = Provenance("ingest.test", "1", {}, "0" * 16, {}, {})
    rec = create(tmp_path / "tiny.mcap", list(tiny.values()), {"recording": meta}, prov)
    rec = runner.run_stage(rec, stages["rmr"])
    rec = runner.run_stage(rec, stages["strain"])

    got = runner.evaluate(tiny, meta, [stages["rmr"], stages["strain"]])
    assert set(got) == set(topics) | set(stages["rmr"].writes) | set(stages["strain"].writes)
    for topic in stages["rmr"].writes + stages["strain"].writes:
        ondisk, inmem = rec.read(topic), got[topic]
        assert ondisk.names == inmem.names and ondisk.units == inmem.units, topic
        assert np.array_equal(ondisk.log_time_ns, inmem.log_time_ns), topic
        values, expected = inmem.values, ondisk.values
        if topic == catalogue.SOLVER.topic:  # status, iterations, rank; not the solve's wall-clock times
            keep = [inmem.names.index(c) for c in ("status", "iterations", "rank")]
            values, expected = values[:, keep], expected[:, keep]
        np.testing.assert_allclose(values, expected, rtol=1e-12, atol=1e-12, err_msg=topic)
    activation = got[catalogue.ACTIVATION.topic].values
    assert np.isfinite(activation).all() and activation.max() > 0.01  # the frames were solved, not all NaN
    # A stage whose input is missing is told, as run_stage tells it.
    with pytest.raises(PipelineError, match="stage strain needs channel /rmr/activation"):
        runner.evaluate({catalogue.Q.topic: tiny[catalogue.Q.topic]}, meta, [stages["strain"]])


@pytest.mark.regression  # 8-20 s: make regression, to keep make test under 10 minutes
def test_validate_live_against_the_truth(live_session):
    bag, truth, record = live_session
    # The folder form: the bag's folder holds abd.truth.parquet for the recording abd.mcap.
    result = run_cli("validate", "live", str(record), "--json", "--truth", str(bag.parent))
    assert result.returncode == 0, result.stderr
    report = json.loads(result.stdout)
    assert report["truth_file"] == str(truth)
    lag = report["lag_ms"]
    assert set(lag) == {"q", "activation", "strain"}
    assert "lag_s_shoulder_elv" not in report and "lag_s_rotator_cuff_activation" not in report
    # Whatever the live estimator, live is not ahead of the zero-phase result by more than two
    # frames, nor later by more than the 3 Hz Butterworth's 146 ms and a few frames.
    for what, ms in lag.items():
        assert -20.0 < ms < 180.0, (what, lag)
    live, offline = report["truth"], report["offline_truth"]
    frames = report["frames_compared"]
    assert live["frames"] == offline["frames"] and frames - 5 <= live["frames"] <= frames
    for block in (live, offline):
        for key in BLOCK_KEYS:
            assert np.isfinite(block[key]) and block[key] > 0, (key, block)
        assert block["strain_peak_error_pp"] <= block["strain_peak_error_pp_max"]
    assert live["strain_method"] == "tables" and offline["strain_method"] == "equilibrium"
    # The zero-phase offline result on noisy sensors is close to the stages on the true motion.
    assert offline["activation_mae"] < 0.05 and offline["strain_peak_error_pp"] < 0.1

    # The human-readable form says the same, a line each (the offline stages are fresh now).
    text = run_cli("validate", "live", str(record), "--truth", str(truth))
    assert text.returncode == 0, text.stderr
    lines = text.stdout.splitlines()
    lag_line = next(line for line in lines if "lag of live" in line)
    assert f"q (shoulder_elv) {lag['q']:.1f} ms" in lag_line and f"peak strain {lag['strain']:.1f} ms" in lag_line
    live_line = next(line for line in lines if line.strip().startswith("live against the truth"))
    offline_line = next(line for line in lines if line.strip().startswith("offline (zero_phase) against the truth"))
    assert f"activation MAE {live['activation_mae']:.4f}" in live_line
    assert f"peak strain error {offline['strain_peak_error_pp']:.4f} pp" in offline_line


@pytest.mark.slow
def test_a_bad_truth_is_a_one_line_error_naming_the_file(live_session, tmp_path):
    bag, truth, record = live_session
    missing = tmp_path / "nothing.truth.parquet"
    assert_one_line_error(run_cli("validate", "live", str(record), "--truth", str(missing)),
                          str(missing), "no such truth file")
    table = pd.read_parquet(truth)
    no_force = tmp_path / "no_force.truth.parquet"
    table.drop(columns=["force_z"]).to_parquet(no_force)
    assert_one_line_error(run_cli("validate", "live", str(record), "--json", "--truth", str(no_force)),
                          str(no_force), "no column force_z")
    # (in-process from here: the same checks, without an interpreter's start each)
    rec = Recording.open(record)
    short = tmp_path / "short.truth.parquet"
    table[table["time"] <= 3.0].to_parquet(short)
    with pytest.raises(PipelineError, match=r"short\.truth\.parquet: the truth covers 0\.000-3\.000 s, not the "
                                            r"recording's frames at 0\.000-6\.000 s"):
        load_truth(short, rec)
    garbage = tmp_path / "garbage.truth.parquet"
    garbage.write_text("not parquet")
    with pytest.raises(PipelineError, match=r"garbage\.truth\.parquet: not a readable parquet table"):
        load_truth(garbage, rec)
    assert load_truth(truth, rec).path == truth  # the good one passes
