"""Models as inputs: `pipeline model scale` (OpenSim's ScaleTool) and `pipeline run --model`."""

import json
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from pipeline import catalogue
from pipeline.models import data, model, model_input, scaling
from pipeline.recording import Recording

from conftest import assert_one_line_error, run_cli, simulated_session

GENERIC = model.MODEL_NO_LOAD


def _scale(out: Path, *options: str) -> dict:
    result = run_cli("model", "scale", "--out", str(out), "--json", *options)
    assert result.returncode == 0, result.stderr
    return json.loads(result.stdout)


def _muscle_lengths(path: Path) -> dict[str, tuple[float, float]]:
    mdl, _ = model.load(path)
    muscles = mdl.getMuscles()
    return {muscles.get(i).getName(): (muscles.get(i).getOptimalFiberLength(), muscles.get(i).getTendonSlackLength())
            for i in range(muscles.getSize())}


def test_scaling_sets_the_lengths_asked_for_and_scales_masses_and_muscles_with_them(tmp_path):
    generic = data.path(GENERIC)
    ref = scaling.reference(generic)
    report = _scale(tmp_path / "p.osim", "--mass", "50", "--upper-arm-length", "0.22", "--forearm-length", "0.23")
    assert report["upper_arm_m"] == pytest.approx(0.22, abs=1e-9)
    assert report["forearm_m"] == pytest.approx(0.23, abs=1e-9)
    assert report["factors"]["humerus"] == pytest.approx(0.22 / ref.upper_arm_m)
    assert report["factors"]["thorax"] == 1.0 and report["factor_source"]["ulna"] == "forearm length"
    # Masses keep their distribution: every body times 50 kg / the generic subject's mass.
    assert report["model_mass_kg"] == pytest.approx(ref.model_mass_kg * 50 / ref.mass_kg, rel=1e-9)
    scaled, _ = model.load(tmp_path / "p.osim")
    base, _ = model.load(generic)
    ratios = [scaled.getBodySet().get(b).getMass() / base.getBodySet().get(b).getMass() for b in scaling.BODIES]
    assert np.allclose(ratios, 50 / ref.mass_kg, rtol=1e-9)
    # OpenSim's post-scaling: fibre and tendon slack lengths follow their paths. The deltoids and
    # the arm's muscles insert on the shorter humerus and forearm and shorten; the muscles from
    # the thorax to the scapula (neither scaled) keep their lengths.
    before, after = _muscle_lengths(generic), _muscle_lengths(tmp_path / "p.osim")
    fibre = {m: after[m][0] / before[m][0] for m in before}
    assert all(fibre[m] < 0.96 for m in ("DeltoideusScapula_M", "DeltoideusClavicle_A", "BIC_long", "TRIlong"))
    assert fibre["TrapeziusScapula_M"] == fibre["Rhomboideus_S"] == 1.0
    assert all(after[m][1] == pytest.approx(before[m][1] * fibre[m], rel=1e-9, abs=1e-15) for m in before)


def test_a_static_pose_of_the_models_own_subject_measures_it_close_to_one(tmp_path):
    # The generic model is the Seth 2019 subject's: measured on that subject's markers (the
    # arm hanging at the start of ABD01), every factor is within 4 % of 1.
    report = _scale(tmp_path / "s.osim", "--static", str(data.path("markers/ABD01.trc")), "--time-range", "0,0.5")
    assert set(report["measured"]) == {"thorax", "scapula", "humerus"}
    assert all(abs(f - 1) < 0.04 for f in report["factors"].values()), report["factors"]
    assert report["factor_source"]["ulna"] == "static humerus"


@pytest.mark.parametrize("options, fragment", [
    (("--mass", "-3"), "option --mass -3.0: must be a positive number"),
    (("--height", "nan"), "argument --height: 'nan' is not a finite number"),
    (("--mass", "7_0"), "argument --mass: '7_0' is not a number"),
    (("--static", "ABD01.trc"), "options --static and --time-range go together"),
    (("--time-range", "1,0", "--static", "x.trc"), "option --time-range '1,0': expected T0,T1 with T0 < T1"),
    (("--from", "nothere.osim"), "option --from nothere.osim: no such file"),
])
def test_bad_scale_options_are_one_line_errors(tmp_path, options, fragment):
    result = run_cli("model", "scale", "--out", str(tmp_path / "p.osim"), *options)
    assert_one_line_error(result, fragment)
    assert not (tmp_path / "p.osim").exists()


def _copy(recording: Path, folder: Path) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    return Path(shutil.copy(recording, folder / recording.name))


@pytest.mark.regression  # 15-30 s: make regression, to keep make test under 10 minutes
def test_a_model_scaled_by_one_reproduces_the_generic_activations(tmp_path, processed_abd01):
    _scale(tmp_path / "one.osim")
    rec_path = _copy(processed_abd01.path, tmp_path / "rec")
    before = Recording.open(rec_path)
    # The first 300 frames (3 s) solved on the scaled model against the same frames of the whole
    # run: the frame loop runs from frame 0, so they are the same frames with the same history.
    result = run_cli("run", "--stage", "rmr", "--model", str(tmp_path / "one.osim"), "--frames", "300", "--no-view",
                     str(rec_path))
    assert result.returncode == 0, result.stderr
    after = Recording.open(rec_path)
    meta = after.recording_metadata
    assert meta["model_file"] == model_input.ATTACHED and meta["model_name"] == "one.osim"
    assert after.attachment(model_input.ATTACHMENT).data == (tmp_path / "one.osim").read_bytes()
    # The model is an input: the raw channels are untouched and the rmr stage ran again, on it.
    assert after.info(catalogue.MARKERS.topic).digest == before.info(catalogue.MARKERS.topic).digest
    assert after.provenance("rmr").inputs["@resource/rmr_model"] == f"rmr:{meta['model_sha256']}"
    a, b = (r.read(catalogue.ACTIVATION.topic).values for r in (before, after))
    a = a[:300]
    assert b.shape == a.shape and np.isfinite(b).all()
    assert float(np.mean(np.abs(a - b))) <= 1e-6
    # Asked again, nothing is stale (the file is left as it is); the generic model back makes
    # what depends on the model stale, and the attachment goes.
    solved = rec_path.read_bytes()
    again = run_cli("run", "--stage", "rmr", "--model", str(tmp_path / "one.osim"), "--frames", "300", "--no-view",
                    str(rec_path))
    assert again.returncode == 0 and rec_path.read_bytes() == solved, again.stderr
    back = run_cli("run", "--stage", "kinematics", "--model", "no-load", "--no-view", str(rec_path))
    assert back.returncode == 0, back.stderr
    restored = Recording.open(rec_path)
    assert restored.recording_metadata["model_file"] == GENERIC and restored.attachments == ()
    generic_sha = model.sha256_file(data.path(GENERIC))
    assert restored.provenance("kinematics").inputs["@resource/model"] == f"model:{generic_sha}"


def test_a_model_the_stages_cannot_use_is_a_one_line_error_and_changes_nothing(tmp_path, ingested):
    text = data.path(GENERIC).read_text()
    bad = tmp_path / "no_supraspinatus.osim"
    bad.write_text(text.replace('name="Supraspinatus_A"', 'name="SupraA_renamed"'))
    rec_path = _copy(ingested / "ABD01.mcap", tmp_path / "rec")
    before = rec_path.read_bytes()
    result = run_cli("run", "--model", str(bad), "--no-view", str(rec_path))
    assert_one_line_error(result, str(bad), "rotator-cuff element Supraspinatus_A")
    assert rec_path.read_bytes() == before
    result = run_cli("run", "--model", str(tmp_path), "--no-view", str(rec_path))
    assert_one_line_error(result, "option --model", "is a folder")


@pytest.mark.slow
@pytest.mark.regression
def test_a_smaller_and_a_larger_patient_solve_a_session_with_their_own_strains_and_maps(tmp_path):
    _, rec = simulated_session(tmp_path / "sim", 3.0)
    # The robot measures the patient's upper arm (the shoulder calibration: the simulator's arm is
    # the generic model's), so a model for its sessions keeps that length; the rest of the body
    # and its masses are the patient's.
    arm = f"{scaling.reference(data.path(GENERIC)).upper_arm_m:.6f}"
    results = {}
    for name, options in {"generic": (), "small": ("--mass", "50", "--height", "1.40", "--upper-arm-length", arm),
                          "large": ("--mass", "95", "--height", "1.75", "--upper-arm-length", arm)}.items():
        path = _copy(rec, tmp_path / name)
        args = ["run", "--stage", "all", str(path)]
        if options:
            _scale(tmp_path / f"{name}.osim", *options)
            args[1:1] = ["--model", str(tmp_path / f"{name}.osim")]
        result = run_cli(*args)
        assert result.returncode == 0, result.stderr
        r = Recording.open(path)
        results[name] = {t: r.read(t).values for t in (catalogue.SOLVER.topic, catalogue.TENDON_STRAIN.topic,
                                                         catalogue.MAP_STRAIN.topic)}
        assert path.with_suffix(".rrd").stat().st_size > 100_000  # the view, with the model's meshes
    for name, got in results.items():
        assert (got[catalogue.SOLVER.topic][:, 0] == 0).all(), name  # every frame solved
        assert np.isfinite(got[catalogue.TENDON_STRAIN.topic]).all()
    for name in ("small", "large"):
        for topic in (catalogue.TENDON_STRAIN.topic, catalogue.MAP_STRAIN.topic):
            a, b = results[name][topic], results["generic"][topic]
            assert np.array_equal(np.isnan(a), np.isnan(b)) or topic == catalogue.MAP_STRAIN.topic
            assert not np.allclose(a, b, atol=1e-3, equal_nan=True), (name, topic)


@pytest.mark.regression  # 8-20 s: make regression, to keep make test under 10 minutes
def test_a_model_named_in_the_session_settings_is_the_ingested_recordings_model(tmp_path):
    bag = tmp_path / "abd.mcap"
    result = run_cli("simulate", "session", "--exercise", "abduction", "--stiffness", "30", "--duration", "3",
                     "--out", str(bag))
    assert result.returncode == 0, result.stderr
    (tmp_path / "models").mkdir()
    _scale(tmp_path / "models" / "patient.osim", "--mass", "50")
    config = tmp_path / "session.toml"
    config.write_text('model = "models/patient.osim"\n')  # relative to the session file's folder
    result = run_cli("ingest", "ros2", str(bag), "--config", str(config), "--out", str(tmp_path / "rec"))
    assert result.returncode == 0, result.stderr
    rec = Recording.open(tmp_path / "rec" / "abd.mcap")
    meta = rec.recording_metadata
    assert meta["model_file"] == model_input.ATTACHED and meta["model_name"] == "patient.osim"
    assert meta["model_sha256"] == model.sha256_file(tmp_path / "models" / "patient.osim")
    assert rec.attachment(model_input.ATTACHMENT).data == (tmp_path / "models" / "patient.osim").read_bytes()
    assert rec.provenance("model").inputs["@model"] == meta["model_sha256"]
    # A model the stages cannot use, or none at the path: one line, and no recording written.
    bad = tmp_path / "models" / "bad.osim"
    bad.write_text(data.path(GENERIC).read_text().replace('name="TeresMinor"', 'name="TeresMinor_renamed"'))
    for text, fragments in (('model = "models/bad.osim"\n', ("bad.osim", "rotator-cuff element TeresMinor")),
                            ('model = "nowhere.osim"\n', (str(config), "'model'", "no such file")),
                            ('model = "../elsewhere/patient.osim"\n', (str(config), "'model'",
                                                                         "leaves the session file's folder"))):
        config.write_text(text)
        result = run_cli("ingest", "ros2", str(bag), "--config", str(config), "--out", str(tmp_path / "other"))
        assert_one_line_error(result, *fragments)
        assert not (tmp_path / "other").exists() or not any((tmp_path / "other").iterdir())
    # Live mode checks it as ingest does, before it reads the bag or records anything
    # (tests/test_live_models.py runs it with a model it can use).
    config.write_text('model = "models/bad.osim"\n')
    result = run_cli("live", "--source", f"replay:{bag}", "--config", str(config), "--record", str(tmp_path / "l.mcap"))
    assert_one_line_error(result, "session setting 'model'", str(bad), "rotator-cuff element TeresMinor")
    assert not (tmp_path / "l.mcap").exists()
