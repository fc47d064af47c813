"""``pipeline maps ...``: the rotator-cuff strain tables of a model (build or load the cache),
the census of OpenSim's wrapping jumps before and after the repair, and one strain map drawn as
a PNG (:mod:`pipeline.models.strain_tables`, :mod:`pipeline.models.wraps`, :mod:`pipeline.views.strain_map`)."""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Any

from rich.table import Table

from pipeline.errors import PipelineError
from pipeline.numbers import NotANumber, parse_float
from pipeline.cli.common import Subparsers, between, err, finite, group, out, print_json
from pipeline.cli.common import progress as progress_display
from pipeline.cli.outputs import file_target


def _model_for(args: argparse.Namespace) -> Path:
    from pipeline.models import data
    from pipeline.models import model as model_files

    return data.path(model_files.MODEL_2KG if args.model == "2kg" else model_files.MODEL_NO_LOAD)


def _tables(args: argparse.Namespace, force: bool = False) -> tuple[Path, Any, Path, bool]:
    """(model file, its strain tables, the cache file, whether they were built now)."""
    from pipeline.models import strain_tables

    path = _model_for(args)
    with progress_display() as progress:
        tasks: dict[str, Any] = {}

        def report(what: str, done: int, total: int) -> None:
            if what not in tasks:
                tasks[what] = progress.add_task(what, total=total)
            progress.update(tasks[what], completed=done)

        tables, cache, built = strain_tables.load_or_build(path, force=force, progress=report)
    return path, tables, cache, built


def cmd_maps_build(args: argparse.Namespace) -> int:
    from pipeline.models import strain_tables

    t0 = time.perf_counter()
    path, tables, cache, built = _tables(args, force=args.force)
    seconds = time.perf_counter() - t0
    result: dict[str, Any] = {"model": str(path), "cache": str(cache), "built": built, "seconds": round(seconds, 2),
              "megabytes": round(cache.stat().st_size / 1e6, 2), "elements": list(strain_tables.RC_ELEMENTS),
              "poses": list(tables.lmt.shape[:3]), "activations": len(tables.activations),
              "nodes_repaired": {n: int(tables.replaced[..., e].sum()) for e, n in enumerate(strain_tables.RC_ELEMENTS)}}
    if args.json:
        print_json(result)
    else:
        out.print(f"strain tables {'built' if built else 'loaded'} in {seconds:.1f} s: {cache} ({result['megabytes']} MB; "
                  f"{' x '.join(map(str, result['poses']))} poses, {result['activations']} activations, 8 elements)")
    return 0


def cmd_maps_wraps(args: argparse.Namespace) -> int:
    from pipeline.models import wraps

    path, tables, _, _ = _tables(args)
    with progress_display() as progress:
        task = progress.add_task("OpenSim paths along 0.25 deg scans", total=None)
        report = wraps.census(path, tables, lambda done, total: progress.update(task, completed=done, total=total))
    if args.json:
        print_json(report)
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


def cmd_maps_render(args: argparse.Namespace) -> int:
    import numpy as np

    from pipeline.models import strain_tables
    from pipeline.views import strain_map

    names = strain_tables.RC_ELEMENTS + ("max",)
    if args.element not in names:
        raise PipelineError(f"option --element: unknown element {args.element!r} (one of {', '.join(names)})")
    if not 0.0 <= args.activation <= 1.0:
        raise PipelineError(f"option --activation: {args.activation} is outside 0..1")
    mark = _pose(args.mark) if args.mark else None
    if mark is not None:
        _on_the_map(args.mark, mark, strain_tables.Grid())  # the tables' grid, known before they are loaded
    if args.out:
        _png_target(Path(args.out))
    _, tables, _, _ = _tables(args)
    if not tables.ar[0] - 2 <= args.ar <= tables.ar[-1] + 2:
        raise PipelineError(f"option --ar: {args.ar} deg is outside the grid's axial rotation "
                            f"{tables.ar[0]:g}..{tables.ar[-1]:g} deg")
    layer = tables.layer(args.ar, np.full(len(strain_tables.RC_ELEMENTS), args.activation), args.path_model)
    e = names.index(args.element)
    k = tables.layer_index(args.ar)
    target = Path(args.out or f"strain-map_{args.element}_ar{tables.ar[k]:g}_a{args.activation:g}.png")
    what = "max over the 8 rotator-cuff elements" if args.element == "max" else args.element
    strain_map.render(layer[e], tables.pe, tables.se, target, mark=mark, threshold=args.threshold,
                      title=f"{what}\naxial rotation {tables.ar[k]:g} deg, activation {args.activation:g}, "
                            f"{args.path_model} paths")
    err.print(f"wrote {target} (strain {layer[e].min():.2f}..{layer[e].max():.2f} %)")
    return 0


def _pose(text: str) -> tuple[float, float]:
    """``--mark PE,SE`` (deg): exactly two numbers (a third is a mistake, not a rotation the
    map could show)."""
    try:
        values = tuple(parse_float(v) for v in text.split(","))
    except NotANumber:
        values = ()
    if len(values) != 2:
        raise PipelineError(f"option --mark {text!r}: expected PE,SE (two finite angles in deg)")
    return values[0], values[1]


def _on_the_map(text: str, mark: tuple[float, float], grid: Any) -> None:
    """A marked pose must lie on the map: inside its grid's plane of elevation and elevation."""
    for name, value, axis in (("plane of elevation", mark[0], grid.axis("plane_elv")),
                              ("elevation", mark[1], grid.axis("shoulder_elv"))):
        if not axis[0] <= value <= axis[-1]:
            raise PipelineError(f"option --mark {text!r}: {name} {value:g} deg is outside the map's "
                                f"{axis[0]:g}..{axis[-1]:g} deg")


def _png_target(target: Path) -> Path:
    """``--out FILE.png``: the map is written to exactly this path, so it must name a .png file
    (the plotting library would add .png to any other name, a folder's too)."""
    file_target("--out", target, "a .png file")
    if target.suffix.lower() != ".png":
        raise PipelineError(f"option --out {target}: must name a .png file")
    return target


def register(sub: Subparsers) -> None:
    mp_sub = group(sub, "maps", "rotator-cuff strain tables and maps", "maps_command")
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
    mr.add_argument("--ar", type=finite, required=True, metavar="DEG", help="axial rotation (nearest grid layer)")
    mr.add_argument("--activation", type=finite, required=True, metavar="A", help="activation of every element, 0..1")
    mr.add_argument("--element", default="max", metavar="NAME|max")
    mr.add_argument("--out", metavar="FILE.png")
    mr.add_argument("--mark", metavar="PE,SE", help="mark a pose (deg, on the map: inside its plane of elevation and "
                                                    "elevation range)")
    mr.add_argument("--threshold", type=between(0.0, 100.0, above=True, unit="%"), metavar="PCT",
                    help="draw the contour of this strain (above 0, at most 100 %%)")
    mr.add_argument("--path-model", choices=("repaired", "opensim"), default="repaired")
    mr.add_argument("--model", choices=("no-load", "2kg"), default="no-load")
    mr.set_defaults(func=cmd_maps_render)
