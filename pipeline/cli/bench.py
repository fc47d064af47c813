"""``pipeline bench ...``: benchmarks, ours against the baseline in the same run.

The measurements are :mod:`pipeline.reports.bench`'s (and :mod:`pipeline.reports.bench.session`'s); this module
checks the options, hands over progress lines and renders each report (``--json``: as it is).
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Callable

from pipeline.errors import OptionError, PipelineError
from pipeline.cli.common import DEFAULT_RECORDINGS, Subparsers, err, group, out, print_json, recordings_folder
from pipeline.cli.common import between, non_negative_int, positive, positive_int
from pipeline.cli.live import GUIDE_STAGES, MAX_SPEED, MIN_SPEED
from pipeline.cli.simulate import MAX_DURATION_S
from pipeline.cli.outputs import folder_target


def _bench_recording(args: argparse.Namespace) -> Path:
    """Checks the common bench options and returns the trial's recording (ingested if missing)."""
    from pipeline.reports import validate
    from pipeline.sources import seth2019

    if args.repeat < 1 or args.frames < 0:
        raise PipelineError("options --repeat and --frames: --repeat must be >= 1 and --frames >= 0")
    trial = seth2019.trial(args.trial).name
    return validate.ensure_recording(trial, recordings_folder(args.recordings))


def cmd_bench_kinematics(args: argparse.Namespace) -> int:
    from pipeline.reports import bench

    path = _bench_recording(args)
    result = bench.kinematics(path, args.frames, args.repeat, progress=lambda text: err.print(text))
    if args.json:
        print_json(result)
        return 0
    o, b = result["ours"], result["baseline"]
    out.print(f"kinematics on {result['trial']}, {result['frames']} frames, median of {result['repeat']} runs")
    out.print(f"  ours (stage solver loop):       {o['fps']:7.1f} frames/s   p50 {o['p50_ms']:.2f} ms  p99 {o['p99_ms']:.2f} ms  max {o['max_ms']:.2f} ms")
    out.print(f"  baseline (InverseKinematicsTool): {b['fps']:7.1f} frames/s")
    out.print(f"  ratio ours/baseline: {result['ratio']:.2f}")
    return 0


def cmd_bench_rmr(args: argparse.Namespace) -> int:
    from pipeline.reports import bench

    path = _bench_recording(args)
    result = bench.rmr(path, args.frames, args.repeat, gh=args.gh == "on", progress=lambda text: err.print(text))
    if args.json:
        print_json(result)
        return 0
    out.print(f"rmr on {result['trial']}, {result['frames']} frames, GH constraint {args.gh}, median of {result['repeat']} runs")
    for name, label in (("ours", "ours (1 dynamics solve + Clarabel)"), ("seed", "seed (51 dynamics solves + SLSQP)")):
        r = result[name]
        out.print(f"  {label:36s} {r['fps']:8.1f} frames/s  p50 {r['p50_ms']:7.2f} ms  p99 {r['p99_ms']:7.2f} ms  "
                  f"max {r['max_ms']:7.2f} ms  solved {r['solved']}/{result['frames']}")
    out.print(f"  ratio ours/seed: {result['ratio']:.1f}")
    return 0


def cmd_bench_live(args: argparse.Namespace) -> int:
    from pipeline.reports import bench
    from pipeline.cli.live import live_settings

    if args.baseline_rev:
        from pipeline.reports.bench.session import against_revision

        argv = ["--source", args.source, "--duration", repr(args.duration), "--rate", repr(args.rate)]
        argv += ["--config", args.config] if args.config else []
        argv += [a for setting in args.set or [] for a in ("--set", setting)]
        result = against_revision(args.baseline_rev, argv, progress=lambda text: err.print(text))
        if args.json:
            print_json(result)
            return 0
        print_live(args.source, args.rate, args.duration, result["ours"])
        print_live(f"{args.source} (revision {result['revision'][:10]})", args.rate, args.duration,
                   result["baseline_revision"])
        if "ratio_p99_ours_over_revision" in result:
            out.print(f"  p99 ratio ours/revision: {result['ratio_p99_ours_over_revision']:.2f}  skipped: ours "
                      f"{result['skipped']['ours']}, revision {result['skipped']['revision']}")
        return 0
    live, stage_params = live_settings(args.set or [])
    report = bench.live(args.source, args.duration, args.rate, live, stage_params, config=args.config,
                        baseline=args.baseline, progress=lambda text: err.print(text))
    if args.json:
        print_json(report)
        return 0
    print_live(args.source, args.rate, args.duration, report)
    return 0


def cmd_bench_guidance(args: argparse.Namespace) -> int:
    from pipeline.cli.live import live_settings
    from pipeline.reports.bench.guidance import guidance

    live, stage_params = live_settings(args.set or [], GUIDE_STAGES["record"])
    report = guidance(args.source, args.duration, args.rate, live, stage_params, config=args.config,
                      repeat=int(args.repeat), progress=lambda text: err.print(text))
    if args.json:
        print_json(report)
        return 0
    out.print(f"guidance on {args.source}, rate {args.rate:g}, {args.duration:g} s, {args.repeat} run(s) of each")
    for name in ("without", "with"):
        for r in report[name]:
            out.print(f"  live {name:7s} the stage: frames {r['frames']}  skipped {r['skipped']}  p50 {r['p50_ms']:.2f} ms  "
                      f"p99 {r['p99_ms']:.2f} ms  max {r['max_ms']:.2f} ms  host holds {r['host_holds']}")
    added = report["added_ms"]
    out.print(f"  the guidance step per solved frame: p50 {report['guidance_phase_p50_ms']:.2f} ms  "
              f"p99 {report['guidance_phase_p99_ms']:.2f} ms")
    out.print(f"  added to a frame (with - without, median): p50 {added['p50_ms']:+.2f} ms  p99 {added['p99_ms']:+.2f} ms")
    return 0


def print_live(source: str, rate: float, duration: float, report: dict) -> None:
    from pipeline.reports import bench
    from pipeline.live.main import SLOW_FRAME_MS

    rows = [("ours", report)] + ([("baseline (frame by frame)", report["baseline"])] if "baseline" in report else [])
    out.print(f"live on {source}, rate {rate:g}, {duration:g} s")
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


def cmd_bench_wakeups(args: argparse.Namespace) -> int:
    from pipeline.reports import bench

    if args.duration <= 0:
        raise OptionError("--duration", "must be positive", f"{args.duration:g}")
    if args.holds_over <= 0:
        raise OptionError("--holds-over", "must be positive (ms)", f"{args.holds_over:g}")
    runs = bench.side_by_side(args.duration, args.realtime_priority, args.holds_over, progress=lambda text: err.print(text))
    if args.json:
        print_json({"runs": runs})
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


def cmd_bench_session(args: argparse.Namespace) -> int:
    from pipeline.reports.bench import session as bench_session

    report = bench_session.bench(args.duration, args.rate_hz, bag=Path(args.bag) if args.bag else None,
                                 keep=folder_target("--keep", args.keep) if args.keep else None, baseline_rev=args.baseline,
                                 progress=lambda text: err.print(text, markup=False), repeat=int(args.repeat))
    if args.json:
        print_json(report)
        return 0
    table, lines = bench_session.table(report)
    err.print(table)
    for line in lines:
        err.print(line, markup=False)
    return 0


def cmd_bench_study(args: argparse.Namespace) -> int:
    from pipeline.parallel import processes
    from pipeline.reports.bench.study import study
    from pipeline.cli.study import settings_of

    workers = args.workers or processes.cores()
    if workers < 2:
        raise OptionError("--workers", "the parallel run needs at least 2 (the other run has 1)", workers)
    report = study(settings_of(args), workers, keep=folder_target("--keep", args.keep) if args.keep else None,
                   progress=lambda text: err.print(text, markup=False))
    if args.json:
        print_json(report)
        return 0 if report["tables_identical"] else 1
    one = report["one_worker"]
    out.print(f"study: {report['settings']['models']} models x {len(report['settings']['trials'])} trials, "
              f"{report['tasks']} tasks, {report['frames_screened']} frames screened, {report['frames']} solved")
    out.print(f"  1 worker:   {one['wall_s']:8.1f} s  {one['frames_per_s']:7.1f} frames/s")
    out.print(f"  {report['workers']} workers:  {report['wall_s']:8.1f} s  {report['frames_per_s']:7.1f} frames/s  "
              f"speed-up {report['speedup_vs_one_worker']:.2f}x")
    out.print("  tables identical" if report["tables_identical"] else "  TABLES DIFFER between the two runs")
    return 0 if report["tables_identical"] else 1


def register(sub: Subparsers) -> None:
    b_sub = group(sub, "bench", "benchmarks: ours against the baseline in the same run", "what")

    def bench_parser(name: str, text: str, frames: int, frames_help: str,
                     func: Callable[[argparse.Namespace], int]) -> argparse.ArgumentParser:
        parser = b_sub.add_parser(name, help=text)
        parser.add_argument("--trial", default="ABD01", metavar="TRIAL")
        parser.add_argument("--frames", type=non_negative_int, default=frames, metavar="N", help=frames_help)
        parser.add_argument("--repeat", type=positive_int, default=3, metavar="R", help="runs of each (the median run is reported)")
        parser.add_argument("--recordings", metavar="DIR", help=f"where the trial recording is or goes (default {DEFAULT_RECORDINGS})")
        parser.add_argument("--json", action="store_true")
        parser.set_defaults(func=func)
        return parser

    bench_parser("kinematics", "IK frames per second: the stage's solver loop vs OpenSim's IK tool", 0,
                 "first N frames (default all)", cmd_bench_kinematics)
    br = bench_parser("rmr", "RMR frames per second: ours (1 dynamics solve + Clarabel) vs the seed (51 + SLSQP)", 200,
                      "frames from the start (default 200)", cmd_bench_rmr)
    br.add_argument("--gh", choices=("on", "off"), default="on", help="GH stability constraint")

    def replay_parser(name: str, text: str, duration_s: float) -> argparse.ArgumentParser:
        """A bench of live mode on a replayed session: the options live's benches share."""
        parser = b_sub.add_parser(name, help=text)
        parser.add_argument("--source", required=True, metavar="SOURCE", help="replay:FILE")
        parser.add_argument("--duration", type=positive, default=duration_s, metavar="S")
        parser.add_argument("--rate", type=between(MIN_SPEED, MAX_SPEED), default=1.0,
                            help=f"replay speed, {MIN_SPEED:g} to {MAX_SPEED:g} (1.0 = real time)")
        parser.add_argument("--config", metavar="SESSION.TOML")
        parser.add_argument("--set", action="append", metavar="NAME.PARAM=VALUE")
        return parser

    bl = replay_parser("live", "live mode's latency on a replayed session: ours vs one process, same run", 60.0)
    bl.add_argument("--baseline", action=argparse.BooleanOptionalAction, default=True,
                    help="also run the one-process frame loop (default on)")
    bl.add_argument("--baseline-rev", metavar="REV",
                    help="run the same bench with this git revision's code after ours, side by side (as bench session "
                         "--baseline); the one-process frame loop is then left out")
    bl.add_argument("--json", action="store_true")
    bl.set_defaults(func=cmd_bench_live)

    bg = replay_parser("guidance", "what the guidance stage adds to a live frame: the same replay without it and "
                                   "with it, in one run", 30.0)
    bg.add_argument("--repeat", type=between(1, 20, integer=True), default=1, metavar="N",
                    help="runs of each, in turn (the added time is their median)")
    bg.add_argument("--json", action="store_true")
    bg.set_defaults(func=cmd_bench_guidance)

    bw = b_sub.add_parser("wakeups", help="how late this machine wakes a 1 ms sleeper on each core, idle states as "
                                           "configured and as live mode holds them")
    bw.add_argument("--duration", type=between(0.0, 86_400.0, above=True, unit="s"), default=60.0, metavar="S",
                    help="seconds to measure, at most a day (default 60)")
    bw.add_argument("--realtime-priority", type=between(0, 99, integer=True), default=10, metavar="P",
                    help="SCHED_FIFO priority (1 to 99), as live mode's loop (0: ordinary scheduling)")
    bw.add_argument("--holds-over", type=between(0.0, 60_000.0, above=True, unit="ms"), default=10.0, metavar="MS",
                    help="list each episode of wake-ups later than this, with its time (UTC)")
    bw.add_argument("--json", action="store_true")
    bw.set_defaults(func=cmd_bench_wakeups)

    bs = b_sub.add_parser("session", help="a simulated (or given) session through every command, each in its own "
                                          "process: wall and CPU time, peak memory, file sizes")
    bs.add_argument("--duration", type=between(0.0, MAX_DURATION_S, above=True, unit="s"), default=60.0, metavar="S",
                    help=f"simulated session length, s, at most {MAX_DURATION_S:g} (default 60)")
    bs.add_argument("--rate-hz", type=between(1.0, 10_000.0, unit="Hz"), default=100.0, metavar="R",
                    help="controller rate, 1 to 10000 Hz (default 100)")
    bs.add_argument("--bag", metavar="BAG", help="take this bag (BAG.mcap or a rosbag2 folder) instead of simulating")
    bs.add_argument("--keep", metavar="DIR", help="keep the files and each command's logs in this new or empty folder")
    bs.add_argument("--baseline", metavar="REV", help="also run the same commands with this git revision's code")
    bs.add_argument("--repeat", type=between(1, 20, integer=True), default=1, metavar="N",
                    help="passes over the session, each code's commands interleaved; the medians are reported "
                         "(1 to 20, default 1)")
    bs.add_argument("--json", action="store_true")
    bs.set_defaults(func=cmd_bench_session)

    bt = b_sub.add_parser("study", help="the model-uncertainty study on one local worker and on several: speed-up, "
                                        "identical tables")
    bt.add_argument("--models", type=positive_int, default=2, metavar="M", help="models to keep (default 2)")
    bt.add_argument("--trials", nargs="+", default=["ABD01", "FLX01"], metavar="TRIAL", help="default ABD01 FLX01; all for every trial")
    bt.add_argument("--seed", type=non_negative_int, default=0, metavar="S")
    bt.add_argument("--max-radius", type=float, default=0.01, metavar="M")
    bt.add_argument("--max-rmse", type=float, default=0.01, metavar="M")
    bt.add_argument("--gh", choices=("on", "off"), default="on")
    bt.add_argument("--workers", type=positive_int, metavar="N", help="the parallel run's local workers (default: one per core)")
    bt.add_argument("--keep", metavar="DIR", help="keep both study folders here")
    bt.add_argument("--json", action="store_true")
    bt.set_defaults(func=cmd_bench_study)
