import hashlib
import io
import json
import os
import subprocess
import sys
from types import SimpleNamespace

import numpy as np
import pytest
from scipy.io import loadmat, savemat

from pipeline.models import data
from pipeline.errors import PipelineError
from pipeline.recording import Recording
from pipeline.sources import seth2019
from pipeline.sources.formats import read_exp, read_mot, read_trc

from conftest import assert_one_line_error, refused, run_cli


def _sha(path):
    return hashlib.sha256(path.read_bytes()).hexdigest()


def fake_root(tmp_path, data_root, replace):
    """A dataset folder of links to the real files, with some replaced (bytes) or removed (None)."""
    root = tmp_path / "data"
    for src in data_root.rglob("*"):
        if src.is_file():
            rel = src.relative_to(data_root).as_posix()
            dst = root / rel
            dst.parent.mkdir(parents=True, exist_ok=True)
            if rel in replace:
                if replace[rel] is not None:
                    dst.write_bytes(replace[rel])
            else:
                dst.symlink_to(src)
    return root


def test_abd01_channels_units_and_metadata(ingested, data_root):
    rec = Recording.open(ingested / "ABD01.mcap")
    assert set(rec.topics) == {"/markers", "/emg/raw", "/reference/ik", "/reference/rmr/with_gh", "/reference/rmr/without_gh"}

    markers = rec.read("/markers")
    assert markers.values.shape == (1091, 9, 3) and markers.units == ("m",) * 9
    # First row of ABD01.trc: gu = (-74.708, -22.067, 163.892) mm.
    assert markers.values[0, markers.names.index("gu")] == pytest.approx([-0.074708, -0.022067, 0.163892])
    assert markers.time[-1] == pytest.approx(10.9)

    emg = rec.read("/emg/raw")
    assert emg.values.shape == (10910, 14) and emg.attrs["sample_rate_hz"] == "1000"
    assert emg.names[:3] == ("AD", "MD", "PD") and emg.column("AD")[0] == -0.785217
    assert np.diff(emg.time) == pytest.approx(1e-3)

    ik = rec.read("/reference/ik")
    mot = read_mot(data_root / "reference/ik/ABD01.mot")
    assert ik.names[12:15] == ("plane_elv", "shoulder_elv", "axial_rot")
    assert ik.column("shoulder_elv") == pytest.approx(np.deg2rad(mot.values[:, mot.columns.index("shoulder_elv")]))
    # Translations stay in metres.
    assert ik.column("ground_thorax_tx") == pytest.approx(mot.values[:, mot.columns.index("ground_thorax_tx")])
    assert ik.units[3] == "m" and ik.units[0] == "rad"

    rmr = rec.read("/reference/rmr/with_gh")
    assert rmr.values.shape == (1091, 50) and rmr.names[0] == "TrapeziusScapula_M" and rmr.names[-1] == "axial_rot_actuator"
    assert -1e-12 <= rmr.values[:, :33].min() and rmr.values[:, :33].max() <= 1  # fmincon: -1e-30 happens

    meta = rec.recording_metadata
    assert (meta["trial"], meta["task"], meta["task_label"], meta["load_kg"], meta["repetition"]) == ("ABD01", "ABD", "ABD_0kg", "0", "1")
    assert meta["model_file"] == "model/TSM_subject_noWeight.osim"
    assert meta["model_sha256"] == _sha(data_root / meta["model_file"])
    # Row 1 of timings_matrix: start, end, peak.
    assert float(meta["phase_start_s"]) == pytest.approx(2.92371095)
    assert float(meta["phase_peak_s"]) == pytest.approx(7.03)
    assert float(meta["phase_end_s"]) == pytest.approx(9.78533417)
    assert json.loads(meta["ik_marker_weights"]) == {"ij": 1.0, "ai": 0.5, "ts": 0.5, "aa": 0.5, "gu": 1.0, "EpL": 1.0,
                                                     "centelbow": 1.0, "centijc7": 1.0, "centpxt8": 1.0}
    assert meta["arm_hanging"] == "false" and json.loads(meta["ill_defined_coordinates"]) == []
    prov = rec.provenance("ingest.seth2019")
    assert prov.inputs["markers/ABD01.trc"] == _sha(data_root / "markers/ABD01.trc")


def test_loaded_trials_use_the_2kg_model_and_repetition_3_has_no_matlab_reference(ingested, data_root):
    meta = Recording.open(ingested / "ABD21.mcap").recording_metadata
    assert meta["model_file"] == "model/TSM_subject_2kgWeight.osim" and meta["load_kg"] == "2"
    assert meta["model_sha256"] == _sha(data_root / "model/TSM_subject_2kgWeight.osim")
    assert "/reference/rmr/with_gh" not in Recording.open(ingested / "ABD03.mcap")


def test_dataset_quirks_are_recorded_not_hidden(ingested):
    shrug01 = Recording.open(ingested / "SHRUG01.mcap")
    assert shrug01.recording_metadata["arm_hanging"] == "true"
    assert json.loads(shrug01.recording_metadata["ill_defined_coordinates"]) == ["plane_elv", "axial_rot"]
    assert "shrug01.exp: no header" in shrug01.recording_metadata["notes"]
    assert shrug01.info("/emg/raw").count == 4620
    shrug02 = Recording.open(ingested / "SHRUG02.mcap")
    assert "NumFrames=462 but the file has 444 rows" in shrug02.recording_metadata["notes"]
    assert shrug02.info("/markers").count == shrug02.info("/reference/ik").count == 444


def test_reingest_is_a_no_op_and_changed_sources_need_overwrite(ingested, tmp_path, data_root, monkeypatch):
    before = (ingested / "ABD01.mcap").read_bytes()
    assert seth2019.ingest("ABD01", ingested) == (ingested / "ABD01.mcap", "unchanged")
    assert (ingested / "ABD01.mcap").read_bytes() == before

    out = tmp_path / "out"
    seth2019.ingest("FLX01", out)
    trc = (data_root / "markers/FLX01.trc").read_text().replace("\t0.01\t", "\t0.0100001\t", 1)
    monkeypatch.setenv(data.ENV_VAR, str(fake_root(tmp_path, data_root, {"markers/FLX01.trc": trc.encode()})))
    with pytest.raises(PipelineError, match="pass --overwrite"):
        seth2019.ingest("FLX01", out)
    assert seth2019.ingest("FLX01", out, overwrite=True)[1] == "written"


def _truncate_mid_line(text: str) -> bytes:
    cut = text.rfind("\t", 0, len(text) - 20)
    return text[:cut].encode()


@pytest.mark.parametrize("rel, mutate, fragments", [
    ("markers/ABD02.trc", None, ["markers/ABD02.trc", "file not found"]),
    ("markers/ABD02.trc", _truncate_mid_line, ["ABD02.trc:", "columns, expected 29", "truncated?"]),
    ("markers/ABD02.trc", lambda t: "\n".join(l + ("\t1.0" if i == 9 else "") for i, l in enumerate(t.split("\n"))).encode(),
     ["ABD02.trc:10", "30 columns, expected 29"]),
    ("markers/ABD02.trc", lambda t: t.replace("-74.", "-7x4.", 1).encode(), ["ABD02.trc:", "is not a number"]),
    ("markers/ABD02.trc", lambda t: t[:200].encode(), ["ABD02.trc"]),
    ("emg/abd02.exp", None, ["emg/abd02.exp", "file not found"]),
    ("emg/abd02.exp", lambda t: t[: len(t) // 2].rsplit("\n", 1)[0].encode(), ["abd02.exp", "truncated: header says 8.46 s at 1000 Hz"]),
    ("emg/abd02.exp", _truncate_mid_line, ["abd02.exp:", "columns, expected 15"]),
    ("reference/ik/ABD02.mot", lambda t: t[: len(t) // 2].rsplit("\n", 1)[0].encode(), ["ABD02.mot", "truncated"]),
])
def test_bad_source_files_are_one_line_errors_and_write_nothing(tmp_path, data_root, rel, mutate, fragments):
    text = (data_root / rel).read_text()
    root = fake_root(tmp_path, data_root, {rel: None if mutate is None else mutate(text)})
    out = tmp_path / "out"
    result = run_cli("ingest", "seth2019", "--trial", "ABD02", "--out", str(out), env={data.ENV_VAR: str(root)})
    assert_one_line_error(result, *fragments)
    assert not out.exists() or not list(out.glob("*.mcap"))


def _mat(content: dict) -> bytes:
    buffer = io.BytesIO()
    savemat(buffer, content)
    return buffer.getvalue()


def _timings_nan(data_root):
    matrix = loadmat(data_root / "reference/timings_matrix_experiments.mat")["timings_matrix"].copy()
    matrix[0, 1] = np.nan  # ABD01's end
    return _mat({"timings_matrix": matrix})


RMR_ABD01 = "reference/rmr_matlab/with_gh/muscle_activations_Seth2019_experiment_ABD01.mat"


def _rmr_frequency_zero(data_root):
    return _mat({"xsol": loadmat(data_root / RMR_ABD01)["xsol"], "frequency_solution": 0.0})


def _text(rel, old, new):
    return lambda data_root: (data_root / rel).read_text().replace(old, new, 1).encode()


# Each damage a hostile tester found, one per reader, through the real command.
@pytest.mark.parametrize("rel, damage, fragments", [
    # Was `internal error: argument out of range` when times became int64 nanoseconds.
    ("markers/ABD01.trc", _text("markers/ABD01.trc", "\n50\t0.5\t", "\n50\tinf\t"), [":56: 'inf' is not a finite number (Time)"]),
    ("markers/ABD01.trc", _text("markers/ABD01.trc", "\n50\t0.5\t", "\n50\t1e300\t"), [":56: time '1e300' is beyond"]),
    # Was accepted, then inverse kinematics failed slowly on every later frame.
    ("markers/ABD01.trc", _text("markers/ABD01.trc", "\n50\t0.5\t-75.244\t", "\n50\t0.5\t1e308\t"),
     [":56: '1e308' (marker gu X, mm) is beyond 100 m"]),
    # Was caught only as "channel /markers: frame 50 violates its schema" (no file, no line).
    ("markers/ABD01.trc", _text("markers/ABD01.trc", "\n50\t0.5\t-75.244\t", "\n50\t0.5\tinf\t"),
     [":56: 'inf' is not a finite number (marker gu X, mm)"]),
    ("markers/ABD01.trc", _text("markers/ABD01.trc", "\n100\t100\t1091", "\n0\t100\t1091"), [":3: header DataRate '0'"]),
    ("emg/abd01.exp", _text("emg/abd01.exp", "1000.000\t// Measurement rate", "NaN\t// Measurement rate"),
     [":4: header Measurement rate 'NaN' is not a finite number"]),
    ("emg/abd01.exp", _text("emg/abd01.exp", "10.910\t// Data capture period", "-10.910\t// Data capture period"),
     [":5: header Data capture period '-10.910'"]),
    ("emg/abd01.exp", _text("emg/abd01.exp", "\n2\t-0.786438\t", "\n2\t1e308\t"), [":12: '1e308' (channel AD) is beyond"]),
    ("emg/abd01.exp", "fifo", ["is a named pipe (FIFO), not a regular file"]),
    ("reference/ik/ABD01.mot", _text("reference/ik/ABD01.mot", "nColumns=18", "nColumns=abc"),
     [":4: header nColumns 'abc' is not a whole number"]),
    ("reference/ik/ABD01.mot", _text("reference/ik/ABD01.mot", "nRows=1091", "nRows=abc"), [":3: header nRows 'abc'"]),
    ("reference/ik/ABD01.mot", "folder", ["is a folder, not a regular file"]),
    ("reference/timings_matrix_experiments.mat", _timings_nan, ["timings_matrix row 1 (trial ABD01)", "not all finite"]),
    (RMR_ABD01, _rmr_frequency_zero, ["frequency_solution 0.0 is not a rate"]),
])
def test_damaged_files_are_one_line_errors_naming_the_file(tmp_path, data_root, rel, damage, fragments):
    root = fake_root(tmp_path, data_root, {rel: None if isinstance(damage, str) else damage(data_root)})
    if damage == "fifo":
        os.mkfifo(root / rel)
    elif damage == "folder":
        (root / rel).mkdir()
    out = tmp_path / "out"
    # Its own timeout: a reader that opened the pipe would wait for a writer for ever.
    result = subprocess.run([sys.executable, "-m", "pipeline", "ingest", "seth2019", "--trial", "ABD01", "--out", str(out)],
                            capture_output=True, text=True, env={**os.environ, data.ENV_VAR: str(root)}, timeout=120)
    assert_one_line_error(result, f"error: {root / rel}", *fragments)
    assert not out.exists() or not any(out.iterdir())


def test_reingest_check_refuses_a_pipe_before_hashing_it(tmp_path, data_root, ingested):
    out = tmp_path / "out"
    out.mkdir()
    (out / "ABD01.mcap").write_bytes(before := (ingested / "ABD01.mcap").read_bytes())
    root = fake_root(tmp_path, data_root, {"markers/ABD01.trc": None})
    os.mkfifo(root / "markers/ABD01.trc")
    result = subprocess.run([sys.executable, "-m", "pipeline", "ingest", "seth2019", "--trial", "ABD01", "--out", str(out)],
                            capture_output=True, text=True, env={**os.environ, data.ENV_VAR: str(root)}, timeout=120)
    assert_one_line_error(result, f"error: {root / 'markers/ABD01.trc'}: is a named pipe (FIFO), not a regular file")
    assert (out / "ABD01.mcap").read_bytes() == before


def test_readers_accept_all_18_published_trials(data_root):
    for name in seth2019.TRIALS:
        files = seth2019.Trial(name).files()
        markers = read_trc(data_root / files["markers"])
        emg = read_exp(data_root / files["emg"], seth2019.EMG_COLUMNS, seth2019.EMG_RATE_HZ)
        ik = read_mot(data_root / files["ik"])
        assert markers.positions.shape[1:] == (9, 3) and not np.isnan(markers.positions).any(), name
        assert emg.samples.shape[1] == 14 and np.abs(emg.samples).max() < 10, name
        assert len(ik.time) == len(markers.time) and np.all(np.diff(ik.time) > 0), name
        start, end, peak = seth2019._phase_times(seth2019.Trial(name), data_root / files["timings"], markers.time,
                                                 data_root / files["markers"])
        assert 0 < start < peak < end < markers.time[-1], name


def test_unknown_trial_and_missing_choice(tmp_path):
    assert_one_line_error(run_cli("ingest", "seth2019", "--trial", "ABD04", "--out", str(tmp_path)), "unknown trial 'ABD04'")
    assert_one_line_error(run_cli("ingest", "seth2019", "--out", str(tmp_path)), "--trial", "--all")


@pytest.mark.slow
def test_ingest_all_writes_18_recordings_that_info_lists(tmp_path):
    out = tmp_path / "all"
    result = run_cli("ingest", "seth2019", "--all", "--out", str(out))
    assert result.returncode == 0, result.stderr
    files = sorted(p.stem for p in out.glob("*.mcap"))
    assert files == sorted(seth2019.TRIALS)
    for trial in ("FLX23", "SHRUG21"):
        info = json.loads(run_cli("info", str(out / f"{trial}.mcap"), "--json").stdout)
        topics = {c["topic"]: c for c in info["channels"]}
        assert {"/markers", "/emg/raw", "/reference/ik"} <= set(topics)
        assert topics["/markers"]["count"] == topics["/reference/ik"]["count"]
        assert topics["/emg/raw"]["end"] == pytest.approx(topics["/markers"]["end"], abs=0.011)
        assert info["metadata"]["trial"] == trial




# --- what seth2019 computes from what the readers return -----------------------------------


def _timings(tmp_path, row):
    path = tmp_path / "timings.mat"
    matrix = np.tile([1.0, 3.0, 2.0], (len(seth2019.TRIALS), 1))
    matrix[0] = row
    savemat(path, {"timings_matrix": matrix})
    return path


@pytest.mark.parametrize("row, fragments", [
    ([np.nan, 3.0, 2.0], ["row 1 (trial ABD01): phase times nan, 3.0, 2.0 are not all finite numbers"]),
    ([1.0, np.inf, 2.0], ["are not all finite numbers"]),
    ([2.0, 3.0, 1.0], ["row 1 (trial ABD01): phase times are not start < peak < end"]),
    ([1.0, 30.0, 2.0], ["phase times 1 to 30 s lie outside the trial's marker time 0 to 10 s"]),
])
def test_phase_times_are_finite_ordered_and_within_the_trial(tmp_path, row, fragments):
    path = _timings(tmp_path, row)
    refused(lambda p: seth2019._phase_times(seth2019.Trial("ABD01"), p, np.linspace(0, 10, 11), tmp_path / "m.trc"),
            path, *fragments)


INFO = SimpleNamespace(actuators=("m1", "m2", "r1"), muscles=("m1", "m2"))


@pytest.mark.parametrize("freq, xsol, fragments", [
    (0.0, np.zeros((3, 4)), ["frequency_solution 0.0 is not a rate in (0, 1e+09] Hz"]),
    (np.nan, np.zeros((3, 4)), ["frequency_solution nan is not a rate"]),
    (-100.0, np.zeros((3, 4)), ["frequency_solution -100.0 is not a rate"]),
    (np.zeros(0), np.zeros((3, 4)), ["frequency_solution has 0 values, expected one"]),
    (1e-300, np.zeros((3, 4)), ["3 frames at frequency_solution 1e-300 Hz last beyond 1e+06 s"]),
    (100.0, np.array([[0, 0, 0, 0], [0, np.inf, 0, 0]]), ["xsol frame 2 column 2 is inf, not a finite number"]),
    (100.0, np.zeros((3, 5)), ["xsol has shape (3, 5), expected (frames, 4)"]),
])
def test_rmr_reference_rate_and_values(tmp_path, freq, xsol, fragments):
    path = tmp_path / "rmr.mat"
    savemat(path, {"xsol": xsol, "frequency_solution": freq})
    refused(lambda p: seth2019._reference_rmr(p, "rmr.mat", "/reference/rmr/with_gh", INFO, "with_gh"), path, *fragments)


def test_times_closer_than_a_nanosecond_are_the_files_error(tmp_path):
    refused(lambda p: seth2019._ns(np.array([0.0, 1e-10, 1.0]), p), tmp_path / "x.trc",
            "times 0.0 s and 1e-10 s (data rows 1 and 2) are less than 1 ns apart")


def test_a_reference_motion_of_one_row_has_no_rate(tmp_path):
    motion = SimpleNamespace(columns=["q"], time=np.array([0.0]), values=np.zeros((1, 1)), in_degrees=False)
    refused(lambda p: seth2019._reference_ik(seth2019.Trial("ABD01"), motion, SimpleNamespace(coordinates=("q",)), p, "x.mot"),
            tmp_path / "x.mot", "one row; a reference motion needs two or more for its rate")


@pytest.mark.parametrize("old, new, fragment", [
    ("\tMD\t", "\tXX\t", ":9: channel 'XX' is not one of the set's 14 EMG channels"),
    ("\tTric\t", "\t", ":9: channel 'Tric' is missing of the set's 14 EMG channels"),
])
def test_an_export_without_the_sets_emg_channels_is_refused(tmp_path, data_root, old, new, fragment):
    # A renamed channel (hostile round 21, exp_renamed_channel) left its muscle out unnoticed.
    lines = (data_root / "emg/abd01.exp").read_text().splitlines()
    at = next(i for i, line in enumerate(lines) if line.startswith("Frame #"))
    lines[at] = lines[at].replace(old, new, 1)
    if old == "\tTric\t":  # a column fewer in every row too
        lines[at + 1:] = [line.rstrip("\t").rsplit("\t", 1)[0] for line in lines[at + 1:]]
    root = fake_root(tmp_path, data_root, {"emg/abd01.exp": "\n".join(lines).encode() + b"\n"})
    with pytest.raises(PipelineError) as info:
        seth2019.build(seth2019.Trial("ABD01"), root)
    assert str(info.value).startswith(f"{root / 'emg/abd01.exp'}:9: ") and fragment in str(info.value), str(info.value)
