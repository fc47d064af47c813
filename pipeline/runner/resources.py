"""What a stage needs besides channels, provided by the runner: a stage opens nothing.

A resource is named by a stage (``Stage.resources``) and is a pure function of the recording's
metadata. Its ``key`` says which version a stage used, from content (the model file's digest),
and goes into the stage's provenance, so a stage is stale when its model changes; ``provide``
returns the object, built once per process (:mod:`pipeline.models.model` keeps each prepared model).

- ``model``: :class:`LoadedModel` of the recording's model (shared: do not change its topology).
- ``rmr_model``: the model prepared for the muscle-redundancy solve (:func:`pipeline.models.model.load_for_rmr`).
- ``strain_model``: the model prepared for tendon strain (:func:`pipeline.models.model.load_for_strain`).
- ``strain_sliders``: the rotator-cuff sliders (:func:`pipeline.models.model.load_rotator_cuff_sliders`).
- ``strain_tables``: :class:`pipeline.models.strain_tables.StrainTables` of the recording's model.

Every :class:`LoadedModel` names its ``file`` and ``sha256`` so that worker processes can build
the same model for themselves (:mod:`pipeline.parallel.workers`).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Mapping

from pipeline.models import model, model_input
from pipeline.errors import PipelineError

Progress = Callable[[str, int, int], None]


@dataclass(frozen=True)
class LoadedModel:
    """A model as a stage gets it: the OpenSim objects and where they came from."""

    file: Path
    sha256: str
    info: model.ModelInfo
    model: Any  # opensim.Model (or StrainModel for the strain variants)
    state: Any  # its default opensim.State (None for the strain variants)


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


def _strain_tables_key(meta: Mapping[str, str]) -> str:
    from pipeline.models import strain_tables

    return strain_tables.cache_key(_sha(meta), strain_tables.Grid())


def _strain_tables(meta: Mapping[str, str], progress: Progress | None) -> Any:
    from pipeline.models import strain_tables

    path = _model_file(meta)
    model.verify(path, meta.get("model_sha256"))  # the recording's model (the tables load it only to build)
    tables, _, _ = strain_tables.load_or_build(path, progress=progress)
    return tables


def _model_key(variant: str) -> Callable[[Mapping[str, str]], str]:
    return lambda meta: f"{variant}:{_sha(meta)}"


_REGISTRY: dict[str, tuple[Callable[[Mapping[str, str]], str], Callable[[Mapping[str, str], Progress | None], Any]]] = {
    "model": (_model_key("model"), _loaded(lambda p, sha: model.load(p, sha))),
    "rmr_model": (_model_key("rmr"), _loaded(lambda p, sha: model.load_for_rmr(p, sha))),
    "strain_model": (_model_key("strain"), _loaded(lambda p, sha: (model.load_for_strain(p, sha), None))),
    "strain_sliders": (_model_key("sliders"), _loaded(lambda p, sha: (model.load_rotator_cuff_sliders(p, sha), None))),
    "strain_tables": (_strain_tables_key, _strain_tables),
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


def key(name: str, meta: Mapping[str, str]) -> str:
    entry = _entry(name)  # a KeyError from the metadata is not an unknown resource
    _model_of(meta, name)
    return entry[0](meta)


def provide(name: str, meta: Mapping[str, str], progress: Progress | None = None) -> Any:
    entry = _entry(name)
    _model_of(meta, name)
    return entry[1](meta, progress)
