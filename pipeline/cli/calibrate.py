"""``pipeline calibrate shoulder``: the glenohumeral centre in the robot's base frame from a
calibration movement (a sphere fit of the elbow positions, :mod:`pipeline.sources.calibration`),
optionally written into a session config."""

from __future__ import annotations

import argparse
from pathlib import Path

from pipeline.cli.common import Subparsers, err, group, out, print_json, session
from pipeline.cli.outputs import file_target, not_an_input


def cmd_calibrate_shoulder(args: argparse.Namespace) -> int:
    from pipeline.sources import calibration

    config = session(args) if args.config else None
    if args.out:
        file_target("--out", args.out, "a session config file (SESSION.toml)", ".toml")
        # --out may be --config (its shoulder_in_base replaced), never the bag
        not_an_input("--out", args.out, [Path(args.bag)])
    fit, used = calibration.calibrate(Path(args.bag), config)
    report = fit.as_dict()
    if args.out:
        comment = (f"pipeline calibrate shoulder {Path(args.bag).name}: residual {fit.residual_mm:.2f} mm, "
                   f"range {fit.angle_range_deg:.0f} deg")
        calibration.write_session_toml(args.out, fit.center_m, args.config, comment)
        report["written"] = str(args.out)
    for text in fit.warnings:
        err.print(f"warning: {args.bag}: {text}", markup=False)
    if args.json:
        print_json(report)
        return 0
    c = fit.center_m
    out.print(f"{args.bag} ({used.robot}, {fit.samples} samples): shoulder_in_base = [{c[0]:.4f}, {c[1]:.4f}, {c[2]:.4f}] m, "
              f"radius {fit.radius_m:.4f} m, residual {fit.residual_mm:.2f} mm, range {fit.angle_range_deg:.1f} deg, "
              f"uncertainty about {fit.center_uncertainty_mm:.2f} mm")
    if args.out:
        out.print(f"wrote {args.out}")
    return 0


def register(sub: Subparsers) -> None:
    cal_sub = group(sub, "calibrate", "calibrations for robot sessions", "what")
    cs = cal_sub.add_parser("shoulder", help="the GH centre in the robot base from a calibration movement (a sphere fit of "
                                             "the elbow positions)")
    cs.add_argument("bag", metavar="BAG", help="BAG.mcap or a rosbag2 folder")
    cs.add_argument("--config", metavar="SESSION.toml", help="the brace, robot model and topics (default: the built-in session)")
    cs.add_argument("--out", metavar="SESSION.toml", help="write the session config (--config's, or a new one) with "
                                                          "shoulder_in_base replaced")
    cs.add_argument("--json", action="store_true")
    cs.set_defaults(func=cmd_calibrate_shoulder)
