"""Rotator-cuff tendon strain tables: strain as a function of pose and activation.

At static equilibrium a muscle's tendon strain depends only on its musculotendon length l_MT and
its activation, so the 4-D table (plane of elevation x shoulder elevation x axial rotation x
activation, per element) factors into two small ones:

- ``lmt``: l_MT of each element at every pose of the grid, the scapula and clavicle at the
  model's default pose (the maps' definition; a robot cannot see the scapula);
- ``strain``: per element, strain (%) on a fine (l_MT, activation) grid, from OpenSim's own
  equilibrium on :func:`pipeline.models.model.load_rotator_cuff_sliders`.

Strain is interpolated linearly in l_MT after clamping at 0 (below slack length the tendon carries
no load; the kink at slack is where higher-order interpolation overshoots).

Two path models share the tables (:data:`PATH_MODELS`):

- ``opensim``: OpenSim's own wrapped paths. Where a path wraps over two objects in series
  (cylinder on the scapula, then the humeral head: both infraspinatus and the three
  subscapularis elements), OpenSim solves the pair by up to eight alternating single-wrap
  passes that stop when the length changes by less than 0.5 mm, and the result can switch
  between solutions from one pose to the next: l_MT jumps by up to 65 mm within 0.25 deg.
- ``repaired`` (default): the same lengths at every grid node where they are consistent with a
  smooth function of the pose, and a smooth fill where they are not (:func:`repair`). Between
  nodes, both path models are a cubic B-spline through the node values (which also skips the
  artefacts narrower than the 4 deg grid).

Tables are cached by the model's digest and the grid (``$PIPELINE_CACHE``, default
``~/.cache/shoulder-strain-pipeline``).
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import math
import os
import tempfile
import zipfile
from functools import cache
from pathlib import Path
from typing import Any, Callable, Iterator

import numpy as np
from scipy import sparse
from scipy.sparse import linalg as sparse_linalg

from pipeline import catalogue
from pipeline.models import model
from pipeline.parallel import processes
from pipeline.models.data import cache_dir
from pipeline.kernels.tables import MIN_ACTIVATION, Grid, StrainTables

RC_ELEMENTS = catalogue.RC_ELEMENTS  # the order of every table's element axis (model.ROTATOR_CUFF's)
GH_COORDINATES = model.GLENOHUMERAL


# --- strain at equilibrium -----------------------------------------------------------------


def equilibrium_strain(sliders: model.StrainModel, lmt: np.ndarray, activation: np.ndarray) -> np.ndarray:
    """Raw tendon strain (%) of the 8 elements at l_MT (8,) m and activation (8,), by OpenSim's
    equilibrium on the slider model; negative where the tendon is slack."""
    m, state = sliders.model, sliders.state
    for c, value in zip(sliders.coordinates, lmt):
        c.setValue(state, float(value), False)
    for muscle, a in zip(sliders.elements, activation):
        muscle.setActivation(state, float(max(a, MIN_ACTIVATION)))
    m.equilibrateMuscles(state)
    m.realizePosition(state)
    return np.array([(mu.getTendonLength(state) - mu.getTendonSlackLength()) / mu.getTendonSlackLength() * 100.0
                     for mu in sliders.elements])


def full_model_strain(path: Path, poses_deg: np.ndarray, activations: np.ndarray) -> np.ndarray:
    """Direct evaluation: strain (%) of the 8 elements at each (pose, activation), OpenSim's own
    paths and equilibrium in the full model; the reference the tables are checked against."""
    sm = model.load_for_strain(path)
    # A state of its own: the shared model's default state stays at the defaults for its other users.
    state = model._opensim().State(sm.state)
    by_name = {c.getName(): c for c in sm.coordinates}
    coords = [by_name[c] for c in GH_COORDINATES]
    acts = np.broadcast_to(np.asarray(activations, dtype=float).reshape(len(poses_deg), -1), (len(poses_deg), 8))
    out = np.empty((len(poses_deg), len(RC_ELEMENTS)))
    for i, (pose, a) in enumerate(zip(poses_deg, acts)):
        for c, v in zip(coords, pose):
            c.setValue(state, math.radians(float(v)), False)
        for m, ai in zip(sm.elements, a):
            m.setActivation(state, float(max(ai, MIN_ACTIVATION)))
        sm.model.equilibrateMuscles(state)
        sm.model.realizePosition(state)
        out[i] = [(m.getTendonLength(state) - m.getTendonSlackLength()) / m.getTendonSlackLength() * 100
                  for m in sm.elements]
    return out


# --- OpenSim path lengths --------------------------------------------------------------------


class PathLengths:
    """OpenSim's l_MT of the 8 elements at glenohumeral poses (deg), girdle at its defaults.

    On a shared model (the strain model, :func:`pipeline.models.model.load_for_strain`: the paths do not
    depend on the tendons' compliance) with a state of its own, copied from the model's default
    state. The lengths are a function of the pose alone, whatever was computed on the model
    before (measured: the same bits in any order of poses, and on a private copy of the model)."""

    def __init__(self, mdl: Any, default_state: Any):
        osim = model._opensim()
        self.model = mdl
        self.state = osim.State(default_state)
        cs = self.model.getCoordinateSet()
        self.coords = [cs.get(c) for c in GH_COORDINATES]
        muscles = self.model.getMuscles()
        self.paths = [osim.Muscle.safeDownCast(muscles.get(n)) for n in RC_ELEMENTS]

    def __call__(self, poses_deg: np.ndarray) -> np.ndarray:
        out = np.empty((len(poses_deg), len(RC_ELEMENTS)))
        state, coords, paths = self.state, self.coords, self.paths
        for i, pose in enumerate(np.radians(poses_deg).tolist()):
            for c, v in zip(coords, pose):
                c.setValue(state, v, False)
            self.model.realizePosition(state)
            out[i] = [m.getLength(state) for m in paths]
        return out


def path_lengths(path: str | os.PathLike) -> PathLengths:
    """:class:`PathLengths` on the strain model of the file (built once per process)."""
    sm = model.load_for_strain(path)
    return PathLengths(sm.model, sm.state)


_WORKER: PathLengths | None = None


def _init_worker(path: str) -> None:
    global _WORKER
    _WORKER = path_lengths(path)


def _lengths_chunk(poses: np.ndarray) -> np.ndarray:
    assert _WORKER is not None, "the pool's initializer builds it"
    return _WORKER(poses)


def opensim_lengths(path: Path, poses_deg: np.ndarray, progress: Callable[[int, int], None] | None = None,
                    workers: int | None = None, chunk: int = 2048) -> np.ndarray:
    """OpenSim's l_MT at many poses, spread over worker processes (OpenSim's wrapping is ~90 %
    of the cost, 0.25 ms a pose, and each pose is independent)."""
    progress = progress or (lambda done, total: None)
    poses = np.asarray(poses_deg, dtype=np.float64)
    chunks = [poses[i:i + chunk] for i in range(0, len(poses), chunk)]
    if workers is None:
        workers = min(processes.cores(), 4)
    out = []
    if workers <= 1 or len(chunks) <= 1:
        lengths = path_lengths(path)
        for i, c in enumerate(chunks):
            out.append(lengths(c))
            progress(i + 1, len(chunks))
    else:
        with processes.single_threaded_blas(), processes.context().Pool(workers, initializer=_init_worker,
                                                                          initargs=(str(path),)) as pool:
            for i, res in enumerate(pool.imap(_lengths_chunk, chunks)):
                out.append(res)
                progress(i + 1, len(chunks))
    return np.concatenate(out) if out else np.empty((0, len(RC_ELEMENTS)))


def grid_poses(grid: Grid) -> np.ndarray:
    pe, se, ar = (grid.axis(a) for a in GH_COORDINATES)
    return np.stack(np.meshgrid(pe, se, ar, indexing="ij"), axis=-1).reshape(-1, 3)


# --- path repair ----------------------------------------------------------------------------


def repair(lmt: np.ndarray, smoothing: float = 0.1, threshold_m: float = 0.001,
           max_iterations: int = 20) -> tuple[np.ndarray, np.ndarray]:
    """Replace wrapping artefacts in one element's l_MT grid (n_pe, n_se, n_ar) by a smooth fill.

    The true l_MT of a taut path over smooth convex obstacles is a smooth function of the pose;
    the artefacts are solutions OpenSim's alternating two-wrap iteration switches to, which
    depart from it by 1-65 mm over a few degrees to a few tens. So: fit the smoothest function
    f that follows the data (penalised least squares on the grid, sum w (f - y)^2 +
    ``smoothing`` * sum over the three axes of squared second differences, in metres per grid
    step), drop every node further than ``threshold_m`` (or 4 robust standard deviations) from f,
    and refit with the dropped nodes weightless, until the set of dropped nodes stops changing.
    Kept nodes keep OpenSim's value exactly; dropped nodes take f.

    Returns the repaired grid and the mask of replaced nodes.
    """
    shape = lmt.shape
    y = np.asarray(lmt, dtype=np.float64).ravel()
    penalty = _second_difference_penalty(shape)
    w = np.ones_like(y)
    f = y.copy()
    for _ in range(max_iterations):
        a = sparse.diags(w) + smoothing * penalty
        f, info = sparse_linalg.cg(a, w * y, x0=f, rtol=1e-10, maxiter=4000)
        residual = np.abs(y - f)
        scale = 1.4826 * np.median(residual[w > 0])
        keep = (residual <= max(threshold_m, 4.0 * scale)).astype(np.float64)
        if np.array_equal(keep, w):
            break
        w = keep
    replaced = w == 0
    return np.where(replaced, f, y).reshape(shape), replaced.reshape(shape)


def _second_difference_penalty(shape: tuple[int, ...]) -> sparse.csr_matrix:
    eye = [sparse.identity(n, format="csr") for n in shape]
    total = None
    for axis, n in enumerate(shape):
        d2 = sparse.diags([np.ones(n - 2), -2 * np.ones(n - 2), np.ones(n - 2)], [0, 1, 2], shape=(n - 2, n))
        parts = [eye[i] if i != axis else d2 for i in range(len(shape))]
        op = parts[0]
        for p in parts[1:]:
            op = sparse.kron(op, p)
        term = (op.T @ op).tocsr()
        total = term if total is None else total + term
    return total


# --- building -------------------------------------------------------------------------------


def _strain_table(path: Path, grid: Grid, lo: np.ndarray, hi: np.ndarray, progress):
    sliders = model.load_rotator_cuff_sliders(path)
    acts = grid.activations
    n_l = int(np.ceil((hi - lo).max() / grid.lmt_step_m)) + 1
    axes = np.stack([lo[e] + grid.lmt_step_m * np.arange(n_l) for e in range(len(RC_ELEMENTS))])
    table = np.empty((len(RC_ELEMENTS), n_l, len(acts)), dtype=np.float32)
    slack = np.array([m.getTendonSlackLength() for m in sliders.elements])
    for i in range(n_l):
        for j, a in enumerate(acts):
            table[:, i, j] = equilibrium_strain(sliders, axes[:, i], np.full(len(RC_ELEMENTS), a))
        progress(i + 1, n_l)
    return axes, np.maximum(table, 0.0), slack


def build(path: Path, grid: Grid = Grid(), progress: Callable[[str, int, int], None] | None = None) -> StrainTables:
    progress = progress or (lambda what, done, total: None)
    pe, se, ar = (grid.axis(a) for a in GH_COORDINATES)
    shape = (len(pe), len(se), len(ar), len(RC_ELEMENTS))
    lmt = opensim_lengths(path, grid_poses(grid), lambda d, t: progress("musculotendon lengths", d, t)).reshape(shape)
    repaired = np.empty_like(lmt)
    replaced = np.zeros(shape, dtype=bool)
    for e in range(len(RC_ELEMENTS)):
        repaired[..., e], replaced[..., e] = repair(lmt[..., e], grid.repair_smoothing, grid.repair_threshold_m)
        progress("path repair", e + 1, len(RC_ELEMENTS))
    both = np.concatenate([lmt, repaired], axis=-1).reshape(-1, 2, len(RC_ELEMENTS))
    lo = both.min(axis=(0, 1)) - grid.lmt_margin_m
    hi = both.max(axis=(0, 1)) + grid.lmt_margin_m
    axes, table, slack = _strain_table(path, grid, lo, hi, lambda d, t: progress("strain(l_MT, activation)", d, t))
    return StrainTables(grid, pe, se, ar, lmt.astype(np.float32), repaired.astype(np.float32), replaced,
                        axes, grid.activations, table, slack)


@cache
def _code_digest() -> str:
    return hashlib.sha256(Path(__file__).read_bytes()).hexdigest()[:8]


def cache_key(model_sha: str, grid: Grid) -> str:
    """Model, grid and this module's code: a change to how tables are built is a new table."""
    return f"{model_sha[:16]}-{grid.digest()}-{_code_digest()}"


def cache_path(model_sha: str, grid: Grid) -> Path:
    return cache_dir() / "strain-tables" / f"{cache_key(model_sha, grid)}.npz"


_FIELDS = ("pe", "se", "ar", "lmt", "lmt_repaired", "replaced", "lmt_axis", "activations", "strain", "slack_length")


def read(target: Path, grid: Grid = Grid()) -> StrainTables:
    with np.load(target) as z:
        return StrainTables(grid, *(z[k] for k in _FIELDS))


_LOADED: dict[str, StrainTables] = {}


def load_or_build(path: Path, grid: Grid = Grid(), force: bool = False,
                  progress: Callable[[str, int, int], None] | None = None) -> tuple[StrainTables, Path, bool]:
    """The cached tables for the model file and grid (built and cached when missing); kept in
    memory for the process once loaded."""
    sha = model.sha256_file(path)
    target = cache_path(sha, grid)
    key = str(target)
    if not force and key in _LOADED:
        return _LOADED[key], target, False
    cached = None if force else _read_cached(target, grid)
    if cached is None:
        # Processes that need the same tables at once (the workers of a study, a test run's)
        # build them once: the others wait for the cache folder's lock and read the result.
        target.parent.mkdir(parents=True, exist_ok=True)
        with _folder_locked(target.parent):
            cached = None if force else _read_cached(target, grid)
            if cached is None:
                tables = build(path, grid, progress)
                _write(tables, target)
                _LOADED[key] = tables
                return tables, target, True
    _LOADED[key] = cached
    return cached, target, False


def _read_cached(target: Path, grid: Grid) -> StrainTables | None:
    if not target.exists():
        return None
    try:
        return read(target, grid)
    except (OSError, KeyError, ValueError, EOFError, zipfile.BadZipFile):
        return None  # a damaged cache entry is rebuilt


@contextlib.contextmanager
def _folder_locked(folder: Path) -> Iterator[None]:
    """An exclusive lock on the folder itself (no lock file to leave behind); the kernel drops it
    when its holder dies."""
    fd = os.open(folder, os.O_RDONLY)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)


def _write(tables: StrainTables, target: Path) -> None:
    fd, tmp = tempfile.mkstemp(prefix=".strain-tables.", suffix=".npz", dir=target.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            np.savez_compressed(f, **{k: getattr(tables, k) for k in _FIELDS})
        os.replace(tmp, target)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
