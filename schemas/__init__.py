"""Channel schemas: one JSON Schema per channel *type*.

A schema fixes the shape of one message (one frame) of a channel: an object whose properties
are the channel's named values (a marker, a coordinate, a muscle). The names themselves belong
to the channel instance (its ``names`` metadata) so that, for example, one
``pipeline.GeneralizedCoordinates`` schema serves the 17 coordinates of the thoracoscapular
model and the 3 of a robot session alike. The schema's ``additionalProperties`` says what one
value is; ``x-value`` says how the store maps it to numpy (``scalar``, ``vector3`` or ``grid``,
a quantised 2-D array whose integer type is ``x-dtype``);
``x-units`` lists the units a channel of this type may declare.

The files are stored verbatim in every recording (MCAP schema records, encoding
``jsonschema``), so a recording stays self-describing and opens in Foxglove.
"""

from __future__ import annotations

import json
from functools import cache
from pathlib import Path

SCHEMA_DIR = Path(__file__).resolve().parent


@cache
def _index() -> dict[str, Path]:
    index = {}
    for path in sorted(SCHEMA_DIR.glob("*.json")):
        title = json.loads(path.read_text())["title"]
        index[title] = path
    return index


def names() -> list[str]:
    """Names of all known channel schemas, e.g. ``pipeline.MarkerPositions``."""
    return list(_index())


def load_bytes(name: str) -> bytes:
    """The schema file's exact bytes (what is stored in a recording)."""
    try:
        return _index()[name].read_bytes()
    except KeyError:
        raise KeyError(name) from None


def load(name: str) -> dict:
    return json.loads(load_bytes(name))
