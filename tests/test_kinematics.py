"""Kinematics stage: filters against scipy's analytic response, differentiators on polynomials,
IK with a dropped marker, the reference option, ``--frames`` against a whole run, and the IK
validation against reference/ik."""

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from scipy import signal

from pipeline import catalogue
from pipeline.runner import run as runner
from pipeline.store.channel import Channel
from pipeline.errors import PipelineError
from pipeline.kernels import filters
from pipeline.kernels import kinematics as kernel
from pipeline.recording import Provenance, Recording, create
from pipeline.sources import seth2019
from stages import kinematics as kin

from conftest import assert_one_line_error, run_cli

RATE = 100.0
FREQS = (0.5, 1.0, 8.0, 15.0)  # two below, two above the 3 Hz cut-off


def _fit(y, t, freqs):
    """Amplitude and phase of each sinusoid in y by least squares."""
    cols = [np.ones_like(t)]
    for f in freqs:
        cols += [np.sin(2 * np.pi * f * t), np.cos(2 * np.pi * f * t)]
    coef, *_ = np.linalg.lstsq(np.column_stack(cols), y, rcond=None)
    out = []
    for i in range(len(freqs)):
        s, c = coef[1 + 2 * i], coef[2 + 2 * i]
        out.append((np.hypot(s, c), np.arctan2(c, s)))
    return out


@pytest.mark.parametrize("method", ["zero_phase", "causal"])
def test_filter_gain_and_phase_match_scipy_response(method):
    t = np.arange(0, 40, 1 / RATE)
    x = sum(np.sin(2 * np.pi * f * t) for f in FREQS)
    sos = filters.butter_sos(4, 3.0, RATE)
    y = filters.lowpass(x[:, None], sos, method)[:, 0]
    keep = slice(1000, 3000)  # away from the ends and the causal start-up
    _, h = signal.sosfreqz(sos, worN=np.array(FREQS), fs=RATE)
    for (amp, phase), hf, f in zip(_fit(y[keep], t[keep], FREQS), h, FREQS):
        if method == "zero_phase":
            want_amp, want_phase = abs(hf) ** 2, 0.0
        else:
            want_amp, want_phase = abs(hf), np.angle(hf)
        assert amp == pytest.approx(want_amp, abs=2e-4), f
        if want_amp > 0.01:  # phase of the (nearly) removed components is meaningless
            assert np.angle(np.exp(1j * (phase - want_phase))) == pytest.approx(0.0, abs=1e-3), f
    # The pass band passes, the stop band is stopped.
    assert abs(h[1]) > 0.99 and abs(h[3]) < 0.01


def test_causal_group_delay_is_the_phase_slope():
    sos = filters.butter_sos(4, 3.0, RATE)
    f = np.array([0.999, 1.001])
    _, h = signal.sosfreqz(sos, worN=f, fs=RATE)
    phase = np.unwrap(np.angle(h))
    expected = -(phase[1] - phase[0]) / (2 * np.pi * (f[1] - f[0]))
    assert filters.group_delay_s(sos, RATE, "causal") == pytest.approx(expected, rel=1e-3)
    assert filters.group_delay_s(sos, RATE, "zero_phase") == 0.0
    # The three-point backward difference is second-order accurate: its phase is 90 deg minus
    # w^3/4, a delay of 3 w^2 / 4 samples, next to nothing at 1 Hz.
    extra = filters.group_delay_s(sos, RATE, "causal", derivatives=1) - expected
    w = 2 * np.pi * 1.0 / RATE
    assert extra == pytest.approx(0.75 * w**2 / RATE, rel=0.02)


def test_differentiators_on_polynomials():
    t = np.arange(0, 2, 0.01)
    quad = (1 + 2 * t - 3 * t**2)[:, None]
    d = filters.differentiate(quad, t, "zero_phase")
    assert d[1:-1, 0] == pytest.approx(2 - 6 * t[1:-1], abs=1e-10)  # central differences: exact
    assert d[0, 0] == pytest.approx((quad[1, 0] - quad[0, 0]) / 0.01)  # one-sided at the ends
    dd = filters.differentiate(d, t, "zero_phase")
    assert dd[2:-2, 0] == pytest.approx(-6.0, abs=1e-8)
    c = filters.differentiate(quad, t, "causal")
    assert c[2:, 0] == pytest.approx(2 - 6 * t[2:], abs=1e-10)  # backward three-point: exact too
    cc = filters.differentiate(c, t, "causal")
    assert cc[4:, 0] == pytest.approx(-6.0, abs=1e-8)
    cubic = (t**3)[:, None]
    err = filters.differentiate(cubic, t, "zero_phase")[1:-1, 0] - 3 * t[1:-1] ** 2
    assert np.abs(err).max() == pytest.approx(0.01**2, rel=1e-6)  # second order: h^2 f'''/6 * 6


def _cut(ch: Channel, n: int) -> Channel:
    return Channel(ch.topic, ch.schema, ch.names, ch.units, ch.log_time_ns[:n], ch.values[:n], ch.attrs)


def _recording_with_markers(tmp_path, source: Recording, markers: Channel, name: str) -> Path:
    meta = {"recording": dict(source.recording_metadata)}
    channels = [markers, source.read(catalogue.REFERENCE_IK.topic)]
    path = tmp_path / f"{name}.mcap"
    create(path, channels, meta, Provenance("test.modified", "1", {}, "0" * 16, {}, {}))
    return path


def test_dropped_marker_gives_continuous_q_and_flagged_residuals(tmp_path, ingested):
    source = Recording.open(ingested / "ABD01.mcap")
    markers = source.read(catalogue.MARKERS.topic)
    n = 260
    values = markers.values[:n].copy()
    aa = markers.names.index("aa")
    values[120:140, aa] = np.nan  # one marker dropped for 20 frames
    few = [markers.names.index(m) for m in ("aa", "ai", "ts", "gu")]
    values[200:203, few] = np.nan  # only 5 markers left for 3 frames: not solved
    dropped = Channel(catalogue.MARKERS.topic, markers.schema, markers.names, markers.units, markers.log_time_ns[:n], values)
    full = Channel(catalogue.MARKERS.topic, markers.schema, markers.names, markers.units, markers.log_time_ns[:n], markers.values[:n])
    results = {}
    for name, ch in (("full", full), ("dropped", dropped)):
        path = _recording_with_markers(tmp_path, source, ch, name)
        runner.run(path, [kin.STAGE])
        results[name] = Recording.open(path)

    q_full = results["full"].read(catalogue.Q_UNFILTERED.topic).values
    q_drop = results["dropped"].read(catalogue.Q_UNFILTERED.topic).values
    res = results["dropped"].read(catalogue.MARKER_RESIDUALS.topic)
    flags = res.column("flags").astype(int)
    assert (flags[120:140] == kernel.FLAG_MARKER_MISSING).all()
    assert (flags[200:203] == kernel.FLAG_MARKER_MISSING | kernel.FLAG_TOO_FEW_MARKERS).all()
    untouched = np.ones(n, bool)
    untouched[120:140] = untouched[200:203] = False
    assert (flags[untouched] == 0).all()
    assert (res.column("markers_used")[120:140] == 8).all() and (res.column("markers_used")[200:203] == 5).all()
    assert np.isnan(res.column("error.aa")[120:140]).all() and np.isfinite(res.column("error.aa")[:120]).all()
    assert np.isfinite(res.column("rms")[120:140]).all()

    # Continuous: no step through the gap larger than the motion itself makes, and close to the
    # solution with every marker.
    step_full = np.abs(np.diff(q_full[100:220], axis=0)).max(axis=0)
    step_drop = np.abs(np.diff(q_drop[100:220], axis=0)).max(axis=0)
    assert (step_drop <= 3 * step_full + np.deg2rad(0.2)).all()
    assert np.rad2deg(np.abs(q_drop - q_full)[120:140]).max() < 2.0
    assert np.isfinite(results["dropped"].read(catalogue.QDD.topic).values).all()


@pytest.mark.slow
def test_reference_source_filters_the_published_ik(tmp_path, ingested):
    path = tmp_path / "ABD01.mcap"
    path.write_bytes((ingested / "ABD01.mcap").read_bytes())
    result = run_cli("run", "--stage", "kinematics", str(path), "--kinematics", "reference", "--frames", "150")
    assert result.returncode == 0, result.stderr
    rec = Recording.open(path)
    whole = rec.read(catalogue.REFERENCE_IK.topic).values
    ref = whole[:150]
    assert np.array_equal(rec.read(catalogue.Q_UNFILTERED.topic).values, ref)
    # As MATLAB's filtfilt(b, a, x) did in the published pipeline: 3 (nfilt - 1) = 12 samples of
    # odd extension (scipy's filtfilt with the same padding; its default would be 15), over the
    # whole trial, of which --frames keeps the first 150.
    b, a = signal.butter(4, 3.0, fs=100.0)
    assert rec.read(catalogue.Q.topic).values == pytest.approx(signal.filtfilt(b, a, whole, axis=0, padlen=12)[:150],
                                                               abs=1e-10)
    qd = rec.read(catalogue.QD.topic)
    assert qd.units[0] == "rad/s" and qd.units[3] == "m/s" and len(qd) == 150
    prov = rec.provenance("kinematics")
    assert prov.params["source"] == "reference" and prov.params["frames"] == 150
    # Same parameters again: fresh.
    again = run_cli("run", "--stage", "kinematics", str(path), "--kinematics", "reference", "--frames", "150")
    assert "fresh" in again.stderr


def _first_frames_and_whole(tmp_path, source_path: Path, overrides: dict[str, str], frames: int):
    runs = {}
    for name, extra in (("whole", {}), ("first", {"frames": str(frames)})):
        path = tmp_path / f"{name}.mcap"
        path.write_bytes(source_path.read_bytes())
        runner.run(path, [kin.STAGE.with_overrides({**overrides, **extra})])
        runs[name] = Recording.open(path)
    return runs["first"], runs["whole"]


KINEMATICS_TOPICS = (catalogue.Q_UNFILTERED, catalogue.Q, catalogue.QD, catalogue.QDD, catalogue.MARKER_RESIDUALS)


@pytest.mark.parametrize("method", ["zero_phase", "causal"])
def test_frames_keeps_the_first_frames_of_a_whole_run(tmp_path, ingested, method):
    """``--frames 50`` is the first 50 frames of a whole run, not a run on 50 frames: the
    zero-phase filter's end effects would differ by far more (checked below)."""
    first, whole = _first_frames_and_whole(tmp_path, ingested / "ABD01.mcap", {"source": "reference", "method": method}, 50)
    for spec in KINEMATICS_TOPICS:
        part, full = first.read(spec.topic), whole.read(spec.topic)
        assert len(part) == 50 and np.array_equal(part.log_time_ns, full.log_time_ns[:50])
        assert np.allclose(part.values, full.values[:50], rtol=0, atol=1e-12, equal_nan=True), spec.topic
        assert dict(part.attrs) == dict(full.attrs)
    if method == "zero_phase":
        # What filtering only the first 50 frames would have given: visibly not the same.
        b, a = signal.butter(4, 3.0, fs=100.0)
        short = signal.filtfilt(b, a, whole.read(catalogue.REFERENCE_IK.topic).values[:50], axis=0, padlen=12)
        assert np.abs(short - whole.read(catalogue.Q.topic).values[:50]).max() > 1e-4


@pytest.mark.regression  # 8-20 s: make regression, to keep make test under 10 minutes
def test_frames_keeps_the_first_frames_of_a_whole_ik_run(tmp_path, ingested):
    first, whole = _first_frames_and_whole(tmp_path, ingested / "ABD01.mcap", {}, 50)
    for spec in KINEMATICS_TOPICS:
        part, full = first.read(spec.topic), whole.read(spec.topic)
        assert len(part) == 50
        assert np.allclose(part.values, full.values[:50], rtol=0, atol=1e-12, equal_nan=True), spec.topic


def test_causal_method_reports_its_delay(tmp_path, ingested):
    path = tmp_path / "ABD01.mcap"
    path.write_bytes((ingested / "ABD01.mcap").read_bytes())
    stage = kin.STAGE.with_overrides({"source": "reference", "method": "causal", "frames": "120"})
    runner.run(path, [stage])
    rec = Recording.open(path)
    delay = float(rec.read(catalogue.Q.topic).attrs["group_delay_s_at_1hz"])
    assert delay == pytest.approx(filters.group_delay_s(filters.butter_sos(4, 3.0, 100.0), 100.0, "causal"))
    assert 0.05 < delay < 0.2
    assert float(rec.read(catalogue.QD.topic).attrs["group_delay_s_at_1hz"]) > delay


@pytest.mark.slow
def test_bad_parameters_are_named(tmp_path, ingested):
    path = tmp_path / "ABD01.mcap"
    path.write_bytes((ingested / "ABD01.mcap").read_bytes())
    assert_one_line_error(run_cli("run", str(path), "--set", "kinematics.cutoff_hz=80"), "cutoff_hz=80.0 must lie in (0, 50)")
    assert_one_line_error(run_cli("run", str(path), "--set", "kinematics.method=acausal"), "unknown method 'acausal'")
    assert_one_line_error(run_cli("run", str(path), "--set", "kinematics.method=kalman"), "method=kalman is for robot sessions")
    # A trial too short for the filter's padding is an error (--frames keeps frames of a whole trial).
    source = Recording.open(path)
    short = tmp_path / "short.mcap"
    create(short, [_cut(source.read(catalogue.REFERENCE_IK.topic), 20)], {"recording": dict(source.recording_metadata)},
           Provenance("test.modified", "1", {}, "0" * 16, {}, {}))
    assert_one_line_error(run_cli("run", str(short), "--kinematics", "reference"), "20 frames are too few to filter")
    assert_one_line_error(run_cli("run", str(path), "--kinematics", "magic"), "--kinematics", "invalid choice")
    assert Recording.open(path).provenance("kinematics") is None


@pytest.mark.slow
@pytest.mark.regression
def test_validate_ik_all_trials_within_bounds(all_trials):
    _validate_ik_within_bounds(all_trials, [])


@pytest.mark.regression  # 8-20 s: make regression, to keep make test under 10 minutes
def test_validate_ik_of_a_raised_and_a_hanging_arm_within_bounds(ingested, tmp_path):
    # The suite's share of the regression above: an elevated arm and one hanging (singular).
    for trial in ("ABD21", "SHRUG01"):
        shutil.copy(ingested / f"{trial}.mcap", tmp_path / f"{trial}.mcap")
    _validate_ik_within_bounds(tmp_path, ["ABD21", "SHRUG01"])


def _validate_ik_within_bounds(folder: Path, trials: list[str]) -> None:
    result = run_cli("validate", "ik", "--json", "--recordings", str(folder), *(f"--trial={t}" for t in trials))
    report = json.loads(result.stdout)
    assert set(report["trials"]) == set(trials or seth2019.TRIALS)
    assert any(row["arm_hanging"] for row in report["trials"].values()) and not all(
        row["arm_hanging"] for row in report["trials"].values())
    for trial, row in report["trials"].items():
        assert set(row["rms_deg"]) >= {"plane_elv", "shoulder_elv", "axial_rot", "scapula_upward_rot"}
        for coord, value in row["rms_deg"].items():
            if coord in ("plane_elv", "axial_rot"):
                # Judged one by one only where shoulder_elv >= 20 deg (none with the arm hanging),
                # below it by their sum (pipeline/reports/validate.py says why).
                if row["arm_hanging"]:
                    continue
                value = row["rms_deg_elevated"][coord]
            assert value <= (1.5 if coord == "axial_rot" else 0.6), (trial, coord, value)
        if row["arm_hanging"]:
            assert row["singular_frames"] == row["frames"], trial
        if row["singular_frames"]:
            assert row["rms_deg_combined"]["plane_elv+axial_rot"] <= 1.5, trial
        assert row["pass"], trial
        assert row["rms_mm"]["ground_thorax_tx"] < 1.0
    assert report["pass"] and result.returncode == 0


@pytest.mark.slow
def test_bench_kinematics_reports_both_sides(tmp_path, ingested):
    result = run_cli("bench", "kinematics", "--trial", "ABD01", "--frames", "60", "--repeat", "1", "--json",
                     "--recordings", str(ingested))
    assert result.returncode == 0, result.stderr
    report = json.loads(result.stdout)  # stdout is clean JSON (the IK tool's chatter is silenced)
    assert report["frames"] == 60 and report["ours"]["fps"] > 0 and report["baseline"]["fps"] > 0
    assert report["ratio"] == pytest.approx(report["ours"]["fps"] / report["baseline"]["fps"])
    assert report["ours"]["p50_ms"] <= report["ours"]["p99_ms"] <= report["ours"]["max_ms"]


def test_a_marker_beyond_any_capture_volume_is_refused_before_ik(ingested):
    source = Recording.open(ingested / "ABD01.mcap")
    markers = source.read(catalogue.MARKERS.topic)
    values = markers.values[:40].copy()
    values[17, markers.names.index("gu"), 1] = 1e308  # what a damaged file once slipped through
    far = Channel(catalogue.MARKERS.topic, markers.schema, markers.names, markers.units, markers.log_time_ns[:40], values)
    with pytest.raises(PipelineError, match=r"channel /markers: marker gu at frame 17 \(t = 0\.170 s\) is 1e\+308 m "
                                            r"from the origin, beyond 100 m"):
        runner.evaluate({catalogue.MARKERS.topic: far, catalogue.REFERENCE_IK.topic: source.read(catalogue.REFERENCE_IK.topic)},
                        source.recording_metadata, [kin.STAGE])
