"""Derived data a stage needs besides channels, provided by the runner (never opened by a stage).

A resource is named by a stage (``Stage.resources``) and is a pure function of the recording's
metadata: its ``key`` says which version a stage used (it goes into the stage's provenance, so a
rebuilt resource makes the stage stale) and ``provide`` returns the object, building and caching
it when needed.

- ``strain_tables``: :class:`pipeline.strain_tables.StrainTables` of the recording's model.
"""

from __future__ import annotations

from typing import Any, Callable, Mapping

from . import data, model
from .errors import PipelineError

Progress = Callable[[str, int, int], None]


def _model_file(meta: Mapping[str, str]):
    return data.path(meta["model_file"])


def _strain_tables_key(meta: Mapping[str, str]) -> str:
    from . import strain_tables

    sha = meta.get("model_sha256") or model.sha256_file(_model_file(meta))
    return strain_tables.cache_key(sha, strain_tables.Grid())


def _strain_tables(meta: Mapping[str, str], progress: Progress | None) -> Any:
    from . import strain_tables

    path = _model_file(meta)
    model.load(path, meta.get("model_sha256"))  # the recording's model, digest checked
    tables, _, _ = strain_tables.load_or_build(path, progress=progress)
    return tables


_REGISTRY = {"strain_tables": (_strain_tables_key, _strain_tables)}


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
