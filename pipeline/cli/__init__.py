"""The ``pipeline`` command.

Every user error ends in one line on stderr (``error: ...``) naming the file, channel or option,
and exit code 2; data goes to stdout, progress and status to stderr.

Each command group is a module of this package with ``register(subparsers)``, which adds its
parser and sets ``func`` to the function that runs it; :func:`build_parser` assembles them in
the order ``pipeline --help`` lists them, and :func:`main` runs the chosen one through
:func:`.common.dispatch` (the one place that turns failures into one line and an exit code).
"""

from __future__ import annotations

import argparse
from typing import Callable, Sequence

from pipeline import __version__
from pipeline.cli import (advise, bench, calibrate, data, info, ingest, live, maps, model, report, run, simulate, study, validate, view)
from pipeline.cli.common import Parser, Subparsers, dispatch

# In `pipeline --help`'s order.
REGISTER: tuple[Callable[[Subparsers], None], ...] = (
    run.register, validate.register, bench.register, ingest.register, report.register, calibrate.register,
    simulate.register, live.register, info.register, view.register, maps.register, model.register, study.register, run.register_stages,
    data.register, advise.register,
)


def build_parser() -> argparse.ArgumentParser:
    p = Parser(prog="pipeline", description="Shoulder strain pipeline: recordings in, activations and strains out.")
    p.add_argument("--version", action="version", version=f"pipeline {__version__}")
    sub = p.add_subparsers(dest="command", required=True, parser_class=Parser)
    for register in REGISTER:
        register(sub)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return dispatch(args.func, args)
