"""What a user sees when something goes wrong: one line, and no noise before it."""

import warnings
from pathlib import Path

import numpy as np

from pipeline.cli.common import dispatch
from pipeline.errors import PipelineError


def test_warnings_go_to_the_log_not_the_terminal(capfd, tmp_path, monkeypatch):
    monkeypatch.setenv("PIPELINE_CACHE", str(tmp_path / "cache"))
    monkeypatch.delenv("PIPELINE_DEBUG", raising=False)

    def command(args):
        with np.errstate(all="warn"):
            np.log(np.zeros(1))
        warnings.warn("a library's deprecation")
        raise PipelineError("x.trc:3: 'abc' is not a number")

    assert dispatch(command, None) == 2
    captured = capfd.readouterr()
    assert captured.out == ""
    assert captured.err == "error: x.trc:3: 'abc' is not a number\n"
    log = (tmp_path / "cache" / "pipeline.log").read_text()
    assert "RuntimeWarning: divide by zero encountered in log" in log
    assert "UserWarning: a library's deprecation" in log


def test_a_damaged_truth_table_is_one_line_naming_it(tmp_path):
    import pytest

    from pipeline.live.compare import load_truth
    from pipeline.recording import Recording

    from conftest import make_signal_recording

    rec_path = tmp_path / "s.mcap"
    make_signal_recording(rec_path)
    rec = Recording.open(rec_path)
    truth = tmp_path / "s.truth.parquet"
    truth.write_bytes(b"PAR1" + bytes(100) + b"PAR1")
    with pytest.raises(PipelineError, match=r"s\.truth\.parquet: not a readable parquet table"):
        load_truth(truth, rec)
    # A readable table whose column holds text, lists or records where numbers belong.
    import pandas as pd

    from pipeline.live.compare import TRUTH_COLUMNS

    for odd in (["abc", "def"], [[1.0], [2.0]], [{"a": 1}, {"a": 2}]):
        table = pd.DataFrame({c: [0.0, 0.01] for c in TRUTH_COLUMNS})
        table["time"] = odd
        table.to_parquet(truth)
        with pytest.raises(PipelineError, match=r"s\.truth\.parquet: column time holds \w+ values, not numbers"):
            load_truth(truth, rec)


def test_a_session_files_model_path_stays_in_its_folder(tmp_path):
    import pytest

    from pipeline.robot.session import Session

    (tmp_path / "outside.osim").write_text("<OpenSimDocument/>")
    (tmp_path / "s").mkdir()
    config = tmp_path / "s" / "session.toml"
    config.write_text('model = "../outside.osim"\n')
    with pytest.raises(PipelineError, match=r"session\.toml: session setting 'model' '\.\./outside\.osim' leaves the "
                                            r"session file's folder"):
        Session.from_toml(config)
    config.write_text(f'model = "{tmp_path / "outside.osim"}"\n')  # an absolute path is the user's own choice
    assert Session.from_toml(config).model == str(tmp_path / "outside.osim")


def _export_error(capsys, tmp_path, out) -> str:
    from conftest import cli_error, make_signal_recording

    if not (tmp_path / "r.mcap").exists():
        make_signal_recording(tmp_path / "r.mcap")
    return cli_error(capsys, "export", str(tmp_path / "r.mcap"), "--channel", "/signal", "--out", str(out))


def test_an_output_through_a_dangling_or_looping_link_is_refused(capsys, tmp_path):
    (tmp_path / "dangling").symlink_to(tmp_path / "nowhere")
    (tmp_path / "loop").symlink_to(tmp_path / "loop")
    for link in ("dangling", "loop"):
        line = _export_error(capsys, tmp_path, tmp_path / link / "o.csv")
        assert f"{tmp_path / link} is a symbolic link to nothing" in line, line
    assert sorted(p.name for p in tmp_path.iterdir()) == ["dangling", "loop", "r.mcap"]


def test_a_place_the_system_will_not_write_is_named_in_one_line(capsys, tmp_path):
    # /proc takes no new files; a 300-character name is too long for the file system.
    assert _export_error(capsys, tmp_path, "/proc/o.csv") == \
        "error: /proc/o.csv: cannot be written there (No such file or directory)"
    long_name = tmp_path / ("a" * 300 + ".csv")
    assert "File name too long" in _export_error(capsys, tmp_path, long_name)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["r.mcap"]


def test_an_os_error_naming_a_file_is_a_user_error_not_a_bug(capsys):
    def unreadable(args):
        raise PermissionError(13, "Permission denied", "/root/secret.mcap")

    def bug(args):
        raise OSError("no file in it")

    assert dispatch(unreadable, None) == 2
    assert capsys.readouterr().err == "error: /root/secret.mcap: Permission denied\n"
    assert dispatch(bug, None) == 1
    assert capsys.readouterr().err.startswith("internal error: OSError: no file in it")


def test_the_truth_of_another_simulated_session_is_refused(tmp_path):
    import json

    import pyarrow as pa
    import pyarrow.parquet as pq
    import pytest

    from pipeline.store.channel import Channel
    from pipeline.live.compare import TRUTH_COLUMNS, load_truth
    from pipeline.store.provenance import Provenance
    from pipeline.recording import Recording, create

    ch = Channel("/signal", "pipeline.GeneralizedCoordinates", ("a",), ("rad",), np.array([0, 10_000_000]),
                 np.zeros((2, 1)), {"sample_rate_hz": "100"})
    simulation = {"exercise": "abduction", "stiffness": 30.0, "seed": 0}
    create(tmp_path / "s.mcap", [ch], {"recording": {"dataset": "test", "simulation": json.dumps(simulation)}},
           Provenance("ingest.test", "1", {}, "0" * 16, {}, {}))
    rec = Recording.open(tmp_path / "s.mcap")
    table = pa.table({c: [0.0, 0.01] for c in TRUTH_COLUMNS})
    for settings, refused in (({"exercise": "flexion", "stiffness": 30.0}, "its exercise is 'flexion', the recording "
                                                                          "s.mcap's 'abduction'"),
                              ({"exercise": "abduction", "stiffness": 30.0, "seed": 0}, None)):
        pq.write_table(table.replace_schema_metadata({"settings": json.dumps(settings)}), tmp_path / "s.truth.parquet")
        if refused:
            with pytest.raises(PipelineError, match="s.truth.parquet: the truth of another session: " + refused):
                load_truth(tmp_path / "s.truth.parquet", rec)
        else:
            assert len(load_truth(tmp_path / "s.truth.parquet", rec).time_s) == 2


# --- the recordings folder a variable names ------------------------------------------------------


def _recordings_error(capsys, monkeypatch, value: str, *argv: str) -> str:
    from conftest import cli_error

    monkeypatch.setenv("PIPELINE_RECORDINGS", value)
    return cli_error(capsys, *argv)


def test_a_recordings_variable_that_names_no_usable_folder_is_named(capsys, monkeypatch, tmp_path):
    (tmp_path / "afile").write_text("a file, not a folder\n")
    (tmp_path / "dangling").symlink_to(tmp_path / "nowhere")
    (tmp_path / "loop").symlink_to(tmp_path / "loop")
    before = sorted(p.name for p in tmp_path.iterdir())
    cases = [("afile", "is a file, not a folder"), ("afile/sub", f"{tmp_path / 'afile'} on the way is a file, not a folder"),
             ("dangling", "is a symbolic link to nothing"), ("loop", "is a symbolic link to nothing")]
    for name, why in cases:
        value = str(tmp_path / name)
        for argv in (("run", "--stage", "kinematics", "--no-view"), ("ingest", "seth2019", "--trial", "ABD01"),
                     ("validate", "ik", "--trial", "ABD01")):
            line = _recordings_error(capsys, monkeypatch, value, *argv)
            assert line.startswith(f"error: $PIPELINE_RECORDINGS={value}: {why}"), (argv, line)
            assert "folder recordings are kept in" in line, line
    assert sorted(p.name for p in tmp_path.iterdir()) == before


def test_a_recordings_folder_this_user_may_not_write_is_named(capsys, monkeypatch, tmp_path):
    import os

    from pipeline.cli import common

    (tmp_path / "locked").mkdir()
    # Permissions do not bind root (the tests may run as root): the system's answer is given here.
    monkeypatch.setattr(common.os, "access", lambda path, mode: os.fspath(path) != str(tmp_path / "locked"))
    line = _recordings_error(capsys, monkeypatch, str(tmp_path / "locked"), "run", "--stage", "kinematics", "--no-view")
    assert line.startswith(f"error: $PIPELINE_RECORDINGS={tmp_path / 'locked'}: is a folder this user may not read "
                           "and write"), line
    line = _recordings_error(capsys, monkeypatch, str(tmp_path / "locked" / "new"), "ingest", "seth2019", "--trial", "ABD01")
    assert f"does not exist, and {tmp_path / 'locked'} is not a folder this user may write in" in line, line
    assert list((tmp_path / "locked").iterdir()) == []


# --- settings the trial cannot meet ---------------------------------------------------------------


def test_min_markers_beyond_the_trials_markers_names_the_setting(capsys, ingested, tmp_path):
    from conftest import cli_error

    rec = tmp_path / "ABD01.mcap"
    rec.write_bytes((ingested / "ABD01.mcap").read_bytes())
    before = rec.read_bytes()
    line = cli_error(capsys, "run", str(rec), "--stage", "kinematics", "--set", "kinematics.min_markers=99", "--no-view")
    assert line == (f"error: {rec}: option --set kinematics.min_markers=99: more than the 9 markers of channel /markers "
                    "(at most 9, or every frame is left unsolved)"), line
    # Beyond any marker set: the declared range.
    line = cli_error(capsys, "run", str(rec), "--stage", "kinematics", "--set", "kinematics.min_markers=1001", "--no-view")
    assert "option --set kinematics.min_markers=1001: 1001 is above the maximum 1000" in line, line
    assert rec.read_bytes() == before and sorted(p.name for p in tmp_path.iterdir()) == ["ABD01.mcap"]


def _dataset_with_markers(tmp_path: Path, data_root: Path, keep: int) -> Path:
    """A dataset folder of links to the real one, but ABD01's marker file with only the first
    ``keep`` marker fields of each row kept (the others blank)."""
    ds = tmp_path / "dataset"
    for p in Path(data_root).rglob("*"):
        if p.is_file():
            q = ds / p.relative_to(data_root)
            q.parent.mkdir(parents=True, exist_ok=True)
            q.symlink_to(p)
    trc = ds / "markers" / "ABD01.trc"
    lines = trc.read_text().splitlines()
    rows = ["\t".join(f[:2 + keep] + [""] * (len(f) - 2 - keep)) for f in (line.split("\t") for line in lines[5:])]
    trc.unlink()
    trc.write_text("\n".join(lines[:5] + rows) + "\n")
    return ds


def test_a_marker_trial_without_a_value_is_refused_at_ingest(capsys, monkeypatch, data_root, tmp_path):
    from conftest import cli_error

    ds = _dataset_with_markers(tmp_path, data_root, 0)
    monkeypatch.setenv("PIPELINE_DATA", str(ds))
    line = cli_error(capsys, "ingest", "seth2019", "--trial", "ABD01", "--out", str(tmp_path / "out"))
    assert line.startswith(f"error: {ds / 'markers' / 'ABD01.trc'}: no marker has a value in any of its "), line
    assert not (tmp_path / "out").exists()


def test_a_marker_set_without_enough_markers_in_any_frame_names_the_channel(capsys, monkeypatch, data_root, tmp_path):
    from conftest import cli_error

    from pipeline.sources import seth2019

    monkeypatch.setenv("PIPELINE_DATA", str(_dataset_with_markers(tmp_path, data_root, 2 * 3)))  # two markers
    rec, _ = seth2019.ingest("ABD01", tmp_path / "out")
    before = rec.read_bytes()
    line = cli_error(capsys, "run", str(rec), "--stage", "kinematics", "--no-view")
    assert line == (f"error: {rec}: channel /markers (from markers/ABD01.trc): no frame has the 6 markers IK needs "
                    "(kinematics.min_markers); at most 2 of its 9 markers have a value in any frame"), line
    assert rec.read_bytes() == before
