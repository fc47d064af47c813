"""The model as an input of a recording: which musculoskeletal model its stages use.

A recording names its model in its ``recording`` metadata:

- ``model_file``: a file of the dataset (``model/TSM_subject_noWeight.osim``), or
  ``attachment:model.osim`` for a model kept *in* the recording (an MCAP attachment: a scaled or
  perturbed, patient-specific model travels with the recording it belongs to);
- ``model_sha256``: the file's digest, which keys every model resource, so a changed model makes
  exactly what depends on it stale (:mod:`pipeline.runner.resources`);
- ``model_name``: the name the user gave the file (shown, never used to find it).

OpenSim reads a model from a file, so an attached model is written once, by digest, into the
project's model store (``<cache>/models/<sha256>.osim``) before a stage needs it
(:func:`materialise`). The store is a cache: a recording restores its model to it.
"""

from __future__ import annotations

import hashlib
import re
import time
from pathlib import Path
from typing import Mapping, Sequence

from pipeline.store import atomic
from pipeline.models import data, model
from pipeline.errors import PipelineError

ATTACHMENT = "model.osim"
ATTACHED = f"attachment:{ATTACHMENT}"  # pipeline.recording.layout's ATTACHED_PREFIX + the name
MEDIA_TYPE = "application/vnd.opensim.osim+xml"
DATASET_MODELS = {"no-load": model.MODEL_NO_LOAD, "2kg": model.MODEL_2KG}
GH_MARKERS = ("Glenoid_Center", "HumHead_Center", "Glenoid_Edge")  # the stability cone's (rmr)
_SHA256 = re.compile(r"[0-9a-f]{64}\Z")


def store() -> Path:
    return data.cache_dir() / "models"


def path_of(meta: Mapping[str, str]) -> Path:
    """The model file a recording's metadata names (an attached model: its copy in the store,
    which :func:`materialise` writes)."""
    if "model_file" not in meta:
        raise PipelineError("the recording's metadata names no model_file (re-ingest it)")
    if meta["model_file"] == ATTACHED:
        sha = meta.get("model_sha256", "")
        p = store() / f"{sha}.osim"
        if not _SHA256.match(sha):  # it names a file in the store: a crafted value must not leave it
            raise PipelineError(f"the recording's model_sha256 {sha[:80]!r} is not a SHA-256 in hex")
        if not p.is_file():
            raise PipelineError(f"attached model {meta.get('model_name', ATTACHMENT)} ({sha[:12]}) is not in the "
                                f"model store {store()}: `pipeline run` on its recording restores it")
        return p
    return data.path(meta["model_file"])


def materialise(recording) -> None:
    """Put a recording's attached model into the store (a no-op for a dataset model, or when the
    store has it already). ``recording``: a :class:`pipeline.recording.Recording`."""
    meta = recording.recording_metadata
    if meta.get("model_file") != ATTACHED:
        return
    sha = _digest_of(recording)
    target = store() / f"{sha}.osim"
    if target.is_file() and model.sha256_file(target) == sha:
        return
    content = recording.attachment(ATTACHMENT).data
    _write_store(content, sha, f"{recording.path}: attachment {ATTACHMENT}")


def attached(recording) -> bytes | None:
    """The model a recording keeps (its attachment, checked against ``model_sha256``), or None
    when it names a dataset model: what a rewrite of the recording must carry over."""
    if recording.recording_metadata.get("model_file") != ATTACHED:
        return None
    sha = _digest_of(recording)
    content = recording.attachment(ATTACHMENT).data
    if hashlib.sha256(content).hexdigest() != sha:
        raise PipelineError(f"{recording.path}: attachment {ATTACHMENT}: digest differs from the recording's "
                            f"model_sha256 {sha[:12]}")
    return content


def stored(meta: Mapping[str, str]) -> bytes | None:
    """The model that metadata naming an attached model means, from the store (checked against
    ``model_sha256``), or None for a dataset model: what a recording written from that metadata
    attaches (a live journal, whose model went into the store before the session, :func:`naming`)."""
    if meta.get("model_file") != ATTACHED:
        return None
    path = path_of(meta)
    content = path.read_bytes()
    if hashlib.sha256(content).hexdigest() != meta["model_sha256"]:
        raise PipelineError(f"{path}: the model store's copy differs from its digest (remove it; "
                            f"`pipeline run` on a recording that keeps the model restores it)")
    return content


def _digest_of(recording) -> str:
    sha = recording.recording_metadata.get("model_sha256", "")
    if not _SHA256.match(sha):
        raise PipelineError(f"{recording.path}: metadata recording.model_sha256 {sha[:80]!r} is not a SHA-256 in hex")
    return sha


def _write_store(content: bytes, sha: str, what: str) -> Path:
    if hashlib.sha256(content).hexdigest() != sha:
        raise PipelineError(f"{what}: digest differs from the recording's model_sha256 {sha[:12]}")
    target = store() / f"{sha}.osim"
    with atomic.replacing(target) as tmp:  # content-addressed: concurrent writers write the same bytes
        tmp.write_bytes(content)
    return target


def resolve(value: str, option: str = "--model") -> Path:
    """An option naming a model: a dataset model's short name (no-load, 2kg) or a .osim file."""
    if value in DATASET_MODELS:
        return data.path(DATASET_MODELS[value])
    p = Path(value)
    if p.is_dir():
        raise PipelineError(f"option {option} {value}: is a folder, not an .osim file")
    if not p.is_file():
        raise PipelineError(f"option {option} {value}: no such file (an .osim file, or one of {', '.join(DATASET_MODELS)})")
    return p


def check_usable(path: Path, markers: Sequence[str] = (), coordinates: Sequence[str] | None = None) -> model.ModelInfo:
    """The model's names, or a one-line error naming what the stages need and it lacks: the
    generic model's coordinates (the kinematics, the robot's mapping and the maps are written in
    them), the rotator-cuff elements (strain), the glenohumeral markers (the stability cone) and
    the recording's own markers (IK)."""
    info = model.info(path)
    wanted = tuple(coordinates) if coordinates is not None else model.info(data.path(model.MODEL_NO_LOAD)).coordinates
    lacks = [f"coordinate {c}" for c in wanted if c not in info.coordinates]
    lacks += [f"rotator-cuff element {m}" for m in model.ROTATOR_CUFF if m not in info.muscles]
    lacks += [f"marker {m}" for m in (*GH_MARKERS, *markers) if m not in info.markers]
    if lacks:
        more = f" (and {len(lacks) - 3} more)" if len(lacks) > 3 else ""
        raise PipelineError(f"{path}: the stages cannot use this model: it has no {', '.join(lacks[:3])}{more}")
    return info


def check_for(recording, path: Path) -> model.ModelInfo:
    """:func:`check_usable` for one recording: with the markers its IK needs."""
    from pipeline.catalogue import MARKERS

    return check_usable(path, recording.info(MARKERS.topic).names if MARKERS.topic in recording else ())


def _dataset_name(sha: str) -> str | None:
    """The dataset's path of the model with this digest, if it is one of the dataset's."""
    return next((rel for rel in DATASET_MODELS.values() if model.sha256_file(data.path(rel)) == sha), None)


def naming(path: Path) -> dict[str, str]:
    """The ``recording`` metadata that makes the model at ``path`` a recording's (``model_file``,
    ``model_sha256``, ``model_name``): a dataset model by its path in the dataset; any other as
    the recording's attachment, put into the store now, where the stages find it. The model is
    checked first (:func:`check_usable`, a robot session's: no markers)."""
    check_usable(path)
    content = Path(path).read_bytes()  # once: the digest is of the bytes the store keeps
    sha = hashlib.sha256(content).hexdigest()
    dataset_name = _dataset_name(sha)
    if dataset_name is None:
        _write_store(content, sha, str(path))
    return {"model_file": dataset_name or ATTACHED, "model_sha256": sha, "model_name": Path(path).name}


def assign(recording, path: Path):
    """Make ``path`` the recording's model; returns the new snapshot (the same one when it is its
    model already). A dataset model is named by its path in the dataset; any other is attached.
    The raw channels are copied byte for byte; every stage that uses the model becomes stale
    (its digest is in the recording's metadata and in every model resource's key)."""
    from pipeline.store.provenance import Provenance
    from pipeline.recording import stage_writer

    meta = dict(recording.recording_metadata)
    sha = model.sha256_file(path)
    check_for(recording, path)
    if meta.get("model_sha256") == sha:
        return recording
    dataset_name = _dataset_name(sha)
    meta.update(model_file=dataset_name or ATTACHED, model_sha256=sha, model_name=Path(path).name)
    records = {k: dict(v) for k, v in recording.metadata.items()}
    records["recording"] = meta
    prov = Provenance("model", "1", {"model_name": Path(path).name}, sha[:16], {"@model": sha}, {})
    with stage_writer(recording, "model") as writer:
        if dataset_name is None:
            writer.attach(ATTACHMENT, MEDIA_TYPE, Path(path).read_bytes(), time.time_ns())
        else:
            writer.detach(ATTACHMENT)
        new = writer.commit(prov, records)
    materialise(new)
    return new
