"""Stage ``maps``: the active strain map for each frame.

A thin adapter: the frames' pose, activations and tendon strain in, the kernels of
:mod:`pipeline.kernels.maps` (what a map is, its cadence and the thresholds are described there),
the catalogue's ``/maps/*`` channels out:

- ``/maps/strain``: the 9 maps (8 elements + ``max``), quantised to ``quantum_pct`` and written at
  ``cadence_hz`` maps a second;
- ``/maps/unsafe``: at the same instants, per pose a bit mask of the elements whose strain there
  is above their threshold;
- ``/maps/pose``: every frame, where it sits on its map (angles, layer, map value at the pose);
- ``/maps/threshold_crossings``: an event whenever an element's own strain (``/strain/tendon_strain``)
  rises above or falls below its threshold.

The strain tables are the runner's ``strain_tables`` resource, the thresholds the patient's
safety profile (the ``safety`` resource, :mod:`pipeline.safety`). In windows, the map cadence and
the crossings' state continue from the window before.
"""

from __future__ import annotations

import json

import numpy as np

from pipeline import catalogue
from pipeline.store.channel import Channel
from pipeline.errors import PipelineError
from pipeline.kernels.maps import CrossingTracker, Params, check, crossings, map_frames, map_layer, pose_rows
from pipeline.kernels.tables import MIN_ACTIVATION
from pipeline.models.strain_tables import GH_COORDINATES
from pipeline.runner.live_step import RECORDER, Live, LiveBatch, LiveChannel, LiveContext, Messages, Step
from pipeline.runner.stage import Stage, StageContext, Windows

__all__ = ["Params", "STAGE", "run"]

RC_ELEMENTS = catalogue.RC_ELEMENTS
OUTPUTS = (catalogue.MAP_STRAIN, catalogue.MAP_UNSAFE, catalogue.MAP_POSE, catalogue.THRESHOLD_CROSSINGS)
Q, ACTIVATION, TENDON_STRAIN = catalogue.Q.topic, catalogue.ACTIVATION.topic, catalogue.TENDON_STRAIN.topic
MAP_STRAIN, MAP_UNSAFE, MAP_POSE, THRESHOLD_CROSSINGS = (s.topic for s in OUTPUTS)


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
    thresholds = np.asarray(ctx.resources["safety"].per_element(), dtype=float)
    t = q.log_time_ns

    # A window of a session: map cadence and crossings continue from the window before.
    origin = None if ctx.window is None else ctx.window.origin_ns / 1e9
    frames, ctx.state["period"] = map_frames(q.time, p.cadence_hz, origin, ctx.state.get("period"))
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
            **common, **axes, "quantum": repr(p.quantum_pct), "cadence_hz": repr(p.cadence_hz),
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


# --- live: in the recorder, a batch of frames at a time ------------------------------------------------

class LiveMaps(Step):
    """Each frame on its strain map (:func:`~pipeline.kernels.maps.pose_rows`), the maps drawn
    at ``cadence_hz`` from the session's first frame (:func:`~pipeline.kernels.maps.map_frames`,
    :func:`~pipeline.kernels.maps.map_layer`) with the latest solved activations (a skipped frame
    shows those), and threshold crossings (:class:`~pipeline.kernels.maps.CrossingTracker`): the
    stage's own functions, run in the recorder process on the frames as they come."""

    def __init__(self, ctx: LiveContext, p: Params):
        self.p = p
        self.tables = ctx.resource("strain_tables")
        self.path_model = ctx.attrs(catalogue.TENDON_STRAIN.topic).get("path_model", "repaired")
        self.gh_cols = [ctx.names(Q).index(c) for c in GH_COORDINATES]
        self.rc = [ctx.names(ACTIVATION).index(n) for n in RC_ELEMENTS]
        self.thresholds = np.asarray(ctx.resource("safety").per_element(), dtype=float)
        self.crossings = CrossingTracker(self.thresholds)
        self.origin_s: float | None = None
        self.last_period: int | None = None
        self.latest_activation = np.full(len(RC_ELEMENTS), MIN_ACTIVATION)
        shape = (len(catalogue.MAP_LAYERS), len(self.tables.pe), len(self.tables.se))
        self.maps = np.empty(shape, dtype=np.float32)
        self.unsafe = np.empty((1,) + shape[1:])

    def warm_up(self) -> None:
        # Their first-time work (tens of ms) done at the stream's first frames kept the recorder's
        # core busy while the stream began, and the first 0.5 s of 200 Hz frames took twice as long.
        n = len(RC_ELEMENTS)
        map_layer(self.tables, 0.0, np.full(n, 0.1), self.path_model, self.thresholds, np.empty_like(self.maps),
                  np.empty_like(self.unsafe[0]))
        pose_rows(self.tables, self.path_model, np.array([[0.0, 45.0, 0.0]]), np.full((1, n), 0.1), np.zeros((1, n)),
                  self.thresholds)

    def __call__(self, batch: LiveBatch) -> Messages:
        t_ns, v = batch.log_time_ns, batch.values
        gh_deg = np.degrees(v[Q][:, self.gh_cols])
        act = v[ACTIVATION][:, self.rc]
        strain = v[TENDON_STRAIN]
        events_t, events = [], []
        for i, row in enumerate(strain):
            for event in self.crossings.update(row):
                events_t.append(t_ns[i])
                events.append(event)
        pose = pose_rows(self.tables, self.path_model, gh_deg, act, strain, self.thresholds)
        t_s = t_ns / 1e9
        if self.origin_s is None and len(t_s):
            self.origin_s = float(t_s[0])
        mapped, self.last_period = map_frames(t_s, self.p.cadence_hz, self.origin_s, self.last_period)
        has_map = np.zeros(len(t_s), dtype=bool)
        has_map[mapped] = True
        maps, unsafe = [], []
        for i in range(len(t_s)):
            if np.isfinite(act[i]).all():
                self.latest_activation = act[i]
            if has_map[i]:
                map_layer(self.tables, gh_deg[i, 2], self.latest_activation, self.path_model, self.thresholds,
                          self.maps, self.unsafe[0])
                maps.append(self.maps.astype(np.float64))
                unsafe.append(self.unsafe.copy())
        grid = self.maps.shape
        map_t = t_ns[has_map]
        return {
            MAP_POSE: (t_ns, pose),
            MAP_STRAIN: (map_t, np.array(maps) if maps else np.empty((0,) + grid)),
            MAP_UNSAFE: (map_t, np.array(unsafe) if unsafe else np.empty((0, 1) + grid[1:])),
            THRESHOLD_CROSSINGS: (np.array(events_t, dtype=np.int64), np.array(events, dtype=float).reshape(-1, 4)),
        }


def _live_channels(ctx: LiveContext, p: Params, rate_hz: float) -> list[LiveChannel]:
    tables = ctx.resource("strain_tables")
    common = {"path_model": ctx.attrs(catalogue.TENDON_STRAIN.topic).get("path_model", "repaired"),
              "threshold_pct": json.dumps(list(ctx.resource("safety").per_element())),
              "elements": json.dumps(list(RC_ELEMENTS))}
    axes = {"plane_elv_deg": json.dumps(tables.pe.tolist()), "shoulder_elv_deg": json.dumps(tables.se.tolist())}
    grid = (len(tables.pe), len(tables.se))
    return [LiveChannel(catalogue.MAP_POSE, common),
            LiveChannel(catalogue.MAP_STRAIN, {**common, **axes, "quantum": repr(p.quantum_pct),
                                               "cadence_hz": repr(p.cadence_hz)}, grid_shape=grid),
            LiveChannel(catalogue.MAP_UNSAFE, {**common, **axes, "quantum": "1", "bits": json.dumps(list(RC_ELEMENTS))},
                        grid_shape=grid),
            LiveChannel(catalogue.THRESHOLD_CROSSINGS, common)]


STAGE = Stage(
    name="maps",
    reads=(catalogue.Q.topic, catalogue.ACTIVATION.topic, catalogue.TENDON_STRAIN.topic),
    writes=tuple(spec.topic for spec in OUTPUTS),
    resources=("strain_tables", "safety"),
    params=Params(),
    run=run,
    windows=Windows(seconds=30.0),  # each frame (and map) on its own; the cadence counts from the session's start
    description="active strain maps per frame (8 elements and their max), current pose, threshold crossings",
    live=Live(build=LiveMaps, channels=_live_channels, process=RECORDER, needs=check),
)
