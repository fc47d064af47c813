"""What a stage needs besides channels, provided by the runner: a stage opens nothing.

A resource is named by a stage (``Stage.resources``) and is a pure function of the recording's
metadata. Its ``key`` says which version a stage used, from content (the model file's digest),
and goes into the stage's provenance, so a stage is stale when its model changes; ``provide``
returns the object, built once per process (:mod:`pipeline.models.model` keeps each prepared model).

- ``model``: :class:`LoadedModel` of the recording's model (shared: do not change its topology).
- ``rmr_model``: the model prepared for the muscle-redundancy solve (:func:`pipeline.models.model.load_for_rmr`).
- ``strain_model``: the model prepared for tendon strain (:func:`pipeline.models.model.load_for_strain`).
- ``strain_sliders``: the rotator-cuff sliders (:func:`pipeline.models.model.load_rotator_cuff_sliders`).
- ``strain_tables``: :class:`pipeline.kernels.tables.StrainTables` of the recording's model.
- ``safety``: the patient's :class:`pipeline.safety.Safety` profile, from the recording's session
  (the defaults without one), with the run's ``--set safety.NAME=VALUE`` over it.

Every :class:`LoadedModel` names its ``file`` and ``sha256`` so that worker processes can build
the same model for themselves (:mod:`pipeline.parallel.workers`).

A resource may take parameters, a frozen dataclass declared like a stage's (:data:`PARAMS`; set
per run as ``--set NAME.PARAM=VALUE``, e.g. ``--set strain_tables.grid_step_deg=2``): they go into
its ``key``, so that a stage whose resource was built otherwise is stale. ``key`` and ``provide``
take them (None: the defaults).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Callable, Iterable, Mapping

from pipeline import safety
from pipeline.models import model, model_input
from pipeline.safety import Safety, SafetySettings
from pipeline.errors import PipelineError
from pipeline.store.provenance import params_dict

Progress = Callable[[str, int, int], None]


@dataclass(frozen=True)
class LoadedModel:
    """A model as a stage gets it: the OpenSim objects and where they came from."""

    file: Path
    sha256: str
    info: model.ModelInfo
    model: Any  # opensim.Model (or StrainModel for the strain variants)
    state: Any  # its default opensim.State (None for the strain variants)
    # How another process builds this same model: the dotted name of a ``(file, sha256) ->
    # LoadedModel`` (the kernels' matrix helpers, which load nothing themselves); "" for none.
    rebuild: str = ""

    @property
    def opensim(self) -> Any:
        """The opensim module the model's objects belong to, as the models load it (kernels
        take OpenSim's classes from here rather than import it)."""
        return model.opensim()


def rmr_model_of(file: str | Path, sha256: str) -> LoadedModel:
    """The ``rmr_model`` resource of a model file (in a helper process, :attr:`LoadedModel.rebuild`)."""
    path = Path(file)
    mdl, state = model.load_for_rmr(path, sha256)
    return LoadedModel(path, sha256, model.info(path), mdl, state, f"{__name__}.rmr_model_of")


def _model_file(meta: Mapping[str, str]) -> Path:
    return model_input.path_of(meta)


def _sha(meta: Mapping[str, str]) -> str:
    return meta.get("model_sha256") or model.sha256_file(_model_file(meta))


def _loaded(loader: Callable[[Path, str], tuple[Any, Any]]) -> Callable[[Mapping[str, str], Progress | None], LoadedModel]:
    def provide(meta: Mapping[str, str], progress: Progress | None) -> LoadedModel:
        path, sha = _model_file(meta), _sha(meta)
        mdl, state = loader(path, sha)
        return LoadedModel(path, sha, model.info(path), mdl, state)
    return provide


@dataclass(frozen=True)
class StrainTablesParams:
    """The strain tables' parameters (``--set strain_tables.NAME=VALUE``)."""

    # The pose grid's step on plane_elv, shoulder_elv and axial_rot (deg), over the grid's own
    # ranges; the maps' resolution. 4 is the tables' own; below 1 the OpenSim paths take hours,
    # above 30 an axis has too few nodes for the cubic spline between them.
    grid_step_deg: float = field(default=4.0, metadata={"minimum": 1.0, "maximum": 30.0})

    def grid(self) -> Any:
        """The :class:`pipeline.models.strain_tables.Grid` of these parameters (the default's is
        ``Grid()`` itself, so its tables keep their cache key)."""
        from pipeline.models import strain_tables

        default = strain_tables.Grid()
        if self.grid_step_deg == StrainTablesParams.grid_step_deg:
            return default
        step = float(self.grid_step_deg)

        def axis(start: float, stop: float, _: float) -> tuple[float, float, float]:
            # The last node at or before the range's end: a grid never reaches past the poses it covers.
            return start, start + math.floor((stop - start) / step + 1e-9) * step, step

        return replace(default, plane_elv=axis(*default.plane_elv), shoulder_elv=axis(*default.shoulder_elv),
                       axial_rot=axis(*default.axial_rot))


# Each resource's parameters, as their defaults; a resource not here takes none. A parameters'
# class with a ``parse(settings)`` takes its ``--set`` options as given (the safety profile's are
# laid over each recording's own, not over defaults).
PARAMS: dict[str, Any] = {"strain_tables": StrainTablesParams(), "safety": SafetySettings()}


def _safety(meta: Mapping[str, str], settings: SafetySettings) -> Safety:
    return settings.over(safety.of_metadata(meta))


def _strain_tables_key(meta: Mapping[str, str], params: StrainTablesParams) -> str:
    from pipeline.models import strain_tables

    return strain_tables.cache_key(_sha(meta), params.grid())


def _strain_tables(meta: Mapping[str, str], progress: Progress | None, params: StrainTablesParams) -> Any:
    from pipeline.models import strain_tables

    path = _model_file(meta)
    model.verify(path, meta.get("model_sha256"))  # the recording's model (the tables load it only to build)
    tables, _, _ = strain_tables.load_or_build(path, params.grid(), progress=progress)
    return tables


def _model_key(variant: str) -> Callable[[Mapping[str, str], Any], str]:
    return lambda meta, params: f"{variant}:{_sha(meta)}"


def _no_params(provide: Callable[[Mapping[str, str], Progress | None], Any]
               ) -> Callable[[Mapping[str, str], Progress | None, Any], Any]:
    return lambda meta, progress, params: provide(meta, progress)


Key = Callable[[Mapping[str, str], Any], str]
Provide = Callable[[Mapping[str, str], Progress | None, Any], Any]
_REGISTRY: dict[str, tuple[Key, Provide]] = {
    "model": (_model_key("model"), _no_params(_loaded(lambda p, sha: model.load(p, sha)))),
    "rmr_model": (_model_key("rmr"), _no_params(lambda meta, progress: rmr_model_of(_model_file(meta), _sha(meta)))),
    "strain_model": (_model_key("strain"), _no_params(_loaded(lambda p, sha: (model.load_for_strain(p, sha), None)))),
    "strain_sliders": (_model_key("sliders"),
                       _no_params(_loaded(lambda p, sha: (model.load_rotator_cuff_sliders(p, sha), None)))),
    "strain_tables": (_strain_tables_key, _strain_tables),
    "safety": (lambda meta, settings: f"safety:{_safety(meta, settings).digest()}",
               lambda meta, progress, settings: _safety(meta, settings)),
}


def known() -> tuple[str, ...]:
    return tuple(_REGISTRY)


def _entry(name: str):
    if name not in _REGISTRY:
        raise PipelineError(f"unknown resource {name!r} (known: {', '.join(_REGISTRY)})")
    return _REGISTRY[name]


def _model_of(meta: Mapping[str, str], name: str) -> None:
    if "model_file" not in meta:
        raise PipelineError(f"resource {name}: the recording's metadata names no model_file (re-ingest it)")


def recorded(given: Iterable[tuple[str, Any]]) -> dict[str, object]:
    """Resource parameters as a stage's provenance records them: ``@NAME``, where not the
    defaults (absent means the defaults, so that a resource gaining a parameter leaves every
    result made with its default fresh)."""
    return {f"@{name}": params_dict(p) for name, p in given if p != PARAMS.get(name)}


def key(name: str, meta: Mapping[str, str], params: Any = None) -> str:
    """Which version of the resource a stage uses: from the content it is made of and its
    parameters (``params``: None for the defaults)."""
    entry = _entry(name)  # a KeyError from the metadata is not an unknown resource
    _model_of(meta, name)
    return entry[0](meta, PARAMS.get(name) if params is None else params)


def provide(name: str, meta: Mapping[str, str], progress: Progress | None = None, params: Any = None) -> Any:
    entry = _entry(name)
    _model_of(meta, name)
    return entry[1](meta, progress, PARAMS.get(name) if params is None else params)
