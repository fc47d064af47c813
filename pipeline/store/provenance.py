"""Why a result is what it is: the one place that says what provenance holds and how its
digests are made, for stages, sinks (the Rerun view) and live mode alike.

A result's provenance is its producer's name, its code version (a version string and the digest
of its module's import closure, :mod:`pipeline.runner.codeversion`), its parameters and their digest,
the digests of every input (channels, the recording's metadata, resources such as the model),
and the digests of what it wrote. A result is fresh when the provenance it was written with
equals what its producer would record now.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

from pipeline.runner import codeversion
from pipeline.errors import PipelineError


@dataclass(frozen=True)
class Provenance:
    """Why a stage's channels (or a sink's file) are what they are."""

    stage: str
    code_version: str
    params: Mapping[str, object]
    params_digest: str
    inputs: Mapping[str, str]  # topic (or "@recording", "@resource/NAME") -> digest
    outputs: Mapping[str, str]  # topic (or file name) -> digest

    def to_record(self) -> dict[str, str]:
        return {
            "stage": self.stage,
            "code_version": self.code_version,
            "params": json.dumps(self.params, sort_keys=True),
            "params_digest": self.params_digest,
            "inputs": json.dumps(dict(self.inputs), sort_keys=True),
            "outputs": json.dumps(dict(self.outputs), sort_keys=True),
        }

    @classmethod
    def from_record(cls, data: Mapping[str, str], where: str = "") -> "Provenance":
        """The provenance a record holds (as :meth:`to_record` wrote it), checked: a damaged or
        crafted record is a one-line error (``where``: the file and record it came from)."""
        if not isinstance(data, Mapping):
            raise PipelineError(f"{where or 'provenance record'}: not an object of fields")
        where = where or f"provenance record {data.get('stage', '?')!r}"
        try:
            fields = {k: data[k] for k in ("stage", "code_version", "params", "params_digest", "inputs", "outputs")}
        except KeyError as exc:
            raise PipelineError(f"{where}: no {exc.args[0]!r}") from None
        decoded = {}
        for key in ("params", "inputs", "outputs"):
            try:
                decoded[key] = json.loads(fields[key])
            except (TypeError, ValueError) as exc:
                raise PipelineError(f"{where}: {key} is not valid JSON ({exc})") from None
            except RecursionError:  # a crafted value thousands of levels deep
                raise PipelineError(f"{where}: {key} is nested too deeply to be a stage's record") from None
            if not isinstance(decoded[key], dict):
                raise PipelineError(f"{where}: {key} is not a JSON object")
        for key in ("inputs", "outputs"):  # name -> digest
            if not all(isinstance(v, str) for v in decoded[key].values()):
                raise PipelineError(f"{where}: {key} is not an object of name -> digest")
        for key in ("stage", "code_version", "params_digest"):
            if not isinstance(fields[key], str):
                raise PipelineError(f"{where}: {key} is not text")
        return cls(stage=fields["stage"], code_version=fields["code_version"], params=decoded["params"],
                   params_digest=fields["params_digest"], inputs=decoded["inputs"], outputs=decoded["outputs"])


def params_dict(params: Any) -> dict[str, Any]:
    """A frozen dataclass of parameters as plain JSON values."""
    return json.loads(json.dumps(dataclasses.asdict(params), sort_keys=True, default=str))


def params_digest(name: str, params: Mapping[str, Any]) -> str:
    """The digest of a producer's parameters (as :func:`params_dict` gives them)."""
    text = json.dumps({"stage": name, "params": params}, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def code_version(version: str, module: str) -> str:
    """``VERSION+DIGEST``: the digest covers ``module`` and every project module it imports."""
    return f"{version}+{codeversion.digest(module)}"


def file_digest(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()[:16]


# --- a sink's file: its provenance beside it ---------------------------------------------------


def sidecar_path(out: Path) -> Path:
    """Where a sink's output ``out`` keeps its provenance: ``out`` + ``.provenance.json``."""
    return out.with_name(out.name + ".provenance.json")


def read_sidecar(out: Path) -> Provenance | None:
    """The provenance a sink left beside ``out`` (None when there is none, or it is unreadable:
    the output is then stale, never trusted)."""
    try:
        return Provenance.from_record(json.loads(sidecar_path(out).read_text()))
    except (OSError, ValueError, PipelineError):
        return None


def write_sidecar(out: Path, prov: Provenance) -> None:
    """Write ``out``'s provenance atomically (after ``out`` itself is in place)."""
    path = sidecar_path(out)
    tmp = path.with_name(f".{path.name}.partial")
    tmp.write_text(json.dumps(prov.to_record(), sort_keys=True, indent=1))
    os.replace(tmp, path)
