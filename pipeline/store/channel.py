"""Typed channels: a named, timed series of values with one schema.

A :class:`Channel` is the in-memory form of one MCAP channel: ``n`` messages, each one frame
holding the same named values. The values are a float64 array of shape ``(n, k)`` for a
``scalar`` schema, ``(n, k, 3)`` for a ``vector3`` schema or ``(n, k, rows, cols)`` for a
``grid`` schema; NaN marks a missing value (a marker gap) and is only allowed where the schema
allows ``null``.

The schemas (``schemas/*.json``) say what a value is; on disk a recording stores each message as a
protobuf frame (:mod:`pipeline.store.encoding`, written and read by :mod:`pipeline.recording`). A live
journal, and recordings of earlier versions, hold JSON messages: an object ``{name: value, ...}``
(``{name: {"x", "y", "z"}}`` for vectors), validated against the channel's schema narrowed to
exactly the channel's names (:class:`RowEncoder`, :meth:`Channel.decode`). Either way a grid value
(a strain map) is stored quantised: its row-major little-endian integers (the schema's
``x-dtype``; base64 in JSON), value = integer x the channel's ``quantum`` attribute.
"""

from __future__ import annotations

import base64
import binascii
import hashlib
import json
import math
from dataclasses import dataclass, field
from functools import cache
from types import MappingProxyType
from typing import TYPE_CHECKING, Any, Callable, Mapping, Sequence

import fastjsonschema
import numpy as np
import numpy.typing as npt

import schemas

from pipeline.errors import ChannelError, PipelineError

if TYPE_CHECKING:  # pandas costs a command 0.4 s to import: only the table form needs it
    import pandas as pd

_AXES = ("x", "y", "z")


def channel_metadata(attrs: Mapping[str, Any], names: Sequence[str], units: Sequence[str],
                     grid_shape: Sequence[int] | None = None) -> dict[str, str]:
    """An MCAP channel record's metadata: the channel's attributes as text, its value names and
    units, and a grid channel's (plane_elv, shoulder_elv) shape."""
    meta = {k: str(v) for k, v in attrs.items()}
    meta["names"] = json.dumps(list(names))
    meta["units"] = json.dumps(list(units))
    if grid_shape is not None:
        meta["shape"] = json.dumps([int(n) for n in grid_shape])
    return meta


@dataclass(frozen=True, eq=False, init=False)
class Channel:
    """A timed series of named values of one schema.

    Parameters
    ----------
    topic : str
        MCAP topic, e.g. ``/markers`` or ``/reference/ik``.
    schema : str
        Schema name, e.g. ``pipeline.GeneralizedCoordinates`` (see :mod:`schemas`).
    names : tuple of str
        The named values of every frame, in order (markers, coordinates, muscles...).
    units : tuple of str
        One unit per name (a single string is repeated for all names).
    log_time_ns : ndarray of int64, shape (n,)
        Time of each frame in nanoseconds of the recording's own clock (trial time).
    values : ndarray of float64, shape (n, k), (n, k, 3) or (n, k, rows, cols)
    attrs : mapping of str to str
        Further channel metadata, e.g. ``sample_rate_hz`` or ``description``; a grid channel
        needs ``quantum`` (the value of one integer step).
    """

    topic: str
    schema: str
    names: tuple[str, ...]
    units: tuple[str, ...]
    log_time_ns: np.ndarray
    values: np.ndarray
    attrs: Mapping[str, str] = field(default_factory=dict)

    def __init__(self, topic: str, schema: str, names: Sequence[str], units: Sequence[str] | str,
                 log_time_ns: npt.ArrayLike, values: npt.ArrayLike, attrs: Mapping[str, str] | None = None):
        # Written out (not the dataclass's) so that ``units`` may be one string for all names
        # and the arrays any array-like, while the fields hold what __post_init__ checked.
        object.__setattr__(self, "topic", topic)
        object.__setattr__(self, "schema", schema)
        object.__setattr__(self, "names", names)
        object.__setattr__(self, "units", units)
        object.__setattr__(self, "log_time_ns", log_time_ns)
        object.__setattr__(self, "values", values)
        object.__setattr__(self, "attrs", {} if attrs is None else attrs)
        self.__post_init__()

    def __post_init__(self) -> None:
        names = tuple(self.names)
        units = (self.units,) * len(names) if isinstance(self.units, str) else tuple(self.units)
        t = np.ascontiguousarray(self.log_time_ns, dtype=np.int64)
        v = np.ascontiguousarray(self.values, dtype=np.float64)
        spec = _spec(self.schema, self.topic)
        expected_ndim = 4 if spec.grid else 3 if spec.vector else 2
        if len(set(names)) != len(names):
            raise ChannelError(self.topic, "duplicate value names")
        if len(units) != len(names):
            raise ChannelError(self.topic, f"{len(units)} units for {len(names)} names")
        bad_units = sorted(set(units) - set(spec.units))
        if bad_units:
            raise PipelineError(
                f"channel {self.topic}: unit {bad_units[0]!r} is not one of {list(spec.units)} "
                f"allowed by schema {self.schema}")
        if (v.ndim != expected_ndim or v.shape[0] != t.shape[0] or v.shape[1] != len(names)
                or (spec.vector and v.shape[2] != 3)):
            want = (f"(n, {len(names)}, rows, cols)" if spec.grid else f"(n, {len(names)}, 3)" if spec.vector
                    else f"(n, {len(names)})")
            raise PipelineError(
                f"channel {self.topic}: values of shape {v.shape} with {t.shape[0]} times, "
                f"schema {self.schema} needs {want}")
        if spec.grid:
            try:
                quantum = float(self.attrs["quantum"])
                assert quantum > 0
            except (KeyError, ValueError, AssertionError):
                raise ChannelError(self.topic, "a grid channel needs a positive 'quantum' attribute") from None
        if t.size and np.any(np.diff(t) < 0):
            raise ChannelError(self.topic, "times are not in increasing order")
        object.__setattr__(self, "names", names)
        object.__setattr__(self, "units", units)
        object.__setattr__(self, "log_time_ns", t)
        object.__setattr__(self, "values", v)
        object.__setattr__(self, "attrs", MappingProxyType(dict(self.attrs)))
        t.flags.writeable = False
        v.flags.writeable = False

    def __len__(self) -> int:
        return self.log_time_ns.shape[0]

    @property
    def time(self) -> np.ndarray:
        """Frame times in seconds."""
        return self.log_time_ns / 1e9

    def column(self, name: str) -> np.ndarray:
        try:
            return self.values[:, self.names.index(name)]
        except ValueError:
            raise PipelineError(f"channel {self.topic} has no value named {name!r}") from None

    def flat_columns(self) -> list[str]:
        if self.values.ndim == 4:
            raise ChannelError(self.topic, f"a grid channel ({self.schema}) has no table form")
        if self.values.ndim == 3:
            return [f"{n}.{a}" for n in self.names for a in _AXES]
        return list(self.names)

    def flat_units(self) -> list[str]:
        """The unit of each of :meth:`flat_columns` (a vector's three take its unit)."""
        if self.values.ndim == 3:
            return [u for u in self.units for _ in _AXES]
        return list(self.units)

    def to_dataframe(self) -> pd.DataFrame:
        """One row per frame: ``time`` (s) and one numeric column per named value.

        Vector values become three columns, ``<name>.x``, ``<name>.y``, ``<name>.z``.
        """
        import pandas as pd

        flat = self.values.reshape(len(self), -1)
        frame = pd.DataFrame(flat, columns=self.flat_columns())
        frame.insert(0, "time", self.time)
        return frame

    def channel_metadata(self) -> dict[str, str]:
        """What is stored in the MCAP channel record besides topic and schema."""
        return channel_metadata(self.attrs, self.names, self.units,
                                self.values.shape[2:] if self.values.ndim == 4 else None)

    def encode(self) -> list[bytes]:
        """One JSON message per frame, each validated against the schema."""
        encoder = RowEncoder(self.topic, self.schema, self.names, self.attrs)
        return [encoder.encode(row, i) for i, row in enumerate(self.values)]

    @classmethod
    def decode(cls, topic: str, schema: str, metadata: Mapping[str, str],
               log_time_ns: np.ndarray, messages: list[bytes]) -> "Channel":
        """Inverse of :meth:`encode`: validates every message against the schema."""
        try:
            names = tuple(json.loads(metadata["names"]))
            units = tuple(json.loads(metadata["units"]))
        except (KeyError, ValueError, TypeError):
            raise ChannelError(topic, "metadata lacks valid 'names'/'units'") from None
        spec = _spec(schema, topic)
        check = _validator(schema, names)
        n = len(messages)
        if spec.grid:
            return cls._decode_grid(topic, schema, spec, names, units, metadata, log_time_ns, messages, check)
        values = np.empty((n, len(names), 3) if spec.vector else (n, len(names)))
        for i, raw in enumerate(messages):
            try:
                msg = strict_json(raw)
                check(msg)
            except ValueError as exc:  # JSONDecodeError and JsonSchemaValueException
                raise PipelineError(
                    f"channel {topic}: message {i} violates schema {schema}: {_why(exc)}") from None
            if spec.vector:
                values[i] = [(math.nan,) * 3 if p is None else (p["x"], p["y"], p["z"])
                             for p in (msg[k] for k in names)]
            else:
                values[i] = [math.nan if msg[k] is None else msg[k] for k in names]
        attrs = {k: v for k, v in metadata.items() if k not in ("names", "units")}
        return cls(topic, schema, names, units, log_time_ns, values, attrs)

    @classmethod
    def _decode_grid(cls, topic: str, schema: str, spec: "_Spec", names: tuple[str, ...], units: tuple[str, ...],
                     metadata: Mapping[str, str], log_time_ns: np.ndarray, messages: list[bytes],
                     check: "Check") -> "Channel":
        try:
            shape = tuple(json.loads(metadata["shape"]))
            quantum = float(metadata["quantum"])
        except (KeyError, ValueError, TypeError):
            raise ChannelError(topic, "grid metadata lacks valid 'shape'/'quantum'") from None
        dtype = np.dtype(spec.dtype).newbyteorder("<")
        size = int(np.prod(shape)) * dtype.itemsize
        values = np.empty((len(messages), len(names)) + shape)
        for i, raw in enumerate(messages):
            try:
                msg = strict_json(raw)
                check(msg)
                blobs = [base64.b64decode(msg[k], validate=True) for k in names]
            except (ValueError, binascii.Error) as exc:
                raise ChannelError(topic, f"message {i} violates schema {schema}: {_why(exc)}") from None
            for j, blob in enumerate(blobs):
                if len(blob) != size:
                    raise ChannelError(topic, f"message {i}: grid {names[j]} has {len(blob)} bytes, "
                                              f"shape {list(shape)} of {spec.dtype} needs {size}")
                values[i, j] = np.frombuffer(blob, dtype=dtype).reshape(shape) * quantum
        attrs = {k: v for k, v in metadata.items() if k not in ("names", "units", "shape")}
        return cls(topic, schema, names, units, log_time_ns, values, attrs)

    def schema_bytes(self) -> bytes:
        return schema_bytes(self.schema, self.names, self.units)


class RowEncoder:
    """One frame at a time, the messages :meth:`Channel.encode` writes (a live recording
    encodes each frame as it is computed)."""

    def __init__(self, topic: str, schema: str, names: tuple[str, ...], attrs: Mapping[str, str] | None = None,
                 validate: bool = True):
        self.topic, self.names = topic, tuple(names)
        self.spec = _spec(schema, topic)
        self.check = _validator(schema, self.names) if validate else _no_check
        self.quantum = float((attrs or {})["quantum"]) if self.spec.grid else 0.0

    def encode(self, row: np.ndarray, index: int = 0) -> bytes:
        names, spec = self.names, self.spec
        msg: dict[str, Any]
        if spec.grid:
            ints = _quantise(np.asarray(row)[None], self.quantum, spec.dtype, self.topic)[0]
            msg = {n: base64.b64encode(g.tobytes()).decode("ascii") for n, g in zip(names, ints)}
        elif spec.vector:
            msg = {n: (None if math.isnan(p[0]) else dict(zip(_AXES, p))) for n, p in zip(names, np.asarray(row).tolist())}
        else:
            values = row.tolist() if isinstance(row, np.ndarray) else list(row)
            msg = dict(zip(names, values))
            if spec.nullable:
                msg = {k: (None if v != v else v) for k, v in msg.items()}  # NaN -> null
        return _dump(self.check, msg, self.topic, index)


# What checks one JSON message against its schema (raises a ValueError when it does not hold).
Check = Callable[[Any], Any]


def _no_check(msg: Any) -> None:
    return None


def _quantise(values: np.ndarray, quantum: float, dtype: str, topic: str) -> np.ndarray:
    q = np.rint(values / quantum)
    info = np.iinfo(np.dtype(dtype))
    if not np.isfinite(q).all() or q.min(initial=0) < info.min or q.max(initial=0) > info.max:
        raise ChannelError(topic, f"grid values outside what {dtype} steps of {quantum} can hold")
    return q.astype(np.dtype(dtype).newbyteorder("<"))


def digest_bytes(*parts: bytes) -> str:
    h = hashlib.sha256()
    for p in parts:
        h.update(len(p).to_bytes(8, "little"))
        h.update(p)
    return h.hexdigest()


# --- schema handling ---------------------------------------------------------------------


@dataclass(frozen=True)
class _Spec:
    vector: bool
    units: tuple[str, ...]
    nullable: bool
    grid: bool = False
    dtype: str = ""  # grid values: numpy integer dtype, stored little-endian


@cache
def _spec_by_name(schema: str) -> _Spec | None:
    try:
        doc = schemas.load(schema)
    except KeyError:
        return None
    value_type = doc["additionalProperties"].get("type", ())
    return _Spec(vector=doc.get("x-value") == "vector3", units=tuple(doc.get("x-units", ())),
                 nullable="null" in value_type, grid=doc.get("x-value") == "grid", dtype=doc.get("x-dtype", ""))


def _spec(schema: str, topic: str) -> _Spec:
    spec = _spec_by_name(schema)
    if spec is None:
        raise ChannelError(topic, f"unknown schema {schema!r} (known: {', '.join(schemas.names())})")
    return spec


def _narrowed(schema: str, names: tuple[str, ...], units: tuple[str, ...]) -> dict[str, Any]:
    """The type's schema narrowed to exactly this channel's names (with their units)."""
    doc = schemas.load(schema)
    value = doc.pop("additionalProperties")
    doc["properties"] = {n: {**value, "x-unit": u} for n, u in zip(names, units)}
    doc["required"] = list(names)
    doc["additionalProperties"] = False
    return doc


@cache
def schema_bytes(schema: str, names: tuple[str, ...], units: tuple[str, ...]) -> bytes:
    """What a recording stores as the channel's schema: self-describing, names and units
    included, so that Foxglove and other MCAP readers see the fields without our code."""
    return json.dumps(_narrowed(schema, names, units), sort_keys=True, separators=(",", ":")).encode()


@cache
def _validator(schema: str, names: tuple[str, ...]) -> Check:
    return fastjsonschema.compile(_narrowed(schema, names, ("",) * len(names)))


def _no_constant(token: str) -> float:
    raise ValueError(f"{token} is not a JSON number (a missing value is null, where the schema allows it)")


def _finite_float(text: str) -> float:
    value = float(text)
    if not math.isfinite(value):
        raise ValueError(f"{text[:40]} is not a finite number")
    return value


def _finite_int(text: str) -> int:
    value = int(text)  # (more than 4300 digits: a ValueError of its own)
    try:
        float(value)
    except OverflowError:
        raise ValueError(f"{text[:20]}... ({len(text)} digits) is beyond any finite double") from None
    return value


def strict_json(raw: bytes | str) -> Any:
    """JSON as the recordings mean it (messages and metadata values alike): Python's json reads
    NaN, Infinity and 1e999 (as infinity) too; a recording holds finite numbers, and null where
    a value is missing. Raises ValueError (RecursionError for nesting past the interpreter's)."""
    return json.loads(raw, parse_constant=_no_constant, parse_float=_finite_float, parse_int=_finite_int)


def _dump(check: Check, msg: dict[str, Any], topic: str, index: int) -> bytes:
    try:
        check(msg)
        return json.dumps(msg, allow_nan=False, separators=(",", ":")).encode()
    except ValueError as exc:
        raise ChannelError(topic, f"frame {index} violates its schema: {_why(exc)}") from None


def _why(exc: Exception) -> str:
    return str(getattr(exc, "message", exc)).splitlines()[0]
