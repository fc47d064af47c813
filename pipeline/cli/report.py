"""``pipeline report sessions``: exercise x stiffness across processed robot recordings, peak
rotator-cuff strain and peak interaction force, and when each session began
(:func:`pipeline.reports.validate.sessions_report`); ``pipeline report session REC``: one
session's page for a clinician (:mod:`pipeline.reports.session_report`)."""

from __future__ import annotations

import argparse
from pathlib import Path

from rich.table import Table

from pipeline.errors import OptionError, PipelineError
from pipeline.cli.common import ROBOT_RECORDINGS, Subparsers, err, group, out, print_json
from pipeline.cli.outputs import file_target, not_an_input


def cmd_report_sessions(args: argparse.Namespace) -> int:
    from pipeline.reports import validate

    folder = Path(args.folder) if args.folder else ROBOT_RECORDINGS
    rows = validate.sessions_report(folder)
    if not rows:
        raise PipelineError(f"{folder}: no processed robot recordings (simulate, ingest ros2 and run them first)")
    if args.json:
        print_json(rows)
        return 0
    table = Table("exercise", "K (N/m)", "robot", "force from", "peak RC strain (%)", "element", "peak force (N)",
                  "started (UTC)", "recording", title=f"robot sessions in {folder}")
    for r in rows:
        # The date to the second: the clock's name and its nanoseconds are in --json and `info`.
        started = r["start"]["utc"][:19].replace("T", " ") if r["start"] else "?"
        table.add_row(r["exercise"] or "?", f"{r['stiffness_N_per_m']:g}" if r["stiffness_N_per_m"] is not None else "?",
                      r["robot"] or "?", r["force_source"] or "?", f"{r['peak_strain_pct']:.2f}", r["peak_strain_element"],
                      f"{r['peak_force_N']:.2f}", started, r["recording"])
    out.print(table)
    return 0


def _goals(items: list[str]) -> dict[str, float]:
    from pipeline.reports.session_report import GH

    goals: dict[str, float] = {}
    for item in items:
        name, sep, value = item.partition("=")
        if not sep or name not in GH:
            raise OptionError("--goal", f"expected ANGLE=DEG with ANGLE one of {', '.join(GH)}", item)
        try:
            deg = float(value)
        except ValueError:
            raise OptionError("--goal", "the goal is not a number of degrees", item) from None
        if not -180.0 <= deg <= 180.0:
            raise OptionError("--goal", "the goal must be within -180 to 180 degrees", item)
        goals[name] = deg
    return goals


def cmd_report_session(args: argparse.Namespace) -> int:
    from pipeline.reports import session_report

    target = file_target("--out", args.out, "an .html file")
    if target.suffix.lower() not in (".html", ".htm"):
        raise OptionError("--out", "expected an .html file", target)
    pdf_target = file_target("--pdf", args.pdf, "a .pdf file") if args.pdf else None
    if pdf_target is not None and pdf_target.suffix.lower() != ".pdf":
        raise OptionError("--pdf", "expected a .pdf file", pdf_target)
    not_an_input("--out", target, [Path(args.recording)])
    goals = _goals(args.goal or [])
    report = session_report.numbers(args.recording, goals)
    images = session_report.figures(args.recording, report)
    session_report.write(report, images, target)
    err.print(f"wrote {target}")
    if pdf_target is not None:
        session_report.pdf(target, pdf_target)
        err.print(f"wrote {pdf_target}")
    if args.json:
        print_json(report)
    return 0


def cmd_report_patient(args: argparse.Namespace) -> int:
    from pipeline.reports import session_report

    target = file_target("--out", args.out, "an .html file")
    if target.suffix.lower() not in (".html", ".htm"):
        raise OptionError("--out", "expected an .html file", target)
    folder = Path(args.folder)
    if not folder.is_dir():
        raise OptionError("FOLDER", "not a folder of recordings", folder)
    trend = session_report.patient(folder, args.patient)
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = target.with_name(f".{target.name}.tmp")
    tmp.write_text(session_report.patient_html(trend, session_report.patient_figure(trend)), encoding="utf-8")
    tmp.replace(target)
    err.print(f"wrote {target} ({len(trend['sessions'])} sessions)")
    if args.json:
        print_json(trend)
    return 0


def register(sub: Subparsers) -> None:
    rp_sub = group(sub, "report", "summaries across recordings", "what")
    rs = rp_sub.add_parser("sessions", help="exercise x stiffness: peak rotator-cuff strain and peak interaction force")
    rs.add_argument("folder", nargs="?", metavar="FOLDER", help=f"processed robot recordings (default {ROBOT_RECORDINGS})")
    rs.add_argument("--json", action="store_true")
    rs.set_defaults(func=cmd_report_sessions)
    ro = rp_sub.add_parser("session", help="one processed session as a page a clinician can read and print: strain "
                                          "against the thresholds, range of motion, effort, force, events, figures")
    ro.add_argument("recording", metavar="RECORDING")
    ro.add_argument("--out", required=True, metavar="FILE.html", help="the page (self-contained: no network)")
    ro.add_argument("--pdf", metavar="FILE.pdf", help="also print it to a PDF (headless Chromium)")
    ro.add_argument("--goal", action="append", metavar="ANGLE=DEG",
                    help="a range-of-motion goal, the angle to reach (plane_elv, shoulder_elv, axial_rot; repeatable)")
    ro.add_argument("--json", action="store_true", help="print the report's numbers as JSON")
    ro.set_defaults(func=cmd_report_session)
    rt = rp_sub.add_parser("patient", help="the trend across a patient's processed sessions: peak strain per element, "
                                          "time over the thresholds, range of motion, stiffness, per session")
    rt.add_argument("folder", metavar="FOLDER")
    rt.add_argument("--out", required=True, metavar="FILE.html", help="the page (self-contained: no network)")
    rt.add_argument("--patient", metavar="CODE", help="only this patient's sessions (the session file's patient)")
    rt.add_argument("--json", action="store_true", help="print the numbers as JSON")
    rt.set_defaults(func=cmd_report_patient)
