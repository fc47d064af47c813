"""``pipeline run``: bring stages up to date on recordings (then refresh each one's Rerun view),
and ``pipeline stages``: what is registered.

The command turns its shorthands (``--kinematics``, ``--frames``) into ordinary stage parameters,
plans the stages, and hands each recording to :func:`pipeline.runner.run.run`; what ran and why is
one table on stderr, followed by the stages' warnings.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, Sequence, cast

from rich.table import Table

from pipeline.errors import OptionError, PipelineError
from pipeline.cli.common import (DEFAULT_RECORDINGS, DEFAULT_TRIAL, Subparsers, ensure_default_recording, err, out, print_json)
from pipeline.cli.common import progress as progress_display
from pipeline.cli.common import add_threshold, between, positive_int, recordings, threshold_settings

# --window-s: a tenth of a second is 10 frames at 100 Hz (shorter windows multiply the runner's
# work per frame, and 1e-300 s rounds to no window at all); a day is more than any session.
MIN_WINDOW_S, MAX_WINDOW_S = 0.1, 86400.0

if TYPE_CHECKING:
    from pipeline.runner.run import StageResult


def stage_settings(args: argparse.Namespace) -> list[str]:
    """``--set`` with the shorthands the validation and quick checks use appended: they are
    ordinary kinematics parameters."""
    settings = list(args.set or [])
    keys = {item.partition("=")[0].strip() for item in settings}
    # A shorthand and a --set of the same parameter: which one was meant is not known (and the
    # one that lost would never be checked).
    for option, given, key in (("--kinematics", args.kinematics, "kinematics.source"),
                               ("--frames", args.frames, "kinematics.frames")):
        if given is not None and key in keys:
            raise PipelineError(f"options {option} and --set {key}: give one of them (they set the same parameter)")
    if args.kinematics:
        settings.append(f"kinematics.source={args.kinematics}")
    if args.window_s is not None and not (args.window_s > 0 and math.isfinite(args.window_s)):
        raise OptionError("--window-s", "must be a positive number of seconds", args.window_s)
    if args.frames is not None:
        if args.frames < 1:
            raise OptionError("--frames", "must be a positive number of frames", args.frames)
        settings.append(f"kinematics.frames={args.frames}")
    return threshold_settings(getattr(args, "threshold", None), settings)


def cmd_run(args: argparse.Namespace) -> int:
    from stages import registry

    from pipeline.runner import run as runner
    from pipeline.cli.view import refresh_view

    stages = runner.apply_overrides(registry(), stage_settings(args))
    planned = runner.plan(stages, args.stage)
    paths = recordings(args.recordings) if args.recordings else [ensure_default_recording()]
    if args.model:
        assign_model(paths, args.model)
    if not planned:
        err.print(f"no stages registered yet: {len(paths)} recording(s) left as they are")
        return 0
    if args.scheduler is not None:
        print_results(run_on_cluster(paths, planned, args))
        return 0
    results: list[StageResult] = []
    with progress_display() as progress:
        overall = progress.add_task("recordings", total=len(paths))
        for path in paths:
            tasks: dict[str, Any] = {}

            def factory(stage_name: str, _path: Path = path) -> Callable[[int, int], None]:
                # A stage begins when the one before has ended: that one's bar is shown done, not
                # left where its last report put it (the forces stage reports by window).
                for before in tasks.values():
                    total = next(t.total for t in progress.tasks if t.id == before) or 1
                    progress.update(before, completed=total, total=total)
                task = progress.add_task(f"{_path.stem} {stage_name}", total=None)
                tasks[stage_name] = task
                return lambda done, total: progress.update(task, completed=done, total=total)

            ran = runner.run(path, planned, force=args.force, progress=factory, window_s=args.window_s)
            results += ran
            for task in tasks.values():
                progress.remove_task(task)
            if not args.no_view:
                results += refresh_view(path, ran, progress)
            progress.advance(overall)
    print_results(results)
    return 0


def run_on_cluster(paths: Sequence[Path], planned: Sequence, args: argparse.Namespace) -> list[StageResult]:
    """``--scheduler``: one Dask task per recording (:mod:`pipeline.reports.study.execute`); a recording
    whose task failed twice is an error naming it, after the others are done."""
    from pipeline.reports.study import execute, tasks
    from pipeline.cli.study import study_progress

    execute.check_scheduler(args.scheduler)
    results: list[StageResult] = []
    failed: list[tuple[Path, execute.Outcome]] = []
    with execute.connect(args.scheduler, args.workers) as client, study_progress("recordings") as progress:
        queue = execute.Tasks(client, progress)
        for i, path in enumerate(paths):
            queue.submit(tasks.run_recording, tasks.RunTask(str(path.resolve()), tuple(planned), args.force, args.window_s,
                                                            not args.no_view), key=f"run-{i}-{path.stem}", tag=path)
        for path, outcome in queue:
            if outcome.failed:
                failed.append((path, outcome))
            else:
                results += outcome.value
    if failed:
        print_results(results)
        path, outcome = failed[0]
        more = f" (and {len(failed) - 1} more recordings failed)" if len(failed) > 1 else ""
        raise _task_error(path, outcome).also(more)
    return results


def _task_error(path: Path, outcome) -> PipelineError:
    """A recording's failed task as the error of ``path`` as the user gave it: the worker's run
    names the recording by its absolute path (a bug's error is its type and first line)."""
    exc = outcome.exception
    if not isinstance(exc, PipelineError):
        return PipelineError(f"{path}: {outcome.error}")
    absolute = path.resolve()
    if exc.names(absolute):
        return exc.relocated(path, lambda p: p == absolute)
    return exc.within(path)


def assign_model(paths: Sequence[Path], option: str) -> None:
    """``--model``: make it every recording's model (checked against each before any changes)."""
    from pipeline.models import model_input
    from pipeline.recording import Recording

    file = model_input.resolve(option)
    for path in paths:
        with Recording.open(path) as rec:
            model_input.check_for(rec, file)
    for path in paths:
        with Recording.open(path) as rec:
            model_input.assign(rec, file)


def print_results(results: Sequence[StageResult]) -> None:
    """What ran, what was fresh and why, then every warning the stages handed over."""
    table = Table("recording", "stage", "status", "seconds", "why", title=None, box=None)
    for r in results:
        table.add_row(r.recording.name, r.stage, r.status, f"{r.seconds:.2f}" if r.status == "ran" else "-", r.reason)
    err.print(table)
    for r in results:
        for text in getattr(r, "warnings", ()):
            err.print(f"warning: {r.recording.name} {r.stage}: {text}", markup=False)


def cmd_stages(args: argparse.Namespace) -> int:
    from stages import registry

    from pipeline.runner import run as runner

    described = runner.describe(registry())
    if args.json:
        print_json(described)
        return 0
    if not described:
        out.print("no stages registered yet")
    for s in described:
        reads, optional = cast(list[str], s["reads"]), cast(list[str], s["optional_reads"])
        resources, writes = cast(list[str], s["resources"]), cast(list[str], s["writes"])
        out.print(f"[bold]{s['name']}[/bold] ({s['code_version']}): {s['description']}")
        out.print(f"  reads  {', '.join(reads)}" + (f" (optional: {', '.join(optional)})" if optional else ""))
        if resources:
            out.print(f"  uses   {', '.join(resources)} (provided by the runner)")
        out.print(f"  writes {', '.join(writes)}")
        live = cast(dict[str, Any] | None, s["live"])
        if live is not None:
            where = "in the recorder" if live["process"] == "recorder" else "in the frame loop"
            own = ", ".join(f"{s['name']}.{k}={json.dumps(v)}" for k, v in live["defaults"].items())
            out.print(f"  live   {where}" + (f", with {own}" if own else ""))
        for k, v in cast(dict[str, Any], s["params"]).items():
            out.print(f"  --set {s['name']}.{k}={json.dumps(v)}")
        for resource, params in cast(dict[str, dict[str, Any]], s["resource_params"]).items():
            for k, v in params.items():
                out.print(f"  --set {resource}.{k}={json.dumps(v)} (the resource's, for every stage that uses it)")
    return 0


def register(sub: Subparsers) -> None:
    r = sub.add_parser("run", help="bring stages up to date on recordings")
    r.add_argument("recordings", nargs="*", metavar="RECORDING",
                   help=f"recording files or folders (default: {DEFAULT_RECORDINGS}/{DEFAULT_TRIAL}.mcap, ingested when missing)")
    r.add_argument("--stage", default="all", help="stage to bring up to date (with whatever it needs upstream), or 'all'")
    r.add_argument("--force", action="store_true", help="recompute even fresh stages")
    r.add_argument("--set", action="append", metavar="STAGE.PARAM=VALUE", help="override a stage parameter")
    add_threshold(r)
    r.add_argument("--kinematics", choices=("ik", "reference"),
                   help="solve IK on the markers (default) or take the published IK (= --set kinematics.source=...)")
    r.add_argument("--frames", type=positive_int, metavar="N", help="first N frames only, for quick checks (= --set kinematics.frames=N)")
    r.add_argument("--model", metavar="FILE.osim|no-load|2kg",
                   help="make this the recordings' model (kept in each recording unless it is the dataset's); "
                        "what depends on the model is recomputed")
    r.add_argument("--no-view", action="store_true", help="do not write the Rerun view (.rrd) beside each recording")
    r.add_argument("--window-s", type=between(MIN_WINDOW_S, MAX_WINDOW_S, unit="s"), metavar="S",
                   help=f"run the windowed stages (rmr, strain, maps) in windows of S s of recording time instead of "
                        f"their own (60, 60, 30 s), {MIN_WINDOW_S:g} to {MAX_WINDOW_S:g} s: memory is bounded by a "
                        f"window, the results do not depend on it")
    r.add_argument("--scheduler", metavar="local|tcp://HOST:PORT",
                   help="run the recordings as tasks on a Dask cluster, one per recording (local: a LocalCluster "
                        "on this machine); without it they run here, one after another")
    r.add_argument("--workers", type=positive_int, metavar="N", help="with --scheduler local: worker processes (default: one per core)")
    r.set_defaults(func=cmd_run)


def register_stages(sub: Subparsers) -> None:
    st = sub.add_parser("stages", help="the registered stages, their channels and parameters")
    st.add_argument("--json", action="store_true")
    st.set_defaults(func=cmd_stages)
