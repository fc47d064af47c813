"""``pipeline advise stiffness``: the exercise simulated at each stiffness and run through the
whole chain, the element's peak strain and time over its threshold against stiffness, and the
range that keeps it below (:mod:`pipeline.reports.stiffness`)."""

from __future__ import annotations

import argparse
import dataclasses
import math
from pathlib import Path

from rich.table import Table

from pipeline.errors import OptionError
from pipeline.cli.common import Subparsers, err, group, out, print_json, session
from pipeline.cli.outputs import folder_target
from pipeline.cli.study import add_scheduler, study_progress

DEFAULT_STIFFNESS = (10.0, 30.0, 50.0)  # N/m: the thesis' three
ADVICE = Path("recordings/advise")


def cmd_advise_stiffness(args: argparse.Namespace) -> int:
    from pipeline.models import data
    from pipeline.reports import stiffness
    from pipeline.reports.study import execute
    from pipeline.robot.limits import MAX_STIFFNESS_N_PER_M

    execute.check_scheduler(args.scheduler)
    ks = sorted(set(args.stiffness or DEFAULT_STIFFNESS))
    for k in ks:
        if not (math.isfinite(k) and 0 < k <= MAX_STIFFNESS_N_PER_M):
            raise OptionError("--stiffness", f"must be above 0 and at most {MAX_STIFFNESS_N_PER_M:g} N/m", f"{k:g}")
    if not (math.isfinite(args.threshold) and 0 < args.threshold <= 100):
        raise OptionError("--threshold", "must be above 0 and at most 100 %", f"{args.threshold:g}")
    if not (math.isfinite(args.duration) and args.duration <= 600.0):  # many sessions: each at most 10 minutes
        raise OptionError("--duration", "must be 3 to 600 s", f"{args.duration:g}")
    from pipeline.robot import simulate

    for k in ks:  # each session's simulation settings as `simulate session` checks them, before any cluster starts
        simulate.Settings(exercise=args.exercise, stiffness=k, duration=args.duration, seed=args.seed).check()
    base = session(args)
    if args.model:
        model = Path(args.model)
        if not model.is_file():
            raise OptionError("--model", "no such file", model)
        base = dataclasses.replace(base, model=str(model.resolve()))
    folder = folder_target("--out", args.out) if args.out else ADVICE / f"{args.exercise}-{args.element}"
    folder.mkdir(parents=True, exist_ok=True)
    data.root()  # the dataset is found before a cluster starts
    with study_progress("advise stiffness") as progress:
        result = stiffness.advise(args.exercise, args.element, args.threshold, ks, folder, base, args.duration,
                                  args.seed, args.scheduler, args.workers, progress)
    result["plot"] = str(stiffness.plot(result, folder / f"stiffness-{args.element}.png"))
    result["assumes"] = ("the patient moves along the exercise's prescribed path whatever the stiffness; the robot's "
                         "Cartesian impedance holds the start pose as its reference")
    stiffness.write_json(result, folder / "advise.json")
    if args.json:
        print_json(result)
        return 0
    table = Table("stiffness N/m", "peak strain %", "mean strain %", "time over s", "below the threshold", box=None,
                  title_justify="left",
                  title=f"{args.exercise}: {args.element} against stiffness (threshold {args.threshold:g} %)")
    for r in result["table"]:
        table.add_row(f"{r['stiffness_n_per_m']:g}", f"{r['peak_strain_pct']:.3f}", f"{r['mean_strain_pct']:.3f}",
                      f"{r['time_over_s']:.2f}",
                      "yes" if r["peak_strain_pct"] <= args.threshold else "no")
    out.print(table)
    rec = result["recommended"]
    out.print("recommended: " + (f"{rec['min_n_per_m']:g} to {rec['max_n_per_m']:g} N/m (of those tried)" if rec
                                 else "none of those tried keeps it below the threshold"))
    err.print(f"plot {result['plot']}; sessions and advise.json in {folder}", markup=False)
    return 0


def register(sub: Subparsers) -> None:
    from pipeline.catalogue import RC_ELEMENTS
    from pipeline.robot.simulate import EXERCISES

    a_sub = group(sub, "advise", "advice for the physiotherapist from simulated sessions", "what")
    a = a_sub.add_parser("stiffness", help="the exercise simulated at each stiffness through the whole chain: an element's "
                                          "peak strain and time over its threshold, and the stiffness range below it")
    a.add_argument("--exercise", required=True, choices=tuple(EXERCISES))
    a.add_argument("--element", required=True, choices=RC_ELEMENTS, metavar="ELEMENT",
                   help=f"the rotator-cuff element ({', '.join(RC_ELEMENTS)})")
    a.add_argument("--threshold", required=True, type=float, metavar="PCT", help="its strain threshold, %%")
    a.add_argument("--stiffness", type=float, action="append", metavar="K",
                   help="a stiffness to try, N/m (repeatable; default 10, 30 and 50)")
    a.add_argument("--model", metavar="FILE.osim", help="the patient's model (default the dataset's)")
    a.add_argument("--config", metavar="SESSION.toml", help="the session's settings (robot, brace, profile)")
    a.add_argument("--duration", type=float, default=10.0, metavar="S", help="seconds of each session (default 10)")
    a.add_argument("--seed", type=int, default=0, help="the simulated sensors' noise seed (default 0)")
    a.add_argument("--out", metavar="DIR", help=f"where the sessions, advise.json and the plot go (default "
                                                f"{ADVICE}/EXERCISE-ELEMENT)")
    add_scheduler(a)
    a.add_argument("--json", action="store_true", help="print the result as JSON")
    a.set_defaults(func=cmd_advise_stiffness)
