"""What a recording's metadata must hold before anything reads it as the truth: each is checked
when the file is opened, so a damaged or crafted value is one line naming the file and the key,
never a traceback later or a path followed out of its folder.

- ``channel_digests``: a JSON object of topic -> digest;
- a channel's ``names`` and ``units`` (JSON lists of strings) and ``sample_rate_hz`` (a positive
  number), where it has them;
- the ``recording`` record's files: ``model_file`` names a file *inside* the dataset folder
  (:func:`pipeline.data.inside`) or one of the recording's attachments (``attachment:NAME``),
  and ``model_sha256`` is a SHA-256 in hex (it names the model's file in the model store and
  keys every model resource, :mod:`pipeline.model_input`).

Provenance records are checked as they are read (:meth:`pipeline.provenance.Provenance.from_record`).
"""

from __future__ import annotations

import json
import math
import re
from pathlib import Path
from typing import Mapping

from .. import data
from ..errors import PipelineError
from .layout import ATTACHED_PREFIX, DIGESTS_META, RECORDING_META, Entry

_SHA256 = re.compile(r"[0-9a-f]{64}\Z")


def digests(path: Path, metadata: Mapping[str, Mapping[str, str]]) -> Mapping[str, str]:
    """The channel digests the recording stored (none for an earlier version's file)."""
    text = metadata.get(DIGESTS_META, {}).get("digests", "{}")
    try:
        stored = json.loads(text)
    except ValueError as exc:
        raise PipelineError(f"{path}: metadata {DIGESTS_META}.digests is not valid JSON ({exc})") from None
    if not isinstance(stored, dict) or not all(isinstance(v, str) for v in stored.values()):
        raise PipelineError(f"{path}: metadata {DIGESTS_META}.digests is not an object of topic -> digest")
    return stored


def metadata(path: Path, records: Mapping[str, Mapping[str, str]], entries: Mapping[str, Entry]) -> None:
    """Refuse metadata that later reads would trust: see the module docstring."""
    recording = records.get(RECORDING_META, {})
    model_file = recording.get("model_file")
    if model_file is not None and not model_file.startswith(ATTACHED_PREFIX) and not data.inside(model_file):
        raise PipelineError(f"{path}: metadata {RECORDING_META}.model_file {model_file!r} is not a path inside the "
                            f"dataset folder (relative, without '..')")
    sha = recording.get("model_sha256")
    if sha and not _SHA256.match(sha):
        raise PipelineError(f"{path}: metadata {RECORDING_META}.model_sha256 {sha[:80]!r} is not a SHA-256 in hex")
    for topic, e in entries.items():
        for key in ("names", "units"):
            if key in e.metadata:
                _strings(path, topic, key, e.metadata[key])
        rate = e.metadata.get("sample_rate_hz")
        if rate is not None:
            try:
                ok = math.isfinite(float(rate)) and float(rate) > 0
            except ValueError:
                ok = False
            if not ok:
                raise PipelineError(f"{path}: channel {topic}: metadata sample_rate_hz {rate[:40]!r} is not a positive "
                                    f"number")


def _strings(path: Path, topic: str, key: str, text: str) -> None:
    try:
        value = json.loads(text)
    except ValueError:
        value = None
    if not isinstance(value, list) or not all(isinstance(v, str) for v in value):
        raise PipelineError(f"{path}: channel {topic}: metadata {key} is not a JSON list of strings")
