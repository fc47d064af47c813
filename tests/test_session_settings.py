"""Session settings have physical ranges (a session file's absurd value is refused where it is
written, naming the file and the key), a session file or a recording's session JSON that cannot
be parsed is one line naming it, and the estimator's design that has no solution names its
settings. What the hostile run of round 21 found crashing or accepted."""

import json

import pytest

from pipeline.kernels import kalman
from pipeline.errors import PipelineError
from pipeline.robot.session import Session


@pytest.mark.parametrize("text, fragment", [
    # Was an OverflowError in `ingest ros2` (max_gap_s x rate to an int).
    ("max_gap_s = 1e308", "'max_gap_s' must be from 0.001 to 3600 s, got 1e+308"),
    # Was an error naming the bag ("a gap of 0.010 s ... longer than max_gap_s"), not the setting.
    ("max_gap_s = 1e-300", "'max_gap_s' must be from 0.001 to 3600 s, got 1e-300"),
    ("rate_hz = 1e308", "'rate_hz' must be 0 (from the stamps) or from 1 to 10000 Hz"),
    ("rate_hz = 99999999999999999999", "'rate_hz' must be 0 (from the stamps) or from 1 to 10000 Hz"),
    ("rate_hz = 0.5", "'rate_hz' must be 0 (from the stamps) or from 1 to 10000 Hz"),
    ("angle_noise_rad = 1e-300", "'angle_noise_rad' must be from 1e-08 to 0.1 rad"),
    # Were LinAlgError ("Failed to find a finite solution") in live mode.
    ("angle_jerk_psd = 1e308", "'angle_jerk_psd' must be from 1e-06 to 1e+06"),
    ("wrench_accel_psd = 1e-300", "'wrench_accel_psd' must be from 0.001 to 1e+09"),
    ("wrench_noise = 1e9", "'wrench_noise' must be from 0.001 to 100"),
    ("stiffness_n_per_m = 1e308", "'stiffness_n_per_m' must be from 0 to 5000 N/m"),
    # Were 'unreachable pose' errors (simulate) or accepted (ingest, calibrate), or 3 lines in live.
    ("shoulder_in_base = [1e308, 0.0, 0.0]", "'shoulder_in_base': [1e+308, 0.0, 0.0] is far from the robot base, beyond 2 m"),
    ("shoulder_in_base = [-2.5, 0.0, 0.0]", "'shoulder_in_base': [-2.5, 0.0, 0.0] is 2.5 m from the robot base, beyond 2 m"),
    ("flange_to_elbow = [0.0, 0.0, 1e300]", "'flange_to_elbow': [0.0, 0.0, 1e+300] is far from the flange, beyond 0.5 m"),
    ("shoulder_rotation_x_deg = 1e308", "'shoulder_rotation_x_deg' must be from -360 to 360 deg"),
])
def test_a_setting_beyond_its_physical_range_names_the_file_and_key(tmp_path, text, fragment):
    path = tmp_path / "s.toml"
    path.write_text(text + "\n")
    with pytest.raises(PipelineError) as info:
        Session.from_toml(path)
    assert str(info.value).startswith(f"{path}: session setting ") and fragment in str(info.value), str(info.value)


@pytest.mark.parametrize("doc", [
    {"rate_hz": 0}, {"rate_hz": 1000}, {"max_gap_s": 0.001}, {"shoulder_in_base": [-0.9, 0.0, 0.62]},
    {"shoulder_rotation_x_deg": -360}, {"angle_noise_rad": 2e-5}, {"wrench_accel_psd": 1e9},
])
def test_physical_values_at_and_inside_the_ranges_are_taken(doc):
    Session.from_dict(doc)


@pytest.mark.parametrize("text", ["x = " + "[" * 5000 + "]" * 5000, "x = " + "{a = " * 3000 + "1" + "}" * 3000])
def test_a_session_file_nested_too_deeply_is_one_line_naming_it(tmp_path, text):
    # tomllib's recursion: was a RecursionError in ingest, simulate, calibrate and live.
    path = tmp_path / "s.toml"
    path.write_text(text + "\n")
    with pytest.raises(PipelineError, match="not a session config: arrays or tables nested too deeply") as info:
        Session.from_toml(path)
    assert str(info.value).startswith(f"{path}: ")


@pytest.mark.parametrize("text, fragment", [
    ("{bad", "not valid JSON"),
    ("[" * 100000 + "]" * 100000, "JSON nested too deeply"),
    ("[1, 2]", "expected a JSON object of session settings, got a list"),
    (json.dumps({"max_gap_s": 1e308}), "session setting 'max_gap_s' must be from 0.001"),
])
def test_a_recordings_session_json_is_parsed_in_one_guarded_place(text, fragment):
    with pytest.raises(PipelineError) as info:
        Session.from_metadata({"session": text}, "rec.mcap")
    message = str(info.value)
    assert message.startswith("rec.mcap: metadata recording.session") and fragment in message, message


@pytest.mark.parametrize("order, noise, psd", [(2, 5e-5, 1e308), (1, 0.3, 1e-300), (2, 1e-300, 0.1)])
def test_a_kalman_design_without_a_solution_names_its_settings(order, noise, psd):
    # Was LinAlgError ("Failed to find a finite solution") from scipy's Riccati solver.
    with pytest.raises(PipelineError, match="the_noise .* with the_psd .* has no steady-state gain"):
        kalman.KalmanTracker(order, 100.0, noise, psd, 3, names=("the_noise", "the_psd"))


@pytest.mark.parametrize("rate_hz", [1.0, 10000.0])
@pytest.mark.parametrize("key", ["angle", "wrench"])
def test_the_estimator_solves_over_the_whole_range_of_its_settings(rate_hz, key):
    ranges = {"angle": (2, "angle_noise_rad", "angle_jerk_psd"), "wrench": (1, "wrench_noise", "wrench_accel_psd")}
    from pipeline.robot.session import SETTINGS

    order, noise, psd = ranges[key]
    for n in (SETTINGS[noise].minimum, SETTINGS[noise].maximum):
        for p in (SETTINGS[psd].minimum, SETTINGS[psd].maximum):
            assert kalman.steady_gain(order, 1 / rate_hz, n, p).shape == (order + 1,)


@pytest.mark.parametrize("text, fragment", [
    ('robot_name = "7lbr"', "'robot_name' is '7lbr', expected a ROS name"),
    ('robot_name = "\u00e9\u00e9"', "'robot_name' is '\u00e9\u00e9', expected a ROS name"),
    ('joint_states_topic = "not a topic"', "'joint_states_topic' is 'not a topic', expected a ROS topic"),
    ('wrench_topic = "lbr/wrench"', "'wrench_topic' is 'lbr/wrench', expected a ROS topic"),
    ('state_topic = "/lbr//state"', "'state_topic' is '/lbr//state', expected a ROS topic"),
])
def test_names_and_topics_are_what_ros_2_allows(tmp_path, text, fragment):
    path = tmp_path / "s.toml"
    path.write_text(text + "\n", encoding="utf-8")
    with pytest.raises(PipelineError, match=fragment):
        Session.from_toml(path)


def test_the_stacks_names_and_topics_are_taken():
    s = Session.from_dict({"robot_name": "lbr_2", "joint_states_topic": "/r1/joint_states", "wrench_topic": ""})
    assert s.joint_states_topic == "/r1/joint_states" and s.wrench_topic == "/lbr_2/force_torque_broadcaster/wrench"


@pytest.mark.parametrize("text, fragment", [("{bad", "not valid JSON"), ("[" * 100000, "JSON nested too deeply")])
def test_live_replay_takes_the_session_through_the_guarded_parse(tmp_path, text, fragment):
    # live/sources.py parsed it itself (without the depth guard); runner.py and calibration.py unguarded.
    from pipeline.live.sources import _replayed_session

    with pytest.raises(PipelineError, match=f"^{tmp_path / 's.mcap'}: metadata recording.session: {fragment}"):
        _replayed_session(tmp_path / "s.mcap", {"session": text})


def test_a_utf8_byte_order_mark_is_harmless(tmp_path):
    path = tmp_path / "s.toml"
    path.write_bytes(b"\xef\xbb\xbfmax_gap_s = 0.08\n")  # was "s.toml:1: not valid TOML (Invalid statement)"
    assert Session.from_toml(path).max_gap_s == 0.08


@pytest.mark.parametrize("model, fragment", [(".", "is a folder, not a model file"), ("/dev/null", "is not a regular file")])
def test_a_model_that_is_no_file_says_what_it_is(tmp_path, model, fragment):
    path = tmp_path / "s.toml"
    path.write_text(f'model = "{model}"\n')
    with pytest.raises(PipelineError, match=f"^{path}: session setting 'model' '{model}': {fragment}"):
        Session.from_toml(path)


def test_two_kinds_of_message_on_one_topic_is_a_contradiction(tmp_path):
    from pipeline.robot.session import Session

    path = tmp_path / "s.toml"
    path.write_text('joint_states_topic = "/lbr/force_torque_broadcaster/wrench"\n')
    with pytest.raises(PipelineError, match=r"s.toml: session settings 'joint_states_topic' and 'wrench_topic' are both "
                                            r"'/lbr/force_torque_broadcaster/wrench'"):
        Session.from_toml(path)


@pytest.mark.parametrize("text", ['exercise = "abduction\\nrm -rf"', 'exercise = "a\\u0000b"', f'exercise = "{"x" * 5000}"'])
def test_a_name_with_a_line_break_a_nul_or_a_megabyte_is_refused(tmp_path, text):
    from pipeline.robot.session import Session

    path = tmp_path / "s.toml"
    path.write_text(text + "\n")
    with pytest.raises(PipelineError, match=r"s.toml: session setting 'exercise' is .*expected printable text"):
        Session.from_toml(path)
