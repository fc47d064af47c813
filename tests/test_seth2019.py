import hashlib
import json

import numpy as np
import pytest

from pipeline import data
from pipeline.errors import PipelineError
from pipeline.recording import Recording
from pipeline.sources import seth2019
from pipeline.sources.formats import read_mot

from conftest import assert_one_line_error, run_cli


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
