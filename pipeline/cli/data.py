"""``pipeline data where | fetch``: the dataset folder the locator finds, and downloading the
dataset from its public source with every file's sha256 checked (:mod:`pipeline.models.data`)."""

from __future__ import annotations

import argparse
from pathlib import Path

from pipeline.models import data
from pipeline.cli.common import Subparsers, err, group
from pipeline.cli.common import progress as progress_display
from pipeline.cli.outputs import folder_target


def cmd_data_where(args: argparse.Namespace) -> int:
    print(data.root())
    return 0


def cmd_data_fetch(args: argparse.Namespace) -> int:
    files = data.remote_files()
    with progress_display() as progress:
        task = progress.add_task("fetch dataset", total=len(files))
        dest = data.fetch(folder_target("--dest", args.dest) if args.dest else None, args.base_url,
                          progress=lambda item: progress.advance(task))
    err.print(f"dataset complete in {dest} ({len(files)} files, sha256 verified)")
    return 0


def register(sub: Subparsers) -> None:
    d_sub = group(sub, "data", "the model and dataset", "data_command")
    w = d_sub.add_parser("where", help="print the dataset folder the locator finds")
    w.set_defaults(func=cmd_data_where)
    f = d_sub.add_parser("fetch", help="download the dataset from its public source (sha256 checked)")
    f.add_argument("--dest", metavar="DIR", help=f"target folder (default ${data.ENV_VAR} or {data.fetch_cache()})")
    f.add_argument("--base-url", metavar="URL", help="mirror of the source repository (https:// or file://)")
    f.set_defaults(func=cmd_data_fetch)
