"""The dataset text readers refuse what they cannot read unambiguously with one line that names
the file (and the line, the header key or the column) and what is wrong. Small synthetic files;
the real dataset goes through the CLI in tests/test_seth2019.py."""

import codecs
import os

import numpy as np
import pytest
from scipy.io import savemat

from pipeline.errors import PipelineError
from pipeline.sources.formats import read_exp, read_ik_marker_weights, read_mat, read_mot, read_trc

from conftest import refused

EMG = ["AD", "MD"]

# Line 6 is the first data row of a TRC, line 10 of an .exp and line 6 of a .mot (4 without header).
TRC_HEADER = ("PathFileType\t4\t(X/Y/Z)\tx.trc\n"
              "DataRate\tCameraRate\tNumFrames\tNumMarkers\tUnits\n"
              "{rate}\t100\t{frames}\t{markers}\t{unit}\n"
              "Frame#\tTime\tgu\t\t\tij\t\t\n"
              "\t\tX1\tY1\tZ1\tX2\tY2\tZ2\n")
TRC_ROWS = ["0\t0\t1\t2\t3\t4\t5\t6", "1\t0.01\t1\t2\t3\t4\t5\t6", "2\t0.02\t1\t2\t3\t4\t5\t6"]


def trc(tmp_path, rows=TRC_ROWS, rate="100", frames="3", markers="2", unit="mm"):
    path = tmp_path / "x.trc"
    path.write_text(TRC_HEADER.format(rate=rate, frames=frames, markers=markers, unit=unit) + "\n".join(rows) + "\n")
    return path


def exp(tmp_path, rows=("0\t0.1\t-0.2\t", "1\t0.3\t0.4\t", "2\t0.5\t0.6\t"), rate="1000.000", period="0.003"):
    path = tmp_path / "x.exp"
    header = ["  \t// User name", "29-11-2018\t// Evaluation date", f"{rate}\t// Measurement rate",
              f"{period}\t// Data capture period", "", "", "", "", "Frame #\tAD\tMD\t"]
    path.write_text("\n".join([*header, *rows]) + "\n")
    return path


def mot(tmp_path, rows=("0.00\t1.0\t2.0", "0.01\t1.5\t2.5"), header=("nRows=2", "nColumns=3", "inDegrees=yes")):
    path = tmp_path / "x.mot"
    path.write_text("\n".join(["Coordinates", *header, "endheader", "time\ta\tb", *rows]) + "\n")
    return path




def read_emg(path):
    return read_exp(path, EMG, 1000.0)


# --- what every text reader refuses: not a regular UTF-8 text file -------------------------


def _fifo(path):
    os.mkfifo(path)


@pytest.mark.parametrize("read", [read_trc, read_emg, read_mot])
@pytest.mark.parametrize("make, fragments", [
    (lambda p: None, ["file not found"]),
    (lambda p: p.mkdir(), ["is a folder, not a regular file"]),
    # A pipe nobody writes to would block open() for ever: refused before opening.
    (_fifo, ["is a named pipe (FIFO), not a regular file"]),
    (lambda p: p.write_bytes(b""), ["empty file"]),
    (lambda p: p.write_bytes(b" \n\t\n"), ["empty file"]),
    (lambda p: p.write_bytes("time\ta\n0\t1\n".encode("utf-16")), ["UTF-16", "expected UTF-8"]),
    (lambda p: p.write_bytes("time\ta\n0\t1\n".encode("utf-16-le")), [":1: NUL byte"]),
    (lambda p: p.write_bytes(bytes(range(256))), [":1: NUL byte"]),
    (lambda p: p.write_bytes("first line\nmus\u00e9e\n".encode("latin-1")), [":2: byte 0xe9 is not UTF-8"]),
])
def test_a_file_that_is_not_regular_utf8_text_is_one_line_naming_it(tmp_path, read, make, fragments):
    path = tmp_path / "damaged"
    make(path)
    refused(read, path, *fragments)


def test_a_utf8_byte_order_mark_is_harmless(tmp_path):
    path = trc(tmp_path)
    path.write_bytes(codecs.BOM_UTF8 + path.read_bytes())
    assert read_trc(path).positions.shape == (3, 2, 3)


# --- TRC -------------------------------------------------------------------------------------


def test_trc_reads_metres_and_gaps(tmp_path):
    rows = ["0\t0\t1\t2\t3\t4\t5\t6", "1\t0.01\tnan\t2\t3\tNaN\tNaN\tNaN", "2\t0.02\t\t\t\t4\t5\t"]
    m = read_trc(trc(tmp_path, rows))
    assert m.names == ["gu", "ij"] and m.rate_hz == 100 and m.time.tolist() == [0, 0.01, 0.02]
    assert m.positions[0].tolist() == [[0.001, 0.002, 0.003], [0.004, 0.005, 0.006]]
    # An explicit NaN (OpenSim's writer) and a blank are gaps; a partial triple is a missing marker.
    assert np.isnan(m.positions[1:]).all(axis=2).tolist() == [[True, True], [True, True]]


@pytest.mark.parametrize("rows", [
    ["0\t0\t\t\t\t\t\t", "1\t0.01\t\t\t\t\t\t", "2\t0.02\t\t\t\t\t\t"],  # every field blank
    ["0\t0\tnan\tnan\tnan\tnan\tnan\tnan", "1\t0.01\t\t\t\t\t\t", "2\t0.02\tNaN\tNaN\tNaN\tNaN\tNaN\tNaN"],
    # a coordinate of each marker missing in every frame: as missing as a blank marker
    ["0\t0\t1\t2\t\t4\t\t6", "1\t0.01\t\t2\t3\tnan\t5\t6", "2\t0.02\t1\t\t3\t4\t5\t"],
])
def test_a_trc_in_which_no_marker_has_a_value_is_refused(tmp_path, rows):
    refused(read_trc, trc(tmp_path, rows), "no marker has a value in any of its 3 frames")
    ok = list(rows)
    ok[1] = "1\t0.01\t\t\t\t4\t5\t6"  # one marker in one frame: a capture with gaps
    assert np.isnan(read_trc(trc(tmp_path, ok)).positions).sum() == 15


@pytest.mark.parametrize("field, fragments", [
    ("inf", [":7: 'inf' is not a finite number (Time)"]),
    ("nan", [":7: 'nan' is not a finite number (Time)"]),
    # Later an int64-nanosecond overflow ("argument out of range"), now the reader's error.
    ("1e300", [":7: time '1e300' is beyond 1e+06 s"]),
    ("0", [":7: time '0' does not increase (the row before is at '0')"]),
    # Recordings keep unsigned nanoseconds: a negative time was a struct.error at the writer.
    ("-1", [":7: time '-1' is before 0 s"]),
    ("", [":7: empty value (Time)"]),
])
def test_trc_times_are_finite_and_increase(tmp_path, field, fragments):
    rows = list(TRC_ROWS)
    rows[1] = f"1\t{field}\t1\t2\t3\t4\t5\t6"
    refused(read_trc, trc(tmp_path, rows), *fragments)


def test_trc_frame_number_is_finite(tmp_path):
    refused(read_trc, trc(tmp_path, ["inf" + TRC_ROWS[0][1:]] + TRC_ROWS[1:]), ":6: 'inf' is not a finite number (Frame#)")


@pytest.mark.parametrize("value, unit, fragments", [
    ("inf", "mm", [":7: 'inf' is not a finite number (marker ij Y, mm)"]),
    ("-inf", "mm", [":7: '-inf' is not a finite number (marker ij Y, mm)"]),
    # The value that made inverse kinematics fail slowly on every later frame.
    ("1e308", "mm", [":7: '1e308' (marker ij Y, mm) is beyond 100 m: not a motion-capture coordinate"]),
    ("100001", "mm", [":7: '100001' (marker ij Y, mm) is beyond 100 m"]),
    ("101", "m", [":7: '101' (marker ij Y, m) is beyond 100 m"]),
    ("7x4", "mm", [":7: '7x4' is not a number (marker ij Y, mm)"]),
])
def test_trc_marker_values_are_finite_and_within_100_m(tmp_path, value, unit, fragments):
    rows = list(TRC_ROWS)
    rows[1] = f"1\t0.01\t1\t2\t3\t4\t{value}\t6"
    refused(read_trc, trc(tmp_path, rows, unit=unit), *fragments)


def test_trc_bound_is_after_unit_scaling(tmp_path):
    rows = list(TRC_ROWS)
    rows[1] = "1\t0.01\t1\t2\t3\t4\t99999\t6"  # 99.999 m
    assert read_trc(trc(tmp_path, rows, unit="mm")).positions[1, 1, 1] == pytest.approx(99.999)


@pytest.mark.parametrize("header, fragments", [
    ({"rate": "0"}, [":3: header DataRate '0' is not a rate in (0, 1e+09] Hz"]),
    ({"rate": "-100"}, [":3: header DataRate '-100' is not a rate"]),
    ({"rate": "NaN"}, [":3: header DataRate 'NaN' is not a finite number"]),
    ({"rate": "inf"}, [":3: header DataRate 'inf' is not a finite number"]),
    ({"rate": "abc"}, [":3: header DataRate 'abc' is not a number"]),
    ({"frames": "abc"}, [":3: header NumFrames 'abc' is not a whole number"]),
    ({"frames": "-1"}, [":3: header NumFrames=-1 must be at least 0"]),
    ({"markers": "2.5"}, [":3: header NumMarkers '2.5' is not a whole number"]),
    ({"markers": "0"}, [":3: header NumMarkers=0 must be at least 1"]),
    ({"unit": "ft"}, [":3: unknown marker unit 'ft'"]),
])
def test_trc_header_values_name_the_key_and_line(tmp_path, header, fragments):
    refused(read_trc, trc(tmp_path, **header), *fragments)


def test_trc_frame_count_disagreement_stays_a_note(tmp_path):
    assert read_trc(trc(tmp_path, frames="5")).notes == ["x.trc: header NumFrames=5 but the file has 3 rows; the rows are used"]


# --- EMG export ---------------------------------------------------------------------------


def test_exp_reads_samples_and_time(tmp_path):
    e = read_emg(exp(tmp_path))
    assert e.names == EMG and e.rate_hz == 1000 and e.samples.tolist() == [[0.1, -0.2], [0.3, 0.4], [0.5, 0.6]]
    assert e.time == pytest.approx([0, 0.001, 0.002])


@pytest.mark.parametrize("header, fragments", [
    ({"rate": "NaN"}, [":3: header Measurement rate 'NaN' is not a finite number"]),
    ({"rate": "0"}, [":3: header Measurement rate '0' is not a rate in (0, 1e+09] Hz"]),
    ({"rate": "-1000"}, [":3: header Measurement rate '-1000' is not a rate"]),
    ({"rate": "abc"}, [":3: header Measurement rate 'abc' is not a number"]),
    ({"rate": "1e-300"}, [":3: header Measurement rate '1e-300' is below 100 Hz: not a surface-EMG sampling rate"]),
    ({"rate": "0.5"}, [":3: header Measurement rate '0.5' is below 100 Hz"]),
    # 3 rows where the header makes 2: the rate or the period is wrong (exp_rate_half's kind).
    ({"rate": "500", "period": "0.002"}, [":3: header says 0.002 s at 500 Hz (1 samples), the file has 3"]),
    ({"period": "-10.910"}, [":4: header Data capture period '-10.910' is not a duration in (0, 1e+06] s"]),
    ({"period": "0"}, [":4: header Data capture period '0' is not a duration"]),
    ({"period": "nan"}, [":4: header Data capture period 'nan' is not a finite number"]),
    ({"period": "1e308"}, [":4: header Data capture period '1e308' is not a duration"]),
    ({"period": "0.004"}, ["truncated: header says 0.004 s at 1000 Hz (4 samples), file has 3"]),
])
def test_exp_header_rate_and_period_name_the_key_and_line(tmp_path, header, fragments):
    refused(read_emg, exp(tmp_path, **header), *fragments)


def test_exp_without_a_measurement_rate(tmp_path):
    path = exp(tmp_path)
    path.write_text(path.read_text().replace("// Measurement rate", "// Something else"))
    refused(read_emg, path, "header lacks a 'Measurement rate'")


@pytest.mark.parametrize("row, fragments", [
    ("1\t1e308\t0.4", [":11: '1e308' (channel AD) is beyond +-1e+06: not an EMG sample"]),
    ("1\t0.3\t-2e6", [":11: '-2e6' (channel MD) is beyond +-1e+06"]),
    ("1\tnan\t0.4", [":11: 'nan' is not a finite number (channel AD)"]),
    ("1\t0.3\tinf", [":11: 'inf' is not a finite number (channel MD)"]),
    ("inf\t0.3\t0.4", [":11: 'inf' is not a finite number (Frame #)"]),
    ("1\t\t0.4", [":11: empty value (channel AD)"]),
    ("1\t0.3", [":11: 2 columns, expected 3; truncated?"]),
])
def test_exp_samples_are_finite_and_bounded(tmp_path, row, fragments):
    refused(read_emg, exp(tmp_path, rows=("0\t0.1\t-0.2\t", row, "2\t0.5\t0.6\t")), *fragments)


def test_exp_bound_leaves_room_for_any_unit(tmp_path):
    assert read_emg(exp(tmp_path, rows=("0\t999999\t-1e6", "1\t0\t0", "2\t0\t0"))).samples[0].tolist() == [999999, -1e6]


def test_headerless_exp_is_checked_too(tmp_path):
    path = tmp_path / "x.exp"
    path.write_text("0.1\t0.2\n0.3\tinf\n")
    refused(read_emg, path, ":2: 'inf' is not a finite number (channel MD)")
    path.write_text("0.1\t0.2\n0.3\t0.4\n")
    assert "no header" in read_emg(path).notes[0]


# --- OpenSim .mot --------------------------------------------------------------------------


def test_mot_reads_time_and_values(tmp_path):
    m = read_mot(mot(tmp_path))
    assert m.columns == ["a", "b"] and m.time.tolist() == [0, 0.01] and m.values.tolist() == [[1, 2], [1.5, 2.5]]
    assert m.in_degrees


@pytest.mark.parametrize("header, fragments", [
    (("nRows=2", "nColumns=abc"), [":3: header nColumns 'abc' is not a whole number"]),
    (("nRows=abc", "nColumns=3"), [":2: header nRows 'abc' is not a whole number"]),
    (("nRows=-2",), [":2: header nRows=-2 must be at least 0"]),
    (("nRows=2", "nColumns=4"), [":3: header says nColumns=4, the column line has 3"]),
    (("nRows=3",), [":2: truncated: header says nRows=3, the file has 2 rows"]),
    (("nRows=1",), [":2: header says nRows=1, the file has 2 rows"]),
    (("inDegrees=maybe",), [":2: header inDegrees 'maybe' is neither 'yes' nor 'no'"]),
])
def test_mot_header_values_name_the_key_and_line(tmp_path, header, fragments):
    refused(read_mot, mot(tmp_path, header=header), *fragments)


@pytest.mark.parametrize("rows, fragments", [
    (("0.00\t1.0\t2.0", "0.01\tnan\t2.5"), [":5: 'nan' is not a finite number (a)"]),
    (("0.00\t1.0\t2.0", "0.01\t1.0\t-inf"), [":5: '-inf' is not a finite number (b)"]),
    (("0.00\t1.0\t2.0", "inf\t1.0\t2.0"), [":5: 'inf' is not a finite number (time)"]),
    (("0.00\t1.0\t2.0", "1e300\t1.0\t2.0"), [":5: time '1e300' is beyond 1e+06 s"]),
    (("0.01\t1.0\t2.0", "0.01\t1.0\t2.0"), [":5: time '0.01' does not increase"]),
    (("0.00\t1.0\t2.0", "0.01\tx\t2.0"), [":5: 'x' is not a number (a)"]),
])
def test_mot_values_are_finite_and_time_increases(tmp_path, rows, fragments):
    refused(read_mot, mot(tmp_path, rows=rows, header=()), *fragments)


# --- MATLAB and the IK setup ----------------------------------------------------------------


@pytest.mark.parametrize("value, fragments", [
    ("text", ["variable 'v' is text, expected real numbers"]),
    (np.array([1 + 2j]), ["variable 'v' is complex"]),
    ({"a": 1.0}, ["variable 'v' is a struct"]),
])
def test_mat_variable_that_is_not_real_numbers(tmp_path, value, fragments):
    path = tmp_path / "x.mat"
    savemat(path, {"v": value})
    refused(lambda p: read_mat(p, "v"), path, *fragments)


def test_mat_fifo_is_refused_before_opening(tmp_path):
    os.mkfifo(tmp_path / "x.mat")
    refused(lambda p: read_mat(p, "v"), tmp_path / "x.mat", "is a named pipe (FIFO), not a regular file")


@pytest.mark.parametrize("weight", ["inf", "nan"])
def test_ik_setup_weight_is_finite(tmp_path, weight):
    path = tmp_path / "ik.xml"
    path.write_text(f"<OpenSimDocument><IKMarkerTask name='gu'><apply>true</apply><weight>{weight}</weight>"
                    "</IKMarkerTask></OpenSimDocument>")
    refused(read_ik_marker_weights, path, f"marker task gu has weight '{weight}', which is not a finite number")


@pytest.mark.parametrize("text", ["1_0", "\u0661\u0662", "\uff11\uff12"])
def test_trc_value_in_other_digits_is_refused(tmp_path, text):
    refused(read_trc, trc(tmp_path, [TRC_ROWS[0][:-1] + text] + TRC_ROWS[1:]), f"{text!r} is not a number")


# --- what the hostile run of round 21 found accepted or crashing ------------------------------


def _edit(path, old, new):
    text = path.read_text()
    assert old in text, old
    path.write_text(text.replace(old, new, 1))
    return path


@pytest.mark.parametrize("damage, fragments", [
    # A second DataRate (100 then 50): which one is the rate?
    (lambda p: _edit(_edit(p, "Units\n", "Units\tDataRate\n"), "mm\n", "mm\t50\n"), [":2: header key 'DataRate' given twice"]),
    (lambda p: _edit(p, "\tij\t", "\tgu\t"), [":4: marker name 'gu' given twice"]),
    (lambda p: _edit(p, "\n100\t100\t", "\n1e-300\t100\t"), [":3: header DataRate '1e-300' is below 1 Hz"]),
    (lambda p: _edit(p, "\n100\t100\t", "\n50\t100\t"), [":3: header DataRate '50' disagrees with the times: they step by 0.01 s"]),
    (lambda p: _edit(p, "\t3\t2\tmm", "\t" + "1" + "0" * 30 + "\t2\tmm"), [":3: header NumFrames=1000000000000000000000000000000 but the file has 3 rows"]),
    (lambda p: _edit(p, "\n1\t0.01\t", "\n1e308\t0.01\t"), [":7: Frame# '1e308' is not a frame number"]),
    (lambda p: _edit(p, "\n1\t0.01\t", "\n1.5\t0.01\t"), [":7: Frame# '1.5' is not a frame number"]),
    (lambda p: _edit(p, "\n2\t0.02\t", "\n1\t0.02\t"), [":8: Frame# '1' does not increase"]),
    # Was a struct.error ("argument out of range") when the recording was written.
    (lambda p: _edit(p, "\n0\t0\t", "\n0\t-5\t"), [":6: time '-5' is before 0 s"]),
])
def test_trc_header_and_frames_that_cannot_be_the_capture_are_refused(tmp_path, damage, fragments):
    refused(read_trc, damage(trc(tmp_path)), *fragments)


def test_trc_small_frame_count_disagreement_is_still_a_note(tmp_path):
    # The published SHRUG02 says 462 frames and has 444 rows.
    assert read_trc(trc(tmp_path, frames="22")).notes


@pytest.mark.parametrize("damage, fragments", [
    (lambda p: _edit(p, "// Data capture period\n", "// Data capture period\n1\t// Measurement rate\n"),
     [":5: header 'Measurement rate' given twice (first on line 3)"]),
    # Was "channel /emg/raw: duplicate value names", naming neither the file nor the column.
    (lambda p: _edit(p, "Frame #\tAD\tMD", "Frame #\tAD\tAD"), [":9: channel name 'AD' given twice"]),
    (lambda p: _edit(p, "\n2\t0.5", "\n0\t0.5"), [":12: Frame # '0' does not increase (the row before is frame '1')"]),
])
def test_exp_header_channels_and_frames_are_each_once(tmp_path, damage, fragments):
    refused(read_emg, damage(exp(tmp_path)), *fragments)


@pytest.mark.parametrize("header, rows, fragments", [
    (("nRows=2", "nRows=2"), ("0.00\t1.0\t2.0", "0.01\t1.5\t2.5"), [":3: header key 'nRows' given twice (first on line 2)"]),
    ((), ("0.00\t1.0\t2.0", "0.01\t1e308\t2.5"), [":5: '1e308' (a) is beyond +-10000: not a joint angle"]),
    ((), ("0.00\t1.0\t2.0", "0.01\t1.0\t-1e5"), [":5: '-1e5' (b) is beyond +-10000"]),
    ((), ("-0.01\t1.0\t2.0", "0.01\t1.0\t2.0"), [":4: time '-0.01' is before 0 s"]),
])
def test_mot_header_keys_once_and_values_bounded(tmp_path, header, rows, fragments):
    refused(read_mot, mot(tmp_path, rows=rows, header=header), *fragments)


@pytest.mark.parametrize("weight, ok", [("1e308", False), ("1e7", False), ("-1", False), ("1e6", True), ("0.5", True)])
def test_ik_setup_weight_is_bounded(tmp_path, weight, ok):
    path = tmp_path / "ik.xml"
    path.write_text(f"<OpenSimDocument><IKMarkerTask name='gu'><apply>true</apply><weight>{weight}</weight>"
                    "</IKMarkerTask></OpenSimDocument>")
    if ok:
        assert read_ik_marker_weights(path) == {"gu": float(weight)}
    else:
        refused(read_ik_marker_weights, path, f"marker task gu has weight '{weight}', " +
                ("which is negative" if weight == "-1" else "beyond 1e+06"))


def test_mot_column_given_twice_names_it(tmp_path):
    # Was "no column for model coordinate ..." (the other one), not the name given twice.
    path = mot(tmp_path, header=())
    path.write_text(path.read_text().replace("time\ta\tb", "time\ta\ta"))
    refused(read_mot, path, ":3: column 'a' given twice")
