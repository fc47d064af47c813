"""What a recording's metadata must hold before anything reads it as the truth: each is checked
when the file is opened, so a damaged or crafted value is one line naming the file and the key,
never a traceback later or a path followed out of its folder.

Every value that later code parses (JSON in a string, a number in a string) is parsed here once,
strictly (no NaN or Infinity, at most :data:`MAX_DEPTH` levels of nesting), and checked for the
kind of value its readers take:

- ``channel_digests``: a JSON object of topic -> digest;
- a channel's ``names`` and ``units`` (JSON lists of strings, as many units as names, and as
  many names as its frames' schema has fields), ``sample_rate_hz`` (a rate in
  [:data:`MIN_RATE_HZ`, :data:`MAX_RATE_HZ`]), a grid's ``shape``, ``quantum`` and axes, a
  view's ``threshold_pct`` and ``elements``, where it has them;
- the ``recording`` record: ``ik_marker_weights`` (marker -> finite positive weight), ``session``
  and ``simulation`` (JSON objects), the rates, phases and other numbers its readers convert,
  its JSON lists, its epoch (``epoch_ns``, and the robot ingest's ``start_stamp_ns``: a time in
  ns, :mod:`pipeline.recording.clock`); ``model_file`` names a file *inside* the dataset folder
  (:func:`pipeline.models.data.inside`) or one of the recording's attachments (``attachment:NAME``),
  and ``model_sha256`` is a SHA-256 in hex (it names the model's file in the model store and
  keys every model resource, :mod:`pipeline.models.model_input`);
- the ``live`` record's ``params`` (a JSON object: the live run's parameters).

Each record is then checked against the digest the writer stored of it, where it stored one
(:func:`metadata_digests`: MCAP gives metadata no CRC). Provenance records are checked as they are read (:meth:`pipeline.store.provenance.Provenance.from_record`).
"""

from __future__ import annotations

import json
import math
import re
from pathlib import Path
from typing import Callable, Mapping

from pipeline.models import data
from pipeline.store import encoding
from pipeline.store.channel import strict_json
from pipeline.errors import PipelineError
from pipeline.numbers import NotANumber, parse_float
from pipeline.recording import clock
from pipeline.recording.digests import metadata_digest
from pipeline.recording.layout import ATTACHED_PREFIX, DIGESTS_META, JOURNAL_META, RECORDING_META, Entry

_SHA256 = re.compile(r"[0-9a-f]{64}\Z")
MAX_DEPTH = 32  # of a JSON value in metadata (the deepest the pipeline writes is 3)
# A channel's rate: a millihertz (one sample in 17 minutes) to a megahertz; beyond either a
# stored rate is damage, and arithmetic on it (periods, filter designs) overflows.
MIN_RATE_HZ, MAX_RATE_HZ = 1e-3, 1e6


class _Bad(ValueError):
    """A metadata value is not what its readers take (the message says what it is instead)."""


def parse_json(text: str) -> object:
    """One strict JSON parse of a metadata value: finite numbers only, nesting bounded (a
    crafted value 100000 levels deep is refused, never a RecursionError later)."""
    try:
        value = strict_json(text)
    except RecursionError:
        raise _Bad(f"is nested deeper than {MAX_DEPTH} levels") from None
    except ValueError as exc:
        raise _Bad(f"is not valid JSON ({str(exc).splitlines()[0][:120]})") from None
    if _depth(value) > MAX_DEPTH:
        raise _Bad(f"is nested deeper than {MAX_DEPTH} levels")
    return value


def _depth(value: object) -> int:
    """How deeply a parsed JSON value nests (iteratively: no recursion limit)."""
    deepest, todo = 0, [(value, 1)]
    while todo:
        v, d = todo.pop()
        if isinstance(v, (list, dict)):
            deepest = max(deepest, d)
            if d <= MAX_DEPTH:
                todo.extend((x, d + 1) for x in (v.values() if isinstance(v, dict) else v))
    return deepest


def _number(v: object) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


# The kinds of value: each takes the text and returns nothing, or raises _Bad saying what is wrong.
def json_object(text: str) -> None:
    if not isinstance(parse_json(text), dict):
        raise _Bad("is not a JSON object")


def json_any(text: str) -> None:
    parse_json(text)


def strings(text: str) -> None:
    value = parse_json(text)
    if not isinstance(value, list) or not all(isinstance(v, str) for v in value):
        raise _Bad("is not a JSON list of strings")


def numbers(text: str) -> None:
    value = parse_json(text)
    if not isinstance(value, list) or not all(_number(v) for v in value):
        raise _Bad("is not a JSON list of finite numbers")


def marker_weights(text: str) -> None:
    value = parse_json(text)
    if not isinstance(value, dict):
        raise _Bad("is not a JSON object of marker name -> weight")
    for name, w in value.items():
        if not _number(w) or not w > 0:
            raise _Bad(f"gives marker {name[:40]!r} the weight {json.dumps(w)[:40]} (a weight is a finite positive number)")


def finite(text: str) -> None:
    try:
        parse_float(text)
    except NotANumber as wrong:
        raise _Bad(f"{text[:40]!r} {wrong}") from None


def rate(text: str) -> None:
    try:
        value = parse_float(text)
        ok = MIN_RATE_HZ <= value <= MAX_RATE_HZ
    except ValueError:
        ok = False
    if not ok:
        raise _Bad(f"{text[:40]!r} is not a rate in Hz from {MIN_RATE_HZ:g} to {MAX_RATE_HZ:g}")


def ns_time(text: str) -> None:
    try:
        clock.parse_ns(text)
    except ValueError as exc:
        raise _Bad(str(exc)) from None


def optional(kind: Callable[[str], None]) -> Callable[[str], None]:
    """A value that may also be empty (unknown)."""
    return lambda text: None if text == "" else kind(text)


def boolean(text: str) -> None:
    if text not in ("true", "false"):
        raise _Bad(f"{text[:40]!r} is neither 'true' nor 'false'")


def shape(text: str) -> None:
    value = parse_json(text)
    if not (isinstance(value, list) and len(value) == 2 and all(isinstance(n, int) and not isinstance(n, bool)
                                                                   and 0 < n <= 1 << 20 for n in value)):
        raise _Bad("is not a JSON list of two positive integers (rows, columns)")


def positive(text: str) -> None:
    try:
        ok = parse_float(text) > 0
    except NotANumber:
        ok = False
    if not ok:
        raise _Bad(f"{text[:40]!r} is not a positive number")


# What each record's values must be, by key (keys not listed are text, read as text).
RECORDING_KEYS: dict[str, Callable[[str], None]] = {
    "ik_marker_weights": marker_weights,
    "session": json_object,
    "simulation": json_object,
    "topic_report": json_object,
    "ignored_topics": json_any,
    "source_files": strings,
    "warnings": strings,
    "ill_defined_coordinates": strings,
    "arm_hanging": boolean,
    "marker_rate_hz": rate,
    "emg_rate_hz": rate,
    "rate_hz": rate,
    "phase_start_s": finite,
    "phase_peak_s": finite,
    "phase_end_s": finite,
    "load_kg": finite,
    "stiffness_n_per_m": optional(finite),
    clock.EPOCH_KEY: ns_time,
    clock.ROS_START_KEY: ns_time,
}
LIVE_KEYS: dict[str, Callable[[str], None]] = {"params": json_object}
CHANNEL_KEYS: dict[str, Callable[[str], None]] = {
    "names": strings,
    "units": strings,
    "sample_rate_hz": rate,
    "shape": shape,
    "quantum": positive,
    "plane_elv_deg": numbers,
    "shoulder_elv_deg": numbers,
    "threshold_pct": numbers,
    "elements": strings,
}


def _digest_map(path: Path, records: Mapping[str, Mapping[str, str]], key: str, of: str) -> dict[str, str] | None:
    """The ``channel_digests`` record's ``key``: a JSON object of ``of`` -> digest (None when absent)."""
    text = records.get(DIGESTS_META, {}).get(key)
    if text is None:
        return None
    try:
        stored = parse_json(text)
    except _Bad as exc:
        raise PipelineError(f"{path}: metadata {DIGESTS_META}.{key} {exc}") from None
    if not isinstance(stored, dict) or not all(isinstance(v, str) for v in stored.values()):
        raise PipelineError(f"{path}: metadata {DIGESTS_META}.{key} is not an object of {of} -> digest")
    return stored


def digests(path: Path, metadata: Mapping[str, Mapping[str, str]]) -> Mapping[str, str]:
    """The channel digests the recording stored (none for an earlier version's file)."""
    return _digest_map(path, metadata, "digests", "topic") or {}


def metadata_digests(path: Path, records: Mapping[str, Mapping[str, str]]) -> None:
    """Each metadata record as it was written: the digests the writer stored of them (a file of
    an earlier version stored none), see :mod:`pipeline.recording.digests`."""
    stored = _digest_map(path, records, "metadata", "record")
    if stored is None:
        return
    for name in sorted(set(records) - {DIGESTS_META} | set(stored)):
        if name not in records:
            raise PipelineError(f"{path}: metadata record {name} is missing (the file was altered outside the pipeline)")
        if name not in stored:
            raise PipelineError(f"{path}: metadata record {name} was not written with the recording (the file was "
                                "altered outside the pipeline)")
        if metadata_digest(records[name]) != stored[name]:
            raise PipelineError(f"{path}: metadata record {name} differs from its stored digest (the file was altered "
                                "outside the pipeline)")


def metadata(path: Path, records: Mapping[str, Mapping[str, str]], entries: Mapping[str, Entry]) -> None:
    """Refuse metadata that later reads would trust: see the module docstring."""
    recording = records.get(RECORDING_META, {})
    _values(f"{path}: metadata {RECORDING_META}", recording, RECORDING_KEYS)
    _values(f"{path}: metadata {JOURNAL_META}", records.get(JOURNAL_META, {}), LIVE_KEYS)
    model_file = recording.get("model_file")
    if model_file is not None and not model_file.startswith(ATTACHED_PREFIX) and not data.inside(model_file):
        raise PipelineError(f"{path}: metadata {RECORDING_META}.model_file {model_file!r} is not a path inside the "
                            f"dataset folder (relative, without '..')")
    sha = recording.get("model_sha256")
    if sha and not _SHA256.match(sha):
        raise PipelineError(f"{path}: metadata {RECORDING_META}.model_sha256 {sha[:80]!r} is not a SHA-256 in hex")
    for topic, e in entries.items():
        _values(f"{path}: channel {topic}: metadata", e.metadata, CHANNEL_KEYS, dotted=False)
        _fields(path, e)


def _values(where: str, record: Mapping[str, str], kinds: Mapping[str, Callable[[str], None]],
            dotted: bool = True) -> None:
    for key, kind in kinds.items():
        if key in record:
            try:
                kind(record[key])
            except _Bad as exc:
                raise PipelineError(f"{where}{'.' if dotted else ' '}{key} {exc}") from None


def _fields(path: Path, e: Entry) -> None:
    """A channel's names and units agree with each other and, for protobuf frames, with the
    fields of the schema stored beside them (which the names made when it was written)."""
    if "names" not in e.metadata:
        return
    names = json.loads(e.metadata["names"])  # checked above
    where = f"{path}: channel {e.topic}: metadata"
    if "units" in e.metadata and len(json.loads(e.metadata["units"])) != len(names):
        raise PipelineError(f"{where} units: {len(json.loads(e.metadata['units']))} units for {len(names)} names")
    if len(set(names)) != len(names):
        raise PipelineError(f"{where} names repeats a name")
    if e.message_encoding != encoding.MESSAGE_ENCODING:
        return  # JSON messages (an earlier version's, a journal's) are checked as they are decoded
    grid = json.loads(e.metadata["shape"]) if "shape" in e.metadata else None
    try:
        schema_data = encoding.codec(e.schema.name, tuple(names), None if grid is None else tuple(grid)).schema_data()
    except PipelineError:
        return  # an unknown schema: refused when the channel is read
    if schema_data != bytes(e.schema.data):
        raise PipelineError(f"{where} names ({len(names)}) do not match the fields of its stored schema "
                            f"{e.schema.name} (the file was altered outside the pipeline)")
