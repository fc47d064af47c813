"""The ``pipeline`` command.

Every user error ends in one line on stderr (``error: ...``) naming the file, channel or option,
and exit code 2; data goes to stdout, progress and status to stderr.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Sequence

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

from . import __version__, data
from .errors import PipelineError
from .recording import Recording

# Where `pipeline run` with no recording, and `pipeline ingest` without --out, put recordings.
DEFAULT_RECORDINGS = Path(os.environ.get("PIPELINE_RECORDINGS") or data.REPO_ROOT / "recordings" / "seth2019")
DEFAULT_TRIAL = "ABD01"

def _console(stderr: bool) -> Console:
    # Off a terminal (CI logs, pipes) rich would wrap at 80 columns: errors must stay one line
    # and tables readable, so give it room and let long lines be long.
    probe = Console(stderr=stderr)
    width = None if probe.is_terminal else 200
    return Console(stderr=stderr, highlight=False, soft_wrap=True, width=width)


err = _console(stderr=True)
out = _console(stderr=False)


class _Parser(argparse.ArgumentParser):
    """argparse, but a usage error is one line and exit code 2 like every other error."""

    def error(self, message: str):  # noqa: D401 - argparse API
        err.print(f"error: {self.prog}: {message} (see `{self.prog} --help`)", markup=False)
        raise SystemExit(2)


def _progress() -> Progress:
    return Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                    console=err, transient=False, disable=not err.is_terminal and not os.environ.get("PIPELINE_PROGRESS"))


# --- run ---------------------------------------------------------------------------------


def _recordings(args_paths: Sequence[str]) -> list[Path]:
    paths: list[Path] = []
    for item in args_paths:
        p = Path(item)
        if p.is_dir():
            found = sorted(p.glob("*.mcap"))
            if not found:
                raise PipelineError(f"{p}: folder holds no .mcap recordings")
            paths += found
        elif p.exists():
            paths.append(p)
        else:
            raise PipelineError(f"{p}: no such recording")
    return paths


def cmd_run(args) -> int:
    from . import runner
    from stages import registry

    settings = list(args.set or [])
    # Shorthands the validation and quick checks use; they are ordinary kinematics parameters.
    if args.kinematics:
        settings.append(f"kinematics.source={args.kinematics}")
    if args.window_s is not None and not (args.window_s > 0 and math.isfinite(args.window_s)):
        raise PipelineError(f"option --window-s {args.window_s}: must be a positive number of seconds")
    if args.frames is not None:
        if args.frames < 1:
            raise PipelineError(f"option --frames {args.frames}: must be a positive number of frames")
        settings.append(f"kinematics.frames={args.frames}")
    stages = runner.apply_overrides(registry(), settings)
    planned = runner.plan(stages, args.stage)
    if args.recordings:
        paths = _recordings(args.recordings)
    else:
        paths = [_ensure_default_recording()]
    if not planned:
        err.print(f"no stages registered yet: {len(paths)} recording(s) left as they are")
        return 0
    results = []
    with _progress() as progress:
        overall = progress.add_task("recordings", total=len(paths))
        for path in paths:
            tasks = {}

            def factory(stage_name, _path=path):
                task = progress.add_task(f"{_path.stem} {stage_name}", total=None)
                tasks[stage_name] = task
                return lambda done, total: progress.update(task, completed=done, total=total)

            ran = runner.run(path, planned, force=args.force, progress=factory, window_s=args.window_s)
            results += ran
            for task in tasks.values():
                progress.remove_task(task)
            if not args.no_view:
                results += _refresh_view(path, ran, progress)
            progress.advance(overall)
    table = Table("recording", "stage", "status", "seconds", "why", title=None, box=None)
    for r in results:
        table.add_row(r.recording.name, r.stage, r.status, f"{r.seconds:.2f}" if r.status == "ran" else "-", r.reason)
    err.print(table)
    for r in results:
        for text in getattr(r, "warnings", ()):
            err.print(f"warning: {r.recording.name} {r.stage}: {text}", markup=False)
    return 0


def _refresh_view(path: Path, ran, progress) -> list:
    """The last step of `pipeline run`: the recording's Rerun view, rewritten when it is missing
    or older than the recording."""
    import time as _time

    from .runner import StageResult
    from .views import rerun_view

    rrd = rerun_view.default_rrd_path(path)
    rec = Recording.open(path)
    if "/kinematics/q" not in rec:
        return []
    if rrd.exists() and rrd.stat().st_mtime >= path.stat().st_mtime and not any(r.status == "ran" for r in ran):
        return [StageResult(rec.path, "view (.rrd)", "fresh", 0.0)]
    task = progress.add_task(f"{path.stem} rerun view", total=None)
    t0 = _time.perf_counter()
    rerun_view.write_rrd(rec, rrd)
    progress.remove_task(task)
    return [StageResult(rec.path, "view (.rrd)", "ran", _time.perf_counter() - t0, f"wrote {rrd.name}")]


def cmd_view(args) -> int:
    from .views import rerun_view

    rec = Recording.open(Path(args.recording))
    with _progress() as progress:
        task = progress.add_task(f"{rec.path.stem} rerun view", total=None)
        summary = rerun_view.write_rrd(rec, Path(args.save) if args.save else None, args.element)
        progress.remove_task(task)
    err.print(f"wrote {summary.rrd} ({summary.frames} frames, {summary.maps} maps, {summary.events} events; "
              f"map shown: {summary.element} and max)")
    if args.no_spawn:
        return 0
    if args.web:
        import signal

        # Ctrl-C and SIGTERM both stop the viewer with this command (a shell that starts it in
        # the background leaves SIGINT ignored, so SIGINT's handler is set here, not inherited).
        def stop(*_):
            raise KeyboardInterrupt

        signal.signal(signal.SIGINT, stop)
        signal.signal(signal.SIGTERM, stop)
        proc, url = rerun_view.serve_web(summary.rrd, args.web_port, args.grpc_port)
        err.print(f"web viewer: {url}  (Ctrl-C to stop)")
        try:
            proc.wait()
        except KeyboardInterrupt:
            # The viewer must not outlive this command: asked to stop, then made to.
            proc.terminate()
            try:
                proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
            return 0
        if proc.returncode not in (0, None, -15):
            last = proc.log_path.read_text(errors="replace").strip().splitlines()[-1:] if proc.log_path.exists() else []
            raise PipelineError(f"the Rerun web viewer stopped (exit {proc.returncode}){': ' + last[0] if last else ''}")
        return 0
    rerun_view.spawn_native(summary.rrd)
    err.print("opened the Rerun viewer")
    return 0


def _ensure_default_recording() -> Path:
    from .sources import seth2019

    path = DEFAULT_RECORDINGS / f"{DEFAULT_TRIAL}.mcap"
    if not path.exists():
        err.print(f"ingesting the default trial {DEFAULT_TRIAL} into {path}")
        seth2019.ingest(DEFAULT_TRIAL, DEFAULT_RECORDINGS)
    return path


# --- ingest ------------------------------------------------------------------------------


ROBOT_RECORDINGS = Path("recordings/robot")


def _session(args):
    from .robot.session import Session

    return Session.from_toml(args.config) if getattr(args, "config", None) else Session()


def cmd_ingest_ros2(args) -> int:
    from .sources import ros2

    # No --config: the defaults, and a simulated bag's own robot model (ros2.read_session).
    session = _session(args) if args.config else None
    for bag in args.bags:
        out = ros2.ingest(bag, Path(args.out) if args.out else ROBOT_RECORDINGS, session, args.overwrite)
        meta = Recording.open(out).recording_metadata
        err.print(f"{bag}: written {out} ({meta['notes']})", markup=False)
        for text in json.loads(meta.get("warnings", "[]")):
            err.print(f"warning: {bag}: {text}", markup=False)
    return 0


def _simulation_inputs(args):
    """(session, glenohumeral model, base settings) for `pipeline simulate ...`: the session
    config's robot unless --robot gives one."""
    from dataclasses import replace

    from . import model as model_files
    from .robot import simulate
    from .robot.shoulder import Glenohumeral

    session = _session(args)
    if args.robot:
        session = replace(session, robot=args.robot)
    gh = Glenohumeral(data.path(model_files.MODEL_2KG if session.load == "2kg" else model_files.MODEL_NO_LOAD))
    settings = simulate.Settings(rate_hz=args.rate_hz, fri=f"fri-{args.fri}", seed=args.seed)
    return session, gh, settings


def cmd_simulate_session(args) -> int:
    from dataclasses import replace

    from .robot import simulate

    exercises = list(simulate.EXERCISES) if args.all else [args.exercise]
    stiffnesses = [10.0, 30.0, 50.0] if args.all else [args.stiffness]
    if not args.all and (args.exercise is None or args.stiffness is None):
        raise PipelineError("pipeline simulate session: give --exercise and --stiffness, or --all")
    session, gh, base = _simulation_inputs(args)
    written = []
    with _progress() as progress:
        task = progress.add_task("simulate sessions", total=len(exercises) * len(stiffnesses))
        for exercise in exercises:
            for k in stiffnesses:
                settings = replace(base, exercise=exercise, stiffness=k, duration=args.duration)
                if args.no_noise:
                    settings = settings.without_noise()
                if args.all or not args.out:
                    out = Path(args.out_dir or ROBOT_RECORDINGS / "bags") / f"{exercise}_K{k:g}.mcap"
                else:
                    out = Path(args.out)
                settings.check()
                sim = simulate.simulate(session, gh, settings)
                simulate.write_bag(sim, session, out, settings, split_s=args.split_s if not args.all else 0.0)
                truth = simulate.write_truth(sim, settings, session, out)
                written.append((out, truth))
                progress.advance(task)
    for out, truth in written:
        err.print(f"wrote {out} and {truth.name}", markup=False)
    return 0


def cmd_simulate_calibration(args) -> int:
    from .robot import simulate

    try:
        center = tuple(float(c) for c in args.center.split(","))
    except ValueError:
        center = ()
    if len(center) != 3:
        raise PipelineError(f"option --center: {args.center!r}, expected X,Y,Z in m (robot base frame)")
    session, gh, settings = _simulation_inputs(args)
    cal = simulate.Calibration(center=center, duration=args.duration, range_deg=args.range_deg)
    sim, session, settings = simulate.simulate_calibration(session, gh, cal, settings)
    out = Path(args.out)
    simulate.write_bag(sim, session, out, settings, split_s=args.split_s)
    truth = simulate.write_truth(sim, settings, session, out)
    err.print(f"wrote {out} and {truth.name} (shoulder centre {list(center)} m)", markup=False)
    return 0


def cmd_validate_session(args) -> int:
    from . import validate

    report = validate.session(Path(args.recording), Path(args.truth))
    if args.json:
        print(json.dumps(report, indent=2))
        return 0
    out.print(f"{report['recording']} against {report['truth']} ({report['frames']} frames)")
    out.print(f"  angles: max error {report['angle_error_deg_max']:.4f} deg unfiltered "
              f"({', '.join(f'{k} {v:.4f}' for k, v in report['angle_error_deg'].items())}), "
              f"{report['filtered_angle_error_deg_max']:.4f} deg filtered")
    out.print(f"  elbow wrench: force max error {report['force_error_N_max']:.4f} N (RMS {report['force_error_N_rms']:.4f}), "
              f"torque {report['torque_error_Nm_max']:.4f} N m; peak force {report['peak_force_N']:.2f} N")
    return 0


def cmd_validate_estimators(args) -> int:
    from . import validate

    with _progress() as progress:
        task = progress.add_task("estimators", total=len(validate.ESTIMATORS))
        report = validate.estimators(Path(args.recording), Path(args.truth),
                                     progress=lambda m: progress.update(task, description=f"estimator {m}", advance=1))
    if args.json:
        print(json.dumps(report, indent=2))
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


def cmd_report_sessions(args) -> int:
    from . import validate

    folder = Path(args.folder) if args.folder else ROBOT_RECORDINGS
    rows = validate.sessions_report(folder)
    if not rows:
        raise PipelineError(f"{folder}: no processed robot recordings (simulate, ingest ros2 and run them first)")
    if args.json:
        print(json.dumps(rows, indent=2))
        return 0
    table = Table("exercise", "K (N/m)", "robot", "force from", "peak RC strain (%)", "element", "peak force (N)",
                  "recording", title=f"robot sessions in {folder}")
    for r in rows:
        table.add_row(r["exercise"] or "?", f"{r['stiffness_N_per_m']:g}" if r["stiffness_N_per_m"] is not None else "?",
                      r["robot"] or "?", r["force_source"] or "?", f"{r['peak_strain_pct']:.2f}", r["peak_strain_element"],
                      f"{r['peak_force_N']:.2f}", r["recording"])
    out.print(table)
    return 0


def cmd_calibrate_shoulder(args) -> int:
    from .robot import calibration

    session = _session(args) if args.config else None
    fit, used = calibration.calibrate(Path(args.bag), session)
    report = fit.as_dict()
    if args.out:
        comment = (f"pipeline calibrate shoulder {Path(args.bag).name}: residual {fit.residual_mm:.2f} mm, "
                   f"range {fit.angle_range_deg:.0f} deg")
        calibration.write_session_toml(args.out, fit.center_m, args.config, comment)
        report["written"] = str(args.out)
    for text in fit.warnings:
        err.print(f"warning: {args.bag}: {text}", markup=False)
    if args.json:
        print(json.dumps(report, indent=2))
        return 0
    c = fit.center_m
    out.print(f"{args.bag} ({used.robot}, {fit.samples} samples): shoulder_in_base = [{c[0]:.4f}, {c[1]:.4f}, {c[2]:.4f}] m, "
              f"radius {fit.radius_m:.4f} m, residual {fit.residual_mm:.2f} mm, range {fit.angle_range_deg:.1f} deg, "
              f"uncertainty about {fit.center_uncertainty_mm:.2f} mm")
    if args.out:
        out.print(f"wrote {args.out}")
    return 0


def cmd_ingest_seth2019(args) -> int:
    from .sources import seth2019

    if args.all == bool(args.trial):
        raise PipelineError("pipeline ingest seth2019: give --trial T (repeatable) or --all")
    trials = list(seth2019.TRIALS) if args.all else [seth2019.trial(t).name for t in args.trial]
    out_dir = Path(args.out) if args.out else DEFAULT_RECORDINGS
    data.root()  # fail before any work when the dataset is missing
    with _progress() as progress:
        task = progress.add_task("ingest seth2019", total=len(trials))
        for name in trials:
            path, what = seth2019.ingest(name, out_dir, overwrite=args.overwrite)
            err.print(f"{name}: {what} {path}")
            progress.advance(task)
    return 0


# --- info / export -----------------------------------------------------------------------


def _info_dict(rec) -> dict:
    channels = []
    for c in rec.channels():
        prov = rec.provenance(c.stage) if c.stage else None
        channels.append({
            "topic": c.topic,
            "schema": c.schema,
            "count": c.count,
            "start": None if c.start_ns is None else c.start_ns / 1e9,
            "end": None if c.end_ns is None else c.end_ns / 1e9,
            "stage": c.stage,
            "params_digest": prov.params_digest if prov else None,
            "role": c.metadata.get("role", "raw"),
            "names": c.names,
            "units": json.loads(c.metadata.get("units", "[]")),
            "sample_rate_hz": float(c.metadata["sample_rate_hz"]) if "sample_rate_hz" in c.metadata else None,
            "digest": c.digest,
        })
    return {
        "path": str(rec.path),
        "channels": channels,
        "metadata": dict(rec.recording_metadata),
        "provenance": [{"stage": p.stage, "code_version": p.code_version, "params": p.params,
                        "params_digest": p.params_digest, "inputs": dict(p.inputs), "outputs": dict(p.outputs)}
                       for p in rec.provenances()],
    }


def cmd_info(args) -> int:
    from .recording import Recording

    from .live import journal

    try:
        rec = Recording.open(args.recording)
    except PipelineError:
        # A live recording whose writer was killed is read up to its last complete chunk; any
        # other damaged file stays an error.
        try:
            rec = Recording.open(args.recording, recover=True)
        except PipelineError:
            rec = None
        if rec is None or not journal.is_journal(rec):
            raise
    info = _info_dict(rec)
    if journal.is_journal(rec):
        info["live"] = ("interrupted: the writer stopped without closing the file (" + rec.truncated + "); "
                        f"`pipeline recover {rec.path}` finishes it") if rec.truncated else \
            "being written by `pipeline live` (or stopped before finishing it)"
    if args.json:
        print(json.dumps(info, indent=2))
        return 0
    meta = info["metadata"]
    title = f"{rec.path}"
    if meta:
        title += f"  ({meta.get('dataset', '')} {meta.get('trial', '')}: {meta.get('movement', '')}, {meta.get('load_kg', '?')} kg)"
    table = Table("topic", "schema", "count", "start s", "end s", "rate Hz", "stage", "params", title=title,
                  title_justify="left", box=None)
    for c in info["channels"]:
        table.add_row(c["topic"], c["schema"], str(c["count"]),
                      "-" if c["start"] is None else f"{c['start']:.3f}",
                      "-" if c["end"] is None else f"{c['end']:.3f}",
                      "-" if c["sample_rate_hz"] is None else f"{c['sample_rate_hz']:g}",
                      c["stage"], (c["params_digest"] or "-")[:12])
    out.print(table)
    if meta.get("notes"):
        out.print(f"notes: {meta['notes']}")
    if info.get("live"):
        out.print(f"live recording: {info['live']}")
    return 0


def cmd_export(args) -> int:
    from .recording import Recording

    target = Path(args.out)
    suffix = target.suffix.lower()
    if suffix not in (".parquet", ".csv"):
        raise PipelineError(f"option --out {target}: unknown format {suffix or '(none)'}; use .parquet or .csv")
    rec = Recording.open(args.recording)
    frame = rec.dataframe(args.channel)
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".partial", dir=target.parent)
    os.close(fd)
    try:
        if suffix == ".parquet":
            import pyarrow as pa
            import pyarrow.parquet as pq

            table = pa.Table.from_pandas(frame, preserve_index=False)
            info = rec.info(args.channel)
            table = table.replace_schema_metadata({
                b"topic": info.topic.encode(), b"schema": info.schema.encode(),
                b"units": info.metadata.get("units", "[]").encode(), b"recording": str(rec.path).encode()})
            pq.write_table(table, tmp, compression="zstd")
        else:
            frame.to_csv(tmp, index=False, float_format="%.17g")
        os.replace(tmp, target)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    err.print(f"wrote {len(frame)} rows x {frame.shape[1]} columns of {args.channel} to {target}")
    return 0


# --- validate / bench --------------------------------------------------------------------


def cmd_validate_ik(args) -> int:
    from . import validate
    from .sources import seth2019

    trials = [seth2019.trial(t).name for t in args.trial] if args.trial else list(seth2019.TRIALS)
    folder = Path(args.recordings) if args.recordings else DEFAULT_RECORDINGS
    data.root()
    with _progress() as progress:
        task = progress.add_task("validate ik", total=len(trials))
        report = validate.ik(trials, folder, progress=lambda trial: progress.advance(task))
    if args.json:
        print(json.dumps(report, indent=2))
    else:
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
    return 0 if report["pass"] else 1


def cmd_validate_matlab(args) -> int:
    from . import validate
    from .sources import seth2019

    trials = [seth2019.trial(t).name for t in args.trial] if args.trial else [
        t for t in seth2019.TRIALS if t[-1] in "12"]  # the MATLAB solutions exist for repetitions 1 and 2
    folder = Path(args.recordings) if args.recordings else DEFAULT_RECORDINGS
    data.root()
    settings = {"on": [True], "off": [False], "both": [True, False]}[args.gh]
    reports = {}
    with _progress() as progress:
        task = progress.add_task("validate matlab", total=len(trials) * len(settings))
        for gh in settings:
            reports["with_gh" if gh else "without_gh"] = validate.matlab(
                trials, folder, gh, progress=lambda trial: progress.advance(task))
    passed = all(r["pass"] for r in reports.values())
    if args.json:
        print(json.dumps({"settings": reports, "pass": passed}, indent=2))
        return 0 if passed else 1
    for setting, report in reports.items():
        table = Table("trial", "frames", "MAE", "worst muscle", "its MAE", "max |error|", "unsolved", "pass",
                      title=f"activations vs MATLAB RMR, {setting.replace('_', ' ')} (reference kinematics)",
                      title_justify="left", box=None)
        for trial, row in report["trials"].items():
            table.add_row(trial, str(row["frames"]), f"{row['mae']:.2e}", row["worst_muscle"], f"{row['worst_muscle_mae']:.2e}",
                          f"{row['max_abs_error']:.3f}", str(row["unsolved_frames"]), "yes" if row["pass"] else "NO")
        out.print(table)
    out.print(f"bounds: MAE <= {validate.MATLAB_BOUNDS['mae']:g}, worst muscle MAE <= {validate.MATLAB_BOUNDS['worst_muscle_mae']:g}")
    return 0 if passed else 1


def cmd_validate_emg(args) -> int:
    from . import validate

    folder = Path(args.recordings) if args.recordings else DEFAULT_RECORDINGS
    figures = Path(args.figures) if args.figures else folder / "validation"
    data.root()
    with _progress() as progress:
        task = progress.add_task("validate emg", total=18)
        report = validate.emg(folder, figures, args.kinematics, args.as_published,
                              progress=lambda trial: progress.advance(task))
    report["figures"] = str(figures)
    if args.json:
        print(json.dumps(report, indent=2))
        return 0 if report["pass"] else 1
    reading = ", shrug01.exp read as published" if args.as_published else ""
    table = Table("task", "src", *report["muscles"], title=f"Table I: MAE of activation vs EMG ({args.kinematics} kinematics, GH on{reading})",
                  title_justify="left", box=None)
    for task_name, row in report["tasks"].items():
        for key, label in (("ours", "ours"), ("matlab", "M"), ("python", "P")):
            cells = []
            for m in report["muscles"]:
                value = row[key][m]
                text = f"{value:.2f}"
                if key == "ours" and abs(value - row["matlab"][m]) > validate.EMG_CELL_TOLERANCE:
                    text += "*"
                cells.append(text)
            table.add_row(task_name if key == "ours" else "", label, *cells)
    out.print(table)
    out.print(f"{report['within_tolerance']} of {report['cells']} cells within {validate.EMG_CELL_TOLERANCE} of the published "
              f"MATLAB value" + ("" if report["pass"] else "; outside (*): " + ", ".join(
                  f"{o['task']} {o['muscle']} {o['ours']:.3f} vs {o['matlab']}" for o in report["outside_tolerance"])))
    out.print(f"figures: {figures}")
    return 0 if report["pass"] else 1


IK_BOUNDS_TEXT = ("0.6 deg RMS for every rotational coordinate, 1.5 deg for axial_rot; arm hanging (shrug): "
                  "plane_elv + axial_rot (pe+ar) within 1.5 deg instead of each (see pipeline/validate.py)")


def _bench_recording(args) -> Path:
    """Checks the common bench options and returns the trial's recording (ingested if missing)."""
    from . import validate
    from .sources import seth2019

    if args.repeat < 1 or args.frames < 0:
        raise PipelineError("options --repeat and --frames: --repeat must be >= 1 and --frames >= 0")
    trial = seth2019.trial(args.trial).name
    folder = Path(args.recordings) if args.recordings else DEFAULT_RECORDINGS
    return validate.ensure_recording(trial, folder)


def cmd_bench_kinematics(args) -> int:
    from . import bench

    path = _bench_recording(args)
    result = bench.kinematics(path, args.frames, args.repeat, progress=lambda text: err.print(text))
    if args.json:
        print(json.dumps(result, indent=2))
        return 0
    o, b = result["ours"], result["baseline"]
    out.print(f"kinematics on {result['trial']}, {result['frames']} frames, median of {result['repeat']} runs")
    out.print(f"  ours (stage solver loop):       {o['fps']:7.1f} frames/s   p50 {o['p50_ms']:.2f} ms  p99 {o['p99_ms']:.2f} ms  max {o['max_ms']:.2f} ms")
    out.print(f"  baseline (InverseKinematicsTool): {b['fps']:7.1f} frames/s")
    out.print(f"  ratio ours/baseline: {result['ratio']:.2f}")
    return 0


def cmd_bench_rmr(args) -> int:
    from . import bench, runner
    from stages import kinematics

    path = _bench_recording(args)
    # The reference kinematics, as the MATLAB comparison uses: same frames for everyone.
    runner.run(path, [kinematics.STAGE.with_overrides({"source": "reference"})])
    result = bench.rmr(path, args.frames, args.repeat, gh=args.gh == "on", progress=lambda text: err.print(text))
    if args.json:
        print(json.dumps(result, indent=2))
        return 0
    out.print(f"rmr on {result['trial']}, {result['frames']} frames, GH constraint {args.gh}, median of {result['repeat']} runs")
    for name, label in (("ours", "ours (1 dynamics solve + Clarabel)"), ("seed", "seed (51 dynamics solves + SLSQP)")):
        r = result[name]
        out.print(f"  {label:36s} {r['fps']:8.1f} frames/s  p50 {r['p50_ms']:7.2f} ms  p99 {r['p99_ms']:7.2f} ms  "
                  f"max {r['max_ms']:7.2f} ms  solved {r['solved']}/{result['frames']}")
    out.print(f"  ratio ours/seed: {result['ratio']:.1f}")
    return 0


# --- live ----------------------------------------------------------------------------------


def _live_settings(settings: Sequence[str]):
    """``--set`` for live mode: ``live.NAME=VALUE`` (LiveParams) and the stages' own parameters,
    on top of live mode's stage defaults (:class:`~pipeline.live.engine.StageParams`: the
    low-delay estimator, strain from the tables)."""
    import dataclasses

    from . import runner
    from .live.engine import LiveParams, StageParams
    from .stage import override_params
    from stages import registry

    defaults = StageParams()
    live_stages = [dataclasses.replace(s, params=getattr(defaults, s.name)) for s in registry() if hasattr(defaults, s.name)]
    live_settings, stage_settings = {}, []
    for item in settings:
        key, sep, value = item.partition("=")
        if key.startswith("live."):
            if not sep:
                raise PipelineError(f"option --set {item}: expected live.NAME=VALUE")
            live_settings[key[len("live."):]] = value
        else:
            stage_settings.append(item)
    live = override_params(LiveParams(), live_settings, "live", "live mode")
    stages = {s.name: s.params for s in runner.apply_overrides(live_stages, stage_settings)}
    return live, StageParams(**stages)


def _session_config(path: str | None):
    from .robot.session import Session

    return Session.from_toml(path) if path else None


def cmd_live(args) -> int:
    from .live.runner import run_live

    live, stage_params = _live_settings(args.set or [])
    record = Path(args.record) if args.record else None
    if record is not None and record.exists():
        raise PipelineError(f"option --record {record}: the file exists (a recording is never overwritten)")

    with _progress() as progress:
        task = progress.add_task("live", total=None)

        def on_status(s):
            undecoded = f"  not decoded {s['decode_errors']}" if s.get("decode_errors") else ""
            progress.update(task, description=f"live {s['rate_hz']:g} Hz t={s['t']:.1f} s  frames {s['frames']}  "
                                              f"skipped {s['skipped']}  latency {s['latency_ms']:.1f} ms  "
                                              f"queue {s['queue']}{undecoded}")

        def on_event(text):
            progress.console.print(text, markup=False)

        summary = run_live(args.source, session=_session_config(args.config), record=record, viewer=args.viewer,
                           rate=args.rate, duration=args.duration, live=live, stage_params=stage_params,
                           on_status=on_status, on_event=on_event)
    report = summary.as_dict()
    if args.json:
        print(json.dumps(report, indent=2))
        return 0
    rate_hz = f" at {report['rate_hz']:g} Hz" if report["rate_hz"] else ""
    out.print(f"live from {args.source}{rate_hz}: {report['frames']} frames in {report['seconds']:.1f} s, "
              f"{report['skipped']} skipped, {report['dropped']} dropped, {report['out_of_order']} out of order, "
              f"{report['stalls']} stalls")
    for topic, reasons in report["decode_errors"].items():
        out.print(f"  {topic}: {sum(reasons.values())} samples not decoded "
                  f"({', '.join(f'{r} {n}' for r, n in reasons.items())}; the warnings above say why)")
    if report["p50_ms"] is not None:
        out.print(f"  latency arrival to result: p50 {report['p50_ms']:.2f} ms  p99 {report['p99_ms']:.2f} ms  "
                  f"max {report['max_ms']:.2f} ms; memory {report['rss_mb_start']:.0f} -> {report['rss_mb_end']:.0f} MB")
    if record is not None:
        out.print(f"  recorded {record} (`pipeline run {record}` adds the offline reference; "
                  f"`pipeline validate live {record}` compares)")
    return 0


def cmd_bench_live(args) -> int:
    from . import bench
    from .live.runner import SLOW_FRAME_MS, run_live

    live, stage_params = _live_settings(args.set or [])
    runs = [("ours", live)]
    if args.baseline:
        import dataclasses

        # The baseline: the stages' per-frame code as it is, frame after frame in one process
        # (no matrices ahead, no helper, no pinning, ordinary scheduling).
        runs.append(("baseline", dataclasses.replace(live, workers=0, pin_cpus=False, realtime_priority=0,
                                                    cpu_latency_us=-1)))
    results = {}
    for name, params in runs:
        err.print(f"bench live {name}: {args.source} at rate {args.rate:g} for {args.duration:g} s "
                  f"({'matrices ahead in a helper process' if params.workers else 'one process, frame by frame'})")
        # A probe on each core, beside the run, above our priorities: when a stall came, was
        # a core held by the machine (the VM's host, interrupts) rather than by us?
        priority = max(live.realtime_priority, 10) + 1
        with contextlib.ExitStack() as stack:
            probes = [stack.enter_context(bench.WakeupProbe(cpu, priority)) for cpu in sorted(os.sched_getaffinity(0))]
            summary = run_live(args.source, session=_session_config(args.config), rate=args.rate,
                               duration=args.duration, live=params, stage_params=stage_params)
        wakeups = [p.result for p in probes]
        stalls = bench.attribute_stalls(summary.slow_frames, wakeups, summary.started_s,
                                        typical=summary.typical_phases_ms)
        # The host's holds of both cores, lined up with the frames around them (and the worst
        # frame away from them): the loop is answerable for the latter, the machine for the former.
        holds = bench.host_holds(summary.slow_frames, wakeups, summary.started_s,
                                 summary.fast_max_ms if summary.solved else None,
                                 end_s=summary.started_s + summary.seconds, under_ms=SLOW_FRAME_MS)
        for w in wakeups:
            w.pop("held", None)
        results[name] = {**summary.as_dict(), **holds, "machine_wakeups": wakeups,
                         "typical_phases_ms": summary.typical_phases_ms, "stalls": stalls}
    report = dict(results["ours"])
    report.pop("record", None)
    report["rate"] = args.rate
    if "baseline" in results:
        base = results["baseline"]
        base.pop("record", None)
        report["baseline"] = base
        if report["p99_ms"] and base["p99_ms"]:
            report["ratio_p99_baseline_over_ours"] = base["p99_ms"] / report["p99_ms"]
    if args.json:
        print(json.dumps(report, indent=2))
        return 0
    rows = [("ours", report)] + ([("baseline (frame by frame)", report["baseline"])] if "baseline" in report else [])
    out.print(f"live on {args.source}, rate {args.rate:g}, {args.duration:g} s")
    for label, r in rows:
        p = "-" if r["p50_ms"] is None else f"p50 {r['p50_ms']:.2f} ms  p99 {r['p99_ms']:.2f} ms  max {r['max_ms']:.2f} ms"
        out.print(f"  {label:26s} frames {r['frames']}  skipped {r['skipped']}  dropped {r['dropped']}  {p}  "
                  f"memory {r['rss_mb_start']:.0f} -> {r['rss_mb_end']:.0f} MB  scheduling {r['scheduling']}")
        for m in r.get("machine_wakeups") or []:
            out.print(f"  {'':26s} meanwhile on cpu {m['cpu']}: a 1 ms sleeper woke late by max {m['max_ms']:.1f} ms, "
                      f"{m['late_over_5ms']} times by more than 5 ms, {m['late_over_15ms']} by more than 15 ms")
        holds = r.get("host_holds") or []
        if not holds:
            out.print(f"  {'':26s} no hold of every core over {bench.MACHINE_HOLD_MS:g} ms by the host")
        for h in holds:
            worst = f"no frame over {SLOW_FRAME_MS:g} ms" if h["max_ms"] is None else f"max latency {h['max_ms']:.1f} ms"
            out.print(f"  {'':26s} host held every core at {h['at_s']:.2f} s for {h['held_ms']:.0f} ms: {worst}, "
                      f"{h['skipped']} skipped, latency under {SLOW_FRAME_MS:g} ms again {h['recovered_ms']:.0f} ms after it")
        if r.get("max_ms_outside_holds") is not None:
            unkept = f" ({r['slow_frames_unkept']} slow frames not kept: a lower bound)" if r.get("slow_frames_unkept") else ""
            out.print(f"  {'':26s} max latency away from the holds (and 0.5 s after each): "
                      f"{r['max_ms_outside_holds']:.2f} ms{unkept}")
        for st in r.get("stalls") or []:
            if st["max_ms"] > 20 or st["skipped"]:
                held = ", ".join(f"cpu {c} {ms:.0f} ms" for c, ms in st["cpu_held_ms"].items())
                out.print(f"  {'':26s} stall at {st['t_s']:.2f} s: {st['length_ms']:.0f} ms, max latency {st['max_ms']:.0f} ms, "
                          f"{st['skipped']} skipped; the machine held {held} of it")
                # Where the loop's time went (queued overlaps the rest: it is the frames' wait).
                spent = sorted(((ms, n) for n, ms in st["phases_ms"].items() if n not in ("queued", "cpu")), reverse=True)
                if spent:
                    top = ", ".join(f"{n} {ms:.0f} ms" for ms, n in spent[:3])
                    slow = st.get("slowdown", {}).get("all")
                    out.print(f"  {'':26s}   its frames spent most in {top} (CPU {st['phases_ms'].get('cpu', 0):.0f} ms"
                              + ("" if slow is None else f"; solved frames {slow:.1f}x a typical one's time") + ")")
    if "ratio_p99_baseline_over_ours" in report:
        out.print(f"  p99 ratio baseline/ours: {report['ratio_p99_baseline_over_ours']:.2f}")
    return 0


def cmd_bench_wakeups(args) -> int:
    from . import bench

    if args.duration <= 0:
        raise PipelineError(f"option --duration {args.duration:g}: must be positive")
    if args.holds_over <= 0:
        raise PipelineError(f"option --holds-over {args.holds_over:g}: must be positive (ms)")
    # Side by side: the idle states as the system has them, then held as live mode holds them.
    runs = []
    for label, us in (("as configured", -1), ("cpu_latency 0, as live mode", 0)):
        err.print(f"bench wakeups ({label}): a 1 ms sleeper on each core for {args.duration:g} s")
        runs.append(bench.wakeups(args.duration, args.realtime_priority, us, holds_over_ms=args.holds_over))
    if args.json:
        print(json.dumps({"runs": runs}, indent=2))
        return 0
    for run in runs:
        held = {-1: "idle states as configured", 0: "cpu_latency 0 held" if run["cpu_latency_held"] else
                "cpu_latency 0 not permitted"}[run["cpu_latency_us"]]
        out.print(f"{held}:")
        for r in run["cpus"]:
            out.print(f"  cpu {r['cpu']}: {r['wakeups']} wake-ups, late p50 {r['p50_ms']:.2f} ms  p99 {r['p99_ms']:.2f} ms  "
                      f"max {r['max_ms']:.2f} ms; later than 5 ms {r['late_over_5ms']}, than 15 ms {r['late_over_15ms']}  "
                      f"({r['scheduling']})")
        for e in run["episodes"]:
            worst = ", ".join(f"cpu {c} {ms:.0f} ms" for c, ms in e["max_ms"].items())
            out.print(f"  held at {e['utc']}: {e['holds']} holds over {run['holds_over_ms']:g} ms in {e['length_ms']:.0f} ms, "
                      f"longest {worst}")
        if run["episode_interval_s"] is not None:
            out.print(f"  median time between those episodes: {run['episode_interval_s']:.1f} s")
    return 0


def cmd_bench_session(args) -> int:
    from . import bench_session

    report = bench_session.bench(args.duration, args.rate_hz, bag=Path(args.bag) if args.bag else None,
                                 keep=Path(args.keep) if args.keep else None, baseline_rev=args.baseline,
                                 progress=lambda text: err.print(text, markup=False))
    if args.json:
        print(json.dumps(report, indent=2))
        return 0
    table, lines = bench_session.table(report)
    err.print(table)
    for line in lines:
        err.print(line, markup=False)
    return 0


def cmd_recover(args) -> int:
    from .live import journal
    from .live.runner import code_version, params_digest

    path = Path(args.recording)
    rec = Recording.open(path, recover=True)
    if not journal.is_journal(rec):
        raise PipelineError(f"{path}: not an unfinished live recording (nothing to recover)")
    live = rec.metadata.get("live", {})
    params = json.loads(live.get("params", "{}"))
    done = journal.finish(path, live.get("code_version", code_version()), params, params_digest(params))
    counts = {c.topic: c.count for c in done.channels()}
    out.print(f"{path}: finished ({sum(counts.values())} messages in {len(counts)} channels"
              + (f"; {rec.truncated}" if rec.truncated else "") + ")")
    return 0


def cmd_validate_live(args) -> int:
    from . import runner
    from .live.compare import compare, load_truth
    from stages import registry

    path = Path(args.recording)
    rec = Recording.open(path)
    from .live import journal

    if journal.is_journal(rec):
        raise PipelineError(f"{path}: an unfinished live recording; run `pipeline recover {path}` first")
    truth = load_truth(Path(args.truth), rec) if args.truth else None  # a bad file fails before any stage runs
    settings = list(args.set or [])
    stages = runner.apply_overrides(registry(), settings)
    with _progress() as progress:
        def factory(stage_name):
            task = progress.add_task(f"{path.stem} {stage_name}", total=None)
            return lambda done, total: progress.update(task, completed=done, total=total)

        runner.run(path, stages, progress=factory)
        report = compare(Recording.open(path), truth, stages,
                         progress=lambda stage_name: factory(f"{stage_name} on the truth"))
    if args.json:
        print(json.dumps(report, indent=2))
        return 0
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
    return 0


# --- stages / data -----------------------------------------------------------------------


def cmd_stages(args) -> int:
    from . import runner
    from stages import registry

    described = runner.describe(registry())
    if args.json:
        print(json.dumps(described, indent=2))
        return 0
    if not described:
        out.print("no stages registered yet")
    for s in described:
        out.print(f"[bold]{s['name']}[/bold] ({s['code_version']}): {s['description']}")
        out.print(f"  reads  {', '.join(s['reads'])}" + (f" (optional: {', '.join(s['optional_reads'])})" if s["optional_reads"] else ""))
        if s["resources"]:
            out.print(f"  uses   {', '.join(s['resources'])} (provided by the runner)")
        out.print(f"  writes {', '.join(s['writes'])}")
        for k, v in s["params"].items():
            out.print(f"  --set {s['name']}.{k}={json.dumps(v)}")
    return 0


def _model_for(args) -> Path:
    from . import model as model_files

    return data.path(model_files.MODEL_2KG if args.model == "2kg" else model_files.MODEL_NO_LOAD)


def _tables(args, force: bool = False):
    from . import strain_tables

    path = _model_for(args)
    with _progress() as progress:
        tasks: dict[str, int] = {}

        def report(what, done, total):
            if what not in tasks:
                tasks[what] = progress.add_task(what, total=total)
            progress.update(tasks[what], completed=done)

        tables, cache, built = strain_tables.load_or_build(path, force=force, progress=report)
    return path, tables, cache, built


def cmd_maps_build(args) -> int:
    import time as _time

    from . import strain_tables

    t0 = _time.perf_counter()
    path, tables, cache, built = _tables(args, force=args.force)
    seconds = _time.perf_counter() - t0
    result = {"model": str(path), "cache": str(cache), "built": built, "seconds": round(seconds, 2),
              "megabytes": round(cache.stat().st_size / 1e6, 2), "elements": list(strain_tables.RC_ELEMENTS),
              "poses": list(tables.lmt.shape[:3]), "activations": len(tables.activations),
              "nodes_repaired": {n: int(tables.replaced[..., e].sum()) for e, n in enumerate(strain_tables.RC_ELEMENTS)}}
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        out.print(f"strain tables {'built' if built else 'loaded'} in {seconds:.1f} s: {cache} ({result['megabytes']} MB; "
                  f"{' x '.join(map(str, result['poses']))} poses, {result['activations']} activations, 8 elements)")
    return 0


def cmd_maps_wraps(args) -> int:
    from . import wraps

    path, tables, _, _ = _tables(args)
    with _progress() as progress:
        task = progress.add_task("OpenSim paths along 0.25 deg scans", total=None)
        report = wraps.census(path, tables, lambda done, total: progress.update(task, completed=done, total=total))
    if args.json:
        print(json.dumps(report, indent=2))
        return 0
    table = Table(title=f"wrapping census: {report['lines']} lines at {report['step_deg']} deg, {report['poses']} poses; "
                        f"steps > {report['jump_mm']:g} mm are jumps smooth geometry does not explain")
    for col in ("element", "jumps (OpenSim)", "largest mm", "steps > 0.3 mm", "nodes repaired",
                "jumps (repaired)", "largest step mm", "within 0.5 mm*"):
        table.add_column(col, justify="left" if col == "element" else "right")
    for name, b in report["before"].items():
        a = report["after"]["elements"][name]
        table.add_row(name, str(b["steps"]), f"{b['max_mm']:.1f}", f"{b['steps_over_0_3mm']} -> {a['steps_over_0_3mm']}",
                      str(b["nodes_replaced"]), str(a["unexplained"]), f"{a['max_step_mm']:.2f}",
                      f"{100 * a['within_0_5mm_kept']:.2f} % ({100 * a['within_0_5mm']:.1f} %)")
    out.print(table)
    out.print("* of the samples where OpenSim's path is continuous (no step > 0.3 mm within 1 deg) and the grid nodes "
              "around them are kept; in brackets, of all continuous samples (the rest lie on branches the repair replaces)")
    out.print(f"unexplained steps after repair: {report['after']['unexplained']}")
    return 0


def cmd_maps_render(args) -> int:
    import numpy as np

    from . import strain_tables
    from .views import strain_map

    names = strain_tables.RC_ELEMENTS + ("max",)
    if args.element not in names:
        raise PipelineError(f"option --element: unknown element {args.element!r} (one of {', '.join(names)})")
    if not 0.0 <= args.activation <= 1.0:
        raise PipelineError(f"option --activation: {args.activation} is outside 0..1")
    _, tables, _, _ = _tables(args)
    if not tables.ar[0] - 2 <= args.ar <= tables.ar[-1] + 2:
        raise PipelineError(f"option --ar: {args.ar} deg is outside the grid's axial rotation "
                            f"{tables.ar[0]:g}..{tables.ar[-1]:g} deg")
    layer = tables.layer(args.ar, np.full(len(strain_tables.RC_ELEMENTS), args.activation), args.path_model)
    e = names.index(args.element)
    k = tables.layer_index(args.ar)
    target = Path(args.out or f"strain-map_{args.element}_ar{tables.ar[k]:g}_a{args.activation:g}.png")
    mark = tuple(float(v) for v in args.mark.split(",")) if args.mark else None
    what = "max over the 8 rotator-cuff elements" if args.element == "max" else args.element
    strain_map.render(layer[e], tables.pe, tables.se, target, mark=mark, threshold=args.threshold,
                      title=f"{what}\naxial rotation {tables.ar[k]:g} deg, activation {args.activation:g}, "
                            f"{args.path_model} paths")
    err.print(f"wrote {target} (strain {layer[e].min():.2f}..{layer[e].max():.2f} %)")
    return 0


def cmd_data_where(args) -> int:
    print(data.root())
    return 0


def cmd_data_fetch(args) -> int:
    files = data.remote_files()
    with _progress() as progress:
        task = progress.add_task("fetch dataset", total=len(files))
        dest = data.fetch(Path(args.dest) if args.dest else None, args.base_url,
                          progress=lambda item: progress.advance(task))
    err.print(f"dataset complete in {dest} ({len(files)} files, sha256 verified)")
    return 0


# --- parser ------------------------------------------------------------------------------


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="pipeline", description="Shoulder strain pipeline: recordings in, activations and strains out.")
    p.add_argument("--version", action="version", version=f"pipeline {__version__}")
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)

    r = sub.add_parser("run", help="bring stages up to date on recordings")
    r.add_argument("recordings", nargs="*", metavar="RECORDING",
                   help=f"recording files or folders (default: {DEFAULT_RECORDINGS}/{DEFAULT_TRIAL}.mcap, ingested when missing)")
    r.add_argument("--stage", default="all", help="stage to bring up to date (with whatever it needs upstream), or 'all'")
    r.add_argument("--force", action="store_true", help="recompute even fresh stages")
    r.add_argument("--set", action="append", metavar="STAGE.PARAM=VALUE", help="override a stage parameter")
    r.add_argument("--kinematics", choices=("ik", "reference"),
                   help="solve IK on the markers (default) or take the published IK (= --set kinematics.source=...)")
    r.add_argument("--frames", type=int, metavar="N", help="first N frames only, for quick checks (= --set kinematics.frames=N)")
    r.add_argument("--no-view", action="store_true", help="do not write the Rerun view (.rrd) beside each recording")
    r.add_argument("--window-s", type=float, metavar="S",
                   help="run the windowed stages (rmr, strain, maps) in windows of S s of recording time instead of "
                        "their own (60, 60, 30 s): memory is bounded by a window, the results do not depend on it")
    r.set_defaults(func=cmd_run)

    v = sub.add_parser("validate", help="compare results with the published ones")
    v_sub = v.add_subparsers(dest="what", required=True, parser_class=_Parser)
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

    vl = v_sub.add_parser("live", help="a finished live recording against the offline pipeline on its raw data")
    vl.add_argument("recording", metavar="RECORDING")
    vl.add_argument("--set", action="append", metavar="STAGE.PARAM=VALUE", help="offline stage parameters")
    vl.add_argument("--truth", metavar="DIR_OR_FILE",
                    help="the simulator's BAG.truth.parquet (or the folder holding RECORDING's): errors against it")
    vl.add_argument("--json", action="store_true")
    vl.set_defaults(func=cmd_validate_live)

    b = sub.add_parser("bench", help="benchmarks: ours against the baseline in the same run")
    b_sub = b.add_subparsers(dest="what", required=True, parser_class=_Parser)

    def bench_parser(name: str, text: str, frames: int, frames_help: str, func):
        parser = b_sub.add_parser(name, help=text)
        parser.add_argument("--trial", default="ABD01", metavar="TRIAL")
        parser.add_argument("--frames", type=int, default=frames, metavar="N", help=frames_help)
        parser.add_argument("--repeat", type=int, default=3, metavar="R", help="runs of each (the median run is reported)")
        parser.add_argument("--recordings", metavar="DIR", help=f"where the trial recording is or goes (default {DEFAULT_RECORDINGS})")
        parser.add_argument("--json", action="store_true")
        parser.set_defaults(func=func)
        return parser

    bench_parser("kinematics", "IK frames per second: the stage's solver loop vs OpenSim's IK tool", 0,
                 "first N frames (default all)", cmd_bench_kinematics)
    br = bench_parser("rmr", "RMR frames per second: ours (1 dynamics solve + Clarabel) vs the seed (51 + SLSQP)", 200,
                      "frames from the start (default 200)", cmd_bench_rmr)
    br.add_argument("--gh", choices=("on", "off"), default="on", help="GH stability constraint")

    bl = b_sub.add_parser("live", help="live mode's latency on a replayed session: ours vs one process, same run")
    bl.add_argument("--source", required=True, metavar="SOURCE", help="replay:FILE")
    bl.add_argument("--duration", type=float, default=60.0, metavar="S")
    bl.add_argument("--rate", type=float, default=1.0)
    bl.add_argument("--config", metavar="SESSION.TOML")
    bl.add_argument("--set", action="append", metavar="NAME.PARAM=VALUE")
    bl.add_argument("--baseline", action=argparse.BooleanOptionalAction, default=True,
                    help="also run the one-process frame loop (default on)")
    bl.add_argument("--json", action="store_true")
    bl.set_defaults(func=cmd_bench_live)

    bw = b_sub.add_parser("wakeups", help="how late this machine wakes a 1 ms sleeper on each core, idle states as "
                                           "configured and as live mode holds them")
    bw.add_argument("--duration", type=float, default=60.0, metavar="S")
    bw.add_argument("--realtime-priority", type=int, default=10, metavar="P",
                    help="SCHED_FIFO priority, as live mode's loop (0: ordinary scheduling)")
    bw.add_argument("--holds-over", type=float, default=10.0, metavar="MS",
                    help="list each episode of wake-ups later than this, with its time (UTC)")
    bw.add_argument("--json", action="store_true")
    bw.set_defaults(func=cmd_bench_wakeups)

    bs = b_sub.add_parser("session", help="a simulated (or given) session through every command, each in its own "
                                          "process: wall and CPU time, peak memory, file sizes")
    bs.add_argument("--duration", type=float, default=60.0, metavar="S", help="simulated session length, s (default 60)")
    bs.add_argument("--rate-hz", type=float, default=100.0, metavar="R", help="controller rate, Hz (default 100)")
    bs.add_argument("--bag", metavar="BAG", help="take this bag (BAG.mcap or a rosbag2 folder) instead of simulating")
    bs.add_argument("--keep", metavar="DIR", help="keep the files and each command's logs in this new or empty folder")
    bs.add_argument("--baseline", metavar="REV", help="also run the same commands with this git revision's code")
    bs.add_argument("--json", action="store_true")
    bs.set_defaults(func=cmd_bench_session)

    ing = sub.add_parser("ingest", help="make recordings from a dataset")
    ing_sub = ing.add_subparsers(dest="source", required=True, parser_class=_Parser)
    s = ing_sub.add_parser("seth2019", help="the Seth 2019 shoulder dataset (18 trials)")
    s.add_argument("--trial", action="append", metavar="TRIAL", help="trial name, e.g. ABD01 (repeatable)")
    s.add_argument("--all", action="store_true", help="all 18 trials")
    s.add_argument("--out", metavar="DIR", help=f"output folder (default {DEFAULT_RECORDINGS})")
    s.add_argument("--overwrite", action="store_true", help="replace recordings made from other files")
    s.set_defaults(func=cmd_ingest_seth2019)

    r2 = ing_sub.add_parser("ros2", help="a robot session recorded as a ROS 2 bag: an MCAP file or a rosbag2 folder")
    r2.add_argument("bags", nargs="+", metavar="BAG", help="BAG.mcap, or a folder with metadata.yaml and its split .mcap files")
    r2.add_argument("--config", metavar="SESSION.toml", help="calibration and topic names (default: the built-in session)")
    r2.add_argument("--out", metavar="DIR", help=f"output folder (default {ROBOT_RECORDINGS})")
    r2.add_argument("--overwrite", action="store_true")
    r2.set_defaults(func=cmd_ingest_ros2)

    rp = sub.add_parser("report", help="summaries across recordings")
    rp_sub = rp.add_subparsers(dest="what", required=True, parser_class=_Parser)
    rs = rp_sub.add_parser("sessions", help="exercise x stiffness: peak rotator-cuff strain and peak interaction force")
    rs.add_argument("folder", nargs="?", metavar="FOLDER", help=f"processed robot recordings (default {ROBOT_RECORDINGS})")
    rs.add_argument("--json", action="store_true")
    rs.set_defaults(func=cmd_report_sessions)

    cal = sub.add_parser("calibrate", help="calibrations for robot sessions")
    cal_sub = cal.add_subparsers(dest="what", required=True, parser_class=_Parser)
    cs = cal_sub.add_parser("shoulder", help="the GH centre in the robot base from a calibration movement (a sphere fit of "
                                             "the elbow positions)")
    cs.add_argument("bag", metavar="BAG", help="BAG.mcap or a rosbag2 folder")
    cs.add_argument("--config", metavar="SESSION.toml", help="the brace, robot model and topics (default: the built-in session)")
    cs.add_argument("--out", metavar="SESSION.toml", help="write the session config (--config's, or a new one) with "
                                                          "shoulder_in_base replaced")
    cs.add_argument("--json", action="store_true")
    cs.set_defaults(func=cmd_calibrate_shoulder)

    sim = sub.add_parser("simulate", help="synthetic robot sessions")
    sim_sub = sim.add_subparsers(dest="what", required=True, parser_class=_Parser)
    def simulation_options(p):
        p.add_argument("--rate-hz", type=float, default=100.0, metavar="R", help="the controller rate (default 100 Hz)")
        p.add_argument("--robot", choices=("iiwa7", "iiwa14", "med7", "med14"), help="the LBR model (default the config's)")
        p.add_argument("--fri", type=int, choices=(1, 2), default=1, help="lbr_fri_idl branch of the LBRState (default 1)")
        p.add_argument("--split-s", type=float, default=0.0, metavar="S",
                       help="a rosbag2 folder's files split every S s (default 0: one file)")
        p.add_argument("--seed", type=int, default=0)
        p.add_argument("--config", metavar="SESSION.toml")

    ss = sim_sub.add_parser("session", help="a KUKA LBR session bag as the lbr_fri_ros2_stack records it (a .mcap file "
                                            "or a rosbag2 folder) and its ground truth (BAG.truth.parquet)")
    ss.add_argument("--exercise", choices=("abduction", "adduction", "flexion", "extension"))
    ss.add_argument("--stiffness", type=float, metavar="K", help="positional stiffness, N/m")
    ss.add_argument("--duration", type=float, default=10.0, metavar="S")
    ss.add_argument("--no-noise", action="store_true",
                    help="exact sensors and no torque filter (the driver's estimator keeps its dead-band and lag)")
    ss.add_argument("--out", metavar="BAG", help="BAG.mcap, or a folder: a rosbag2 folder")
    ss.add_argument("--all", action="store_true", help="the twelve sessions: 4 exercises x K = 10, 30, 50 N/m")
    ss.add_argument("--out-dir", metavar="DIR", help=f"folder for --all (default {ROBOT_RECORDINGS}/bags)")
    simulation_options(ss)
    ss.set_defaults(func=cmd_simulate_session)
    sc = sim_sub.add_parser("calibration", help="a shoulder calibration movement (the arm swung about the shoulder "
                                                "with the brace on) about a known centre, and its truth")
    sc.add_argument("--center", required=True, metavar="X,Y,Z", help="the GH centre in the robot base frame, m")
    sc.add_argument("--out", required=True, metavar="BAG", help="BAG.mcap, or a folder: a rosbag2 folder")
    sc.add_argument("--duration", type=float, default=20.0, metavar="S")
    sc.add_argument("--range-deg", type=float, default=40.0, metavar="DEG",
                    help="elevation and plane of elevation swing, peak to peak (default 40)")
    simulation_options(sc)
    sc.set_defaults(func=cmd_simulate_calibration)

    lv = sub.add_parser("live", help="strain estimation live: frames from a robot (or a replay) to results within a frame")
    lv.add_argument("--source", required=True, metavar="SOURCE", help="replay:FILE (a recording or a ROS 2 bag) or zenoh:[SETTINGS]")
    lv.add_argument("--config", metavar="SESSION.TOML", help="the session's calibration (default: the recording's, or the defaults)")
    lv.add_argument("--record", metavar="OUT.mcap", help="record inputs and results as they happen")
    lv.add_argument("--viewer", choices=("spawn", "web", "none"), default="none", help="live Rerun viewer")
    lv.add_argument("--rate", type=float, default=1.0, help="replay speed (1.0 = real time)")
    lv.add_argument("--duration", type=float, metavar="S", help="stop after S seconds (of the session's time)")
    lv.add_argument("--set", action="append", metavar="NAME.PARAM=VALUE", help="live.PARAM or a stage's parameter")
    lv.add_argument("--json", action="store_true")
    lv.set_defaults(func=cmd_live)
    rc = sub.add_parser("recover", help="finish a live recording whose writer was killed")
    rc.add_argument("recording", metavar="RECORDING")
    rc.set_defaults(func=cmd_recover)
    i = sub.add_parser("info", help="channels, schemas, counts, time spans and provenance of a recording")
    i.add_argument("recording", metavar="RECORDING")
    i.add_argument("--json", action="store_true", help="machine-readable output")
    i.set_defaults(func=cmd_info)

    e = sub.add_parser("export", help="write one channel as a table (time in s, one column per value)")
    e.add_argument("recording", metavar="RECORDING")
    e.add_argument("--channel", required=True, metavar="TOPIC")
    e.add_argument("--out", required=True, metavar="FILE.parquet|FILE.csv")
    e.set_defaults(func=cmd_export)

    v = sub.add_parser("view", help="write a recording's Rerun view (.rrd) and open it")
    v.add_argument("recording", metavar="RECORDING")
    v.add_argument("--save", metavar="FILE.rrd", help="where to write it (default: beside the recording)")
    v.add_argument("--element", metavar="NAME", help="the element whose map is shown beside the max "
                                                     "(default: the one with the highest strain)")
    v.add_argument("--web", action="store_true", help="serve the web viewer on 127.0.0.1 instead of the native one")
    v.add_argument("--web-port", type=int, default=9090)
    v.add_argument("--grpc-port", type=int, default=9876)
    v.add_argument("--no-spawn", action="store_true", help="write the file and exit")
    v.set_defaults(func=cmd_view)

    mp_ = sub.add_parser("maps", help="rotator-cuff strain tables and maps")
    mp_sub = mp_.add_subparsers(dest="maps_command", required=True, parser_class=_Parser)
    mb = mp_sub.add_parser("build", help="build (or load) the cached strain tables of a model")
    mb.add_argument("--model", choices=("no-load", "2kg"), default="no-load", help="which model file (default no-load)")
    mb.add_argument("--force", action="store_true", help="rebuild even when cached")
    mb.add_argument("--json", action="store_true")
    mb.set_defaults(func=cmd_maps_build)
    mw = mp_sub.add_parser("wraps", help="census of wrapping jumps in OpenSim's paths, before and after the repair")
    mw.add_argument("--model", choices=("no-load", "2kg"), default="no-load")
    mw.add_argument("--json", action="store_true")
    mw.set_defaults(func=cmd_maps_wraps)
    mr = mp_sub.add_parser("render", help="draw one strain map as a PNG")
    mr.add_argument("--ar", type=float, required=True, metavar="DEG", help="axial rotation (nearest grid layer)")
    mr.add_argument("--activation", type=float, required=True, metavar="A", help="activation of every element, 0..1")
    mr.add_argument("--element", default="max", metavar="NAME|max")
    mr.add_argument("--out", metavar="FILE.png")
    mr.add_argument("--mark", metavar="PE,SE", help="mark a pose (deg)")
    mr.add_argument("--threshold", type=float, metavar="PCT", help="draw the contour of this strain")
    mr.add_argument("--path-model", choices=("repaired", "opensim"), default="repaired")
    mr.add_argument("--model", choices=("no-load", "2kg"), default="no-load")
    mr.set_defaults(func=cmd_maps_render)

    st = sub.add_parser("stages", help="the registered stages, their channels and parameters")
    st.add_argument("--json", action="store_true")
    st.set_defaults(func=cmd_stages)

    d = sub.add_parser("data", help="the model and dataset")
    d_sub = d.add_subparsers(dest="data_command", required=True, parser_class=_Parser)
    w = d_sub.add_parser("where", help="print the dataset folder the locator finds")
    w.set_defaults(func=cmd_data_where)
    f = d_sub.add_parser("fetch", help="download the dataset from its public source (sha256 checked)")
    f.add_argument("--dest", metavar="DIR", help=f"target folder (default ${data.ENV_VAR} or {data.fetch_cache()})")
    f.add_argument("--base-url", metavar="URL", help="mirror of the source repository (https:// or file://)")
    f.set_defaults(func=cmd_data_fetch)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except PipelineError as exc:
        err.print(f"error: {exc}", markup=False)
        return exc.exit_code
    except KeyboardInterrupt:
        err.print("interrupted: recordings are left as they were before the interrupted write")
        return 130
    except Exception as exc:  # a bug, not bad input: still one line unless asked for more
        if os.environ.get("PIPELINE_DEBUG"):
            raise
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
        err.print(f"internal error: {type(exc).__name__}: {first} (set PIPELINE_DEBUG=1 for the traceback)", markup=False)
        return 1


if __name__ == "__main__":
    sys.exit(main())
