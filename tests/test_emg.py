"""The EMG protocol (validation-protocol.md, B) on synthetic signals, and Table I on all trials."""

import json

import numpy as np
import pytest

from pipeline.kernels import emg

from conftest import run_cli


def test_envelope_of_a_modulated_burst():
    rate = 1000.0
    t = np.arange(0, 6, 1 / rate)
    rng = np.random.default_rng(0)
    amplitude = 0.5 + 0.4 * np.sin(2 * np.pi * 0.25 * t)  # slow modulation, well below 2.5 Hz
    raw = 3.0 + amplitude * rng.normal(size=t.size) * 2.0  # DC offset removed by the high-pass
    env = emg.envelope(raw, rate, mvc=2.0, subtract_minimum=False)
    # Rectified Gaussian noise of SD s has mean s * sqrt(2/pi); the 100 Hz high-pass keeps
    # (1 - 100/500) of white noise power at 1000 Hz.
    expected = amplitude * np.sqrt(2 / np.pi) * np.sqrt(0.8)
    inner = slice(1000, 5000)
    assert np.corrcoef(env[inner], expected[inner])[0, 1] > 0.97
    assert env[inner].mean() == pytest.approx(expected[inner].mean(), rel=0.1)
    shifted = emg.envelope(raw, rate, mvc=2.0, subtract_minimum=True)
    assert shifted.min() == 0.0 and np.allclose(shifted, env - env.min())


def test_phase_normalisation_maps_start_peak_end():
    rate = 100.0
    t = np.arange(0, 10, 1 / rate)
    values = t.copy()
    curve = emg.phase_normalise(values, rate, start=2.0, peak=5.0, end=9.0, n_up=30, n_down=40)
    grid = emg.percent_grid(30, 40)
    assert curve[0] == pytest.approx(2.0) and curve[30] == pytest.approx(5.0) and curve[-1] == pytest.approx(9.0)
    assert grid[0] == 0 and grid[30] == 100 and grid[-1] == 200 and len(grid) == len(curve) == 70


def test_as_published_reads_shrug01_one_column_off():
    import pandas as pd

    raw = pd.DataFrame({"time": np.arange(20) / 1000.0, **{c: np.full(20, float(i)) for i, c in enumerate(emg.EXP_COLUMNS)}})
    shifted = emg.as_published(raw)
    assert len(shifted) == 11 and shifted["TS"].iloc[0] == emg.EXP_COLUMNS.index("TM")
    assert shifted["Infra"].iloc[0] == emg.EXP_COLUMNS.index("SA") and shifted["time"].iloc[0] == 0.0


@pytest.mark.slow
@pytest.mark.regression
def test_table_one_against_the_published_values(tmp_path, all_trials):
    result = run_cli("validate", "emg", "--json", "--as-published", "--figures", str(tmp_path / "fig"),
                     "--recordings", str(all_trials))
    report = json.loads(result.stdout)
    assert report["cells"] == 66
    # Every cell within 0.02 of the published MATLAB value when shrug01.exp is read as the
    # published analysis read it.
    assert report["within_tolerance"] == 66, report["outside_tolerance"]
    assert result.returncode == 0 and report["pass"]
    # Read as it is, exactly the two SHRUG_0kg cells that came from the wrong columns differ.
    correct = json.loads(run_cli("validate", "emg", "--json", "--recordings", str(all_trials),
                                 "--figures", str(tmp_path / "fig2")).stdout)
    assert {(o["task"], o["muscle"]) for o in correct["outside_tolerance"]} == {("SHRUG_0kg", "TrapS"), ("SHRUG_0kg", "Infra")}
    for task, row in report["tasks"].items():
        assert set(row["ours"]) == set(report["muscles"])
        assert all(0 <= v < 0.5 for v in row["ours"].values())
    for task in emg.TASKS:
        png = tmp_path / "fig" / f"emg_{task}.png"
        assert png.stat().st_size > 20_000 and png.read_bytes()[:4] == b"\x89PNG"
