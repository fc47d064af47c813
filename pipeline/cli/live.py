"""``pipeline live``: strain estimation frame by frame on a robot's stream (or a replay), and
``pipeline recover``: finish a live recording whose writer was killed.

Live mode itself is :mod:`pipeline.live`; this module turns ``--set`` into live mode's and the
stages' parameters (:func:`live_settings`, which ``pipeline bench live`` shares), shows the
running status and renders the summary.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path
from typing import Any, Sequence

from pipeline.errors import FileError, OptionError, PipelineError
from rich.table import Table

from pipeline.cli.common import Subparsers, add_threshold, between, err, out, positive, print_json, session_config
from pipeline.cli.common import threshold_settings
from pipeline.cli.common import progress as progress_display
from pipeline.cli.outputs import file_target


# Replay speeds: below 1/100 a 10 s session takes a quarter of an hour (1e-300 never ends);
# above 100 the frames come faster than any solve, and all but the newest are skipped.
MIN_SPEED, MAX_SPEED = 0.01, 100.0
# --guide: which opt-in live stages each choice runs (advise and wrench, which tell the robot, come
# with their watchdog).
# --guide: which opt-in stages run. advise and wrench also send (pipeline.live.commands).
GUIDE_STAGES: dict[str, tuple[str, ...]] = {"off": (), "record": ("guidance",), "advise": ("guidance",),
                                            "wrench": ("guidance",)}


def live_settings(settings: Sequence[str], opted_in: Sequence[str] = ()) -> tuple[Any, Any]:
    """``--set`` for live mode: ``live.NAME=VALUE`` (LiveParams) and the stages' own parameters,
    on top of live mode's stage defaults (declared on each stage's live step: the low-delay
    estimator, strain from the tables; :class:`~pipeline.live.engine.LiveStages`)."""
    from pipeline.runner import run as runner
    from pipeline.live.engine import LiveParams, LiveStages
    from pipeline.runner.parameters import override_params

    live_stages = LiveStages.default(opted_in).stages
    live_overrides: dict[str, str] = {}
    stage_settings: list[str] = []
    for item in settings:
        key, sep, value = item.partition("=")
        if key.startswith("live."):
            if not sep:
                raise OptionError("--set", "expected live.NAME=VALUE", item)
            name = key[len("live."):]
            if name in live_overrides:
                raise OptionError.setting(key, f"given twice ({live_overrides[name]!r} and {value!r})", sep=" ")
            live_overrides[name] = value
        else:
            stage_settings.append(item)
    live = override_params(LiveParams(), live_overrides, "live", "live mode")
    planned = runner.apply_overrides(live_stages, stage_settings)
    resource_params = dict(r for s in planned for r in s.resource_params)  # the strain tables' grid, as offline
    return live, LiveStages(tuple(planned), tuple(resource_params.items()))


def _replay_folder(spec: str) -> None:
    """``--source replay:FOLDER``: the folder must be a rosbag2 bag; its error names the option
    (the reader's own names only the folder, which reads as a problem with a file in it)."""
    from pipeline.sources.ros2_bag import bag_files

    path = Path(spec[len("replay:"):]) if spec.startswith("replay:") else None
    if path is None or not path.is_dir():
        return
    try:
        bag_files(path)
    except PipelineError as exc:
        if isinstance(exc, FileError) and exc.path == path:
            raise OptionError("--source", exc.reason, spec) from None
        raise exc.within(f"option --source {spec}") from None


def cmd_live(args: argparse.Namespace) -> int:
    from pipeline.live.main import run_live

    live, stage_params = live_settings(threshold_settings(args.threshold, args.set or []), GUIDE_STAGES[args.guide])
    _replay_folder(args.source)
    record = file_target("--record", args.record, "a new .mcap file") if args.record else None
    if record is not None and record.exists():
        raise OptionError("--record", "the file exists (a recording is never overwritten)", record)

    session = session_config(args.config)
    with progress_display() as progress:
        task = progress.add_task("live", total=None)

        shown = not progress.disable
        logged = [-math.inf]

        def on_status(s: dict) -> None:
            line = status_line(s)
            if shown:
                progress.update(task, description=line)
            elif s["t"] - logged[0] >= LOG_STATUS_S:  # a log (not a terminal) gets a line now and then
                logged[0] = s["t"]
                err.print(line, markup=False, highlight=False)

        def on_event(text: str) -> None:
            progress.console.print(text, markup=False)

        try:
            summary = run_live(args.source, session=session, record=record, viewer=args.viewer,
                               rate=args.rate, duration=args.duration, live=live, stage_params=stage_params,
                               on_status=on_status, on_event=on_event, guide=args.guide, publish=args.publish)
        except Exception:
            # A failure this process handles leaves no half-made recording (it would block a rerun
            # and `pipeline info` would call it "being written"). A killed run cannot get here:
            # its journal stays, for `pipeline recover`.
            if record is not None:
                from pipeline.live import journal

                journal.discard_own(record)
            raise
    report = summary.as_dict()
    if args.json:
        print_json(report)
        return 0
    print_summary(args.source, record, report)
    return 0


LOG_STATUS_S = 10.0  # how often the status reaches a log (stderr not a terminal), s of the stream


def status_line(s: dict) -> str:
    """The running status: the stream, and the most strained tendon against its threshold."""
    undecoded = f"  not decoded {s['decode_errors']}" if s.get("decode_errors") else ""
    tendon = s.get("tendon")
    strain = f"  peak {tendon[0]} {tendon[1]:.2f} % ({tendon[2]})" if tendon else ""
    return (f"live {s['rate_hz']:g} Hz t={s['t']:.1f} s{strain}  latency {s['latency_ms']:.1f} ms  frames {s['frames']}  "
            f"skipped {s['skipped']}  queue {s['queue']}{undecoded}")


def print_summary(source: str, record: Path | None, report: dict) -> None:
    rate_hz = f" at {report['rate_hz']:g} Hz" if report["rate_hz"] else ""
    out.print(f"live from {source}{rate_hz}: {report['frames']} frames in {report['seconds']:.1f} s, "
              f"{report['skipped']} skipped, {report['dropped']} dropped, {report['out_of_order']} out of order, "
              f"{report['stalls']} stalls")
    for topic, reasons in report["decode_errors"].items():
        out.print(f"  {topic}: {sum(reasons.values())} samples not decoded "
                  f"({', '.join(f'{r} {n}' for r, n in reasons.items())}; the warnings above say why)")
    if report["p50_ms"] is not None:
        out.print(f"  latency arrival to result: p50 {report['p50_ms']:.2f} ms  p99 {report['p99_ms']:.2f} ms  "
                  f"max {report['max_ms']:.2f} ms; memory {report['rss_mb_start']:.0f} -> {report['rss_mb_end']:.0f} MB")
    strain = report.get("strain")
    if strain and any(v is not None for v in strain["peak_strain_pct"].values()):
        table = Table("element", "peak strain %", "threshold %", "time over s", box=None, title_justify="left",
                      title=f"tendon strain: {strain['time_over_any_s']:.1f} s with an element over its threshold")
        for element, peak in strain["peak_strain_pct"].items():
            over = strain["time_over_s"][element]
            table.add_row(element, "-" if peak is None else f"{peak:.2f}", f"{strain['threshold_pct'][element]:g}",
                          f"{over:.1f}" if over else "0")
        out.print(table)
    if record is not None:
        out.print(f"  recorded {record} (`pipeline run {record}` adds the offline reference; "
                  f"`pipeline validate live {record}` compares)")


def cmd_recover(args: argparse.Namespace) -> int:
    from pipeline.live import journal
    from pipeline.live.main import code_version, params_digest
    from pipeline.recording import Recording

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


def register(sub: Subparsers) -> None:
    lv = sub.add_parser("live", help="strain estimation live: frames from a robot (or a replay) to results within a frame")
    lv.add_argument("--source", required=True, metavar="SOURCE", help="replay:FILE (a recording or a ROS 2 bag) or zenoh:[SETTINGS]")
    lv.add_argument("--config", metavar="SESSION.TOML", help="the session's calibration (default: the recording's, or the defaults)")
    lv.add_argument("--record", metavar="OUT.mcap", help="record inputs and results as they happen")
    lv.add_argument("--viewer", choices=("spawn", "web", "none"), default="none", help="live Rerun viewer")
    lv.add_argument("--rate", type=between(MIN_SPEED, MAX_SPEED), default=1.0,
                    help=f"replay speed, {MIN_SPEED:g} to {MAX_SPEED:g} (1.0 = real time)")
    lv.add_argument("--duration", type=positive, metavar="S", help="stop after S seconds (of the session's time)")
    lv.add_argument("--set", action="append", metavar="NAME.PARAM=VALUE", help="live.PARAM or a stage's parameter")
    add_threshold(lv)
    lv.add_argument("--guide", choices=tuple(GUIDE_STAGES), default="off",
                    help="strain-aware guidance: off (default); record (computed per frame and recorded, nothing "
                         "sent); advise (also published on /<robot_name>/strain_guidance); wrench (also the restoring "
                         "force as the stack's LBRWrenchCommand on /<robot_name>/command/wrench, bounded, zero on any "
                         "doubt: a research tool, not a safety function)")
    lv.add_argument("--publish", metavar="zenoh:SETTINGS",
                    help="with --guide advise|wrench and a replay: the Zenoh session to publish on "
                         "(zenoh:connect=ENDPOINT or listen=ENDPOINT; default: a zenoh: source's own)")
    lv.add_argument("--json", action="store_true")
    lv.set_defaults(func=cmd_live)
    rc = sub.add_parser("recover", help="finish a live recording whose writer was killed")
    rc.add_argument("recording", metavar="RECORDING")
    rc.set_defaults(func=cmd_recover)
