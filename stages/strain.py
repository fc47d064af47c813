"""Stage ``strain``: rotator-cuff tendon strain per frame (../shared/docs/rmr-method.md, "Tendon strain").

For each frame and each of the eight rotator-cuff elements: the musculotendon length l_MT at the
frame's pose from the path model, then OpenSim's own static equilibrium of the element's
compliant-tendon Millard muscle at that length and the frame's estimated activation (at least
the muscles' minimum of 0.01) splits l_MT into fibre and tendon; strain = (l_T - l_T0) / l_T0.
The passive strain (activation at its minimum) is written beside it, as the thesis' appendix B
compares them. A tendon shorter than its slack length carries no load: its strain is 0 and the
frame is marked slack.

Path models (parameter ``path_model``): ``repaired`` (default) is the strain tables' path model
with OpenSim's two-wrap artefacts repaired, evaluated at the frame's glenohumeral angles with the
shoulder girdle at the model's default pose, exactly as the strain maps are, so the frame's
strain is the map's value at its pose (beyond the grid, where the repair has no data, the path
is OpenSim's own and the frame is counted in the channel's ``frames_outside_grid``); ``opensim`` is OpenSim's own wrapped path, at the girdle's
default pose too unless ``girdle=frame`` asks for the frame's measured scapula and clavicle.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline import data, model
from pipeline.channel import Channel
from pipeline.errors import PipelineError
from pipeline.stage import Stage, StageContext, Windows
from pipeline.strain_tables import (GH_COORDINATES, MIN_ACTIVATION, PATH_MODELS, RC_ELEMENTS, PathLengths,
                                     equilibrium_strain)

Q = "/kinematics/q"
ACTIVATION = "/rmr/activation"
STRAIN = "/strain/tendon_strain"
PASSIVE = "/strain/passive_strain"
SLACK = "/strain/slack"
LENGTH = "/strain/musculotendon_length"
REPAIR = "/strain/path_repair"


@dataclass(frozen=True)
class Params:
    path_model: str = "repaired"  # "repaired" or "opensim"
    girdle: str = "default"  # "default" (the maps' pose) or "frame" (measured scapula/clavicle; opensim paths only)
    method: str = "equilibrium"  # "equilibrium" (OpenSim's, per frame) or "tables" (the strain tables: live mode's)


def _check(p: Params) -> None:
    if p.path_model not in PATH_MODELS:
        raise PipelineError(f"option --set strain.path_model={p.path_model}: expected one of {', '.join(PATH_MODELS)}")
    if p.girdle not in ("default", "frame"):
        raise PipelineError(f"option --set strain.girdle={p.girdle}: expected default or frame")
    if p.method not in ("equilibrium", "tables"):
        raise PipelineError(f"option --set strain.method={p.method}: expected equilibrium or tables")
    if p.girdle == "frame" and p.method == "tables":
        raise PipelineError("option --set strain.girdle=frame: needs strain.method=equilibrium "
                            "(the tables hold the girdle at its default pose)")
    if p.girdle == "frame" and p.path_model != "opensim":
        raise PipelineError("option --set strain.girdle=frame: needs strain.path_model=opensim "
                            "(the repaired path model is defined with the girdle at its default pose)")


def run(ctx: StageContext, p: Params) -> dict[str, Channel]:
    _check(p)
    q, act = ctx.channels[Q], ctx.channels[ACTIVATION]
    tables = ctx.resources["strain_tables"]
    missing = [n for n in RC_ELEMENTS if n not in act.names]
    if missing:
        raise PipelineError(f"channel {ACTIVATION}: has no activation of {missing[0]}")
    if len(act) != len(q) or not np.array_equal(act.log_time_ns, q.log_time_ns):
        raise PipelineError(f"channel {ACTIVATION}: frame times differ from {Q}'s")
    gh_cols = [q.names.index(c) for c in GH_COORDINATES]
    gh_deg = np.degrees(q.values[:, gh_cols])
    a = act.values[:, [act.names.index(n) for n in RC_ELEMENTS]]
    model_file = data.path(ctx.meta["model_file"])
    n = len(q)
    if p.method == "tables":
        strain, passive, slack, lmt, repair = (np.empty((n, len(RC_ELEMENTS))) for _ in range(5))
        for i in range(n):
            table_strain(tables, gh_deg[i], a[i], p.path_model, strain[i], passive[i], slack[i], lmt[i], repair[i])
        outside = ~tables.inside(gh_deg)
        return _channels(q, p, _outside_so_far(ctx, outside), strain, passive, slack, lmt, repair)

    # OpenSim's own l_MT at every frame: the opensim path model, and the reference the repair
    # is reported against.
    # The models are loaded once for the session (windows reuse them).
    own = ctx.state.get("paths") or PathLengths(model_file)
    ctx.state["paths"] = own
    lmt_own = np.empty((n, len(RC_ELEMENTS)))
    if p.girdle == "frame":
        coords = [own.model.getCoordinateSet().get(c) for c in q.names]
        for i, row in enumerate(q.values.tolist()):
            for c, v in zip(coords, row):
                c.setValue(own.state, v, False)
            own.model.realizePosition(own.state)
            lmt_own[i] = [m.getLength(own.state) for m in own.paths]
    else:
        lmt_own[:] = own(gh_deg)
    outside = ~tables.inside(gh_deg)
    lmt = lmt_own
    if p.path_model == "repaired":
        # The repair has no data beyond the grid: there the path is OpenSim's own.
        lmt = np.where(outside[:, None], lmt_own, tables.lengths(gh_deg, "repaired"))

    sliders = ctx.state.get("sliders") or model.load_rotator_cuff_sliders(model_file, ctx.meta.get("model_sha256"))
    ctx.state["sliders"] = sliders
    raw = np.full((n, len(RC_ELEMENTS)), np.nan)
    raw_passive = np.empty((n, len(RC_ELEMENTS)))
    floor = np.full(len(RC_ELEMENTS), MIN_ACTIVATION)

    for i in range(n):
        raw_passive[i] = equilibrium_strain(sliders, lmt[i], floor)
        if np.isfinite(a[i]).all():
            raw[i] = equilibrium_strain(sliders, lmt[i], a[i])
        if i % 200 == 0 or i == n - 1:
            ctx.progress(i + 1, n)
    strain = np.where(np.isnan(raw), np.nan, np.maximum(raw, 0.0))
    slack = np.where(np.isnan(raw), np.nan, (raw < 0).astype(float))
    return _channels(q, p, _outside_so_far(ctx, outside), strain, np.maximum(raw_passive, 0.0), slack, lmt,
                     (lmt - lmt_own) * 1000.0)


def _outside_so_far(ctx: StageContext, outside: np.ndarray) -> int:
    """Frames off the grid up to this window's end (the last window's count is the session's)."""
    ctx.state["outside"] = ctx.state.get("outside", 0) + int(outside.sum())
    return ctx.state["outside"]


def table_strain(tables, gh_deg: np.ndarray, activation: np.ndarray, path_model: str, strain: np.ndarray,
                 passive: np.ndarray | None, slack: np.ndarray, lmt: np.ndarray, repair: np.ndarray | None) -> None:
    """One frame from the strain tables (``method="tables"``; live mode calls this per frame):
    l_MT from the path model's spline at the pose (the grid's edge value beyond it), strain by
    the table's bilinear interpolation at that l_MT and the activation (the frame's own
    equilibrium to within 0.003 percentage points, measured), into the given rows. A table
    strain of 0 is a slack tendon (the table holds max(strain, 0)). ``passive`` and ``repair``
    may be None when not wanted (live mode records neither)."""
    lmt[:] = tables.lengths(gh_deg[None, :], path_model)[0]
    if repair is not None:
        own = lmt if path_model == "opensim" else tables.lengths(gh_deg[None, :], "opensim")[0]
        repair[:] = (lmt - own) * 1000.0
    if passive is not None:
        passive[:] = tables.strain_of(ELEMENT_INDEX, lmt, FLOOR)
    if np.isfinite(activation).all():
        strain[:] = tables.strain_of(ELEMENT_INDEX, lmt, activation)
        slack[:] = strain <= 0.0
    else:
        strain[:] = np.nan
        slack[:] = np.nan


ELEMENT_INDEX = np.arange(len(RC_ELEMENTS))
FLOOR = np.full(len(RC_ELEMENTS), MIN_ACTIVATION)


def _channels(q: Channel, p: Params, outside: int, strain, passive, slack, lmt, repair) -> dict[str, Channel]:
    t = q.log_time_ns
    common = {"sample_rate_hz": q.attrs.get("sample_rate_hz", ""), "path_model": p.path_model, "girdle": p.girdle,
              "method": p.method, "frames_outside_grid": str(outside)}
    return {
        STRAIN: Channel(STRAIN, "pipeline.TendonStrain", RC_ELEMENTS, "%", t, strain,
                        {**common, "description": "tendon strain at the frame's activation (0 where slack)"}),
        PASSIVE: Channel(PASSIVE, "pipeline.TendonStrain", RC_ELEMENTS, "%", t, passive,
                         {**common, "description": f"tendon strain at the minimum activation {MIN_ACTIVATION}"}),
        SLACK: Channel(SLACK, "pipeline.ElementFlags", RC_ELEMENTS, "flag", t, slack,
                       {**common, "description": "1 where the tendon is shorter than its slack length (strain shown as 0)"}),
        LENGTH: Channel(LENGTH, "pipeline.MusculotendonLength", RC_ELEMENTS, "m", t, lmt,
                        {**common, "description": "musculotendon length of the path model used"}),
        REPAIR: Channel(REPAIR, "pipeline.MusculotendonLength", RC_ELEMENTS, "mm", t, repair,
                        {**common, "description": "path model's l_MT minus OpenSim's own wrapped path at the frame "
                                                  "(non-zero where the wrap repair is in use)"}),
    }


STAGE = Stage(
    name="strain",
    reads=(Q, ACTIVATION),
    writes=(STRAIN, PASSIVE, SLACK, LENGTH, REPAIR),
    resources=("strain_tables",),
    params=Params(),
    run=run,
    description="rotator-cuff tendon strain per frame (OpenSim's compliant-tendon equilibrium at the frame's l_MT and activation)",
    windows=Windows(seconds=60.0),  # each frame on its own
)
