"""Rotator-cuff tendon strain per frame (docs/method/strain.md, "Tendon strain"): kernels
shared by the ``strain`` stage and live mode.

For each frame and each of the eight rotator-cuff elements: the musculotendon length l_MT at the
frame's pose from the path model, then OpenSim's own static equilibrium of the element's
compliant-tendon Millard muscle at that length and the frame's estimated activation (at least
the muscles' minimum of 0.01) splits l_MT into fibre and tendon; strain = (l_T - l_T0) / l_T0.
The passive strain (activation at its minimum) is computed beside it, as the thesis' appendix B
compares them. A tendon shorter than its slack length carries no load: its strain is 0 and the
frame is marked slack.

Path models (parameter ``path_model``): ``repaired`` (default) is the strain tables' path model
with OpenSim's two-wrap artefacts repaired, evaluated at the frame's glenohumeral angles with the
shoulder girdle at the model's default pose, exactly as the strain maps are, so the frame's
strain is the map's value at its pose (beyond the grid, where the repair has no data, the path
is OpenSim's own and the frame counts as outside the grid); ``opensim`` is OpenSim's own wrapped
path, at the girdle's default pose too unless ``girdle=frame`` asks for the frame's measured
scapula and clavicle.

Methods (parameter ``method``): ``equilibrium`` solves OpenSim's equilibrium per frame
(:func:`equilibrium_frames`); ``tables`` reads it from the strain tables (:func:`table_strain`,
live mode's way). No I/O: the models (the strain model's paths, the sliders) and the tables come
in as arguments.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Callable, NamedTuple, Protocol, Sequence

import numpy as np

from pipeline.errors import ParameterError
from pipeline.catalogue import RC_ELEMENTS
from pipeline.kernels.tables import MIN_ACTIVATION, PATH_MODELS, StrainTables

ELEMENT_INDEX = np.arange(len(RC_ELEMENTS))
FLOOR = np.full(len(RC_ELEMENTS), MIN_ACTIVATION)


@dataclass(frozen=True)
class Params:
    path_model: str = field(default="repaired", metadata={"choices": PATH_MODELS})  # "repaired" or "opensim"
    # "default" (the maps' pose) or "frame" (measured scapula/clavicle; opensim paths only)
    girdle: str = field(default="default", metadata={"choices": ("default", "frame")})
    # "equilibrium" (OpenSim's, per frame) or "tables" (the strain tables: live mode's)
    method: str = field(default="equilibrium", metadata={"choices": ("equilibrium", "tables")})


def check(p: Params) -> None:
    """A one-line error for parameters that do not go together."""
    if p.path_model not in PATH_MODELS:
        raise ParameterError("path_model", f"is unknown (one of {', '.join(PATH_MODELS)})", p.path_model)
    if p.girdle not in ("default", "frame"):
        raise ParameterError("girdle", "is unknown (default or frame)", p.girdle)
    if p.method not in ("equilibrium", "tables"):
        raise ParameterError("method", "is unknown (equilibrium or tables)", p.method)
    if p.girdle == "frame" and p.method == "tables":
        raise ParameterError("girdle", "needs method=equilibrium: the tables hold the girdle at its default pose",
                             p.girdle)
    if p.girdle == "frame" and p.path_model != "opensim":
        raise ParameterError("girdle", "needs path_model=opensim: the repaired path model is defined with the girdle "
                                       "at its default pose", p.girdle)


class FrameStrains(NamedTuple):
    """Per frame (n, 8): strain (%, 0 where slack; NaN without activations), passive strain (%),
    slack (flag), the path model's l_MT (m) and its difference from OpenSim's own path (mm)."""

    strain: np.ndarray
    passive: np.ndarray
    slack: np.ndarray
    lmt: np.ndarray
    repair: np.ndarray


def table_strain(tables: StrainTables, gh_deg: np.ndarray, activation: np.ndarray, path_model: str,
                 strain: np.ndarray, passive: np.ndarray | None, slack: np.ndarray, lmt: np.ndarray,
                 repair: np.ndarray | None) -> None:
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


def table_frames(tables: StrainTables, gh_deg: np.ndarray, activation: np.ndarray, path_model: str) -> FrameStrains:
    """Frames (n) by :func:`table_strain`."""
    n = len(gh_deg)
    out = FrameStrains(*(np.empty((n, len(RC_ELEMENTS))) for _ in range(5)))
    for i in range(n):
        table_strain(tables, gh_deg[i], activation[i], path_model, out.strain[i], out.passive[i], out.slack[i],
                     out.lmt[i], out.repair[i])
    return out


class Paths(Protocol):
    """The rotator-cuff elements' paths on a model with a state of their own
    (:class:`pipeline.models.strain_tables.PathLengths`)."""

    model: Any  # opensim.Model
    state: Any  # opensim.State
    paths: list  # the 8 elements' opensim.Muscle, in RC_ELEMENTS order


def frame_girdle_lengths(paths: Paths, names: Sequence[str], q: np.ndarray) -> np.ndarray:
    """OpenSim's l_MT (n, 8) at each frame's whole pose ``q`` (n, coordinates ``names``), the
    measured scapula and clavicle included (``girdle=frame``), on ``paths``' model and state."""
    out = np.empty((len(q), len(RC_ELEMENTS)))
    coords = [paths.model.getCoordinateSet().get(c) for c in names]
    for i, row in enumerate(q.tolist()):
        for c, v in zip(coords, row):
            c.setValue(paths.state, v, False)
        paths.model.realizePosition(paths.state)
        out[i] = [m.getLength(paths.state) for m in paths.paths]
    return out


def equilibrium_frames(equilibrium: Callable[[np.ndarray, np.ndarray], np.ndarray], tables: StrainTables,
                       path_model: str, gh_deg: np.ndarray, activation: np.ndarray, lmt_own: np.ndarray,
                       progress: Callable[[int, int], None] = lambda done, total: None) -> FrameStrains:
    """Frames (n) by OpenSim's ``equilibrium``: the raw strain (%) of the 8 elements at l_MT (8,)
    and activation (8,) (:func:`pipeline.models.strain_tables.equilibrium_strain` on the
    rotator-cuff sliders), at the path model's l_MT, given OpenSim's
    own l_MT ``lmt_own`` (n, 8) at the frames: the ``opensim`` path model, and the reference the
    repair is reported against. The repair has no data beyond the grid: there the path is
    OpenSim's own."""
    n = len(gh_deg)
    lmt = lmt_own
    if path_model == "repaired":
        outside = ~tables.inside(gh_deg)
        lmt = np.where(outside[:, None], lmt_own, tables.lengths(gh_deg, "repaired"))
    raw = np.full((n, len(RC_ELEMENTS)), np.nan)
    raw_passive = np.empty((n, len(RC_ELEMENTS)))
    floor = np.full(len(RC_ELEMENTS), MIN_ACTIVATION)
    for i in range(n):
        raw_passive[i] = equilibrium(lmt[i], floor)
        if np.isfinite(activation[i]).all():
            raw[i] = equilibrium(lmt[i], activation[i])
        if i % 200 == 0 or i == n - 1:
            progress(i + 1, n)
    strain = np.where(np.isnan(raw), np.nan, np.maximum(raw, 0.0))
    slack = np.where(np.isnan(raw), np.nan, (raw < 0).astype(float))
    return FrameStrains(strain, np.maximum(raw_passive, 0.0), slack, lmt, (lmt - lmt_own) * 1000.0)
