"""``pipeline ingest ...``: recordings made from a dataset (Seth 2019) or a robot session's ROS 2
bag. Ingest never rewrites raw data silently: :mod:`pipeline.sources` decides, this module
reports what each recording became."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from pipeline.errors import PipelineError
from pipeline.recording import Recording
from pipeline.cli.common import DEFAULT_RECORDINGS, ROBOT_RECORDINGS, Subparsers, err, group, recordings_folder, session
from pipeline.cli.common import progress as progress_display
from pipeline.cli.outputs import folder_target, not_an_input


def cmd_ingest_seth2019(args: argparse.Namespace) -> int:
    from pipeline.models import data
    from pipeline.sources import seth2019

    if args.all == bool(args.trial):
        raise PipelineError("pipeline ingest seth2019: give --trial T (repeatable) or --all")
    trials = list(seth2019.TRIALS) if args.all else [seth2019.trial(t).name for t in args.trial]
    out_dir = folder_target("--out", recordings_folder(args.out, "--out"))
    data.root()  # fail before any work when the dataset is missing
    with progress_display() as progress:
        task = progress.add_task("ingest seth2019", total=len(trials))
        for name in trials:
            path, what = seth2019.ingest(name, out_dir, overwrite=args.overwrite)
            err.print(f"{name}: {what} {path}")
            progress.advance(task)
    return 0


def cmd_ingest_ros2(args: argparse.Namespace) -> int:
    from pipeline.sources import ros2

    # No --config: the defaults, and a simulated bag's own robot model (ros2.read_session).
    config = session(args) if args.config else None
    folder = folder_target("--out", args.out) if args.out else ROBOT_RECORDINGS
    for bag in args.bags:
        # the recording is FOLDER/BAG-NAME.mcap: never the bag itself
        not_an_input("--out", Path(folder) / f"{ros2.recording_name(bag)}.mcap", [Path(bag)])
    for bag in args.bags:
        out = ros2.ingest(bag, folder, config, args.overwrite)
        meta = Recording.open(out).recording_metadata
        err.print(f"{bag}: written {out} ({meta['notes']})", markup=False)
        for text in json.loads(meta.get("warnings", "[]")):
            err.print(f"warning: {bag}: {text}", markup=False)
    return 0


def register(sub: Subparsers) -> None:
    ing_sub = group(sub, "ingest", "make recordings from a dataset", "source")
    s = ing_sub.add_parser("seth2019", help="the Seth 2019 shoulder dataset (18 trials)")
    s.add_argument("--trial", action="append", metavar="TRIAL", help="trial name, e.g. ABD01 (repeatable)")
    s.add_argument("--all", action="store_true", help="all 18 trials")
    s.add_argument("--out", metavar="DIR", help=f"output folder (default {DEFAULT_RECORDINGS})")
    s.add_argument("--overwrite", action="store_true", help="replace recordings made from other files")
    s.set_defaults(func=cmd_ingest_seth2019)

    r2 = ing_sub.add_parser("ros2", help="a robot session recorded as a ROS 2 bag: MCAP or sqlite3 storage, "
                                          "uncompressed or zstd-compressed, a file or a rosbag2 folder")
    r2.add_argument("bags", nargs="+", metavar="BAG", help="BAG.mcap or BAG.db3 (or either .zstd), or a rosbag2 folder "
                                                            "(metadata.yaml and its split files)")
    r2.add_argument("--config", metavar="SESSION.toml", help="calibration and topic names (default: the built-in session)")
    r2.add_argument("--out", metavar="DIR", help=f"output folder (default {ROBOT_RECORDINGS})")
    r2.add_argument("--overwrite", action="store_true")
    r2.set_defaults(func=cmd_ingest_ros2)
