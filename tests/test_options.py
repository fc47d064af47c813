"""Bad command-line options, session configs and --set values are user errors: exit code 2, one
line naming the option, key or file, and nothing written. The CLI runs in this process
(``main([...])`` returns the exit code; argparse's usage errors exit with 2)."""

from __future__ import annotations

import dataclasses
import math
import os
from pathlib import Path

import pytest

from pipeline.runner import run as runner
from pipeline.cli import main
from pipeline.cli.live import live_settings
from pipeline.errors import PipelineError
from pipeline.robot import simulate
from pipeline.robot.session import SETTINGS, Session
from pipeline.runner.parameters import ranges
from stages import registry

from conftest import assert_one_line_error, cli_error, listing, run_cli




# --- session configs ---------------------------------------------------------------------


@pytest.mark.parametrize("content, fragments", [
    (b"\x86\x00\xff\x10binary", ["binary or non-UTF-8"]),
    ("max_gap_s = 0.1\n".encode("utf-16"), ["UTF-16"]),
    (b"max_gap_s = nan\n", ["'max_gap_s'", "nan is not a finite number"]),
    (b"max_gap_s = inf\n", ["'max_gap_s'", "inf is not a finite number"]),
    (b'max_gap_s = "0.05"\n', ["'max_gap_s'", "expected a number, got a string '0.05'"]),
    (b"max_gap_s = true\n", ["'max_gap_s'", "expected a number, got a boolean (true)"]),
    (b"max_gap_s = 0\n", ["'max_gap_s' must be positive"]),
    (b"rate_hz = -100\n", ["'rate_hz' must be 0 or more"]),
    (b"stiffness_n_per_m = -1\n", ["'stiffness_n_per_m'"]),
    (b"shoulder_in_base = [0, 0, nan]\n", ["'shoulder_in_base'", "nan is not a finite number"]),
    (b"shoulder_in_base = [0, 0]\n", ["'shoulder_in_base'", "expected 3 numbers"]),
    (b"flange_to_elbow = [0, 0, true]\n", ["'flange_to_elbow'", "expected a number"]),
    (b"humerus_in_flange = [[1, 0, 0], [0, 1, 0], [0, 0, -1]]\n", ["'humerus_in_flange'", "rotation"]),
    (b"force_torque_sensor = 1\n", ["'force_torque_sensor'", "expected true or false"]),
    (b"robot = 7\n", ["'robot'", "expected a string"]),
    (b'load = "3kg"\n', ["'load'", "no-load, 2kg"]),
    (b'robot_name = "l-b-r"\n', ["'robot_name'", "ROS name"]),
    (b"max_gap = 0.05\n", ["unknown session setting 'max_gap'"]),
    (b"[max_gap_s]\nvalue = 1\n", ["'max_gap_s'", "got a table"]),
    (b"load = \n", [":1:", "not valid TOML"]),
])
def test_a_bad_session_config_is_one_line_naming_the_file_and_the_key(capsys, tmp_path, content, fragments):
    config = tmp_path / "s.toml"
    config.write_bytes(content)
    line = cli_error(capsys, "calibrate", "shoulder", str(tmp_path / "bag.mcap"), "--config", str(config),
                     "--out", str(tmp_path / "out.toml"))
    assert f"{config}" in line
    for f in fragments:
        assert f in line, (f, line)
    assert listing(tmp_path) == ["s.toml"]


def test_a_folder_or_a_missing_file_as_session_config(capsys, tmp_path):
    folder = tmp_path / "s.toml"
    folder.mkdir()
    assert "is a folder" in cli_error(capsys, "calibrate", "shoulder", "bag.mcap", "--config", str(folder))
    assert "not found" in cli_error(capsys, "calibrate", "shoulder", "bag.mcap", "--config", str(tmp_path / "no.toml"))


def test_a_good_session_config_reads_as_before(tmp_path):
    config = tmp_path / "s.toml"
    config.write_text('shoulder_in_base = [-0.8, 0, 1]\nmax_gap_s = 1\nrate_hz = 0\nforce_torque_sensor = true\n'
                      'humerus_in_flange = [[0, 1, 0], [0, 0, -1], [-1, 0, 0]]\n')
    s = Session.from_toml(config)
    # TOML integers where a number goes are numbers (1 is 1.0), as before.
    assert s.shoulder_in_base == (-0.8, 0.0, 1.0) and s.max_gap_s == 1.0 and isinstance(s.max_gap_s, float)
    assert s.force_torque_sensor is True and s.humerus_in_flange == Session().humerus_in_flange


def test_every_default_session_setting_passes_its_own_check():
    # The table covers every field, and the defaults are within it (a recording's metadata,
    # written from a session, reads back).
    defaults = Session()
    for name, spec in SETTINGS.items():
        value = getattr(defaults, name)
        # as a recording's metadata holds it: lists, and a table for the safety profile
        spec.parse(list(value) if isinstance(value, tuple) else dataclasses.asdict(value)
                   if dataclasses.is_dataclass(value) else value)
    with pytest.raises(PipelineError, match=r"recording: session setting 'wrench_noise': nan is not a finite number"):
        Session.from_dict({"wrench_noise": math.nan}, "recording")


# --- option values -----------------------------------------------------------------------


@pytest.mark.parametrize("argv, fragment", [
    (["simulate", "session", "--exercise", "abduction", "--stiffness", "30", "--duration", "nan"], "--duration"),
    (["simulate", "session", "--exercise", "abduction", "--stiffness", "30", "--duration", "0"], "--duration"),
    (["simulate", "session", "--exercise", "abduction", "--stiffness", "30", "--seed", "-1"], "--seed"),
    (["simulate", "session", "--exercise", "abduction", "--stiffness", "inf"], "--stiffness"),
    (["simulate", "session", "--all", "--rate-hz", "nan"], "--rate-hz"),
    (["simulate", "session", "--all", "--split-s", "-1"], "--split-s"),
    (["simulate", "calibration", "--center", "0,0,0", "--out", "x.mcap", "--range-deg", "nan"], "--range-deg"),
    (["live", "--source", "replay:x.mcap", "--duration", "-1"], "--duration"),
    (["live", "--source", "replay:x.mcap", "--duration", "0"], "--duration"),
    (["live", "--source", "replay:x.mcap", "--duration", "nan"], "--duration"),
    (["live", "--source", "replay:x.mcap", "--rate", "nan"], "--rate"),
    (["maps", "render", "--ar", "nan", "--activation", "0.5"], "--ar"),
    (["maps", "render", "--ar", "0", "--activation", "nan"], "--activation"),
    (["maps", "render", "--ar", "0", "--activation", "0.5", "--threshold", "inf"], "--threshold"),
    (["run", "--window-s", "0"], "--window-s"),
    (["run", "--frames", "-5"], "--frames"),
    (["run", "--workers", "0"], "--workers"),
    (["study", "perturb", "--models", "2", "--seed", "1", "--out", "s", "--workers", "0"], "--workers"),
    (["bench", "live", "--source", "replay:x", "--duration", "nan"], "--duration"),
    (["bench", "wakeups", "--holds-over", "-1"], "--holds-over"),
    (["bench", "session", "--rate-hz", "0"], "--rate-hz"),
    (["bench", "rmr", "--repeat", "0"], "--repeat"),
    (["bench", "study", "--workers", "-2"], "--workers"),
    (["view", "x.mcap", "--web-port", "70000"], "--web-port"),
])
def test_a_bad_number_is_the_parsers_one_line_error_naming_the_option(capsys, argv, fragment):
    assert f"argument {fragment}" in cli_error(capsys, *argv)


def test_maps_render_mark_and_out_are_checked_before_any_work(capsys, tmp_path):
    base = ["maps", "render", "--ar", "0", "--activation", "0.5"]
    assert "option --mark 'abc'" in cli_error(capsys, *base, "--mark", "abc")
    assert "option --mark '10'" in cli_error(capsys, *base, "--mark", "10")
    assert "option --mark '10,nan'" in cli_error(capsys, *base, "--mark", "10,nan")
    folder = tmp_path / "maps"
    folder.mkdir()
    assert f"option --out {folder}: is a folder" in cli_error(capsys, *base, "--out", str(folder))
    # Any other name would be written with .png added: it must name the file that is written.
    assert "must name a .png file" in cli_error(capsys, *base, "--out", str(tmp_path / "map"))
    assert listing(tmp_path) == ["maps"]


# --- outputs -----------------------------------------------------------------------------


def test_a_folder_where_a_file_is_written_is_one_line_naming_the_option(capsys, tmp_path):
    folder = tmp_path / "out"
    folder.mkdir()
    assert f"option --out {folder}: is a folder" in cli_error(capsys, "export", "x.mcap", "--channel", "/a",
                                                                "--out", str(folder))
    assert f"option --out {folder}: is a folder" in cli_error(capsys, "calibrate", "shoulder", "x.mcap",
                                                                "--out", str(folder))
    assert f"option --record {folder}: is a folder" in cli_error(capsys, "live", "--source", "replay:x.mcap",
                                                                   "--record", str(folder))
    model = tmp_path / "p.osim"
    model.mkdir()
    assert f"option --out {model}: is a folder" in cli_error(capsys, "model", "scale", "--out", str(model))
    # And a file where a folder goes.
    file = tmp_path / "file"
    file.write_text("x")
    assert f"option --out {file}: is a file" in cli_error(capsys, "ingest", "ros2", "x.mcap", "--out", str(file))
    assert f"option --out-dir {file}: is a file" in cli_error(capsys, "simulate", "session", "--all",
                                                                "--out-dir", str(file))
    assert listing(tmp_path) == ["file", "out", "p.osim"] and file.read_text() == "x"


def test_view_save_naming_a_folder_is_refused(capsys, tmp_path):
    from pipeline.cli.outputs import file_target

    with pytest.raises(PipelineError, match=f"option --save {tmp_path}: is a folder, expected an .rrd file"):
        file_target("--save", tmp_path, "an .rrd file")


def test_simulate_never_replaces_a_bag_or_its_truth_without_overwrite(capsys, tmp_path):
    bag = tmp_path / "s.mcap"
    bag.write_bytes(b"a processed recording")
    args = ["simulate", "session", "--exercise", "abduction", "--stiffness", "30", "--duration", "3"]
    assert f"option --out: {bag} exists (pass --overwrite" in cli_error(capsys, *args, "--out", str(bag))
    assert bag.read_bytes() == b"a processed recording" and listing(tmp_path) == ["s.mcap"]
    # The truth beside the bag is an output too; so is a rosbag2 folder with files in it.
    bag.unlink()
    truth = tmp_path / "s.truth.parquet"
    truth.write_bytes(b"truth")
    assert "s.truth.parquet exists" in cli_error(capsys, *args, "--out", str(bag))
    rosbag = tmp_path / "folder"
    rosbag.mkdir()
    (rosbag / "metadata.yaml").write_text("x")
    assert f"{rosbag} exists" in cli_error(capsys, *args, "--out", str(rosbag))
    cal = ["simulate", "calibration", "--center=-0.8,0,0.55", "--out", str(rosbag)]
    assert f"{rosbag} exists" in cli_error(capsys, *cal)
    # --all checks its twelve outputs before it writes the first.
    out_dir = tmp_path / "bags"
    out_dir.mkdir()
    (out_dir / "flexion_K50.mcap").write_bytes(b"old")
    assert "flexion_K50.mcap exists" in cli_error(capsys, "simulate", "session", "--all", "--out-dir", str(out_dir))
    assert listing(out_dir) == ["flexion_K50.mcap"] and truth.read_bytes() == b"truth"


@pytest.mark.slow
def test_simulate_overwrite_replaces_the_bag(tmp_path):
    bag = tmp_path / "s.mcap"
    bag.write_bytes(b"old")
    args = ["simulate", "session", "--exercise", "abduction", "--stiffness", "30", "--duration", "3", "--out", str(bag)]
    assert main([*args, "--overwrite"]) == 0
    assert bag.read_bytes()[:8] != b"old" and (tmp_path / "s.truth.parquet").exists()


def test_simulation_settings_refuse_nan_and_negative_seeds():
    for bad, option in ((dict(duration=math.nan), "--duration"), (dict(stiffness=math.nan), "--stiffness"),
                        (dict(seed=-1), "--seed"), (dict(rate_hz=math.nan), "--rate-hz")):
        with pytest.raises(PipelineError, match=f"option {option}"):
            simulate.Settings(**bad).check()
    with pytest.raises(PipelineError, match="option --duration"):
        simulate.Calibration(center=(0.0, 0.0, 0.0), duration=math.nan).check()


# --- --set -------------------------------------------------------------------------------


@pytest.mark.parametrize("setting, fragment", [
    ("rmr.tau_act=nan", "nan is not a finite number"),
    ("rmr.tau_act=-1", "-1 is not above 0"),
    ("rmr.tau_act=0", "0 is not above 0"),
    ("rmr.tau_deact=inf", "inf is not a finite number"),
    ("rmr.muscle_weight=-1", "-1 is not at least 0"),
    ("kinematics.cutoff_hz=0", "0 is not above 0"),
    ("kinematics.filter_order=0", "0 is not at least 1"),
    ("kinematics.frames=1.5", "expected an int"),
    ("kinematics.scapula_weights=[1e-4, NaN, 1e-4, 1e-4]", "nan is not a finite number"),
    ("safety.threshold_pct=\"a\"", "expected a number, got 'a'"),
    ("forces.cutoff_hz=-3", "-3 is not at least 0"),
    ("live.max_lag_ms=nan", "nan is not a finite number"),
    ("live.flush_s=0", "0 is not above 0"),
    ("live.cpu_latency_us=-2", "-2 is not at least -1"),
])
def test_a_stage_parameter_out_of_its_range_is_refused(setting, fragment):
    key = setting.partition("=")[0]
    with pytest.raises(PipelineError, match="option --set") as exc:
        live_settings([setting])
    assert key in str(exc.value) and fragment in str(exc.value), str(exc.value)
    if not key.startswith("live."):  # and offline, through `pipeline run --set`
        with pytest.raises(PipelineError, match=key.replace(".", r"\.")):
            runner.apply_overrides(registry(), [setting])


def test_stage_parameters_in_range_still_go_through():
    live, stages = live_settings(["rmr.tau_act=0.02", "forces.cutoff_hz=0", "live.cpu_latency_us=-1",
                                  "kinematics.scapula_weights=[0, 1, 2, 3]"])
    assert stages.params("rmr").tau_act == 0.02 and stages.params("forces").cutoff_hz == 0.0 and live.cpu_latency_us == -1
    assert stages.params("kinematics").scapula_weights == (0.0, 1.0, 2.0, 3.0)


def test_the_maps_cadence_is_cadence_hz_and_its_old_name_still_works_with_a_warning(capsys, monkeypatch, tmp_path):
    from pipeline.cli.common import dispatch
    from pipeline.errors import OptionError
    from pipeline.runner.parameters import RenamedParameter

    with pytest.warns(RenamedParameter, match=r"^option --set maps.rate_hz: renamed maps.cadence_hz "):
        maps = next(s for s in runner.apply_overrides(registry(), ["maps.rate_hz=5"]) if s.name == "maps")
    assert maps.params.cadence_hz == 5.0 and not hasattr(maps.params, "rate_hz")
    with pytest.warns(RenamedParameter):
        assert live_settings(["maps.rate_hz=5"])[1].params("maps").cadence_hz == 5.0
    with pytest.raises(OptionError, match=r"^option --set maps.rate_hz: is the old name of maps.cadence_hz, given too"):
        runner.apply_overrides(registry(), ["maps.rate_hz=5", "maps.cadence_hz=5"])
    # On the terminal: one line, the command going on.
    monkeypatch.setenv("PIPELINE_CACHE", str(tmp_path))
    monkeypatch.delenv("PIPELINE_DEBUG", raising=False)
    assert dispatch(lambda args: runner.apply_overrides(registry(), ["maps.rate_hz=5"]) and 0, None) == 0
    assert capsys.readouterr().err == ("warning: option --set maps.rate_hz: renamed maps.cadence_hz (the old name "
                                       "still works, for now)\n")


def test_every_ranged_parameter_exists_and_its_default_is_in_range():
    from pipeline.live.engine import LiveParams
    from pipeline.runner.parameters import _number_in_range

    params = {s.name: s.params for s in registry()} | {"live": LiveParams()}
    declared = {k: v for owner, p in params.items() for k, v in ranges(p, owner).items()}
    assert len(declared) > 40  # the stages' and live mode's numbers and choices
    for key, bounds in declared.items():
        owner, name = key.split(".")
        value = getattr(params[owner], name)
        for x in value if isinstance(value, tuple) else (value,):
            if isinstance(x, str):
                assert x in bounds.get("choices", (x,)), key
            else:
                assert _number_in_range(x, bounds) == "", key
        if "length" in bounds:
            assert len(value) == bounds["length"], key


# --- a failing live run leaves nothing ------------------------------------------------------


def _journal(path: Path, writer_pid: int, monkeypatch) -> None:
    """A live journal as the recorder of the process ``writer_pid`` opens it."""
    from pipeline import catalogue
    from pipeline.live.channels import Spec
    from pipeline.live.journal import Journal

    monkeypatch.setattr(os, "getppid", lambda: writer_pid)  # the recorder's parent: the live process
    joints = Spec.of(catalogue.JOINT_POSITION, {"sample_rate_hz": "100"}, [f"A{i}" for i in range(1, 8)], raw=True)
    journal = Journal(path, {"trial": "t"}, {"source": "test"}, [joints], flush_s=0.5)
    journal.flush()
    monkeypatch.undo()
    path.with_name(f".{path.name}.lock").write_text("")  # as a finish under the recording's lock leaves it
    journal.close({"frames": "0"})


def test_a_live_run_that_fails_removes_its_own_recording_and_lock(capsys, monkeypatch, tmp_path):
    import pipeline.live.main as live_runner

    out = tmp_path / "live.mcap"

    def failing(source, *, record, **kwargs):
        _journal(record, os.getpid(), monkeypatch)
        raise PipelineError(f"{source}: the stream broke")

    monkeypatch.setattr(live_runner, "run_live", failing)
    assert "the stream broke" in cli_error(capsys, "live", "--source", "replay:x.mcap", "--record", str(out))
    assert listing(tmp_path) == []
    # An interrupt is not a failure handled here: what was recorded stays, for `pipeline recover`.

    def interrupted(source, *, record, **kwargs):
        _journal(record, os.getpid(), monkeypatch)
        raise KeyboardInterrupt

    monkeypatch.setattr(live_runner, "run_live", interrupted)
    assert main(["live", "--source", "replay:x.mcap", "--record", str(out)]) == 130
    assert out.exists()


def test_a_failing_live_run_keeps_a_recording_another_run_writes(capsys, monkeypatch, tmp_path):
    import pipeline.live.main as live_runner

    out = tmp_path / "live.mcap"

    def lost_the_race(source, *, record, **kwargs):
        # Another `pipeline live --record` of the same file opened it first.
        _journal(record, os.getpid() + 1, monkeypatch)
        raise PipelineError(f"live mode: the recorder could not open {record}")

    monkeypatch.setattr(live_runner, "run_live", lost_the_race)
    cli_error(capsys, "live", "--source", "replay:x.mcap", "--record", str(out))
    assert out.exists()


@pytest.mark.slow
def test_a_real_live_run_failing_after_its_journal_opened_leaves_no_file(tmp_path):
    bag = tmp_path / "s.mcap"
    result = run_cli("simulate", "session", "--exercise", "abduction", "--stiffness", "30", "--duration", "3",
                     "--out", str(bag))
    assert result.returncode == 0, result.stderr
    out = tmp_path / "live" / "out.mcap"
    # The frame loop made to fail: by then the recorder has opened the journal (live mode opens it
    # as soon as the replay's stamps give the rate), so there is a file to leave behind.
    code = ("import sys\nfrom pipeline.live import loop\nfrom pipeline.cli import main\n"
            "def boom(self): raise RuntimeError('the frame loop broke')\n"
            "if __name__ == '__main__':\n    loop.FrameLoop.run = boom\n    sys.exit(main(sys.argv[1:]))\n")
    script = tmp_path / "failing_live.py"
    script.write_text(code)
    import subprocess
    import sys

    result = subprocess.run([sys.executable, str(script), "live", "--source", f"replay:{bag}", "--record", str(out)],
                            capture_output=True, text=True, timeout=600)
    assert result.returncode == 1 and "the frame loop broke" in result.stderr, result.stderr
    assert not (tmp_path / "live").exists() or listing(tmp_path / "live") == []
    assert_one_line_error(run_cli("info", str(out)), str(out))
