"""The patient's safety profile: written in the session file, carried into the recording by
ingest, and the one source of the thresholds the maps and the guidance use; a run's --set over
it; every wrong value one line naming the file and the setting."""

import dataclasses
import json

import numpy as np
import pytest

from pipeline import catalogue
from pipeline.errors import PipelineError
from pipeline.recording import Recording
from pipeline.robot.session import Session
from pipeline.runner import run as runner
from pipeline.safety import Safety, SafetyError, SafetySettings
from stages import registry

from conftest import assert_one_line_error, run_cli

N = len(catalogue.RC_ELEMENTS)


def test_an_element_is_set_before_its_muscle_and_the_muscle_before_the_default():
    profile = Safety(threshold_pct=4.0, thresholds_pct=(("Supraspinatus_A", 2.5), ("Supraspinatus", 3.0),
                                                        ("Infraspinatus", 6.0)))
    expected = {"Infraspinatus_I": 6.0, "Infraspinatus_S": 6.0, "Supraspinatus_P": 3.0, "Supraspinatus_A": 2.5}
    assert profile.per_element() == tuple(expected.get(e, 4.0) for e in catalogue.RC_ELEMENTS)


def test_the_profile_reads_back_from_the_recordings_session_json(tmp_path):
    path = tmp_path / "session.toml"
    path.write_text('exercise = "abduction"\n[safety]\nthreshold_pct = 4.5\nthresholds_pct = { TeresMinor = 2 }\n'
                    'max_force_n = 6\nmax_estimate_age_ms = 20\n')
    session = Session.from_toml(path)
    assert session.safety == Safety(threshold_pct=4.5, thresholds_pct=(("TeresMinor", 2.0),), max_force_n=6.0,
                                    max_estimate_age_ms=20.0)
    meta = {"session": json.dumps(dataclasses.asdict(session))}  # as ingest and live write it
    assert Session.from_metadata(meta).safety == session.safety
    assert json.loads(json.dumps(session.safety.as_table()))["thresholds_pct"] == {"TeresMinor": 2.0}


@pytest.mark.parametrize("table, fragment", [
    ("threshold_pct = 0", "session setting 'safety.threshold_pct' must be above 0 and at most 100, got 0"),
    ("threshold_pct = true", "session setting 'safety.threshold_pct': expected a number, got True"),
    ("thresholds_pct = { Deltoid = 2 }", "session setting 'safety.thresholds_pct' names 'Deltoid', no rotator-cuff"),
    ("thresholds_pct = { Supraspinatus = 200 }", "'safety.thresholds_pct.Supraspinatus' must be above 0 and at most 100"),
    ("thresholds_pct = 3", "'safety.thresholds_pct': expected a table of NAME = threshold (%)"),
    ("horizon_s = nan", "'safety.horizon_s' is nan, not a finite number"),
    ("max_force_n = -1", "'safety.max_force_n' must be from 0 to 50, got -1"),
    ("ramp_s = 1", "'safety.ramp_s' is no safety setting (known: threshold_pct, thresholds_pct"),
])
def test_a_wrong_safety_setting_is_one_line_naming_the_file_and_the_setting(tmp_path, table, fragment):
    path = tmp_path / "session.toml"
    path.write_text(f"[safety]\n{table}\n")
    with pytest.raises(PipelineError) as exc:
        Session.from_toml(path)
    message = str(exc.value)
    assert message.startswith(f"{path}: ") and fragment in message and "\n" not in message, message


def test_a_safety_error_pickles_whole():
    import pickle

    back = pickle.loads(pickle.dumps(SafetyError("horizon_s", " must be above 0 and at most 10, got 0")))
    assert (back.name, back.detail, str(back)) == ("horizon_s", " must be above 0 and at most 10, got 0",
                                                  "horizon_s must be above 0 and at most 10, got 0")


def test_a_runs_settings_lie_over_the_recordings_profile():
    own = Safety(threshold_pct=4.0, thresholds_pct=(("Supraspinatus", 2.0),), horizon_s=0.5)
    run = SafetySettings.parse({"threshold_pct": "3", "max_force_n": "5"})
    assert run.over(own) == dataclasses.replace(own, threshold_pct=3.0, max_force_n=5.0)
    # A table given is laid over the recording's: the names it gives change, the others stay.
    named = SafetySettings.parse({"thresholds_pct": '{"TeresMinor": 1.5, "Supraspinatus_P": 2.5}'})
    per = dict(zip(catalogue.RC_ELEMENTS, named.over(own).per_element()))
    assert (per["Supraspinatus_A"], per["Supraspinatus_P"], per["TeresMinor"], per["Infraspinatus_I"]) == (2.0, 2.5, 1.5, 4.0)
    with pytest.raises(SafetyError, match="must be above 0"):
        SafetySettings.parse({"threshold_pct": "0"})


@pytest.fixture(scope="module")
def profiled(tmp_path_factory):
    """A simulated abduction ingested with a session file whose profile gives the supraspinatus a
    threshold of its own, processed up to the maps and the guidance."""
    folder = tmp_path_factory.mktemp("profiled")
    config = folder / "session.toml"
    config.write_text("[safety]\nthreshold_pct = 1.0\nthresholds_pct = { Supraspinatus = 0.6 }\n")
    bag = folder / "abd.mcap"
    result = run_cli("simulate", "session", "--exercise", "abduction", "--stiffness", "30", "--duration", "3",
                     "--out", str(bag))
    assert result.returncode == 0, result.stderr
    result = run_cli("ingest", "ros2", str(bag), "--config", str(config), "--out", str(folder / "rec"))
    assert result.returncode == 0, result.stderr
    rec = folder / "rec" / "abd.mcap"
    result = run_cli("run", "--stage", "all", "--no-view", str(rec))
    assert result.returncode == 0, result.stderr
    return rec


@pytest.mark.slow
def test_the_maps_and_the_guidance_use_the_sessions_profile_and_a_runs_set_over_it(profiled):
    expected = Safety(threshold_pct=1.0, thresholds_pct=(("Supraspinatus", 0.6),)).per_element()
    rec = Recording.open(profiled)
    for spec in (catalogue.MAP_UNSAFE, catalogue.THRESHOLD_CROSSINGS, catalogue.GUIDANCE_ZONE):
        assert json.loads(rec.read(spec.topic).attrs["threshold_pct"]) == list(expected), spec.topic
    strain = rec.read(catalogue.TENDON_STRAIN.topic).values
    zone = rec.read(catalogue.GUIDANCE_ZONE.topic).values
    assert ((zone == 2) == (strain > np.array(expected))).all()
    crossings = rec.read(catalogue.THRESHOLD_CROSSINGS.topic)
    assert len(crossings) > 0  # the abduction's strains (0.2-1.3 %) cross these thresholds
    # The run's own setting: the stages are stale and rerun; the session's table stays.
    stages = runner.plan(runner.apply_overrides(registry(), ["safety.threshold_pct=1.2"]), "maps")
    ran = {r.stage: r for r in runner.run(profiled, stages)}
    assert ran["maps"].status == "ran" and ran["maps"].reason == "parameters changed"
    assert ran["strain"].status == "fresh"
    again = Safety(threshold_pct=1.2, thresholds_pct=(("Supraspinatus", 0.6),)).per_element()
    assert json.loads(Recording.open(profiled).read(catalogue.MAP_UNSAFE.topic).attrs["threshold_pct"]) == list(again)


@pytest.mark.slow
def test_a_wrong_run_setting_is_refused_before_the_recording_is_touched(profiled):
    before = profiled.read_bytes()
    assert_one_line_error(run_cli("run", "--stage", "maps", "--set", 'safety.thresholds_pct={"Deltoid": 2}', "--no-view",
                                  str(profiled)), "option --set safety.thresholds_pct=", "names 'Deltoid'")
    assert profiled.read_bytes() == before


def test_thresholds_by_name_are_the_profiles_settings():
    from pipeline.cli.common import threshold_settings

    assert threshold_settings(["Supraspinatus_A=3", "2.5", "Infraspinatus=4"], ["rmr.x=1"]) == \
        ["rmr.x=1", "safety.threshold_pct=2.5", 'safety.thresholds_pct={"Supraspinatus_A": 3.0, "Infraspinatus": 4.0}']
    assert threshold_settings(None, ["a.b=1"]) == ["a.b=1"]
    profile = SafetySettings.parse({"thresholds_pct": '{"Supraspinatus_A": 3.0, "Infraspinatus": 4.0}'}).over(Safety())
    per = dict(zip(catalogue.RC_ELEMENTS, profile.per_element()))
    assert per["Supraspinatus_A"] == 3.0 and per["Infraspinatus_S"] == 4.0 and per["TeresMinor"] == 5.0


@pytest.mark.slow
def test_a_run_takes_thresholds_by_name_and_refuses_wrong_ones_in_one_line(profiled):
    before = profiled.read_bytes()
    for args, fragments in ((["--threshold", "Deltoid=2"], ("--threshold", "'Deltoid' is no rotator-cuff")),
                            (["--threshold", "Supraspinatus_A=abc"], ("--threshold", "a number")),
                            (["--threshold", "Supraspinatus_A=0"], ("--threshold", "above 0")),
                            (["--threshold", "2", "--threshold", "3"], ("--threshold", "given twice")),
                            (["--threshold", "2", "--set", "safety.threshold_pct=3"], ("--threshold", "not both"))):
        assert_one_line_error(run_cli("run", "--stage", "maps", "--no-view", *args, str(profiled)), *fragments)
    assert profiled.read_bytes() == before
    result = run_cli("run", "--stage", "maps", "--no-view", "--threshold", "Supraspinatus_A=0.7", "--threshold", "1.1",
                     str(profiled))
    assert result.returncode == 0, result.stderr
    expected = Safety(threshold_pct=1.1, thresholds_pct=(("Supraspinatus", 0.6), ("Supraspinatus_A", 0.7))).per_element()
    got = json.loads(Recording.open(profiled).read(catalogue.MAP_UNSAFE.topic).attrs["threshold_pct"])
    assert got == list(expected) and got[catalogue.RC_ELEMENTS.index("Supraspinatus_A")] == 0.7
    assert got[catalogue.RC_ELEMENTS.index("Supraspinatus_P")] == 0.6  # the session's muscle value kept under it
