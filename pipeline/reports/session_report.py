"""A session report a clinician can read and print (``pipeline report session REC``): who and
what the session was, how strained each rotator-cuff tendon was against its threshold, the range
of motion reached, the effort and the interaction force, the events, and two figures.

:func:`numbers` is every figure of the page, from the processed recording's own channels, each
computed as stated below so that it can be checked against ``pipeline export`` of the same
channel; :func:`html` lays them out as one self-contained page (no network: the figures are
embedded, the numbers also as JSON in ``<script id="numbers">``); :func:`pdf` prints that page
with a real browser engine (headless Chromium).

Per element, over the frames with a strain (a frame whose solve failed has none):

- ``peak_strain_pct`` and ``peak_time_s``: the largest strain and when (s from the first frame);
  ``mean_strain_pct``: the mean;
- ``time_over_s``: the frames above the element's threshold times the frame period (the median
  interval of the channel's stamps), and ``share_over``: their fraction of the frames;
- ``time_in_margin_s``, ``share_in_margin``: the frames at or under the threshold by less than
  the profile's warning margin.

The thresholds and the margin are those the recording's maps and guidance ran with (its
session's ``[safety]`` table, the defaults for a recording without a session, or a run's
``--set safety...``), so that the report, the events and the maps agree.
"""

from __future__ import annotations

import base64
import html as html_text
import io
import json
import shutil
import subprocess
import tempfile
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from pipeline import catalogue, safety
from pipeline.errors import PipelineError
from pipeline.recording import Recording
from pipeline.reports.validate import session_start
from pipeline.robot.session import session_labels
from pipeline.views.style import ELEMENT_COLOURS

GH = ("plane_elv", "shoulder_elv", "axial_rot")
GH_LABELS = {"plane_elv": "plane of elevation", "shoulder_elv": "elevation", "axial_rot": "axial rotation"}
# The views' element colours (Okabe & Ito's eight); the elements of one muscle are kept apart by
# line style as well.
COLOURS = tuple("#%02X%02X%02X" % c for c in ELEMENT_COLOURS)
STYLES = ("-", "--", "-", "--", ":", "-", "--", "-")


def _channel(rec: Recording, spec: Any, needed: bool = True) -> Any:
    if spec.topic in rec:
        return rec.read(spec.topic)
    if needed:
        raise PipelineError(f"{rec.path}: no channel {spec.topic} (`pipeline run {rec.path}` computes it)")
    return None


def _period_s(t: np.ndarray) -> float:
    return float(np.median(np.diff(t))) if len(t) > 1 else 0.0


def _profile(rec: Recording) -> tuple[np.ndarray, float]:
    """The thresholds (%, by element) and warning margin (pp) the recording's stages ran with:
    the maps' and the guidance's channels record them (a run's ``--set safety...`` included);
    without those channels, the recording's own profile."""
    profile = safety.of_metadata(rec.recording_metadata)
    thresholds = np.asarray(profile.per_element(), dtype=float)
    margin_pp = float(profile.warning_margin_pp)
    for spec in (catalogue.GUIDANCE_ZONE, catalogue.THRESHOLD_CROSSINGS):
        if spec.topic in rec:
            attrs = rec.info(spec.topic).metadata
            if "threshold_pct" in attrs:
                thresholds = np.asarray(json.loads(attrs["threshold_pct"]), dtype=float)
            margin_pp = float(attrs.get("warning_margin_pp", margin_pp))
            break
    return thresholds, margin_pp


def numbers(path: str | Path, goals: Mapping[str, float] | None = None) -> dict[str, Any]:
    """Every number of the report of the processed recording ``path``; ``goals``: the range of
    motion's goals, the largest angle (deg) to reach per glenohumeral coordinate."""
    rec = Recording.open(path)
    rec.verify()
    meta = rec.recording_metadata
    strain = _channel(rec, catalogue.TENDON_STRAIN)
    q = _channel(rec, catalogue.Q)
    act = _channel(rec, catalogue.ACTIVATION)
    wrench = _channel(rec, catalogue.ELBOW_WRENCH, needed=False)
    crossings = _channel(rec, catalogue.THRESHOLD_CROSSINGS, needed=False)
    thresholds, margin_pp = _profile(rec)

    t0 = float(strain.time[0]) if len(strain.time) else 0.0
    period = _period_s(strain.time)
    valid = np.isfinite(strain.values).all(axis=1)
    if not valid.any():
        raise PipelineError(f"{rec.path}: channel {strain.topic} has no frame with a strain (no solve succeeded)")
    s, t = strain.values[valid], strain.time[valid]
    over = s > thresholds
    in_margin = ~over & (thresholds - s < margin_pp)
    elements = []
    for k, name in enumerate(strain.names):
        i = int(np.argmax(s[:, k]))
        elements.append({"element": name, "threshold_pct": float(thresholds[k]),
                         "peak_strain_pct": float(s[i, k]), "peak_time_s": float(t[i] - t0),
                         "mean_strain_pct": float(s[:, k].mean()),
                         "time_over_s": float(over[:, k].sum() * period), "share_over": float(over[:, k].mean()),
                         "time_in_margin_s": float(in_margin[:, k].sum() * period),
                         "share_in_margin": float(in_margin[:, k].mean())})

    motion = []
    for name in GH:
        deg = np.degrees(q.column(name))
        deg = deg[np.isfinite(deg)]
        row: dict[str, Any] = {"coordinate": name, "min_deg": float(deg.min()), "max_deg": float(deg.max()),
                               "range_deg": float(deg.max() - deg.min())}
        if goals and name in goals:
            row["goal_deg"] = float(goals[name])
            row["goal_reached"] = bool(row["max_deg"] >= goals[name])
        motion.append(row)

    effort = []
    for name in catalogue.RC_ELEMENTS:
        a = act.column(name)
        a = a[np.isfinite(a)]
        effort.append({"element": name, "peak_activation": float(a.max()), "mean_activation": float(a.mean())})

    force = None
    if wrench is not None:
        magnitude = np.hypot(wrench.column("force_y"), wrench.column("force_z"))
        magnitude = magnitude[np.isfinite(magnitude)]
        force = {"peak_n": float(magnitude.max()), "mean_n": float(magnitude.mean()), "source": wrench.attrs.get("source", "")}

    events = []
    if crossings is not None:
        for when, event in zip(crossings.time, crossings.values):
            events.append({"time_s": float(when - t0), "element": catalogue.RC_ELEMENTS[int(event[0])],
                           "direction": "above" if event[1] > 0 else "below", "strain_pct": float(event[2]),
                           "threshold_pct": float(event[3])})

    labels = session_labels(meta)
    session = json.loads(meta.get("session", "{}")) if meta.get("dataset") == "robot" else {}
    header = {"recording": Path(rec.path).name, "patient": session.get("patient") or meta.get("patient") or None,
              "start": session_start(rec), "exercise": labels["exercise"] or meta.get("task_label") or None,
              "stiffness_n_per_m": labels["stiffness_N_per_m"], "robot": labels["robot"],
              "model": meta.get("model_name") or meta.get("model_file"), "trial": meta.get("trial") or None,
              "duration_s": float(strain.time[-1] - t0), "frames": int(len(strain.time)),
              "frames_with_strain": int(valid.sum()), "frame_period_s": period,
              "warning_margin_pp": margin_pp}
    return {"header": header, "elements": elements, "range_of_motion": motion, "activation": effort,
            "interaction_force": force, "events": events}


def _png(fig: Any) -> str:
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=130)
    return base64.b64encode(buffer.getvalue()).decode()


def figures(path: str | Path, report: Mapping[str, Any]) -> dict[str, str]:
    """The two figures as base64 PNG: the strain traces against their thresholds, and the map of
    the most strained element at the moment of its peak, with the session's path and its unsafe
    zone."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rec = Recording.open(path)
    strain, q = rec.read(catalogue.TENDON_STRAIN.topic), rec.read(catalogue.Q.topic)
    t = strain.time - strain.time[0]
    thresholds = [e["threshold_pct"] for e in report["elements"]]
    peak = max(e["peak_strain_pct"] for e in report["elements"])
    out: dict[str, str] = {}

    fig, ax = plt.subplots(figsize=(9, 3.8))
    for k, e in enumerate(report["elements"]):
        ax.plot(t, strain.values[:, k], color=COLOURS[k], linestyle=STYLES[k], linewidth=1.6,
                label=e["element"].replace("_", " "))
    # A threshold far above the traces would squash them to the bottom of the plot: it is drawn
    # when within twice the peak, and otherwise named.
    top = peak * 1.15
    shown = sorted({th for th in thresholds if th <= 2 * peak})
    for th in shown:
        ax.axhline(th, color="#b00020", linewidth=1.2, linestyle="-.")
        ax.annotate(f"threshold {th:g} %", (t[-1], th), xytext=(-4, 3), textcoords="offset points", ha="right",
                    color="#b00020", fontsize=9)
        top = max(top, th * 1.1)
    hidden = sorted({th for th in thresholds if th > 2 * peak})
    if hidden:
        ax.set_title(f"thresholds {', '.join(f'{th:g}' for th in hidden)} % lie above the plot", fontsize=9,
                     loc="right", color="#b00020")
    ax.set_ylim(0, top)
    ax.set_xlim(t[0], t[-1])
    ax.set_xlabel("time (s)")
    ax.set_ylabel("tendon strain (%)")
    ax.legend(ncol=4, fontsize=8, loc="upper left", frameon=False, bbox_to_anchor=(0, -0.18))
    fig.tight_layout()
    out["strain"] = _png(fig)
    plt.close(fig)

    maps = rec.read(catalogue.MAP_STRAIN.topic) if catalogue.MAP_STRAIN.topic in rec else None
    if maps is not None and len(maps.time):
        k = int(np.argmax([e["peak_strain_pct"] for e in report["elements"]]))
        element = report["elements"][k]
        when = strain.time[0] + element["peak_time_s"]
        i = int(np.argmin(np.abs(maps.time - when)))
        pe = np.array(json.loads(maps.attrs["plane_elv_deg"]))
        se = np.array(json.loads(maps.attrs["shoulder_elv_deg"]))
        layer = maps.values[i, k]
        fig, ax = plt.subplots(figsize=(6.4, 4.8))
        step_pe, step_se = pe[1] - pe[0], se[1] - se[0]
        extent = (pe[0] - step_pe / 2, pe[-1] + step_pe / 2, se[0] - step_se / 2, se[-1] + step_se / 2)
        image = ax.imshow(layer.T, origin="lower", extent=extent, aspect="auto", cmap="viridis", vmin=0.0,
                          vmax=max(float(np.nanmax(layer)), element["threshold_pct"]), interpolation="nearest")
        bar = fig.colorbar(image, ax=ax)
        bar.set_label("tendon strain (%)")
        th = element["threshold_pct"]
        bar.ax.axhline(th, color="white", linewidth=1.5)
        if np.nanmax(layer) > th:
            ax.contourf(pe, se, layer.T, levels=[th, np.inf], colors="none", hatches=["//"])
            ax.contour(pe, se, layer.T, levels=[th], colors="white", linewidths=1.8)
        ax.plot(np.degrees(q.column("plane_elv")), np.degrees(q.column("shoulder_elv")), color="#ff4f4f",
                linewidth=1.6, label="the session's path")
        ax.plot([np.degrees(np.interp(when, q.time, q.column("plane_elv")))],
                [np.degrees(np.interp(when, q.time, q.column("shoulder_elv")))], marker="o", markersize=11,
                markerfacecolor="white", markeredgecolor="#b00020", markeredgewidth=2.5, linestyle="none",
                label="at the peak")
        ax.set_xlabel("plane of elevation (deg)")
        ax.set_ylabel("elevation (deg)")
        ax.set_title(f"{element['element'].replace('_', ' ')} at its peak ({element['peak_time_s']:.1f} s); "
                     f"hatched: over {th:g} %", fontsize=10)
        ax.legend(fontsize=8, loc="lower right")
        fig.tight_layout()
        out["map"] = _png(fig)
        plt.close(fig)
    return out


def _cell(value: Any, digits: int = 2) -> str:
    if value is None:
        return "-"
    if isinstance(value, float):
        return f"{value:.{digits}f}"
    return html_text.escape(str(value))


def html(report: Mapping[str, Any], images: Mapping[str, str]) -> str:
    """The page: header, tables, figures, and the numbers as JSON."""
    h = report["header"]
    start = h["start"]["utc"][:19].replace("T", " ") + " UTC" if h["start"] else "not recorded"
    header_rows = [("Patient", h["patient"] or "not recorded"), ("Session", start),
                   ("Exercise", h["exercise"] or "not recorded"),
                   ("Robot stiffness", f"{h['stiffness_n_per_m']:g} N/m" if h["stiffness_n_per_m"] else "not recorded"),
                   ("Robot", h["robot"] or "none (motion capture)"), ("Model", h["model"]),
                   ("Recording", h["recording"] + (f" (trial {h['trial']})" if h["trial"] else "")),
                   ("Duration", f"{h['duration_s']:.1f} s, {h['frames']} frames"),
                   ("Thresholds", ", ".join(f"{e['element'].replace('_', ' ')} {e['threshold_pct']:g} %"
                                            for e in report["elements"])),
                   ("Warning margin", f"{h['warning_margin_pp']:g} percentage points below a threshold")]
    parts = ["<!DOCTYPE html><html lang='en'><head><meta charset='utf-8'>",
             f"<title>Session report: {html_text.escape(h['recording'])}</title><style>{CSS}</style></head><body>",
             "<h1>Rotator-cuff strain: session report</h1>",
             "<table class='header'>" + "".join(f"<tr><th>{k}</th><td>{html_text.escape(str(v))}</td></tr>"
                                                for k, v in header_rows) + "</table>",
             "<h2>Tendon strain against the thresholds</h2>",
             "<table><tr><th>element</th><th>threshold %</th><th>peak strain %</th><th>at s</th><th>time over s</th>"
             "<th>share over</th><th>time in margin s</th><th>share in margin</th></tr>"]
    for e in report["elements"]:
        flag = " class='over'" if e["time_over_s"] > 0 else ""
        parts.append(f"<tr{flag}><td>{e['element'].replace('_', ' ')}</td><td>{e['threshold_pct']:g}</td>"
                     f"<td>{e['peak_strain_pct']:.2f}</td><td>{e['peak_time_s']:.1f}</td><td>{e['time_over_s']:.2f}</td>"
                     f"<td>{e['share_over']:.0%}</td><td>{e['time_in_margin_s']:.2f}</td><td>{e['share_in_margin']:.0%}</td></tr>")
    parts.append("</table>")
    if "strain" in images:
        parts.append(f"<figure><img alt='tendon strain over time' src='data:image/png;base64,{images['strain']}'>"
                     "<figcaption>Each element's tendon strain over the session, with its threshold.</figcaption></figure>")
    if "map" in images:
        parts.append(f"<figure><img class='map' alt='strain map' src='data:image/png;base64,{images['map']}'>"
                     "<figcaption>The most strained element's map at its peak (the activations of that moment, "
                     "at its axial rotation), the path of the session, and the unsafe zone.</figcaption></figure>")
    parts.append("<h2>Range of motion</h2><table><tr><th>angle</th><th>least deg</th><th>most deg</th>"
                 "<th>range deg</th><th>goal deg</th></tr>")
    for m in report["range_of_motion"]:
        goal = "-" if "goal_deg" not in m else f"{m['goal_deg']:g} ({'reached' if m['goal_reached'] else 'not reached'})"
        parts.append(f"<tr><td>{GH_LABELS[m['coordinate']]}</td><td>{m['min_deg']:.1f}</td><td>{m['max_deg']:.1f}</td>"
                     f"<td>{m['range_deg']:.1f}</td><td>{goal}</td></tr>")
    parts.append("</table><h2>Rotator-cuff activation</h2><table><tr><th>element</th><th>peak</th><th>mean</th></tr>")
    for a in report["activation"]:
        parts.append(f"<tr><td>{a['element'].replace('_', ' ')}</td><td>{a['peak_activation']:.3f}</td>"
                     f"<td>{a['mean_activation']:.3f}</td></tr>")
    parts.append("</table><h2>Interaction force at the elbow</h2>")
    f = report["interaction_force"]
    parts.append("<p>Not recorded (no robot in this session).</p>" if f is None else
                 f"<p>Peak {f['peak_n']:.1f} N, mean {f['mean_n']:.1f} N (from the robot's {html_text.escape(f['source'])}).</p>")
    parts.append("<h2>Events</h2>")
    if report["events"]:
        parts.append("<table><tr><th>at s</th><th>element</th><th>went</th><th>strain %</th></tr>" + "".join(
            f"<tr><td>{e['time_s']:.2f}</td><td>{e['element'].replace('_', ' ')}</td><td>{e['direction']} "
            f"{e['threshold_pct']:g} %</td><td>{e['strain_pct']:.2f}</td></tr>" for e in report["events"]) + "</table>")
    else:
        parts.append("<p>No tendon crossed its threshold.</p>")
    parts.append("<p class='note'>Estimated by a musculoskeletal model from the arm's pose and the interaction "
                 "force: a research tool, not a diagnosis or a certified measurement.</p>")
    parts.append(f"<script type='application/json' id='numbers'>{json.dumps(report)}</script></body></html>")
    return "".join(parts)


CSS = """
body { font-family: 'DejaVu Sans', Arial, sans-serif; font-size: 11pt; color: #111; margin: 2em auto; max-width: 60em; }
h1 { font-size: 17pt; margin-bottom: .4em; } h2 { font-size: 13pt; margin-top: 1.4em; border-bottom: 1px solid #999; }
table { border-collapse: collapse; margin: .5em 0; } th, td { padding: .15em .7em; text-align: left; }
tr + tr td { border-top: 1px solid #ddd; } table.header th { font-weight: normal; color: #555; }
tr.over td { background: #fde7e9; } figure { margin: 1em 0; } img { max-width: 100%; } img.map { max-width: 70%; }
figcaption, .note { font-size: 9pt; color: #555; }
@page { size: A4; margin: 14mm; } @media print { body { margin: 0; } h2 { break-after: avoid; } figure { break-inside: avoid; } }
"""


def write(report: Mapping[str, Any], images: Mapping[str, str], out: Path) -> Path:
    """The page at ``out``, written whole (a temporary file renamed): never a half page."""
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.tmp")
    tmp.write_text(html(report, images), encoding="utf-8")
    tmp.replace(out)
    return out


def pdf(page: Path, out: Path, timeout_s: float = 120.0) -> Path:
    """``page`` printed to ``out`` by headless Chromium (A4, no browser header or footer)."""
    browser = shutil.which("chromium") or shutil.which("chromium-browser") or shutil.which("google-chrome")
    if browser is None:
        raise PipelineError("--pdf: no Chromium on this machine (Debian: apt install chromium)")
    out.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as profile:
        tmp = out.with_name(f".{out.name}.tmp.pdf")
        command = [browser, "--headless", "--no-sandbox", "--disable-gpu", f"--user-data-dir={profile}",
                   "--no-pdf-header-footer", f"--print-to-pdf={tmp}", page.resolve().as_uri()]
        done = subprocess.run(command, capture_output=True, text=True, timeout=timeout_s)
        if done.returncode != 0 or not tmp.is_file() or tmp.stat().st_size == 0:
            tmp.unlink(missing_ok=True)
            last = (done.stderr.strip().splitlines() or ["no output"])[-1]
            raise PipelineError(f"--pdf {out}: Chromium did not print the page ({last})")
        tmp.replace(out)
    return out


def patient(folder: str | Path, code: str | None = None) -> dict[str, Any]:
    """The trend across a patient's sessions: each processed session in ``folder`` (of patient
    ``code`` when given), in the order they began, with the numbers of its own report."""
    folder = Path(folder)
    sessions = []
    for path in sorted(folder.glob("*.mcap")):
        rec = Recording.open(path)
        if catalogue.TENDON_STRAIN.topic not in rec:
            continue  # not processed: not a session to report
        one = numbers(path)
        if code is not None and one["header"]["patient"] != code:
            continue
        h = one["header"]
        sessions.append({"recording": h["recording"], "patient": h["patient"],
                         "start_utc": h["start"]["utc"] if h["start"] else None, "exercise": h["exercise"],
                         "stiffness_n_per_m": h["stiffness_n_per_m"], "duration_s": h["duration_s"],
                         "peak_strain_pct": {e["element"]: e["peak_strain_pct"] for e in one["elements"]},
                         "threshold_pct": {e["element"]: e["threshold_pct"] for e in one["elements"]},
                         "time_over_s": {e["element"]: e["time_over_s"] for e in one["elements"]},
                         "range_of_motion_deg": {m["coordinate"]: m["range_deg"] for m in one["range_of_motion"]},
                         "max_deg": {m["coordinate"]: m["max_deg"] for m in one["range_of_motion"]}})
    if not sessions:
        who = f" of patient {code}" if code else ""
        raise PipelineError(f"{folder}: no processed sessions{who} (`pipeline run {folder}` processes them)")
    sessions.sort(key=lambda s: (s["start_utc"] or "", s["recording"]))
    patients = sorted({s["patient"] for s in sessions if s["patient"]})
    return {"folder": str(folder), "patient": code or (patients[0] if len(patients) == 1 else None),
            "patients": patients, "sessions": sessions}


def patient_figure(trend: Mapping[str, Any]) -> str:
    """Peak strain per element and the largest elevation, session after session (base64 PNG)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    sessions = trend["sessions"]
    x = np.arange(1, len(sessions) + 1)
    fig, (top, bottom) = plt.subplots(2, 1, figsize=(9, 6), sharex=True)
    for k, element in enumerate(catalogue.RC_ELEMENTS):
        top.plot(x, [s["peak_strain_pct"][element] for s in sessions], color=COLOURS[k], linestyle=STYLES[k],
                 marker="o", markersize=4, label=element.replace("_", " "))
    top.set_ylabel("peak tendon strain (%)")
    top.legend(ncol=4, fontsize=8, frameon=False, loc="upper left", bbox_to_anchor=(0, 1.28))
    bottom.plot(x, [s["max_deg"]["shoulder_elv"] for s in sessions], color="#333333", marker="o", label="elevation")
    bottom.set_ylabel("largest elevation (deg)")
    bottom.set_xlabel("session")
    bottom.set_xticks(x)
    fig.tight_layout()
    image = _png(fig)
    plt.close(fig)
    return image


def patient_html(trend: Mapping[str, Any], image: str) -> str:
    who = trend["patient"] or ", ".join(trend["patients"]) or "not recorded"
    parts = ["<!DOCTYPE html><html lang='en'><head><meta charset='utf-8'>",
             f"<title>Patient report: {html_text.escape(who)}</title><style>{CSS}</style></head><body>",
             "<h1>Rotator-cuff strain across sessions</h1>",
             f"<table class='header'><tr><th>Patient</th><td>{html_text.escape(who)}</td></tr>"
             f"<tr><th>Sessions</th><td>{len(trend['sessions'])} in {html_text.escape(trend['folder'])}</td></tr></table>",
             f"<figure><img alt='trend across sessions' src='data:image/png;base64,{image}'>"
             "<figcaption>Each element's peak strain and the largest elevation, session after session.</figcaption></figure>",
             "<h2>Sessions</h2><table><tr><th>#</th><th>began (UTC)</th><th>exercise</th><th>K N/m</th>"
             "<th>peak strain % (element)</th><th>time over s</th><th>elevation range deg</th></tr>"]
    for n, s in enumerate(trend["sessions"], 1):
        element = max(s["peak_strain_pct"], key=lambda e: s["peak_strain_pct"][e])
        over = sum(s["time_over_s"].values())
        began = (s["start_utc"] or "not recorded")[:19].replace("T", " ")
        parts.append(f"<tr{' class=over' if over > 0 else ''}><td>{n}</td><td>{began}</td>"
                     f"<td>{_cell(s['exercise'])}</td><td>{_cell(s['stiffness_n_per_m'], 0)}</td>"
                     f"<td>{s['peak_strain_pct'][element]:.2f} ({element.replace('_', ' ')})</td><td>{over:.2f}</td>"
                     f"<td>{s['range_of_motion_deg']['shoulder_elv']:.1f}</td></tr>")
    parts.append("</table><p class='note'>Time over: summed over the elements. Estimated by a musculoskeletal "
                 "model: a research tool, not a diagnosis or a certified measurement.</p>")
    parts.append(f"<script type='application/json' id='numbers'>{json.dumps(trend)}</script></body></html>")
    return "".join(parts)
