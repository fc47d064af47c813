"""``pipeline validate ...``: the results against the published ones (ik, matlab, emg), a robot
session against the simulator's truth (session, estimators), live against offline (live).

The comparisons are :mod:`pipeline.reports.validate`'s; this module parses the options, shows progress
and renders each report (``--json``: the report as it is). ``ik``, ``matlab`` and ``emg`` exit
with 1 when a bound is broken.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Callable

from rich.table import Table

from pipeline.models import data
from pipeline.cli.common import DEFAULT_RECORDINGS, Subparsers, group, out, print_json, recordings_folder
from pipeline.cli.common import progress as progress_display
from pipeline.cli.outputs import folder_target


def cmd_validate_ik(args: argparse.Namespace) -> int:
    from pipeline.reports import validate

    trials = validate.ik_trials(args.trial)
    folder = recordings_folder(args.recordings)
    data.root()
    with progress_display() as progress:
        task = progress.add_task("validate ik", total=len(trials))
        report = validate.ik(trials, folder, progress=lambda trial: progress.advance(task))
    if args.json:
        print_json(report)
    else:
        print_ik(report)
    return 0 if report["pass"] else 1


def print_ik(report: dict) -> None:
    from pipeline.reports.validate import IK_BOUNDS_TEXT

    first = next(iter(report["trials"].values()))
    coords = list(first["rms_deg"])
    table = Table("trial", *[c.replace("_", " ") for c in coords], "pe+ar", "markers mm", "pass",
                  title="unfiltered IK vs reference/ik: RMS (deg)", title_justify="left", box=None)
    for trial, row in report["trials"].items():
        pair = next(iter(row["rms_deg_combined"].values()), None)
        table.add_row(trial, *[f"{row['rms_deg'][c]:.3f}" for c in coords],
                      "-" if pair is None else f"{pair:.3f}", f"{row['marker_rms_mm_mean']:.1f}",
                      "yes" if row["pass"] else "NO: " + "; ".join(row["failures"]))
    out.print(table)
    out.print(f"bounds: {IK_BOUNDS_TEXT}")


def cmd_validate_matlab(args: argparse.Namespace) -> int:
    from pipeline.reports import validate

    trials = validate.matlab_trials(args.trial)
    folder = recordings_folder(args.recordings)
    data.root()
    with progress_display() as progress:
        task = progress.add_task("validate matlab", total=len(trials) * len(validate.MATLAB_SETTINGS[args.gh]))
        result = validate.matlab_settings(trials, folder, args.gh, progress=lambda trial: progress.advance(task))
    if args.json:
        print_json(result)
    else:
        print_matlab(result["settings"])
    return 0 if result["pass"] else 1


def print_matlab(reports: dict) -> None:
    from pipeline.reports.validate import MATLAB_BOUNDS

    for setting, report in reports.items():
        table = Table("trial", "frames", "MAE", "worst muscle", "its MAE", "max |error|", "unsolved", "pass",
                      title=f"activations vs MATLAB RMR, {setting.replace('_', ' ')} (reference kinematics)",
                      title_justify="left", box=None)
        for trial, row in report["trials"].items():
            table.add_row(trial, str(row["frames"]), f"{row['mae']:.2e}", row["worst_muscle"], f"{row['worst_muscle_mae']:.2e}",
                          f"{row['max_abs_error']:.3f}", str(row["unsolved_frames"]), "yes" if row["pass"] else "NO")
        out.print(table)
    out.print(f"bounds: MAE <= {MATLAB_BOUNDS['mae']:g}, worst muscle MAE <= {MATLAB_BOUNDS['worst_muscle_mae']:g}")


def cmd_validate_emg(args: argparse.Namespace) -> int:
    from pipeline.reports import validate

    folder = recordings_folder(args.recordings)
    figures = folder_target("--figures", args.figures) if args.figures else folder / "validation"
    data.root()
    with progress_display() as progress:
        task = progress.add_task("validate emg", total=18)
        report = validate.emg(folder, figures, args.kinematics, args.as_published,
                              progress=lambda trial: progress.advance(task))
    report["figures"] = str(figures)
    if args.json:
        print_json(report)
    else:
        print_emg(report, args.kinematics, args.as_published)
    return 0 if report["pass"] else 1


def print_emg(report: dict, kinematics: str, as_published: bool) -> None:
    from pipeline.reports.validate import EMG_CELL_TOLERANCE

    reading = ", shrug01.exp read as published" if as_published else ""
    table = Table("task", "src", *report["muscles"], title=f"Table I: MAE of activation vs EMG ({kinematics} kinematics, GH on{reading})",
                  title_justify="left", box=None)
    for task_name, row in report["tasks"].items():
        for key, label in (("ours", "ours"), ("matlab", "M"), ("python", "P")):
            cells = []
            for m in report["muscles"]:
                value = row[key][m]
                text = f"{value:.2f}"
                if key == "ours" and abs(value - row["matlab"][m]) > EMG_CELL_TOLERANCE:
                    text += "*"
                cells.append(text)
            table.add_row(task_name if key == "ours" else "", label, *cells)
    out.print(table)
    out.print(f"{report['within_tolerance']} of {report['cells']} cells within {EMG_CELL_TOLERANCE} of the published "
              f"MATLAB value" + ("" if report["pass"] else "; outside (*): " + ", ".join(
                  f"{o['task']} {o['muscle']} {o['ours']:.3f} vs {o['matlab']}" for o in report["outside_tolerance"])))
    out.print(f"figures: {report['figures']}")


def cmd_validate_session(args: argparse.Namespace) -> int:
    from pipeline.reports import validate

    report = validate.session(Path(args.recording), Path(args.truth))
    if args.json:
        print_json(report)
        return 0
    out.print(f"{report['recording']} against {report['truth']} ({report['frames']} frames)")
    out.print(f"  angles: max error {report['angle_error_deg_max']:.4f} deg unfiltered "
              f"({', '.join(f'{k} {v:.4f}' for k, v in report['angle_error_deg'].items())}), "
              f"{report['filtered_angle_error_deg_max']:.4f} deg filtered")
    out.print(f"  elbow wrench: force max error {report['force_error_N_max']:.4f} N (RMS {report['force_error_N_rms']:.4f}), "
              f"torque {report['torque_error_Nm_max']:.4f} N m; peak force {report['peak_force_N']:.2f} N")
    return 0


def cmd_validate_estimators(args: argparse.Namespace) -> int:
    from pipeline.reports import validate

    with progress_display() as progress:
        task = progress.add_task("estimators", total=len(validate.ESTIMATORS))
        report = validate.estimators(Path(args.recording), Path(args.truth),
                                     progress=lambda m: progress.update(task, description=f"estimator {m}", advance=1))
    if args.json:
        print_json(report)
        return 0
    table = Table(title=f"{report['recording']} against {report['truth']} ({report['frames']} frames)")
    for col in ("method", "delay at 1 Hz ms", "lag q ms", "lag force ms", "angle err deg (mean / max)",
                "speed err deg/s rms", "accel err deg/s2 rms", "force err N rms"):
        table.add_column(col, justify="left" if col == "method" else "right")
    for name, r in report["estimators"].items():
        table.add_row(name, f"{r['group_delay_ms_at_1hz']:.1f}", f"{r['lag_ms_q']:.1f}", f"{r['lag_ms_force']:.1f}",
                      f"{r['angle_error_deg_mean']:.4f} / {r['angle_error_deg_max']:.4f}",
                      f"{r['speed_error_deg_s_rms']:.4f}", f"{r['acceleration_error_deg_s2_rms']:.3f}",
                      f"{r['force_error_N_rms']:.3f}")
    out.print(table)
    return 0


def cmd_validate_live(args: argparse.Namespace) -> int:
    from pipeline.reports import validate

    path = Path(args.recording)
    with progress_display() as progress:
        def factory(stage_name: str) -> Callable[[int, int], None]:
            task = progress.add_task(f"{path.stem} {stage_name}", total=None)
            return lambda done, total: progress.update(task, completed=done, total=total)

        report = validate.live(path, Path(args.truth) if args.truth else None, list(args.set or []), progress=factory)
    if args.json:
        print_json(report)
        return 0
    print_live(path, report)
    return 0


def print_live(path: Path, report: dict) -> None:
    out.print(f"{path}: live against offline ({report['kinematics_filter']} filter), {report['frames_compared']} of "
              f"{report['frames']} frames")
    out.print(f"  activation MAE {report['activation_mae']:.4f} (rotator cuff {report['activation_mae_rotator_cuff']:.4f}, "
              f"max {report['activation_max_abs']:.3f})")
    out.print(f"  tendon strain MAE {report['strain_mae_pct']:.4f} % (max {report['strain_max_abs_pct']:.3f} %)")
    lag = report["lag_ms"]
    out.print(f"  lag of live: q (shoulder_elv) {lag['q']:.1f} ms, rotator-cuff activation {lag['activation']:.1f} ms, "
              f"peak strain {lag['strain']:.1f} ms (filter group delay at 1 Hz "
              f"{report['group_delay_s_at_1hz'] * 1000:.1f} ms)")
    for key, what in (("truth", "live"), ("offline_truth", f"offline ({report['kinematics_filter']})")):
        if key in report:
            e = report[key]
            out.print(f"  {what} against the truth ({report['truth_file']}, {e['frames']} frames, strain by "
                      f"{e['strain_method']}): activation MAE {e['activation_mae']:.4f} (rotator cuff "
                      f"{e['activation_mae_rotator_cuff']:.4f}), peak strain error {e['strain_peak_error_pp']:.4f} pp "
                      f"(max {e['strain_peak_error_pp_max']:.4f} pp)")


def cmd_validate_guidance(args: argparse.Namespace) -> int:
    from pipeline.reports.guidance_validation import validate as validate_guidance

    report = validate_guidance(Path(args.folder), None if args.set is None else list(args.set))
    if args.json:
        print_json(report)
    else:
        out.print(f"{args.folder}: {report['episodes']} episodes, threshold {report['threshold_pct']:g} %")
        if "replayed" in report:
            out.print(f"  the guidance of {' and '.join(report['replayed']['modes'])} replayed with "
                      f"{' '.join(report['replayed']['settings'])} (wrench is not: its arm moved with its force)")
        for mode, m in report["modes"].items():
            wf = "-" if m["warned_fraction"] is None else f"{m['warned_fraction']:.2f}"
            ff = "-" if m["false_warning_fraction"] is None else f"{m['false_warning_fraction']:.3f}"
            out.print(f"  {mode:7s} crossings {m['crossings']}  warned >= 300 ms {wf}  false warnings {ff}  "
                      f"time over {m['time_over_s']:.2f} s  peak over {m['peak_over_pp']:.3f} pp")
        for name, c in report["criteria"].items():
            out.print(f"  {'met    ' if c['met'] else 'not met' if c['met'] is False else 'n/a    '} {name}: {c['value']}")
    return 0 if all(c["met"] is not False for c in report["criteria"].values()) else 1


REPLAY_BOUND = 1e-9  # the stage is the live step's code: only the last bits of the arithmetic may differ


def cmd_validate_replay(args: argparse.Namespace) -> int:
    from pipeline.live.replay import guidance as replay_guidance

    report = replay_guidance(args.recording)
    report["bound"] = REPLAY_BOUND
    report["met"] = report["max_abs_difference"] <= REPLAY_BOUND and report["only_one_has"] == 0
    if args.json:
        print_json(report)
    else:
        out.print(f"{args.recording}: the guidance stage over live's own inputs, {report['frames']} frames, "
                  f"{report['restarts']} restarts")
        for topic, c in report["channels"].items():
            out.print(f"  {topic}: largest difference {c['max_abs_difference']:.3g} over {c['values_compared']} values, "
                      f"{c['only_one_has']} only in one")
        out.print(f"  {'met' if report['met'] else 'not met'}: within {REPLAY_BOUND:g}, the same values present")
    return 0 if report["met"] else 1


def register(sub: Subparsers) -> None:
    v_sub = group(sub, "validate", "compare results with the published ones", "what")
    vi = v_sub.add_parser("ik", help="unfiltered IK against reference/ik, RMS per coordinate (exit 1 when a bound is broken)")
    vi.add_argument("--trial", action="append", metavar="TRIAL", help="trial (repeatable; default all 18)")
    vi.add_argument("--recordings", metavar="DIR", help=f"where the trial recordings are or go (default {DEFAULT_RECORDINGS})")
    vi.add_argument("--json", action="store_true")
    vi.set_defaults(func=cmd_validate_ik)
    vm = v_sub.add_parser("matlab", help="activations against the published MATLAB RMR (reference kinematics; exit 1 when a bound is broken)")
    vm.add_argument("--gh", choices=("on", "off", "both"), default="both", help="GH stability constraint (default both)")
    vm.add_argument("--trial", action="append", metavar="TRIAL", help="trial (repeatable; default all with a MATLAB solution)")
    vm.add_argument("--recordings", metavar="DIR", help=f"where the trial recordings are or go (default {DEFAULT_RECORDINGS})")
    vm.add_argument("--json", action="store_true")
    vm.set_defaults(func=cmd_validate_matlab)
    ve = v_sub.add_parser("emg", help="the thesis' Table I: activation vs EMG MAE per task and muscle, beside the published values")
    ve.add_argument("--kinematics", choices=("reference", "ik"), default="reference",
                    help="published IK (default, as the published solutions) or ours")
    ve.add_argument("--as-published", action="store_true",
                    help="read the header-less shrug01.exp as the published analysis did (channels one column off)")
    ve.add_argument("--figures", metavar="DIR", help="where the per-task figures go (default <recordings>/validation)")
    ve.add_argument("--recordings", metavar="DIR", help=f"where the trial recordings are or go (default {DEFAULT_RECORDINGS})")
    ve.add_argument("--json", action="store_true")
    ve.set_defaults(func=cmd_validate_emg)
    vs = v_sub.add_parser("session", help="a processed simulated robot session against the simulator's ground truth")
    vs.add_argument("recording", metavar="RECORDING")
    vs.add_argument("--truth", required=True, metavar="DIR_OR_FILE", help="BAG.truth.parquet, or the folder holding it")
    vs.add_argument("--json", action="store_true")
    vs.set_defaults(func=cmd_validate_session)
    vx = v_sub.add_parser("estimators", help="each kinematics and forces estimator (zero_phase, causal, kalman) on a robot "
                                              "recording's raw channels: delay, lag and errors against the simulator's truth")
    vx.add_argument("recording", metavar="RECORDING")
    vx.add_argument("--truth", required=True, metavar="DIR_OR_FILE", help="BAG.truth.parquet, or the folder holding it")
    vx.add_argument("--json", action="store_true")
    vx.set_defaults(func=cmd_validate_estimators)

    vg = v_sub.add_parser("guidance", help="a closed-loop folder (pipeline simulate closed-loop): warnings ahead, false "
                                           "warnings, time and peak over the thresholds per mode (exit 1 when a bound is broken)")
    vg.add_argument("folder", metavar="DIR")
    vg.add_argument("--set", action="append", metavar="guidance.PARAM=VALUE|safety.NAME=VALUE",
                    help="replay the off and advise runs' guidance over their own inputs with this setting over "
                         "the recorded ones (repeatable): how they would have warned")
    vg.add_argument("--json", action="store_true")
    vg.set_defaults(func=cmd_validate_guidance)
    vr = v_sub.add_parser("replay", help="a live recording made with --guide: the offline guidance stage over live's own "
                                         "inputs reproduces live's guidance (exit 1 when it differs by more than 1e-9)")
    vr.add_argument("recording", metavar="RECORDING")
    vr.add_argument("--json", action="store_true")
    vr.set_defaults(func=cmd_validate_replay)
    vl = v_sub.add_parser("live", help="a finished live recording against the offline pipeline on its raw data")
    vl.add_argument("recording", metavar="RECORDING")
    vl.add_argument("--set", action="append", metavar="STAGE.PARAM=VALUE", help="offline stage parameters")
    vl.add_argument("--truth", metavar="DIR_OR_FILE",
                    help="the simulator's BAG.truth.parquet (or the folder holding RECORDING's): errors against it")
    vl.add_argument("--json", action="store_true")
    vl.set_defaults(func=cmd_validate_live)
