"""``pipeline simulate ...``: synthetic robot sessions (a KUKA LBR bag as the lbr_fri_ros2_stack
records it, and its ground truth) and shoulder calibration movements, by
:mod:`pipeline.robot.simulate`."""

from __future__ import annotations

import argparse
import math
from dataclasses import fields, replace
from pathlib import Path
from typing import Any

from pipeline.errors import OptionError, PipelineError
from pipeline.safety import Safety
from pipeline.robot.limits import MAX_DURATION_S, MIN_RANGE_DEG, MIN_SPLIT_S
from pipeline.robot.limits import MAX_SHOULDER_FROM_BASE_M as MAX_CENTER_M
from pipeline.robot.limits import MAX_STIFFNESS_N_PER_M as MAX_STIFFNESS
from pipeline.cli.common import ROBOT_RECORDINGS, Subparsers, between, err, group, non_negative_int, session
from pipeline.cli.common import progress as progress_display
from pipeline.cli.outputs import file_target, folder_target, new_outputs, not_an_input, through_folders




def _not_the_config(option: str, out: Path, args: argparse.Namespace) -> None:
    """The bag (or its truth) is never the session config it was simulated with."""
    from pipeline.robot import simulate

    if getattr(args, "config", None):
        for path in (out, simulate.truth_path(out)):
            not_an_input(option, path, [Path(args.config)])


def _simulation_inputs(args: argparse.Namespace) -> tuple[Any, Any, Any]:
    """(session, glenohumeral model, base settings) for `pipeline simulate ...`: the session
    config's robot unless --robot gives one."""
    from pipeline.models import data
    from pipeline.models import model as model_files
    from pipeline.robot import simulate
    from pipeline.models.shoulder import Glenohumeral

    config = session(args)
    if args.robot:
        config = replace(config, robot=args.robot)
    gh = Glenohumeral(data.path(model_files.MODEL_2KG if config.load == "2kg" else model_files.MODEL_NO_LOAD))
    from pipeline.robot.stack import RELEASES

    rate = args.rate_hz if args.rate_hz is not None else RELEASES[args.stack].rate_hz
    settings = simulate.Settings(rate_hz=rate, fri=f"fri-{args.fri}", seed=args.seed, stack=args.stack)
    return config, gh, settings


def _plain_mcap(args: argparse.Namespace) -> bool:
    return (args.storage, args.compression) == ("mcap", "none")


def _bag_outputs(option: str, out: Path, args: argparse.Namespace) -> list[Path]:
    """The bag and the truth beside it, checked before anything is simulated: ``out`` may be a
    .mcap file or a rosbag2 folder (sqlite3 and compressed bags: a folder only), and neither it
    nor its truth is replaced without --overwrite."""
    from pipeline.robot import bag_writer, simulate

    through_folders(option, out)
    if out.exists() and not out.is_dir() and bag_writer.is_folder_target(out):
        raise OptionError(option, "is a file, expected BAG.mcap or a rosbag2 folder", out)
    if not _plain_mcap(args) and not bag_writer.is_folder_target(out):
        raise PipelineError(f"option {option} {out}: a --storage {args.storage} --compression {args.compression} bag is "
                            f"a rosbag2 folder (as ros2 bag record writes it): give a folder name without .mcap")
    if not _plain_mcap(args) and args.split_s:
        raise PipelineError(f"option --split-s: split files are written for uncompressed MCAP bags only "
                            f"(not --storage {args.storage} --compression {args.compression})")
    truth = simulate.truth_path(out)
    file_target(option, truth, "a file for the bag's truth")
    outputs = [out, truth]
    new_outputs(option, outputs, args.overwrite)
    return outputs


def cmd_simulate_session(args: argparse.Namespace) -> int:
    from pipeline.robot import simulate

    exercises = list(simulate.EXERCISES) if args.all else [args.exercise]
    stiffnesses = [10.0, 30.0, 50.0] if args.all else [args.stiffness]
    if not args.all and (args.exercise is None or args.stiffness is None):
        raise PipelineError("pipeline simulate session: give --exercise and --stiffness, or --all")
    option = "--out-dir" if args.all or not args.out else "--out"
    folder = Path(args.out_dir or ROBOT_RECORDINGS / "bags")
    if option == "--out-dir":
        folder_target("--out-dir", folder)
    outs = []
    for exercise in exercises:
        for k in stiffnesses:
            name = f"{exercise}_K{k:g}" + (".mcap" if _plain_mcap(args) else "")
            out = folder / name if option == "--out-dir" else Path(args.out)
            _bag_outputs(option, out, args)  # every output checked before any work
            _not_the_config(option, out, args)
            outs.append((exercise, k, out))
    config, gh, base = _simulation_inputs(args)
    runs = []
    for exercise, k, out in outs:
        settings = replace(base, exercise=exercise, stiffness=k, duration=args.duration)
        if args.no_noise:
            settings = settings.without_noise()
        settings.check()  # every run's settings checked before the first bag is written
        runs.append((settings, out))
    written = []
    with progress_display() as progress:
        task = progress.add_task("simulate sessions", total=len(runs))
        for settings, out in runs:
            sim = simulate.simulate(config, gh, settings)
            simulate.write_bag(sim, config, out, settings, split_s=args.split_s if not args.all else 0.0,
                               storage=args.storage, compression=args.compression)
            truth = simulate.write_truth(sim, settings, config, out)
            written.append((out, truth))
            progress.advance(task)
    for out, truth in written:
        err.print(f"wrote {out} and {truth.name}", markup=False)
    return 0


def cmd_simulate_calibration(args: argparse.Namespace) -> int:
    from pipeline.robot import simulate

    try:
        center = tuple(float(c) for c in args.center.split(","))
    except ValueError:
        center = ()
    if len(center) != 3:
        raise OptionError("--center", f"{args.center!r}, expected X,Y,Z in m (robot base frame)")
    if not all(math.isfinite(c) for c in center):
        raise OptionError("--center", f"{args.center!r}, expected finite X,Y,Z in m (robot base frame)")
    if math.dist(center, (0.0, 0.0, 0.0)) > MAX_CENTER_M:
        raise PipelineError(f"option --center: {args.center!r} is {math.dist(center, (0.0, 0.0, 0.0)):.3g} m from the "
                            f"robot base, expected at most {MAX_CENTER_M:g} m (the LBR reaches 0.8 to 0.82 m, the arm adds "
                            f"less than 1 m)")
    out = Path(args.out)
    _bag_outputs("--out", out, args)
    _not_the_config("--out", out, args)
    config, gh, settings = _simulation_inputs(args)
    cal = simulate.Calibration(center=center, duration=args.duration, range_deg=args.range_deg)
    sim, config, settings = simulate.simulate_calibration(config, gh, cal, settings)
    simulate.write_bag(sim, config, out, settings, split_s=args.split_s, storage=args.storage,
                       compression=args.compression)
    truth = simulate.write_truth(sim, settings, config, out)
    err.print(f"wrote {out} and {truth.name} (shoulder centre {list(center)} m)", markup=False)
    return 0


def _simulation_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--rate-hz", type=between(1.0, 10_000.0, unit="Hz"), default=None, metavar="R",
                   help="the controller rate, 1 to 10000 Hz (default the --stack's: 100 Hz rolling, 200 Hz "
                        "humble-v2.1.2; the stack runs 100 to 1000 Hz)")
    p.add_argument("--stack", choices=("rolling", "humble-v2.1.2"), default="rolling",
                   help="the lbr_fri_ros2_stack whose conventions the bag has: joint names, wrench frame, "
                        "default rate (default rolling)")
    p.add_argument("--storage", choices=("mcap", "sqlite3"), default="mcap",
                   help="rosbag2 storage (default mcap; Humble records sqlite3 unless told -s mcap)")
    p.add_argument("--compression", choices=("none", "message", "file"), default="none",
                   help="rosbag2 zstd compression mode (default none); sqlite3 and compressed bags are folders")
    p.add_argument("--robot", choices=("iiwa7", "iiwa14", "med7", "med14"), help="the LBR model (default the config's)")
    p.add_argument("--fri", type=int, choices=(1, 2), default=1, help="lbr_fri_idl branch of the LBRState (default 1)")
    p.add_argument("--split-s", type=between(MIN_SPLIT_S, MAX_DURATION_S, unit="s", zero=True), default=0.0, metavar="S",
                   help=f"a rosbag2 folder's files split every S s, 0 or {MIN_SPLIT_S:g} to {MAX_DURATION_S:g} s "
                        f"(default 0: one file)")
    p.add_argument("--seed", type=non_negative_int, default=0, metavar="S", help="the noise's seed (default 0)")
    p.add_argument("--config", metavar="SESSION.toml")
    p.add_argument("--overwrite", action="store_true", help="replace the bag and its truth when they exist")


def cmd_simulate_closed_loop(args: argparse.Namespace) -> int:
    from pipeline.live.closed_loop import run_closed_loop
    from pipeline.robot.closed_loop import Patient

    out_dir = folder_target("--out", args.out)
    if out_dir.exists() and any(out_dir.iterdir()):
        raise OptionError("--out", "the folder is not empty (a closed-loop run writes a folder of its own)", out_dir)
    patient = Patient(stiffness_n_per_m=args.patient_stiffness, max_speed_deg_s=args.max_speed)
    plan = run_closed_loop(args.episodes, args.seed, out_dir, tuple(args.mode or ("off", "advise", "wrench")), patient,
                           args.threshold, args.warning_margin, args.stiffness, max_force_n=args.max_force,
                           progress=lambda text: err.print(text))
    err.print(f"wrote {out_dir}: {len(plan['episodes'])} episodes x {', '.join(plan['modes'])} "
              f"(`pipeline validate guidance {out_dir}` compares them)")
    return 0


def register(sub: Subparsers) -> None:
    sim_sub = group(sub, "simulate", "synthetic robot sessions", "what")
    ss = sim_sub.add_parser("session", help="a KUKA LBR session bag as the lbr_fri_ros2_stack records it (a .mcap file "
                                            "or a rosbag2 folder) and its ground truth (BAG.truth.parquet)")
    ss.add_argument("--exercise", choices=("abduction", "adduction", "flexion", "extension"))
    ss.add_argument("--stiffness", type=between(0.0, MAX_STIFFNESS, above=True, unit="N/m"), metavar="K",
                    help=f"positional stiffness, above 0 and at most {MAX_STIFFNESS:g} N/m (the LBR's Cartesian "
                         f"impedance limit)")
    ss.add_argument("--duration", type=between(0.0, MAX_DURATION_S, above=True, unit="s"), default=10.0, metavar="S",
                    help=f"seconds of session, at most {MAX_DURATION_S:g} (default 10)")
    ss.add_argument("--no-noise", action="store_true",
                    help="exact sensors and no torque filter (the driver's estimator keeps its dead-band and lag)")
    ss.add_argument("--out", metavar="BAG", help="BAG.mcap, or a folder: a rosbag2 folder")
    ss.add_argument("--all", action="store_true", help="the twelve sessions: 4 exercises x K = 10, 30, 50 N/m")
    ss.add_argument("--out-dir", metavar="DIR", help=f"folder for --all (default {ROBOT_RECORDINGS}/bags)")
    _simulation_options(ss)
    ss.set_defaults(func=cmd_simulate_session)
    sc = sim_sub.add_parser("calibration", help="a shoulder calibration movement (the arm swung about the shoulder "
                                                "with the brace on) about a known centre, and its truth")
    sc.add_argument("--center", required=True, metavar="X,Y,Z",
                    help=f"the GH centre in the robot base frame, m (at most {MAX_CENTER_M:g} m from the base)")
    sc.add_argument("--out", required=True, metavar="BAG", help="BAG.mcap, or a folder: a rosbag2 folder")
    sc.add_argument("--duration", type=between(0.0, MAX_DURATION_S, above=True, unit="s"), default=20.0, metavar="S",
                    help=f"seconds of calibration movement, at most {MAX_DURATION_S:g} (default 20)")
    sc.add_argument("--range-deg", type=between(MIN_RANGE_DEG, 90.0, unit="deg"), default=40.0, metavar="DEG",
                    help=f"elevation and plane of elevation swing, peak to peak, {MIN_RANGE_DEG:g} to 90 (default 40)")
    _simulation_options(sc)
    sc.set_defaults(func=cmd_simulate_calibration)
    cl = sim_sub.add_parser("closed-loop", help="a simulated patient in a simulated robot's brace, live mode in the loop "
                                                "over Zenoh: seeded episodes, each with guidance off, advise and wrench")
    cl.add_argument("--episodes", type=between(1, 1000, integer=True), default=20, metavar="N", help="episodes (default 20)")
    cl.add_argument("--seed", type=non_negative_int, default=0, metavar="S", help="the episodes' seed (default 0)")
    cl.add_argument("--out", required=True, metavar="DIR", help="a new folder: one live recording per mode")
    cl.add_argument("--mode", action="append", choices=("off", "advise", "wrench"),
                    help="run only these modes (repeatable; default all three)")
    cl.add_argument("--threshold", type=between(0.0, 100.0, above=True, unit="%"), default=1.4, metavar="PCT",
                    help="the simulated patient's threshold for every element, %% (default 1.4: the raises' strain "
                         "is about 1 %% at rest mid-range, more towards the end of the range and with effort)")
    cl.add_argument("--warning-margin", type=between(0.0, 50.0, above=True, unit="pp"), default=0.2, metavar="PP",
                    help="the profile's warning margin, percentage points (default 0.2, for thresholds near 1 %%)")
    most = next(f.metadata["maximum"] for f in fields(Safety) if f.name == "max_force_n")  # the profile's own bound
    cl.add_argument("--max-force", type=between(0.0, most, above=True, unit="N"), default=Safety.max_force_n, metavar="N",
                    help="the profile's largest force the robot may add (default 10 N, the profile's default)")
    cl.add_argument("--stiffness", type=between(0.0, MAX_STIFFNESS, above=True, unit="N/m"), default=30.0, metavar="K",
                    help="the robot's positional stiffness (default 30 N/m)")
    cl.add_argument("--patient-stiffness", type=between(1.0, 5000.0, unit="N/m"), default=100.0, metavar="K",
                    help="the patient's arm stiffness about the intended path (default 100 N/m)")
    cl.add_argument("--max-speed", type=between(1.0, 360.0, unit="deg/s"), default=60.0, metavar="DEG_S",
                    help="the episodes' largest peak speed (default 60 deg/s)")
    cl.set_defaults(func=cmd_simulate_closed_loop)
