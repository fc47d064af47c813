import argparse
import json
import subprocess
import sys

import numpy as np
import pandas as pd
import pyarrow.parquet as pq
import pytest

from pipeline.recording import Recording

from conftest import assert_one_line_error, make_signal_recording, run_cli
from pipeline import catalogue


COMMANDS = ["run", "validate", "bench", "ingest", "report", "calibrate", "simulate", "live", "recover", "info",
            "export", "view", "maps", "model", "study", "stages", "data", "advise"]


def _subcommands(parser: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    actions = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    return dict(actions[0].choices) if actions else {}


def test_every_command_is_registered_in_order_and_runs_a_function():
    """Each command group's module registers its commands; `pipeline --help` lists them in the
    same order as ever, and every leaf command names the function that runs it."""
    from pipeline.cli import build_parser

    top = _subcommands(build_parser())
    assert list(top) == COMMANDS
    leaves, todo = [], list(top.items())
    while todo:
        name, parser = todo.pop()
        children = _subcommands(parser)
        todo += [(f"{name} {child}", p) for child, p in children.items()]
        if not children:
            leaves.append(name)
            assert callable(parser.get_default("func")), name
    assert {"validate ik", "bench wakeups", "ingest ros2", "maps render", "data fetch", "view"} <= set(leaves)


@pytest.mark.slow
def test_info_json_interface(ingested):
    result = run_cli("info", str(ingested / "ABD01.mcap"), "--json")
    assert result.returncode == 0, result.stderr
    info = json.loads(result.stdout)
    markers = next(c for c in info["channels"] if c["topic"] == catalogue.MARKERS.topic)
    assert markers["schema"] == "pipeline.MarkerPositions"
    assert markers["count"] == 1091 and markers["start"] == 0.0 and markers["end"] == pytest.approx(10.9)
    assert markers["stage"] == "ingest.seth2019" and len(markers["params_digest"]) == 16
    table = run_cli("info", str(ingested / "ABD01.mcap"))
    assert catalogue.REFERENCE_IK.topic in table.stdout and "pipeline.GeneralizedCoordinates" in table.stdout


def test_export_parquet_and_csv(ingested, tmp_path):
    rec = Recording.open(ingested / "ABD01.mcap")
    ik = rec.read(catalogue.REFERENCE_IK.topic)
    assert run_cli("export", str(rec.path), "--channel", catalogue.REFERENCE_IK.topic, "--out", str(tmp_path / "ik.parquet")).returncode == 0
    table = pq.read_table(tmp_path / "ik.parquet")
    frame = table.to_pandas()
    assert list(frame.columns) == ["time", *ik.names]
    assert len(frame) == len(ik)
    assert np.array_equal(frame["axial_rot"].to_numpy(), ik.column("axial_rot"))
    assert frame["time"].iloc[-1] == pytest.approx(10.9)
    assert json.loads(table.schema.metadata[b"units"])[0] == "rad"
    assert [f.metadata[b"unit"] for f in table.schema][:2] == [b"s", b"rad"]  # each field's own

    assert run_cli("export", str(rec.path), "--channel", catalogue.MARKERS.topic, "--out", str(tmp_path / "m.csv")).returncode == 0
    csv = pd.read_csv(tmp_path / "m.csv", header=[0, 1])  # names, then units
    assert list(csv.columns[:2]) == [("time", "s"), ("gu.x", "m")] and csv.shape == (1091, 1 + 27)
    csv = pd.read_csv(tmp_path / "m.csv", skiprows=[1])
    assert csv["gu.x"].to_numpy() == pytest.approx(rec.read(catalogue.MARKERS.topic).values[:, 0, 0])


@pytest.mark.slow
def test_bad_options_are_one_line_errors(ingested, tmp_path):
    rec = str(ingested / "ABD01.mcap")
    assert_one_line_error(run_cli("export", rec, "--channel", "/q", "--out", str(tmp_path / "x.csv")), "no channel '/q'")
    assert_one_line_error(run_cli("export", rec, "--channel", catalogue.MARKERS.topic, "--out", str(tmp_path / "x.xlsx")),
                          "--out", "unknown format .xlsx")
    assert_one_line_error(run_cli("info", str(tmp_path / "missing.mcap")), "missing.mcap", "no such recording")
    assert_one_line_error(run_cli("run", "--stage", "nonexistent", rec), "unknown stage 'nonexistent'")
    assert_one_line_error(run_cli("run", "--set", "bogus", rec), "--set", "expected STAGE.PARAM=VALUE")
    assert_one_line_error(run_cli("frobnicate"), "invalid choice")
    assert not list(tmp_path.iterdir())


@pytest.mark.slow
def test_run_without_recording_ingests_the_default_trial(processed_abd01):
    # processed_abd01 is `pipeline run --stage all` with no recording named, into its own folder.
    folder = processed_abd01.path.parent
    assert processed_abd01.recording_metadata["trial"] == "ABD01"
    before = processed_abd01.path.read_bytes()
    assert run_cli("run", "--stage", "all", env={"PIPELINE_RECORDINGS": str(folder)}).returncode == 0
    assert processed_abd01.path.read_bytes() == before


@pytest.mark.slow
def test_run_accepts_folders(tmp_path, ingested):
    for name in ("ABD01", "SHRUG01"):
        (tmp_path / f"{name}.mcap").write_bytes((ingested / f"{name}.mcap").read_bytes())
    result = run_cli("run", str(tmp_path), "--kinematics", "reference", "--frames", "40")
    assert result.returncode == 0, result.stderr
    for name in ("ABD01", "SHRUG01"):
        assert len(Recording.open(tmp_path / f"{name}.mcap").read(catalogue.Q.topic)) == 40
    assert_one_line_error(run_cli("run", str(tmp_path / "empty-or-missing")), "no such recording")


@pytest.mark.slow
def test_run_names_the_missing_channel(tmp_path):
    make_signal_recording(tmp_path / "a.mcap")
    assert_one_line_error(run_cli("run", str(tmp_path / "a.mcap")), "needs channel /markers")


def test_a_reader_that_closes_the_pipe_early_is_no_error():
    """``pipeline stages --json | head``: a command whose reader goes away stops quietly, with a
    closed pipe's status (128 + SIGPIPE), not an internal error. (A megabyte of output: more
    than the pipe holds, so the write meets the closed pipe whatever the timing.)"""
    code = ("import sys; from pipeline.cli.common import dispatch; "
            "sys.exit(dispatch(lambda args: print('x' * 1_000_000), None))")
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    assert proc.stdout is not None and proc.stdout.read(1) == b"x"
    proc.stdout.close()  # the reader is gone before the rest is written
    _, stderr = proc.communicate(timeout=120)
    assert proc.returncode == 141 and stderr == b"", stderr


def test_long_work_reaches_a_log_now_and_then_and_short_work_says_nothing():
    import io

    from rich.console import Console

    from pipeline.cli.common import LogProgress

    clock = [0.0]
    text = io.StringIO()
    progress = LogProgress(console=Console(file=text, width=200), get_time=lambda: clock[0])
    with progress:
        quick = progress.add_task("quick", total=10)
        clock[0] = 5.0
        progress.update(quick, completed=10)  # done within 10 s: nothing
        slow = progress.add_task("maps build", total=100)
        for t, done in ((9.0, 5), (16.0, 10), (20.0, 20), (27.0, 30), (30.0, 100), (31.0, 100)):
            clock[0] = t
            progress.update(slow, completed=done)
    lines = text.getvalue().splitlines()
    assert [line.split(" in ")[0] for line in lines] == ["maps build: 10/100 (10 %)", "maps build: 30/100 (30 %)",
                                                          "maps build: 100/100 (100 %)"]
    assert lines[0].startswith("maps build: 10/100 (10 %) in 11 s") and lines[-1].endswith("in 25 s, done")
