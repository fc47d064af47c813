"""The stiffness advisor: each stiffness's session is the one `simulate`, `ingest` and `run` make
by hand, its numbers that session's report's, and the range follows from the table."""

from __future__ import annotations

import json

import numpy as np
import pytest
from PIL import Image

from conftest import assert_one_line_error, run_cli

ELEMENT = "Infraspinatus_I"


@pytest.mark.slow
def test_advise_stiffness_gives_the_sessions_run_by_hand_and_the_range_below_the_threshold(tmp_path):
    out = tmp_path / "advice"
    result = run_cli("advise", "stiffness", "--exercise", "extension", "--element", ELEMENT, "--threshold", "3.0",
                     "--stiffness", "10", "--stiffness", "50", "--duration", "3", "--workers", "2", "--out", str(out),
                     "--json")
    assert result.returncode == 0, result.stderr
    advice = json.loads(result.stdout)
    assert advice["element"] == ELEMENT and advice["threshold_pct"] == 3.0
    assert [r["stiffness_n_per_m"] for r in advice["table"]] == [10.0, 50.0]
    assert json.loads((out / "advise.json").read_text()) == advice
    plot = np.asarray(Image.open(advice["plot"]).convert("RGB"))
    assert plot.shape[0] > 300 and len(np.unique(plot.reshape(-1, 3), axis=0)) > 50
    # The K = 10 N/m session by hand: the same simulation, ingest and run, and its report.
    config = tmp_path / "s.toml"
    config.write_text(f'exercise = "extension"\nstiffness_n_per_m = 10\n[safety]\nthresholds_pct = {{ {ELEMENT} = 3.0 }}\n')
    bag = tmp_path / "extension_K10.mcap"
    for args in (("simulate", "session", "--exercise", "extension", "--stiffness", "10", "--duration", "3",
                  "--config", str(config), "--out", str(bag)),
                 ("ingest", "ros2", str(bag), "--config", str(config), "--out", str(tmp_path / "rec")),
                 ("run", str(tmp_path / "rec" / bag.name))):
        done = run_cli(*args)
        assert done.returncode == 0, done.stderr
    page = tmp_path / "k10.html"
    report = json.loads(run_cli("report", "session", str(tmp_path / "rec" / bag.name), "--out", str(page), "--json").stdout)
    by_hand = next(e for e in report["elements"] if e["element"] == ELEMENT)
    row = advice["table"][0]
    assert (row["peak_strain_pct"], row["mean_strain_pct"], row["time_over_s"]) == \
        (by_hand["peak_strain_pct"], by_hand["mean_strain_pct"], by_hand["time_over_s"])
    below = [r["stiffness_n_per_m"] for r in advice["table"] if r["peak_strain_pct"] <= 3.0]
    expected = {"min_n_per_m": min(below), "max_n_per_m": max(below)} if below else None
    assert advice["recommended"] == expected
    assert any(r["time_over_s"] > 0 for r in advice["table"])  # the threshold is crossed: the numbers could be wrong


@pytest.mark.parametrize("peaks, expected", [
    ((1.0, 2.5, 1.5, 1.8), (50.0, 70.0)),  # the longest run below, not every value below
    ((2.5, 2.5, 2.5, 2.5), None),
    ((1.0, 2.0, 2.0, 3.0), (10.0, 50.0)),  # at the threshold is below it
])
def test_the_recommended_range_is_the_longest_run_of_stiffnesses_at_or_below_the_threshold(peaks, expected):
    from pipeline.reports.stiffness import recommended

    table = [{"stiffness_n_per_m": k, "peak_strain_pct": p} for k, p in zip((10.0, 30.0, 50.0, 70.0), peaks)]
    got = recommended(table[::-1], 2.0)  # in any order
    assert got == (None if expected is None else {"min_n_per_m": expected[0], "max_n_per_m": expected[1]})


@pytest.mark.slow
def test_bad_advise_options_are_one_line_errors(tmp_path):
    base = ("advise", "stiffness", "--exercise", "extension", "--element", ELEMENT, "--out", str(tmp_path / "a"))
    for extra, fragments in ((("--threshold", "0"), ("--threshold", "above 0")),
                             (("--threshold", "2", "--stiffness", "-5"), ("--stiffness", "above 0")),
                             (("--threshold", "2", "--stiffness", "9000"), ("--stiffness", "5000")),
                             (("--threshold", "2", "--duration", "700"), ("--duration", "3 to 600")),
                             (("--threshold", "2", "--duration", "2"), ("--duration", "at least 3 s")),
                             (("--threshold", "2", "--model", str(tmp_path / "none.osim")), ("--model", "no such file")),
                             (("--threshold", "2", "--scheduler", "nowhere"), ("--scheduler", "tcp://"))):
        assert_one_line_error(run_cli(*base, *extra), *fragments)
    assert_one_line_error(run_cli("advise", "stiffness", "--exercise", "extension", "--element", "Deltoid", "--threshold", "2"),
                          "--element", "Deltoid")
    assert not (tmp_path / "a").exists()  # refused before anything is made

