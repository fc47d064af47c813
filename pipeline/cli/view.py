"""``pipeline view`` and the view step of ``pipeline run``: a recording's Rerun view (.rrd),
written by the view sink (:func:`pipeline.views.offline.view_sink`) with its provenance beside it, and
opened in the native or the web viewer."""

from __future__ import annotations

import argparse
import dataclasses
import signal
import subprocess
from pathlib import Path
from typing import TYPE_CHECKING, Any, Sequence

from rich.progress import Progress

from pipeline.runner import run as runner
from pipeline.errors import OptionError, PipelineError
from pipeline.recording import Recording
from pipeline.runner.run import StageResult
from pipeline.cli.common import Subparsers, err, positive_int, progress as _progress
from pipeline.cli.outputs import file_target, not_an_input

if TYPE_CHECKING:
    from pipeline.views.offline import ViewSummary

# The view's modules (Rerun, the scene, scipy through the tables) load when a view is written,
# not at every command's start.



def _write(rec: Recording, sink: Any, out: Path, progress: Progress) -> tuple[StageResult, ViewSummary]:
    from pipeline.views.offline import ViewSummary

    task = progress.add_task(f"{rec.path.stem} rerun view", total=None)
    result, summary = runner.run_sink(rec, sink, out, lambda done, total: progress.update(task, completed=done, total=total))
    progress.remove_task(task)
    assert isinstance(summary, ViewSummary)
    return result, summary


def refresh_view(path: Path, ran: Sequence[StageResult], progress: Progress) -> list[StageResult]:
    """The last step of `pipeline run`: the recording's Rerun view beside it when stale
    (:func:`pipeline.views.offline.refresh`; a stage in ``ran`` that changed a channel shows there).
    A recording with nothing to view (no kinematics) gets no row."""
    from pipeline.views.offline import refresh

    task = progress.add_task(f"{path.stem} rerun view", total=None)
    try:
        result = refresh(path, lambda done, total: progress.update(task, completed=done, total=total))
    finally:
        progress.remove_task(task)
    return [] if result is None else [result]


def cmd_view(args: argparse.Namespace) -> int:
    from pipeline.views import viewer
    from pipeline.views.offline import ViewParams, default_rrd_path, view_sink
    from stages import registry

    if args.foxglove:
        return _foxglove(args)
    save = file_target("--save", args.save, "an .rrd file", ".rrd") if args.save else None  # options before the file's work
    if save is not None:
        not_an_input("--save", save, [Path(args.recording)])
    from pipeline.sources import bag_storage

    if bag_storage.is_bag(Path(args.recording)):
        raise bag_storage.ingest_first(Path(args.recording))
    rec = Recording.open(Path(args.recording))
    rec.verify()  # a view of a damaged file is not written, whichever channel the damage is in
    registry()  # the plugins' channels registered, for the view to draw their series
    view = view_sink()
    if view.requires not in rec:
        raise PipelineError(f"{rec.path}: no {view.requires} channel to view (run `pipeline run` first)")
    sink = dataclasses.replace(view, params=ViewParams(element=args.element))  # an unknown element is refused here
    out = save or default_rrd_path(rec.path)
    if not runner.sink_staleness(rec, sink, out):
        # Its provenance says it is this recording's view with these settings: kept as it is,
        # with its digest (a rewrite would give the same view a new one).
        err.print(f"{out}: up to date with {rec.path.name} (not written again)")
        rrd = out
    else:
        with _progress() as progress:
            _, summary = _write(rec, sink, out, progress)
        err.print(f"wrote {summary.rrd} ({summary.frames} frames, {summary.maps} maps, {summary.events} events; "
                  f"map shown: {summary.element} and max)")
        rrd = summary.rrd
    if args.no_spawn:
        return 0
    if args.web:
        return _serve(rrd, args.web_port, args.grpc_port)
    viewer.spawn_native(rrd)
    err.print("opened the Rerun viewer")
    return 0


def _foxglove(args: argparse.Namespace) -> int:
    """``pipeline view REC --foxglove``: the Foxglove view beside the recording (or ``--save``),
    written when stale; Foxglove is a separate application, so nothing is opened."""
    from pipeline.views.foxglove import FoxgloveParams, FoxgloveSummary, default_path, foxglove_sink
    from stages import registry

    if args.web:
        raise OptionError("--web", "serves the Rerun view; a Foxglove view (--foxglove) is opened in Foxglove")
    save = file_target("--save", args.save, "an .mcap file", ".mcap") if args.save else None
    if save is not None:
        not_an_input("--save", save, [Path(args.recording)])
    from pipeline.sources import bag_storage

    if bag_storage.is_bag(Path(args.recording)):
        raise bag_storage.ingest_first(Path(args.recording))
    rec = Recording.open(Path(args.recording))
    rec.verify()
    registry()  # the plugins' channels registered, to be copied too
    sink = foxglove_sink(FoxgloveParams(element=args.element))
    if sink.requires not in rec:
        raise PipelineError(f"{rec.path}: no {sink.requires} channel to view (run `pipeline run` first)")
    out = save or default_path(rec.path)
    if not runner.sink_staleness(rec, sink, out):
        err.print(f"{out}: up to date with {rec.path.name} (not written again)")
        return 0
    with _progress() as progress:
        task = progress.add_task(f"{rec.path.stem} foxglove view", total=None)
        _, summary = runner.run_sink(rec, sink, out, lambda done, total: progress.update(task, completed=done, total=total))
        progress.remove_task(task)
    assert isinstance(summary, FoxgloveSummary)
    err.print(f"wrote {summary.path} ({summary.frames} frames, {summary.scenes} scenes, {summary.images} map images, "
              f"{summary.channels} channels; map shown: {summary.element} and max); open it in Foxglove")
    return 0


def _serve(rrd: Path, web_port: int, grpc_port: int) -> int:
    """Serve the web viewer until Ctrl-C or SIGTERM, which stop it with this command."""
    from pipeline.views import viewer


    # A shell that starts this in the background leaves SIGINT ignored, so SIGINT's handler is
    # set here, not inherited.
    def stop(*_: object) -> None:
        raise KeyboardInterrupt

    signal.signal(signal.SIGINT, stop)
    signal.signal(signal.SIGTERM, stop)
    proc, url = viewer.serve_web(rrd, web_port, grpc_port)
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
        last = viewer.last_log_line(proc)
        raise PipelineError(f"the Rerun web viewer stopped (exit {proc.returncode}){': ' + last if last else ''}")
    return 0


def _port(text: str) -> int:
    """A TCP port, 1..65535 (argparse's one-line usage error otherwise)."""
    value = positive_int(text)
    if value > 65535:
        raise argparse.ArgumentTypeError(f"{text} is not a port (1..65535)")
    return value


def register(subparsers: Subparsers) -> None:
    """Add the ``view`` command to ``pipeline``'s subcommands."""
    v = subparsers.add_parser("view", help="write a recording's Rerun view (.rrd) and open it")
    v.add_argument("recording", metavar="RECORDING")
    v.add_argument("--save", metavar="FILE", help="where to write it (.rrd; with --foxglove .mcap; default: beside "
                                                  "the recording)")
    v.add_argument("--foxglove", action="store_true", help="write the Foxglove view instead (REC.foxglove.mcap: the "
                                                           "channels, the 3-D scene and the map images)")
    v.add_argument("--element", metavar="NAME", help="the element whose map is shown beside the max "
                                                     "(default: the one with the highest strain)")
    v.add_argument("--web", action="store_true", help="serve the web viewer on 127.0.0.1 instead of the native one")
    v.add_argument("--web-port", type=_port, default=9090)
    v.add_argument("--grpc-port", type=_port, default=9876)
    v.add_argument("--no-spawn", action="store_true", help="write the file and exit")
    v.set_defaults(func=cmd_view)
