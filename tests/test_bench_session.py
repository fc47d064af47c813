"""`pipeline bench session`: the per-command measurements, and the measuring helper on children
whose memory is known."""

from __future__ import annotations

import json
import sys

import pytest

from conftest import assert_one_line_error, run_cli
from pipeline.runner import run as runner
from pipeline.reports.bench.session import measure
from pipeline.recording import Recording
from pipeline import catalogue


def _python(code: str) -> list[str]:
    return [sys.executable, "-c", code]


@pytest.mark.slow
@pytest.mark.regression
def test_bench_session_measures_every_command(tmp_path):
    folder = tmp_path / "bench"
    result = run_cli("bench", "session", "--duration", "3", "--rate-hz", "100", "--json", "--keep", str(folder))
    assert result.returncode == 0, result.stderr
    report = json.loads(result.stdout)  # stdout is the JSON and nothing else

    import stages

    names = ["simulate", "ingest", *[f"run {s.name}" for s in runner.order(stages.registry())],
             "view", "info", "export"]
    assert list(report["commands"]) == names
    for name, c in report["commands"].items():
        assert c["wall_s"] > 0 and c["cpu_s"] > 0, name
        # Every command is an interpreter with numpy and the project loaded (`info`, the
        # lightest, 46 MB); the launcher's own ~10 MB is the floor, so this is the command's
        # memory, not the bench's.
        assert c["peak_rss_mb"] > 30 and c["peak_tree_mb"] > 30, (name, c)
        assert c["per_session_s"] == pytest.approx(c["wall_s"] / 3.0, rel=1e-3)

    recording = folder / "session.mcap"
    q = Recording.open(recording).read(catalogue.Q.topic)
    assert report["frames"] == len(q.log_time_ns) == 301
    assert report["session_s"] == 3.0
    assert report["recording_mb"] == pytest.approx(recording.stat().st_size / 1e6, abs=1e-3)
    assert report["rrd_mb"] == pytest.approx((folder / "session.rrd").stat().st_size / 1e6, abs=1e-3)
    assert report["recording_mb"] > 0 and report["rrd_mb"] > 0 and report["bag_mb"] > 0
    parts = names[names.index("ingest"):names.index("view") + 1]
    assert report["ingest_to_view_s"] == pytest.approx(sum(report["commands"][n]["wall_s"] for n in parts), abs=1e-3)
    # Each command's output is kept beside the files (info's is the JSON the frames came from).
    assert json.loads((folder / "logs" / "info.out").read_text())["path"] == str(recording)


def test_measure_a_child_allocating_200_mb(tmp_path):
    idle = measure(_python("pass"), cwd=tmp_path)
    assert idle.exit_code == 0 and idle.peak_rss_mb < 50  # not the size of this test's process
    m = measure(_python("import time; b = b'x' * 200_000_000; time.sleep(0.3)"), cwd=tmp_path)
    assert m.exit_code == 0
    assert 150 <= m.peak_rss_mb <= 400
    assert 150 <= m.peak_tree_mb <= 400
    assert m.wall_s >= 0.3 and m.cpu_s > 0


def test_peak_tree_sums_a_grandchild_that_peak_rss_does_not(tmp_path):
    # The child holds 150 MB while its own child holds another 150 MB. ru_maxrss is the largest
    # single process (Linux folds in a waited-for child's peak as a maximum), the tree is the sum.
    child = ("import subprocess, sys\n"
             "held = b'x' * 150_000_000\n"
             "subprocess.run([sys.executable, '-c', \"import time; b = b'y' * 150_000_000; time.sleep(0.4)\"], "
             "check=True)\n")
    m = measure(_python(child), cwd=tmp_path)
    assert m.exit_code == 0
    assert 140 <= m.peak_rss_mb <= 250
    assert m.peak_tree_mb >= 280


def test_measure_reports_the_exit_code_and_last_stderr_line(tmp_path):
    m = measure(_python("import sys; print('first', file=sys.stderr); print('last', file=sys.stderr); sys.exit(3)"),
                cwd=tmp_path)
    assert (m.exit_code, m.stderr_tail) == (3, "last")


@pytest.mark.slow
def test_a_failing_command_stops_the_bench_with_one_line(tmp_path):
    bag = tmp_path / "broken.mcap"
    bag.write_bytes(b"not an mcap file")
    result = run_cli("bench", "session", "--bag", str(bag), "--keep", str(tmp_path / "bench"))
    assert_one_line_error(result, "command `ingest`", "exit code 2", "broken.mcap")


@pytest.mark.slow
def test_bad_options_are_one_line_errors(tmp_path):
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "session.mcap").write_bytes(b"")
    assert_one_line_error(run_cli("bench", "session", "--keep", str(tmp_path / "full")), "--keep", "empty")
    assert_one_line_error(run_cli("bench", "session", "--duration", "0"), "--duration")
    assert_one_line_error(run_cli("bench", "session", "--bag", str(tmp_path / "missing.mcap")), "--bag")
    assert_one_line_error(run_cli("bench", "session", "--duration", "1", "--baseline", "no-such-revision"),
                          "--baseline", "no-such-revision")



def test_passes_over_a_session_are_reported_as_each_commands_median():
    from pipeline.reports.bench.session import median_report

    def one(walls: dict) -> dict:
        commands = {n: {"wall_s": w, "cpu_s": w / 2, "peak_rss_mb": 100.0 + w, "peak_tree_mb": 200.0 + w,
                        "per_session_s": w / 10, "args": ["pipeline", n]} for n, w in walls.items()}
        return {"session_s": 10.0, "commands": commands, "ingest_to_view_s": 0.0, "recording_mb": 1.0}

    first = one({"simulate": 9.0, "ingest": 1.0, "run kinematics": 4.0, "view": 3.0, "info": 0.5})
    later = [one({"ingest": 3.0, "run kinematics": 2.0, "view": 9.0, "info": 0.7}),
             one({"ingest": 2.0, "run kinematics": 3.0, "view": 6.0, "info": 0.6})]
    merged = median_report([first, *later])
    assert merged["passes"] == 3 and list(merged["commands"]) == list(first["commands"])
    k = merged["commands"]["run kinematics"]
    assert k["wall_s"] == 3.0 and k["cpu_s"] == 1.5 and k["peak_rss_mb"] == 103.0 and k["wall_s_passes"] == [4.0, 2.0, 3.0]
    assert k["per_session_s"] == 0.3
    assert merged["commands"]["simulate"]["wall_s_passes"] == [9.0]  # simulated once, in the first pass
    assert merged["ingest_to_view_s"] == 2.0 + 3.0 + 6.0  # the medians' sum, ingest through the view
    assert median_report([first]) is first


def test_bench_session_repeat_out_of_range_is_one_line():
    assert_one_line_error(run_cli("bench", "session", "--repeat", "0"), "--repeat")
