"""Stage ``strain``: rotator-cuff tendon strain per frame.

A thin adapter: the frames' pose and activations in, the kernels of :mod:`pipeline.kernels.strain`
(the method, the path models and the parameters are described there), the catalogue's
``/strain/*`` channels out. The runner provides the strain model (OpenSim's own paths), the
rotator-cuff sliders (OpenSim's equilibrium) and the strain tables (the repaired paths, the
grid, and the ``tables`` method) as resources.
"""

from __future__ import annotations

import functools

import numpy as np

from pipeline import catalogue
from pipeline.store.channel import Channel
from pipeline.errors import OptionError, PipelineError
from pipeline.kernels.strain import FrameStrains, Params, check, equilibrium_frames, frame_girdle_lengths, \
    table_frames, table_strain
from pipeline.runner.live_step import Live, LiveChannel, LiveContext, LiveFrame, Step
from pipeline.runner.stage import Stage, StageContext, Windows
from pipeline.kernels.tables import MIN_ACTIVATION
from pipeline.models.strain_tables import GH_COORDINATES, PathLengths, equilibrium_strain

__all__ = ["Params", "STAGE", "run"]

RC_ELEMENTS = catalogue.RC_ELEMENTS
OUTPUTS = (catalogue.TENDON_STRAIN, catalogue.PASSIVE_STRAIN, catalogue.SLACK, catalogue.MUSCULOTENDON_LENGTH,
           catalogue.PATH_REPAIR)
TENDON_STRAIN = catalogue.TENDON_STRAIN.topic


def run(ctx: StageContext, p: Params) -> dict[str, Channel]:
    check(p)
    q, act = ctx.channels[catalogue.Q.topic], ctx.channels[catalogue.ACTIVATION.topic]
    tables = ctx.resources["strain_tables"]
    missing = [n for n in RC_ELEMENTS if n not in act.names]
    if missing:
        raise PipelineError(f"channel {catalogue.ACTIVATION.topic}: has no activation of {missing[0]}")
    if len(act) != len(q) or not np.array_equal(act.log_time_ns, q.log_time_ns):
        raise PipelineError(f"channel {catalogue.ACTIVATION.topic}: frame times differ from {catalogue.Q.topic}'s")
    gh_deg = np.degrees(q.values[:, [q.names.index(c) for c in GH_COORDINATES]])
    a = act.values[:, [act.names.index(n) for n in RC_ELEMENTS]]
    outside = ~tables.inside(gh_deg)
    if p.method == "tables":
        frames = table_frames(tables, gh_deg, a, p.path_model)
    else:
        # OpenSim's own paths, on the strain model with a state of their own, kept for the
        # session (windows reuse it).
        paths = ctx.state.get("paths")
        if paths is None:
            strain_model = ctx.resources["strain_model"].model
            paths = ctx.state["paths"] = PathLengths(strain_model.model, strain_model.state)
        lmt_own = frame_girdle_lengths(paths, q.names, q.values) if p.girdle == "frame" else paths(gh_deg)
        sliders = ctx.resources["strain_sliders"].model
        frames = equilibrium_frames(functools.partial(equilibrium_strain, sliders), tables, p.path_model, gh_deg, a,
                                    lmt_own, ctx.progress)
    # Frames off the grid up to this window's end (the last window's count is the session's).
    ctx.state["outside"] = ctx.state.get("outside", 0) + int(outside.sum())
    return _channels(q, p, ctx.state["outside"], frames)


def _channels(q: Channel, p: Params, outside: int, f: FrameStrains) -> dict[str, Channel]:
    t = q.log_time_ns
    common = {"sample_rate_hz": q.attrs.get("sample_rate_hz", ""), "path_model": p.path_model, "girdle": p.girdle,
              "method": p.method, "frames_outside_grid": str(outside)}
    out = [
        catalogue.TENDON_STRAIN.channel(t, f.strain, {
            **common, "description": "tendon strain at the frame's activation (0 where slack)"}),
        catalogue.PASSIVE_STRAIN.channel(t, f.passive, {
            **common, "description": f"tendon strain at the minimum activation {MIN_ACTIVATION}"}),
        catalogue.SLACK.channel(t, f.slack, {
            **common, "description": "1 where the tendon is shorter than its slack length (strain shown as 0)"}),
        catalogue.MUSCULOTENDON_LENGTH.channel(t, f.lmt, {
            **common, "description": "musculotendon length of the path model used"}),
        catalogue.PATH_REPAIR.channel(t, f.repair, {
            **common, "description": "path model's l_MT minus OpenSim's own wrapped path at the frame "
                                     "(non-zero where the wrap repair is in use)"}),
    ]
    return {ch.topic: ch for ch in out}


# --- live: strain from the tables -------------------------------------------------------------------

def _live_needs(p: Params) -> None:
    if p.method != "tables":
        raise OptionError.setting("strain.method", "live mode takes strain from the tables (method=tables)")


class LiveStrain(Step):
    """The frame's tendon strain from the strain tables (:func:`~pipeline.kernels.strain.table_strain`,
    as ``method=tables`` offline) at its pose and solved activations."""

    phases = ("strain",)

    def __init__(self, ctx: LiveContext, p: Params):
        self.p = p
        self.tables = ctx.resource("strain_tables")
        coordinates, actuators = ctx.shared.get("coordinates"), ctx.shared.get("actuators")
        if coordinates is None or actuators is None:
            raise PipelineError("live mode: the strain step needs the kinematics' coordinates and the RMR's muscles")
        self.gh_cols = [coordinates.index(c) for c in GH_COORDINATES]
        self.rc = [actuators.index(n) for n in RC_ELEMENTS]
        self.rows = np.empty((3, len(RC_ELEMENTS)))  # strain, slack, l_MT
        ctx.shared["strain_path_model"] = p.path_model  # what later steps read the tables with
        self.unsolved = np.full(len(RC_ELEMENTS), np.nan)

    def warm_up(self) -> None:
        # The tables' spline coefficients (~0.2 s), before the stream rather than at its first frame.
        rows = self.rows
        table_strain(self.tables, np.array([0.0, 45.0, 0.0]), np.full(len(RC_ELEMENTS), 0.1), self.p.path_model,
                     rows[0], None, rows[1], rows[2], None)

    def __call__(self, frame: LiveFrame) -> None:
        v, rows = frame.values, self.rows
        q = v[catalogue.Q.topic]
        table_strain(self.tables, np.degrees(q[self.gh_cols]), v[catalogue.ACTIVATION.topic][self.rc],
                     self.p.path_model, rows[0], None, rows[1], rows[2], None)
        v[TENDON_STRAIN] = rows[0].copy()
        frame.mark()

    def skip(self, frame: LiveFrame) -> None:
        frame.values[TENDON_STRAIN] = self.unsolved


def _live_channels(ctx: LiveContext, p: Params, rate_hz: float) -> list[LiveChannel]:
    return [LiveChannel(catalogue.TENDON_STRAIN, {"sample_rate_hz": f"{rate_hz:g}", "path_model": p.path_model,
                                                  "girdle": "default", "method": "tables"})]


STAGE = Stage(
    name="strain",
    reads=(catalogue.Q.topic, catalogue.ACTIVATION.topic),
    writes=tuple(spec.topic for spec in OUTPUTS),
    resources=("strain_model", "strain_sliders", "strain_tables"),
    params=Params(),
    run=run,
    description="rotator-cuff tendon strain per frame (OpenSim's compliant-tendon equilibrium at the frame's l_MT and activation)",
    windows=Windows(seconds=60.0),  # each frame on its own
    live=Live(build=LiveStrain, channels=_live_channels, defaults=(("method", "tables"),), needs=_live_needs),
)
