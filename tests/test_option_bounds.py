"""Options and --set values out of their physical or practical range, outputs through a file,
and outputs onto an input: each is the one-line error naming the option (exit code 2), before any
work, and nothing is written. The CLI runs in this process (``main([...])``)."""

from __future__ import annotations

from pathlib import Path

import pytest

from pipeline.runner import run as runner
from pipeline.cli.live import live_settings
from pipeline.errors import PipelineError
from stages import registry

from conftest import cli_error, listing
from pipeline import catalogue




SESSION = ["simulate", "session", "--exercise", "abduction", "--stiffness", "30"]


# --- option values: upper bounds as well as lower ones -----------------------------------------


@pytest.mark.parametrize("argv, fragment", [
    (["live", "--source", "replay:x.mcap", "--rate", "1e-300"], "argument --rate: 1e-300 is not at least 0.01 (expected at least 0.01 and at most 100)"),
    (["live", "--source", "replay:x.mcap", "--rate", "1e308"], "argument --rate: 1e308 is above the maximum 100"),
    (["bench", "live", "--source", "replay:x", "--rate", "1e-300"], "argument --rate"),
    ([*SESSION, "--duration", "1e7", "--out", "x.mcap"], "argument --duration: 1e7 is above the maximum 3600 (expected above 0 and at most 3600 s)"),
    ([*SESSION, "--duration", "1e308", "--out", "x.mcap"], "argument --duration: 1e308 is above the maximum 3600"),
    ([*SESSION, "--split-s", "1e-300", "--out", "x"], "argument --split-s: 1e-300 is not at least 1 (expected 0 or at least 1 and at most 3600 s)"),
    ([*SESSION, "--rate-hz", "1e308", "--out", "x.mcap"], "argument --rate-hz"),
    (["simulate", "session", "--exercise", "abduction", "--stiffness", "1e308", "--out", "x.mcap"],
     "argument --stiffness: 1e308 is above the maximum 5000"),
    (["simulate", "calibration", "--center=-0.8,0,0.5", "--duration", "1e9", "--out", "c.mcap"], "argument --duration"),
    (["simulate", "calibration", "--center=-0.8,0,0.5", "--range-deg", "1e308", "--out", "c.mcap"], "argument --range-deg"),
    (["run", "--window-s", "1e-300"], "argument --window-s: 1e-300 is not at least 0.1"),
    (["run", "--window-s", "1e308"], "argument --window-s"),
    (["maps", "render", "--ar", "0", "--activation", "0.5", "--threshold", "-5"], "argument --threshold: -5 is not above 0"),
    (["maps", "render", "--ar", "0", "--activation", "0.5", "--threshold", "1e308"], "argument --threshold"),
    (["bench", "session", "--duration", "1e308"], "argument --duration: 1e308 is above the maximum 3600"),
    (["bench", "session", "--rate-hz", "1e308"], "argument --rate-hz"),
    (["bench", "wakeups", "--duration", "1e308"], "argument --duration: 1e308 is above the maximum 86400"),
    (["bench", "wakeups", "--realtime-priority", "1000"], "argument --realtime-priority: 1000 is above the maximum 99"),
])
def test_an_option_beyond_its_range_is_the_parsers_error_naming_it(capsys, argv, fragment):
    assert fragment in cli_error(capsys, *argv)


@pytest.mark.parametrize("options, fragment", [
    (["--models", "999999999999999999999999999999"], "option --models 999999999999999999999999999999: at most 100000"),
    (["--models", "2", "--max-radius", "1e308"], "option --max-radius 1e+308: at most 0.1 m"),
    (["--models", "2", "--max-rmse", "1e308"], "option --max-rmse 1e+308: at most 0.1 m"),
])
def test_a_study_beyond_its_bounds_is_refused_before_the_dataset_or_a_cluster(capsys, tmp_path, monkeypatch, options,
                                                                             fragment):
    monkeypatch.setenv("PIPELINE_DATA", str(tmp_path / "nowhere"))  # the bound comes first
    line = cli_error(capsys, "study", "perturb", "--seed", "1", "--out", str(tmp_path / "st"), *options)
    assert fragment in line, line
    assert listing(tmp_path) == []


def test_in_range_values_still_parse():
    from pipeline.cli.common import between

    assert between(0.0, 3600.0, above=True)("3600") == 3600.0
    assert between(1.0, 3600.0, zero=True)("0") == 0.0
    assert between(0.01, 100.0)("0.01") == 0.01


def test_a_shoulder_centre_beyond_the_robots_reach_is_refused(capsys, tmp_path):
    out = tmp_path / "c.mcap"
    line = cli_error(capsys, "simulate", "calibration", "--center", "1e308,0,0", "--out", str(out))
    assert "option --center" in line and "at most 2 m" in line
    assert listing(tmp_path) == []


@pytest.mark.parametrize("mark, fragment", [
    ("1,2,3", "option --mark '1,2,3': expected PE,SE"),
    ("1e308,0", "option --mark '1e308,0': plane of elevation 1e+308 deg is outside the map's"),
    ("0,-1e308", "elevation -1e+308 deg is outside the map's"),
])
def test_a_map_mark_must_be_two_angles_on_the_map(capsys, tmp_path, mark, fragment):
    out = tmp_path / "m.png"
    assert fragment in cli_error(capsys, "maps", "render", "--ar", "0", "--activation", "0.5", "--mark", mark,
                                 "--out", str(out))
    assert listing(tmp_path) == []


@pytest.mark.parametrize("options, fragment", [
    (("--mass", "1e308"), "option --mass 1e+308: must be 1 to 500 kg"),
    (("--height", "170"), "option --height 170: must be 0.5 to 2.75 m"),
    (("--upper-arm-length", "1e300"), "option --upper-arm-length 1e+300: must be 0.1 to 0.6 m"),
    (("--forearm-length", "250"), "option --forearm-length 250: must be 0.08 to 0.5 m"),
])
def test_a_patient_out_of_a_persons_range_is_refused(capsys, tmp_path, options, fragment):
    assert fragment in cli_error(capsys, "model", "scale", "--out", str(tmp_path / "p.osim"), *options)
    assert listing(tmp_path) == []


def test_a_damaged_static_trc_is_the_readers_error_not_opensims(capsys, tmp_path):
    trc = tmp_path / "g.trc"
    trc.write_text("garbage\nnot a trc\n\n\n\n\n")
    line = cli_error(capsys, "model", "scale", "--out", str(tmp_path / "p.osim"), "--static", str(trc),
                     "--time-range", "0,1")
    assert line.startswith(f"error: {trc}") and "OpenSim" not in line and "RuntimeError" not in line
    assert listing(tmp_path) == ["g.trc"]


def test_a_replay_folder_that_is_not_a_bag_names_source(capsys, tmp_path):
    (tmp_path / "other.mcap").write_bytes(b"x")
    line = cli_error(capsys, "live", "--source", f"replay:{tmp_path}", "--duration", "1")
    assert line.startswith(f"error: option --source replay:{tmp_path}: a bag folder without metadata.yaml"), line


# --- --set: maxima, choices, lengths, nesting ----------------------------------------------------


DEEP = "[" * 100_000 + "]" * 100_000


@pytest.mark.parametrize("setting, fragment", [
    ("kinematics.source=bogus", "unknown source 'bogus' (one of ik, reference, robot)"),
    ("kinematics.method=bogus", "unknown method 'bogus' (one of zero_phase, causal, kalman)"),
    ("strain.path_model=bogus", "unknown path_model 'bogus' (one of repaired, opensim)"),
    ("rmr.solver=bogus", "unknown solver 'bogus' (one of clarabel, slsqp)"),
    ("forces.source=bogus", "unknown source 'bogus' (one of auto, wrench, torque)"),
    ("rmr.theta_max_deg=1e308", "is above the maximum 90"),
    ("rmr.theta_max_deg=91", "91 is above the maximum 90"),
    ("rmr.rank_tol=1e308", "is above the maximum 0.01"),
    ("maps.quantum_pct=1e-300", "1e-300 is not at least 1e-06"),
    ("kinematics.filter_order=100000", "100000 is above the maximum 8"),
    ("kinematics.cutoff_hz=1e308", "is above the maximum 500"),
    ("kinematics.scapula_weights=[]", "expected a list of 4 values, got 0"),
    ("kinematics.scapula_weights=[1, 2, 3, 4, 5]", "expected a list of 4 values, got 5"),
    (f"kinematics.scapula_weights={DEEP}", "expected a list of numbers"),
    ("safety.threshold_pct=0", "must be above 0 and at most 100, got 0"),
    ("safety.threshold_pct=101", "must be above 0 and at most 100, got 101"),
    ('safety.thresholds_pct={"Deltoid": 3}', "names 'Deltoid', no rotator-cuff muscle (Infraspinatus"),
    ('safety.thresholds_pct={"Supraspinatus_A": -1}', ": Supraspinatus_A must be above 0"),
    ("safety.max_force_n=51", "must be from 0 to 50, got 51"),
    ("safety.max_estimate_age_ms=0", "must be from 1 to 1000, got 0"),
    (f"safety.thresholds_pct={DEEP}", "not a JSON value"),
    ("rmr.hanging_free_rows=" + DEEP, "expected a list of strings"),
])
def test_a_set_value_beyond_its_range_or_choices_is_refused(setting, fragment):
    key = setting.partition("=")[0]
    for apply in (lambda: runner.apply_overrides(registry(), [setting]), lambda: live_settings([setting])):
        with pytest.raises(PipelineError) as exc:
            apply()
        message = str(exc.value)
        assert message.startswith(f"option --set {key}="), message
        assert fragment in message and len(message) < 300 and "\n" not in message, message


@pytest.mark.parametrize("old", ["maps.threshold_pct", "guidance.threshold_pct", "guidance.max_force_n"])
def test_a_threshold_set_on_a_stage_says_where_it_is_set_now(old):
    with pytest.raises(PipelineError) as exc:
        runner.apply_overrides(registry(), [f"{old}=[5, 5, 5, 5, 5, 5, 5, 5]"])
    assert str(exc.value).startswith(f"option --set {old}: is now the patient's safety profile's: --set safety.")


@pytest.mark.parametrize("setting, fragment", [
    ("live.workers=64", "64 is above the maximum 1"),
    ("live.realtime_priority=1000", "1000 is above the maximum 99"),
    ("live.queue_frames=99999999999999", "99999999999999 is above the maximum 10000000"),
    ("live.rehearse_frames=100000000", "100000000 is above the maximum 10000"),
    ("live.rate_hz=1e308", "is above the maximum 10000"),
    ("live.recorder_nice=100", "100 is above the maximum 19"),
])
def test_a_live_parameter_beyond_its_range_is_refused(setting, fragment):
    key = setting.partition("=")[0]
    with pytest.raises(PipelineError) as exc:
        live_settings([setting])
    assert str(exc.value).startswith(f"option --set {key}=") and fragment in str(exc.value), str(exc.value)


def test_a_shorthand_and_a_set_of_the_same_parameter_are_refused(capsys):
    # Otherwise the --set value is replaced by the shorthand's without being looked at.
    line = cli_error(capsys, "run", "x.mcap", "--kinematics", "reference", "--set", "kinematics.source=bogus")
    assert "options --kinematics and --set kinematics.source" in line


def test_ranges_are_declared_in_the_params_dataclasses():
    import dataclasses

    from pipeline.kernels.kinematics import Params
    from pipeline.live.engine import LiveParams
    from pipeline.runner.parameters import override_params

    meta = {f.name: f.metadata for f in dataclasses.fields(Params)}
    assert meta["filter_order"]["maximum"] == 8 and "ik" in meta["source"]["choices"]
    assert {f.name: f.metadata for f in dataclasses.fields(LiveParams)}["realtime_priority"]["maximum"] == 99

    # Any frozen dataclass declares them the same way, and --set honours them.
    @dataclasses.dataclass(frozen=True)
    class Own:
        k: float = dataclasses.field(default=1.0, metadata={"minimum": 0.5, "maximum": 2.0})

    assert override_params(Own(), {"k": "2"}, "own", "own").k == 2.0
    with pytest.raises(PipelineError, match=r"option --set own\.k=3: 3 is above the maximum 2 \(expected 0\.5 to 2\)"):
        override_params(Own(), {"k": "3"}, "own", "own")


# --- outputs: through a file, onto an input ------------------------------------------------------


def _file(tmp_path: Path) -> Path:
    f = tmp_path / "f"
    f.write_text("a file")
    return f


@pytest.mark.parametrize("argv, option", [
    (["export", "x.mcap", "--channel", catalogue.MARKERS.topic, "--out", "{f}/o.csv"], "--out"),
    (["export", "x.mcap", "--channel", catalogue.MARKERS.topic, "--out", "{f}/deeper/o.parquet"], "--out"),
    (["calibrate", "shoulder", "cal.mcap", "--out", "{f}/n.toml"], "--out"),
    (["maps", "render", "--ar", "0", "--activation", "0.5", "--out", "{f}/m.png"], "--out"),
    (["model", "scale", "--out", "{f}/p.osim"], "--out"),
    (["ingest", "seth2019", "--trial", "ABD01", "--out", "{f}/sub"], "--out"),
    (["ingest", "ros2", "s.mcap", "--out", "{f}/sub"], "--out"),
    ([*SESSION, "--duration", "3", "--out", "{f}/x.mcap"], "--out"),
    (["simulate", "session", "--all", "--out-dir", "{f}/bags"], "--out-dir"),
    (["simulate", "calibration", "--center=-0.8,0,0.5", "--out", "{f}/c.mcap"], "--out"),
    (["live", "--source", "replay:s.mcap", "--record", "{f}/x.mcap"], "--record"),
])
def test_an_output_whose_folder_is_a_file_is_refused_before_any_work(capsys, tmp_path, argv, option):
    f = _file(tmp_path)
    argv = [a.replace("{f}", str(f)) for a in argv]
    line = cli_error(capsys, *argv)
    assert line.startswith(f"error: option {option} {f}/") and f"{f} is a file, not a folder" in line, line
    assert listing(tmp_path) == ["f"] and f.read_text() == "a file"


def test_calibrate_never_writes_over_its_bag(capsys, tmp_path):
    bag = tmp_path / "cal.mcap"
    bag.write_bytes(b"the bag")
    line = cli_error(capsys, "calibrate", "shoulder", str(bag), "--out", str(bag))
    assert f"option --out {bag}: expected a session config file (SESSION.toml), a name ending in .toml" in line
    odd = tmp_path / "cal.toml"  # a bag by any name
    odd.write_bytes(b"the bag")
    line = cli_error(capsys, "calibrate", "shoulder", str(odd), "--out", str(odd))
    assert f"option --out {odd}: is the input {odd}" in line
    assert bag.read_bytes() == odd.read_bytes() == b"the bag"


def test_ingest_ros2_never_writes_over_its_bag(capsys, tmp_path):
    bag = tmp_path / "s.mcap"
    bag.write_bytes(b"the bag")
    for extra in ([], ["--overwrite"]):
        line = cli_error(capsys, "ingest", "ros2", str(bag), "--out", str(tmp_path), *extra)
        assert f"option --out {bag}: is the input {bag}" in line
    assert bag.read_bytes() == b"the bag" and listing(tmp_path) == ["s.mcap"]


def test_model_scale_never_writes_over_the_model_it_scales(capsys, tmp_path):
    generic = tmp_path / "g.osim"
    generic.write_text("<OpenSimDocument/>")
    line = cli_error(capsys, "model", "scale", "--from", str(generic), "--out", str(generic), "--overwrite")
    assert f"option --out {generic}: is the input" in line
    assert generic.read_text() == "<OpenSimDocument/>"


def test_export_never_writes_over_its_recording(capsys, tmp_path):
    rec = tmp_path / "r.csv"
    rec.write_text("not a recording, but the file export was given")
    line = cli_error(capsys, "export", str(rec), "--channel", catalogue.MARKERS.topic, "--out", str(rec))
    assert f"option --out {rec}: is the input {rec}" in line


def test_simulate_never_writes_over_its_session_config(capsys, tmp_path):
    config = tmp_path / "s.mcap"  # a session config with a bag's name: the bag would replace it
    config.write_text("max_gap_s = 0.1\n")
    line = cli_error(capsys, *SESSION, "--duration", "3", "--config", str(config), "--out", str(config),
                     "--overwrite")
    assert f"option --out {config}: is the input {config}" in line
    assert config.read_text() == "max_gap_s = 0.1\n"


@pytest.mark.parametrize("settings", [["rmr.tau_act=0.01", "rmr.tau_act=0.02"], ["live.max_lag_ms=50", "live.max_lag_ms=9"]])
def test_a_set_key_given_twice_is_refused(settings):
    # Otherwise the first value would be neither checked nor used, without a word.
    key = settings[0].partition("=")[0]
    with pytest.raises(PipelineError, match=f"option --set {key} given twice"):
        live_settings(settings)
    if not key.startswith("live."):
        with pytest.raises(PipelineError, match=f"option --set {key} given twice"):
            runner.apply_overrides(registry(), settings)


@pytest.mark.parametrize("argv, fragment", [
    (["view", "r.mcap", "--save", "v.txt", "--no-spawn"], "option --save v.txt: expected an .rrd file, a name ending in .rrd"),
    (["calibrate", "shoulder", "cal.mcap", "--out", "n.mcap"], "option --out n.mcap: expected a session config file"),
    (["simulate", "calibration", "--center=-0.8,0,0.5", "--range-deg", "1e-300", "--out", "c.mcap"],
     "argument --range-deg: 1e-300 is not at least 5"),
])
def test_an_output_named_for_another_format_or_a_still_calibration_is_refused(capsys, tmp_path, monkeypatch, argv, fragment):
    monkeypatch.chdir(tmp_path)
    assert fragment in cli_error(capsys, *argv)
    assert listing(tmp_path) == []
