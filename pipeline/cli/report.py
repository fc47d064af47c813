"""``pipeline report sessions``: exercise x stiffness across processed robot recordings, peak
rotator-cuff strain and peak interaction force, and when each session began
(:func:`pipeline.reports.validate.sessions_report`)."""

from __future__ import annotations

import argparse
from pathlib import Path

from rich.table import Table

from pipeline.errors import PipelineError
from pipeline.cli.common import ROBOT_RECORDINGS, Subparsers, group, out, print_json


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


def register(sub: Subparsers) -> None:
    rp_sub = group(sub, "report", "summaries across recordings", "what")
    rs = rp_sub.add_parser("sessions", help="exercise x stiffness: peak rotator-cuff strain and peak interaction force")
    rs.add_argument("folder", nargs="?", metavar="FOLDER", help=f"processed robot recordings (default {ROBOT_RECORDINGS})")
    rs.add_argument("--json", action="store_true")
    rs.set_defaults(func=cmd_report_sessions)
