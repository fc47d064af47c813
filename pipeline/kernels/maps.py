"""The active strain map of each frame (docs/method/strain.md, "Strain maps"): kernels
shared by the ``maps`` stage and live mode.

A map is a plane of elevation x shoulder elevation layer of the strain tables at the grid's axial
rotation nearest the frame's and at each element's current activation: one per rotator-cuff
element and their maximum (:data:`pipeline.catalogue.MAP_LAYERS`). The maps follow the strain
stage's path model, so the map's value at the frame's pose is the strain stage's value there (up
to the grid's interpolation).

- :func:`map_frames`: which frames get a map (the cadence, ``cadence_hz``, maps per second of
  recording time, not the frames' rate: a viewer shows 20-30 maps a second; the numbers stay at
  the frame rate);
- :func:`map_layer`: one frame's maps and the bit mask of the elements over their threshold;
- :func:`pose_rows`: every frame on its map (``/maps/pose``);
- :class:`CrossingTracker`: an event whenever an element's own strain rises above or falls
  below its threshold.

Thresholds (one per element in the order of the strain channel) are the patient's safety
profile's (:mod:`pipeline.safety`); they come in as an argument. Its default, 5 % for every
element: the thesis sets none; 5 % is above the passive strain of most of the range (which
reaches 5.5 % only at the ends of it) and well below reported rotator-cuff tendon failure
strains, so crossings mark effortful poses rather than every pose. A clinician sets their own.
No I/O: the strain tables come in as an argument.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from pipeline.catalogue import RC_ELEMENTS
from pipeline.errors import ParameterError
from pipeline.kernels.tables import MIN_ACTIVATION, StrainTables

@dataclass(frozen=True)
class Params:
    # maps per second of recording time (0: every frame); was rate_hz, which is the frames' rate
    # everywhere else (--set maps.rate_hz is still taken, with a warning)
    cadence_hz: float = field(default=20.0, metadata={"minimum": 0, "maximum": 1000.0, "renamed_from": "rate_hz"})
    # storage step of map values: below 1e-6 % the stored integers overflow
    quantum_pct: float = field(default=0.001, metadata={"minimum": 1e-6, "maximum": 1.0})


def check(p: Params) -> None:
    """A one-line error for parameters the maps cannot use."""
    if p.quantum_pct <= 0:
        raise ParameterError("quantum_pct", "must be positive", p.quantum_pct)


def map_frames(t_s: np.ndarray, cadence_hz: float, origin_s: float | None = None,
               last_period: int | None = None) -> tuple[np.ndarray, int | None]:
    """Indices of the frames that get a map: the first frame of every 1/cadence_hz period counted
    from ``origin_s`` (default the first frame), and the period of the last frame. A window of
    a session passes the session's origin and the period its previous window ended in."""
    if cadence_hz <= 0 or len(t_s) == 0:
        return np.arange(len(t_s)), last_period
    origin = t_s[0] if origin_s is None else origin_s
    period = np.floor((t_s - origin) * cadence_hz + 1e-9).astype(np.int64)
    first = last_period is None or period[0] > last_period
    return np.nonzero(np.r_[first, np.diff(period) > 0])[0], int(period[-1])


def value_at_pose(tables: StrainTables, path_model: str, gh_deg: np.ndarray, activation: np.ndarray) -> np.ndarray:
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


def crossings(t_ns: np.ndarray, strain: np.ndarray, thresholds: np.ndarray,
              tracker: CrossingTracker | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(times, rows) of threshold crossings: rows of element, direction, strain, threshold
    (``tracker``: continue from an earlier part of the session)."""
    tracker = tracker or CrossingTracker(thresholds)
    times, rows = [], []
    for i, row in enumerate(strain):
        for event in tracker.update(row):
            times.append(t_ns[i])
            rows.append(event)
    return np.array(times, dtype=np.int64), np.array(rows, dtype=float).reshape(-1, 4)


def map_layer(tables: StrainTables, ar_deg: float, activation: np.ndarray, path_model: str, thresholds: np.ndarray,
              maps: np.ndarray, unsafe: np.ndarray) -> None:
    """One frame's maps (9, n_pe, n_se) and unsafe bit mask (n_pe, n_se), into the given arrays
    (a frame without activations shows the passive map)."""
    a = np.where(np.isfinite(activation), activation, MIN_ACTIVATION)
    tables.layer(ar_deg, a, path_model, out=maps)
    bits = (1 << np.arange(len(RC_ELEMENTS)))[:, None, None]
    unsafe[...] = ((maps[:-1] > thresholds[:, None, None]) * bits).sum(axis=0)


def pose_rows(tables: StrainTables, path_model: str, gh_deg: np.ndarray, activation: np.ndarray, current: np.ndarray,
              thresholds: np.ndarray) -> np.ndarray:
    """Frames (n) on their maps: the ``/maps/pose`` values (:data:`pipeline.catalogue.MAP_POSE_NAMES`) of each."""
    layer_ar = tables.ar[np.abs(tables.ar[None, :] - gh_deg[:, 2:3]).argmin(axis=1)]
    at_pose = value_at_pose(tables, path_model, gh_deg, activation)
    current_max = np.where(np.isfinite(current).all(axis=1), np.nanmax(np.nan_to_num(current, nan=-1.0), axis=1), np.nan)
    over_now = np.where(np.isfinite(current), current > thresholds, False).any(axis=1).astype(float)
    return np.column_stack([gh_deg, layer_ar, at_pose, current_max, over_now, (~tables.inside(gh_deg)).astype(float)])
