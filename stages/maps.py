"""Stage ``maps``: the active strain map for each frame.

A thin adapter: the frames' pose, activations and tendon strain in, the kernels of
:mod:`pipeline.kernels.maps` (what a map is, its cadence and the thresholds are described there),
the catalogue's ``/maps/*`` channels out:

- ``/maps/strain``: the 9 maps (8 elements + ``max``), quantised to ``quantum_pct`` and written at
  ``rate_hz``;
- ``/maps/unsafe``: at the same instants, per pose a bit mask of the elements whose strain there
  is above their threshold;
- ``/maps/pose``: every frame, where it sits on its map (angles, layer, map value at the pose);
- ``/maps/threshold_crossings``: an event whenever an element's own strain (``/strain/tendon_strain``)
  rises above or falls below its threshold.

The strain tables are the runner's ``strain_tables`` resource. In windows, the map cadence and
the crossings' state continue from the window before.
"""

from __future__ import annotations

import json

import numpy as np

from pipeline import catalogue
from pipeline.store.channel import Channel
from pipeline.errors import PipelineError
from pipeline.kernels.maps import CrossingTracker, Params, check, crossings, map_frames, map_layer, pose_rows
from pipeline.runner.stage import Stage, StageContext, Windows
from pipeline.models.strain_tables import GH_COORDINATES

__all__ = ["Params", "STAGE", "run"]

RC_ELEMENTS = catalogue.RC_ELEMENTS
OUTPUTS = (catalogue.MAP_STRAIN, catalogue.MAP_UNSAFE, catalogue.MAP_POSE, catalogue.THRESHOLD_CROSSINGS)


def run(ctx: StageContext, p: Params) -> dict[str, Channel]:
    check(p)
    q, act = ctx.channels[catalogue.Q.topic], ctx.channels[catalogue.ACTIVATION.topic]
    strain_ch = ctx.channels[catalogue.TENDON_STRAIN.topic]
    tables = ctx.resources["strain_tables"]
    path_model = strain_ch.attrs.get("path_model", "repaired")
    if strain_ch.names != RC_ELEMENTS:
        raise PipelineError(f"channel {catalogue.TENDON_STRAIN.topic}: elements {list(strain_ch.names)} differ from "
                            f"{list(RC_ELEMENTS)}")
    gh_deg = np.degrees(q.values[:, [q.names.index(c) for c in GH_COORDINATES]])
    a = act.values[:, [act.names.index(n) for n in RC_ELEMENTS]]
    thresholds = np.asarray(p.threshold_pct, dtype=float)
    t = q.log_time_ns

    # A window of a session: map cadence and crossings continue from the window before.
    origin = None if ctx.window is None else ctx.window.origin_ns / 1e9
    frames, ctx.state["period"] = map_frames(q.time, p.rate_hz, origin, ctx.state.get("period"))
    maps = np.empty((len(frames), len(catalogue.MAP_LAYERS), len(tables.pe), len(tables.se)), dtype=np.float32)
    unsafe = np.empty((len(frames), 1, len(tables.pe), len(tables.se)), dtype=np.float64)
    for m, i in enumerate(frames):
        map_layer(tables, gh_deg[i, 2], a[i], path_model, thresholds, maps[m], unsafe[m, 0])
        if m % 20 == 0 or m == len(frames) - 1:
            ctx.progress(m + 1, len(frames))
    current = strain_ch.values
    pose = pose_rows(tables, path_model, gh_deg, a, current, thresholds)
    tracker = ctx.state.setdefault("tracker", CrossingTracker(thresholds))
    ev_t, ev = crossings(t, current, thresholds, tracker)
    axes = {"plane_elv_deg": json.dumps(tables.pe.tolist()), "shoulder_elv_deg": json.dumps(tables.se.tolist())}
    common = {"path_model": path_model, "threshold_pct": json.dumps(thresholds.tolist()),
              "elements": json.dumps(list(RC_ELEMENTS))}
    out = [
        catalogue.MAP_STRAIN.channel(t[frames], maps.astype(np.float64), {
            **common, **axes, "quantum": repr(p.quantum_pct), "rate_hz": repr(p.rate_hz),
            "description": "active strain maps (rows plane_elv, columns shoulder_elv) at the frame's "
                           "axial-rotation layer (see /maps/pose) and activations"}),
        catalogue.MAP_UNSAFE.channel(t[frames], unsafe, {
            **common, **axes, "quantum": "1", "bits": json.dumps(list(RC_ELEMENTS)),
            "description": "per pose, bit e set where element e's strain is above its threshold"}),
        catalogue.MAP_POSE.channel(t, pose, {
            **common, "description": "the frame on its map: angles, layer shown, max map value at the pose, "
                                     "max tendon strain of the frame"}),
        catalogue.THRESHOLD_CROSSINGS.channel(ev_t, ev, {
            **common, "description": "an element's tendon strain crossing its threshold"}),
    ]
    return {ch.topic: ch for ch in out}


STAGE = Stage(
    name="maps",
    reads=(catalogue.Q.topic, catalogue.ACTIVATION.topic, catalogue.TENDON_STRAIN.topic),
    writes=tuple(spec.topic for spec in OUTPUTS),
    resources=("strain_tables",),
    params=Params(),
    run=run,
    windows=Windows(seconds=30.0),  # each frame (and map) on its own; the cadence counts from the session's start
    description="active strain maps per frame (8 elements and their max), current pose, threshold crossings",
)
