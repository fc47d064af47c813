"""Stage ``maps``: the active strain map for each frame (../shared/docs/rmr-method.md, "Strain maps").

A map is a plane of elevation x shoulder elevation layer of the strain tables at the grid's axial
rotation nearest the frame's and at each element's current activation: one per rotator-cuff
element and their maximum. The maps follow the strain stage's path model, so the map's value at
the frame's pose is the strain stage's value there (up to the grid's interpolation).

Outputs:

- ``/maps/strain``: the 9 maps (8 elements + ``max``), quantised to ``quantum_pct`` and written at
  ``rate_hz`` (a viewer shows 20-30 maps a second; the numbers stay at the frame rate);
- ``/maps/unsafe``: at the same instants, per pose a bit mask of the elements whose strain there
  is above their threshold;
- ``/maps/pose``: every frame, where it sits on its map (angles, layer, map value at the pose);
- ``/maps/threshold_crossings``: an event whenever an element's own strain (``/strain/tendon_strain``)
  rises above or falls below its threshold.

Thresholds (``threshold_pct``, one per element in the order of the strain channel) default to 5 %
for every element: the thesis sets none; 5 % is above the passive strain of most of the range
(which reaches 5.5 % only at the ends of it) and well below reported rotator-cuff tendon failure
strains, so crossings mark effortful poses rather than every pose. A clinician sets their own.
"""

from __future__ import annotations

import json
from dataclasses import dataclass

import numpy as np

from pipeline.channel import Channel
from pipeline.errors import PipelineError
from pipeline.stage import Stage, StageContext, Windows
from pipeline.strain_tables import GH_COORDINATES, MIN_ACTIVATION, RC_ELEMENTS

Q = "/kinematics/q"
ACTIVATION = "/rmr/activation"
STRAIN = "/strain/tendon_strain"
MAPS = "/maps/strain"
UNSAFE = "/maps/unsafe"
POSE = "/maps/pose"
CROSSINGS = "/maps/threshold_crossings"
MAP_NAMES = RC_ELEMENTS + ("max",)


@dataclass(frozen=True)
class Params:
    rate_hz: float = 20.0  # maps per second of recording time (0: every frame)
    quantum_pct: float = 0.001  # storage step of map values
    threshold_pct: tuple[float, ...] = (5.0,) * len(RC_ELEMENTS)


def map_frames(t_s: np.ndarray, rate_hz: float, origin_s: float | None = None,
               last_period: int | None = None) -> tuple[np.ndarray, int | None]:
    """Indices of the frames that get a map: the first frame of every 1/rate_hz period counted
    from ``origin_s`` (default the first frame), and the period of the last frame. A window of
    a session passes the session's origin and the period its previous window ended in."""
    if rate_hz <= 0 or len(t_s) == 0:
        return np.arange(len(t_s)), last_period
    origin = t_s[0] if origin_s is None else origin_s
    period = np.floor((t_s - origin) * rate_hz + 1e-9).astype(np.int64)
    first = last_period is None or period[0] > last_period
    return np.nonzero(np.r_[first, np.diff(period) > 0])[0], int(period[-1])


def value_at_pose(tables, path_model: str, gh_deg: np.ndarray, activation: np.ndarray) -> np.ndarray:
    """The max map's value (%) at each frame's (PE, SE) on its layer: bilinear between the four
    surrounding nodes of the max over the elements, as the map shows it."""
    n = len(gh_deg)
    nodes = tables.nodes(path_model)
    k = np.abs(tables.ar[None, :] - gh_deg[:, 2:3]).argmin(axis=1)
    fi = np.clip((gh_deg[:, 0] - tables.pe[0]) / (tables.pe[1] - tables.pe[0]), 0, len(tables.pe) - 1.000001)
    fj = np.clip((gh_deg[:, 1] - tables.se[0]) / (tables.se[1] - tables.se[0]), 0, len(tables.se) - 1.000001)
    i0, j0 = fi.astype(int), fj.astype(int)
    wi, wj = fi - i0, fj - j0
    out = np.zeros(n)
    a = np.where(np.isfinite(activation), activation, np.nan)
    elements = np.arange(len(RC_ELEMENTS))[None, :]
    for di, dj, w in ((0, 0, (1 - wi) * (1 - wj)), (1, 0, wi * (1 - wj)), (0, 1, (1 - wi) * wj), (1, 1, wi * wj)):
        lmt = nodes[i0 + di, j0 + dj, k]  # (n, 8)
        corner = tables.strain_of(elements, lmt, np.nan_to_num(a, nan=MIN_ACTIVATION)).max(axis=1)
        out += w * corner
    out[~np.isfinite(activation).all(axis=1)] = np.nan
    return out


class CrossingTracker:
    """Threshold crossings of each element's strain, frame after frame (offline and live)."""

    def __init__(self, thresholds: np.ndarray):
        self.thresholds = np.asarray(thresholds, dtype=float)
        self.state = np.zeros(len(self.thresholds), dtype=bool)

    def update(self, row: np.ndarray) -> list[tuple[int, float, float, float]]:
        """Rows (element, direction, strain, threshold) of the crossings at this frame; an
        unknown strain (NaN) keeps the element's state."""
        known = np.isfinite(row)
        over = np.where(known, row > self.thresholds, self.state)
        events = [(int(e), 1.0 if over[e] else -1.0, float(row[e]), float(self.thresholds[e]))
                  for e in np.nonzero(over != self.state)[0]]
        self.state = over
        return events


def crossings(t_ns: np.ndarray, strain: np.ndarray, thresholds: np.ndarray, tracker: CrossingTracker | None = None):
    """(times, rows) of threshold crossings: rows of element, direction, strain, threshold
    (``tracker``: continue from an earlier part of the session)."""
    tracker = tracker or CrossingTracker(thresholds)
    times, rows = [], []
    for i, row in enumerate(strain):
        for event in tracker.update(row):
            times.append(t_ns[i])
            rows.append(event)
    return np.array(times, dtype=np.int64), np.array(rows, dtype=float).reshape(-1, 4)


def map_layer(tables, ar_deg: float, activation: np.ndarray, path_model: str, thresholds: np.ndarray,
              maps: np.ndarray, unsafe: np.ndarray) -> None:
    """One frame's maps (9, n_pe, n_se) and unsafe bit mask (n_pe, n_se), into the given arrays
    (a frame without activations shows the passive map)."""
    a = np.where(np.isfinite(activation), activation, MIN_ACTIVATION)
    tables.layer(ar_deg, a, path_model, out=maps)
    bits = (1 << np.arange(len(RC_ELEMENTS)))[:, None, None]
    unsafe[...] = ((maps[:-1] > thresholds[:, None, None]) * bits).sum(axis=0)


POSE_NAMES = ("plane_elv", "shoulder_elv", "axial_rot", "map_axial_rot", "map_strain_max", "strain_max",
              "over_threshold", "outside_grid")
POSE_UNITS = ("deg", "deg", "deg", "deg", "%", "%", "flag", "flag")


def pose_rows(tables, path_model: str, gh_deg: np.ndarray, activation: np.ndarray, current: np.ndarray,
              thresholds: np.ndarray) -> np.ndarray:
    """Frames (n) on their maps: the ``/maps/pose`` values (POSE_NAMES) of each."""
    layer_ar = tables.ar[np.abs(tables.ar[None, :] - gh_deg[:, 2:3]).argmin(axis=1)]
    at_pose = value_at_pose(tables, path_model, gh_deg, activation)
    current_max = np.where(np.isfinite(current).all(axis=1), np.nanmax(np.nan_to_num(current, nan=-1.0), axis=1), np.nan)
    over_now = np.where(np.isfinite(current), current > thresholds, False).any(axis=1).astype(float)
    return np.column_stack([gh_deg, layer_ar, at_pose, current_max, over_now, (~tables.inside(gh_deg)).astype(float)])


def run(ctx: StageContext, p: Params) -> dict[str, Channel]:
    if len(p.threshold_pct) != len(RC_ELEMENTS):
        raise PipelineError(f"option --set maps.threshold_pct: expected {len(RC_ELEMENTS)} values "
                            f"({', '.join(RC_ELEMENTS)}), got {len(p.threshold_pct)}")
    if p.quantum_pct <= 0:
        raise PipelineError("option --set maps.quantum_pct: must be positive")
    q, act, strain_ch = ctx.channels[Q], ctx.channels[ACTIVATION], ctx.channels[STRAIN]
    tables = ctx.resources["strain_tables"]
    path_model = strain_ch.attrs.get("path_model", "repaired")
    if strain_ch.names != RC_ELEMENTS:
        raise PipelineError(f"channel {STRAIN}: elements {list(strain_ch.names)} differ from {list(RC_ELEMENTS)}")
    gh_deg = np.degrees(q.values[:, [q.names.index(c) for c in GH_COORDINATES]])
    a = act.values[:, [act.names.index(n) for n in RC_ELEMENTS]]
    thresholds = np.asarray(p.threshold_pct, dtype=float)
    t = q.log_time_ns

    # A window of a session: map cadence and crossings continue from the window before.
    origin = None if ctx.window is None else ctx.window.origin_ns / 1e9
    frames, ctx.state["period"] = map_frames(q.time, p.rate_hz, origin, ctx.state.get("period"))
    maps = np.empty((len(frames), len(MAP_NAMES), len(tables.pe), len(tables.se)), dtype=np.float32)
    unsafe = np.empty((len(frames), 1, len(tables.pe), len(tables.se)), dtype=np.float64)
    for m, i in enumerate(frames):
        map_layer(tables, gh_deg[i, 2], a[i], path_model, thresholds, maps[m], unsafe[m, 0])
        if m % 20 == 0 or m == len(frames) - 1:
            ctx.progress(m + 1, len(frames))
    maps_f = maps.astype(np.float64)
    current = strain_ch.values
    pose = pose_rows(tables, path_model, gh_deg, a, current, thresholds)
    tracker = ctx.state.setdefault("tracker", CrossingTracker(thresholds))
    ev_t, ev = crossings(t, current, thresholds, tracker)
    axes = {"plane_elv_deg": json.dumps(tables.pe.tolist()), "shoulder_elv_deg": json.dumps(tables.se.tolist())}
    common = {"path_model": path_model, "threshold_pct": json.dumps(thresholds.tolist()),
              "elements": json.dumps(list(RC_ELEMENTS))}
    return {
        MAPS: Channel(MAPS, "pipeline.StrainMap", MAP_NAMES, "%", t[frames], maps_f,
                      {**common, **axes, "quantum": repr(p.quantum_pct), "rate_hz": repr(p.rate_hz),
                       "description": "active strain maps (rows plane_elv, columns shoulder_elv) at the frame's "
                                      "axial-rotation layer (see /maps/pose) and activations"}),
        UNSAFE: Channel(UNSAFE, "pipeline.PoseMask", ("over_threshold",), "bitmask", t[frames], unsafe,
                        {**common, **axes, "quantum": "1", "bits": json.dumps(list(RC_ELEMENTS)),
                         "description": "per pose, bit e set where element e's strain is above its threshold"}),
        POSE: Channel(POSE, "pipeline.MapPose", POSE_NAMES, POSE_UNITS, t, pose,
                      {**common, "description": "the frame on its map: angles, layer shown, max map value at the pose, "
                                                "max tendon strain of the frame"}),
        CROSSINGS: Channel(CROSSINGS, "pipeline.ThresholdCrossings", ("element", "direction", "strain", "threshold"),
                           ("index", "sign", "%", "%"), ev_t, ev,
                           {**common, "description": "an element's tendon strain crossing its threshold"}),
    }


STAGE = Stage(
    name="maps",
    reads=(Q, ACTIVATION, STRAIN),
    writes=(MAPS, UNSAFE, POSE, CROSSINGS),
    resources=("strain_tables",),
    params=Params(),
    run=run,
    windows=Windows(seconds=30.0),  # each frame (and map) on its own; the cadence counts from the session's start
    description="active strain maps per frame (8 elements and their max), current pose, threshold crossings",
)
