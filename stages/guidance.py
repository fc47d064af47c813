"""Stage ``guidance``: per frame, how near each rotator-cuff tendon is to its threshold, how soon
the movement would take it there, the way back on the active map, and a restoring force.

A thin adapter: the frames' pose and velocity, activations and tendon strain in, the kernel of
:mod:`pipeline.kernels.guidance` (the maths and the parameters are described there) against the
patient's safety profile (the ``safety`` resource), the catalogue's ``/guidance/*`` channels out. Offline it steps the kernel through a recording's
frames (windows continue the force from the window before); live, the same kernel steps through
the stream's frames in the frame loop, after the strain.
"""

from __future__ import annotations

import dataclasses
import json
from typing import Any, Callable

import numpy as np

from pipeline import catalogue
from pipeline.errors import PipelineError
from pipeline.kernels.guidance import FrameGuidance, Guide, Params
from pipeline.models.shoulder import Glenohumeral
from pipeline.models.strain_tables import GH_COORDINATES
from pipeline.runner.live_step import Live, LiveChannel, LiveContext, LiveFrame, Step
from pipeline.runner.stage import Stage, StageContext, Windows
from pipeline.safety import Safety, session_max_gap_s
from pipeline.store.channel import Channel

__all__ = ["Params", "STAGE", "run"]

RC_ELEMENTS = catalogue.RC_ELEMENTS
Q, QD, ACTIVATION, TENDON_STRAIN = (catalogue.Q.topic, catalogue.QD.topic, catalogue.ACTIVATION.topic,
                                    catalogue.TENDON_STRAIN.topic)
OUTPUTS = (catalogue.GUIDANCE_MARGIN, catalogue.GUIDANCE_ZONE, catalogue.GUIDANCE_TIME_TO_THRESHOLD,
           catalogue.GUIDANCE_WAY_BACK, catalogue.GUIDANCE_FORCE)
MARGIN, ZONE, TIME_TO_THRESHOLD, WAY_BACK, FORCE = (s.topic for s in OUTPUTS)


def elbow_motion(model: Any) -> Callable[[np.ndarray], np.ndarray]:
    """How the elbow centre moves in the shoulder frame with each glenohumeral angle (m/rad) at
    angles (rad): the model's own joint (:class:`~pipeline.models.shoulder.Glenohumeral`), the
    girdle at its defaults."""
    return Glenohumeral.of(model.model, model.state).elbow_jacobian


def _columns(names: tuple[str, ...], wanted: tuple[str, ...], topic: str) -> list[int]:
    missing = [n for n in wanted if n not in names]
    if missing:
        raise PipelineError(f"channel {topic}: has no {missing[0]}")
    return [names.index(n) for n in wanted]


def _attrs(p: Params, safety: Safety, path_model: str, rate: str) -> dict[str, str]:
    # threshold_pct as the maps write it (JSON): a view reads either
    return {"sample_rate_hz": rate, "path_model": path_model, "threshold_pct": json.dumps(list(safety.per_element())),
            "elements": json.dumps(list(RC_ELEMENTS)), "warning_margin_pp": repr(safety.warning_margin_pp),
            "horizon_s": repr(safety.horizon_s), "max_force_n": repr(safety.max_force_n),
            **{f.name: repr(getattr(p, f.name)) for f in dataclasses.fields(p)}}


def run(ctx: StageContext, p: Params) -> dict[str, Channel]:
    safety = ctx.resources["safety"]
    q, qd = ctx.channels[Q], ctx.channels[QD]
    act, strain = ctx.channels[ACTIVATION], ctx.channels[TENDON_STRAIN]
    for ch in (qd, act, strain):
        if len(ch) != len(q) or not np.array_equal(ch.log_time_ns, q.log_time_ns):
            raise PipelineError(f"channel {ch.topic}: frame times differ from {Q}'s")
    gh = _columns(q.names, GH_COORDINATES, Q)
    ghd = _columns(qd.names, GH_COORDINATES, QD)
    rc = _columns(act.names, RC_ELEMENTS, ACTIVATION)
    _columns(strain.names, RC_ELEMENTS, TENDON_STRAIN)
    path_model = strain.attrs.get("path_model", "repaired")
    guide = ctx.state.get("guide")  # a window of a session: the force goes on from the window before
    if guide is None:
        guide = Guide(ctx.resources["strain_tables"], path_model, elbow_motion(ctx.resources["model"]), p, safety,
                      session_max_gap_s(ctx.meta))
        if ctx.window is not None:
            ctx.state["guide"] = guide
    n = len(q)
    rows = {topic: np.empty((n, len(spec.names or ()))) for topic, spec in zip((MARGIN, ZONE, TIME_TO_THRESHOLD,
                                                                                 WAY_BACK, FORCE), OUTPUTS)}
    gh_deg, ghd_deg = np.degrees(q.values[:, gh]), np.degrees(qd.values[:, ghd])
    a, s, t = act.values[:, rc], strain.values, q.time
    for i in range(n):
        _rows(guide.step(float(t[i]), gh_deg[i], ghd_deg[i], a[i], s[i]), rows, i)
        if i % 500 == 0 or i == n - 1:
            ctx.progress(i + 1, n)
    attrs = _attrs(p, safety, path_model, q.attrs.get("sample_rate_hz", ""))
    return {spec.topic: spec.channel(q.log_time_ns, rows[spec.topic], attrs) for spec in OUTPUTS}


def _rows(out: FrameGuidance, rows: dict[str, np.ndarray], i: int) -> None:
    rows[MARGIN][i], rows[ZONE][i], rows[TIME_TO_THRESHOLD][i] = out.margin, out.zone, out.time_to_threshold
    rows[WAY_BACK][i], rows[FORCE][i] = out.way_back, out.force


# --- live: in the frame loop, after the strain ------------------------------------------------------

class LiveGuidance(Step):
    """The frame's guidance: the stage's :class:`~pipeline.kernels.guidance.Guide`, one frame at a
    time (a skipped frame has no activations: its rows are NaN and the force ramps to zero)."""

    phases = ("guidance",)

    def __init__(self, ctx: LiveContext, p: Params):
        self.p = p
        coordinates, actuators = ctx.shared.get("coordinates"), ctx.shared.get("actuators")
        if coordinates is None or actuators is None:
            raise PipelineError("live mode: the guidance step needs the kinematics' coordinates and the RMR's muscles")
        self.gh = [coordinates.index(c) for c in GH_COORDINATES]
        self.rc = [actuators.index(n) for n in RC_ELEMENTS]
        self.path_model = ctx.shared.get("strain_path_model", "repaired")  # the strain step's
        self.guide = Guide(ctx.resource("strain_tables"), self.path_model, elbow_motion(ctx.resource("model")), p,
                           ctx.resource("safety"), session_max_gap_s(ctx.meta))
        self.no_activation = np.full(len(RC_ELEMENTS), np.nan)

    def warm_up(self) -> None:
        self.guide.step(0.0, np.array([0.0, 45.0, 0.0]), np.zeros(3), np.full(len(RC_ELEMENTS), 0.1),
                        np.zeros(len(RC_ELEMENTS)))
        self.guide.forget()

    def __call__(self, frame: LiveFrame) -> None:
        self._step(frame, frame.values[ACTIVATION][self.rc])

    def skip(self, frame: LiveFrame) -> None:
        self._step(frame, self.no_activation)

    def _step(self, frame: LiveFrame, activation: np.ndarray) -> None:
        v = frame.values
        out = self.guide.step(frame.t_s, np.degrees(v[Q][self.gh]), np.degrees(v[QD][self.gh]), activation,
                              v[TENDON_STRAIN])
        v[MARGIN], v[ZONE], v[TIME_TO_THRESHOLD] = out.margin.copy(), out.zone.copy(), out.time_to_threshold.copy()
        v[WAY_BACK], v[FORCE] = out.way_back.copy(), out.force.copy()
        frame.mark()

    def restart(self) -> None:
        self.guide.restart()

    def forget(self) -> None:
        self.guide.forget()  # the rehearsal's strains are no patient's


def _live_channels(ctx: LiveContext, p: Params, rate_hz: float) -> list[LiveChannel]:
    attrs = _attrs(p, ctx.resource("safety"), ctx.shared.get("strain_path_model", "repaired"), f"{rate_hz:g}")
    # The velocity the guidance predicted along, which live mode otherwise leaves to the offline
    # run: with it the stage replays live's guidance from live's own inputs (pipeline.live.replay).
    info = ctx.resource("model").info
    speeds = LiveChannel(catalogue.QD, {"sample_rate_hz": f"{rate_hz:g}", "filter": "causal"}, info.coordinates,
                         tuple(f"{u}/s" for u in info.coordinate_units()))
    return [speeds, *(LiveChannel(spec, attrs) for spec in OUTPUTS)]


STAGE = Stage(
    name="guidance",
    reads=(Q, QD, ACTIVATION, TENDON_STRAIN),
    writes=tuple(spec.topic for spec in OUTPUTS),
    resources=("model", "strain_tables", "safety"),
    params=Params(),
    run=run,
    description="per frame: each tendon's margin to its threshold, its zone and time to it at the current velocity, "
                "the way back on the active map, a bounded restoring force at the elbow",
    windows=Windows(seconds=60.0),  # frames in order: the force goes on from the frame before
    # Live only when asked for (pipeline live --guide record|advise|wrench): bench guidance measures its cost.
    live=Live(build=LiveGuidance, channels=_live_channels, opt_in=True),
)
