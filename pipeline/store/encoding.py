"""Compact binary frames for numeric channels: protobuf messages of one fixed layout per channel.

A channel's frames are protobuf messages (MCAP message encoding ``protobuf``) whose type is
described by the schema stored in the recording (MCAP schema encoding ``protobuf``: a
serialized ``google.protobuf.FileDescriptorSet``), so Foxglove, the ``mcap`` CLI and
``mcap_protobuf`` decode them without this project's code. Our own reader and writer do not go
through a protobuf library: every field is always written, so every message of a channel has
the same length and the same bytes at the same places (tags, lengths), and a whole chunk of
messages is a ``(n, message_size)`` uint8 array that numpy encodes and decodes in a few strided
copies, with no Python loop per message.

Layout (``k`` named values, in the channel's name order):

- The message type's full name is the pipeline type, e.g. ``pipeline.ActuatorControls``; it is
  defined in a file ``pipeline.ActuatorControls.proto``, package ``pipeline``, syntax
  ``proto3``.
- One field per name, field numbers ``1..k`` in name order, written in that order. The field
  name is the value's name where that is a protobuf identifier (``[A-Za-z_][A-Za-z0-9_]*``);
  otherwise it is sanitised: every other character becomes ``_``, a leading digit gets a ``_``
  prefix, and a name that then collides with another field gets the first free suffix ``_2``,
  ``_3``, ... (names that were already identifiers keep themselves; the others are suffixed in
  name order). Every field's ``json_name`` is the original name. The true names stay in the
  channel metadata (``names``); the codec works by position.
- ``scalar`` values: ``double`` (wire type I64): the tag (varint), then 8 bytes little-endian.
  NaN is written as NaN (a missing value, where the schema allows ``null``).
- ``vector3`` values: a message ``Vector3 {double x = 1; double y = 2; double z = 3;}`` nested
  in the channel's message type (``pipeline.MarkerPositions.Vector3``: nested, so the files of
  different types never define the same symbol), field wire type LEN: the tag, the length byte
  27, then the three I64 fields. NaN x/y/z means missing (a marker gap).
- ``grid`` values: ``bytes``: the tag, the varint length, then the row-major little-endian
  integers of the schema's ``x-dtype`` (the quantised grid; shape and quantum are channel
  metadata).
- Tags of field numbers 16..2047 take two bytes (2048 and above three), so fields do not all
  start at multiples of one stride; the layout groups fields by tag length into blocks of equal
  segments, and each block is one strided numpy view.

Values are checked as :class:`pipeline.store.channel.RowEncoder` checks the JSON form, so the two
encodings accept and reject the same data: no infinities; NaN only where the schema allows
``null``; a point whose x is NaN is missing (all of x, y, z are written NaN), and a point with a
finite x needs finite y and z. Decoding checks every message's tag and length bytes against the
layout, so a message from another writer (which may omit zero fields or reorder them) or a
corrupted one is refused with a one-line :class:`PipelineError`, never misread.
"""

from __future__ import annotations

import functools
import re
from dataclasses import dataclass
from typing import Sequence

import numpy as np
from google.protobuf import descriptor_pb2

from pipeline.errors import PipelineError

SCHEMA_ENCODING = "protobuf"
MESSAGE_ENCODING = "protobuf"

VALUE_KINDS = ("scalar", "vector3", "grid")

_WIRE_I64 = 1
_WIRE_LEN = 2
_IDENTIFIER = re.compile(r"[A-Za-z_][A-Za-z0-9_]*\Z")
_NOT_IDENTIFIER_CHAR = re.compile(r"[^A-Za-z0-9_]")
# Field numbers 19000-19999 are reserved by protobuf itself; no channel comes near them.
_MAX_FIELDS = 18999
_VECTOR3 = "Vector3"
# A Vector3 message: three fields of a one-byte tag and an 8-byte double.
_VECTOR3_SIZE = 27
# The constant bytes of an encoded Vector3: x, y and z's tags at offsets 0, 9 and 18.
_VECTOR3_TAGS = ((0, 0x09), (9, 0x11), (18, 0x19))

_FD = descriptor_pb2.FieldDescriptorProto


def _varint(value: int) -> bytes:
    """Protobuf base-128 varint of a non-negative integer."""
    out = bytearray()
    while True:
        low, value = value & 0x7F, value >> 7
        if value:
            out.append(low | 0x80)
        else:
            out.append(low)
            return bytes(out)


def field_names(names: Sequence[str], reserved: Sequence[str] = ()) -> tuple[str, ...]:
    """The protobuf field name of each value name (see the module docstring for the rule).

    Parameters
    ----------
    names : sequence of str
        The channel's value names, unique.
    reserved : sequence of str
        Identifiers no field may take (a nested type's name: it shares the message's scope).
    """
    used = set(reserved) | {n for n in names if _IDENTIFIER.match(n) and n not in reserved}
    out = []
    for name in names:
        if _IDENTIFIER.match(name) and name not in reserved:
            out.append(name)
            continue
        base = _NOT_IDENTIFIER_CHAR.sub("_", name) or "_"
        if base[0].isdigit():
            base = "_" + base
        candidate, suffix = base, 2
        while candidate in used:
            candidate, suffix = f"{base}_{suffix}", suffix + 1
        used.add(candidate)
        out.append(candidate)
    return tuple(out)


@dataclass(frozen=True)
class _Block:
    """Consecutive fields whose segments (tag, length, value) have the same size: the values of
    a block are one strided view of the messages."""

    first: int  # index of the block's first field
    count: int  # fields in the block
    start: int  # byte offset of the first field's segment in a message
    segment: int  # bytes per field
    at: int  # byte offset of the value inside a segment


class FrameCodec:
    """The protobuf wire form of one channel's frames: every field always written, so every
    message of a channel has the same length and layout and whole chunks encode/decode as numpy
    arrays (no Python loop per message).

    Parameters
    ----------
    schema : str
        The pipeline type, which is also the message's full protobuf name, e.g.
        ``pipeline.ActuatorControls``.
    names : tuple of str
        The channel's value names, in order (field numbers 1..k).
    value : str
        ``scalar``, ``vector3`` or ``grid`` (the schema's ``x-value``).
    grid_shape : (int, int), optional
        A grid channel's (rows, cols); required for ``grid`` and only for it.
    grid_dtype : str
        A grid channel's integer dtype (the schema's ``x-dtype``, e.g. ``uint16``).
    nullable : bool
        Whether NaN (JSON ``null``) is allowed in ``scalar`` values; vector3 gaps are always
        allowed, as the vector3 schema allows ``null``.
    """

    def __init__(self, schema: str, names: tuple[str, ...], value: str,
                 grid_shape: Sequence[int] | None = None, grid_dtype: str = "", *, nullable: bool = True):
        names = tuple(names)
        package, _, message = schema.rpartition(".")
        if not _IDENTIFIER.match(message) or not all(_IDENTIFIER.match(p) for p in package.split(".") if package):
            raise PipelineError(f"schema {schema!r}: not a protobuf message name (package.Message)")
        if value not in VALUE_KINDS:
            raise PipelineError(f"schema {schema}: value kind {value!r} is not one of {list(VALUE_KINDS)}")
        if len(set(names)) != len(names):
            raise PipelineError(f"schema {schema}: duplicate value names")
        if len(names) > _MAX_FIELDS:
            raise PipelineError(f"schema {schema}: {len(names)} values, a protobuf message holds at most {_MAX_FIELDS}")
        self.schema = schema
        self.names = names
        self.value = value
        self.nullable = nullable
        self.field_names = field_names(names, (_VECTOR3,) if value == "vector3" else ())
        self._package, self._message = package, message
        self._schema_data: bytes | None = None
        if value == "grid":
            try:
                rows, cols = (int(s) for s in grid_shape or ())  # None: a ValueError, as a wrong shape
                assert rows > 0 and cols > 0
                dtype = np.dtype(grid_dtype)
                assert dtype.kind in "iu"
            except (TypeError, ValueError, AssertionError):
                raise PipelineError(f"schema {schema}: a grid needs a positive (rows, cols) shape and an integer "
                                    f"dtype, not {grid_shape!r} of {grid_dtype!r}") from None
            self.grid_shape: tuple[int, int] | None = (rows, cols)
            self.grid_dtype: np.dtype | None = dtype.newbyteorder("=")
            self._wire = dtype.newbyteorder("<")
        else:
            if grid_shape is not None:
                raise PipelineError(f"schema {schema}: grid_shape given for a {value} channel")
            self.grid_shape, self.grid_dtype, self._wire = None, None, np.dtype("<f8")
        self._layout()

    # --- layout --------------------------------------------------------------------------

    def _layout(self) -> None:
        """Message size, constant bytes (tags, lengths) and the blocks of equal segments."""
        template = bytearray()
        const: list[tuple[int, int]] = []  # (byte offset, field index) of every constant byte
        blocks: list[_Block] = []
        payload = b""
        if self.value == "grid":
            rows, cols = self._rows_cols()
            payload = _varint(rows * cols * self._wire.itemsize)
        for j in range(len(self.names)):
            wire = _WIRE_I64 if self.value == "scalar" else _WIRE_LEN
            head = _varint(((j + 1) << 3) | wire)
            if self.value == "vector3":
                head += bytes([_VECTOR3_SIZE])
                body = bytearray(_VECTOR3_SIZE)
                for offset, tag in _VECTOR3_TAGS:
                    body[offset] = tag
                at, fixed = len(head) + 1, [len(head) + o for o, _ in _VECTOR3_TAGS]
            elif self.value == "grid":
                head += payload
                rows, cols = self._rows_cols()
                body, at, fixed = bytearray(rows * cols * self._wire.itemsize), len(head), []
            else:
                body, at, fixed = bytearray(8), len(head), []
            start = len(template)
            template += head + body
            const += [(start + i, j) for i in range(len(head))] + [(start + i, j) for i in fixed]
            segment = len(head) + len(body)
            last = blocks[-1] if blocks else None
            if last is not None and last.segment == segment and last.at == at:
                blocks[-1] = _Block(last.first, last.count + 1, last.start, segment, at)
            else:
                blocks.append(_Block(j, 1, start, segment, at))
        self.message_size: int = len(template)
        self._template = np.frombuffer(bytes(template), dtype=np.uint8)
        self._const_at = np.array([p for p, _ in const], dtype=np.intp)
        self._const_field = np.array([j for _, j in const], dtype=np.intp)
        self._blocks = tuple(blocks)
        # The constant bytes at one place in every segment of a block, taken 1, 2, 4 or 8 at a
        # time as one unsigned integer, as (dtype, offset in the first segment, fields, segment
        # size, the expected integers): one strided compare each, no gather of the messages, and
        # no inner loop of 2 or 3 bytes (which numpy runs several times slower).
        checks = []
        fixed_at = np.zeros(len(template), dtype=bool)
        fixed_at[self._const_at] = True
        for b in blocks:
            rel = np.flatnonzero(fixed_at[b.start:b.start + b.segment])
            for run in np.split(rel, np.flatnonzero(np.diff(rel) != 1) + 1) if rel.size else ():
                first, left = b.start + int(run[0]), run.size
                while left:
                    width = next(w for w in (8, 4, 2, 1) if w <= left)
                    dtype = np.dtype(f"<u{width}")
                    expected = np.ndarray((b.count,), dtype=dtype, buffer=self._template, offset=first,
                                          strides=(b.segment,)).copy()
                    checks.append((dtype, first, b.count, b.segment, expected))
                    first, left = first + width, left - width
        self._checks = tuple(checks)

    def _view(self, buffer: np.ndarray, n: int, block: _Block) -> np.ndarray:
        """The values of ``block`` inside ``n`` messages (C-contiguous uint8 ``(n, size)``), as a
        strided, possibly unaligned, view of the right dtype (numpy copies such views correctly)."""
        size, offset = self.message_size, block.start + block.at
        shape: tuple[int, ...]
        strides: tuple[int, ...]
        if self.value == "scalar":
            shape, strides = (n, block.count), (size, block.segment)
        elif self.value == "vector3":
            shape, strides = (n, block.count, 3), (size, block.segment, 9)
        else:
            rows, cols = self._rows_cols()
            item = self._wire.itemsize
            shape, strides = (n, block.count, rows, cols), (size, block.segment, cols * item, item)
        return np.ndarray(shape, dtype=self._wire, buffer=buffer, offset=offset, strides=strides)

    def _shape(self, n: int) -> tuple[int, ...]:
        k = len(self.names)
        if self.value == "scalar":
            return (n, k)
        if self.value == "vector3":
            return (n, k, 3)
        return (n, k) + self._rows_cols()

    def _rows_cols(self) -> tuple[int, int]:
        """A grid codec's (rows, cols)."""
        assert self.grid_shape is not None, "only a grid codec has a shape"
        return self.grid_shape

    def _where(self, topic: str) -> str:
        return f"channel {topic}" if topic else f"{self.schema} channel"

    # --- schema --------------------------------------------------------------------------

    def schema_data(self) -> bytes:
        """The MCAP schema record's data: a serialized ``FileDescriptorSet`` with one file
        defining the message type (deterministic bytes, built once)."""
        if self._schema_data is None:
            proto = descriptor_pb2.FileDescriptorProto(name=f"{self.schema}.proto", package=self._package,
                                                       syntax="proto3")
            message = proto.message_type.add(name=self._message)
            if self.value == "vector3":
                vector = message.nested_type.add(name=_VECTOR3)
                for number, axis in enumerate("xyz", start=1):
                    vector.field.add(name=axis, number=number, label=_FD.LABEL_OPTIONAL, type=_FD.TYPE_DOUBLE,
                                     json_name=axis)
            for number, (name, original) in enumerate(zip(self.field_names, self.names), start=1):
                field = message.field.add(name=name, number=number, label=_FD.LABEL_OPTIONAL, json_name=original)
                if self.value == "scalar":
                    field.type = _FD.TYPE_DOUBLE
                elif self.value == "vector3":
                    field.type, field.type_name = _FD.TYPE_MESSAGE, f".{self.schema}.{_VECTOR3}"
                else:
                    field.type = _FD.TYPE_BYTES
            files = descriptor_pb2.FileDescriptorSet(file=[proto])
            self._schema_data = files.SerializeToString(deterministic=True)
        return self._schema_data

    # --- values --------------------------------------------------------------------------

    def encode(self, values: np.ndarray, topic: str = "") -> np.ndarray:
        """The messages of ``n`` frames.

        Parameters
        ----------
        values : ndarray
            float ``(n, k)`` (scalar) or ``(n, k, 3)`` (vector3, metres or whatever the channel's
            unit is; NaN x = missing), or integers ``(n, k, rows, cols)`` (grid, already
            quantised, within the grid dtype's range).
        topic : str
            Only for error messages.

        Returns
        -------
        ndarray of uint8, shape (n, message_size), C-contiguous; row ``i`` is message ``i``.
        """
        v = np.asarray(values)
        where = self._where(topic)
        want = self._shape(0)[1:]
        if v.ndim != len(want) + 1 or v.shape[1:] != want:
            raise PipelineError(f"{where}: values of shape {v.shape}, {self.schema} needs (n, "
                                f"{', '.join(str(s) for s in want)})")
        if self.value == "grid":
            v = self._grid_ints(v, where)
        else:
            if v.dtype.kind not in "biuf":
                raise PipelineError(f"{where}: values of dtype {v.dtype}, {self.schema} needs real numbers")
            v = v.astype(np.float64, copy=False)
            v = self._checked(v, where, "frame", normalise=True)
        n = v.shape[0]
        out = np.empty((n, self.message_size), dtype=np.uint8)
        if n == 0:
            return out
        out[:] = self._template
        for block in self._blocks:
            self._view(out, n, block)[...] = v[:, block.first:block.first + block.count]
        return out

    def decode(self, messages: np.ndarray, topic: str = "") -> np.ndarray:
        """Inverse of :meth:`encode`.

        Parameters
        ----------
        messages : ndarray of uint8, shape (n, message_size)
            The messages in order (see :meth:`stack` for a list of ``bytes``).
        topic : str
            Only for error messages.

        Returns
        -------
        float64 ``(n, k)`` / ``(n, k, 3)``, or the grid dtype ``(n, k, rows, cols)``; a new array.
        """
        m = np.asarray(messages)
        where = self._where(topic)
        if m.dtype != np.uint8 or m.ndim != 2 or m.shape[1] != self.message_size:
            raise PipelineError(f"{where}: messages of shape {m.shape} and dtype {m.dtype}, the protobuf layout "
                                f"of {self.schema} needs uint8 (n, {self.message_size})")
        m = np.ascontiguousarray(m)
        n = m.shape[0]
        out = np.empty(self._shape(n), dtype=self._wire.newbyteorder("="))
        if n == 0:
            return out
        wrong_rows = []
        for dtype, first, count, segment, expected in self._checks:
            got = np.ndarray((n, count), dtype=dtype, buffer=m, offset=first, strides=(self.message_size, segment))
            if not np.array_equal(got, np.broadcast_to(expected, got.shape)):
                wrong_rows.append(int(np.argmax((got != expected).any(axis=1))))
        if wrong_rows:
            i = min(wrong_rows)
            wrong = m[i, self._const_at] != self._template[self._const_at]
            c = int(np.argmax(wrong))
            at, name = int(self._const_at[c]), self.names[self._const_field[c]]
            raise PipelineError(
                f"{where}: message {i} does not match its protobuf layout of {self.schema} (byte {at} is "
                f"{int(m[i, at]):#04x}, the tag/length of value {name!r} is {int(self._template[at]):#04x})")
        for block in self._blocks:
            out[:, block.first:block.first + block.count] = self._view(m, n, block)
        if self.value != "grid":
            self._checked(out, where, "message", normalise=False)
        return out

    def stack(self, messages: Sequence[bytes], topic: str = "") -> np.ndarray:
        """``n`` messages as one uint8 ``(n, message_size)`` array for :meth:`decode`, refusing the
        first whose length is not the layout's."""
        sizes = np.fromiter((len(b) for b in messages), dtype=np.int64, count=len(messages))
        wrong = np.flatnonzero(sizes != self.message_size)
        if wrong.size:
            i = int(wrong[0])
            raise PipelineError(f"{self._where(topic)}: message {i} does not match its protobuf layout of "
                                f"{self.schema} ({sizes[i]} bytes, the layout has {self.message_size})")
        return np.frombuffer(b"".join(messages), dtype=np.uint8).reshape(len(messages), self.message_size)

    def _grid_ints(self, v: np.ndarray, where: str) -> np.ndarray:
        if v.dtype.kind not in "iu":
            raise PipelineError(f"{where}: grid values of dtype {v.dtype}, {self.schema} needs quantised "
                                f"{self._wire.name} integers")
        if v.dtype != self._wire and v.size:
            info = np.iinfo(self._wire)
            low, high = int(v.min()), int(v.max())
            if low < info.min or high > info.max:
                raise PipelineError(f"{where}: grid values {low}..{high} outside what {self._wire.name} holds")
        return v.astype(self._wire, copy=False)

    def _checked(self, v: np.ndarray, where: str, what: str, normalise: bool) -> np.ndarray:
        """``v`` if it holds what the JSON form allows (see the module docstring); with
        ``normalise``, a copy where the points whose x is NaN are all NaN."""
        if v.size == 0 or np.isfinite(v.sum()):
            return v  # the common case in one pass: a finite sum has no NaN and no infinity
        nan = np.isnan(v)
        inf = np.isinf(v)
        if inf.any():
            i, j = (int(a[0]) for a in np.nonzero(inf)[:2])
            raise PipelineError(f"{where}: {what} {i}: value {self.names[j]!r} is infinite")
        if self.value == "vector3":
            missing = nan[..., 0]
            partial = ~missing & nan[..., 1:].any(axis=-1)
            if not normalise:
                partial |= missing & ~nan[..., 1:].all(axis=-1)
            if partial.any():
                i, j = (int(a[0]) for a in np.nonzero(partial))
                raise PipelineError(f"{where}: {what} {i}: point {self.names[j]!r} is partly NaN "
                                    f"(a point is complete or missing)")
            if normalise and (missing & ~nan[..., 1:].all(axis=-1)).any():
                v = v.copy()
                v[missing] = np.nan
            return v
        if not self.nullable and nan.any():
            i, j = (int(a[0]) for a in np.nonzero(nan))
            raise PipelineError(f"{where}: {what} {i}: value {self.names[j]!r} is NaN, {self.schema} does not "
                                f"allow null")
        return v


@functools.cache
def codec(schema: str, names: tuple[str, ...], grid_shape: tuple[int, int] | None = None) -> FrameCodec:
    """The codec of a channel of pipeline type ``schema`` (e.g. ``pipeline.ActuatorControls``)
    with these value names; value kind, grid dtype and nullability come from the schema file.

    Parameters
    ----------
    schema : str
        A type of :mod:`schemas`.
    names : tuple of str
        The channel's value names, in order.
    grid_shape : (int, int), optional
        A grid channel's (rows, cols), i.e. its ``shape`` metadata.
    """
    import schemas

    from pipeline.store.channel import _spec_by_name  # the schema files' meaning is defined once, there

    spec = _spec_by_name(schema)
    if spec is None:
        raise PipelineError(f"unknown schema {schema!r} (known: {', '.join(schemas.names())})")
    value = "grid" if spec.grid else "vector3" if spec.vector else "scalar"
    shape = None if grid_shape is None else tuple(int(s) for s in grid_shape)
    if spec.grid and shape is None:
        raise PipelineError(f"schema {schema}: a grid channel's codec needs its shape")
    return FrameCodec(schema, tuple(names), value, shape, spec.dtype, nullable=spec.nullable)
