"""The clinician's session report: its numbers are what `pipeline export` gives of the same
channels, the page renders in headless Chromium with its header, tables and both figures, and
the PDF (printed by Chromium, read back by PDFium) has the header and the figures."""

from __future__ import annotations

import json
import re
import shutil
import tempfile
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from pipeline import catalogue

from conftest import assert_one_line_error, run_cli

pytestmark = pytest.mark.slow
NEEDS_CHROMIUM = pytest.mark.skipif(not (shutil.which("chromium") and shutil.which("chromedriver")),
                                    reason="needs Debian's chromium and chromium-driver (.ci/run installs them)")
SESSION = '''patient = "P07"
exercise = "abduction"
stiffness_n_per_m = 30
[safety]
threshold_pct = 1.0
thresholds_pct = { Supraspinatus_A = 0.8 }
warning_margin_pp = 0.2
'''
# Two of the eight trace colours (pipeline.reports.session_report.COLOURS): orange, sky blue.
TRACE_RGB = ((0xE6, 0x9F, 0x00), (0x56, 0xB4, 0xE9))
PATH_RGB = (0xFF, 0x4F, 0x4F)  # the session's path on the map


@pytest.fixture(scope="module")
def robot_session(tmp_path_factory) -> Path:
    """A 4 s simulated abduction with a patient code and thresholds low enough to be crossed,
    ingested and processed."""
    folder = tmp_path_factory.mktemp("report")
    (folder / "s.toml").write_text(SESSION)
    for args in (("simulate", "session", "--exercise", "abduction", "--stiffness", "30", "--duration", "4",
                  "--config", str(folder / "s.toml"), "--out", str(folder / "abd.mcap")),
                 ("ingest", "ros2", str(folder / "abd.mcap"), "--config", str(folder / "s.toml"), "--out", str(folder / "rec")),
                 ("run", str(folder / "rec" / "abd.mcap"))):
        if args[0] == "run":
            shutil.copy(folder / "rec" / "abd.mcap", folder / "unprocessed.mcap")
        result = run_cli(*args)
        assert result.returncode == 0, result.stderr
    return folder / "rec" / "abd.mcap"


def _export(rec: Path, topic: str, out: Path) -> pd.DataFrame:
    result = run_cli("export", str(rec), "--channel", topic, "--out", str(out))
    assert result.returncode == 0, result.stderr
    return pd.read_csv(out, skiprows=[1])  # the second header row: the units


def _report(rec: Path, folder: Path, *options: str) -> tuple[dict, Path, Path]:
    page, printed = folder / "report.html", folder / "report.pdf"
    result = run_cli("report", "session", str(rec), "--out", str(page), "--pdf", str(printed), "--json", *options)
    assert result.returncode == 0, result.stderr
    return json.loads(result.stdout), page, printed


def _check_against_export(report: dict, rec: Path, folder: Path, thresholds: dict[str, float], margin_pp: float) -> None:
    strain = _export(rec, catalogue.TENDON_STRAIN.topic, folder / "strain.csv")
    t = strain.iloc[:, 0].to_numpy()
    period = float(np.median(np.diff(t)))
    for e in report["elements"]:
        s = strain[e["element"]].to_numpy()
        th = thresholds[e["element"]]
        assert e["threshold_pct"] == th
        assert e["peak_strain_pct"] == pytest.approx(np.nanmax(s), abs=1e-9)
        assert e["mean_strain_pct"] == pytest.approx(np.nanmean(s), abs=1e-9)
        assert e["peak_time_s"] == pytest.approx(t[int(np.argmax(s))] - t[0], abs=1e-6)
        assert e["time_over_s"] == pytest.approx((s > th).sum() * period, abs=1e-9)
        assert e["time_in_margin_s"] == pytest.approx(((s <= th) & (th - s < margin_pp)).sum() * period, abs=1e-9)
    q = _export(rec, catalogue.Q.topic, folder / "q.csv")
    for m in report["range_of_motion"]:
        deg = np.degrees(q[m["coordinate"]].to_numpy())
        assert (m["min_deg"], m["max_deg"]) == pytest.approx((deg.min(), deg.max()), abs=1e-9)
    act = _export(rec, catalogue.ACTIVATION.topic, folder / "activation.csv")
    for a in report["activation"]:
        assert a["peak_activation"] == pytest.approx(act[a["element"]].max(), abs=1e-9)


def _page_in_chromium(page: Path, shot: Path) -> dict:
    """The page in headless Chromium, screenshot whole; what its DOM says of the figures."""
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    options = webdriver.ChromeOptions()
    options.binary_location = shutil.which("chromium")
    for flag in ("--headless", "--no-sandbox", "--disable-gpu", "--no-first-run", "--window-size=1200,4000",
                 f"--user-data-dir={tempfile.mkdtemp(prefix='chromium-')}"):
        options.add_argument(flag)
    driver = webdriver.Chrome(service=Service(shutil.which("chromedriver")), options=options)
    try:
        driver.get(page.resolve().as_uri())
        state = driver.execute_script(
            "return {title: document.title, header: document.querySelector('table.header').innerText,"
            " images: Array.from(document.images).map(i => [i.alt, i.complete, i.naturalWidth]),"
            " numbers: JSON.parse(document.getElementById('numbers').textContent)};")
        driver.save_screenshot(str(shot))
        return state
    finally:
        driver.quit()


def _has_colour(rgb: np.ndarray, colour: tuple[int, int, int], tol: int = 12) -> int:
    return int((np.abs(rgb.astype(int) - np.array(colour)).max(axis=-1) <= tol).sum())


def _check_pdf(printed: Path, *expected_text: str) -> None:
    import pypdfium2 as pdfium

    doc = pdfium.PdfDocument(str(printed))
    try:
        _check_pages(doc, expected_text)
    finally:
        doc.close()


def _check_pages(doc, expected_text) -> None:
    text = " ".join(doc[i].get_textpage().get_text_range() for i in range(len(doc)))
    first = doc[0].get_textpage().get_text_range()
    for fragment in ("Rotator-cuff strain: session report", "Patient", "Exercise", "Thresholds"):
        assert fragment in first, first[:400]
    for fragment in expected_text:
        assert fragment in text, fragment
    pages = [np.asarray(doc[i].render(scale=2.0).to_pil().convert("RGB")) for i in range(len(doc))]  # 144 dpi
    # The strain figure's traces, in their own colours, and the map's path, on printed pages.
    assert any(all(_has_colour(p, c) > 200 for c in TRACE_RGB) for p in pages)
    assert any(_has_colour(p, PATH_RGB, 30) > 100 for p in pages)


@NEEDS_CHROMIUM
def test_a_robot_sessions_report_has_exports_numbers_its_header_and_figures(robot_session, tmp_path):
    from PIL import Image

    report, page, printed = _report(robot_session, tmp_path, "--goal", "shoulder_elv=120")
    h = report["header"]
    assert (h["patient"], h["exercise"], h["stiffness_n_per_m"], h["robot"]) == ("P07", "abduction", 30.0, "iiwa7")
    thresholds = {e: (0.8 if e == "Supraspinatus_A" else 1.0) for e in catalogue.RC_ELEMENTS}
    _check_against_export(report, robot_session, tmp_path, thresholds, 0.2)
    assert any(e["time_over_s"] > 0 for e in report["elements"])  # crossed: the numbers could be wrong
    elevation = next(m for m in report["range_of_motion"] if m["coordinate"] == "shoulder_elv")
    assert elevation["goal_deg"] == 120 and elevation["goal_reached"] is (elevation["max_deg"] >= 120)
    assert report["interaction_force"]["peak_n"] > 1.0
    # Every crossing the maps stage recorded, in the session's time.
    crossings = _export(robot_session, catalogue.THRESHOLD_CROSSINGS.topic, tmp_path / "crossings.csv")
    assert len(report["events"]) == len(crossings) > 0

    state = _page_in_chromium(page, tmp_path / "page.png")
    assert state["numbers"] == report
    assert "P07" in state["header"] and "abduction" in state["header"] and "30 N/m" in state["header"]
    assert [alt for alt, complete, width in state["images"] if complete and width > 0] == \
        ["tendon strain over time", "strain map"]
    rgb = np.asarray(Image.open(tmp_path / "page.png").convert("RGB"))
    assert all(_has_colour(rgb, c) > 200 for c in TRACE_RGB)
    _check_pdf(printed, "P07", "abduction", "Range of motion", "Events")


@NEEDS_CHROMIUM
def test_abd01s_report_names_the_trial_and_its_thresholds_above_the_traces(processed_abd01, tmp_path):
    report, page, printed = _report(processed_abd01.path, tmp_path)
    h = report["header"]
    assert h["trial"] == "ABD01" and h["robot"] is None and report["interaction_force"] is None
    _check_against_export(report, processed_abd01.path, tmp_path, {e: 5.0 for e in catalogue.RC_ELEMENTS}, 1.0)
    assert report["events"] == [] and all(e["time_over_s"] == 0 for e in report["elements"])
    text = page.read_text()
    assert "No tendon crossed its threshold." in text and "Not recorded (no robot in this session)." in text
    # The page is whole: the same numbers are in the JSON it embeds.
    embedded = re.search(r"<script type='application/json' id='numbers'>(.*?)</script>", text, re.S)
    assert embedded and json.loads(embedded.group(1)) == report
    _check_pdf(printed, "ABD01", "not recorded")


def test_bad_report_options_are_one_line_errors(robot_session, tmp_path):
    page = tmp_path / "r.html"
    for options, fragments in (
            (["--out", str(tmp_path / "r.txt")], ("--out", ".html")),
            (["--out", str(page), "--pdf", str(tmp_path / "r.png")], ("--pdf", ".pdf")),
            (["--out", str(page), "--goal", "elbow=90"], ("--goal", "shoulder_elv")),
            (["--out", str(page), "--goal", "shoulder_elv=high"], ("--goal", "number")),
            (["--out", str(page), "--goal", "shoulder_elv=400"], ("--goal", "180"))):
        assert_one_line_error(run_cli("report", "session", str(robot_session), *options), *fragments)
    assert not page.exists()
    # A recording that has not been processed says which channel is missing and how to make it.
    unprocessed = robot_session.parent.parent / "unprocessed.mcap"
    assert_one_line_error(run_cli("report", "session", str(unprocessed), "--out", str(page)), catalogue.TENDON_STRAIN.topic,
                          "pipeline run")
    assert not page.exists()


@NEEDS_CHROMIUM
def test_the_patient_report_follows_one_patients_sessions_with_each_sessions_numbers(robot_session, tmp_path):
    """Two more sessions beside the first: the same patient at 10 N/m, another at 50 N/m. The
    trend has the patient's two, each with its own report's numbers."""
    folder = robot_session.parent
    for code, stiffness in (("P07", "10"), ("P08", "50")):
        config = tmp_path / f"{code}.toml"
        config.write_text(SESSION.replace('"P07"', f'"{code}"').replace("= 30", f"= {stiffness}"))
        bag = tmp_path / f"{code}-k{stiffness}.mcap"
        for args in (("simulate", "session", "--exercise", "abduction", "--stiffness", stiffness, "--duration", "3",
                      "--config", str(config), "--out", str(bag)),
                     ("ingest", "ros2", str(bag), "--config", str(config), "--out", str(folder)),
                     ("run", str(folder / bag.name))):
            result = run_cli(*args)
            assert result.returncode == 0, result.stderr
    page = tmp_path / "trend.html"
    result = run_cli("report", "patient", str(folder), "--patient", "P07", "--out", str(page), "--json")
    assert result.returncode == 0, result.stderr
    trend = json.loads(result.stdout)
    assert trend["patient"] == "P07" and [s["recording"] for s in trend["sessions"]] == ["P07-k10.mcap", "abd.mcap"]
    assert [s["stiffness_n_per_m"] for s in trend["sessions"]] == [10.0, 30.0]
    for s in trend["sessions"]:
        one, _, _ = _report(folder / s["recording"], tmp_path)
        assert s["peak_strain_pct"] == {e["element"]: e["peak_strain_pct"] for e in one["elements"]}
        assert s["time_over_s"] == {e["element"]: e["time_over_s"] for e in one["elements"]}
    everyone = json.loads(run_cli("report", "patient", str(folder), "--out", str(tmp_path / "all.html"), "--json").stdout)
    assert everyone["patients"] == ["P07", "P08"] and everyone["patient"] is None and len(everyone["sessions"]) == 3
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    options = webdriver.ChromeOptions()
    options.binary_location = shutil.which("chromium")
    for flag in ("--headless", "--no-sandbox", "--disable-gpu", f"--user-data-dir={tempfile.mkdtemp(prefix='chromium-')}"):
        options.add_argument(flag)
    driver = webdriver.Chrome(service=Service(shutil.which("chromedriver")), options=options)
    try:
        driver.get(page.resolve().as_uri())
        rows = driver.execute_script("return document.querySelectorAll('table')[1].rows.length")
        image = driver.execute_script("return [document.images[0].complete, document.images[0].naturalWidth]")
    finally:
        driver.quit()
    assert rows == 3 and image[0] and image[1] > 500  # a header row and the two sessions; the plot drawn
    assert_one_line_error(run_cli("report", "patient", str(folder), "--patient", "P99", "--out", str(page)),
                          "no processed sessions of patient P99")
