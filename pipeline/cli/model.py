"""``pipeline model scale``: a patient-specific model (OpenSim's ScaleTool, :mod:`pipeline.models.scaling`);
``pipeline run --model`` then makes it a recording's model."""

from __future__ import annotations

import argparse
import math
from pathlib import Path

from rich.table import Table

from pipeline.errors import PipelineError
from pipeline.cli.common import Subparsers, err, finite, group, out, print_json
from pipeline.cli.outputs import file_target, not_an_input


def _time_range(text: str | None) -> tuple[float, float] | None:
    if text is None:
        return None
    parts = text.split(",")
    try:
        t0, t1 = (float(p) for p in parts)
    except ValueError:
        raise PipelineError(f"option --time-range {text!r}: expected T0,T1 in seconds") from None
    if not (math.isfinite(t0) and math.isfinite(t1) and t0 < t1):
        raise PipelineError(f"option --time-range {text!r}: expected T0,T1 with T0 < T1")
    return t0, t1


def cmd_model_scale(args: argparse.Namespace) -> int:
    from pipeline.models import model_input, scaling

    out_path = Path(args.out)
    if out_path.suffix != ".osim":
        raise PipelineError(f"option --out {args.out}: must name an .osim file")
    file_target("--out", out_path, "an .osim file")
    if out_path.exists() and not args.overwrite:
        raise PipelineError(f"option --out {args.out}: exists (pass --overwrite to replace it)")
    span = _time_range(args.time_range)
    if (args.static is None) != (span is None):
        raise PipelineError("options --static and --time-range go together (a static pose and the seconds to average)")
    static = None
    if args.static is not None:
        if not Path(args.static).is_file():
            raise PipelineError(f"option --static {args.static}: no such file")
        assert span is not None
        static = scaling.Static(Path(args.static), *span)
    patient = scaling.Patient(args.mass, args.height, args.upper_arm_length, args.forearm_length, static)
    patient.check()  # before the models are looked at
    generic = model_input.resolve(args.generic, "--from")
    not_an_input("--out", out_path, [generic] + ([static.trc] if static else []))
    model_input.check_usable(generic)
    done = scaling.scale(generic, out_path, patient)
    report = {
        "model": str(done.out), "generic": str(generic), "factors": done.factors, "factor_source": done.source,
        "measured": done.measured, "model_mass_kg": done.model_mass_kg, "upper_arm_m": done.upper_arm_m,
        "forearm_m": done.forearm_m,
        "reference": {"mass_kg": done.reference.mass_kg, "height_m": done.reference.height_m,
                      "upper_arm_m": done.reference.upper_arm_m, "forearm_m": done.reference.forearm_m,
                      "model_mass_kg": done.reference.model_mass_kg},
    }
    if args.json:
        print_json(report)
        return 0
    table = Table("body", "factor", "from", box=None)
    for body, f in done.factors.items():
        table.add_row(body, f"{f:.4f}", done.source[body])
    err.print(table)
    ref = done.reference
    out.print(f"wrote {done.out}: upper arm {done.upper_arm_m * 1000:.1f} mm (generic {ref.upper_arm_m * 1000:.1f}), "
              f"forearm {done.forearm_m * 1000:.1f} mm (generic {ref.forearm_m * 1000:.1f}), "
              f"model mass {done.model_mass_kg:.2f} kg (generic {ref.model_mass_kg:.2f}; its subject by Winter's "
              f"tables: {ref.mass_kg:.1f} kg, {ref.height_m:.2f} m)")
    return 0


def register(sub: Subparsers) -> None:
    model_sub = group(sub, "model", "patient-specific models", "what")
    sc = model_sub.add_parser("scale", help="scale the thoracoscapular model to a patient (OpenSim's ScaleTool)")
    sc.add_argument("--out", required=True, metavar="FILE.osim", help="the scaled model to write")
    sc.add_argument("--from", dest="generic", default="no-load", metavar="no-load|2kg|FILE.osim",
                    help="the model to scale (default: the dataset's unloaded model)")
    sc.add_argument("--mass", type=finite, metavar="KG", help="body mass, 1 to 500 kg: every body's mass times mass / the generic subject's")
    sc.add_argument("--height", type=finite, metavar="M", help="height, 0.5 to 2.75 m: every body by height / the generic subject's")
    sc.add_argument("--upper-arm-length", type=finite, metavar="M",
                    help="glenohumeral centre to elbow centre, 0.1 to 0.6 m (a robot session's `pipeline calibrate shoulder` radius_m)")
    sc.add_argument("--forearm-length", type=finite, metavar="M", help="elbow centre to wrist centre, 0.08 to 0.5 m")
    sc.add_argument("--static", metavar="TRC", help="a static marker pose (.trc, the dataset's markers) to measure the bodies on")
    sc.add_argument("--time-range", metavar="T0,T1", help="the static pose's seconds to average over")
    sc.add_argument("--overwrite", action="store_true", help="replace --out when it exists")
    sc.add_argument("--json", action="store_true")
    sc.set_defaults(func=cmd_model_scale)
