"""The one place where OpenSim models are loaded.

Everything that needs the musculoskeletal model goes through :func:`load`, which finds the file
through the data locator, checks its digest against what the recording says it was made with,
and keeps one initialised copy per file so that stages do not re-parse the XML.
"""

from __future__ import annotations

import hashlib
import os
from collections import Counter
from contextlib import contextmanager
from dataclasses import dataclass
from functools import cache
from pathlib import Path
from typing import Any, Iterator

from pipeline.errors import PipelineError

MODEL_NO_LOAD = "model/TSM_subject_noWeight.osim"
ROTATOR_CUFF = ("Infraspinatus_I", "Infraspinatus_S", "Subscapularis_S", "Subscapularis_M", "Subscapularis_I",
                "Supraspinatus_P", "Supraspinatus_A", "TeresMinor")
GLENOHUMERAL = ("plane_elv", "shoulder_elv", "axial_rot")
MODEL_2KG = "model/TSM_subject_2kgWeight.osim"

# How many times each (variant, model digest) was built in this process: a run must build each
# once (tests hold it to that); the frame loop and the stages never rebuild one.
LOADS: Counter = Counter()


@dataclass(frozen=True)
class ModelInfo:
    """Names and kinds of the model's parts, in the model's own order."""

    coordinates: tuple[str, ...]
    rotational: tuple[bool, ...]  # per coordinate: rotational (rad) or translational (m)
    muscles: tuple[str, ...]
    actuators: tuple[str, ...]  # every actuator in the force set: muscles first, then reserves
    markers: tuple[str, ...]

    def coordinate_units(self) -> tuple[str, ...]:
        return tuple("rad" if r else "m" for r in self.rotational)


def sha256_file(path: str | os.PathLike) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def opensim():
    """The opensim module, loaded the one way the project loads it (its log file off, its level
    warn). Nothing else imports opensim (tests/test_architecture.py)."""
    return _opensim()


def _opensim():
    try:
        import opensim
    except ImportError as exc:  # pragma: no cover - a broken install, not user input
        raise PipelineError(f"cannot import opensim ({exc}); reinstall with `make venv`") from None
    # OpenSim opens a file sink, opensim.log, lazily at its first message, in whatever folder is
    # current then, and loading a model makes the model's folder current: without this, every
    # load writes into the (read-only by intent) dataset. Model loads are logged at info level;
    # the pipeline reports what matters itself.
    opensim.Logger.removeFileSink()
    opensim.Logger.setLevelString("warn")
    _geometry_search_path(opensim)
    return opensim


@cache
def _geometry_search_path(opensim) -> None:
    # A scaled or perturbed model is kept without the dataset's Geometry folder beside it (the
    # model store, a study's folder); its meshes are the dataset's, which OpenSim is told where
    # to find, or it warns of each missing mesh at every load.
    from pipeline.models import data

    try:
        opensim.ModelVisualizer.addDirToGeometrySearchPaths(str(data.root() / "model" / "Geometry"))
    except PipelineError:
        pass  # no dataset: no meshes to find


@cache
def _load(path: str, digest: str):
    osim = _opensim()
    LOADS["model", digest] += 1
    try:
        model = osim.Model(path)
        state = model.initSystem()
    except Exception as exc:  # OpenSim raises RuntimeError subclasses with multi-line text
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise PipelineError(f"{path}: OpenSim cannot load the model ({first})") from None
    return model, state


def _model_document(path: Path) -> None:
    """The file is an OpenSim model document: its root <OpenSimDocument> holds a <Model> first
    (or the root is <Model>, as very old files have it). OpenSim itself loads any other XML (an
    IK setup, a marker set) as an empty model without complaint, which fails later far from the
    file; only the first two elements are read."""
    import xml.etree.ElementTree as ET

    tags = []
    try:
        with open(path, "rb") as f:
            for _, element in ET.iterparse(f, events=("start",)):
                tags.append(element.tag)
                if len(tags) == 2 or tags[0] == "Model":
                    break
    except ET.ParseError as exc:
        raise PipelineError(f"{path}: not an OpenSim model (not valid XML: {exc})") from None
    except OSError as exc:
        raise PipelineError(f"{path}: cannot read the model file ({exc.strerror or exc})") from None
    if tags[:1] == ["Model"] or tags[:2] == ["OpenSimDocument", "Model"]:
        return
    found = " > ".join(f"<{t}>" for t in tags) or "no element"
    raise PipelineError(f"{path}: not an OpenSim model (expected <OpenSimDocument> holding a <Model>, found {found})")


def _checked(path: str | os.PathLike, expected_sha256: str | None = None) -> tuple[str, str]:
    """The model file's resolved path and sha256, or a one-line error."""
    path = Path(path)
    if not path.is_file():
        raise PipelineError(f"{path}: model file not found")
    _model_document(path)
    digest = sha256_file(path)
    if expected_sha256 and digest != expected_sha256:
        raise PipelineError(f"{path}: model digest {digest[:12]} differs from the recording's {expected_sha256[:12]}")
    return str(path.resolve()), digest


def verify(path: str | os.PathLike, expected_sha256: str | None = None) -> str:
    """The model file's sha256, or a one-line error when it is missing or differs from what the
    recording says it was made with (nothing is loaded)."""
    return _checked(path, expected_sha256)[1]


def load(path: str | os.PathLike, expected_sha256: str | None = None):
    """The initialised OpenSim model at ``path`` and its default state (shared, do not mutate
    the model's topology; stages that change properties must copy with ``opensim.Model(model)``).
    """
    return _load(*_checked(path, expected_sha256))


def load_private(path: str | os.PathLike):
    """A new, unshared OpenSim model (for tools that re-initialise or edit it, e.g. the IK tool
    run as a benchmark baseline)."""
    path, digest = _checked(path)
    LOADS["private", digest] += 1
    return _opensim().Model(path)


@cache
def _info(path: str, digest: str) -> ModelInfo:
    osim = _opensim()
    model, _ = _load(path, digest)
    coords = model.getCoordinateSet()
    muscles = model.getMuscles()
    forces = model.getForceSet()
    actuators = [forces.get(i) for i in range(forces.getSize())]
    actuators = [a for a in actuators if osim.Actuator.safeDownCast(a) is not None]
    markers = model.getMarkerSet()
    return ModelInfo(
        coordinates=tuple(coords.get(i).getName() for i in range(coords.getSize())),
        rotational=tuple(coords.get(i).getMotionType() == osim.Coordinate.Rotational for i in range(coords.getSize())),
        muscles=tuple(muscles.get(i).getName() for i in range(muscles.getSize())),
        actuators=tuple(a.getName() for a in actuators),
        markers=tuple(markers.get(i).getName() for i in range(markers.getSize())),
    )


def info(path: str | os.PathLike) -> ModelInfo:
    return _info(*_checked(path))


@cache
def _rmr_model(path: str, digest: str):
    osim = _opensim()
    LOADS["rmr", digest] += 1
    model = osim.Model(path)
    muscles = model.getMuscles()
    for i in range(muscles.getSize()):
        muscle = muscles.get(i)
        # The solve uses rigid tendons and sets activations directly (rmr-method.md).
        muscle.set_ignore_tendon_compliance(True)
        muscle.set_ignore_activation_dynamics(True)
    state = model.initSystem()
    forces = model.getForceSet()
    for i in range(forces.getSize()):
        actuator = osim.ScalarActuator.safeDownCast(forces.get(i))
        if actuator is not None:
            # The solver decides every actuator's force; the model's controls play no part.
            actuator.overrideActuation(state, True)
    return model, state


def load_for_rmr(path: str | os.PathLike, expected_sha256: str | None = None):
    """A private model prepared for the muscle-redundancy solve, and its default state.

    Every muscle has a rigid tendon and no activation dynamics; every actuator's force is
    overridden (set by the solver). One copy per file, kept for the process: the frame loop
    must not rebuild it.
    """
    return _rmr_model(*_checked(path, expected_sha256))


@dataclass
class StrainModel:
    """A private model prepared for tendon strain: the rotator-cuff elements have compliant
    tendons and an activation state, so OpenSim's equilibrium splits their length between fibre
    and tendon. ``elements`` are the eight Millard muscles, ``coordinates`` all coordinates."""

    model: Any  # opensim.Model
    state: Any  # its default opensim.State (a user that changes it copies it: opensim.State(state))
    elements: list[Any]  # opensim.Millard2012EquilibriumMuscle, in ROTATOR_CUFF order
    coordinates: list[Any]  # opensim.Coordinate


def load_for_strain(path: str | os.PathLike, expected_sha256: str | None = None) -> StrainModel:
    """The model prepared for tendon strain (one per file, kept for the process)."""
    return _strain_model(*_checked(path, expected_sha256))


@cache
def _strain_model(path: str, digest: str) -> StrainModel:
    osim = _opensim()
    LOADS["strain", digest] += 1
    mdl = osim.Model(path)
    muscles = mdl.getMuscles()
    for name in ROTATOR_CUFF:
        muscle = muscles.get(name)
        muscle.set_ignore_tendon_compliance(False)
        muscle.set_ignore_activation_dynamics(False)
    state = mdl.initSystem()
    elements = [osim.Millard2012EquilibriumMuscle.safeDownCast(muscles.get(n)) for n in ROTATOR_CUFF]
    cs = mdl.getCoordinateSet()
    return StrainModel(mdl, state, elements, [cs.get(i) for i in range(cs.getSize())])


def load_rotator_cuff_sliders(path: str | os.PathLike, expected_sha256: str | None = None) -> StrainModel:
    """The eight rotator-cuff muscles, each alone on a slider whose coordinate is its
    musculotendon length (m): the same Millard muscle (a clone: every parameter and curve) with
    its path replaced by a straight line from ground to the slider body. OpenSim's equilibrium
    on it gives the full model's tendon strain for a given l_MT and activation, bit for bit
    (measured on 200 poses x 8 elements), at a tenth of the cost and with no wrapping. One per
    file, kept for the process."""
    return _sliders(*_checked(path, expected_sha256))


@cache
def _sliders(path: str, digest: str) -> StrainModel:
    osim = _opensim()
    LOADS["sliders", digest] += 1
    full = osim.Model(path)
    sm = osim.Model()
    sm.setName("rotator_cuff_sliders")
    sm.setGravity(osim.Vec3(0))
    for name in ROTATOR_CUFF:
        body = osim.Body(f"slider_{name}", 1.0, osim.Vec3(0), osim.Inertia(1e-3, 1e-3, 1e-3))
        sm.addBody(body)
        joint = osim.SliderJoint(f"slider_{name}", sm.getGround(), osim.Vec3(0), osim.Vec3(0),
                                 body, osim.Vec3(0), osim.Vec3(0))
        coord = joint.updCoordinate()
        coord.setName(f"lmt_{name}")
        coord.setRangeMin(0.0)
        coord.setRangeMax(1.0)
        coord.setDefaultValue(0.1)
        sm.addJoint(joint)
        muscle = full.getMuscles().get(name).clone()  # (safeDownCast of the clone's temporary crashes)
        muscle.set_ignore_tendon_compliance(False)
        muscle.set_ignore_activation_dynamics(False)
        gp = muscle.updGeometryPath()
        gp.updWrapSet().clearAndDestroy()
        gp.updPathPointSet().clearAndDestroy()
        gp.appendNewPathPoint(f"origin_{name}", sm.getGround(), osim.Vec3(0))
        gp.appendNewPathPoint(f"insertion_{name}", body, osim.Vec3(0))
        sm.addForce(muscle)
    state = sm.initSystem()
    elements = [osim.Millard2012EquilibriumMuscle.safeDownCast(sm.getMuscles().get(n)) for n in ROTATOR_CUFF]
    coords = [sm.getCoordinateSet().get(f"lmt_{n}") for n in ROTATOR_CUFF]
    return StrainModel(sm, state, elements, coords)


@contextmanager
def released() -> Iterator[None]:
    """Forget, on leaving, every model built in the block: a study's worker builds each
    perturbed model for one task only, and would otherwise keep hundreds of them (``_opensim``,
    the engine itself, stays)."""
    try:
        yield
    finally:
        for built in (_load, _info, _rmr_model, _strain_model, _sliders):
            built.cache_clear()
