"""The strain tables as numbers: the pose grid, the musculotendon lengths at its nodes and the
strain of each rotator-cuff element over (l_MT, activation), with their interpolation.

Pure maths on arrays, which the strain and maps kernels read per frame; how the tables are built
from the model (OpenSim's paths, the repair, the equilibrium solves) and cached is
:mod:`pipeline.models.strain_tables`.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
from scipy import ndimage

from pipeline.catalogue import RC_ELEMENTS
from pipeline.errors import PipelineError

MIN_ACTIVATION = 0.01  # the model muscles' minimum activation: below it strain does not change
PATH_MODELS = ("repaired", "opensim")
TABLE_VERSION = "2"
_TAPS = np.arange(-1, 3)  # a cubic B-spline's four coefficients around a point, from the node below it


@dataclass(frozen=True)
class Grid:
    """Pose grid (deg), the strain table's resolution and the path repair's parameters."""

    plane_elv: tuple[float, float, float] = (-20.0, 160.0, 4.0)  # start, stop (inclusive), step
    shoulder_elv: tuple[float, float, float] = (0.0, 144.0, 4.0)
    axial_rot: tuple[float, float, float] = (-90.0, 98.0, 4.0)
    activation_step: float = 0.005
    lmt_step_m: float = 0.00025  # interpolation error <= 0.005 percentage points (measured)
    lmt_margin_m: float = 0.002
    repair_smoothing: float = 0.1  # weight of the second differences against the data (see repair)
    repair_threshold_m: float = 0.001  # a node this far from the smooth fit is an artefact

    def axis(self, name: str) -> np.ndarray:
        start, stop, step = getattr(self, name)
        return np.arange(start, stop + step / 2, step)

    @property
    def activations(self) -> np.ndarray:
        return np.round(np.arange(0.0, 1.0 + self.activation_step / 2, self.activation_step), 10)

    def digest(self) -> str:
        return hashlib.sha256(json.dumps([TABLE_VERSION, asdict(self)], sort_keys=True).encode()).hexdigest()[:12]


@dataclass
class StrainTables:
    grid: Grid
    pe: np.ndarray  # deg
    se: np.ndarray
    ar: np.ndarray
    lmt: np.ndarray  # (n_pe, n_se, n_ar, 8) m, OpenSim's paths
    lmt_repaired: np.ndarray  # (n_pe, n_se, n_ar, 8) m
    replaced: np.ndarray  # (n_pe, n_se, n_ar, 8) bool: node value is the repair's fill
    lmt_axis: np.ndarray  # (8, n_l) m
    activations: np.ndarray  # (n_a,)
    strain: np.ndarray  # (8, n_l, n_a) %, clamped at 0, float32
    slack_length: np.ndarray  # (8,) m: tendon slack length of each element
    _splines: dict[Any, Any] = field(default_factory=dict, repr=False)

    def nodes(self, path_model: str) -> np.ndarray:
        if path_model == "repaired":
            return self.lmt_repaired
        if path_model == "opensim":
            return self.lmt
        raise PipelineError(f"path model {path_model!r}: expected one of {', '.join(PATH_MODELS)}")

    def _spline(self, path_model: str) -> np.ndarray:
        """Cubic B-spline coefficients of the node lengths along the three pose axes, one row of
        eight elements per node: (n_pe * n_se * n_ar, 8), C order."""
        if path_model not in self._splines:
            c = self.nodes(path_model).astype(np.float64)
            for axis in range(3):
                c = ndimage.spline_filter1d(c, order=3, axis=axis, mode="nearest")
            self._splines[path_model] = np.ascontiguousarray(c.reshape(-1, c.shape[3]))
        return self._splines[path_model]

    def _layers(self, path_model: str) -> np.ndarray:
        """Node lengths as (n_ar, 8, n_pe, n_se), contiguous per layer and element."""
        key = ("layers", path_model)
        if key not in self._splines:
            self._splines[key] = np.ascontiguousarray(self.nodes(path_model).transpose(2, 3, 0, 1), dtype=np.float64)
        return self._splines[key]

    def grid_index(self, gh_deg: np.ndarray) -> np.ndarray:
        """Fractional grid indices (3, n) of poses (n, 3) in degrees (PE, SE, AR)."""
        gh = np.atleast_2d(np.asarray(gh_deg, dtype=np.float64))
        return np.stack([(gh[:, d] - ax[0]) / (ax[1] - ax[0]) for d, ax in enumerate((self.pe, self.se, self.ar))])

    def inside(self, gh_deg: np.ndarray) -> np.ndarray:
        gh = np.atleast_2d(gh_deg)
        return np.all([(gh[:, d] >= ax[0] - 1e-9) & (gh[:, d] <= ax[-1] + 1e-9)
                       for d, ax in enumerate((self.pe, self.se, self.ar))], axis=0)

    def lengths(self, gh_deg: np.ndarray, path_model: str = "repaired") -> np.ndarray:
        """l_MT (m) of the 8 elements at poses (n, 3) in degrees: the cubic B-spline through the
        path model's node values (exact at nodes; beyond the grid it goes on with the edge nodes'
        coefficients, constant from one node step out: near the edge value, not equal to it).

        The spline's 4 x 4 x 4 coefficient rows around each pose, weighted and summed for all
        eight elements at once: what ``ndimage.map_coordinates(order=3, mode="nearest")`` gives
        (within 4e-11 m), at a fifth of its time for the guidance's ten predicted poses (its
        element axis, filtered as a fourth spline axis, cost 4 taps for each 1 used)."""
        gh = np.atleast_2d(np.asarray(gh_deg, dtype=np.float64))
        n = len(gh)
        origin, step, strides, last = self._spline_layout()
        idx = (gh - origin) / step  # (n, 3) fractional node indices
        i0 = np.floor(idx)
        f = idx - i0
        f2 = f * f
        f3 = f2 * f
        w = np.stack([(1 - f) ** 3, 3 * f3 - 6 * f2 + 4, -3 * f3 + 3 * f2 + 3 * f + 1, f3], axis=2) / 6  # (n, 3, 4)
        # Beyond the grid the nearest node's coefficients (the filter's own "nearest" extension).
        rows = np.clip(i0.astype(np.intp)[:, :, None] + _TAPS, 0, last) * strides  # (n, 3, 4)
        row = (rows[:, 0, :, None, None] + rows[:, 1, None, :, None] + rows[:, 2, None, None, :]).reshape(n, 64)
        weight = (w[:, 0, :, None, None] * w[:, 1, None, :, None] * w[:, 2, None, None, :]).reshape(n, 1, 64)
        return (weight @ self._spline(path_model)[row])[:, 0]

    def _spline_layout(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The grid's origin and step (deg), a node's row stride per axis and the last index."""
        key = "layout"
        if key not in self._splines:
            axes = (self.pe, self.se, self.ar)
            shape = np.array([len(a) for a in axes])
            self._splines[key] = (np.array([a[0] for a in axes], dtype=np.float64),
                                  np.array([a[1] - a[0] for a in axes], dtype=np.float64),
                                  np.array([shape[1] * shape[2], shape[2], 1])[:, None],
                                  (shape - 1)[:, None])
        return self._splines[key]

    def strain_at(self, element: int, lmt: np.ndarray, activation: np.ndarray) -> np.ndarray:
        """Strain (%) of one element at given l_MT (m) and activation (bilinear interpolation)."""
        e = np.full(np.shape(lmt), element)
        return self.strain_of(e, np.asarray(lmt, dtype=float), np.asarray(activation, dtype=float))

    def strain_of(self, element: np.ndarray, lmt: np.ndarray, activation: np.ndarray) -> np.ndarray:
        """Strain (%) at l_MT (m) and activation, element by element (arrays of one shape, or
        broadcastable): bilinear in the table, as :meth:`strain_at`, for all elements at once."""
        la0 = self.lmt_axis[element, 0]
        step = self.lmt_axis[element, 1] - self.lmt_axis[element, 0]
        n_l = self.lmt_axis.shape[1]
        fl = np.clip((lmt - la0) / step, 0, n_l - 1.000001)
        il = fl.astype(int)
        wl = fl - il
        a = np.clip(np.maximum(activation, MIN_ACTIVATION), 0.0, 1.0)
        fa = np.clip(a / self.grid.activation_step, 0, len(self.activations) - 1.000001)
        ia = fa.astype(int)
        wa = fa - ia
        s = self.strain
        return ((1 - wl) * ((1 - wa) * s[element, il, ia] + wa * s[element, il, ia + 1])
                + wl * ((1 - wa) * s[element, il + 1, ia] + wa * s[element, il + 1, ia + 1]))

    def layer_index(self, ar_deg: float) -> int:
        return int(np.argmin(np.abs(self.ar - ar_deg)))

    def layer_lengths(self, ar_deg: float, path_model: str = "repaired") -> np.ndarray:
        """l_MT (m) of the 8 elements at the nodes (8, n_pe, n_se) of the grid's axial-rotation
        layer nearest ``ar_deg`` (read only: the tables' own array)."""
        return self._layers(path_model)[self.layer_index(ar_deg)]

    def layer(self, ar_deg: float, activation: np.ndarray, path_model: str = "repaired",
              out: np.ndarray | None = None) -> np.ndarray:
        """The (8 + max) x n_pe x n_se strain maps (%) at the grid's axial rotation nearest
        ``ar_deg`` and each element's activation (8,)."""
        k = self.layer_index(ar_deg)
        lmt = self._layers(path_model)[k]
        if out is None:
            out = np.empty((len(RC_ELEMENTS) + 1, len(self.pe), len(self.se)), dtype=np.float32)
        step = self.grid.activation_step
        for e in range(len(RC_ELEMENTS)):
            # One activation for the whole layer: interpolate the table's column once, then
            # l_MT by np.interp (the same bilinear value as strain_at, 5x faster).
            fa = min(max(float(activation[e]), MIN_ACTIVATION, 0.0), 1.0) / step
            ia = min(int(fa), len(self.activations) - 2)
            wa = fa - ia
            column = (1 - wa) * self.strain[e, :, ia] + wa * self.strain[e, :, ia + 1]
            out[e] = np.interp(lmt[e], self.lmt_axis[e], column)
        np.max(out[:-1], axis=0, out=out[-1])
        return out

    def nbytes(self) -> int:
        return sum(a.nbytes for a in (self.lmt, self.lmt_repaired, self.replaced, self.strain, self.lmt_axis))
