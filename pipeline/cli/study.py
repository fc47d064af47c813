"""``pipeline study perturb``: the published model-uncertainty study on a Dask cluster
(:mod:`pipeline.reports.study`)."""

from __future__ import annotations

import argparse
import math
import os
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator

from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn
from rich.table import Table

from pipeline.errors import OptionError
from pipeline.cli.common import LogProgress, Subparsers, err, group, non_negative_int, out, positive_int, print_json
from pipeline.cli.outputs import folder_target


# The study's bounds: the published study drew offsets of up to 1 cm and kept models within 1 cm
# RMS; 10 cm is past any marker's placement error (and a radius near 1e308 m overflows the
# draw's norm, which is then redrawn for ever). 100000 models is years of cluster time.
MAX_RADIUS_M = 0.1
MAX_RMSE_M = 0.1
MAX_MODELS = 100_000


def _metres(value: float, option: str, maximum: float) -> float:
    if not math.isfinite(value):
        raise OptionError(option, "must be a finite distance in metres", value)
    if value > maximum:
        raise OptionError(option, f"at most {maximum:g} m", f"{value:g}")
    return value


def settings_of(args: argparse.Namespace):
    from pipeline.reports import study

    if args.models > MAX_MODELS:
        raise OptionError("--models", f"at most {MAX_MODELS}", args.models)
    s = study.Settings(models=args.models, seed=args.seed, trials=study.trials(args.trials),
                       max_radius_m=_metres(args.max_radius, "--max-radius", MAX_RADIUS_M),
                       max_rmse_m=_metres(args.max_rmse, "--max-rmse", MAX_RMSE_M), gh_constraint=args.gh == "on")
    s.check()
    return s


@contextmanager
def study_progress(title: str) -> Iterator:
    """Tasks done (and failed) of those submitted so far, with the time left."""
    columns = (TextColumn("{task.description}"), BarColumn(), TextColumn("{task.completed}/{task.total} tasks"),
               TextColumn("{task.fields[failed]}"), TimeElapsedColumn(), TextColumn("left"), TimeRemainingColumn())
    shown = err.is_terminal or os.environ.get("PIPELINE_PROGRESS")
    bar = Progress(*columns, console=err, transient=False) if shown else LogProgress(*columns, console=err, transient=False)
    with bar:
        task = bar.add_task(title, total=0, failed="")

        def update(done: int, failed: int, total: int) -> None:
            bar.update(task, completed=done + failed, total=total, failed=f"{failed} failed" if failed else "")
        yield update


def cmd_study_perturb(args: argparse.Namespace) -> int:
    from pipeline.models import data
    from pipeline.reports import study
    from pipeline.reports.study import execute

    settings = settings_of(args)
    execute.check_scheduler(args.scheduler)
    data.root()  # the dataset is found before a cluster starts
    outdir = folder_target("--out", args.out)
    with execute.connect(args.scheduler, args.workers) as client, study_progress("study perturb") as progress:
        report = study.perturb(settings, outdir, client, args.overwrite, progress,
                               on_draw=None if args.json else lambda line: err.print(line, markup=False))
    if args.json:
        print_json(report)
    else:
        print_report(report)
    if report["failed"]:
        first = report["failed"][0]
        err.print(f"error: {len(report['failed'])} task(s) failed after a retry, first {first['task']} of draw "
                  f"{first['draw']} on {first['trial']}: {first['error']} (all in {outdir / study.STUDY_FILE})", markup=False)
        return 1
    return 0


def print_report(report: dict) -> None:
    s = report["settings"]
    out.print(f"{report['models_accepted']} models kept of {report['draws']} drawn ({report['models_rejected']} rejected: "
              f"mean marker RMS > {s['max_rmse_m'] * 1e3:g} mm), {len(s['trials'])} trials, GH constraint "
              f"{'on' if s['gh_constraint'] else 'off'}: {report['tasks']} tasks, {report['frames_screened']} frames screened, "
              f"{report['frames']} solved in {report['wall_s']:.1f} s on {report['workers']} workers")
    if report["sd_of_mean_activation"]:
        table = Table("muscle", "SD across models of the mean activation", box=None,
                      title="largest model uncertainty", title_justify="left")
        for muscle, sd in report["sd_of_mean_activation"].items():
            table.add_row(muscle, f"{sd:.4f}")
        out.print(table)
    out.print(f"table {report['table']}\nsummary {report['summary']}")
    for f in report["figures"]:
        out.print(f"figure {f}")


def register(sub: Subparsers) -> None:
    study_sub = group(sub, "study", "studies over many models and trials, on a Dask cluster", "what")
    p = study_sub.add_parser("perturb", help="the published model-uncertainty study: perturbed markers, IK and RMR on every trial")
    p.add_argument("--models", type=positive_int, required=True, metavar="N", help=f"models to keep (at most {MAX_MODELS})")
    p.add_argument("--seed", type=non_negative_int, required=True, metavar="S", help="the draws' seed (a study is reproducible from it)")
    p.add_argument("--max-radius", type=float, default=0.01, metavar="M", help=f"largest marker offset (m, at most {MAX_RADIUS_M:g}; default 0.01)")
    p.add_argument("--max-rmse", type=float, default=0.01, metavar="M",
                   help=f"a model is kept when its mean IK marker RMS over the trials is at most this "
                        f"(m, at most {MAX_RMSE_M:g}; default 0.01)")
    p.add_argument("--trials", nargs="+", metavar="TRIAL", help="the trials (default: all)")
    p.add_argument("--gh", choices=("on", "off"), default="on", help="the glenohumeral stability constraint (default on)")
    add_scheduler(p)
    p.add_argument("--out", required=True, metavar="DIR", help="the study folder (a cluster's workers must reach it)")
    p.add_argument("--overwrite", action="store_true", help="replace a study with other settings in --out")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_study_perturb)


def add_scheduler(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scheduler", default="local", metavar="local|tcp://HOST:PORT",
                   help="local: a Dask LocalCluster on this machine (default); else a running scheduler's address")
    p.add_argument("--workers", type=positive_int, metavar="N", help="with --scheduler local: worker processes (default: one per core)")
